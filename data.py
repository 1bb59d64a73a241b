"""data.py -- datasets for the thesis's policies: toy-world episodes, local LeRobot folders, training batches.

Data flow: sim.py's scripted experts -> a toy folder (`generate`: index.json + one uint8 npz per episode with
per-frame teacher annotations) or a LeRobot folder (v2.1: a parquet/mp4 per episode; v3.0: many episodes per file;
facts L1.1-L1.8; pyarrow and av are optional extras) -> `open_dataset(dir)` -> ee6d poses -> `TrainView` (thesis §7:
7.5 Hz, 30-step chunks of absolute ee6d poses, proprio mean/std normalisation from training statistics) ->
`make_loaders`. Side branches: LeRobot v3.0 export, a PNG contact sheet.

Run it:
  python data.py generate --task cloth-corner-box --preset tiny --out data_cache/ccb   # toy world: recipe.py's size
  python data.py generate --task pickplace-orange --preset full --out data_cache/ppo   # Table 1 episode counts
  python data.py generate --task pickplace-multicolor --preset tiny --out data_cache/ppm
                                                      # each scene twice, naming each cube once (as reproduce.py)
  python data.py generate ... --write-lerobot DIR2    # also save it as a LeRobot v3.0 folder
  python data.py info DIR [--json]                    # format, episodes, frames, fps, tasks, features
  python data.py frame DIR INDEX [--json]             # one raw frame by global index (vectors, camera colours)
  python data.py show DIR                             # PNG contact sheet of a few episodes
  python data.py batch DIR                            # one training batch, shapes printed

Batch dict (B batch, S model image size, H W render size): images (B,V,3,S,S) float ImageNet-normalised (V the
model's view slots, 3 full / 2 tiny: slot 0 primary, 1 wrist, the rest zeros), image_mask (B,V) bool, input_ids
(B,L) int64 (L 50 full / 20 tiny), domain_id (B,) int64, proprio (B,20) the normalised current ee6d pose (xyz 0:3,
rot6d 3:9, gripper 9, second arm 10:20 zeros), action (B,30,20) absolute ee6d poses (the next 4 s at 7.5 Hz),
action_is_pad (B,30) bool (past the episode end, the last pose repeats), episode_index / frame_index (B,) int64 (at
the source fps), task (B strings). Toy folders add annotations at the render size: segmentation (B,H,W) int64
(sim.SEG appearance labels), target_px (B,2) (the demonstrated cube / corner, drawn by `show`; no teacher reads it),
tcp_xyz (B,3), and for cloth corners_px (B,4,2) (NaN = not visible), corners_visible (B,4), corners_xyz (B,4,3); for
cubes cubes_xyz (B,n,3). Pixels are x = column, y = row.

Poses: `observation.ee6d` / `action.ee6d` where a folder has them (toy folders and their export); else SO-101 joints
`observation.state` / `action` (the leader arm) through robot.fk, in LeRobot >= 0.4 units (degrees, gripper 0..100,
facts S2.5; 0.3.x folders recorded [-100, 100] and need converting with their calibration first, not done here).
NaN / inf there is refused, naming the field and the frame, before any statistics are computed. A folder that
disagrees with itself (fps outside 1..1000 Hz, an empty episode, a declared feature missing from an episode or stored
with another shape or as text) is refused with one line when it is opened or an episode is first read.

Departures (flagged where they happen): proprio std is floored at `std_floor` (1 cm / 0.01) instead of LeRobot's +1e-8
so near-constant dimensions do not blow up; the gripper is binarised at the middle of its recorded range (LeRobot
SO-101: 0 = closed, 100 = open; ee6d: 1 = closed); toy datasets are recorded directly at 7.5 Hz (the thesis's stored
training rate) instead of 30 fps; `--counterparts` (multicolour, ours) records every scene under both instructions, so
a policy cannot pass by reading the side off the scene instead of the colour word; images are squashed to S x S
(preprocess_images, as X-VLA). "facts L1.3" is that section of docs/facts.md; "thesis §7" of the thesis.
"""
import argparse
import glob
import importlib
import io
import json
import os
import shutil
import sys
from dataclasses import dataclass, asdict, replace

import numpy as np

import recipe

# === 1. Errors, optional extras, small readers =======================================================================


class DatasetError(ValueError):
    """A dataset folder is missing a file or field, is corrupt, or disagrees with itself. One clear line."""


class TimestampError(DatasetError):
    """A video frame or a table timestamp is further than the tolerance from where it should be."""


def _extra(module):
    """An optional extra (pyarrow, pyarrow.parquet, av), imported where it is first needed."""
    try:
        return importlib.import_module(module)
    except ImportError:
        need = {"pyarrow": "reading or writing LeRobot folders needs pyarrow: pip install pyarrow",
                "av": "decoding or encoding LeRobot videos needs PyAV: pip install av"}[module.split(".")[0]]
        raise ImportError(f"{need} (or pip install -r requirements-extras.txt)") from None


def _read_json(path, what, lines=False):
    """A JSON file (or, lines=True, a JSON-lines file as a list of rows); missing or corrupt: one clear line."""
    if not os.path.exists(path):
        raise DatasetError(f"{path} is missing: {what}")
    with open(path) as f:
        texts = [(n, t) for n, t in enumerate(f, 1) if t.strip()] if lines else [(None, f.read())]
    rows = []
    for n, t in texts:
        where = f"{path}{'' if n is None else f' line {n}'}"
        try:
            rows.append(json.loads(t))
        except json.JSONDecodeError as e:
            raise DatasetError(f"{where} is not valid JSON ({e}); the file is corrupt, re-download or re-write "
                               f"it") from None
        except RecursionError:  # valid JSON, but nested deeper than Python's parser recurses (e.g. 100000 '[')
            raise DatasetError(f"{where} is nested too deeply to read (over {sys.getrecursionlimit()} levels, which "
                               f"no dataset's metadata needs); the file is corrupt, re-download or re-write "
                               f"it") from None
    return rows if lines else rows[0]


def _read_parquet(path, columns=None, schema=False):
    """A parquet table (or, schema=True, only its schema); missing or corrupt: one clear line."""
    pq = _extra("pyarrow.parquet")
    if not os.path.exists(path):
        raise DatasetError(f"{path} is missing; the dataset folder is incomplete (was finalize() called?)")
    try:
        return pq.read_schema(path) if schema else pq.read_table(path, columns=columns)
    except Exception as e:  # pyarrow raises ArrowInvalid / OSError for truncated or non-parquet files
        raise DatasetError(f"cannot read parquet file {path} ({type(e).__name__}: {e}); the file is corrupt or "
                           f"truncated (LeRobot writes footers only in finalize()), re-download or re-record "
                           f"it") from None


def _object(d, where):
    """A JSON object (dict) from metadata; a list, string or number there: one clear line."""
    if not isinstance(d, dict):
        raise DatasetError(f"{where} must be an object {{...}}, not {type(d).__name__} {repr(d)[:40]}; the "
                           f"metadata is corrupt")
    return d


def _need(d, key, where):
    if key not in _object(d, where):
        raise DatasetError(f"{where} has no field '{key}'; it is required (see docs/facts.md L1.1-L1.3)")
    return d[key]


def _whole(v, what):
    """A whole number read from metadata (JSON or parquet) -> int; None, text or 2.5 there: one clear line."""
    if isinstance(v, (int, np.integer, float)) and not isinstance(v, bool) and float(v).is_integer():
        return int(v)
    raise DatasetError(f"{what} is {v!r}, not a whole number; the metadata is corrupt")


def _int(d, key, where):
    return _whole(_need(d, key, where), f"{where}: {key!r}")


def _number(d, key, where):
    v = _need(d, key, where)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
        raise DatasetError(f"{where}: {key!r} is {v!r}, not a finite number; the metadata is corrupt")
    return float(v)


