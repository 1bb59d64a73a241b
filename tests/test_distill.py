"""distill.py end to end on a tiny toy-world dataset (CPU): losses fall, Table 9/10 rows, both figures, a checkpoint
train.py can read (decoders under `decoder.<name>.`, the frozen X-VLA unchanged), resume; plus the PCA helper."""
import csv
import json
import os

import numpy as np
import pytest
import torch

import data
import distill
from model import load_checkpoint, XVLA
from decoder import DecoderConfig, VisualThoughtDecoder


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("toy") / "ccf")
    data.main(["generate", "--task", "cloth-corner-fold", "--preset", "tiny", "--out", root, "--episodes", "3",
               "--no-progress"])
    return root


def test_distill_end_to_end_both_teachers(toy, tmp_path):
    out = str(tmp_path / "dist")
    args = ["--teacher", "oracle-dino,oracle-cedirnet", "--data", toy, "--out", out, "--steps", "8",
            "--batch-size", "4", "--val-every", "4", "--val-batches", "1", "--log-every", "2", "--no-tqdm",
            "--fig-rows", "3"]
    rows = distill.main(args)
    for png in ("fig8_dino.png", "fig9_cedirnet.png"):
        p = os.path.join(out, png)
        assert os.path.getsize(p) > 1000
        from PIL import Image
        im = Image.open(p)
        assert im.size[0] > 3 * 128 and im.size[1] > 3 * 128                 # 3 rows of >= 3 panels
    # Table 9/10-style rows, and the logged losses fell from the first to the last train interval
    assert {r["teacher"] for r in rows} == {"oracle-dino", "oracle-cedirnet"}
    assert all(np.isfinite([r["train_loss"], r["val_loss"], r["val_loss_mean_target"]]).all() for r in rows)
    assert json.load(open(os.path.join(out, "results.json"))) == rows
    with open(os.path.join(out, "metrics.csv")) as f:
        recs = list(csv.DictReader(f))
    train = [r for r in recs if r["split"] == "train"]
    assert float(train[-1]["cedirnet"]) < float(train[0]["cedirnet"])
    assert float(train[-1]["dino"]) < float(train[0]["dino"])
    assert [int(r["step"]) for r in recs if r["split"] == "val"] == [4, 8]

    # checkpoint: X-VLA in the hub layout and unchanged by distillation, decoders loadable from their configs
    tensors, config, ts = load_checkpoint(out)
    assert ts["step"] == 8
    x = XVLA.from_pretrained(out)[0]
    sd = x.hub_state_dict()
    assert set(k for k in tensors if k.startswith("model.")) == set(sd)
    torch.manual_seed(0)                                                      # the same random-init tiny backbone
    from model import XVLAConfig
    fresh = XVLA(XVLAConfig.preset("tiny")).hub_state_dict()
    assert all(torch.equal(tensors[k], fresh[k]) for k in fresh)             # frozen: bitwise unchanged
    for name in ("dino", "cedirnet"):
        dec = VisualThoughtDecoder(DecoderConfig.from_dict(config["decoders"][name]))
        pre = f"decoder.{name}."
        dec.load_state_dict({k[len(pre):]: v for k, v in tensors.items() if k.startswith(pre)}, strict=True)
    assert config["distill"]["teachers"] == ["oracle-dino", "oracle-cedirnet"]

    # resume: continue to step 10 from train_state.pt, starting from the saved decoder weights
    saved = {k: v for k, v in tensors.items() if k.startswith("decoder.")}
    rows2 = distill.main(args[:6] + ["--steps", "10"] + args[8:] + ["--resume"])
    assert rows2[0]["step"] == 10
    t2, _, ts2 = load_checkpoint(out)
    assert ts2["step"] == 10 and set(t2) == set(tensors)
    assert any(not torch.equal(t2[k], v) for k, v in saved.items())          # two more optimizer steps happened


def test_bad_teacher_and_missing_teacher_inputs(toy, tmp_path):
    # an existing run is never overwritten without --resume
    os.makedirs(tmp_path / "done")
    open(tmp_path / "done" / "train_state.pt", "wb").close()
    with pytest.raises(SystemExit, match="already holds a run"):
        distill.main(["--teacher", "oracle-cedirnet", "--data", toy, "--out", str(tmp_path / "done")])
    assert os.path.getsize(tmp_path / "done" / "train_state.pt") == 0
    with pytest.raises(SystemExit, match="unknown"):
        distill.main(["--teacher", "dinov3", "--data", toy, "--out", str(tmp_path / "a")])
    with pytest.raises(FileNotFoundError, match="dinov2_vitb14_pretrain.pth"):
        distill.main(["--teacher", "dino", "--data", toy, "--out", str(tmp_path / "b"),
                      "--dino-weights", str(tmp_path / "none.pth"), "--steps", "1"])


def test_shared_pca_gives_equal_tokens_equal_colours():
    rng = np.random.default_rng(0)
    E = rng.standard_normal((2, 9, 16)).astype(np.float32)
    rgb = distill.pca_rgb([E[0], E[1], E[0].copy()])                          # student == teacher for set 0
    assert all(c.shape == (9, 3) for c in rgb)
    assert np.allclose(rgb[0], rgb[2])
    assert rgb[0].min() >= 0 and rgb[0].max() <= 1
