"""model.py: hub layout and size, module math against hand computations, flow matching, safetensors,
checkpoints, tokenizers, image preprocessing, and a tiny overfit run. CPU, float32, seconds.
"facts Xn.n" is a section of docs/facts.md (upstream X-VLA / LeRobot facts, each with its source)."""
import json
import math
import os
import shutil
import struct
import subprocess
import sys
import time
from dataclasses import replace

import pytest
import torch

from conftest import FIXTURES, ROOT
from machinery.checkpoints import CheckpointError, load_checkpoint, save_checkpoint, save_xvla
from machinery.hub import load_hub_state_dict, load_xvla
from machinery.images import preprocess_images
from machinery.safetensors_io import SafetensorsError
from machinery.tokenizers import BartTokenizer, WordTokenizer
from model import (EE6D_GRIPPER, XVLA, DomainAwareLinear, XVLAConfig, action_loss, build_meta, ee6d_preprocess,
                   flow_matching_loss, load_safetensors, sample_euler, sample_x0, save_safetensors,
                   stratified_t, timestep_embedding)


TABLE1 = ["Pick up orange cube and place inside white box",
          "Pick up blue cube and place inside white box",
          "Pick the cloth by a visible corner and drop the cloth into the box",
          "Pick up a visible corner of the cloth and fold it over to the opposite side"]


def tiny_batch(cfg, B=2, seed=0):
    g = torch.Generator().manual_seed(seed)
    images = torch.randn(B, cfg.num_views, 3, cfg.image_size, cfg.image_size, generator=g)
    images[:, 2:] = 0.0                                                  # slots past primary + wrist: empty
    mask = torch.tensor([[True, True] + [False] * (cfg.num_views - 2)] * B)
    ids = WordTokenizer().encode_batch(TABLE1[:B], cfg.max_text_len)
    action = torch.randn(B, cfg.chunk, cfg.action_dim, generator=g) * 0.1
    action[..., list(EE6D_GRIPPER)] = (torch.rand(B, cfg.chunk, 2, generator=g) > 0.5).float()
    proprio = torch.randn(B, cfg.proprio_dim, generator=g)
    return dict(input_ids=ids, images=images, image_mask=mask, domain_id=torch.tensor([0, 5][:B]),
                proprio=proprio, action=action)


@pytest.fixture(scope="module")
def full_meta():
    return build_meta(XVLAConfig.preset("full"))


@pytest.fixture(scope="module")
def tiny():
    torch.manual_seed(0)
    cfg = XVLAConfig.preset("tiny")
    return cfg, XVLA(cfg).eval()


# ---------------------------------------------------------------------------------------------------
# Hub layout and size
# ---------------------------------------------------------------------------------------------------

def test_keys_cli_matches_hub_key_list():
    out = subprocess.run([sys.executable, os.path.join(ROOT, "model.py"), "keys", "--preset", "full"],
                         capture_output=True, text=True, check=True, cwd=ROOT).stdout.splitlines()
    with open(os.path.join(FIXTURES, "xvla_full_keys.txt")) as f:
        want = f.read().splitlines()
    assert len(out) == len(want) == 903
    for i, (a, b) in enumerate(zip(out, want)):
        assert a == b, f"line {i + 1}: {a!r} != {b!r}"


def test_full_preset_counts_on_meta(full_meta):
    m = full_meta
    assert m.num_parameters() == 879_482_456
    assert sum(b.numel() for b in m.buffers()) == 256_089
    # component counts of facts X6.3 (the third-party header read of the hub file, facts X0)
    count = lambda mod: sum(p.numel() for p in mod.parameters())
    assert count(m.vlm.vision_tower) == 360_632_320
    assert count(m.vlm.language_model) == 207_873_024
    assert count(m.transformer.blocks) == 302_309_376
    assert m.cfg.tokens_per_view() == 50 and m.cfg.seq_len() == 230        # 224 px, V = 3 (facts X2)


def test_drop_path_spread_over_blocks(full_meta):
    m = full_meta
    dpr = torch.linspace(0, 0.1, 24)                                        # facts X1.2
    stage2 = m.vlm.vision_tower.blocks[2]
    assert stage2[0].spatial_block.window_attn.drop_path.p == pytest.approx(dpr[4].item())
    assert stage2[3].channel_block.channel_attn.drop_path.p == pytest.approx(dpr[11].item())
    assert m.vlm.vision_tower.blocks[3][0].channel_block.ffn.drop_path.p == pytest.approx(0.1)
    assert m.vlm.vision_tower.blocks[0][0].spatial_block.conv1.drop_path.p == 0.0  # conv residuals: none


def test_lerobot_config_json():
    # the LeRobot fields of the vendored fixture (+ its hub-format florence_config) give the fixture's architecture
    with open(os.path.join(FIXTURES, "xvla_tiny", "config.json")) as f:
        fx = json.load(f)
    lr = dict(fx["lerobot_XVLAConfig_fields"], type="xvla", max_action_dim=20,
              florence_config=fx["florence_config_hub_format"])
    cfg = XVLAConfig.from_json(lr)
    cfg.image_size, cfg.max_text_len = fx["io"]["image_size"], fx["io"]["text_len"]   # not LeRobot config fields
    assert cfg == XVLAConfig.from_json(fx)
    # LeRobot's bare defaults differ from the checkpoint only where facts X7.2 says (chunk 32, state 32)
    base = XVLAConfig.from_json({"type": "xvla", "chunk_size": 30, "max_state_dim": 20, "max_action_dim": 20})
    assert base == XVLAConfig.preset("full")


