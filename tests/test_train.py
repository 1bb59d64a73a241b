"""train.py: every regime of the thesis runs and trains exactly the parts §6.3 / §7.2 say, resume is exact, DDP equals
one process. The data is a tiny toy-world folder written with data.py's own ToyWriter (synthetic frames with corner
and segmentation annotations), read back through data.py's TrainView like any toy dataset.

References: the checkpoints before and after each run (a frozen part must be bit-identical, a trained part must
differ), an uninterrupted run (for resume), a single-process run on the same global batch (for DDP), the plain
model.py XVLA loaded from an implicit checkpoint (the action interface), and the §7.2 numbers. Bare "§x.y" are
thesis sections; "facts X3" is a section of docs/facts.md (upstream X-VLA facts, each with its source).
"""
import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

import data
import train
from model import XVLA, XVLAConfig, load_safetensors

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


def run(argv):
    return train.run(train.parse_args(argv))


FAST = ["--steps", "3", "--batch-size", "4", "--log-every", "1", "--val-every", "3", "--save-every", "3",
        "--val-batches", "2"]


@pytest.fixture(scope="module")
def chain(toy, tmp_path_factory):
    """The thesis's order: adaptation -> task baseline -> decoder (stage 1) -> control / implicit -> explicit."""
    d = tmp_path_factory.mktemp("runs")
    out = {k: str(d / k) for k in ("adapt", "base", "dist", "dist2", "control", "control_dec", "implicit")}
    run(["--regime", "baseline", "--stage", "adapt", "--init", "scratch", "--data", toy, "--out", out["adapt"]] + FAST)
    run(["--regime", "baseline", "--init", out["adapt"], "--data", toy, "--out", out["base"]] + FAST)
    run(["--regime", "implicit", "--stage", "1", "--guide", "cedirnet+dino", "--init", out["base"], "--data", toy,
         "--out", out["dist"]] + FAST)
    run(["--regime", "implicit", "--stage", "1", "--guide", "cedirnet+dino", "--init", out["dist"], "--data", toy,
         "--out", out["dist2"]] + FAST)
    run(["--regime", "control", "--init", out["base"], "--data", toy, "--out", out["control"]] + FAST)
    run(["--regime", "control", "--init", out["dist"], "--data", toy, "--out", out["control_dec"]] + FAST)
    run(["--regime", "implicit", "--init", out["dist"], "--data", toy, "--out", out["implicit"]] + FAST)
    for mode in ("concat", "concat-gated", "selected", "selected-gated", "hidden"):
        out[mode] = str(d / mode)
        run(["--regime", "explicit", "--fusion", mode, "--init", out["implicit"], "--data", toy,
             "--out", out[mode]] + FAST)
    return out


def weights(path):
    return load_safetensors(os.path.join(path, "model.safetensors"))


def group(sd, prefix):
    return {k: v for k, v in sd.items() if k.startswith(prefix)}


def identical(a, b, prefix):
    ga, gb = group(a, prefix), group(b, prefix)
    assert ga and ga.keys() == gb.keys(), f"{prefix}: key sets differ or are empty"
    return all(torch.equal(ga[k], gb[k]) for k in ga)


def changed(a, b, prefix):
    return not identical(a, b, prefix)


def test_baseline_adaptation_and_task_stage(chain):
    adapt, base = weights(chain["adapt"]), weights(chain["base"])
    # the hub layout of model.py's XVLA, nothing else (no decoder/fusion in the baseline)
    assert list(group(base, "model.").keys()) and set(base) == set(XVLA(XVLAConfig.preset("tiny")).hub_state_dict())
    assert changed(adapt, base, "model.vlm.") and changed(adapt, base, "model.transformer.")   # Eq. 37: all of X-VLA
    cfg = train.load_checkpoint(chain["base"], with_train_state=False)[1]
    assert cfg["regime"] == "baseline" and cfg["stage"] == "task" and cfg["domain_id"] == 29   # num_domains - 1
    assert len(cfg["norm_stats"]["proprio_mean"]) == 20 and len(cfg["norm_stats"]["proprio_std"]) == 20
    assert cfg["lineage"] == ["baseline/adapt"] and cfg["step"] == 3
    assert os.path.isfile(os.path.join(chain["base"], "train_state.pt"))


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
    val = train.read_metrics(chain["control_dec"], "val")[-1]
    assert val["guide_cedirnet"] > 0 and val["total"] == pytest.approx(val["act"], rel=1e-5)


def test_implicit_stage2_trains_everything_and_keeps_the_action_interface(chain, toy):
    dist, imp = weights(chain["dist"]), weights(chain["implicit"])
    for p in ("model.vlm.", "model.transformer.", "decoder.cedirnet.", "decoder.dino."):
        assert changed(dist, imp, p), p                                       # Eq. 39: joint
    assert not group(imp, "fusion.")
    # the plain X-VLA loaded from the implicit checkpoint is the policy: same actions as train.py's Policy
    xvla, _ = XVLA.from_pretrained(chain["implicit"])
    policy, cfg = train.load_policy(chain["implicit"])
    assert policy.fusion is None and not policy.injects()
    view = data.TrainView(data.open_dataset(toy), data.DataConfig.preset("tiny"), [0],
                          stats=cfg["norm_stats"], tokenizer=train.make_tokenizer(train.parse_args(
                              ["--regime", "control", "--out", "x"]), xvla.cfg))
    batch = train.to_device(torch.utils.data.default_collate([view[0], view[5]]), torch.device("cpu"), 29)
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


