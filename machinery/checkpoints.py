"""Machinery, not the thesis: checkpoint sets (docs/conventions.md "Checkpoints"). A folder's model.safetensors,
config.json and train_state.safetensors are written as ONE set and swapped in whole, each file stamped with the set's
step and id; the train state is stored without pickle; a load refuses non-finite weights, old pickled train states and
files from different saves, each with one line."""
import contextlib
import json
import os
import pathlib
import shutil
import uuid

import torch

from machinery.files import fsync_dir, parse_json, write_atomic
from machinery.safetensors_io import load_safetensors, save_safetensors


class CheckpointError(KeyError):
    """A checkpoint that does not fit the model or cannot be trusted (wrong keys, NaNs, a pickled train state);
    prints as plain text, not as a KeyError's repr."""

    def __str__(self):
        return str(self.args[0]) if self.args else ""


# The train state (optimizer moments, scheduler, step, RNG states) is stored without pickle: its tensors in
# train_state.safetensors, its nested structure as JSON in that file's metadata, each tensor replaced by its name.
# Containers keep their kind: a tuple is {"tuple": [...]}, a dict with non-string keys (optimizer.state_dict()'s
# parameter ids) {"items": [[key, value], ...]}, a numpy array (numpy's RNG state) its raw bytes + dtype.
CHECKPOINT_FILES = ("model.safetensors", "config.json", "train_state.safetensors")
LEGACY_TRAIN_STATE = "train_state.pt"                                # pickled; never read (reading a pickle runs code)


def _pack(obj, tensors, name):
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    while name in tensors:                                           # (a key holding "/" could collide)
        name += "+"
    if isinstance(obj, torch.Tensor):
        tensors[name] = obj.detach().cpu()
        return {"tensor": name}
    if type(obj).__module__ == "numpy" and hasattr(obj, "tobytes") and not obj.dtype.hasobject:
        tensors[name] = torch.frombuffer(bytearray(obj.tobytes()), dtype=torch.uint8)
        return {"ndarray": name, "dtype": obj.dtype.str, "shape": list(obj.shape)}
    if isinstance(obj, (list, tuple)):
        items = [_pack(v, tensors, f"{name}/{i}") for i, v in enumerate(obj)]
        return {"tuple": items} if isinstance(obj, tuple) else items
    if isinstance(obj, dict) and all(isinstance(k, str) for k in obj):
        return {"dict": {k: _pack(v, tensors, f"{name}/{k}") for k, v in obj.items()}}
    if isinstance(obj, dict):
        return {"items": [[_pack(k, tensors, f"{name}/key{i}"), _pack(v, tensors, f"{name}/{i}")]
                          for i, (k, v) in enumerate(obj.items())]}
    raise TypeError(f"train state {name}: a {type(obj).__name__} cannot be stored without pickle; use tensors, "
                    f"numbers, strings, lists, tuples, dicts and numpy arrays of numbers")


def _unpack(node, tensors):
    if isinstance(node, list):
        return [_unpack(v, tensors) for v in node]
    if not isinstance(node, dict):
        return node
    if "tensor" in node:
        return tensors[node["tensor"]]
    if "ndarray" in node:
        import numpy as np
        return np.frombuffer(tensors[node["ndarray"]].numpy().tobytes(), dtype=node["dtype"]).reshape(node["shape"])
    if "tuple" in node:
        return tuple(_unpack(v, tensors) for v in node["tuple"])
    if "dict" in node:
        return {k: _unpack(v, tensors) for k, v in node["dict"].items()}
    return {_unpack(k, tensors): _unpack(v, tensors) for k, v in node["items"]}


def _settle(path):
    """Finish a save cut between its two renames (`path` gone, the old set moved aside): the new set, complete (it is
    fsynced first), goes into place; the old one is removed. Returns the staging folders `.NAME.ckpt-new`, `-old`."""
    path = os.path.realpath(path)
    new, old = (os.path.join(os.path.dirname(path), f".{os.path.basename(path)}.ckpt-{s}") for s in ("new", "old"))
    if not os.path.isdir(path) and os.path.isdir(old):
        with contextlib.suppress(OSError):                           # another process finished it meanwhile
            os.rename(new if os.path.isdir(new) else old, path)
    if os.path.isdir(path) and os.path.isdir(old):
        shutil.rmtree(old, ignore_errors=True)
    return new, old


def settle(path):
    """Finish a save cut between its two renames, before anything asks whether `path` holds a checkpoint (train.py's
    --out and --init, eval.py's --ckpt: README "Safety and failure behaviour"); a load does it too. None, '' and
    'scratch' are no folder."""
    if isinstance(path, str) and path not in ("", "scratch"):
        _settle(path)


def _stamp(ident, step):
    return {"checkpoint_id": ident, **({"step": str(step)} if step is not None else {})}


def _step(v):
    try:
        return str(int(v))
    except (TypeError, ValueError, RuntimeError):
        return str(v)


def _one_set(path, files):
    """files: (name, id or None, step or None) of each file read; all ids given and all steps given must agree."""
    ids, steps = {str(i) for _, i, _ in files if i is not None}, {_step(s) for _, _, s in files if s is not None}
    if len(ids) > 1 or len(steps) > 1:
        said = ", ".join(f"{n} step {'?' if s is None else _step(s)} (save {str(i or '?')[:8]})" for n, i, s in files)
        raise CheckpointError(f"{path}: the files are not one checkpoint set -- {said}; a file was copied in from "
                              f"another save: put back the files of one save, or use another checkpoint")


