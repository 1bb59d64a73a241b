"""train.py: every regime of the thesis runs and trains exactly the parts its row of the regime table names, resume is
exact and refuses a changed run, DDP equals one process, bad input and non-finite values stop a run before anything
is written. The data is a tiny toy-world folder written with data.py's own ToyWriter (synthetic frames with corner
and segmentation annotations), read back through data.py's TrainView like any toy dataset.

References: the checkpoints before and after each run (a frozen part must be bit-identical, a trained part must
differ), an uninterrupted run (for resume), a single-process run on the same global batch (for DDP), the plain
model.py XVLA loaded from an implicit checkpoint (the action interface), the files' bytes before a refused command,
and the §7.2 numbers. Bare "§x.y" are thesis sections; "facts X3" is a section of docs/facts.md.
"""
import dataclasses
import math
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

import data
import policy as pol
import train
from machinery.runs import read_metrics
from machinery.checkpoints import CheckpointError, load_checkpoint
from machinery.hub import load_xvla
from model import XVLA, XVLAConfig, load_safetensors, save_safetensors

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
INSTRUCTION = "Pick up a visible corner of the cloth and fold it over to the opposite side"


def _episode(n, seed, H=64, W=64):
    rng = np.random.default_rng(seed)
    ee = np.zeros((n, 20), np.float32)
    ee[:, :3] = np.linspace([0.2, -0.1, 0.05], [0.25, 0.1, 0.15], n) + rng.normal(0, 0.005, (n, 3))
    ee[:, 3:9] = [1, 0, 0, 1, 0, 0]                       # identity rotation (rot6d: docs/conventions.md "Actions")
    ee[:, 9] = np.arange(n) >= n // 2                     # gripper closes half-way
    joints = np.cumsum(rng.normal(0, 2, (n, 6)), 0).astype(np.float32)
    img = rng.integers(0, 256, (n, H, W, 3), dtype=np.uint8)
    return {"observation.state": joints, "action": np.roll(joints, -1, 0), "observation.ee6d": ee,
            "action.ee6d": np.roll(ee, -1, 0), "observation.images.front": img,
            "observation.images.wrist": np.ascontiguousarray(img[:, ::-1]),
            "annotations.corners_px": rng.uniform(2, 60, (n, 4, 2)).astype(np.float32),
            "annotations.segmentation": rng.integers(0, 7, (n, H, W)).astype(np.uint8)}


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("toy") / "ccf")
    w = data.ToyWriter(root, "cloth-corner-fold", 7.5, (64, 64))
    for e in range(5):                                    # 4 training + 1 held-out episode (val_fraction 0.1)
        w.add(_episode(12, e), INSTRUCTION, seed=e)
    return root


def run(argv, data=None):
    return train.run(train.parse_args(argv), data=data)


FAST = ["--steps", "3", "--batch-size", "4", "--log-every", "1", "--val-every", "3", "--save-every", "3",
        "--val-batches", "2"]


@pytest.fixture(scope="module")
def chain(toy, tmp_path_factory):
    """The thesis's order: adaptation -> task baseline -> decoder (stage 1) -> control / implicit -> explicit."""
    d = tmp_path_factory.mktemp("runs")
    out = {k: str(d / k) for k in ("adapt", "base", "dist", "dist2", "control", "control_dec", "implicit", "c4k")}
    run(["--regime", "baseline", "--stage", "adapt", "--init", "scratch", "--data", toy, "--out", out["adapt"]] + FAST)
    run(["--regime", "baseline", "--init", out["adapt"], "--data", toy, "--out", out["base"]] + FAST)
    run(["--regime", "implicit", "--stage", "1", "--guide", "cedirnet+dino", "--init", out["base"], "--data", toy,
         "--out", out["dist"]] + FAST)
    run(["--regime", "implicit", "--stage", "1", "--guide", "cedirnet+dino", "--init", out["dist"], "--data", toy,
         "--out", out["dist2"]] + FAST)
    run(["--regime", "control", "--init", out["base"], "--data", toy, "--out", out["control"]] + FAST)
    run(["--regime", "control", "--init", out["dist"], "--data", toy, "--out", out["control_dec"]] + FAST)
    run(["--regime", "implicit", "--init", out["dist"], "--data", toy, "--out", out["implicit"]] + FAST)
    run(["--regime", "control", "--stage", "explicit", "--init", out["implicit"], "--data", toy, "--out", out["c4k"]]
        + FAST)
    for mode in ("concat", "concat-gated", "selected", "selected-gated", "hidden"):
        out[mode] = str(d / mode)
        run(["--regime", "explicit", "--fusion", mode, "--init", out["implicit"], "--data", toy,
             "--out", out[mode]] + FAST)
    return out


def weights(path):
    return load_safetensors(os.path.join(path, "model.safetensors"))


