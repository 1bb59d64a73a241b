"""Machinery, not the thesis: teacher outputs on disk -- a real CeDiRNet's map files, and the per-frame teacher cache.

experts.py holds the teachers themselves (DINOv2, CeDiRNet's target field, the toy-world oracles); this module only
reads maps a real CeDiRNet wrote (`CeDiRNetMapFolder`) and memoises any teacher by frame key (`TeacherCache`), so a
teacher runs once per frame rather than once per epoch.
"""
import io
import os

import numpy as np

from machinery.files import write_atomic


class CeDiRNetMapFolder:
    """Direction maps a real CeDiRNet produced, one file per frame: DIR/{episode:06d}_{frame:06d}.npy or .npz.

    .npy: (C >= 2, H, W) in CeDiRNet's channel order, ch0 = sin, ch1 = cos (extra channels ignored); .npz: "sin" and
    "cos" (H, W), or "direction" / the first array as in .npy. Returns float32 (2, H, W), no ignore mask (a real
    teacher's map is dense: Eq. 27 as written)."""

    def __init__(self, folder):
        if not os.path.isdir(folder):
            raise FileNotFoundError(f"CeDiRNet map folder {folder!r} does not exist: run CeDiRNet over the dataset "
                                    f"frames and save one {{episode:06d}}_{{frame:06d}}.npy (2, H, W) per frame there")
        self.folder = folder

    def __call__(self, episode_index, frame_index):
        stem = os.path.join(self.folder, f"{int(episode_index):06d}_{int(frame_index):06d}")
        path = next((stem + ext for ext in (".npy", ".npz") if os.path.isfile(stem + ext)), None)
        if path is None:
            raise FileNotFoundError(f"no CeDiRNet map for episode {episode_index} frame {frame_index}: expected "
                                    f"{stem}.npy or .npz")
        if path.endswith(".npz"):
            with np.load(path) as z:
                arr = np.stack([z["sin"], z["cos"]]) if "sin" in z and "cos" in z else z.get("direction", z[z.files[0]])
        else:
            arr = np.load(path)
        arr = np.asarray(arr, dtype=np.float32)
        if arr.ndim != 3 or arr.shape[0] < 2:
            raise ValueError(f"{path}: CeDiRNet map must be (C >= 2, H, W) with ch0 = sin, ch1 = cos; got {arr.shape}")
        return np.ascontiguousarray(arr[:2])


class TeacherCache:
    """Memoise a teacher by frame key (e.g. "ep000003_fr000120"): `get(key, fn, *args)` returns fn(*args) computed
    once; with cache_dir it also lives on disk as KEY.npy (one array) or KEY.npz (a tuple), written atomically."""

    def __init__(self, cache_dir=None, memory=True):
        self.cache_dir, self.memory, self._mem = cache_dir, memory, {}
        self.hits = self.misses = 0
        if cache_dir:
            os.makedirs(cache_dir, exist_ok=True)

    def _path(self, key, ext):
        if not key or any(ch in str(key) for ch in "/\\") or str(key).startswith("."):
            raise ValueError(f"cache key {key!r} must be a plain file name (no slashes), e.g. 'ep000003_fr000120'")
        return os.path.join(self.cache_dir, f"{key}{ext}")

    def get(self, key, fn, *args, **kwargs):
        value = self.peek(key)
        return self.put(key, fn(*args, **kwargs)) if value is None else value

    def peek(self, key):
        """The cached value (memory, then disk) or None; counts a hit when found."""
        key = str(key)
        value = self._mem.get(key)
        if value is None and self.cache_dir:
            if os.path.isfile(self._path(key, ".npy")):
                value = np.load(self._path(key, ".npy"))
            elif os.path.isfile(self._path(key, ".npz")):
                with np.load(self._path(key, ".npz")) as z:
                    value = tuple(z[f"arr_{i}"] for i in range(len(z.files)))
            if value is not None and self.memory:
                self._mem[key] = value
        self.hits += value is not None
        return value

    def put(self, key, value):
        """Store a freshly computed value (array or tuple of arrays); returns it as numpy."""
        key, pair = str(key), isinstance(value, tuple)
        self.misses += 1
        value = tuple(np.asarray(v) for v in value) if pair else np.asarray(value)
        if self.cache_dir:
            buf = io.BytesIO()
            np.savez(buf, *value) if pair else np.save(buf, value)
            write_atomic(self._path(key, ".npz" if pair else ".npy"), buf.getvalue())
        if self.memory:
            self._mem[key] = value
        return value