def _link(src, dst):                                                 # copytree's copy_function: a hard link, if it can
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def save_checkpoint(path, tensors, config, train_state=None):
    """Folder `path`: model.safetensors, config.json and (if given) train_state.safetensors, written as ONE set
    (docs/conventions.md "Checkpoints"): into the sibling `.NAME.ckpt-new` beside hard links to the folder's other
    files (metrics.csv, PNGs, ...), fsynced, then swapped in by `path` -> `.NAME.ckpt-old`, new -> `path`. Each file
    carries the set's id (config.json's "checkpoint_id", the safetensors metadata) and step, which a load compares."""
    path = os.path.realpath(path)                                    # a symlinked run folder is swapped at its target
    if os.getcwd() == path or os.getcwd().startswith(path + os.sep):
        raise ValueError(f"{path}: the checkpoint folder is the current directory, which a save swaps away; "
                         f"run from outside it")
    new, old = _settle(path)
    shutil.rmtree(new, ignore_errors=True)                           # a save cut before its first rename
    os.makedirs(new)
    if os.path.isdir(path):                                          # the folder's other files, links kept as links
        shutil.copytree(path, new, symlinks=True, copy_function=_link, dirs_exist_ok=True,
                        ignore=lambda d, names: CHECKPOINT_FILES + (LEGACY_TRAIN_STATE,) if d == path else ())
    ident, ts_step = uuid.uuid4().hex, train_state.get("step") if isinstance(train_state, dict) else None
    save_safetensors(tensors, os.path.join(new, "model.safetensors"),
                     metadata=_stamp(ident, config.get("step", ts_step)))
    write_atomic(os.path.join(new, "config.json"), json.dumps(dict(config, checkpoint_id=ident), indent=2,
                                                              sort_keys=True))
    if train_state is not None:
        ts_tensors = {}
        tree = _pack(train_state, ts_tensors, "state")
        save_safetensors(ts_tensors, os.path.join(new, "train_state.safetensors"),
                         metadata={"format": "textile-vla train state 1", "tree": json.dumps(tree),
                                   **_stamp(ident, ts_step)})
    fsync_dir(new)
    if os.path.isdir(path):
        os.rename(path, old)
    with contextlib.suppress(FileNotFoundError):                     # a concurrent load finished the swap
        os.rename(new, path)
    fsync_dir(os.path.dirname(path))
    shutil.rmtree(old, ignore_errors=True)


def load_checkpoint(path, with_train_state=True, config_check=None):
    """-> (tensors, config, train_state or None). Never unpickles: an old train_state.pt is refused, not read.
    A model config in config.json is checked by `config_check` (model.XVLAConfig.from_json) before the weights are
    read, its ValueError named by the file; the weights must be finite; the files read must be one set (the same
    id and step where a file names them)."""
    _settle(path)
    st, cj, ts, legacy = (os.path.join(path, f) for f in CHECKPOINT_FILES + (LEGACY_TRAIN_STATE,))
    if not os.path.isfile(st):
        raise FileNotFoundError(f"{path}: no model.safetensors here; pass a checkpoint folder written by "
                                f"save_checkpoint or a LeRobot pretrained_model folder")
    config = parse_json(pathlib.Path(cj).read_bytes(), cj, "the file") if os.path.isfile(cj) else {}
    if config_check and ("model" in config or config.get("type") == "xvla"):   # one line naming a bad field
        try:
            config_check(config)
        except ValueError as e:
            raise ValueError(f"{cj}: {e}") from None
    tensors, meta = load_safetensors(st, with_metadata=True)
    files = [("model.safetensors", meta.get("checkpoint_id"), meta.get("step")),
             ("config.json", config.get("checkpoint_id"), config.get("step"))]
    for name, t in tensors.items():
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise CheckpointError(f"{st}: tensor {name!r} holds NaN or infinite values; the run that wrote it "
                                  f"diverged or the file is damaged -- use an earlier checkpoint")
    state = None
    if with_train_state and os.path.isfile(ts):
        ts_tensors, ts_meta = load_safetensors(ts, with_metadata=True)
        try:
            state = _unpack(json.loads(ts_meta["tree"]), ts_tensors)
        except (KeyError, TypeError, ValueError, AttributeError, RecursionError):
            raise CheckpointError(f"{ts}: not a train state written by save_checkpoint (its 'tree' metadata is "
                                  f"missing or damaged); start the run again without --resume") from None
        files.append(("train_state.safetensors", ts_meta.get("checkpoint_id"),
                      state.get("step", ts_meta.get("step")) if isinstance(state, dict) else ts_meta.get("step")))
    elif with_train_state and os.path.isfile(legacy):
        raise CheckpointError(f"{legacy}: the train-state format changed (it is no longer a pickle, which could run "
                              f"code when read); this run cannot be resumed -- start it again, or use its weights")
    _one_set(path, files)
    return tensors, config, state


def save_xvla(path, model, extra_tensors=None, config_extra=None, train_state=None):
    """The X-VLA weights in the hub layout (+ extra prefixed modules) and {"model": cfg, ...} in config.json."""
    extra = extra_tensors or {}
    if any(k.startswith("model.") for k in extra):
        raise ValueError(f"extra tensors {[k for k in extra if k.startswith('model.')]} use the reserved prefix "
                         f"'model.'; use e.g. 'decoder.'")
    save_checkpoint(path, {**model.hub_state_dict(), **extra}, {"model": model.cfg.to_dict(), **(config_extra or {})},
                    train_state)