def config(path):
    return load_checkpoint(path, with_train_state=False)[1]


def group(sd, prefix):
    return {k: v for k, v in sd.items() if k.startswith(prefix)}


def identical(a, b, prefix):
    ga, gb = group(a, prefix), group(b, prefix)
    assert ga and ga.keys() == gb.keys(), f"{prefix}: key sets differ or are empty"
    return all(torch.equal(ga[k], gb[k]) for k in ga)


def changed(a, b, prefix):
    return not identical(a, b, prefix)


def snapshot(folder):
    return {f: open(os.path.join(folder, f), "rb").read() for f in sorted(os.listdir(folder))
            if os.path.isfile(os.path.join(folder, f))}


# ---------------------------------------------------------------- the regimes train what their row says

def test_baseline_adaptation_and_task_stage(chain):
    adapt, base = weights(chain["adapt"]), weights(chain["base"])
    # the hub layout of model.py's XVLA, nothing else (no decoder/fusion in the baseline)
    assert list(group(base, "model.").keys()) and set(base) == set(XVLA(XVLAConfig.preset("tiny")).hub_state_dict())
    assert changed(adapt, base, "model.vlm.") and changed(adapt, base, "model.transformer.")   # Eq. 37: all of X-VLA
    cfg = config(chain["base"])
    assert cfg["regime"] == "baseline" and cfg["stage"] == "task" and cfg["domain_id"] == 29   # num_domains - 1
    assert len(cfg["norm_stats"]["proprio_mean"]) == 20 and len(cfg["norm_stats"]["proprio_std"]) == 20
    assert cfg["lineage"] == ["baseline/adapt"] and cfg["step"] == 3
    assert load_checkpoint(chain["base"])[2]["step"] == 3                    # the train state, for --resume


def test_implicit_stage1_trains_only_the_decoders(chain):
    base, dist, dist2 = weights(chain["base"]), weights(chain["dist"]), weights(chain["dist2"])
    assert identical(base, dist, "model.")                                   # Eq. 38: VLM and policy frozen
    assert identical(dist, dist2, "model.")
    assert changed(dist, dist2, "decoder.cedirnet.") and changed(dist, dist2, "decoder.dino.")
    assert not group(dist, "fusion.")


def test_control_trains_the_policy_and_only_measures_a_decoder(chain):
    base, control = weights(chain["base"]), weights(chain["control"])
    assert changed(base, control, "model.vlm.") and changed(base, control, "model.transformer.")
    assert not group(control, "decoder.")
    dist, cdec = weights(chain["dist"]), weights(chain["control_dec"])
    assert identical(dist, cdec, "decoder.")                                 # no guidance loss in the control
    assert changed(dist, cdec, "model.transformer.")
    val = read_metrics(chain["control_dec"], "val")[-1]
    assert val["guide_cedirnet"] > 0 and val["total"] == pytest.approx(val["act"], rel=1e-5)


def test_implicit_stage2_trains_everything_and_keeps_the_action_interface(chain, toy):
    dist, imp = weights(chain["dist"]), weights(chain["implicit"])
    for p in ("model.vlm.", "model.transformer.", "decoder.cedirnet.", "decoder.dino."):
        assert changed(dist, imp, p), p                                       # Eq. 39: joint
    assert not group(imp, "fusion.")
    # the plain X-VLA loaded from the implicit checkpoint is the policy: same actions as policy.py's Policy
    xvla, _ = load_xvla(chain["implicit"], XVLA)
    policy, cfg = pol.load_policy(chain["implicit"])
    assert policy.fusion is None
    view = data.TrainView(data.open_dataset(toy), data.DataConfig.preset("tiny"), [0], stats=cfg["norm_stats"],
                          tokenizer=pol.make_tokenizer(xvla.cfg))
    batch = pol.to_device(torch.utils.data.default_collate([view[0], view[5]]), torch.device("cpu"), 29)
    eps = torch.randn(2, xvla.cfg.chunk, 20, generator=torch.Generator().manual_seed(0))
    seen = []
    hooks = [b.register_forward_pre_hook(lambda m, a: seen.append(a[0].shape[1])) for b in policy.xvla.transformer.blocks]
    a = policy.generate_actions(batch, eps=eps)
    for h in hooks:
        h.remove()
    b = xvla.generate_actions(batch["input_ids"], batch["images"], batch["image_mask"], batch["domain_id"],
                              batch["proprio"], eps=eps)
    assert torch.equal(a, b)
    assert len(set(seen)) == 1 and seen[0] == xvla.cfg.seq_len() + xvla.cfg.len_soft_prompts   # native length