def json_safe(x):
    """numpy values -> JSON values; NaN / inf -> None (NaN is not JSON)."""
    if isinstance(x, (np.ndarray, np.generic)):
        x = x.tolist()                                  # nested lists or a Python scalar
    if isinstance(x, dict):
        return {str(k): json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    return None if isinstance(x, float) and not np.isfinite(x) else x


def _write_json(obj, path):
    from machinery.files import write_atomic          # the project's one writer (torch-free)
    write_atomic(path, json.dumps(json_safe(obj), indent=1, allow_nan=False))


def _locate(ds, index):
    """Global frame index -> (episode position in ds.episodes, frame index within the episode)."""
    if not 0 <= index < ds.num_frames:
        raise IndexError(f"frame index {index} is out of range: the dataset has {ds.num_frames} frames (0.."
                         f"{ds.num_frames - 1})")
    e = int(np.searchsorted([ep["start"] for ep in ds.episodes], index, side="right") - 1)
    return e, index - ds.episodes[e]["start"]


# Frame rates a dataset may declare. Cameras and servo buses record at 1-1000 Hz (LeRobot's SO-101 datasets at 30,
# toy folders at 7.5). The bound is checked when a folder is opened, before anything is read or allocated: the 7.5 Hz
# resampling builds (frames x 7.5 / fps) x 30 chunk indices, so fps 1e-4 asked 1.5 GiB for 368 frames, and at 1e6 Hz
# an episode gives a single sample.
FPS_RANGE = (1.0, 1000.0)


def _read_features(ds, where):
    """fps and features (each with a dtype and a shape) from ds.info; cameras and numeric vectors picked out."""
    fps, feats = _need(ds.info, "fps", where), _need(ds.info, "features", where)
    lo, hi = FPS_RANGE
    if isinstance(fps, bool) or not isinstance(fps, (int, float)) or not lo <= fps <= hi:
        raise DatasetError(f"{where}: fps {json.dumps(fps)} is not a frame rate in {lo:g}..{hi:g} Hz; the metadata "
                           f"is corrupt (LeRobot records at 30 fps, toy folders at 7.5)")
    if not isinstance(feats, dict):
        raise DatasetError(f"{where}: 'features' must be an object {{name: {{dtype, shape}}}}, not a "
                           f"{type(feats).__name__}; the metadata is corrupt")
    for k, f in feats.items():
        w = f"{where} features['{k}']"
        if not isinstance(f, dict):
            raise DatasetError(f"{w} must be an object with a dtype and a shape, not {repr(f)[:40]}")
        dtype, shape = _need(f, "dtype", w), _need(f, "shape", w)
        if not isinstance(dtype, str):
            raise DatasetError(f"{w}: dtype must be a name such as 'float32', not {dtype!r}")
        if not (isinstance(shape, list) and all(isinstance(n, int) and not isinstance(n, bool) and n >= 0
                                                for n in shape)):
            raise DatasetError(f"{w}: shape must be a list of sizes such as [6], not {shape!r}")
    ds.fps, ds.features = float(fps), feats
    ds.cameras = [k for k, f in ds.features.items() if f["dtype"] in ("video", "image")]
    ds.vector_keys = [k for k, f in ds.features.items()
                      if f["dtype"] not in ("video", "image", "string") and k not in DEFAULT_FEATURES]


def _check_stored(where, key, v, feature, declared_in):
    """A stored array (frames first) against its declared feature: numbers, and the declared width (images: the
    declared [H, W, 3] exactly), so a wrong folder is refused instead of squashed or reshaped into training."""
    if v.dtype.kind not in "biuf":
        what = {"U": "text", "S": "bytes", "O": "Python objects"}.get(v.dtype.kind, "values")
        raise DatasetError(f"{where}: {key!r} holds {what} ({v.dtype}), not numbers, but {declared_in} declares "
                           f"{feature['dtype']}; the data and the metadata disagree")
    shape, got = list(feature["shape"]), v.shape[1:]
    if feature["dtype"] in ("image", "video") and list(got) != shape:
        raise DatasetError(f"{where}: {key!r} frames are {tuple(got)}, but {declared_in} declares {shape}; the data "
                           f"and the metadata disagree")
    if int(np.prod(got)) != int(np.prod(shape)):
        raise DatasetError(f"{where}: {key!r} holds {int(np.prod(got))} numbers per frame, but {declared_in} "
                           f"declares shape {shape}; the data and the metadata disagree")


def _describe(ds):
    """The `data.py info` contract (camera shapes as [H, W, 3] even where an old port declared them channel-first)."""
    shape = lambda k, s: s[1:] + s[:1] if k in ds.cameras and len(s) == 3 and s[0] == 3 and s[2] != 3 else s
    return dict(format=ds.format, episodes=ds.num_episodes, frames=ds.num_frames, fps=ds.fps,
                tasks=[t for t in ds.tasks if t is not None],
                features={k: shape(k, list(f["shape"])) for k, f in ds.features.items()},
                robot_type=ds.info.get("robot_type"), cameras=ds.cameras,
                episode_lengths=[ep["length"] for ep in ds.episodes], has_stats=ds.stats is not None)


# === 2. Toy-world folders: sim.py's scripted experts -> index.json + one uint8 npz per episode =======================

TABLE1_EPISODES = {"pickplace-orange": 196, "pickplace-multicolor": 184, "cloth-corner-box": 70,
                   "cloth-corner-fold": 50}  # thesis Table 1, "Ep." column
TOY_CAMERAS = {"primary": "observation.images.front", "wrist": "observation.images.wrist"}
DEFAULT_FEATURES = ("timestamp", "frame_index", "episode_index", "index", "task_index")  # facts L1.1
INDEX_FEATURES = {k: {"dtype": "float32" if k == "timestamp" else "int64", "shape": [1], "names": None}
                  for k in DEFAULT_FEATURES}                          # their feature dicts (read-only, shared)
NUMERIC_DTYPES = ("float", "int", "uint", "bool")   # feature dtypes whose data must be numbers
SO101_JOINTS = ("shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper")  # facts L1.7


@dataclass
class ToyConfig:
    scale: float = 1.0          # fraction of Table 1's episode counts
    image_size: int = 224       # render size = model input at the full preset (no resize needed)
    seed: int = 0               # episode i of a run uses world seed seed * 100000 + i (recorded in index.json)
    keep_failures: bool = False  # keep demonstrations the expert failed (a human demonstrator would redo them)
    counterparts: bool = False   # multicolour: record each scene twice, once per cube named (ours, not Table 1's)

    @staticmethod
    def preset(name):
        # tiny: 64 px; `generate --preset tiny` records recipe.py's episodes per task (the data behind the README's
        # Results), and its 4% of Table 1 only counts for a caller of generate() that gives no episode count
        presets = {"tiny": ToyConfig(scale=0.04, image_size=64),
                   "small": ToyConfig(scale=0.25, image_size=128), "full": ToyConfig(scale=1.0, image_size=224)}
        if name not in presets:
            raise ValueError(f"unknown toy preset {name!r}; use one of {list(presets)}")
        return presets[name]


def expert_succeeded(rec):
    """Every stage of the trial record (docs/conventions.md "Trial logs") earned credit, and no wrong cube."""
    return all((v == 0) if k == "wrong_cube" else (v > 0) for k, v in rec.items()
               if k not in ("model", "task", "config", "trial", "commanded", "distractor", "side"))


def record_episode(world, expert):
    """Run the scripted expert to the end of its plan -> (arrays for ToyWriter.add, trial record). Per frame: the
    observation before the action (images, ee6d state, joints in LeRobot units: arm degrees = rad2deg(q_urdf), facts
    S3.3; gripper 0-100, 0 = closed, facts S2.5), the commanded ee6d action, the teachers' primary-view annotations.
    The joint `action` is the next frame's joint state (the leader arm leads the follower by about one frame in
    LeRobot recordings; the fixture's README shows the same)."""
    rec = {}
    add = lambda k, v: rec.setdefault(k, []).append(v)
    while not expert.done and not world.done:
        obs = world.observe()
        a = np.asarray(expert.act(), dtype=np.float32)
        ann, q = obs["annotations"], np.asarray(obs["joints"], dtype=np.float64)
        add("observation.state", np.r_[np.rad2deg(q[:5]), 100.0 * (1.0 - float(obs["state_ee6d"][9]))])
        add("observation.ee6d", obs["state_ee6d"])
        add("action.ee6d", a)
        add(TOY_CAMERAS["primary"], obs["primary"])
        add(TOY_CAMERAS["wrist"], obs["wrist"])
        add("annotations.segmentation", ann["segmentation"].astype(np.uint8))
        add("annotations.target_px", np.asarray(ann.get("target_px", (np.nan, np.nan)), np.float32))
        add("annotations.tcp_xyz", np.asarray(ann["objects"]["tcp"], np.float32))
        if "corners_px_all" in ann:
            vis = np.asarray(ann["corners_visible"], bool)
            add("annotations.corners_px", np.where(vis[:, None], ann["corners_px_all"], np.nan).astype(np.float32))
            add("annotations.corners_visible", vis)
            add("annotations.corners_xyz", np.asarray(ann["objects"]["cloth_corners"], np.float32))
        if "cubes" in ann["objects"]:
            add("annotations.cubes_xyz", np.array([c["pose"][:3, 3] for c in ann["objects"]["cubes"]], np.float32))
        world.step(a)
    if not rec:
        raise RuntimeError(f"the {world.task} expert produced an empty episode")
    arrays = {k: np.array(v, np.float32 if k in ("observation.state", "observation.ee6d") else None)
              for k, v in rec.items()}
    s = arrays["observation.state"]
    arrays["action"] = np.concatenate([s[1:], s[-1:]])
    return arrays, world.score()


def toy_features(image_size):
    """Features of a toy folder and its export: LeRobot joints plus the world's exact ee6d poses (no FK round trip)."""
    cam = {"dtype": "image", "shape": [*image_size, 3], "names": ["height", "width", "channels"]}
    vec = lambda n, names=None: {"dtype": "float32", "shape": [n], "names": names}
    joints = vec(6, [f"{j}.pos" for j in SO101_JOINTS])                  # LeRobot SO-101 names (facts L1.7)
    return {"observation.state": joints, "action": dict(joints), "observation.ee6d": vec(20), "action.ee6d": vec(20),
            TOY_CAMERAS["primary"]: cam, TOY_CAMERAS["wrist"]: dict(cam), **INDEX_FEATURES}


class ToyWriter:
    """Writes a toy folder one episode at a time; index.json is rewritten atomically after every episode, so an
    interrupted run keeps every finished episode."""

    def __init__(self, out, task, fps, image_size, meta=None):
        self.out = out
        os.makedirs(os.path.join(out, "episodes"), exist_ok=True)
        self.index = dict(format="toy", version=1, task=task, tasks=[], fps=fps, image_size=list(image_size),
                          robot_type="so101_toy", features=toy_features(image_size), annotations=[], episodes=[],
                          generator=meta or {})

    def add(self, arrays, instruction, **extra):
        """arrays: feature name -> (T, ...) array (toy_features keys) and 'annotations.<name>' -> (T, ...)."""
        from machinery.files import write_atomic
        e, n = len(self.index["episodes"]), len(arrays["observation.ee6d"])
        for k, f in self.index["features"].items():
            if k not in DEFAULT_FEATURES and k not in arrays:
                raise ValueError(f"episode {e}: array {k!r} is missing")
            if k in arrays and tuple(arrays[k].shape) != (n, *f["shape"]):
                raise ValueError(f"episode {e}: {k!r} has shape {arrays[k].shape}, expected {(n, *f['shape'])}")
        name, buf = f"episodes/episode_{e:06d}.npz", io.BytesIO()
        np.savez_compressed(buf, **arrays)                  # uint8 images, float32 vectors, compressed
        write_atomic(os.path.join(self.out, name), buf.getvalue())
        if instruction not in self.index["tasks"]:
            self.index["tasks"].append(instruction)
        self.index["annotations"] = sorted({k[len("annotations."):] for k in arrays if k.startswith("annotations.")})
        self.index["episodes"].append(dict(episode_index=e, length=n, instruction=instruction, file=name, **extra))
        _write_json(self.index, os.path.join(self.out, "index.json"))


def generate(task, out, episodes=None, cfg=None, progress=True, world_kwargs=None):
    """Record `episodes` expert demonstrations of `task` into the toy folder `out` (resumes a partial folder of the
    same task). Failed demonstrations are redone with the next seed unless cfg.keep_failures."""
    import sim
    from tqdm import tqdm
    cfg = cfg or ToyConfig()
    if cfg.counterparts and task != "pickplace-multicolor":         # before anything is written
        raise ValueError(f"--counterparts needs two cubes to name (pickplace-multicolor), not {task}")
    world = sim.World(task, seed=cfg.seed, image_size=cfg.image_size, **(world_kwargs or {}))  # refuses unknown tasks
    n_target = episodes if episodes is not None else max(1, int(round(TABLE1_EPISODES[task] * cfg.scale)))
    meta = dict(asdict(cfg), task=task, world=dict(control_hz=world.control_hz, **(world_kwargs or {})))
    w = ToyWriter(out, task, float(world.control_hz), (cfg.image_size, cfg.image_size), meta)
    index = os.path.join(out, "index.json")
    if os.path.exists(index):
        old = _read_json(index, "")
        if old.get("task") != task or old.get("image_size") != w.index["image_size"]:
            raise DatasetError(f"{out} already holds a {old.get('task')} dataset at {old.get('image_size')} px; "
                               f"choose another --out (nothing was changed)")
        if old.get("generator", {}).get("counterparts", False) != cfg.counterparts:
            raise DatasetError(f"{out} was generated with counterparts={not cfg.counterparts}; resume it with the same "
                               f"setting or choose another --out (nothing was changed)")
        w.index = old
    episodes = w.index["episodes"]
    seed = max([ep["seed"] for ep in episodes], default=cfg.seed * 100000 - 1)   # resume after the last
    # counterparts: a scene's second episode names the other cube. Same images, the other side's trajectory: a
    # policy that ignores the instruction cannot fit both, which a per-episode layout cue would let it do.
    other = cfg.counterparts and bool(episodes) and not episodes[-1].get("counterpart")
    failures = 0
    with tqdm(total=n_target, initial=len(episodes), desc=f"generate {task}", unit="ep",
              disable=not progress) as bar:
        while len(episodes) < n_target:
            seed += 0 if other else 1
            world.reset(seed=seed, counterpart=other)
            arrays, rec = record_episode(world, sim.Expert(world))
            ok = expert_succeeded(rec)
            if not ok and not cfg.keep_failures:
                failures, other = failures + 1, False    # redone from a new scene (a counterpart's one stays single)
                if failures > max(10, n_target):
                    raise RuntimeError(f"the {task} expert failed {failures} times; check sim.py")
                continue
            w.add(arrays, world.instruction, seed=seed, layout=json_safe(world.layout), config=str(world.config),
                  score=json_safe(rec), success=bool(ok), **({"counterpart": True} if other else {}))
            other = cfg.counterparts and not other
            bar.update(1)
    w.index["generator"]["expert_failures_redone"] = w.index["generator"].get("expert_failures_redone", 0) + failures
    w.index["seg_labels"] = dict(sim.SEG)
    _write_json(w.index, index)
    return out


def generate_toy(task, out, episodes=None, preset="tiny", seed=0, **world_kwargs):
    """generate() with a named ToyConfig preset (bench.py's entry point)."""
    return generate(task, out, episodes, replace(ToyConfig.preset(preset), seed=seed), progress=False,
                    world_kwargs=world_kwargs or None)


class ToyFolder:
    """A toy-world dataset folder, with LeRobotFolder's access methods; episodes are loaded on first use and kept in
    RAM (load them in the main process before a DataLoader forks, so workers share the pages)."""

    format = "toy"
    stats = None
    locate = _locate

    def __init__(self, root):
        self.root = os.path.abspath(root)
        where = os.path.join(root, "index.json")
        self.info = _read_json(where, "a toy dataset folder starts with index.json (python data.py generate)")
        if _object(self.info, where).get("format") != "toy":
            raise DatasetError(f"{where}: format is {self.info.get('format')!r}, expected 'toy'")
        _read_features(self, where)
        tasks, rows = _need(self.info, "tasks", where), _need(self.info, "episodes", where)
        if not (isinstance(tasks, list) and isinstance(rows, list)):
            raise DatasetError(f"{where}: 'tasks' and 'episodes' must be lists; the file is corrupt")
        self.tasks, self.episodes, self._cache, start = list(tasks), [], {}, 0
        for r in rows:
            n = _int(r, "length", f"{where} episode entry")
            if n < 1:
                raise DatasetError(f"{where}: episode {r.get('episode_index')} has no frames (length {n}); delete "
                                   f"its entry and its npz, or regenerate the folder")
            instruction = _need(r, "instruction", f"{where} episode entry")
            self.episodes.append(dict(r, start=start, stop=start + n, tasks=[instruction]))
            start += n
        self.num_frames, self.num_episodes = start, len(self.episodes)

    def _load(self, e):
        if e not in self._cache:
            p = os.path.join(self.root, self.episodes[e]["file"])
            if not os.path.exists(p):
                raise DatasetError(f"{p} is missing; the toy dataset is incomplete (re-run python data.py generate)")
            try:
                with np.load(p) as z:
                    arrays = {k: z[k] for k in z.files}
            except Exception as err:
                raise DatasetError(f"cannot read {p} ({type(err).__name__}: {err}); the file is corrupt, regenerate "
                                   f"it with python data.py generate") from None
            for k, v in arrays.items():
                if v.ndim == 0 or len(v) != self.episodes[e]["length"]:
                    raise DatasetError(f"{p}: array {k!r} has {len(v) if v.ndim else 'no'} frames, index.json says "
                                       f"{self.episodes[e]['length']}")
            where = f"episode {self.episodes[e]['episode_index']} ({p})"
            for k in self.vector_keys + self.cameras:   # one rule for the whole dataset: a feature is in every episode
                if k not in arrays:
                    raise DatasetError(f"{where} has no array {k!r} although index.json declares it; a feature is in "
                                       f"every episode or in none (ee6d poses in all, or FK for all), regenerate it")
                if k in self.cameras or self.features[k]["dtype"].startswith(NUMERIC_DTYPES):
                    _check_stored(where, k, arrays[k], self.features[k], "index.json")
            self._cache[e] = arrays
        return self._cache[e]

    def load_all(self):
        for e in range(self.num_episodes):
            self._load(e)

    def task_of(self, index):
        return self.episodes[self.locate(index)[0]]["instruction"]

    def episode_arrays(self, e):
        z, n = self._load(e), self.episodes[e]["length"]
        out = {k: z[k] for k in self.vector_keys if k in z}
        out.update(timestamp=np.arange(n, dtype=np.float32) / np.float32(self.fps), frame_index=np.arange(n),
                   episode_index=np.full(n, self.episodes[e]["episode_index"]))
        return out

    def images(self, key, e, frames):
        return self._load(e)[key][np.asarray(frames, dtype=np.int64)]

    def annotations(self, e, frames):
        z, fr = self._load(e), np.asarray(frames, dtype=np.int64)
        return {k[len("annotations."):]: z[k][fr] for k in z if k.startswith("annotations.")}

    def describe(self):
        return dict(_describe(self), annotations=self.info.get("annotations", []))


def toy_task(path):
    """The toy-world task a dataset folder holds (its index.json, written by generate); None for any other folder."""
    return ToyFolder(path).info.get("task") if path and os.path.isfile(os.path.join(path, "index.json")) else None


# === 3. LeRobot folders, v2.1 and v3.0 (facts L1.2, L1.3); videos decoded with PyAV, LeRobot's tolerance (1e-4 s) ====

_OPEN_VIDEOS = {}  # (pid, path) -> av container: reopened after a DataLoader fork
# What a user can do about timestamps that jitter: only data.py's commands take a tolerance.
_JITTER = ("if the timestamps are known to jitter, read with a larger tolerance (data.py info/frame/batch "
           "--tolerance-s S, DataConfig(tolerance_s=S) from Python; train.py keeps LeRobot's 1e-4 s)")


def _open_video(path):
    av = _extra("av")
    key = (os.getpid(), path)
    if key not in _OPEN_VIDEOS:
        if not os.path.exists(path):
            raise DatasetError(f"video {path} is missing; the dataset folder is incomplete")
        try:
            c = av.open(path)
        except Exception as e:
            raise DatasetError(f"cannot open video {path} ({type(e).__name__}: {e}); the file is corrupt, "
                               f"re-download or re-encode it") from None
        if not c.streams.video:
            raise DatasetError(f"{path} has no video stream")
        c.streams.video[0].thread_type = "NONE"          # parallelism comes from the DataLoader workers
        c.streams.video[0].codec_context.thread_count = 1
        if len(_OPEN_VIDEOS) > 16:  # keep a few decoders open (one av.open per item is slow, facts L1.6)
            _OPEN_VIDEOS.pop(next(iter(_OPEN_VIDEOS))).close()
        _OPEN_VIDEOS[key] = c
    return _OPEN_VIDEOS[key]


def decode_video_frames(path, timestamps, tolerance_s=1e-4):
    """Frames of `path` nearest to each of `timestamps` (seconds in the file) -> uint8 (N, H, W, 3).

    Seek to the key frame at or before the first timestamp, decode forward until past the last one, keep the nearest
    decoded frame for each query (as LeRobot's pyav backend does, facts L1.4). A nearest frame further than
    tolerance_s away raises TimestampError: the frame table and the video disagree (or the video is too short)."""
    ts = np.asarray(timestamps, dtype=np.float64)
    c = _open_video(path)
    s = c.streams.video[0]
    tb = float(s.time_base)
    best_dt, best = np.full(len(ts), np.inf), [None] * len(ts)
    last = None                                                  # time of the last decoded frame
    try:
        c.seek(max(0, int((ts.min() - 1e-3) / tb)), stream=s, backward=True, any_frame=False)
        for fr in c.decode(s):
            if fr.pts is None:
                continue
            last = fr.pts * tb
            dt = np.abs(ts - last)
            if (dt < best_dt).any():
                # threads=1: swscale's thread pool survives in a cached context; a DataLoader worker forked after
                # the parent converted a frame deadlocks on it (seen with PyAV 18.1 / FFmpeg 8.1)
                img = fr.to_ndarray(format="rgb24", threads=1)
                for i in np.nonzero(dt < best_dt)[0]:
                    best_dt[i], best[i] = dt[i], img
            if fr.pts * tb > ts.max() + tolerance_s:
                break
    except Exception as e:
        _OPEN_VIDEOS.pop((os.getpid(), path), None)
        raise DatasetError(f"cannot decode video {path} near t={ts.min():.4f}s ({type(e).__name__}: {e}); "
                           f"the file is corrupt or truncated, re-download or re-encode it") from None
    if not np.all(best_dt < tolerance_s):
        i = int(np.argmin(best_dt < tolerance_s))                    # the first timestamp without a frame
        if last is None or ts[i] > last + tolerance_s:              # decoded to the end: no tolerance brings it back
            end = "no frame there" if last is None else f"its last frame at t={last:.4f}s"
            raise TimestampError(f"video {path}: the frame table needs a frame at t={ts[i]:.4f}s but the video has "
                                 f"{end}; the video is shorter than the frame table (truncated, or encoded from "
                                 f"fewer frames): re-encode it from the recorded frames, or drop the episode")
        raise TimestampError(f"video {path}: no frame within {tolerance_s}s of t={ts[i]:.4f}s (the nearest frame is "
                             f"{best_dt[i]:.4f}s away); the video and the frame table disagree: re-encode the video, "
                             f"or {_JITTER}")
    return np.stack(best)


class LeRobotFolder:
    """A local LeRobot dataset folder. Frame table in RAM (numbers only), images decoded on demand.

    Attributes: format ("lerobot-v2.1" | "lerobot-v3.0"), info, fps, features (name -> feature dict), tasks (list,
    task_index order), episodes (dicts: episode_index, length, start, stop, tasks, data_path, per-camera video file
    and from_timestamp), stats (dict or None), cameras (features of dtype video/image), num_frames, num_episodes."""

    locate, describe = _locate, _describe

    def __init__(self, root, tolerance_s=1e-4):
        self.root, self.tolerance_s = os.path.abspath(root), tolerance_s
        where = os.path.join(root, "meta", "info.json")
        self.info = _read_json(where, "every LeRobot dataset has meta/info.json; is DIR the dataset root?")
        version = str(_need(self.info, "codebase_version", where))
        if not version.startswith(("v2", "v3")):
            raise DatasetError(f"{where}: codebase_version {version!r} is not supported; this reader reads v2.1 and "
                               f"v3.0 (convert older folders with LeRobot's converters)")
        self.format = "lerobot-v3.0" if version.startswith("v3") else "lerobot-v2.1"  # v2.0: v2.1 minus episode stats
        _read_features(self, where)
        sp = os.path.join(self.root, "meta", "stats.json")
        self.stats = _object(_read_json(sp, ""), sp) if os.path.exists(sp) else None  # may be missing (facts L1.8)
        self._read_episodes(*(self._meta_v3() if self.format == "lerobot-v3.0" else self._meta_v2()))
        self._read_frames()

    # -- metadata: (task_index, task) pairs and episode rows, then one episode list for both versions ----------
    def _meta_v3(self):
        meta = os.path.join(self.root, "meta")
        t = _read_parquet(os.path.join(meta, "tasks.parquet"))
        cols = t.column_names
        if "task_index" not in cols:
            raise DatasetError(f"{self.root}/meta/tasks.parquet has no column 'task_index'")
        # The task string is the pandas index: 'task' (LeRobot 0.6) or '__index_level_0__' (0.4); facts L1.3.
        index = json.loads((t.schema.metadata or {}).get(b"pandas", b"{}")).get("index_columns", [])
        tcol = next((c for c in ["task", "__index_level_0__", *index] if isinstance(c, str) and c in cols), None)
        if tcol is None:
            raise DatasetError(f"{self.root}/meta/tasks.parquet has no task-string column ('task' or "
                               f"'__index_level_0__'); columns are {cols}")
        files = sorted(glob.glob(os.path.join(meta, "episodes", "*", "*.parquet")))
        if not files:
            raise DatasetError(f"{self.root}/meta/episodes/chunk-*/file-*.parquet is missing; a v3.0 folder lists "
                               f"its episodes there")
        rows = []
        for p in files:
            tab = _read_parquet(p)
            rows += tab.select([c for c in tab.column_names if not c.startswith("stats/")]).to_pylist()  # facts L1.3
        return zip(t["task_index"].to_pylist(), t[tcol].to_pylist()), rows, "meta/episodes"

    def _meta_v2(self):
        tasks, rows = (_read_json(os.path.join(self.root, "meta", f"{n}.jsonl"), f"a v2.1 folder lists its {n} there",
                                  True) for n in ("tasks", "episodes"))
        return ([(_need(r, "task_index", "meta/tasks.jsonl row"), _need(r, "task", "meta/tasks.jsonl row"))
                 for r in tasks], rows, "meta/episodes.jsonl")

    def _path(self, key, **fields):
        """meta/info.json's data_path / video_path template filled with this version's fields -> a path."""
        t = self.info[key]
        try:
            return os.path.join(self.root, t.format(**fields))
        except (AttributeError, KeyError, IndexError, ValueError) as e:   # not text, unknown field, bad format
            raise DatasetError(f"meta/info.json: {key} {t!r} cannot be filled ({type(e).__name__}: {e}); a "
                               f"{self.format} {key} uses the fields {', '.join(fields)}") from None

    def _read_episodes(self, tasks, rows, where):
        tasks = {_whole(i, "a task_index in meta/tasks"): s for i, s in tasks}
        self.tasks = [tasks.get(i) for i in range(max(tasks, default=-1) + 1)]        # task_index order, gaps None
        v3, chunks = self.format == "lerobot-v3.0", _whole(self.info.get("chunks_size", 1000), "chunks_size")
        if chunks < 1:
            raise DatasetError(f"meta/info.json: chunks_size {chunks} is not a positive number of episodes")
        _need(self.info, "data_path", "meta/info.json")
        videos = [k for k in self.cameras if self.features[k]["dtype"] == "video"]
        if videos and self.info.get("video_path") is None:
            raise DatasetError(f"meta/info.json has no 'video_path' but feature {videos[0]} is a video")
        rows.sort(key=lambda r: _int(r, "episode_index", f"{where} row"))
        self.episodes, start = [], 0
        for r in rows:
            e = _int(r, "episode_index", f"{where} row")
            w = f"{where} row of episode {e}"
            n = _int(r, "length", w)
            whole = lambda k, default=None: _whole(r.get(k, default), f"{w}: {k!r}")   # optional fields
            if n < 1:
                raise DatasetError(f"{where}: episode {e} has no frames (length {n}); LeRobot never writes an empty "
                                   f"episode, drop its row and its frames")
            if v3:  # episodes share files: a chunk/file index each, and a window of the camera's mp4
                a, b = r.get("dataset_from_index"), r.get("dataset_to_index")
                if a is not None and b is not None and whole("dataset_to_index") - whole("dataset_from_index") != n:
                    raise DatasetError(f"episode {e}: length {n} but index range [{a}, {b}) in meta/episodes; the "
                                       f"metadata is inconsistent")
                data = self._path("data_path", chunk_index=whole("data/chunk_index", 0),
                                  file_index=whole("data/file_index", 0))
                video = {k: (self._path("video_path", chunk_index=_int(r, f"videos/{k}/chunk_index", w),
                                        file_index=_int(r, f"videos/{k}/file_index", w), video_key=k),
                             _number(r, f"videos/{k}/from_timestamp", w)) for k in videos}
            else:   # one parquet and one mp4 per episode; each v2.1 mp4 starts at t=0 (facts L1.2)
                data = self._path("data_path", episode_chunk=e // chunks, episode_index=e)
                video = {k: (self._path("video_path", episode_chunk=e // chunks, video_key=k, episode_index=e), 0.0)
                         for k in videos}
            # start/stop = row positions in the concatenated data files (= dataset_from/to_index in a complete
            # folder; rows are checked against episode_index/frame_index in _read_frames)
            self.episodes.append(dict(episode_index=e, length=n, start=start, stop=start + n, video=video,
                                      tasks=list(r.get("tasks") or []), data_path=data))
            start += n

    # -- frame table -------------------------------------------------------------------------------------------
    def _read_frames(self):
        pa = _extra("pyarrow")
        image_keys = [k for k in self.cameras if self.features[k]["dtype"] == "image"]
        tables, self._image_src = [], []  # image columns: (file, row offset in file) per global row
        for p in dict.fromkeys(ep["data_path"] for ep in self.episodes):  # in order, each file once
            names = _read_parquet(p, schema=True).names
            missing = [k for k in ("episode_index", "frame_index", "timestamp", *self.vector_keys, *image_keys)
                       if k not in names]
            if missing:
                raise DatasetError(f"{p} has no column {missing[0]!r} although meta/info.json declares it; "
                                   f"the data file and the metadata disagree")
            t = _read_parquet(p, columns=[c for c in names if c not in image_keys])
            self._image_src += [(p, i) for i in range(t.num_rows)]  # PNG bytes are read lazily, a row group at a time
            tables.append(t)
        t = pa.concat_tables(tables, promote_options="default") if len(tables) > 1 else tables[0]
        self.columns = {}
        for c, col in zip(t.column_names, t.columns):
            if pa.types.is_fixed_size_list(col.type):
                flat = col.combine_chunks().flatten().to_numpy(zero_copy_only=False)      # (rows * size,)
                self.columns[c] = flat.reshape(t.num_rows, col.type.list_size)
            elif pa.types.is_list(col.type) or pa.types.is_large_list(col.type):  # variable lists load too (facts L1.1)
                self.columns[c] = np.asarray(col.to_pylist(), dtype=np.float32 if "float" in str(col.type) else None)
            elif pa.types.is_integer(col.type) or pa.types.is_floating(col.type) or pa.types.is_boolean(col.type):
                self.columns[c] = col.to_numpy()
        for k in (k for k in self.vector_keys if self.features[k]["dtype"].startswith(NUMERIC_DTYPES)):
            if k not in self.columns:                   # a declared vector stored as text or another non-number
                raise DatasetError(f"{self.root}: column {k!r} holds {t.schema.field(k).type} values, but "
                                   f"meta/info.json declares {self.features[k]['dtype']} numbers; the data files and "
                                   f"the metadata disagree")
            _check_stored(self.root, k, self.columns[k], self.features[k], "meta/info.json")
        self.num_frames, self.num_episodes = t.num_rows, len(self.episodes)
        total = self.episodes[-1]["stop"] if self.episodes else 0
        if total != self.num_frames:
            raise DatasetError(f"{self.root}: the episodes list {total} frames but the data files hold "
                               f"{self.num_frames}; the metadata and the data disagree")
        # Rows are the episodes back to back; check that and the timestamps (timestamp = frame_index / fps).
        epi, fi, ts = self.columns["episode_index"], self.columns["frame_index"], self.columns["timestamp"]
        for ep in self.episodes:
            a, b = ep["start"], ep["stop"]
            if not (np.all(epi[a:b] == ep["episode_index"]) and np.array_equal(fi[a:b], np.arange(b - a))):
                raise DatasetError(f"{self.root}: rows [{a}, {b}) are not frames 0..{b - a - 1} of episode "
                                   f"{ep['episode_index']}; the data files are out of order or incomplete")
        err = np.abs(ts.astype(np.float64) - fi / self.fps)
        tol = self.tolerance_s + 1e-6 * np.maximum(1.0, np.abs(ts))   # float32 timestamps: allow their rounding
        if np.any(err > tol):
            i = int(np.argmax(err - tol))
            raise TimestampError(f"{self.root}: frame {i} (episode {int(epi[i])}, frame {int(fi[i])}) has timestamp "
                                 f"{float(ts[i]):.6f}s but frame_index/fps = {fi[i] / self.fps:.6f}s, beyond the "
                                 f"tolerance {self.tolerance_s}s; fix the timestamps, or {_JITTER}")

    # -- access ------------------------------------------------------------------------------------------------
    def task_of(self, index):
        ti = self.columns.get("task_index")
        if ti is not None and 0 <= int(ti[index]) < len(self.tasks) and self.tasks[int(ti[index])] is not None:
            return self.tasks[int(ti[index])]
        ep = self.episodes[self.locate(index)[0]]
        return ep["tasks"][0] if ep["tasks"] else ""

    def episode_arrays(self, e):
        """All numeric columns of episode position e -> {name: (T, ...) array}."""
        a, b = self.episodes[e]["start"], self.episodes[e]["stop"]
        return {k: v[a:b] for k, v in self.columns.items()}

    def images(self, key, e, frames):
        """Camera `key`, episode position e, episode frame indices -> uint8 (N, H, W, 3)."""
        ep, frames = self.episodes[e], np.asarray(frames, dtype=np.int64)
        if self.features[key]["dtype"] == "video":
            path, t0 = ep["video"][key]
            return decode_video_frames(path, t0 + self.columns["timestamp"][ep["start"] + frames].astype(np.float64),
                                       self.tolerance_s)
        return np.stack([self._png(*self._image_src[ep["start"] + int(f)], key) for f in frames])

    def _png(self, path, row, key):
        from PIL import Image
        pq = _extra("pyarrow.parquet")
        cache = self.__dict__.setdefault("_rg_cache", {})
        lo, hi, vals = cache.get((path, key), (0, 0, None))
        if not lo <= row < hi:                          # read one row group at a time (PNG bytes can be large)
            pf = pq.ParquetFile(path)
            ends = np.cumsum([pf.metadata.row_group(g).num_rows for g in range(pf.metadata.num_row_groups)])
            g = int(np.searchsorted(ends, row, side="right"))   # the row group holding `row`
            lo, hi = (int(ends[g - 1]) if g else 0), int(ends[g])
            vals = pf.read_row_group(g, columns=[key])[key].to_pylist()
            cache[(path, key)] = (lo, hi, vals)
        v = vals[row - lo]
        b = v.get("bytes") if isinstance(v, dict) else v
        if b is None and isinstance(v, dict) and v.get("path"):
            with open(os.path.join(self.root, v["path"]), "rb") as f:
                b = f.read()
        where = f"{path} row {row} column {key!r}"
        if b is None:
            raise DatasetError(f"{where} holds no image bytes")
        try:
            return np.asarray(Image.open(io.BytesIO(b)).convert("RGB"))
        except Exception as e:
            raise DatasetError(f"cannot decode the image stored at {where} ({type(e).__name__}: {e}); corrupt image "
                               f"bytes") from None


def open_dataset(root, tolerance_s=1e-4):
    """Any dataset folder -> a reader (ToyFolder or LeRobotFolder) with the same access methods."""
    if os.path.exists(os.path.join(root, "index.json")):
        return ToyFolder(root)
    if os.path.exists(os.path.join(root, "meta", "info.json")):
        return LeRobotFolder(root, tolerance_s=tolerance_s)
    if not os.path.isdir(root):
        what = "is not a folder" if os.path.exists(root) else "does not exist"
        raise DatasetError(f"{root} {what}; pass a dataset folder (toy world or LeRobot)")
    raise DatasetError(f"{root} is neither a toy dataset (index.json) nor a LeRobot dataset (meta/info.json)")


def frame_summary(ds, index):
    """The `data.py frame` contract (docs/conventions.md "Command-line contracts"): one raw frame by global index,
    its vectors as stored, its cameras as shapes and mean colours."""
    e, f = ds.locate(index)
    arr = ds.episode_arrays(e)
    out = dict(index=int(index), episode_index=int(ds.episodes[e]["episode_index"]), frame_index=int(f),
               timestamp=float(arr["timestamp"][f]), task=ds.task_of(index))
    out.update({k: arr[k][f].tolist() for k in ds.vector_keys + ["frame_index", "episode_index", "index", "task_index"]
                if k in arr})
    images = {k: ds.images(k, e, [f])[0] for k in ds.cameras}                     # uint8 (H, W, 3) each
    out["cameras"] = {k: {"shape": list(v.shape), "mean_rgb": [round(float(m), 3) for m in v.reshape(-1, 3).mean(0)]}
                      for k, v in images.items()}
    return out


# === 4. Joints -> end-effector poses (robot.py FK), the gripper, finite values =======================================

def so101_joint_order(feat, key):
    """Column order of the six SO-101 joints in a joint feature, from its names (`shoulder_pan.pos`, pre-0.3
    `main_shoulder_pan`, ...); None names -> stored order assumed. Raises if the feature is not SO-101 joints."""
    if list(feat["shape"]) != [6]:
        raise DatasetError(f"feature {key!r} has shape {list(feat['shape'])}; joint datasets must store the six SO-101 "
                           f"joints ({', '.join(SO101_JOINTS)}) in degrees, gripper 0-100")
    names = feat.get("names")
    if isinstance(names, dict):  # old ported datasets: {"motors": [...]}
        names = next(iter(names.values()), None)
    if not isinstance(names, (list, tuple)):
        return list(range(6))
    clean = [n.split(".")[0].replace("main_", "").replace("follower_", "") for n in names]
    try:
        return [clean.index(j) for j in SO101_JOINTS]
    except ValueError:
        raise DatasetError(f"feature {key!r} names {list(names)} are not the SO-101 joints {list(SO101_JOINTS)}; "
                           f"pass an ee6d dataset or rename the features") from None


def binarise_ee6d(x):
    """ee6d (..., 20) -> a float32 copy with the grippers (dims 9 and 19, 1 = closed) binarised at 0.5; dim 19 stays
    0 where the second arm is absent (10:19 zeros)."""
    x = np.array(x, dtype=np.float32)
    x[..., 9] = x[..., 9] > 0.5
    x[..., 19] = (x[..., 19] > 0.5) & np.any(x[..., 10:19] != 0, axis=-1)
    return x


def check_finite(ds, e, arr):
    """Refuse NaN / inf where data enters training, naming the field and the frame (one NaN in a state once gave
    NaN statistics, a NaN loss from step 1 and an all-NaN checkpoint)."""
    for k in (k for k in ("observation.state", "action", "observation.ee6d", "action.ee6d") if k in arr):
        v = np.asarray(arr[k], dtype=np.float64).reshape(len(arr[k]), -1)
        if not np.isfinite(v).all():
            f = int(np.argmin(np.isfinite(v).all(1)))                      # the first frame with one
            raise DatasetError(f"{ds.root}: {k!r} holds a non-finite value ({v[f][~np.isfinite(v[f])][0]}) at episode "
                               f"{ds.episodes[e]['episode_index']}, frame {f}; repair or drop that episode "
                               f"(training refuses NaN/inf data)")


def episode_ee6d(ds, e, gripper_threshold):
    """(proprio source, action source) ee6d (T, 20) float32 of episode position e, gripper binarised.

    Toy folders and our LeRobot exports carry `observation.ee6d` / `action.ee6d` (20-D, gripper 1 = closed), used as
    stored. Joint datasets (`observation.state`, `action`: six SO-101 joints as LeRobot >= 0.4 stores them) go
    through robot.fk (base_link -> gripper_frame_link) with the calibration convention of facts S2.5/S3: q_urdf_rad =
    deg2rad(q_lerobot_deg), no sign or offset; the second arm (10:20) is zeros (docs/conventions.md "Actions"). A
    20-D `action` is taken as ee6d already."""
    arr = ds.episode_arrays(e)
    check_finite(ds, e, arr)
    if "observation.ee6d" in ds.vector_keys and "action.ee6d" in ds.vector_keys:   # declared: in every episode
        return binarise_ee6d(arr["observation.ee6d"]), binarise_ee6d(arr["action.ee6d"])
    keys = ("observation.state", "action")
    for k in keys:
        if k not in arr:
            raise DatasetError(f"{ds.root}: feature {k!r} is missing; a training dataset needs the robot state "
                               f"and the action (SO-101 joints or ee6d)")
    if all(list(ds.features[k]["shape"]) == [20] for k in keys):
        return tuple(arr[k].astype(np.float32) for k in keys)
    from robot import fk, pose_to_ee6d
    out = np.zeros((2, len(arr["action"]), 20), dtype=np.float32)              # (state, action), T, 20
    for i, k in enumerate(keys):
        j = arr[k][:, so101_joint_order(ds.features[k], k)].astype(np.float64)  # (T, 6) degrees + gripper 0..100
        # LeRobot SO-101 gripper: 0 = closed, 100 = open (facts S2.5), so closed is below the threshold
        out[i, :, :10] = pose_to_ee6d(fk(np.deg2rad(j[:, :5])), (j[:, 5] < gripper_threshold).astype(np.float64))
    return out[0], out[1]


def gripper_middle(ds):
    """Middle of the recorded gripper range (stats.json min/max when present, else the frame table)."""
    if "observation.ee6d" in ds.features or list(ds.features.get("observation.state", {}).get("shape", [])) != [6]:
        return 0.5
    col = so101_joint_order(ds.features["observation.state"], "observation.state")[5]
    st = (ds.stats or {}).get("observation.state", {})
    if "min" in st and "max" in st:
        return 0.5 * (float(np.asarray(st["min"])[col]) + float(np.asarray(st["max"])[col]))
    v = ds.columns["observation.state"][:, col]
    return 0.5 * (float(v.min()) + float(v.max()))


# === 5. The training view: 7.5 Hz samples, 30-step chunks, normalised proprio, images, tokens, loaders ===============

@dataclass
class DataConfig:
    fps: float = 7.5                 # thesis §7: datasets resampled and stored at 7.5 Hz
    chunk: int = 30                  # 30 actions = 4 s at 7.5 Hz (X-VLA action horizon, thesis §7)
    image_size: int = 224            # model input S (224 at the full preset, docs/conventions.md "Views")
    max_len: int = 50                # instruction tokens (input_ids (B, 50), batch dict above)
    num_views: int = 3               # image slots (the model's num_views): primary, wrist, then zeros
    domain_id: int = 0               # X-VLA soft-prompt slot for this robot (facts L2.5)
    val_fraction: float = 0.1        # held-out episodes (thesis §8.1 validates on held-out episodes)
    seed: int = 0
    batch_size: int = 64             # thesis §7.2 batch 64
    num_workers: int = -1            # -1: cores - 1 (one core stays with the training loop), at most 4
    std_floor: float = 1e-2          # DEPARTURE: floor on proprio std (LeRobot adds 1e-8), see module docstring
    gripper_threshold: float = None  # in stored units; None = middle of the recorded range
    primary_camera: str = None       # camera feature for slot 0; None = guessed (front/top/up/image/...)
    wrist_camera: str = None         # camera feature for slot 1; None = guessed (wrist/hand/image2)
    tolerance_s: float = 1e-4        # video timestamp tolerance (LeRobot's default, facts L1.4)

    @staticmethod
    def preset(name):
        presets = {"full": DataConfig(),      # tiny: CPU teaching scale, image size of the tiny model preset
                   "tiny": DataConfig(image_size=64, max_len=20, num_views=2, batch_size=8, num_workers=0)}
        if name not in presets:
            raise ValueError(f"unknown data preset {name!r}; use 'full' or 'tiny'")
        return presets[name]


PRIMARY_HINTS = ("front", "primary", "top", "up", "image", "high", "main", "side", "laptop", "phone")
WRIST_HINTS = ("wrist", "hand", "gripper", "image2")


def pick_cameras(cameras, primary=None, wrist=None):
    """Camera feature keys -> (primary key, wrist key or None). Explicit names win; else by name hints."""
    for k in (primary, wrist):
        if k is not None and k not in cameras:
            raise DatasetError(f"camera {k!r} is not in the dataset; its cameras are {cameras}")
    short = {k: k.split(".")[-1].lower() for k in cameras}
    if wrist is None:
        match = lambda h, s: s == h if h == "image2" else h in s
        wrist = next((k for h in WRIST_HINTS for k in cameras if k != primary and match(h, short[k])), None)
    if primary is None:
        rest = [k for k in cameras if k != wrist]
        primary = next((k for h in PRIMARY_HINTS for k in rest if h in short[k]), rest[0] if rest else None)
    if primary is None:
        raise DatasetError(f"the dataset has no usable primary camera (cameras: {cameras}); pass --primary-camera")
    return primary, wrist


def resample_indices(n_frames, src_fps, dst_fps):
    """Source frame of each dst_fps sample of an n_frames episode: round(k * src/dst) for every k that fits."""
    r = src_fps / dst_fps
    k = np.arange(int(np.floor((n_frames - 1) / r + 1e-9)) + 1)
    return np.minimum(np.round(k * r).astype(np.int64), n_frames - 1)


def chunk_indices(n_frames, src_fps, dst_fps, chunk):
    """-> (idx, is_pad), both (N samples, chunk): the source frames of every sample's future poses. Step j of sample k
    is the pose j / dst_fps seconds later; past the episode end the index is clamped to the last frame, so the chunk
    repeats the last pose (as LeRobot's delta_timestamps padding does, facts L1.5)."""
    k = np.arange(len(resample_indices(n_frames, src_fps, dst_fps)))[:, None] + np.arange(chunk)[None]
    raw = np.round(k * src_fps / dst_fps).astype(np.int64)
    return np.minimum(raw, n_frames - 1), raw > n_frames - 1


def split_episodes(n, val_fraction, seed=0):
    """Episode positions -> (train, val), a seeded shuffle by episode (never by frame)."""
    perm = np.random.default_rng(seed).permutation(n)
    n_val = 0 if n < 2 or val_fraction <= 0 else max(1, int(round(val_fraction * n)))
    return sorted(perm[n_val:].tolist()), sorted(perm[:n_val].tolist())


def proprio_stats(proprio, std_floor=1e-2):
    """Training statistics (thesis §7.2: mean-based normalisation of the proprioceptive state) as a plain dict that
    goes into the checkpoint's config.json."""
    p = np.asarray(proprio, dtype=np.float64)
    return check_stats({"proprio_mean": p.mean(0).tolist(), "proprio_std": np.maximum(p.std(0), std_floor).tolist()})


def check_stats(stats, where="the training episodes"):
    """Normalisation statistics must be finite, with std > 0 (else every normalised proprio is NaN/inf)."""
    m, sd = (np.asarray(stats[k], dtype=np.float64) for k in ("proprio_mean", "proprio_std"))
    if not (np.isfinite(m).all() and np.isfinite(sd).all() and (sd > 0).all()):
        raise DatasetError(f"proprio statistics from {where} are not finite and positive (mean {m.tolist()}, std "
                           f"{sd.tolist()}); the data or the checkpoint's config.json is corrupt")
    return stats


def normalize_proprio(x, stats):
    return (x - np.float32(stats["proprio_mean"])) / np.float32(stats["proprio_std"])


def unnormalize_proprio(x, stats):
    return x * np.float32(stats["proprio_std"]) + np.float32(stats["proprio_mean"])


def prepare_proprio(state_ee6d, stats):
    """A live ee6d state (..., 20) (sim.World.observe()['state_ee6d'], or FK of a real arm's joints) -> the
    normalised proprio the policy was trained on (grippers binarised as in TrainView)."""
    return normalize_proprio(binarise_ee6d(state_ee6d), stats)


class TrainView:
    """Training samples of a dataset folder (a torch-style map dataset; items are dicts, see the batch dict).

    ds: a reader (open_dataset) or a path; episodes: positions to use (None = all); stats: proprio statistics (None =
    computed from these episodes, i.e. pass the training split's stats to the validation view); tokenizer: anything
    with encode_batch(texts, max_len) (None = model.py's WordTokenizer)."""

    def __init__(self, ds, cfg=None, episodes=None, stats=None, tokenizer=None):
        self.cfg = cfg = cfg or DataConfig()
        assert cfg.num_views >= 2, f"the views are primary and wrist: num_views {cfg.num_views} < 2"
        self.ds = open_dataset(ds, tolerance_s=cfg.tolerance_s) if isinstance(ds, str) else ds
        self.episodes = list(range(self.ds.num_episodes)) if episodes is None else list(episodes)
        if not self.episodes:
            raise DatasetError(f"{self.ds.root}: no episodes selected (the split left none); use more episodes or "
                               f"--val-fraction 0")
        self.primary, self.wrist = pick_cameras(self.ds.cameras, cfg.primary_camera, cfg.wrist_camera)
        self.gripper_threshold = cfg.gripper_threshold if cfg.gripper_threshold is not None else gripper_middle(self.ds)
        self.tokenizer, self._tokens = tokenizer, {}
        self.with_images = True          # False: items without "images" (train.py --z-store holds every frame's Z)
        self.proprio, self.action, self.src, self.chunk_src, self.is_pad, self.index = {}, {}, {}, {}, {}, []
        for e in self.episodes:
            s, a = episode_ee6d(self.ds, e, self.gripper_threshold)               # (T, 20) each
            src = resample_indices(len(s), self.ds.fps, cfg.fps)                     # (N,)
            self.chunk_src[e], self.is_pad[e] = chunk_indices(len(s), self.ds.fps, cfg.fps, cfg.chunk)   # (N, C)
            self.proprio[e], self.action[e], self.src[e] = s[src], a, src
            self.index += [(e, k) for k in range(len(src))]
        self.stats = check_stats(stats, "the given config") if stats is not None else proprio_stats(
            np.concatenate([self.proprio[e] for e in self.episodes]), cfg.std_floor)

    def oversample_start(self, frames, repeat):
        """Draw the samples of the first `frames` frames (cfg.fps) of every episode `repeat` times as often. Our
        addition for the multicolour task (the thesis does not do it): only chunks that start before the arm leaves
        the shared ready pose depend on the colour word (~20 of ~100 frames per demonstration), and a tiny policy
        trained on the plain mix bound the word for some colour pairs and not others."""
        frames, repeat = int(frames), int(repeat)
        if frames < 0 or repeat < 1:
            raise ValueError(f"oversampling needs frames >= 0 and repeat >= 1, got {frames} and {repeat}")
        early = [(e, k) for (e, k) in self.index if k < frames]
        self.index = self.index + early * (repeat - 1)
        return len(early)

    def __len__(self):
        return len(self.index)

    def config_dict(self):
        """Everything inference needs to reproduce this view; goes into the checkpoint's config.json."""
        return dict(self.stats, fps=self.cfg.fps, chunk=self.cfg.chunk, image_size=self.cfg.image_size,
                    max_len=self.cfg.max_len, domain_id=self.cfg.domain_id, gripper_threshold=self.gripper_threshold,
                    primary_camera=self.primary, wrist_camera=self.wrist, source_fps=self.ds.fps,
                    source_format=self.ds.format)

    def _ids(self, text):
        if text not in self._tokens:
            if self.tokenizer is None:
                from machinery.tokenizers import WordTokenizer
                self.tokenizer = WordTokenizer()
            ids = self.tokenizer.encode_batch([text], max_len=self.cfg.max_len)[0]
            assert ids.shape == (self.cfg.max_len,), ids.shape
            self._tokens[text] = ids.long()
        return self._tokens[text]

    def __getitem__(self, i):
        import torch
        from machinery.images import preprocess_images
        e, k = self.index[i]
        f, S, ep = int(self.src[e][k]), self.cfg.image_size, self.ds.episodes[e]   # f: source frame of this sample
        V = self.cfg.num_views
        images = torch.zeros(V, 3, S, S) if self.with_images else None     # (V, 3, S, S) slots 2.. stay zeros
        for v, cam in enumerate((self.primary, self.wrist) if self.with_images else ()):
            if cam is not None:
                images[v] = preprocess_images(torch.as_tensor(np.ascontiguousarray(self.ds.images(cam, e, [f]))), S)[0]
        task = self.ds.task_of(ep["start"] + f)
        item = {
            "images": images, "image_mask": torch.tensor([True, self.wrist is not None] + [False] * (V - 2)),
            "input_ids": self._ids(task),                                  # (L,)
            "domain_id": torch.tensor(self.cfg.domain_id, dtype=torch.long),
            "proprio": torch.from_numpy(normalize_proprio(self.proprio[e][k], self.stats)).float(),  # (20,)
            "action": torch.from_numpy(self.action[e][self.chunk_src[e][k]]).float(),                # (C, 20)
            "action_is_pad": torch.from_numpy(self.is_pad[e][k]),
            "episode_index": torch.tensor(int(ep["episode_index"]), dtype=torch.long),
            "frame_index": torch.tensor(f, dtype=torch.long), "task": task}
        for name, v in (self.ds.annotations(e, [f]) if hasattr(self.ds, "annotations") else {}).items():
            item[name] = torch.from_numpy(np.asarray(v[0], np.int64 if name == "segmentation" else None))
        return item if images is not None else {k: v for k, v in item.items() if k != "images"}


def _worker_init(_):
    import torch
    torch.set_num_threads(1)  # workers resize/normalise one item at a time; threads would fight the trainer


def make_loaders(root, cfg=None, tokenizer=None, stats=None):
    """Dataset folder -> (train DataLoader, val DataLoader or None, config dict for config.json), split by episode;
    proprio statistics from the training episodes unless `stats` is given (a checkpoint being resumed or adapted)."""
    import torch
    cfg = cfg or DataConfig()
    ds = open_dataset(root, tolerance_s=cfg.tolerance_s)
    if hasattr(ds, "load_all"):
        ds.load_all()  # toy folders: load once before the workers fork (pages shared copy-on-write)
    tr_eps, va_eps = split_episodes(ds.num_episodes, cfg.val_fraction, cfg.seed)
    train = TrainView(ds, cfg, tr_eps, stats=stats, tokenizer=tokenizer)
    val = TrainView(ds, cfg, va_eps, stats=train.stats, tokenizer=train.tokenizer) if va_eps else None
    nw = max(0, min(4, (os.cpu_count() or 1) - 1)) if cfg.num_workers < 0 else cfg.num_workers  # DataConfig
    kw = dict(batch_size=cfg.batch_size, num_workers=nw, worker_init_fn=_worker_init if nw else None,
              persistent_workers=nw > 0, prefetch_factor=4 if nw else None)
    g = torch.Generator().manual_seed(cfg.seed)
    tl = torch.utils.data.DataLoader(train, shuffle=True, drop_last=len(train) >= cfg.batch_size, generator=g, **kw)
    vl = torch.utils.data.DataLoader(val, shuffle=False, **kw) if val is not None else None
    return tl, vl, dict(train.config_dict(), train_episodes=[int(ds.episodes[e]["episode_index"]) for e in tr_eps],
                        val_episodes=[int(ds.episodes[e]["episode_index"]) for e in va_eps])


# === 6. Side branches: LeRobot v3.0 export (layout: facts L1.3, L1.6), contact sheet =================================

def encode_video(path, frames, fps, codec=None):
    """uint8 (N, H, W, 3) -> mp4 at `fps`, one continuous stream. LeRobot's encoder defaults (facts L1.4): AV1
    (libsvtav1) yuv420p, g=2 (a key frame every 2 frames, cheap seeking), crf 30, preset 12; h264 as fallback."""
    av = _extra("av")
    from fractions import Fraction
    os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its banner to stderr otherwise
    rate, (H, W) = Fraction(fps).limit_denominator(1000), frames.shape[1:3]
    for name, opts in ((codec, {}), ("libsvtav1", {"crf": "30", "g": "2", "preset": "12"}),
                       ("libx264", {"crf": "23", "g": "2"})):
        if name is None or name not in av.codecs_available:
            continue
        try:
            with av.open(path, "w") as c:
                s = c.add_stream(name, rate=rate)
                s.width, s.height, s.pix_fmt, s.options = W, H, "yuv420p", opts
                for i, img in enumerate(frames):
                    fr = av.VideoFrame.from_ndarray(np.ascontiguousarray(img), format="rgb24")
                    fr = fr.reformat(format="yuv420p", threads=1)  # no swscale pool left behind (see decode)
                    fr.pts, fr.time_base = i, 1 / rate
                    c.mux(s.encode(fr))
                c.mux(s.encode())                                   # flush the encoder
            return {"libsvtav1": "av1", "libx264": "h264"}.get(name, name)
        except Exception:  # e.g. a frame size the encoder refuses: try the next codec
            continue
    raise RuntimeError(f"no usable video encoder for {W}x{H} frames (tried {codec}, libsvtav1, libx264)")


def _feature_stats(x):
    x = np.asarray(x, dtype=np.float64).reshape(len(x), -1)  # [1] features -> lists of one number (facts L1.1)
    q = {f"q{int(p * 100):02d}": np.quantile(x, p, axis=0).tolist() for p in (0.01, 0.10, 0.50, 0.90, 0.99)}
    return dict(min=x.min(0).tolist(), max=x.max(0).tolist(), mean=x.mean(0).tolist(), std=x.std(0).tolist(),
                count=[len(x)], **q)


def write_lerobot(src, out, codec=None):
    """Save a dataset (a toy folder or any reader) as a LeRobot v3.0 folder: one data parquet, one mp4 per camera
    holding all episodes back to back, meta/{info.json, stats.json, tasks.parquet, episodes/...}. Written into a
    temporary folder and renamed into place; refuses to overwrite an existing `out`."""
    pa, pq = _extra("pyarrow"), _extra("pyarrow.parquet")
    ds = open_dataset(src) if isinstance(src, str) else src
    if os.path.exists(out):
        raise DatasetError(f"{out} already exists; choose a new --write-lerobot folder (nothing was overwritten)")
    tmp = out.rstrip("/") + ".tmp-write"
    shutil.rmtree(tmp, ignore_errors=True)

    def path(*parts):                                       # a file in the temporary folder, its folder made
        os.makedirs(os.path.join(tmp, *parts[:-1]), exist_ok=True)
        return os.path.join(tmp, *parts)

    tasks, vec = [t for t in ds.tasks if t is not None], ds.vector_keys
    cols, ep_rows = {k: [] for k in vec + list(DEFAULT_FEATURES)}, []
    for e, ep in enumerate(ds.episodes):
        arr, n, f = ds.episode_arrays(e), ep["length"], np.arange(ep["length"])
        for k in vec:
            cols[k].append(np.asarray(arr[k], dtype=np.float32).reshape(n, -1))
        task_of = [ds.task_of(ep["start"] + i) for i in f]
        for k, v in (("timestamp", (f / ds.fps).astype(np.float32)), ("frame_index", f),
                     ("episode_index", np.full(n, e)), ("index", ep["start"] + f),
                     ("task_index", np.array([tasks.index(t) for t in task_of]))):
            cols[k].append(v if k == "timestamp" else v.astype(np.int64))
        video = {f"videos/{k}/{c}": v for k in ds.cameras for c, v in (
            ("chunk_index", 0), ("file_index", 0), ("from_timestamp", ep["start"] / ds.fps),
            ("to_timestamp", ep["stop"] / ds.fps))}                # all episodes back to back in one mp4
        ep_rows.append({"episode_index": e, "tasks": sorted(set(task_of)), "length": n, "data/chunk_index": 0,
                        "data/file_index": 0, "dataset_from_index": ep["start"], "dataset_to_index": ep["stop"],
                        "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0, **video})
    cols = {k: np.concatenate(v) for k, v in cols.items()}
    table = {k: pa.FixedSizeListArray.from_arrays(pa.array(cols[k].reshape(-1)), cols[k].shape[1]) for k in vec}
    hf = {k: {"feature": {"dtype": "float32", "_type": "Value"}, "length": cols[k].shape[1], "_type": "List"}
          for k in vec}
    table.update({k: pa.array(cols[k]) for k in DEFAULT_FEATURES})
    hf.update({k: {"dtype": str(cols[k].dtype), "_type": "Value"} for k in DEFAULT_FEATURES})
    meta = {b"huggingface": json.dumps({"info": {"features": hf}}).encode()}  # what `datasets` writes (facts L1.1)
    pq.write_table(pa.table(table).replace_schema_metadata(meta), path("data", "chunk-000", "file-000.parquet"),
                   compression="snappy")
    features = {**{k: dict(ds.features[k]) for k in vec}, **INDEX_FEATURES}
    stats = {k: _feature_stats(v) for k, v in cols.items()}
    for k in ds.cameras:
        frames = np.concatenate([ds.images(k, e, np.arange(ep["length"])) for e, ep in enumerate(ds.episodes)])
        name = encode_video(path("videos", k, "chunk-000", "file-000.mp4"), frames, ds.fps, codec)
        H, W = frames.shape[1:3]
        features[k] = {"dtype": "video", "shape": [H, W, 3], "names": ["height", "width", "channels"],
                       "info": {"video.height": H, "video.width": W, "video.codec": name, "video.pix_fmt": "yuv420p",
                                "video.is_depth_map": False, "video.fps": ds.fps, "video.channels": 3,
                                "has_audio": False}}
        sub = frames[:: max(1, len(frames) // 100)]                # camera stats in [0,1], shape (3,1,1)
        rgb = sub.reshape(-1, 3).astype(np.float64) / 255.0
        stats[k] = dict({s: [[[float(v)]] for v in getattr(np, s)(rgb, 0)] for s in ("min", "max", "mean", "std")},
                        count=[len(sub)])
    pq.write_table(pa.Table.from_pylist(ep_rows), path("meta", "episodes", "chunk-000", "file-000.parquet"))
    pandas_meta = {"index_columns": ["task"], "column_indexes": [], "columns": [  # LeRobot's task index (facts L1.3)
        {"name": c, "field_name": c, "pandas_type": p, "numpy_type": t, "metadata": None}
        for c, p, t in (("task_index", "int64", "int64"), ("task", "unicode", "object"))]}
    tt = pa.table({"task_index": pa.array(np.arange(len(tasks), dtype=np.int64)), "task": pa.array(tasks, pa.string())})
    pq.write_table(tt.replace_schema_metadata({b"pandas": json.dumps(pandas_meta).encode()}),
                   path("meta", "tasks.parquet"))
    _write_json(stats, path("meta", "stats.json"))
    _write_json({"codebase_version": "v3.0", "robot_type": ds.info.get("robot_type") or "so101_follower",
                 "total_episodes": len(ds.episodes), "total_frames": ds.num_frames, "total_tasks": len(tasks),
                 "chunks_size": 1000, "data_files_size_in_mb": 100, "video_files_size_in_mb": 200, "fps": ds.fps,
                 "splits": {"train": f"0:{len(ds.episodes)}"},
                 "data_path": "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                 "video_path": "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
                 "features": features}, path("meta", "info.json"))
    os.replace(tmp, out)
    return out


DATASET_PARTS = ("index.json", "episodes", "meta", "data", "videos")   # a toy / LeRobot folder's own files


def show(root, out=None, n_episodes=4, n_frames=8, force=False):
    """PNG contact sheet: one row per episode (evenly picked), n_frames evenly spaced columns, each cell the primary
    view above the wrist view; the annotated target (cube / corner) as a red cross when the dataset has one. `out`
    (default DIR/contact_sheet.png) keeps the one output rule: never a file of the dataset, a non-PNG only with
    `force`."""
    from PIL import Image, ImageDraw
    from machinery.cli import is_png
    from machinery.files import check_output_path, write_atomic
    out = out or os.path.join(root, "contact_sheet.png")
    check_output_path("--out", out, "a PNG image", is_png, force, [os.path.join(root, f) for f in DATASET_PARTS])
    ds = open_dataset(root)
    primary, wrist = pick_cameras(ds.cameras)
    eps = np.unique(np.linspace(0, ds.num_episodes - 1, min(n_episodes, ds.num_episodes)).round().astype(int))
    cell, row_h = 128, 2 * 128 + 14
    sheet = Image.new("RGB", (n_frames * cell, len(eps) * row_h), (255, 255, 255))
    for r, e in enumerate(eps):
        ep = ds.episodes[e]
        fr = np.unique(np.linspace(0, ep["length"] - 1, n_frames).round().astype(int))
        ImageDraw.Draw(sheet).text((2, r * row_h), f"episode {ep['episode_index']}: {ds.task_of(ep['start'])}"[:120],
                                   fill=(0, 0, 0))
        ann = ds.annotations(e, fr) if hasattr(ds, "annotations") else {}
        for c, (img, f) in enumerate(zip(ds.images(primary, e, fr), fr)):
            im = Image.fromarray(img).resize((cell, cell), Image.NEAREST)
            if "target_px" in ann and np.all(np.isfinite(ann["target_px"][c])):
                x, y = ann["target_px"][c] * (cell / img.shape[1], cell / img.shape[0])
                ImageDraw.Draw(im).line([(x - 4, y), (x + 4, y)], fill=(255, 0, 0))
                ImageDraw.Draw(im).line([(x, y - 4), (x, y + 4)], fill=(255, 0, 0))
            sheet.paste(im, (c * cell, r * row_h + 14))
            if wrist:
                sheet.paste(Image.fromarray(ds.images(wrist, e, [f])[0]).resize((cell, cell), Image.NEAREST),
                            (c * cell, r * row_h + 14 + cell))
    buf = io.BytesIO()
    sheet.save(buf, format="PNG")
    write_atomic(out, buf.getvalue())
    return out


# === Command line ====================================================================================================

def _positive(kind, lo, hi=None):
    def parse(text):
        try:
            v = kind(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number")
        if not v >= lo:
            raise argparse.ArgumentTypeError(f"{text} is below the minimum {lo}")
        if hi is not None and v > hi:
            raise argparse.ArgumentTypeError(f"{text} is above the maximum {hi:,}")
        return v
    return parse


MAX_EPISODES = 100_000   # Table 1's largest task has 196 demonstrations; a typo's 1e12 would run for ever


def generate_settings(a):
    """`generate`'s flags -> (episodes, ToyConfig): the preset's, at tiny recipe.py's episodes and counterparts for
    the task (the data behind the README's Results), each flag given overriding them."""
    tiny = recipe.DATA.get(a.task, {}) if a.preset == "tiny" else {}
    counterparts = tiny.get("counterparts", False) if a.counterparts is None else a.counterparts
    cfg = replace(ToyConfig.preset(a.preset), seed=a.seed, keep_failures=a.keep_failures, counterparts=counterparts)
    cfg.scale, cfg.image_size = a.scale or cfg.scale, a.image_size or cfg.image_size   # both > 0 when given
    return a.episodes or (None if a.scale else tiny.get("episodes")), cfg


def run_generate(a):
    episodes, cfg = generate_settings(a)
    if a.write_lerobot and os.path.exists(a.write_lerobot):  # check before hours of generation, not after
        raise DatasetError(f"{a.write_lerobot} already exists; choose a new --write-lerobot folder")
    parent = os.path.abspath(a.out)
    while not os.path.exists(parent):                        # the nearest existing path: a folder, or a file
        parent = os.path.dirname(parent)
    if not os.path.isdir(parent):
        raise DatasetError(f"--out {a.out}: {parent} is a file, not a folder; choose a new or empty folder (nothing "
                           f"was changed)")
    if os.path.isdir(a.out) and os.listdir(a.out) and not os.path.exists(os.path.join(a.out, "index.json")):
        raise DatasetError(f"{a.out} is a non-empty folder that is not a toy dataset; choose a new or empty --out "
                           f"(nothing was changed)")
    out = generate(a.task, a.out, episodes, cfg, progress=not a.no_progress)
    d = open_dataset(out).describe()
    print(f"{out}: {d['episodes']} episodes, {d['frames']} frames at {d['fps']:g} Hz")
    if a.write_lerobot:
        print(f"{write_lerobot(out, a.write_lerobot)}: LeRobot v3.0")


def main(argv=None):
    from machinery.cli import OneLineParser                 # a bad flag: one line, exit code 2
    ap = OneLineParser(prog="data.py", description="datasets: toy world, LeRobot v2.1/v3.0 folders, training batches")
    sub = ap.add_subparsers(dest="cmd", required=True)
    tol = dict(type=_positive(float, 1e-9), default=1e-4, help="timestamp tolerance (LeRobot default 1e-4 s)")
    p = sub.add_parser("generate", help="record toy-world expert demonstrations")
    p.add_argument("--task", required=True, help="one of the four thesis tasks (sim.TASKS)")
    p.add_argument("--out", required=True, help="output folder (a partial folder of the same task is resumed)")
    p.add_argument("--preset", default="tiny", choices=["tiny", "small", "full"],
                   help="tiny: recipe.py's episodes per task (the README's Results) at 64 px, small: 25%% of Table "
                   "1's at 128 px, full: 100%% at 224 px")
    p.add_argument("--episodes", type=_positive(int, 1, MAX_EPISODES), default=None,
                   help="exact episode count (overrides --scale; at most 100,000)")
    p.add_argument("--scale", type=_positive(float, 1e-6), default=None, help="fraction of Table 1's episode count")
    p.add_argument("--image-size", type=_positive(int, 16), default=None, help="render size in pixels (square)")
    p.add_argument("--seed", type=_positive(int, 0), default=0, help="base seed; episode i uses seed*100000+i")
    p.add_argument("--keep-failures", action="store_true", help="keep demonstrations the expert failed")
    p.add_argument("--counterparts", action=argparse.BooleanOptionalAction, default=None,
                   help="multicolour: each scene twice, naming each cube once; the colour word is the only side cue "
                   "(default: recipe.py's at --preset tiny, on for the multicolour task; else off)")
    p.add_argument("--write-lerobot", default=None, metavar="DIR", help="also save as a LeRobot v3.0 folder")
    p.add_argument("--no-progress", action="store_true", help="no tqdm bar")
    for name, what in (("info", "describe a dataset folder"), ("frame", "show one raw frame by its global index")):
        p = sub.add_parser(name, help=what)
        p.add_argument("dir")
        if name == "frame":
            p.add_argument("index", type=int)
        p.add_argument("--json", action="store_true", help="machine-readable output (contract: docs/conventions.md)")
        p.add_argument("--tolerance-s", **tol)
    p = sub.add_parser("show", help="write a PNG contact sheet of a dataset")
    p.add_argument("dir")
    p.add_argument("--out", default=None, help="PNG path (default DIR/contact_sheet.png; never a dataset file)")
    p.add_argument("--force", action="store_true", help="replace an --out that is not a PNG")
    p.add_argument("--episodes", type=_positive(int, 1, MAX_EPISODES), default=4, help="how many episodes (rows)")
    p.add_argument("--frames", type=_positive(int, 1), default=8, help="frames per episode (columns)")
    p = sub.add_parser("batch", help="build one training batch and print its shapes")
    p.add_argument("dir")
    p.add_argument("--preset", default="tiny", choices=["tiny", "full"], help="data preset (image size, batch)")
    p.add_argument("--batch-size", type=_positive(int, 1), default=None, help="override the preset's batch size")
    p.add_argument("--num-workers", type=_positive(int, 0), default=0, help="DataLoader workers (0: main process)")
    p.add_argument("--primary-camera", default=None, help="camera feature for slot 0 (default: guessed from names)")
    p.add_argument("--wrist-camera", default=None, help="camera feature for slot 1 (default: guessed from names)")
    p.add_argument("--tolerance-s", **tol)
    a = ap.parse_args(argv)
    try:
        if a.cmd == "generate":
            run_generate(a)
        elif a.cmd == "info":
            d = open_dataset(a.dir, tolerance_s=a.tolerance_s).describe()
            if a.json:
                print(json.dumps(d, indent=1))
            else:
                print(f"{d['format']}  episodes {d['episodes']}  frames {d['frames']}  fps {d['fps']:g}  "
                      f"robot {d.get('robot_type')}")
                print("\n".join([f"  task {i}: {t}" for i, t in enumerate(d["tasks"])] +
                                [f"  {k:32s} {s}" for k, s in d["features"].items()]))
        elif a.cmd == "frame":
            d = frame_summary(open_dataset(a.dir, tolerance_s=a.tolerance_s), a.index)
            # NaN is not JSON: a non-finite stored value prints as null
            print(json.dumps(json_safe(d), indent=1, allow_nan=False) if a.json else
                  "\n".join(f"{k}: {v}" for k, v in d.items()))
        elif a.cmd == "show":
            print(show(a.dir, a.out, a.episodes, a.frames, a.force))
        elif a.cmd == "batch":
            cfg = DataConfig.preset(a.preset)
            cfg.num_workers, cfg.batch_size = a.num_workers, a.batch_size or cfg.batch_size
            cfg.primary_camera, cfg.wrist_camera, cfg.tolerance_s = a.primary_camera, a.wrist_camera, a.tolerance_s
            tl, vl, conf = make_loaders(a.dir, cfg)
            for k, v in next(iter(tl)).items():
                shape = tuple(v.shape) if hasattr(v, "shape") else type(v).__name__
                print(f"{k:16s} {shape} {getattr(v, 'dtype', '')}")
            print(f"train samples {len(tl.dataset)}  val samples {len(vl.dataset) if vl else 0}  "
                  f"proprio mean[:3] {np.round(conf['proprio_mean'][:3], 4).tolist()}")
    except BrokenPipeError:
        raise                                               # the reader left: cli() stops quietly
    except (DatasetError, ImportError, IndexError, ValueError, OSError) as e:   # OSError: e.g. permission denied
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


def cli(argv=None):
    """`python data.py ...`: main() through the project's one command-line handler (machinery/cli_guard.py): Ctrl-C
    one line, exit 130; a reader that went away (`python data.py info DIR | head -1`) no words, exit 141. main()
    itself lets both through to a caller in the same process."""
    from machinery.cli_guard import cli as guarded
    return guarded(main, "data.py", argv)


if __name__ == "__main__":
    sys.exit(cli())