def native_florence_config(hub):
    """The fixture's hub-format florence_config rewritten as LeRobot 0.6.1's save_pretrained writes it (transformers'
    native Florence2Config: facts X1.2), translated by hand from the transformers 5.23 config field names."""
    v = {k: val for k, val in hub["vision_config"].items()
         if k not in ("dim_embed", "image_pos_embed", "visual_temporal_embedding", "model_type")}
    v.update(model_type="florence_vision", embed_dim=hub["vision_config"]["dim_embed"], mlp_ratio=4.0,
             qkv_bias=True, max_position_embeddings=hub["vision_config"]["image_pos_embed"]["max_pos_embeddings"],
             max_temporal_embeddings=hub["vision_config"]["visual_temporal_embedding"]["max_temporal_embeddings"])
    return {"model_type": "florence2", "vision_config": v, "text_config": dict(hub["text_config"], model_type="bart")}


def test_lerobot_native_florence_config_loads_strictly(tmp_path):
    """A folder as LeRobot's save_pretrained writes it (native-format florence_config) loads strictly."""
    with open(os.path.join(FIXTURES, "xvla_tiny", "config.json")) as f:
        fx = json.load(f)
    native = native_florence_config(fx["florence_config_hub_format"])
    assert "dim_embed" not in native["vision_config"] and "image_pos_embed" not in native["vision_config"]
    d = tmp_path / "lerobot_native"
    d.mkdir()
    lr = dict(fx["lerobot_XVLAConfig_fields"], type="xvla", max_action_dim=20, florence_config=native,
              resize_imgs_with_padding=[fx["io"]["image_size"], fx["io"]["image_size"]])
    (d / "config.json").write_text(json.dumps(lr))
    shutil.copy(os.path.join(FIXTURES, "xvla_tiny", "model.safetensors"), d / "model.safetensors")
    m, _ = load_xvla(str(d), XVLA, strict=True)
    want = XVLAConfig.from_json(fx)
    want.max_text_len = m.cfg.max_text_len                       # the text length is a tokenizer setting, not config
    assert m.cfg == want
    ref = load_safetensors(os.path.join(FIXTURES, "xvla_tiny", "model.safetensors"))
    got = m.hub_state_dict()
    assert sorted(got) == sorted(ref) and all(torch.equal(got[k], ref[k]) for k in ref)
    # the two spellings may both be present, but must agree
    clash = native_florence_config(fx["florence_config_hub_format"])
    clash["vision_config"]["dim_embed"] = [8, 16, 24, 32]
    with pytest.raises(ValueError, match="dim_embed twice"):
        XVLAConfig.from_json(dict(lr, florence_config=clash))


def test_config_roundtrip_and_bad_field():
    cfg = XVLAConfig.preset("tiny")
    assert XVLAConfig.from_json({"model": json.loads(json.dumps(cfg.to_dict()))}) == cfg
    with pytest.raises(ValueError, match="hiden"):
        XVLAConfig.from_json({"model": {"hiden": 3}})


# ---------------------------------------------------------------------------------------------------
# Module math against hand computations
# ---------------------------------------------------------------------------------------------------

def test_domain_aware_linear_is_in_major_without_transpose():
    torch.manual_seed(1)
    lin = DomainAwareLinear(3, 2, num_domains=4)
    x = torch.randn(2, 5, 3)
    d = torch.tensor([1, 3])
    y = lin(x, d)
    for b in range(2):
        W = lin.fc.weight[d[b]]                                            # flat [in*out], row = input index
        for k in range(5):
            for o in range(2):
                want = sum(x[b, k, i] * W[i * 2 + o] for i in range(3)) + lin.bias.weight[d[b], o]
                assert torch.allclose(y[b, k, o], want, atol=1e-6)


def test_timestep_embedding_cos_first_period_100():
    e = timestep_embedding(torch.tensor([0.0, 1.0]), 4)
    # f = [1, exp(-ln(100)/2) = 0.1]: [cos t, cos 0.1t, sin t, sin 0.1t]
    assert torch.allclose(e[0], torch.tensor([1.0, 1.0, 0.0, 0.0]))
    assert torch.allclose(e[1], torch.tensor([math.cos(1), math.cos(0.1), math.sin(1), math.sin(0.1)]), atol=1e-6)


def test_action_loss_hand_values():
    a = torch.zeros(2, 3, 20)
    a[..., 9] = 1.0
    p = a.clone()
    p[..., 0:3] += 0.1
    p[..., 10:13] -= 0.1                                                   # MSE 0.01 per arm
    p[..., 3:9] += 0.2                                                     # MSE 0.04, right arm 0
    p[..., 9] = 0.0
    p[..., 19] = 0.0                                                       # logits 0 -> BCE ln 2 each
    out = action_loss(p, a)
    assert out["position_loss"].item() == pytest.approx(500 * 0.02, rel=1e-5)
    assert out["rotate6D_loss"].item() == pytest.approx(10 * 0.04, rel=1e-5)
    assert out["gripper_loss"].item() == pytest.approx(math.log(2), rel=1e-5)
    assert out["total"].item() == pytest.approx(10 + 0.4 + math.log(2), rel=1e-5)


def test_gripper_channels_are_not_inputs(tiny):
    cfg, model = tiny
    b = tiny_batch(cfg)
    t, eps = torch.tensor([0.3, 0.7]), torch.randn(2, cfg.chunk, 20)
    with torch.no_grad():
        out1 = model(**b, t=t, eps=eps)
        b2 = dict(b, proprio=b["proprio"].clone(), action=b["action"].clone())
        b2["proprio"][:, [9, 19]] = 5.0                                     # gripper state differs...
        b2["action"][..., [9, 19]] = 1 - b2["action"][..., [9, 19]]          # ...and so does x_t's gripper
        out2 = model(**b2, t=t, eps=eps)
    assert torch.equal(out1["pred"], out2["pred"])                          # prediction unchanged
    p, x = ee6d_preprocess(b["proprio"], out1["x_t"])
    assert (p[:, [9, 19]] == 0).all() and (x[..., [9, 19]] == 0).all()