@pytest.mark.parametrize("mode", ["concat", "concat-gated", "selected", "selected-gated"])
def test_explicit_freezes_the_vlm_and_trains_action_module_fusion_decoder(chain, mode):
    imp, ex = weights(chain["implicit"]), weights(chain[mode])
    assert changed(imp, ex, "model.transformer.") and changed(imp, ex, "decoder.cedirnet.")
    assert identical(imp, ex, "model.vlm.")                                   # Eq. 40: VLM frozen, bit-identical
    cfg = config(chain[mode])
    assert cfg["fusion"]["mode"] == mode and tuple(cfg["fusion"]["layers"]) == (1, 3)
    assert cfg["trainable"] == ["decoder", "fusion", "transformer"]
    assert ex["fusion.pos_g"].abs().sum() > 0                                 # trained from its zero init
    if mode == "concat-gated":
        assert ex["fusion.gate.fc2.weight"].abs().sum() > 0                   # the gate's zero-init layer trained
    if mode == "selected-gated":
        assert all(ex[f"fusion.gates.{i}.fc2.weight"].abs().sum() > 0 for i in range(2))


def test_explicit_stage_controls_train_what_the_fusion_runs_train(chain, toy, tmp_path):
    """The hidden-guidance control and the +N control keep the VLM frozen, as every fusion run does (Eq. 40), so
    a fusion-vs-control comparison compares guidance, not a frozen backbone with a trained one."""
    imp = weights(chain["implicit"])
    fusion_parts = set(config(chain["concat"])["trainable"])
    for name, parts in (("hidden", ["decoder", "transformer"]), ("c4k", ["transformer"])):
        w, cfg = weights(chain[name]), config(chain[name])
        assert identical(imp, w, "model.vlm.") and changed(imp, w, "model.transformer."), name
        assert cfg["trainable"] == parts and set(parts) <= fusion_parts, name
        assert "vlm" not in cfg["regime_row"]["trains"]                       # the table says which
    assert not group(weights(chain["hidden"]), "fusion.") and config(chain["hidden"])["fusion"] is None
    assert changed(imp, weights(chain["hidden"]), "decoder.cedirnet.")       # L_guide trains the decoder
    assert identical(imp, weights(chain["c4k"]), "decoder.")                  # the +N control only measures it
    assert config(chain["c4k"])["train"]["steps"] == 3 and train.train_preset("tiny", "control/explicit").steps == \
        train.train_preset("tiny", "explicit/fusion").steps                  # as long as the explicit runs
    out = str(tmp_path / "hv")                                                # the other reading, behind a flag
    run(["--regime", "explicit", "--fusion", "hidden", "--train-vlm", "--init", chain["implicit"], "--data", toy,
         "--out", out, "--steps", "1", "--batch-size", "4"])
    assert changed(imp, weights(out), "model.vlm.") and config(out)["trainable"] == ["decoder", "transformer", "vlm"]
    with pytest.raises(ValueError, match="--train-vlm applies to"):
        run(["--regime", "explicit", "--fusion", "concat", "--train-vlm", "--init", chain["implicit"], "--data", toy,
             "--out", str(tmp_path / "no")])


def test_hidden_with_freeze_vlm_keeps_the_vlm(chain, toy, tmp_path):
    out = str(tmp_path / "hf")
    run(["--regime", "explicit", "--fusion", "hidden", "--freeze-vlm", "--init", chain["implicit"], "--data", toy,
         "--out", out, "--steps", "1", "--batch-size", "4"])
    imp, ex = weights(chain["implicit"]), weights(out)
    assert identical(imp, ex, "model.vlm.") and changed(imp, ex, "model.transformer.")
    assert config(out)["trainable"] == ["decoder", "transformer"]


def test_parameter_table_and_regime_table_show_the_freezing(toy, tmp_path, capsys, chain):
    run(["--regime", "explicit", "--fusion", "selected", "--init", chain["implicit"], "--data", toy,
         "--out", str(tmp_path / "e"), "--steps", "1", "--batch-size", "4"])
    text = capsys.readouterr().out.splitlines()
    lines = {l.split()[0]: l.split()[1:] for l in text if l.split() and
             l.split()[0] in ("vlm", "transformer", "fusion", "decoder.cedirnet")}
    assert lines["vlm"][0] == "0" and lines["transformer"][0] == lines["transformer"][1] != "0"
    assert lines["fusion"][0] == lines["fusion"][1] != "0" and lines["decoder.cedirnet"][0] != "0"
    table = [l for l in text if l[2:].split(" ")[0] in train.REGIMES]        # one printed row per regime
    assert [l[2:].split()[0] for l in table] == list(train.REGIMES)
    assert [l[2:].split()[0] for l in table if l.startswith(">")] == ["explicit/fusion"]


