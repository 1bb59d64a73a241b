"""Machinery, not the thesis: train.py --z-store, a frozen VLM's tokens (Z, U) of every frame of a dataset, computed
once and kept in one file that every later run with the same VLM weights and the same data reads instead.

Why: --cache-z keeps each frame's Z, U in memory after its first batch, but a 1000-step run at batch 16 draws
16,000 samples from ~7,100 frames, so ~90 % of its batches still hold a frame not yet seen and run the VLM; the
study's seven frozen-VLM runs of one seed and task (recipe.STUDY_EXPLICIT: every fused run, the four controls and
control4k, all from the same stage-1 checkpoint on the same data) each paid that again. With the store, the first
of them computes every frame once (in batches of 64) and the others only read it; their items then skip the frames.

Exact: the VLM is frozen and in eval mode, a sample's inputs are a function of its (episode, frame) (no
augmentation), and on the CPU build measured a sample's tokens were bitwise the same in any batch size
(tests/test_train.py compares a run's weights with and without the store; in the study at 44ba446 every
checkpoint of an unchanged recipe equalled the run before it bit for bit). The file holds a key: a hash of the VLM's
weights, the data folder's files (name, size, modification time), the view settings and the instruction tokens. A
store with another key is rebuilt; concurrent runs take turns through machinery.files.folder_lock (a flock on the
store's folder; a no-op without fcntl).
"""
import hashlib
import json
import os

import torch

from machinery.files import check_output_path, folder_lock
from machinery.safetensors_io import SafetensorsError, load_safetensors, save_safetensors

FORMAT = "xvla-z-store"
CHUNK = 64                                                   # frames per VLM forward while building


def check_z_store(args):
    """One line before anything is read or written: the store needs the in-memory cache, and is an output file."""
    if args.z_store is None:
        return
    if not args.cache_z:
        raise ValueError(f"--z-store {args.z_store}: needs --cache-z (the store fills the frozen VLM's token cache)")
    check_output_path("--z-store", args.z_store, inputs=[args.init if args.init != "scratch" else None, args.data,
                                                         args.out])


def store_key(vlm, views):
    """sha256 of what a frame's Z depends on besides its (episode, frame): VLM weights, data files, view settings,
    instruction tokens."""
    h = hashlib.sha256()
    for name, t in sorted(vlm.state_dict().items()):
        h.update(name.encode())
        h.update(t.detach().to("cpu").contiguous().view(-1).view(torch.uint8).numpy().tobytes())
    for v in views:
        root = os.path.realpath(v.ds.root)
        stats = {os.path.relpath(os.path.join(d, f), root): os.stat(os.path.join(d, f)) for d, _, fs in os.walk(root)
                 for f in fs}
        files = sorted((name, st.st_size, st.st_mtime_ns) for name, st in stats.items())
        tasks = sorted({v.ds.task_of(v.ds.episodes[e]["start"] + int(v.src[e][k])) for e, k in v.index})
        h.update(json.dumps(dict(root=root, files=files, size=v.cfg.image_size, views=v.cfg.num_views,
                                 cams=[v.primary, v.wrist], tokens={t: v._ids(t).tolist() for t in tasks})).encode())
    return h.hexdigest()


def _read(path):
    """The store at `path` as {keys, Z, U, key}, or None when the file is not one (a .safetensors file, pickle-free)."""
    try:
        t, meta = load_safetensors(path, with_metadata=True)
    except SafetensorsError:
        return None
    return dict(t, key=meta.get("key")) if (meta or {}).get("format") == FORMAT and {"keys", "Z", "U"} <= set(t) \
        else None


def _build(xvla, views, device):
    """Every unique (episode, frame) of `views` through the frozen VLM -> (keys (N, 2), Z (N, N_z, D), U)."""
    first = {}
    for vi, v in enumerate(views):
        for i, (e, k) in enumerate(v.index):
            first.setdefault((int(v.ds.episodes[e]["episode_index"]), int(v.src[e][k])), (vi, i))
    keys, Z, U = list(first), [], []
    with torch.no_grad():
        for s in range(0, len(keys), CHUNK):
            items = [views[vi][i] for vi, i in (first[k] for k in keys[s:s + CHUNK])]
            b = {n: torch.stack([it[n] for it in items]).to(device) for n in ("input_ids", "images", "image_mask")}
            out = xvla.forward_vlm(b["input_ids"], b["images"], b["image_mask"])
            Z.append(out["vlm_features"].cpu())                # (chunk, N_z, D)
            U.append(out["aux_visual_inputs"].cpu())           # (chunk, N_u, D)
    return torch.tensor(keys, dtype=torch.long), torch.cat(Z), torch.cat(U)


def fill_z_cache(policy, views, path, device, log=print, keep_images=False):
    """policy.z_cache <- the store at `path`, a .safetensors file (built first when missing or stale); `views`: the
    run's train / val TrainViews (None entries skipped), whose items then leave their frames out (nothing reads them:
    every Z is in the cache; ~55 % of an item's cost) unless `keep_images` (a teacher that reads frames: real DINOv2)
    or the data has no segmentation (the oracle CeDiRNet target reads its map size from the frames then). -> the
    number of frames (None: no store given, nothing done)."""
    if path is None:
        return None
    if policy.z_cache is None or "vlm" in policy.parts:
        raise ValueError(f"--z-store {path}: only for a frozen VLM with --cache-z (this run trains the VLM)")
    views = [v for v in views if v is not None]
    was = policy.xvla.vlm.training
    policy.xvla.vlm.eval()                                   # frozen parts are in eval mode (Policy.train)
    key = store_key(policy.xvla.vlm, views)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    with folder_lock(folder):                                # one builder per folder; the others wait, then read
        d = _read(path) if os.path.isfile(path) else None
        if os.path.exists(path) and d is None:
            raise ValueError(f"--z-store {path}: holds something other than a Z store; give another path "
                             f"(nothing was written)")
        if d is None or d["key"] != key:
            keys, Z, U = _build(policy.xvla, views, device)
            d = dict(key=key, keys=keys, Z=Z, U=U)
            save_safetensors(dict(keys=keys, Z=Z, U=U), path, metadata=dict(format=FORMAT, key=key))   # atomic
            log(f"z-store: {len(keys)} frames through the frozen VLM -> {path}")
        else:
            log(f"z-store: {len(d['keys'])} frames read from {path}")
    policy.xvla.vlm.train(was)
    for v in views:
        v.with_images = keep_images or "segmentation" not in v[0]
    Z, U = d["Z"].to(device), d["U"].to(device)
    policy.z_cache.update({(int(e), int(f)): (Z[i], U[i]) for i, (e, f) in enumerate(d["keys"].tolist())})
    return len(d["keys"])
