"""experts.py: DINOv2 ViT-B/14 layout, strict loading and pos-embed rule; CeDiRNet targets and localisation;
toy-world oracle features; precomputed-map loading; the teacher cache. "facts E2.4" is that section of
docs/facts.md."""
import math
import os

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from conftest import FIXTURES
import experts
from experts import (DinoV2ViTB14, cedirnet_targets, localize_corners, interpolate_pos_embed, load_dinov2,
                     oracle_semantic_patch_features, oracle_direction_targets,
                     dinov2_preprocess, state_dict_lines)
from machinery.teacher_files import CeDiRNetMapFolder, TeacherCache

KEYS_FIXTURE = os.path.join(FIXTURES, "dinov2_vitb14_keys.txt")


def fixture_shapes():
    out = {}
    for line in open(KEYS_FIXTURE).read().splitlines():
        key, shape = line.split(" ", 1)
        out[key] = [int(d) for d in shape.strip("[]").split(",")]
    return out


# ---------------------------------------------------------------------------------------------- DINOv2

def test_keys_equal_official_fixture():
    with torch.device("meta"):
        m = DinoV2ViTB14()
    assert state_dict_lines(m) == open(KEYS_FIXTURE).read().splitlines()
    assert sum(v.numel() for v in m.state_dict().values()) == 86_580_480      # facts E2.4
    assert len(m.state_dict()) == 175


def test_keys_cli_prints_the_fixture():
    import subprocess, sys
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    out = subprocess.run([sys.executable, "experts.py", "keys"], cwd=root, capture_output=True, text=True, check=True)
    assert out.stdout == open(KEYS_FIXTURE).read().rstrip("\n") + "\n"            # docs/conventions.md contract
    assert "86,580,480 parameters" in out.stderr