def test_the_regime_table_is_the_one_definition():
    """Every row resolves at both presets; its `trains` is what the run trains; its loss flags give Eq. 37-40."""
    for key, row in train.REGIMES.items():
        for preset in ("tiny", "thesis"):
            assert train.train_preset(preset, key).steps > 0
        assert set(row["trains"].split()) <= {"vlm", "transformer", "decoder", "fusion"}
        assert row["inject"] == ("fusion" in row["trains"])                  # only the fusion runs inject G
    out = {"position_loss": torch.tensor(1.0), "rotate6D_loss": torch.tensor(2.0), "gripper_loss": torch.tensor(3.0),
           "guide_cedirnet": torch.tensor(0.5), "guide_dino": torch.tensor(0.25)}
    total = lambda key, lam=2.0, w=None: float(train.total_loss(out, train.REGIMES[key], lam, w))
    assert total("baseline/task") == 6.0 and total("control/implicit") == 6.0               # Eq. 37
    assert total("implicit/1") == 0.75                                                        # Eq. 38 (no lambda)
    assert total("implicit/2") == total("explicit/fusion") == 6.0 + 2.0 * 0.75               # Eq. 39 / 40
    assert total("implicit/2", w={"dino": 2.0}) == 6.0 + 2.0 * (0.5 + 0.5)                  # Eq. 25 weights


# ---------------------------------------------------------------- starting points, resume, DDP

def test_adaptation_starts_from_an_xvla_hub_checkpoint(toy, tmp_path):
    """--init a hub-layout folder written by LeRobot's own X-VLA (the parity fixture): its config and weights are
    used, so after one small step every weight is still within a few lr of the fixture's."""
    fixture = os.path.join(ROOT, "tests", "fixtures", "xvla_tiny")
    out = str(tmp_path / "adapt")
    run(["--regime", "baseline", "--stage", "adapt", "--init", fixture, "--data", toy, "--out", out,
         "--steps", "1", "--batch-size", "4"])
    ref, got = load_safetensors(os.path.join(fixture, "model.safetensors")), weights(out)
    assert set(ref) == set(got)
    diff = max(float((ref[k].float() - got[k].float()).abs().max()) for k in ref)
    assert 0 < diff < 1e-3                                    # warmup lr 1e-3/20 = 5e-5: Adam moves ~lr per step
    cfg = config(out)
    assert cfg["model"]["chunk"] == 6 and cfg["model"]["num_domains"] == 3 and cfg["domain_id"] == 2


RESUME = ["--regime", "baseline", "--stage", "adapt", "--init", "scratch", "--batch-size", "4", "--grad-accum", "2",
          "--log-every", "1", "--val-every", "2", "--save-every", "100", "--val-batches", "1"]


def test_resume_is_exact_and_reads_the_train_state_only_through_load_checkpoint(toy, tmp_path, monkeypatch):
    run(RESUME + ["--data", toy, "--out", str(tmp_path / "full"), "--steps", "8"])
    run(RESUME + ["--data", toy, "--out", str(tmp_path / "cut"), "--steps", "4"])
    real_load, real_ckpt = torch.load, train.load_checkpoint

    def no_pickle(*a, **k):
        raise AssertionError("train.py called torch.load itself")

    def through_model(*a, **k):                       # machinery.checkpoints owns the (pickle-free) format
        monkeypatch.setattr(torch, "load", real_load)
        try:
            return real_ckpt(*a, **k)
        finally:
            monkeypatch.setattr(torch, "load", no_pickle)
    monkeypatch.setattr(torch, "load", no_pickle)
    monkeypatch.setattr(train, "load_checkpoint", through_model)
    run(RESUME + ["--data", toy, "--out", str(tmp_path / "cut"), "--steps", "8", "--resume"])
    a, b = (read_metrics(str(tmp_path / k)) for k in ("full", "cut"))
    assert [r["step"] for r in b] == list(range(1, 9))
    assert [r["total"] for r in a] == [r["total"] for r in b]                # the same loss curve, every step
    wa, wb = weights(str(tmp_path / "full")), weights(str(tmp_path / "cut"))
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


def test_vision_dropout_masks_do_not_move_with_the_validation_interval(toy, tmp_path):
    """The study's explicit recipe validates less often than the main job's rows: the samples vision_dropout hides are
    keyed by (seed, step, micro-step, position), so validating every step or never trains the same weights (drawn
    from the global RNG they moved with every validation batch), and rank 1 of 2 draws its slots of the same batch."""
    from machinery.runs import dropout_noise
    for every in ("1", "100"):
        run(RESUME + ["--data", toy, "--out", str(tmp_path / every), "--steps", "4", "--vision-dropout", "0.5",
                      "--val-every", every])
    wa, wb = weights(str(tmp_path / "1")), weights(str(tmp_path / "100"))
    assert all(torch.equal(wa[k], wb[k]) for k in wa)
    whole = dropout_noise(0, 3, 1, torch.arange(8), 8)
    assert torch.equal(dropout_noise(0, 3, 1, torch.tensor([1, 3, 5, 7]), 8), whole[1::2])
    assert not torch.equal(dropout_noise(0, 4, 1, torch.arange(8), 8), whole)          # a new draw every step
    assert ((whole >= 0) & (whole < 1)).all()


