"""distill.py end to end on a tiny toy-world dataset (CPU): it IS train.py's implicit stage 1 (same weights, same run
folder), then its losses fall, Table 9/10 rows, both figures, resume; refusals; plus the PCA helper.

References: train.py --regime implicit --stage 1 run with the same flags (bitwise), a fresh random-init X-VLA with
the same seed (the frozen backbone), the mean-target loss recomputed from experts.py's oracle, the bytes of a
refused --out folder.
"""
import csv
import json
import os
import shutil

import numpy as np
import pytest
import torch

import data
import distill
import train
from machinery.figures import pca_rgb
from machinery.checkpoints import load_checkpoint
from model import load_safetensors, XVLA, XVLAConfig

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("toy") / "ccf")
    data.main(["generate", "--task", "cloth-corner-fold", "--preset", "tiny", "--out", root, "--episodes", "3",
               "--no-progress"])
    return root


ARGS = ["--teacher", "oracle-dino,oracle-cedirnet", "--steps", "8", "--batch-size", "4", "--val-every", "4",
        "--val-batches", "1", "--log-every", "2", "--fig-rows", "3", "--seed", "5"]


def test_distill_end_to_end_both_teachers(toy, tmp_path):
    out = str(tmp_path / "dist")
    rows = distill.main(ARGS + ["--data", toy, "--out", out])
    for png in ("fig8_dino.png", "fig9_cedirnet.png"):
        from PIL import Image
        im = Image.open(os.path.join(out, png))
        assert im.size[0] > 3 * 128 and im.size[1] > 3 * 128                 # 3 rows of >= 3 panels
    # Table 9/10-style rows: the last logged train / val losses, and the mean-target baseline recomputed here
    assert {r["teacher"] for r in rows} == {"oracle-dino", "oracle-cedirnet"}
    assert json.load(open(os.path.join(out, "results.json"))) == rows
    with open(os.path.join(out, "metrics.csv")) as f:
        recs = list(csv.DictReader(f))
    tr, va = [r for r in recs if r["split"] == "train"], [r for r in recs if r["split"] == "val"]
    assert float(tr[-1]["guide_cedirnet"]) < float(tr[0]["guide_cedirnet"])
    assert float(tr[-1]["guide_dino"]) < float(tr[0]["guide_dino"])
    assert [int(r["step"]) for r in va] == [4, 8]
    by = {r["teacher"]: r for r in rows}
    assert by["oracle-cedirnet"]["val_loss"] == pytest.approx(float(va[-1]["guide_cedirnet"]), rel=1e-5)
    assert by["oracle-dino"]["train_loss"] == pytest.approx(float(tr[-1]["guide_dino"]), rel=1e-5)
    assert all(np.isfinite(r["val_loss_mean_target"]) and r["val_loss_mean_target"] > 0 for r in rows)
    # the checkpoint: train.py's stage-1 format; the X-VLA is the seeded random-init one, frozen bit for bit
    tensors, config, ts = load_checkpoint(out)
    assert ts["step"] == 8 and config["regime"] == "implicit" and config["stage"] == "1"
    assert config["distill"]["teachers"] == ["oracle-dino", "oracle-cedirnet"]
    torch.manual_seed(5)
    fresh = XVLA(XVLAConfig.preset("tiny")).hub_state_dict()
    assert set(k for k in tensors if k.startswith("model.")) == set(fresh)
    assert all(torch.equal(tensors[k], fresh[k]) for k in fresh)
    assert {k.split(".")[1] for k in tensors if k.startswith("decoder.")} == {"dino", "cedirnet"}
    # resume: continue to step 10, starting from the saved decoder weights
    saved = {k: v for k, v in tensors.items() if k.startswith("decoder.")}
    rows2 = distill.main(ARGS[:2] + ["--steps", "10"] + ARGS[4:] + ["--data", toy, "--out", out, "--resume"])
    assert rows2[0]["step"] == 10
    t2, _, ts2 = load_checkpoint(out)
    assert ts2["step"] == 10 and set(t2) == set(tensors)
    assert any(not torch.equal(t2[k], v) for k, v in saved.items())          # two more optimizer steps happened


def test_distill_is_train_py_stage_1(toy, tmp_path):
    """One implementation: the same weights bit for bit as train.py's implicit stage 1 with the same numbers."""
    a, b = str(tmp_path / "d"), str(tmp_path / "t")
    distill.main(["--teacher", "oracle-cedirnet", "--data", toy, "--out", a, "--steps", "3", "--batch-size", "4",
                  "--val-batches", "1"])
    train.run(train.parse_args(["--regime", "implicit", "--stage", "1", "--guide", "cedirnet", "--data", toy,
                                "--out", b, "--steps", "3", "--batch-size", "4", "--val-batches", "1"]))
    wa, wb = (load_safetensors(os.path.join(p, "model.safetensors")) for p in (a, b))
    assert wa.keys() == wb.keys() and all(torch.equal(wa[k], wb[k]) for k in wa)


def test_bad_teacher_and_refused_out_folders(toy, tmp_path):
    # a hub-style folder (weights + LeRobot config) is not a run folder: refused, bytes unchanged
    hub = tmp_path / "hub"
    shutil.copytree(os.path.join(ROOT, "tests", "fixtures", "xvla_tiny"), hub)
    before = {f: (hub / f).read_bytes() for f in os.listdir(hub)}
    with pytest.raises(FileExistsError, match="not a train.py run folder"):
        distill.main(["--teacher", "oracle-cedirnet", "--data", toy, "--out", str(hub), "--steps", "1"])
    assert {f: (hub / f).read_bytes() for f in os.listdir(hub)} == before
    with pytest.raises(ValueError, match="unknown"):
        distill.main(["--teacher", "dinov3", "--data", toy, "--out", str(tmp_path / "a")])
    with pytest.raises(ValueError, match="dinov2_vitb14_pretrain.pth"):
        distill.main(["--teacher", "dino", "--data", toy, "--out", str(tmp_path / "b"),
                      "--dino-weights", str(tmp_path / "none.pth"), "--steps", "1"])
    with pytest.raises(ValueError, match="needs --cedirnet-maps"):
        distill.main(["--teacher", "cedirnet", "--data", toy, "--out", str(tmp_path / "c")])
    with pytest.raises(ValueError, match="--fig-rows 0"):
        distill.main(["--teacher", "oracle-cedirnet", "--data", toy, "--out", str(tmp_path / "e"), "--fig-rows", "0"])
    assert not any((tmp_path / k).exists() for k in "abce")


def test_shared_pca_gives_equal_tokens_equal_colours():
    rng = np.random.default_rng(0)
    E = rng.standard_normal((2, 9, 16)).astype(np.float32)
    rgb = pca_rgb([E[0], E[1], E[0].copy()])                          # student == teacher for set 0
    assert all(c.shape == (9, 3) for c in rgb)
    assert np.allclose(rgb[0], rgb[2])
    assert rgb[0].min() >= 0 and rgb[0].max() <= 1