@pytest.mark.parametrize("mode", ["concat", "concat-gated", "selected", "selected-gated", "hidden"])
def test_explicit_freezes_the_vlm_and_trains_action_module_fusion_decoder(chain, mode):
    imp, ex = weights(chain["implicit"]), weights(chain[mode])
    assert changed(imp, ex, "model.transformer.") and changed(imp, ex, "decoder.cedirnet.")
    cfg = train.load_checkpoint(chain[mode], with_train_state=False)[1]
    if mode == "hidden":                        # the implicit objective continued: L_guide still reaches the VLM
        assert changed(imp, ex, "model.vlm.")
        assert not group(ex, "fusion.") and cfg["fusion"] is None and cfg["fusion_mode"] == "hidden"
        return
    assert identical(imp, ex, "model.vlm.")                                   # Eq. 40: VLM frozen, bit-identical
    assert cfg["fusion"]["mode"] == mode and tuple(cfg["fusion"]["layers"]) == (1, 3)
    assert ex["fusion.pos_g"].abs().sum() > 0                                 # trained from its zero init
    if mode == "concat-gated":
        assert ex["fusion.gate.fc2.weight"].abs().sum() > 0                   # the gate's zero-init layer trained
    if mode == "selected-gated":
        assert all(ex[f"fusion.gates.{i}.fc2.weight"].abs().sum() > 0 for i in range(2))


def test_frozen_parts_run_in_eval_mode():
    policy = train.Policy(XVLA(XVLAConfig.preset("tiny")), parts={"transformer"}).train()
    assert policy.training and policy.xvla.transformer.training and not policy.xvla.vlm.training
    assert not any(p.requires_grad for p in policy.xvla.vlm.parameters())
    assert all(p.requires_grad for p in policy.xvla.transformer.parameters())


def test_hidden_with_freeze_vlm_keeps_the_vlm(chain, toy, tmp_path):
    out = str(tmp_path / "hf")
    run(["--regime", "explicit", "--fusion", "hidden", "--freeze-vlm", "--init", chain["implicit"], "--data", toy,
         "--out", out, "--steps", "1", "--batch-size", "4"])
    imp, ex = weights(chain["implicit"]), weights(out)
    assert identical(imp, ex, "model.vlm.") and changed(imp, ex, "model.transformer.")
    assert train.load_checkpoint(out, with_train_state=False)[1]["trainable"] == ["decoder", "transformer"]


def test_parameter_table_shows_the_freezing(toy, tmp_path, capsys, chain):
    run(["--regime", "explicit", "--fusion", "selected", "--init", chain["implicit"], "--data", toy,
         "--out", str(tmp_path / "e"), "--steps", "1", "--batch-size", "4"])
    lines = {l.split()[0]: l.split()[1:] for l in capsys.readouterr().out.splitlines()
             if l.split() and l.split()[0] in ("vlm", "transformer", "fusion", "decoder.cedirnet")}
    assert lines["vlm"][0] == "0" and lines["transformer"][0] == lines["transformer"][1] != "0"
    assert lines["fusion"][0] == lines["fusion"][1] != "0" and lines["decoder.cedirnet"][0] != "0"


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
    cfg = train.load_checkpoint(out, with_train_state=False)[1]
    assert cfg["model"]["chunk"] == 6 and cfg["model"]["num_domains"] == 3 and cfg["domain_id"] == 2


def test_resume_is_exact(toy, tmp_path):
    common = ["--regime", "baseline", "--stage", "adapt", "--init", "scratch", "--data", toy, "--batch-size", "4",
              "--grad-accum", "2", "--log-every", "1", "--val-every", "2", "--save-every", "100", "--val-batches", "1"]
    run(common + ["--out", str(tmp_path / "full"), "--steps", "8"])
    run(common + ["--out", str(tmp_path / "cut"), "--steps", "4"])
    run(common + ["--out", str(tmp_path / "cut"), "--steps", "8", "--resume"])
    a, b = (train.read_metrics(str(tmp_path / k)) for k in ("full", "cut"))
    assert [r["step"] for r in b] == list(range(1, 9))
    assert [r["total"] for r in a] == [r["total"] for r in b]                # the same loss curve, every step
    wa, wb = weights(str(tmp_path / "full")), weights(str(tmp_path / "cut"))
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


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
    ddp, one = train.read_metrics(str(tmp_path / "ddp")), train.read_metrics(str(tmp_path / "one"))
    assert [r["step"] for r in ddp] == [1, 2]
    assert ddp[0]["total"] == pytest.approx(one[0]["total"], rel=1e-5)       # same global batch, same noise
    assert ddp[1]["total"] == pytest.approx(one[1]["total"], rel=1e-4)       # after one all-reduced update