def test_tiny_shapes_and_sampling(tiny):
    cfg, model = tiny
    n = model.num_parameters()
    assert 300_000 <= n <= 2_000_000, n
    assert cfg.grid() == 4 and cfg.tokens_per_view() == 17 and cfg.chunk == 30
    assert cfg.num_views == 2 and cfg.max_text_len == 20                     # primary + wrist; 18 tokens fit in 20
    assert cfg.seq_len() + cfg.len_soft_prompts == 30 + (17 + 20) + 17 + 8   # C + N_z + N_u + prompts = 92
    assert max(len(WordTokenizer().encode(s, 99)) for s in TABLE1) == 18     # Table 1's longest instruction
    b = tiny_batch(cfg)
    with torch.no_grad():
        vlm = model.forward_vlm(b["input_ids"], b["images"], b["image_mask"])
    assert vlm["vlm_features"].shape == (2, 17 + 20, cfg.d_model)
    assert vlm["aux_visual_inputs"].shape == (2, 17, cfg.d_model)
    # xvla-base's three slots with the third one invalid: its aux tokens are zeros (same weights: views and text
    # length add no parameters)
    cfg3 = replace(cfg, num_views=3, max_text_len=50)
    torch.manual_seed(0)
    model3 = XVLA(cfg3).eval()
    assert model3.num_parameters() == n
    b3 = tiny_batch(cfg3)
    with torch.no_grad():
        vlm3 = model3.forward_vlm(b3["input_ids"], b3["images"], b3["image_mask"])
    assert vlm3["vlm_features"].shape == (2, 17 + 50, cfg.d_model)
    assert vlm3["aux_visual_inputs"].shape == (2, 2 * 17, cfg.d_model)
    assert (vlm3["aux_visual_inputs"][:, 17:] == 0).all()                  # slot 3 invalid -> zeros
    # transformer pieces compose to the forward
    tf = model.transformer
    x_t = torch.randn(2, cfg.chunk, 20)
    args = (b["domain_id"], vlm["vlm_features"], vlm["aux_visual_inputs"], x_t, b["proprio"], torch.tensor([0.5, 0.2]))
    with torch.no_grad():
        x, n_act = tf.embed(*args)
        assert x.shape == (2, cfg.seq_len() + cfg.len_soft_prompts, cfg.hidden) and n_act == cfg.chunk
        for blk in tf.blocks:
            x = blk(x)
        assert torch.allclose(tf.head(x, b["domain_id"], n_act), tf(*args))
    a = model.generate_actions(b["input_ids"], b["images"], b["image_mask"], b["domain_id"], b["proprio"])
    assert a.shape == (2, 30, 20)
    with pytest.raises(ValueError, match="token id 64 >= vocab_size 64"):
        model(**dict(b, input_ids=torch.full_like(b["input_ids"], 64)))
    with pytest.raises(ValueError, match=r"domain_id \[0, 30\]"):
        model(**dict(b, domain_id=torch.tensor([0, 30])))
    assert ((a[..., [9, 19]] > 0) & (a[..., [9, 19]] < 1)).all()


# ---------------------------------------------------------------------------------------------------
# Flow matching
# ---------------------------------------------------------------------------------------------------

def test_stratified_t():
    t = stratified_t(4, u=torch.tensor([0.3]))
    assert torch.allclose(t, torch.tensor([0.3, 0.55, 0.8, 1.05 - (1 - 1e-5)]), atol=1e-6)
    t = stratified_t(64)
    assert ((t >= 0) & (t < 1)).all()
    gaps = torch.sort(t).values.diff()
    assert torch.allclose(gaps, torch.full_like(gaps, 1 / 64), atol=1e-5)   # evenly spaced


def test_x0_and_velocity_forms_relate():
    torch.manual_seed(0)
    a, eps = torch.randn(3, 5, 20), torch.randn(3, 5, 20)
    t = torch.tensor([0.2, 0.5, 0.9])
    v_hat = torch.randn(3, 5, 20)
    seen = {}

    def denoise_v(x_t, tt):
        seen["x_t"] = x_t
        return v_hat
    flow_matching_loss(denoise_v, a, t=t, eps=eps, form="velocity")
    x_t = seen["x_t"]
    assert torch.allclose(x_t, t.view(3, 1, 1) * eps + (1 - t.view(3, 1, 1)) * a)       # Eq. 2, lambda = 1 - t
    a_hat = x_t + t.view(3, 1, 1) * v_hat                                                # x0 from velocity
    for b in range(3):
        mse_x0 = ((a_hat[b] - a[b]) ** 2).mean()
        mse_v = ((v_hat[b] - (a[b] - eps[b])) ** 2).mean()
        assert torch.allclose(mse_x0, t[b] ** 2 * mse_v, rtol=1e-4)


def test_samplers_reach_a_point_target():
    torch.manual_seed(0)
    target, eps = torch.randn(2, 4, 20), torch.randn(2, 4, 20)
    ts = []

    def oracle_x0(x_t, t):
        ts.append(t[0].item())
        return target
    assert torch.equal(sample_x0(oracle_x0, eps, steps=10), target)
    assert ts == pytest.approx([1.0, 0.9, 0.8, 0.7, 0.6, 0.5, 0.4, 0.3, 0.2, 0.1])
    # exact velocity field of a point mass: v = (a - x)/t; K Euler steps land on a (Eq. 4)
    out = sample_euler(lambda x, t: (target - x) / t.view(-1, 1, 1), eps, steps=10)
    assert torch.allclose(out, target, atol=1e-5)


