"""Checkpoint safety (README "Safety and failure behaviour", "Checkpoints"): one writer per run folder (a lock file,
as git's index.lock), weights whose dtype kind is not the parameter's or that are not finite once cast to the
model's dtype are refused naming the tensor, a set mixed from two saves is refused, a checkpoint's config.json values
are checked at load, and a save cut between its two renames is finished before anything asks whether a checkpoint
exists, so --resume continues bit for bit.

Every fault is made by hand on a real checkpoint: a lock file with a live or a dead pid, a safetensors header
relabelled, a train state copied in from another save, a config.json value edited, the checkpoint's first rename
done by hand. References: an uninterrupted run (for the cut save), the files' bytes before a refusal.
"""
import json
import os
import runpy
import shutil
import socket
import subprocess
import sys

import numpy as np
import pytest
import torch

import data
import distill
import eval as ev
import policy as pol
import train
from conftest import ROOT, refused
from decoder import DecoderConfig, VisualThoughtDecoder
from fusion import FusionConfig, GuidanceFusion
from machinery.checkpoints import CheckpointError, load_checkpoint, save_checkpoint, save_xvla
from machinery.hub import load_xvla
from machinery.runs import read_metrics
from machinery.safetensors_io import load_safetensors, save_safetensors
from model import XVLA, XVLAConfig
from test_train import INSTRUCTION, _episode          # the same toy episodes as tests/test_train.py

HOST = socket.gethostname()


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("toy") / "ccf")
    w = data.ToyWriter(root, "cloth-corner-fold", 7.5, (64, 64))
    for e in range(3):                                    # 2 training + 1 held-out episode
        w.add(_episode(10, e), INSTRUCTION, seed=e)
    return root


# the exact-resume flags of tests/test_train.py (constant lr: a shorter run is a prefix of a longer one)
RUN = ["--regime", "baseline", "--stage", "adapt", "--init", "scratch", "--batch-size", "4", "--log-every", "1",
       "--val-every", "100", "--save-every", "100", "--val-batches", "1"]


def run(argv):
    return train.run(train.parse_args(argv))


def snapshot(folder):
    return {f: open(os.path.join(folder, f), "rb").read() for f in sorted(os.listdir(folder))
            if os.path.isfile(os.path.join(folder, f))}


def dead_pid():
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    return p.pid


def write_lock(folder, pid, host=HOST):
    os.makedirs(folder, exist_ok=True)
    with open(os.path.join(folder, ".lock"), "w") as f:
        f.write(f"{pid} {host}\n")


# ---------------------------------------------------------------- 1. one writer per run folder

def test_a_live_lock_refuses_a_second_writer_naming_its_pid(toy, tmp_path, capsys):
    """A run holding --out (its pid alive on this host) refuses a second train.py on it -- a new run, a --resume,
    the command line (one line, exit code 2) -- and nothing in the folder changes, the lock included."""
    out = str(tmp_path / "run")
    run(RUN + ["--data", toy, "--out", out, "--steps", "1"])
    holder = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(120)"])   # another live process
    try:
        write_lock(out, holder.pid)
        before = snapshot(out)
        with pytest.raises(FileExistsError, match=f"in use by pid {holder.pid} on {HOST}"):
            run(RUN + ["--data", toy, "--out", out, "--steps", "2", "--resume"])
        assert snapshot(out) == before
        fresh = str(tmp_path / "fresh")
        write_lock(fresh, os.getpid())                        # this very process: alive
        with pytest.raises(FileExistsError, match=f"in use by pid {os.getpid()} on {HOST}"):
            run(RUN + ["--data", toy, "--out", fresh, "--steps", "1"])
        assert os.listdir(fresh) == [".lock"]
        argv = ["train.py"] + RUN + ["--data", toy, "--out", out, "--steps", "2", "--resume"]
        old_argv, sys.argv = sys.argv, argv
        try:
            err = refused(capsys, lambda: runpy.run_path(os.path.join(ROOT, "train.py"), run_name="__main__"))
        finally:
            sys.argv = old_argv
        assert f"pid {holder.pid}" in err and ".lock" in err
        assert snapshot(out) == before
    finally:
        holder.kill()
        holder.wait()