def test_z_store_is_the_frozen_vlms_tokens_of_every_frame_and_changes_no_weight(chain, toy, tmp_path, capsys):
    """--z-store (machinery/zstore.py): the first run writes every frame's Z, U (checked against the VLM run on that
    one frame alone), a second run only reads it, both train the weights a run without it trains; a store of other
    VLM weights is rebuilt; refusals are one line and leave a foreign file as it was."""
    from machinery.zstore import _read
    base = ["--regime", "explicit", "--fusion", "concat", "--init", chain["implicit"], "--data", toy,
            "--cache-z"] + FAST
    store = str(tmp_path / "z" / "ccf.safetensors")
    run(base + ["--out", str(tmp_path / "plain")])
    run(base + ["--out", str(tmp_path / "built"), "--z-store", store])
    assert "60 frames through the frozen VLM" in capsys.readouterr().out           # 5 episodes x 12 frames
    first = open(store, "rb").read()
    run(base + ["--out", str(tmp_path / "read"), "--z-store", store])
    assert "60 frames read from" in capsys.readouterr().out and open(store, "rb").read() == first
    w = [weights(str(tmp_path / k)) for k in ("plain", "built", "read")]
    assert all(torch.equal(w[0][k], v[k]) for v in w[1:] for k in w[0])
    d, xvla = _read(store), pol.load_policy(chain["implicit"])[0].xvla            # the run's frozen VLM, eval mode
    m = xvla.cfg
    view = data.TrainView(toy, data.DataConfig(image_size=m.image_size, max_len=m.max_text_len, num_views=m.num_views))
    i = view.index.index((2, 7))                                   # episode position 2, frame 7
    item = view[i]
    with torch.no_grad():
        ref = xvla.eval().forward_vlm(item["input_ids"][None], item["images"][None], item["image_mask"][None])
    row = [j for j, (e, f) in enumerate(d["keys"].tolist()) if (e, f) == (int(item["episode_index"]), 7)]
    assert len(row) == 1 and torch.allclose(d["Z"][row[0]], ref["vlm_features"][0], atol=1e-6)
    assert torch.allclose(d["U"][row[0]], ref["aux_visual_inputs"][0], atol=1e-6)
    run(["--regime", "control", "--stage", "explicit", "--init", chain["dist"], "--data", toy, "--cache-z",
         "--out", str(tmp_path / "other"), "--z-store", store] + FAST)         # stage-1 VLM != stage-2 VLM
    assert "60 frames through the frozen VLM" in capsys.readouterr().out and _read(store)["key"] != d["key"]
    with pytest.raises(ValueError, match="^--z-store .*needs --cache-z"):
        run([a for a in base if a != "--cache-z"] + ["--out", str(tmp_path / "x"), "--z-store", store])
    foreign = tmp_path / "notes.txt"
    foreign.write_text("mine")
    with pytest.raises(ValueError, match="^--z-store .*other than a Z store"):
        run(base + ["--out", str(tmp_path / "y"), "--z-store", str(foreign)])
    assert foreign.read_text() == "mine" and not (tmp_path / "x").exists()


def test_train_state_is_plain_data(chain):
    """What save_checkpoint must store without pickle: tensors, numbers, strings, None in dicts and lists."""
    def plain(x):
        if isinstance(x, dict):
            return all(isinstance(k, (str, int)) and plain(v) for k, v in x.items())
        if isinstance(x, (list, tuple)):
            return all(plain(v) for v in x)
        return x is None or isinstance(x, (torch.Tensor, bool, int, float, str))
    state = load_checkpoint(chain["implicit"])[2]
    assert plain(state) and set(state) == {"step", "optimizer", "rng", "train"}
    assert state["rng"][0]["torch"].dtype == torch.uint8