def test_velocity_form_runs(tiny):
    cfg = XVLAConfig.preset("tiny")
    cfg.flow_form = "velocity"
    model = XVLA(cfg).eval()
    b = tiny_batch(cfg)
    out = model(**b)
    assert torch.isfinite(out["total"])
    a = model.generate_actions(b["input_ids"], b["images"], b["image_mask"], b["domain_id"], b["proprio"], steps=4)
    assert a.shape == (2, 30, 20) and ((a[..., 9] > 0) & (a[..., 9] < 1)).all()


# ---------------------------------------------------------------------------------------------------
# safetensors
# ---------------------------------------------------------------------------------------------------

def _read_raw(path):
    with open(path, "rb") as f:
        data = f.read()
    (n,) = struct.unpack("<Q", data[:8])
    return n, json.loads(data[8:8 + n]), data[8 + n:], data[8:8 + n]


def test_safetensors_roundtrip_and_format_rules(tmp_path):
    torch.manual_seed(0)
    tensors = {"f32": torch.randn(3, 4), "f16": torch.randn(5).half(), "bf16": torch.randn(2, 3).bfloat16(),
               "i64": torch.arange(6).view(2, 3), "i32": torch.tensor([-1, 2], dtype=torch.int32),
               "u8": torch.tensor([0, 255], dtype=torch.uint8), "bool": torch.tensor([True, False, True]),
               "scalar": torch.tensor(3.5), "empty": torch.zeros(0, 4), "strided": torch.randn(4, 3).t()}
    p = str(tmp_path / "a.safetensors")
    save_safetensors(tensors, p, metadata={"format": "pt"})
    back, meta = load_safetensors(p, with_metadata=True)
    assert meta == {"format": "pt"} and set(back) == set(tensors)
    for k, v in tensors.items():
        assert back[k].dtype == v.dtype and back[k].shape == v.shape and torch.equal(back[k], v), k
    # format rules: u64 LE length, 8-aligned JSON header, offsets contiguous from 0 and covering the buffer
    n, header, body, hb = _read_raw(p)
    assert (8 + n) % 8 == 0 and hb.rstrip(b" ").endswith(b"}")
    header.pop("__metadata__")
    spans = sorted(tuple(v["data_offsets"]) for v in header.values())
    assert spans[0][0] == 0 and spans[-1][1] == len(body)
    assert all(a[1] == b[0] for a, b in zip(spans, spans[1:]))
    assert header["bf16"]["dtype"] == "BF16" and header["bool"]["dtype"] == "BOOL" and header["scalar"]["shape"] == []
    # float32 bytes are plain little-endian IEEE
    a, b = header["f32"]["data_offsets"]
    assert struct.unpack("<12f", body[a:b]) == pytest.approx(tensors["f32"].flatten().tolist())


def test_safetensors_reads_a_hand_built_file(tmp_path):
    vals = [1.5, -2.0, 0.25]
    body = struct.pack("<3f", *vals) + struct.pack("<2q", 7, -9)
    header = json.dumps({"b": {"dtype": "I64", "shape": [2], "data_offsets": [12, 28]},
                         "a": {"dtype": "F32", "shape": [3, 1], "data_offsets": [0, 12]},
                         "__metadata__": {"alias": "a"}}).encode()
    p = tmp_path / "hand.safetensors"
    p.write_bytes(struct.pack("<Q", len(header)) + header + body)
    out = load_safetensors(str(p))
    assert out["a"].flatten().tolist() == vals and out["b"].tolist() == [7, -9]
    assert torch.equal(out["alias"], out["a"])                              # tied alias restored


def _one_line_error(exc_type, fn, *words):
    with pytest.raises(exc_type) as e:
        fn()
    msg = str(e.value)
    assert "\n" not in msg, msg
    for w in words:
        assert w in msg, f"{w!r} not in {msg!r}"
    return msg


def test_safetensors_bad_files(tmp_path):
    p = str(tmp_path / "good.safetensors")
    save_safetensors({"w": torch.randn(8, 8)}, p)
    data = open(p, "rb").read()
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(data[:-10])                                             # truncated body
    _one_line_error(SafetensorsError, lambda: load_safetensors(str(bad)), "truncated", "'w'")
    n = struct.unpack("<Q", data[:8])[0]
    bad.write_bytes(data[:8] + b"{not json" + data[17:])                     # corrupt header
    _one_line_error(SafetensorsError, lambda: load_safetensors(str(bad)), "JSON", str(bad))
    bad.write_bytes(struct.pack("<Q", 10 ** 12) + data[8:])                 # absurd header length
    _one_line_error(SafetensorsError, lambda: load_safetensors(str(bad)), "header length")
    hdr = json.dumps({"w": {"dtype": "F32", "shape": [8, 8], "data_offsets": [0, 999]}}).encode()
    bad.write_bytes(struct.pack("<Q", len(hdr)) + hdr + data[8 + n:])       # offsets out of range
    _one_line_error(SafetensorsError, lambda: load_safetensors(str(bad)), "'w'", "999")
    hdr = b'{"w":{"dtype":"F32","shape":[8,8],"data_offsets":[0,256]},"w":{"dtype":"F32","shape":[1],"data_offsets":[0,4]}}'
    bad.write_bytes(struct.pack("<Q", len(hdr)) + hdr + data[8 + n:])       # a name twice
    _one_line_error(SafetensorsError, lambda: load_safetensors(str(bad)), "['w'] more than once")
    # a failed write names the culprit and leaves the existing file untouched
    _one_line_error(SafetensorsError, lambda: save_safetensors({"z": torch.zeros(2, dtype=torch.complex64)}, p),
                    "'z'", "complex64")
    _one_line_error(SafetensorsError, lambda: save_safetensors({"n": [1, 2]}, p), "'n'", "not a tensor")
    assert open(p, "rb").read() == data and not os.path.exists(p + ".tmp")
    bad.write_bytes(b"abc")
    _one_line_error(SafetensorsError, lambda: load_safetensors(str(bad)), "too short")