def _reference_forward(sd, x):
    """Independent functional ViT-B/14 forward from the raw state dict (explicit softmax attention)."""
    B, _, H, W = x.shape
    t = F.conv2d(x, sd["patch_embed.proj.weight"], sd["patch_embed.proj.bias"], stride=14)
    t = t.flatten(2).transpose(1, 2)
    t = torch.cat([sd["cls_token"].expand(B, -1, -1), t], 1)
    pe = sd["pos_embed"][:, 1:].reshape(1, 37, 37, 768).permute(0, 3, 1, 2)
    pe = F.interpolate(pe, scale_factor=((H // 14 + 0.1) / 37, (W // 14 + 0.1) / 37), mode="bicubic",
                       align_corners=False)
    t = t + torch.cat([sd["pos_embed"][:, :1], pe.flatten(2).transpose(1, 2)], 1)
    for i in range(12):
        p = lambda n: sd[f"blocks.{i}.{n}"]
        h = F.layer_norm(t, (768,), p("norm1.weight"), p("norm1.bias"), 1e-6)
        qkv = h @ p("attn.qkv.weight").T + p("attn.qkv.bias")
        q, k, v = qkv.split(768, -1)
        q, k, v = (z.reshape(B, -1, 12, 64).transpose(1, 2) for z in (q, k, v))
        a = torch.softmax(q @ k.transpose(-1, -2) / 8.0, -1) @ v
        a = a.transpose(1, 2).reshape(B, -1, 768) @ p("attn.proj.weight").T + p("attn.proj.bias")
        t = t + p("ls1.gamma") * a
        h = F.layer_norm(t, (768,), p("norm2.weight"), p("norm2.bias"), 1e-6)
        h = F.gelu(h @ p("mlp.fc1.weight").T + p("mlp.fc1.bias")) @ p("mlp.fc2.weight").T + p("mlp.fc2.bias")
        t = t + p("ls2.gamma") * h
    t = F.layer_norm(t, (768,), sd["norm.weight"], sd["norm.bias"], 1e-6)
    return t[:, 1:]


def test_official_state_dict_loads_strictly_and_forward_matches_reference(tmp_path):
    g = torch.Generator().manual_seed(0)
    sd = {k: torch.randn(*s, generator=g) * 0.02 for k, s in fixture_shapes().items()}
    for k in sd:                                       # plausible norms / LayerScale so activations stay finite
        if k.endswith(("norm1.weight", "norm2.weight")) or k == "norm.weight":
            sd[k] = 1.0 + sd[k]
    path = tmp_path / "dinov2_vitb14_pretrain.pth"
    torch.save(sd, path)
    model = load_dinov2(str(path))
    got = model.state_dict()
    for k in ("cls_token", "pos_embed", "blocks.7.attn.qkv.weight", "blocks.11.ls2.gamma", "norm.bias"):
        assert torch.equal(got[k], sd[k]), k
    assert not any(p.requires_grad for p in model.parameters())             # a frozen teacher
    x = torch.randn(1, 3, 56, 56, generator=g)
    with torch.no_grad():
        E = model(x)
        ref = _reference_forward(sd, x)
    assert E.shape == (1, 16, 768)                                           # 56/14 = 4 -> 4x4 patch tokens
    assert torch.allclose(E, ref, atol=1e-4), (E - ref).abs().max()

    # a chunked / foreign layout is refused with a message naming the offending key
    bad = tmp_path / "chunked.pth"
    torch.save({"blocks.0.0.norm1.weight": torch.ones(768)}, bad)
    with pytest.raises(ValueError, match=r"unexpected \['blocks.0.0.norm1.weight'\]"):
        load_dinov2(str(bad))


def test_missing_weights_say_how_to_get_them(tmp_path, capsys):
    with pytest.raises(FileNotFoundError, match="dl.fbaipublicfiles.com/dinov2/dinov2_vitb14"):
        load_dinov2(str(tmp_path / "nope.pth"))
    # the CLI refuses with one line and exit code 2: missing weights (was exit 1), malformed --corners (a traceback)
    for argv in (["dinov2", "--weights", str(tmp_path / "nope.pth"), "--image", "x.png"],
                 ["cedirnet", "--corners", "10,12", "5"]):
        assert experts._main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("error: "), err


def _bicubic_1d_weights(src, n, A=-0.75):
    """Keys cubic convolution weights at source coordinate src over n samples (indices clamped)."""
    i0 = math.floor(src)
    t = src - i0
    def k(d):
        d = abs(d)
        if d <= 1:
            return (A + 2) * d ** 3 - (A + 3) * d ** 2 + 1
        if d < 2:
            return A * d ** 3 - 5 * A * d ** 2 + 8 * A * d - 4 * A
        return 0.0
    w = np.zeros(n)
    for j in range(-1, 3):
        w[min(max(i0 + j, 0), n - 1)] += k(t - j)
    return w


def test_pos_embed_interpolation_uses_scale_factor_rule():
    g = torch.Generator().manual_seed(1)
    D = 6
    pos = torch.randn(1, 1 + 37 * 37, D, generator=g)
    out = interpolate_pos_embed(pos, 16, 16)                                  # 224 px -> 16x16 (facts E2.2)
    assert out.shape == (1, 1 + 256, D)
    assert torch.equal(out[:, 0], pos[:, 0])                                  # CLS position untouched
    grid = pos[:, 1:].reshape(1, 37, 37, D).permute(0, 3, 1, 2)
    ref = F.interpolate(grid, scale_factor=(16.1 / 37, 16.1 / 37), mode="bicubic", align_corners=False)
    assert torch.allclose(out[:, 1:], ref.flatten(2).transpose(1, 2), atol=1e-6)
    # independent check of the sampling grid: src = (i + 0.5) * 37 / 16.1 - 0.5, bicubic A = -0.75
    Wm = np.stack([_bicubic_1d_weights((i + 0.5) * 37 / 16.1 - 0.5, 37) for i in range(16)])   # (16, 37)
    g0 = grid[0, 0].double().numpy()
    hand = Wm @ g0 @ Wm.T                                                     # separable bicubic
    assert np.allclose(out[0, 1:, 0].reshape(16, 16).numpy(), hand, atol=1e-5)
    # ... which is NOT what size=(16, 16) would give (the 0.1 offset matters)
    by_size = F.interpolate(grid, size=(16, 16), mode="bicubic", align_corners=False)
    assert (by_size.flatten(2).transpose(1, 2) - out[:, 1:]).abs().max() > 1e-3
    assert interpolate_pos_embed(pos, 37, 37) is pos                          # native grid: as is


def test_preprocess_normalises_and_resizes():
    img = np.full((2, 48, 64, 3), 124, np.uint8)
    x = dinov2_preprocess(img, size=28)
    assert x.shape == (2, 3, 28, 28) and x.dtype == torch.float32
    expect = (124 / 255 - np.array([0.485, 0.456, 0.406])) / np.array([0.229, 0.224, 0.225])   # DINOv2 eval transform
    assert np.allclose(x[0, :, 5, 7].numpy(), expect, atol=1e-5)
    assert dinov2_preprocess(img, size=28, mode="center_crop").shape == (2, 3, 28, 28)
    with pytest.raises(ValueError, match="multiple of"):
        dinov2_preprocess(img, size=30)


# ---------------------------------------------------------------------------------------------- CeDiRNet

def test_cedirnet_targets_hand_checked_5x5():
    # corners A = (x 1, y 0) and B = (x 4, y 4) on a 5x5 map; every entry below worked out by hand from
    # sin = dx/R, cos = dy/R toward the nearest corner (facts E1.6), R = 0 -> (0, 1)
    r2, r5, r10 = math.sqrt(2), math.sqrt(5), math.sqrt(10)
    sin = [[1, 0, -1, -1, -1],
           [1 / r2, 0, -1 / r2, -2 / r5, 0],
           [1 / r5, 0, -1 / r5, 1 / r5, 0],
           [1 / r10, 0, 2 / r5, 1 / r2, 0],
           [1, 1, 1, 1, 0]]
    cos = [[0, 1, 0, 0, 0],
           [-1 / r2, -1, -1 / r2, -1 / r5, 1],
           [-2 / r5, -1, -2 / r5, 2 / r5, 1],
           [-3 / r10, -1, 1 / r5, 1 / r2, 1],
           [0, 0, 0, 0, 1]]
    valid = [[0, 0, 0, 0, 1],
             [0, 0, 0, 0, 1],
             [0, 0, 0, 0, 0],
             [1, 1, 0, 0, 0],
             [1, 1, 0, 0, 0]]
    target, v = cedirnet_targets([(1, 0), (4, 4)], 5, 5)
    assert target.shape == (2, 5, 5) and target.dtype == np.float32 and v.dtype == bool
    assert np.allclose(target[0], sin, atol=1e-6)
    assert np.allclose(target[1], cos, atol=1e-6)
    assert np.array_equal(v, np.array(valid, bool))


def test_cedirnet_targets_edge_cases():
    t, v = cedirnet_targets([], 4, 6)                                         # no corner: (0, 0), all valid
    assert np.all(t == 0) and v.all()
    t2, _ = cedirnet_targets([(0, 0), (-3, 2), (9, 1), (2, 1)], 4, 6)          # (0,0) and off-image are dropped
    t3, _ = cedirnet_targets([(2, 1)], 4, 6)
    assert np.array_equal(t2, t3)
    t4, v4 = cedirnet_targets([(2.5, 1.5)], 4, 6)                             # float corner, unit vectors
    assert np.allclose(np.hypot(t4[0], t4[1]), 1.0)
    assert not v4.any()          # |2.5 - x| < 3 and |1.5 - y| < 3 covers the whole 4x6 map


def test_localisation_recovers_corners_from_perfect_field():
    corners = [(12, 9), (70, 14), (40, 50), (95, 58)]
    target, _ = cedirnet_targets(corners, 64, 104)
    found = localize_corners(target)
    assert len(found) == len(corners)
    assert {(int(x), int(y)) for x, y, _ in found} == set(corners)
    assert np.allclose(found[:, 2], 2.0, atol=1e-5)                           # facts E1.5: 2.0 at a corner
    assert len(localize_corners(np.zeros((2, 20, 20), np.float32))) == 0


def test_oracle_direction_targets_scale_corners_to_map():
    # a corner at pixel (31, 15) of a 64x32 image lands on (15.25, 7.25) of a 32x16 map: its nearest pixel (15, 7)
    t, v = oracle_direction_targets([(31, 15)], 16, 32, src_hw=(32, 64))
    assert t.shape == (2, 16, 32)
    assert not v[7, 15] and v[0, 0]
    assert t[0, 7, 0] > 0.99 and abs(t[1, 7, 0]) < 0.05                       # far left pixel points right (+x)


def test_cedirnet_map_folder(tmp_path):
    a = np.random.default_rng(0).standard_normal((3, 6, 8)).astype(np.float32)
    np.save(tmp_path / "000002_000017.npy", a)
    np.savez(tmp_path / "000002_000018.npz", sin=a[0], cos=a[1])
    folder = CeDiRNetMapFolder(str(tmp_path))
    assert np.array_equal(folder(2, 17), a[:2])                               # ch0 sin, ch1 cos; extra ignored
    assert np.array_equal(folder(2, 18), a[:2])
    with pytest.raises(FileNotFoundError, match="episode 2 frame 19"):
        folder(2, 19)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        CeDiRNetMapFolder(str(tmp_path / "missing"))


# ---------------------------------------------------------------------------------------------- oracle + cache

def test_oracle_semantic_patch_features_histograms():
    seg = np.array([[0, 0, 1, 1],
                    [0, 2, 1, 1],
                    [3, 3, 2, 2],
                    [3, 3, 2, 0]])
    f = oracle_semantic_patch_features(seg, 2, 4)
    expect = np.array([[0.75, 0, 0.25, 0],     # top-left 2x2: 0,0,0,2
                       [0, 1, 0, 0],           # top-right: all 1
                       [0, 0, 0, 1],           # bottom-left: all 3
                       [0.25, 0, 0.75, 0]])    # bottom-right: 2,2,2,0
    assert np.allclose(f, expect)
    p1 = oracle_semantic_patch_features(seg, 2, 4, dim=16, seed=3)
    p2 = oracle_semantic_patch_features(seg, 2, 4, dim=16, seed=3)
    assert p1.shape == (4, 16) and np.array_equal(p1, p2)
    # the projection is per patch: the all-class-1 patch equals a 1x1 grid over that patch alone
    assert np.allclose(p1[1], oracle_semantic_patch_features(seg[:2, 2:], 1, 4, dim=16, seed=3)[0])
    with pytest.raises(ValueError, match="num_classes"):
        oracle_semantic_patch_features(seg, 2, 3)


def test_teacher_cache_computes_once(tmp_path):
    calls = []
    def teacher(x):
        calls.append(x)
        return np.full((2, 3), x, np.float32)
    c = TeacherCache(str(tmp_path))
    a = c.get("ep000001_fr000002", teacher, 5.0)
    b = c.get("ep000001_fr000002", teacher, 5.0)
    assert len(calls) == 1 and np.array_equal(a, b)
    c2 = TeacherCache(str(tmp_path))                                          # a new run reads it from disk
    assert np.array_equal(c2.get("ep000001_fr000002", teacher, 9.0), a) and len(calls) == 1
    pair = c2.get("k2", lambda: cedirnet_targets([(2, 2)], 5, 5))
    pair_disk = TeacherCache(str(tmp_path)).get("k2", lambda: None)
    assert isinstance(pair_disk, tuple) and np.array_equal(pair_disk[1], pair[1]) and pair_disk[1].dtype == bool
    assert not [f for f in os.listdir(tmp_path) if ".tmp" in f]
    with pytest.raises(ValueError, match="plain file name"):
        c.get("../evil", teacher, 1.0)


def test_oracle_targets_do_not_depend_on_the_instruction():
    # An honest teacher (README "Deviations"): a real DINOv2 / CeDiRNet sees the image, never the instruction. Same scene (orange cube on
    # the left, blue on the right), the other colour commanded: images, segmentation and both oracle targets match.
    import sim
    obs = []
    for commanded, distractor, side in (("orange", "blue", "L"), ("blue", "orange", "R")):
        w = sim.World("pickplace-multicolor", seed=3, image_size=64, driver="kinematic")
        w.reset(commanded=commanded, distractor=distractor, side=side, box_side="L")
        obs.append(w.observe())
    a, b = obs
    assert a["instruction"] != b["instruction"]
    assert np.array_equal(a["primary"], b["primary"]) and np.array_equal(a["wrist"], b["wrist"])
    sa, sb = a["annotations"]["segmentation"], b["annotations"]["segmentation"]
    assert np.array_equal(sa, sb)
    # labels name what is seen: the cube on the image's left (side L) is the orange one in both scenes
    left, right = sa[:, :32], sa[:, 32:]
    assert (left == sim.SEG["cube_orange"]).sum() >= 12 and not (right == sim.SEG["cube_orange"]).any()
    assert (right == sim.SEG["cube_blue"]).sum() >= 12 and not (left == sim.SEG["cube_blue"]).any()
    fa, fb = (oracle_semantic_patch_features(s, 4, len(sim.SEG), dim=32) for s in (sa, sb))
    assert np.array_equal(fa, fb)
    # the CeDiRNet stand-in: every visible corner, whichever one the expert demonstrates
    w = sim.World("cloth-corner-box", seed=0, image_size=64, driver="kinematic")
    w.reset(config=0)
    ann = w.observe()["annotations"]
    t0, _ = oracle_direction_targets(ann["corners_px"], 64, 64)
    assert len(ann["corners_px"]) == 4
    w.target_corner = (w.target_corner + 1) % 4
    t1, _ = oracle_direction_targets(w.observe()["annotations"]["corners_px"], 64, 64)
    assert np.array_equal(t0, t1)