def test_resume_refuses_a_changed_run_and_applies_more_steps(toy, tmp_path):
    """README "Safety and failure behaviour": a flag that differs from the saved run is named and refused, nothing
    is written; more --steps (and the intervals) are applied."""
    out = str(tmp_path / "r")
    base = ["--regime", "baseline", "--init", "scratch", "--data", toy, "--out", out, "--batch-size", "4"]
    run(base + ["--steps", "2"])
    before = snapshot(out)
    other = str(tmp_path / "other")
    shutil.copytree(toy, other)
    for extra, flag in ((["--lr", "0.01"], "--lr"), (["--batch-size", "8"], "--batch-size"),
                        (["--data", other], "--data"), (["--seed", "3"], "--seed"), (["--val-fraction", "0.3"],
                        "--val-fraction"), (["--regime", "control"], "--regime")):
        argv = base + ["--steps", "4", "--resume"] + extra
        if extra[0] == "--regime":
            argv = ["--regime", "control"] + argv[2:]
        with pytest.raises(ValueError, match=f"was trained with {flag} .*this command gives"):
            run(argv)
        assert snapshot(out) == before, flag
    with pytest.raises(ValueError, match="already at step 2"):
        run(base + ["--steps", "1", "--resume"])
    run(base + ["--steps", "3", "--resume"])                                # more steps: applied
    assert config(out)["step"] == 3 and config(out)["train"]["steps"] == 3