def test_hub_load_names_wrong_keys_and_shapes(tiny, tmp_path):
    cfg, model = tiny
    sd = dict(model.hub_state_dict())
    wrong = dict(sd)
    wrong["model.transformer.extra.weight"] = torch.zeros(1)
    del wrong["model.transformer.norm.bias"]
    wrong["model.transformer.norm.weight"] = torch.zeros(3)
    msg = _one_line_error(CheckpointError, lambda: load_hub_state_dict(XVLA(cfg), wrong, source="x.safetensors"),
                          "model.transformer.extra.weight", "model.transformer.norm.bias",
                          "model.transformer.norm.weight (file [3] vs model [64])", "x.safetensors")
    assert "1 missing" in msg and "1 unexpected" in msg and "1 with wrong shape" in msg
    _one_line_error(CheckpointError, lambda: load_hub_state_dict(XVLA(cfg), {"w": torch.zeros(1)}), "model.")
    # the same through a checkpoint folder: the message names the file
    save_xvla(str(tmp_path / "bad"), model)
    path = str(tmp_path / "bad" / "model.safetensors")
    on_disk = load_safetensors(path)
    on_disk["model.transformer.pos_emb"] = torch.zeros(1, 3, 64)
    save_safetensors(on_disk, path)
    _one_line_error(CheckpointError, lambda: load_xvla(str(tmp_path / "bad"), XVLA), path, "model.transformer.pos_emb")
    # a checkpoint of another architecture does not load silently
    other = XVLAConfig.preset("tiny")
    other.hidden = 32
    _one_line_error(CheckpointError, lambda: load_hub_state_dict(XVLA(other), sd), "wrong shape", "pos_emb")


def test_hub_load_accepts_shared_alias(tiny):
    cfg, model = tiny
    sd = dict(model.hub_state_dict())
    emb = "model.vlm.language_model.model.encoder.embed_tokens.weight"
    sd["model.vlm.language_model.model.shared.weight"] = sd.pop(emb)         # official HF save keeps `shared`
    m2 = XVLA(cfg)
    load_hub_state_dict(m2, sd)
    assert torch.equal(m2.vlm.language_model.model.shared.weight, model.vlm.language_model.model.shared.weight)


def test_hub_load_accepts_lerobot_native_names(tiny):
    """The renames of facts X6.2 (vendored -> native), applied here by hand, are undone by the loader."""
    cfg, model = tiny
    native = {}
    for k, v in model.hub_state_dict().items():
        n = k.replace(".proj.weight", ".conv.weight").replace(".proj.bias", ".conv.bias") if ".convs." in k else k
        for block, attn in (("spatial_block", "window_attn"), ("channel_block", "channel_attn")):
            n = n.replace(f"{block}.conv1.fn.dw.", f"{block}.conv1.").replace(f"{block}.conv2.fn.dw.", f"{block}.conv2.")
            n = n.replace(f"{block}.{attn}.norm.", f"{block}.norm1.").replace(f"{block}.{attn}.fn.", f"{block}.{attn}.")
            n = n.replace(f"{block}.ffn.norm.", f"{block}.norm2.").replace(f"{block}.ffn.fn.net.", f"{block}.ffn.")
        n = n.replace("vlm.image_proj_norm.", "vlm.multi_modal_projector.image_proj_norm.")
        n = n.replace("vlm.image_pos_embed.", "vlm.multi_modal_projector.image_position_embed.")
        n = n.replace("vlm.visual_temporal_embed.", "vlm.multi_modal_projector.visual_temporal_embed.")
        n = n.replace("vlm.language_model.model.", "vlm.language_model.")
        if n == "model.vlm.image_projection":
            n, v = "model.vlm.multi_modal_projector.image_projection.weight", v.t()
        if n == "model.vlm.language_model.final_logits_bias":
            continue                                                        # LeRobot 0.6 drops it
        native[n] = v
    native["model.vlm.language_model.shared.weight"] = native["model.vlm.language_model.encoder.embed_tokens.weight"]
    assert "model.vlm.vision_tower.blocks.0.0.spatial_block.norm1.weight" in native
    m2 = XVLA(cfg)
    load_hub_state_dict(m2, native)
    for k, v in model.hub_state_dict().items():
        assert torch.equal(m2.hub_state_dict()[k], v), k


# ---------------------------------------------------------------------------------------------------
# Checkpoints
# ---------------------------------------------------------------------------------------------------

def test_checkpoint_roundtrip_identical_outputs(tiny, tmp_path):
    cfg, model = tiny
    b = tiny_batch(cfg)
    eps = torch.randn(2, cfg.chunk, 20)
    extra = {"decoder.proj.weight": torch.randn(4, 4)}
    state = {"step": 7, "rng": torch.get_rng_state()}
    d = str(tmp_path / "ckpt")
    save_xvla(d, model, extra_tensors=extra, config_extra={"domain_id": 19}, train_state=state)
    assert sorted(os.listdir(tmp_path)) == ["ckpt"]                         # no staging folder left beside it
    assert sorted(os.listdir(d)) == ["config.json", "model.safetensors", "train_state.safetensors"]   # no .tmp
    tensors, config, ts = load_checkpoint(d)
    assert torch.equal(tensors["decoder.proj.weight"], extra["decoder.proj.weight"])
    assert config["domain_id"] == 19 and ts["step"] == 7 and torch.equal(ts["rng"], state["rng"])
    m2, _ = load_xvla(d, XVLA)
    for k, v in model.hub_state_dict().items():
        assert torch.equal(m2.hub_state_dict()[k], v), k
    a1 = model.generate_actions(b["input_ids"], b["images"], b["image_mask"], b["domain_id"], b["proprio"], eps=eps)
    a2 = m2.generate_actions(b["input_ids"], b["images"], b["image_mask"], b["domain_id"], b["proprio"], eps=eps)
    assert torch.equal(a1, a2)
    save_checkpoint(d, tensors, config)             # a set without a train state replaces the whole set
    assert load_checkpoint(d)[2] is None and sorted(os.listdir(d)) == ["config.json", "model.safetensors"]
    _one_line_error(FileNotFoundError, lambda: load_checkpoint(str(tmp_path / "nope")), "model.safetensors")