def test_a_stale_lock_is_taken_over_with_one_line(toy, tmp_path, capsys):
    """A lock whose pid is no longer alive on this host (a run killed with SIGKILL) is taken over with one line on
    stderr; the run goes on and removes the lock when it ends."""
    out = str(tmp_path / "run")
    pid = dead_pid()
    write_lock(out, pid)                                      # killed before it wrote anything else
    capsys.readouterr()
    run(RUN + ["--data", toy, "--out", out, "--steps", "1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"pid {pid}" in err[0] and "no longer running" in err[0], err
    assert not os.path.exists(os.path.join(out, ".lock")) and load_checkpoint(out)[1]["step"] == 1
    write_lock(out, dead_pid())                               # killed mid-run: --resume takes it over too
    run(RUN + ["--data", toy, "--out", out, "--steps", "2", "--resume"])
    assert "no longer running" in capsys.readouterr().err
    assert not os.path.exists(os.path.join(out, ".lock")) and load_checkpoint(out)[1]["step"] == 2


def test_the_lock_is_held_for_the_whole_run_and_released_on_any_exit(toy, tmp_path, monkeypatch):
    """The lock names this process while the run saves; it is gone after a finished run, after a refusal that comes
    once the lock is taken (a changed --lr on --resume), and after a refused new run (no empty folder is left)."""
    out, seen = str(tmp_path / "run"), []
    real = train.save_checkpoint

    def spy(path, *a, **k):
        seen.append(open(os.path.join(path, ".lock")).read().split())
        return real(path, *a, **k)
    monkeypatch.setattr(train, "save_checkpoint", spy)
    run(RUN + ["--data", toy, "--out", out, "--steps", "1"])
    assert seen == [[str(os.getpid()), HOST]]
    assert not os.path.exists(os.path.join(out, ".lock"))
    before = snapshot(out)
    with pytest.raises(ValueError, match="was trained with --lr"):
        run(RUN + ["--data", toy, "--out", out, "--steps", "2", "--resume", "--lr", "0.5"])
    assert snapshot(out) == before                            # the lock came and went
    with pytest.raises(FileNotFoundError, match="--init"):
        run(RUN[:4] + ["--init", str(tmp_path / "nope"), "--data", toy, "--out", str(tmp_path / "new")])
    assert not (tmp_path / "new").exists()


def test_distill_takes_the_same_lock(toy, tmp_path):
    """distill.py runs train.py's loop, and so its lock."""
    out = str(tmp_path / "d")
    write_lock(out, os.getpid())
    with pytest.raises(FileExistsError, match=f"in use by pid {os.getpid()}"):
        distill.main(["--teacher", "oracle-cedirnet", "--data", toy, "--out", out, "--steps", "1"])
    assert os.listdir(out) == [".lock"]


# ---------------------------------------------------------------- 2. dtype kind and range

def _tiny_ckpt(path):
    torch.manual_seed(0)
    model = XVLA(XVLAConfig.preset("tiny"))
    save_xvla(path, model)
    return model


def _relabel(path, name, dtype):
    """Rewrite the header of a safetensors file: tensor `name` gets `dtype`, its bytes stay as they are."""
    raw = open(path, "rb").read()
    n = int.from_bytes(raw[:8], "little")
    header = json.loads(raw[8:8 + n])
    header[name]["dtype"] = dtype
    hb = json.dumps(header).encode()
    hb += b" " * (-len(hb) % 8)
    with open(path, "wb") as f:
        f.write(len(hb).to_bytes(8, "little") + hb + raw[8 + n:])


@pytest.mark.parametrize("kind", ["I32 label", "U8", "BOOL"])
def test_weights_of_another_dtype_kind_are_refused_naming_the_tensor(tmp_path, kind):
    """Float weights stored as integers or booleans (a relabelled header, or a file converted by a buggy tool) are
    refused, not cast to float and trained on."""
    path = str(tmp_path / "c")
    _tiny_ckpt(path)
    st = os.path.join(path, "model.safetensors")
    key = "model.transformer.norm.weight"
    if kind == "I32 label":
        _relabel(st, key, "I32")                              # same 4 bytes per element, read as int32
    else:
        w = load_safetensors(st)
        w[key] = w[key].to(torch.uint8) if kind == "U8" else w[key] != 0
        save_safetensors(w, st)
    with pytest.raises(CheckpointError, match=f"tensor '{key}' is (int32|uint8|bool).*float32") as e:
        load_xvla(path, XVLA)
    assert "\n" not in str(e.value)


def test_a_decoder_or_fusion_tensor_of_another_kind_is_refused_too(tmp_path):
    """The decoders and the fusion module load through the same check (policy.load_prefixed)."""
    torch.manual_seed(0)
    cfg = XVLAConfig.preset("tiny")
    dec = VisualThoughtDecoder(DecoderConfig.preset("cedirnet-tiny"))
    p = pol.Policy(XVLA(cfg), torch.nn.ModuleDict({"cedirnet": dec}), None, "cedirnet")
    t = p.checkpoint_tensors()
    key = sorted(k for k in t if k.startswith("decoder."))[0]
    t[key] = t[key].to(torch.int32)
    save_checkpoint(str(tmp_path), t, {"model": cfg.to_dict(), "decoders": {"cedirnet": dec.cfg.to_dict()}})
    with pytest.raises(CheckpointError, match=f"tensor '{key}' is int32"):
        pol.load_policy(str(tmp_path))


def test_float64_beyond_float32_is_refused_after_the_cast(toy, tmp_path):
    """An F64 tensor of 1e300 is finite in the file but inf in the model's float32: refused naming the tensor at the
    load, not trained into a 'lower --lr' message."""
    path = str(tmp_path / "c")
    _tiny_ckpt(path)
    st = os.path.join(path, "model.safetensors")
    w = load_safetensors(st)
    key = "model.transformer.norm.weight"
    w[key] = torch.full(w[key].shape, 1e300, dtype=torch.float64)
    save_safetensors(w, st)
    says = f"tensor '{key}' is not finite as float32 .*float64 values beyond its range"
    with pytest.raises(CheckpointError, match=says):
        load_xvla(path, XVLA)
    with pytest.raises(CheckpointError, match=says):
        run(["--regime", "baseline", "--init", path, "--data", toy, "--out", str(tmp_path / "o"), "--steps", "1",
             "--batch-size", "4"])
    assert not (tmp_path / "o").exists()


# ---------------------------------------------------------------- 3. one set: the same step and id in every file

def test_a_train_state_or_weights_from_another_save_are_refused(toy, tmp_path, capsys):
    """A step-1 train state beside step-2 weights would resume as 'steps 1 -> 3' on the step-2 weights: refused with
    one line at --resume; weights from another save beside a config.json are refused at any load."""
    out, one = str(tmp_path / "run"), str(tmp_path / "step1")
    run(RUN + ["--data", toy, "--out", out, "--steps", "1"])
    shutil.copytree(out, one)
    run(RUN + ["--data", toy, "--out", out, "--steps", "2", "--resume"])
    mixed = str(tmp_path / "mixed")
    shutil.copytree(out, mixed)
    shutil.copy(os.path.join(one, "train_state.safetensors"), mixed)
    before = snapshot(mixed)
    with pytest.raises(CheckpointError, match="not one checkpoint set.*step 1.*step 2|not one checkpoint set.*"
                                              "step 2.*step 1") as e:
        run(RUN + ["--data", toy, "--out", mixed, "--steps", "3", "--resume"])
    assert "\n" not in str(e.value) and snapshot(mixed) == before
    weights = str(tmp_path / "weights")
    shutil.copytree(out, weights)
    shutil.copy(os.path.join(one, "model.safetensors"), weights)
    with pytest.raises(CheckpointError, match="not one checkpoint set"):
        load_checkpoint(weights, with_train_state=False)
    with pytest.raises(CheckpointError, match="not one checkpoint set"):
        pol.load_policy(weights)


def test_every_file_of_a_set_carries_its_step_and_id(tmp_path):
    """model.safetensors' metadata, config.json and the train state's metadata name the same step and save id."""
    path = str(tmp_path / "c")
    save_checkpoint(path, {"w": torch.zeros(2)}, {"step": 5}, {"step": 5, "m": torch.zeros(1)})
    _, meta = load_safetensors(os.path.join(path, "model.safetensors"), with_metadata=True)
    _, ts_meta = load_safetensors(os.path.join(path, "train_state.safetensors"), with_metadata=True)
    config = json.load(open(os.path.join(path, "config.json")))
    assert meta["step"] == ts_meta["step"] == "5" and config["step"] == 5
    assert meta["checkpoint_id"] == ts_meta["checkpoint_id"] == config["checkpoint_id"] and meta["checkpoint_id"]
    save_checkpoint(path, {"w": torch.ones(2)}, {"step": 5}, {"step": 5, "m": torch.zeros(1)})
    assert load_safetensors(os.path.join(path, "model.safetensors"), with_metadata=True)[1]["checkpoint_id"] != \
        meta["checkpoint_id"]                                 # every save has its own id


# ---------------------------------------------------------------- 4. config.json values, checked at load

def _policy_ckpt(path):
    torch.manual_seed(0)
    cfg = XVLAConfig.preset("tiny")
    dec = VisualThoughtDecoder(DecoderConfig.preset("cedirnet-tiny"))
    fcfg = FusionConfig(mode="concat", d_guide=dec.cfg.d_t, hidden=cfg.hidden, n_guide=dec.cfg.num_queries,
                        layers=(1, 3))
    p = pol.Policy(XVLA(cfg), torch.nn.ModuleDict({"cedirnet": dec}), GuidanceFusion(fcfg), "cedirnet")
    save_checkpoint(path, p.checkpoint_tensors(), {
        "model": cfg.to_dict(), "decoders": {"cedirnet": dec.cfg.to_dict()}, "fusion": fcfg.to_dict(),
        "guide_source": "cedirnet", "domain_id": 2,
        "norm_stats": {"proprio_mean": [0.0] * 20, "proprio_std": [1.0] * 20}})


BAD_CONFIG = [("domain_id", "x", "domain_id 'x'"), ("domain_id", 999, "domain_id 999"),
              ("domain_id", True, "domain_id True"),
              ("norm_stats", {"proprio_mean": [0.0] * 20, "proprio_std": [1.0]}, "norm_stats.proprio_std has 1"),
              ("norm_stats", {"proprio_mean": [0.0] * 20, "proprio_std": [float("nan")] * 20},
               r"norm_stats.proprio_std\[0\] = nan"),
              ("norm_stats", {"proprio_mean": [0.0] * 20, "proprio_std": [1.0] * 19 + [0.0]},
               r"norm_stats.proprio_std\[19\] = 0.0"),
              ("norm_stats", {"proprio_mean": ["a"] * 20, "proprio_std": [1.0] * 20},
               r"norm_stats.proprio_mean\[0\] = 'a'"),
              ("decoders", {"cedirnet": {}}, "decoders.cedirnet lacks"),
              ("decoders", {"cedirnet": "x"}, "decoders.cedirnet must be"),
              ("fusion", {"mode": "concat"}, "fusion lacks"),
              ("fusion", "concat", "fusion must be")]


@pytest.mark.parametrize("field,value,says", BAD_CONFIG, ids=[f"{f}={v!r}"[:40] for f, v, _ in BAD_CONFIG])
def test_bad_config_values_are_refused_at_load_naming_the_field(tmp_path, capsys, field, value, says):
    """Values that used to broadcast silently (a length-1 std), fail at the first action of `eval.py sim` (a NaN or
    0 std) or end in a KeyError traceback (a decoder or fusion section with fields missing) are one line at load."""
    path = str(tmp_path / "c")
    _policy_ckpt(path)
    cj = os.path.join(path, "config.json")
    config = json.load(open(cj))
    config[field] = value
    with open(cj, "w") as f:
        json.dump(config, f)
    with pytest.raises(ValueError, match=says):
        pol.load_policy(path)
    err = refused(capsys, ev.main, ["sim", "--ckpt", path, "--task", "cloth-corner-fold", "--trials", "1",
                                    "--out", str(tmp_path / "log.jsonl")])
    assert "config.json" in err and field in err
    assert not (tmp_path / "log.jsonl").exists()


def test_a_good_policy_checkpoint_still_loads(tmp_path):
    path = str(tmp_path / "c")
    _policy_ckpt(path)
    q, config = pol.load_policy(path)
    assert q.fusion is not None and config["domain_id"] == 2


# ---------------------------------------------------------------- 5. a save cut between its two renames

def _cut_between_renames(path, old_set):
    """The state a crash right after save_checkpoint's first rename leaves: the run folder moved aside to
    .NAME.ckpt-old (here: `old_set`, the previous complete set), the new complete set in .NAME.ckpt-new."""
    parent, name = os.path.split(path)
    os.rename(path, os.path.join(parent, f".{name}.ckpt-new"))
    os.rename(old_set, os.path.join(parent, f".{name}.ckpt-old"))
    assert not os.path.exists(path)


def test_resume_after_a_save_cut_between_its_renames_is_bit_for_bit(toy, tmp_path):
    """Killed between the two renames of the step-2 save, `train.py --resume` used to answer 'holds no train.py
    checkpoint; start the run without --resume'. Now the cut save is finished first: the run continues from step 2
    and ends with the uninterrupted run's losses and weights."""
    full, cut, one = (str(tmp_path / k) for k in ("full", "cut", "one"))
    run(RUN + ["--data", toy, "--out", full, "--steps", "4"])
    run(RUN + ["--data", toy, "--out", cut, "--steps", "1"])
    shutil.copytree(cut, one)
    run(RUN + ["--data", toy, "--out", cut, "--steps", "2", "--resume"])
    _cut_between_renames(cut, one)
    run(RUN + ["--data", toy, "--out", cut, "--steps", "4", "--resume"])
    a, b = read_metrics(full), read_metrics(cut)
    assert [r["step"] for r in b] == [1, 2, 3, 4] and [r["total"] for r in a] == [r["total"] for r in b]
    wa, wb = (load_safetensors(os.path.join(p, "model.safetensors")) for p in (full, cut))
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)
    assert sorted(os.listdir(tmp_path)) == ["cut", "full"]   # no staging folder left


def test_eval_and_init_finish_a_cut_save_first(toy, tmp_path):
    """eval.py's --ckpt and train.py's --init each used to be refused as 'not a folder' while the checkpoint sat in
    its staging siblings; both now finish the save and read the new set."""
    ck, one = str(tmp_path / "ck"), str(tmp_path / "one")
    run(RUN + ["--data", toy, "--out", ck, "--steps", "1"])
    shutil.copytree(ck, one)
    run(RUN + ["--data", toy, "--out", ck, "--steps", "2", "--resume"])
    _cut_between_renames(ck, one)
    res = ev.main(["offline", "--ckpt", ck, "--data", toy, "--max-batches", "1", "--batch-size", "2"])
    assert res["samples"] == 2 and load_checkpoint(ck)[1]["step"] == 2
    one = str(tmp_path / "one")
    shutil.copytree(ck, one)
    run(RUN + ["--data", toy, "--out", ck, "--steps", "3", "--resume"])
    _cut_between_renames(ck, one)
    run(["--regime", "baseline", "--init", ck, "--data", toy, "--out", str(tmp_path / "next"), "--steps", "1",
         "--batch-size", "4"])
    assert load_checkpoint(ck)[1]["step"] == 3 and load_checkpoint(str(tmp_path / "next"))[1]["init"] == ck


def test_reproduce_resumes_a_stage_whose_save_was_cut_between_its_renames(toy, tmp_path):
    """reproduce.py's retry looked at the stage folder before anything settled it: killed between the two renames,
    the folder was gone and the stage restarted without --resume (then train.py refused the settled run)."""
    import reproduce
    ck, one = str(tmp_path / "ck"), str(tmp_path / "one")
    run(RUN + ["--data", toy, "--out", ck, "--steps", "1"])
    shutil.copytree(ck, one)
    run(RUN + ["--data", toy, "--out", ck, "--steps", "2", "--resume"])
    _cut_between_renames(ck, one)
    stage = reproduce.Stage("train/x", "train", ["python", "train.py", "--out", ck], ck, resume=["--resume"])
    assert reproduce._prepare_retry(stage) == stage.cmd + ["--resume"]
    assert load_checkpoint(ck)[1]["step"] == 2