def test_ddp_two_gloo_processes_match_one_process(toy, tmp_path):
    common = ["train.py", "--regime", "baseline", "--stage", "adapt", "--init", "scratch", "--data", toy,
              "--batch-size", "8", "--steps", "2", "--log-every", "1", "--val-every", "100", "--save-every", "100"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    env.pop("RANK", None)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"]
    r = subprocess.run(cmd + common + ["--out", str(tmp_path / "ddp")], cwd=ROOT, env=env, capture_output=True,
                       text=True, timeout=240)
    assert r.returncode == 0, r.stderr[-3000:]
    run(common[1:] + ["--out", str(tmp_path / "one")])
    ddp, one = read_metrics(str(tmp_path / "ddp")), read_metrics(str(tmp_path / "one"))
    assert [r["step"] for r in ddp] == [1, 2]
    assert ddp[0]["total"] == pytest.approx(one[0]["total"], rel=1e-5)       # same global batch, same noise
    assert ddp[1]["total"] == pytest.approx(one[1]["total"], rel=1e-4)       # after one all-reduced update


# ---------------------------------------------------------------- refusals: one line, nothing written

def test_bad_input_is_refused_without_touching_outputs(chain, toy, tmp_path):
    before = snapshot(chain["base"])
    with pytest.raises(FileExistsError, match="--resume"):
        run(["--regime", "baseline", "--init", chain["adapt"], "--data", toy, "--out", chain["base"]])
    with pytest.raises(ValueError, match="was trained with --regime 'baseline'"):
        run(["--regime", "control", "--resume", "--data", toy, "--out", chain["base"]])
    assert snapshot(chain["base"]) == before
    with pytest.raises(ValueError, match="no visual-thought decoder"):
        run(["--regime", "implicit", "--init", chain["base"], "--data", toy, "--out", str(tmp_path / "x")])
    with pytest.raises(ValueError, match="only applies to --regime explicit"):
        run(["--regime", "implicit", "--fusion", "concat", "--init", chain["dist"], "--out", str(tmp_path / "y")])
    with pytest.raises(ValueError, match="--stage"):
        run(["--regime", "baseline", "--stage", "2", "--out", str(tmp_path / "z")])
    with pytest.raises(FileNotFoundError, match="--init"):
        run(["--regime", "baseline", "--init", str(tmp_path / "nope"), "--out", str(tmp_path / "w")])
    assert not any(os.path.exists(tmp_path / k) for k in "xyzw")


@pytest.mark.parametrize("flag,value", [("--batch-size", "0"), ("--grad-accum", "0"), ("--save-every", "0"),
                                        ("--log-every", "0"), ("--val-every", "0"), ("--steps", "0"),
                                        ("--steps", "-1"), ("--val-fraction", "-0.5"), ("--val-fraction", "1"),
                                        ("--lr", "nan"), ("--lr", "0"), ("--warmup", "-1"), ("--val-batches", "0"),
                                        ("--seed", "-1"), ("--early-repeat", "0"), ("--grad-clip", "inf"),
                                        ("--lambdas", "dino=x"), ("--layers", "-1"), ("--num-workers", "-2"),
                                        ("--vision-dropout", "1"), ("--vision-dropout", "-0.1")])
def test_every_value_flag_is_checked_before_work(toy, tmp_path, flag, value):
    """A bad value is named in one line before anything is read or written (no ZeroDivision)."""
    out = tmp_path / "o"
    with pytest.raises(ValueError, match=f"^{flag} {value}"):
        run(["--regime", "baseline", "--init", "scratch", "--data", toy, "--out", str(out), flag, value])
    assert not out.exists()


def test_cli_refusal_is_one_line_with_exit_code_2(toy, tmp_path):
    r = subprocess.run([sys.executable, "train.py", "--regime", "baseline", "--data", toy, "--out",
                        str(tmp_path / "o"), "--batch-size", "0"], cwd=ROOT, capture_output=True, text=True,
                       env=dict(os.environ, OMP_NUM_THREADS="1"), timeout=120)
    assert r.returncode == 2 and r.stderr.strip().splitlines() == ["error: --batch-size 0: must be an integer >= 1"]


def test_out_must_be_new_empty_or_this_run(toy, tmp_path):
    """An unrelated non-empty --out (a user's config.json and metrics.csv) is refused and left byte for byte as it
    was; --force writes into it."""
    out = tmp_path / "mine"
    out.mkdir()
    (out / "config.json").write_text('{"my": "settings"}')
    (out / "metrics.csv").write_text("step,mine\n1,2\n")
    before = snapshot(str(out))
    argv = ["--regime", "baseline", "--init", "scratch", "--data", toy, "--out", str(out), "--steps", "1",
            "--batch-size", "4"]
    with pytest.raises(FileExistsError, match="not empty and not a train.py run folder.*--force"):
        run(argv)
    assert snapshot(str(out)) == before
    with pytest.raises(FileNotFoundError, match="holds no train.py checkpoint"):
        run(argv + ["--resume"])
    assert snapshot(str(out)) == before
    run(argv + ["--force"])
    assert config(str(out))["regime"] == "baseline"
    assert [r["step"] for r in read_metrics(str(out), None)] == [1, 1]  # the user's row is not appended to
    # a train.py run that stopped before its first checkpoint left only its own logs: it starts afresh
    early = tmp_path / "early"
    early.mkdir()
    shutil.copy(out / "metrics.csv", early / "metrics.csv")
    (early / ".val.json.tmp-123").write_text("")                            # a write cut short
    run(argv[:7] + [str(early)] + argv[8:])
    assert config(str(early))["step"] == 1
    alone = tmp_path / "alone"                                                # ... but a user's own metrics.csv
    alone.mkdir()
    (alone / "metrics.csv").write_text("step,mine\n1,2\n")
    with pytest.raises(FileExistsError, match="not a train.py run folder"):
        run(argv[:7] + [str(alone)] + argv[8:])
    assert (alone / "metrics.csv").read_text() == "step,mine\n1,2\n"


# ---------------------------------------------------------------- non-finite data, weights and losses

class Corrupt(torch.utils.data.Dataset):
    """The training view, with `field` of every sample replaced by fn(field) once `after` samples were read."""

    def __init__(self, view, field, fn, after):
        self.view, self.field, self.fn, self.after, self.n = view, field, fn, after, 0

    def __len__(self):
        return len(self.view)

    def __getitem__(self, i):
        item, self.n = self.view[i], self.n + 1
        if self.n > self.after:
            item[self.field] = self.fn(item[self.field])
        return item


def _corrupt_run(toy, tmp_path, field, fn):
    out = str(tmp_path / "o")
    argv = ["--regime", "baseline", "--init", "scratch", "--data", toy, "--out", out, "--batch-size", "4",
            "--steps", "4", "--save-every", "1", "--log-every", "1", "--val-every", "100"]
    args = train.parse_args(argv)
    tr, va, conf = train.build_data(args, XVLAConfig.preset("tiny"), None)
    with pytest.raises(ValueError) as e:
        train.run(args, data=(Corrupt(tr, field, fn, after=4), va, conf))   # step 1 is clean and saved
    return out, str(e.value)


def test_a_non_finite_batch_stops_the_run_naming_field_and_frame(toy, tmp_path):
    def nan_one(a):
        a = a.clone()
        a[0, 0] = float("nan")
        return a
    out, msg = _corrupt_run(toy, tmp_path, "action", nan_one)
    assert msg.startswith("batch field 'action' holds NaN/inf at episode ") and " frame " in msg
    assert config(out)["step"] == 1 and all(torch.isfinite(v).all() for v in weights(out).values())


def test_a_non_finite_loss_stops_the_run_before_saving(toy, tmp_path):
    out, msg = _corrupt_run(toy, tmp_path, "action", lambda a: a * 1e25)     # finite data, inf loss (500 * 1e50)
    assert "became NaN/inf at step 2" in msg and "keeps step 1" in msg
    assert config(out)["step"] == 1 and all(torch.isfinite(v).all() for v in weights(out).values())
    assert [r["step"] for r in read_metrics(out)] == [1]              # no row of the bad step either


def test_init_from_non_finite_weights_is_refused(chain, toy, tmp_path):
    bad = tmp_path / "bad"
    shutil.copytree(chain["base"], bad)
    w = weights(str(bad))
    key = sorted(k for k in w if k.startswith("model.transformer."))[0]
    w[key] = w[key].clone().fill_(float("inf"))
    save_safetensors(w, str(bad / "model.safetensors"))
    with pytest.raises(CheckpointError, match=f"tensor '{key}' holds NaN or infinite values"):
        run(["--regime", "control", "--init", str(bad), "--data", toy, "--out", str(tmp_path / "o")] + FAST)
    assert not (tmp_path / "o").exists()


# ---------------------------------------------------------------- presets, schedule, optimizer, data

def test_thesis_presets_and_schedule():
    P = lambda key, g="cedirnet": train.train_preset("thesis", key, g)
    a, b = P("baseline/adapt"), P("baseline/task")
    assert (a.steps, a.batch_size, a.lr) == (45000, 64, 1e-4)                 # §7.2 adaptation
    assert (b.steps, b.batch_size, b.lr, b.lr_min, b.decay_steps) == (15000, 64, 1e-4, 1e-5, 30000)
    assert (P("implicit/1", "dino").steps, P("implicit/1").steps, P("implicit/1").lr) == (3000, 2500, 1e-3)
    for key, n in (("implicit/2", 3000), ("control/implicit", 3000), ("explicit/fusion", 4000),
                   ("explicit/hidden", 4000), ("control/explicit", 4000)):
        c = P(key)
        assert (c.steps, c.batch_size, c.lr) == (n, 16, 5e-5), key
    assert (b.betas, b.weight_decay, b.grad_clip, b.vlm_lr_mult) == ((0.9, 0.99), 0.0, 10.0, 0.1)   # LeRobot X-VLA
    # warmup then cosine, by hand: step 15000 of the task baseline = 1e-5 + 0.5*9e-5*(1 + cos(pi*14000/29000))
    lr = lambda s: b.lr * train.lr_factor(s, b)
    assert lr(0) == pytest.approx(1e-7) and lr(999) == pytest.approx(1e-4)
    assert lr(15000) == pytest.approx(1e-5 + 0.5 * 9e-5 * (1 + math.cos(math.pi * 14000 / 29000)))
    assert lr(30000) == pytest.approx(1e-5) and lr(40000) == pytest.approx(1e-5)


def test_optimizer_puts_the_vlm_at_a_tenth_of_the_lr():
    policy = pol.Policy(XVLA(XVLAConfig.preset("tiny")), parts={"vlm", "transformer"})
    opt = train.make_optimizer(policy, train.train_preset("thesis", "baseline/task"))
    rest, vlm = opt.param_groups
    assert (rest["lr"], vlm["lr"]) == (1e-4, 1e-4 * 0.1)                      # facts X7.6
    assert sum(p.numel() for p in vlm["params"]) == sum(p.numel() for p in policy.xvla.vlm.parameters())


def test_optimizer_gives_the_new_fusion_module_its_own_lr():
    """--fusion-lr-mult: P_g, E_pos^g and the gates (the parameters the explicit stage adds) at mult x lr, the rest
    of what trains at lr (the VLM is frozen in this stage, so it has no group)."""
    policy, _ = pol.build_policy(None, decoders="new", fusion_mode="concat-gated",
                              parts=("transformer", "decoder", "fusion"))
    fusion = sum(p.numel() for p in policy.fusion.parameters())
    tc = dataclasses.replace(train.train_preset("thesis", "explicit/fusion"), fusion_lr_mult=20.0)
    rest, fus = train.make_optimizer(policy, tc).param_groups
    assert (rest["lr"], fus["lr"]) == (5e-5, 5e-5 * 20)
    assert sum(p.numel() for p in fus["params"]) == fusion > 0
    assert sum(p.numel() for p in rest["params"]) == sum(p.numel() for n, p in policy.named_parameters()
                                                         if p.requires_grad and not n.startswith("fusion."))
    same = train.make_optimizer(policy, train.train_preset("thesis", "explicit/fusion")).param_groups
    assert [g["lr"] for g in same] == [5e-5, 5e-5]                            # default: the thesis's one lr


def test_early_frame_oversampling_reaches_only_the_training_split(toy, tmp_path):
    """--early-frames/--early-repeat (the multicolour decision frames): 5 episodes of 12 frames at 7.5 Hz, one held
    out; the first 3 frames of each training episode are drawn twice as often, validation is untouched."""
    argv = ["--regime", "baseline", "--init", "scratch", "--data", toy, "--out", str(tmp_path / "o")]
    a = train.parse_args(argv + ["--early-frames", "3", "--early-repeat", "2"])
    tr, va, _ = train.build_data(a, XVLAConfig.preset("tiny"), pol.make_tokenizer(XVLAConfig.preset("tiny")))
    assert (len(tr), len(va)) == (4 * 12 + 4 * 3, 12)
    plain, _, _ = train.build_data(train.parse_args(argv), XVLAConfig.preset("tiny"), None)
    assert len(plain) == 4 * 12
    with pytest.raises(ValueError, match="--early-repeat 0"):
        run(argv + ["--early-frames", "3", "--early-repeat", "0"] + FAST)
    assert not os.path.exists(str(tmp_path / "o" / "model.safetensors"))