def test_train_state_roundtrip_is_exact_without_pickle(tmp_path):
    """optimizer.state_dict() (int keys, tuples, 0-d step tensors), the scheduler and the torch / numpy / python RNG
    states come back exactly: the resumed optimizer and RNGs continue bit for bit like the uninterrupted ones."""
    import random
    import numpy as np
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.GELU(), torch.nn.Linear(8, 2))
    opt = torch.optim.AdamW(net.parameters(), lr=1e-2, betas=(0.9, 0.99))
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0 / (1 + s))
    x = torch.randn(16, 4)

    def step(n, o, s):
        loss = n(x).square().mean()
        o.zero_grad()
        loss.backward()
        o.step()
        s.step()
    for _ in range(3):
        step(net, opt, sched)
    rng = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    ahead = [torch.rand(3), np.random.rand(3), random.random()]      # what the saved RNGs draw next
    state = {"step": 3, "optimizer": opt.state_dict(), "scheduler": sched.state_dict(), "rng": [rng], "lr": 1e-2,
             "note": None, "flags": (True, False)}
    save_checkpoint(str(tmp_path / "c"), dict(net.state_dict()), {"step": 3}, state)
    with open(tmp_path / "c" / "train_state.safetensors", "rb") as f:
        assert b"pickle" not in f.read(1 << 16) and not os.path.exists(tmp_path / "c" / "train_state.pt")
    tensors, _, back = load_checkpoint(str(tmp_path / "c"))
    assert back["step"] == 3 and back["note"] is None and back["flags"] == (True, False)
    assert back["optimizer"]["param_groups"][0]["betas"] == (0.9, 0.99) and list(back["optimizer"]["state"]) == [0, 1, 2, 3]
    net2 = torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.GELU(), torch.nn.Linear(8, 2))
    net2.load_state_dict(tensors)
    opt2 = torch.optim.AdamW(net2.parameters(), lr=1e-2, betas=(0.9, 0.99))
    sched2 = torch.optim.lr_scheduler.LambdaLR(opt2, lambda s: 1.0 / (1 + s))
    opt2.load_state_dict(back["optimizer"])
    sched2.load_state_dict(back["scheduler"])
    r = back["rng"][0]
    torch.set_rng_state(r["torch"])
    np.random.set_state(r["numpy"])
    random.setstate(r["python"])
    assert torch.equal(torch.rand(3), ahead[0]) and (np.random.rand(3) == ahead[1]).all() and random.random() == ahead[2]
    for _ in range(3):
        step(net, opt, sched)
        step(net2, opt2, sched2)
    for (k, a), b in zip(net.state_dict().items(), net2.state_dict().values()):
        assert torch.equal(a, b), k
    with pytest.raises(TypeError, match="without pickle"):
        save_checkpoint(str(tmp_path / "d"), {}, {}, {"bad": object()})


def _saved_step(path):
    """The step every file of a checkpoint set says it is (weights, config.json, train state)."""
    tensors, config, ts = load_checkpoint(path)
    w = tensors["w"]
    assert (w == w.flatten()[0]).all()
    return int(w.flatten()[0]), int(config["step"]), int(ts["step"]), int(ts["m"].flatten()[0])


def test_checkpoint_set_is_atomic_under_sigkill(tmp_path):
    """A process saving in a loop is SIGKILLed at several moments: every load then sees one whole set -- the same step
    in the weights, config.json and the train state -- and the folder's other files survive every swap. (Before the
    set was swapped in whole, 5 of 10 such kills left weights at step N+1 beside a train state at step N.)"""
    import signal
    path = str(tmp_path / "run")
    os.makedirs(os.path.join(path, "figs"))
    (tmp_path / "run" / "metrics.csv").write_text("step,loss\n")
    (tmp_path / "run" / "figs" / "fig8.png").write_bytes(b"png")
    sets = [({"w": torch.full((256, 1024), float(s))}, {"step": s}, {"step": s, "m": torch.full((128, 512), float(s))})
            for s in range(4)]                                      # 1 MB + 0.25 MB: a save takes milliseconds
    save_checkpoint(path, *sets[0])
    seen = set()
    for i in range(10):
        # The kill is timed from the child's own progress, not the wall clock (a fixed delay on a busy machine
        # could land before the first save finished): wait for 1-3 finished saves, then kill a tenth, two
        # tenths, ... of one save's duration into the next.
        r, w = os.pipe()
        pid = os.fork()
        if pid == 0:                                                 # child: save sets 1, 2, 3, 0, 1, ... forever
            try:
                os.close(r)
                s = 0
                while True:
                    s += 1
                    save_checkpoint(path, *sets[s % 4])
                    os.write(w, b".")
            finally:
                os._exit(1)
        os.close(w)
        t0, done = time.perf_counter(), 1 + i % 3
        for _ in range(done):
            assert os.read(r, 1) == b"."
        time.sleep((time.perf_counter() - t0) / done * i / 10)
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        os.close(r)
        steps = _saved_step(path)
        assert len(set(steps)) == 1, f"kill {i} ({i / 10:.1f} of a save after save {done}) left a mixed set {steps}"
        seen.add(steps[0])
        assert (tmp_path / "run" / "metrics.csv").read_text() == "step,loss\n"
        assert (tmp_path / "run" / "figs" / "fig8.png").read_bytes() == b"png"
    assert len(seen) > 1                                             # the kills did land at different saves
    assert not os.path.exists(tmp_path / ".run.ckpt-old")