def test_bad_input_is_refused_without_touching_outputs(chain, toy, tmp_path):
    st = os.path.join(chain["base"], "model.safetensors")
    before = os.stat(st).st_mtime_ns
    with pytest.raises(FileExistsError, match="--resume"):
        run(["--regime", "baseline", "--init", chain["adapt"], "--data", toy, "--out", chain["base"]])
    assert os.stat(st).st_mtime_ns == before
    with pytest.raises(ValueError, match="was a regime='baseline' run"):
        run(["--regime", "control", "--resume", "--data", toy, "--out", chain["base"]])
    assert os.stat(st).st_mtime_ns == before
    with pytest.raises(ValueError, match="no visual-thought decoder"):
        run(["--regime", "implicit", "--init", chain["base"], "--data", toy, "--out", str(tmp_path / "x")])
    with pytest.raises(ValueError, match="only applies to --regime explicit"):
        run(["--regime", "implicit", "--fusion", "concat", "--init", chain["dist"], "--out", str(tmp_path / "y")])
    with pytest.raises(ValueError, match="--stage"):
        run(["--regime", "baseline", "--stage", "2", "--out", str(tmp_path / "z")])
    with pytest.raises(FileNotFoundError, match="--init"):
        run(["--regime", "baseline", "--init", str(tmp_path / "nope"), "--out", str(tmp_path / "w")])


def test_thesis_presets_and_schedule():
    P = lambda r, s, g="cedirnet": train.train_preset("thesis", r, s, g)
    a, b = P("baseline", "adapt"), P("baseline", "task")
    assert (a.steps, a.batch_size, a.lr) == (45000, 64, 1e-4)                 # §7.2 adaptation
    assert (b.steps, b.batch_size, b.lr, b.lr_min, b.decay_steps) == (15000, 64, 1e-4, 1e-5, 30000)
    assert (P("implicit", "1", "dino").steps, P("implicit", "1").steps, P("implicit", "1").lr) == (3000, 2500, 1e-3)
    for r, n in (("implicit", 3000), ("control", 3000), ("explicit", 4000)):
        c = P(r, "2" if r == "implicit" else "-")
        assert (c.steps, c.batch_size, c.lr) == (n, 16, 5e-5)
    assert (b.betas, b.weight_decay, b.grad_clip, b.vlm_lr_mult) == ((0.9, 0.99), 0.0, 10.0, 0.1)   # LeRobot X-VLA
    # warmup then cosine, by hand: step 15000 of the task baseline = 1e-5 + 0.5*9e-5*(1 + cos(pi*14000/29000))
    lr = lambda s: b.lr * train.lr_factor(s, b)
    assert lr(0) == pytest.approx(1e-7) and lr(999) == pytest.approx(1e-4)
    assert lr(15000) == pytest.approx(1e-5 + 0.5 * 9e-5 * (1 + math.cos(math.pi * 14000 / 29000)))
    assert lr(30000) == pytest.approx(1e-5) and lr(40000) == pytest.approx(1e-5)


def test_flow_noise_is_keyed_by_global_position():
    t, eps = train.flow_noise(1, 5, 0, torch.arange(8), 8, 30, 20, "cpu")
    t1, e1 = train.flow_noise(1, 5, 0, torch.tensor([1, 3, 5, 7]), 8, 30, 20, "cpu")   # rank 1 of 2
    assert torch.equal(t1, t[1::2]) and torch.equal(e1, eps[1::2])
    gaps = torch.sort(t).values.diff()
    assert torch.allclose(gaps, torch.full_like(gaps, 1 / 8), atol=1e-5)     # stratified: evenly spaced (facts X3)


def test_early_frame_oversampling_reaches_only_the_training_split(toy, tmp_path):
    """--early-frames/--early-repeat (the multicolour decision frames): 5 episodes of 12 frames at 7.5 Hz, one held
    out; the first 3 frames of each training episode are drawn twice as often, validation is untouched."""
    from model import XVLAConfig
    argv = ["--regime", "baseline", "--init", "scratch", "--data", toy, "--out", str(tmp_path / "o")]
    a = train.parse_args(argv + ["--early-frames", "3", "--early-repeat", "2"])
    tr, va, _ = train.build_data(a, XVLAConfig.preset("tiny"), train.make_tokenizer(a, XVLAConfig.preset("tiny")))
    assert (len(tr), len(va)) == (4 * 12 + 4 * 3, 12)
    plain, _, _ = train.build_data(train.parse_args(argv), XVLAConfig.preset("tiny"), None)
    assert len(plain) == 4 * 12
    with pytest.raises(ValueError, match="repeat >= 1"):
        run(argv + ["--early-frames", "3", "--early-repeat", "0"] + FAST)
    assert not os.path.exists(str(tmp_path / "o" / "model.safetensors"))