def test_crash_between_the_two_renames_is_finished_by_load(tmp_path, monkeypatch):
    path = str(tmp_path / "run")
    save_checkpoint(path, {"w": torch.zeros(2)}, {"step": 1}, {"step": 1, "m": torch.zeros(1)})
    (tmp_path / "run" / "metrics.csv").write_text("1\n")
    real, calls = os.rename, []

    def dies_at_second_rename(a, b):
        calls.append(a)
        if len(calls) == 2:
            raise KeyboardInterrupt("the process dies here")
        real(a, b)
    monkeypatch.setattr(os, "rename", dies_at_second_rename)
    with pytest.raises(KeyboardInterrupt):
        save_checkpoint(path, {"w": torch.full((2,), 2.0)}, {"step": 2}, {"step": 2, "m": torch.full((1,), 2.0)})
    monkeypatch.undo()
    assert not os.path.exists(path)                                  # cut mid-swap: the old set is moved aside
    tensors, config, ts = load_checkpoint(path)                      # ...and the load finishes the swap
    assert config["step"] == 2 and ts["step"] == 2 and tensors["w"].tolist() == [2.0, 2.0]
    assert (tmp_path / "run" / "metrics.csv").read_text() == "1\n"
    assert sorted(os.listdir(tmp_path)) == ["run"]


def test_a_symlinked_run_folder_is_swapped_at_its_target(tmp_path):
    os.makedirs(tmp_path / "disk" / "run")
    os.symlink(tmp_path / "disk" / "run", tmp_path / "run")
    for step in (1, 2):
        save_checkpoint(str(tmp_path / "run"), {"w": torch.full((2,), float(step))}, {"step": step})
    assert os.path.islink(tmp_path / "run") and load_checkpoint(str(tmp_path / "run"))[1]["step"] == 2
    assert sorted(os.listdir(tmp_path / "disk")) == ["run"]


def test_a_pickle_in_a_run_folder_is_never_executed(tiny, tmp_path):
    import pickle
    marker = tmp_path / "pwned"

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), "w"))                        # would create a file when unpickled
    cfg, model = tiny
    d = tmp_path / "run"
    save_xvla(str(d), model)
    torch.save({"step": Payload()}, str(d / "train_state.pt"))      # an old-format / crafted train state
    _one_line_error(CheckpointError, lambda: load_checkpoint(str(d)), "train_state.pt", "format changed")
    assert load_checkpoint(str(d), with_train_state=False)[2] is None        # the weights still load
    (d / "train_state.safetensors").write_bytes(pickle.dumps(Payload()))
    _one_line_error(SafetensorsError, lambda: load_checkpoint(str(d)), "train_state.safetensors")
    load_xvla(str(d), XVLA)
    assert not marker.exists()


def test_non_finite_weights_are_refused(tiny, tmp_path):
    cfg, model = tiny
    sd = dict(model.hub_state_dict())
    sd["model.transformer.norm.weight"] = sd["model.transformer.norm.weight"].clone()
    sd["model.transformer.norm.weight"][3] = float("nan")
    save_checkpoint(str(tmp_path / "nan"), sd, {"model": cfg.to_dict()})
    _one_line_error(CheckpointError, lambda: load_xvla(str(tmp_path / "nan"), XVLA), "model.transformer.norm.weight",
                    "NaN")


def test_deeply_nested_files_give_one_line(tiny, tmp_path):
    deep = b"[" * 200_000 + b"]" * 200_000
    p = tmp_path / "deep.safetensors"
    p.write_bytes(struct.pack("<Q", len(deep)) + deep)
    _one_line_error(SafetensorsError, lambda: load_safetensors(str(p)), "nested too deeply")
    save_xvla(str(tmp_path / "c"), tiny[1])
    (tmp_path / "c" / "config.json").write_bytes(deep)
    _one_line_error(ValueError, lambda: load_checkpoint(str(tmp_path / "c")), "config.json", "nested too deeply")


@pytest.mark.parametrize("field,value,words", [("hidden", "64", ["hidden", "'64'", "int"]), ("depth", 0, ["depth"]),
                                               ("heads", True, ["heads"]), ("heads", 7, ["heads 7"]),
                                               ("patch_size", [7, 3], ["patch_size"]),
                                               ("drop_path_rate", 1.5, ["drop_path_rate"]),
                                               ("flow_form", "v", ["flow_form"])])
def test_bad_config_values_are_refused_before_building(tmp_path, monkeypatch, capsys, field, value, words):
    d = XVLAConfig.preset("full").to_dict()
    d[field] = value
    _one_line_error(ValueError, lambda: XVLAConfig.from_json({"model": d}), *words)
    folder = tmp_path / "bad"
    save_checkpoint(str(folder), {"model.w": torch.zeros(1)}, {"model": d})
    import model as model_py
    monkeypatch.setattr(model_py.FlorenceVLM, "__init__", lambda *a: pytest.fail("a module was built"))
    _one_line_error(ValueError, lambda: load_xvla(str(folder), XVLA), "config.json", *words)
    with pytest.raises(SystemExit) as e:
        model_py.main(["check", str(folder)])
    assert e.value.code == 2 and field in capsys.readouterr().err


# ---------------------------------------------------------------------------------------------------
# Tokenizers and images
# ---------------------------------------------------------------------------------------------------

def _tiny_bpe():
    # byte-level symbols: ' ' -> 'Ġ' (U+0120 = 256 + 32: the 33rd unprintable byte), 'é' = C3 A9 -> 'Ã' '©'
    vocab = {"<s>": 0, "<pad>": 1, "</s>": 2, "<unk>": 3, "p": 4, "i": 5, "c": 6, "k": 7, "Ġ": 8, "u": 9,
             "pi": 10, "ck": 11, "pick": 12, "Ġu": 13, "Ġup": 14, "a": 15, "b": 16, "bc": 17, "ab": 18,
             "Ã": 19, "©": 20, "Ġa": 21}
    merges = [("p", "i"), ("c", "k"), ("pi", "ck"), ("Ġ", "u"), ("Ġu", "p"), ("b", "c"), ("a", "b")]
    return vocab, merges


def test_bpe_tokenizer_hand_encoding(tmp_path):
    vocab, merges = _tiny_bpe()
    (tmp_path / "vocab.json").write_text(json.dumps(vocab))
    (tmp_path / "merges.txt").write_text("#version: 0.2\n" + "\n".join(" ".join(m) for m in merges) + "\n")
    tok = BartTokenizer.from_folder(str(tmp_path))
    # "pick" -> p i c k -> pi c k -> pi ck -> pick; " up" -> Ġ u p -> Ġu p -> Ġup
    # " abc" -> Ġ a b c: (b,c) ranks before (a,b) -> Ġ a bc; (Ġ,a) has no merge although 'Ġa' is in the vocab
    # "é" -> bytes C3 A9 -> 'Ã' '©'; "z" is not in the vocabulary -> <unk>
    ids = tok.encode_batch(["pick up abc", "é z"], max_len=10)
    assert ids.tolist() == [[0, 12, 14, 8, 15, 17, 2, 1, 1, 1],
                            [0, 19, 20, 8, 3, 2, 1, 1, 1, 1]]
    # truncation keeps <s> + the first 3 tokens + </s>; " pick" -> Ġ pick (no (Ġ, pick) merge)
    assert tok.encode_batch(["pick up pick up"], max_len=5).tolist() == [[0, 12, 14, 8, 2]]
    # the same tokenizer as tokenizer.json (merges as "a b" strings, specials in added_tokens)
    d2 = tmp_path / "tj"
    d2.mkdir()
    special = {k: v for k, v in vocab.items() if k.startswith("<")}
    plain = {k: v for k, v in vocab.items() if not k.startswith("<")}
    (d2 / "tokenizer.json").write_text(json.dumps({
        "added_tokens": [{"id": v, "content": k} for k, v in special.items()],
        "model": {"type": "BPE", "vocab": plain, "merges": [" ".join(m) for m in merges]}}))
    assert torch.equal(BartTokenizer.from_folder(str(d2)).encode_batch(["pick up abc", "é z"], 10), ids)
    _one_line_error(FileNotFoundError, lambda: BartTokenizer.from_folder(str(tmp_path / "none")), "vocab.json")


def test_word_tokenizer_covers_table1_and_colours():
    tok = WordTokenizer()
    cfg = XVLAConfig.preset("tiny")
    assert len(tok) <= cfg.vocab_size
    ids = tok.encode_batch(TABLE1, max_len=50)
    assert ids.shape == (4, 50) and ids.dtype == torch.long
    assert (ids != tok.unk).all()                                          # every word known
    assert (ids[:, 0] == 0).all()
    n_words = [len(s.split()) for s in TABLE1]
    for row, n in zip(ids, n_words):
        assert row[n + 1] == 2 and (row[n + 2:] == 1).all()                # </s> then pads
    colours = [tok.encode(f"pick up {c} cube")[3] for c in ("orange", "blue", "black", "red", "yellow")]
    assert len(set(colours)) == 5 and tok.unk not in colours


def test_preprocess_images():
    img = torch.zeros(2, 3, 48, 80, 3, dtype=torch.uint8)
    img[..., 0], img[..., 1], img[..., 2] = 255, 128, 0
    x = preprocess_images(img, 64)
    assert x.shape == (2, 3, 3, 64, 64) and x.dtype == torch.float32
    want = [(1.0 - 0.485) / 0.229, (128 / 255 - 0.456) / 0.224, (0.0 - 0.406) / 0.225]
    for c in range(3):
        assert torch.allclose(x[:, :, c], torch.full_like(x[:, :, c], want[c]), atol=1e-5)
    assert torch.allclose(preprocess_images(img.float() / 255, 64), x, atol=1e-6)   # float in [0, 1] = uint8 path
    with pytest.raises(ValueError, match="divide by 255"):
        preprocess_images(img.float(), 64)
    with pytest.raises(ValueError, match="channels-last"):
        preprocess_images(torch.zeros(3, 8, 8), 8)


# ---------------------------------------------------------------------------------------------------
# Training
# ---------------------------------------------------------------------------------------------------

def test_tiny_overfits_a_fixed_batch():
    torch.manual_seed(0)
    cfg = XVLAConfig.preset("tiny")
    model = XVLA(cfg)
    b = tiny_batch(cfg, B=2, seed=3)
    t_eval, eps_eval = torch.tensor([0.25, 0.75]), torch.randn(2, cfg.chunk, 20)

    def eval_loss():
        model.eval()
        with torch.no_grad():
            return model(**b, t=t_eval, eps=eps_eval)["total"].item()
    before = eval_loss()
    opt = torch.optim.AdamW(model.parameters(), lr=2e-3)
    model.train()
    for _ in range(30):
        loss = model(**b)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = eval_loss()
    print(f"overfit: loss {before:.2f} -> {after:.2f}")
    assert after < 0.5 * before, (before, after)
