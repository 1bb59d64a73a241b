"""Parity with LeRobot 0.6.1's X-VLA on a reference fixture (format: tests/fixtures/xvla_tiny/README.md).

The fixture folder comes from XVLA_FIXTURE_DIR (default tests/fixtures/xvla_tiny, vendored); the architecture is built
ONLY from its config.json, so any fixture in that format (other dims, views, seeds) runs unchanged. Every `out.*`
tensor of io.safetensors is compared (test_every_reference_tensor_is_checked makes sure none is skipped).
"""
import json
import os
import re

import pytest
import torch

from conftest import FIXTURES
from machinery.hub import load_hub_state_dict
from model import (XVLA, XVLAConfig, cosine_temporal_table, ee6d_preprocess, load_safetensors, stratified_t,
                   timestep_embedding, tokens_to_map)

FIXTURE = os.environ.get("XVLA_FIXTURE_DIR", os.path.join(FIXTURES, "xvla_tiny"))
# README "Tolerances": about atol 1e-4 / rtol 1e-4 on features and actions, rtol 1e-5 on the loss terms
ATOL, RTOL, LOSS_RTOL = 1e-4, 1e-4, 1e-5


class Recorder(torch.nn.Module):
    """Stands in for the action transformer (same call signature) and records what it is given and returns."""

    def __init__(self, tf):
        super().__init__()
        self.tf, self.inputs, self.ts, self.outputs = tf, [], [], []

    def forward(self, domain_id, vlm_features, aux_visual_inputs, action_with_noise, proprio, t):
        out = self.tf(domain_id, vlm_features, aux_visual_inputs, action_with_noise, proprio, t)
        self.inputs.append(action_with_noise)
        self.ts.append(t.reshape(-1).expand(action_with_noise.shape[0]))
        self.outputs.append(out)
        return out


@pytest.fixture(scope="module")
def fx():
    if not os.path.isdir(FIXTURE):
        pytest.fail(f"fixture folder {FIXTURE} not found; set XVLA_FIXTURE_DIR to a folder in the xvla_tiny format")
    with open(os.path.join(FIXTURE, "config.json")) as f:
        config = json.load(f)
    cfg = XVLAConfig.from_json(config)
    model = XVLA(cfg).eval()
    weights = load_safetensors(os.path.join(FIXTURE, "model.safetensors"))
    load_hub_state_dict(model, weights, strict=True, source=FIXTURE)
    io = load_safetensors(os.path.join(FIXTURE, "io.safetensors"))
    inp = {k[3:]: v for k, v in io.items() if k.startswith("in.")}
    ref = {k[4:]: v for k, v in io.items() if k.startswith("out.")}
    return dict(config=config, cfg=cfg, model=model, weights=weights, inp=inp, ref=ref, got=run_all(model, cfg,
                                                                                                     config, inp, ref))


def run_all(model, cfg, config, i, ref):
    """Run our model on the fixture's inputs and collect a tensor for every reference name."""
    got, hooks = {}, []
    tower, enc, tf = model.vlm.vision_tower, model.vlm.language_model.model.encoder, model.transformer

    def put(name, value):
        got.setdefault(name, value.detach().clone())                # first call only (the primary-view pass)

    # ---- DaViT taps on the primary view (NCHW) -------------------------------------------------------
    for s, conv in enumerate(tower.convs):
        hooks.append(conv.register_forward_hook(
            lambda m, a, out, s=s: put(f"davit.convs.{s}.out", tokens_to_map(out[0], out[1]))))
        for j, blk in enumerate(tower.blocks[s]):
            for nm in ("spatial_block", "channel_block"):
                hooks.append(getattr(blk, nm).register_forward_hook(
                    lambda m, a, out, s=s, j=j, nm=nm: put(f"davit.blocks.{s}.{j}.{nm}.out", tokens_to_map(out, a[1]))))
    with torch.no_grad():
        tokens, hw = tower(i["images"][:, 0])
    for h in hooks:
        h.remove()
    hooks.clear()
    got["davit_primary_tokens"] = tokens
    got["davit_primary"] = tokens_to_map(tokens, hw)

    # ---- projector input for every view, zeros where the view is invalid --------------------------------
    B, V = i["image_mask"].shape
    pre = None
    with torch.no_grad():
        flat, valid = i["images"].flatten(0, 1), i["image_mask"].flatten()
        t_valid, hw_v = tower(flat[valid])
        p_valid = model.vlm.image_pre_projection(t_valid, hw_v)
        pre = torch.zeros(B * V, *p_valid.shape[1:])
        pre[valid] = p_valid
    got["projector_pre_projection"] = pre.view(B, V, *p_valid.shape[1:])

    # ---- VLM pass with encoder taps -----------------------------------------------------------------------
    hooks.append(enc.register_forward_pre_hook(lambda m, a: put("bart_inputs_embeds", a[0])))
    hooks.append(enc.layernorm_embedding.register_forward_hook(lambda m, a, out: put("bart.layernorm_embedding.out",
                                                                                     out)))
    for l, layer in enumerate(enc.layers):
        hooks.append(layer.register_forward_hook(lambda m, a, out, l=l: put(f"bart.layers.{l}.out", out)))
    with torch.no_grad():
        vlm = model.forward_vlm(i["input_ids"], i["images"], i["image_mask"])
        got["text_embeds"] = model.vlm.embed_text(i["input_ids"])
    for h in hooks:
        h.remove()
    hooks.clear()
    got["image_tokens"], got["vlm_features"], got["aux_visual_inputs"] = (
        vlm["image_tokens"], vlm["vlm_features"], vlm["aux_visual_inputs"])

    # ---- standalone transformer, raw and preprocessed ------------------------------------------------------
    hooks.append(tf.action_encoder.register_forward_pre_hook(lambda m, a: put("transformer.action_encoder.in", a[0])))
    hooks.append(tf.action_encoder.register_forward_hook(lambda m, a, out: put("transformer.action_encoder.out", out)))
    hooks.append(tf.blocks[0].register_forward_pre_hook(lambda m, a: put("transformer.blocks_in", a[0])))
    for b, blk in enumerate(tf.blocks):   # the last block computes only the head's rows: redo all rows to compare
        hooks.append(blk.register_forward_hook(lambda m, a, out, b=b: put(
            f"transformer.blocks.{b}.out", out if out.shape == a[0].shape else m.forward(a[0]))))
    args = (i["domain_id"], vlm["vlm_features"], vlm["aux_visual_inputs"])
    with torch.no_grad():
        got["transformer_out"] = tf(*args, i["transformer_x_t"], i["proprio"], i["transformer_t"])
        for h in hooks:
            h.remove()
        p, x = ee6d_preprocess(i["proprio"], i["transformer_x_t"])
        got["transformer_out_preprocessed"] = tf(*args, x, p, i["transformer_t"])
    got["transformer.time_emb"] = timestep_embedding(i["transformer_t"], cfg.dim_time)

    # ---- training loss from the recorded t and eps -------------------------------------------------------------
    rec = Recorder(tf)
    with torch.no_grad():
        out = model(i["input_ids"], i["images"], i["image_mask"], i["domain_id"], i["proprio"], i["action"],
                    t=ref["train_t"], eps=ref["train_eps"], transformer=rec)
    got["train_x_t"], got["train_x_t_preprocessed"], got["train_pred"] = out["x_t"], rec.inputs[0], rec.outputs[0]
    for k in ("position_loss", "rotate6D_loss", "gripper_loss", "total"):
        got[f"loss.{k}"] = out[k]
    # u, t, eps as our forward draws them after the fixture's seed (LeRobot's order: u = rand(1), then eps)
    torch.manual_seed(config["io"]["train_seed"])
    with torch.no_grad():
        seeded = model(i["input_ids"], i["images"], i["image_mask"], i["domain_id"], i["proprio"], i["action"])
    got["train_t"], got["train_eps"] = seeded["t"], seeded["eps"]
    got["train_u"] = seeded["u"]
    got["_seeded_total"] = seeded["total"]

    # ---- 10-step sample from the recorded eps -----------------------------------------------------------------
    S = ref["sample.t_steps"].shape[0]
    rec = Recorder(tf)
    got["sample_actions"] = model.generate_actions(i["input_ids"], i["images"], i["image_mask"], i["domain_id"],
                                                   i["proprio"], steps=S, eps=ref["sample_eps"], transformer=rec)
    got["sample.x_t_steps"] = torch.stack(rec.inputs)
    got["sample.t_steps"] = torch.stack(rec.ts)
    got["sample.pred_steps"] = torch.stack(rec.outputs)
    got["sample_actions_raw"] = rec.outputs[-1]
    torch.manual_seed(config["io"]["sample_seed"])
    got["_seeded_sample"] = model.generate_actions(i["input_ids"], i["images"], i["image_mask"], i["domain_id"],
                                                   i["proprio"], steps=S)
    torch.manual_seed(config["io"]["sample_seed"])
    got["sample_eps"] = model.sample_noise(B)
    return got


def _close(got, ref, name, atol=ATOL, rtol=RTOL):
    assert name in got, f"no value computed for reference tensor {name!r}"
    g, r = got[name].float(), ref[name].float()
    assert tuple(g.shape) == tuple(r.shape), f"{name}: shape {tuple(g.shape)} vs reference {tuple(r.shape)}"
    err = (g - r).abs().max().item() if r.numel() else 0.0
    assert torch.allclose(g, r, atol=atol, rtol=rtol), f"{name}: max abs diff {err:.3e} (atol {atol}, rtol {rtol})"


def _names(fx, pattern):
    names = [n for n in fx["ref"] if re.fullmatch(pattern, n)]
    assert names, f"fixture has no tensors matching {pattern!r}"
    return names


def test_strict_load_and_layout(fx):
    cfg, model, config = fx["cfg"], fx["model"], fx["config"]
    # our hub layout = the fixture's model_keys.txt, line for line (module state-dict order and shapes)
    with open(os.path.join(FIXTURE, "model_keys.txt")) as f:
        want = [ln.rstrip("\n") for ln in f if ln.strip()]
    ours = [f"{k} [{', '.join(map(str, v.shape))}]" for k, v in model.hub_state_dict().items()]
    assert ours == want
    assert set(model.hub_state_dict()) == set(fx["weights"]), "file keys differ from the model's hub keys"
    assert model.num_parameters() == config["param_count_unique"]
    assert sum(v.numel() for v in model.hub_state_dict().values()) == config["hub_file_elements"]
    # the cosine temporal buffer we compute equals the one LeRobot saved
    table = cosine_temporal_table(cfg.max_temporal_embeddings, cfg.dim_embed[-1])
    assert torch.allclose(table, fx["weights"]["model.vlm.visual_temporal_embed.pos_idx_to_embed"], atol=1e-6)
    # the tied token table: one tensor behind both names
    lm = model.vlm.language_model.model
    assert lm.shared.weight is lm.encoder.embed_tokens.weight


def test_davit(fx):
    for n in _names(fx, r"davit\..*") + ["davit_primary", "davit_primary_tokens"]:
        _close(fx["got"], fx["ref"], n)


def test_projector(fx):
    for n in ("projector_pre_projection", "image_tokens", "aux_visual_inputs"):
        _close(fx["got"], fx["ref"], n)
    # invalid views are exact zeros (never run through DaViT)
    mask = fx["inp"]["image_mask"]
    assert (fx["got"]["image_tokens"][~mask] == 0).all()


def test_encoder(fx):
    for n in ["text_embeds", "bart_inputs_embeds", "vlm_features"] + _names(fx, r"bart\..*"):
        _close(fx["got"], fx["ref"], n)


def test_transformer(fx):
    for n in _names(fx, r"transformer[._].*"):
        _close(fx["got"], fx["ref"], n)


def test_loss_terms(fx):
    got, ref = fx["got"], fx["ref"]
    for n in ("train_x_t", "train_x_t_preprocessed", "train_pred"):
        _close(got, ref, n)
    for n in _names(fx, r"loss\..*"):
        _close(got, ref, n, atol=0.0, rtol=LOSS_RTOL)
    # the seeded forward draws the fixture's u (through t) and eps, and so reproduces the loss
    B = ref["train_t"].shape[0]
    assert torch.allclose(stratified_t(B, u=ref["train_u"]), ref["train_t"], atol=1e-7)
    _close(got, ref, "train_u", atol=0, rtol=0)
    _close(got, ref, "train_t", atol=1e-7, rtol=0)
    _close(got, ref, "train_eps", atol=0, rtol=0)
    assert torch.allclose(got["_seeded_total"], ref["loss.total"], atol=0.0, rtol=LOSS_RTOL)


def test_sample(fx):
    got, ref = fx["got"], fx["ref"]
    for n in ("sample.x_t_steps", "sample.t_steps", "sample.pred_steps", "sample_actions_raw", "sample_actions"):
        _close(got, ref, n)
    # seeded: generate_actions draws the fixture's eps itself
    _close(got, ref, "sample_eps", atol=0, rtol=0)
    assert torch.allclose(got["_seeded_sample"], ref["sample_actions"], atol=ATOL, rtol=RTOL)
    g = ref["sample_actions"][..., [9, 19]]
    assert ((g > 0) & (g < 1)).all()


def test_every_reference_tensor_is_checked(fx):
    checked = set(fx["got"])
    missing = sorted(set(fx["ref"]) - checked)
    assert not missing, f"reference tensors without a computed counterpart: {missing}"
    bad = []
    for n in fx["ref"]:
        if n.startswith("loss."):
            ok = torch.allclose(fx["got"][n], fx["ref"][n], atol=0.0, rtol=LOSS_RTOL)
        else:
            ok = (fx["got"][n].shape == fx["ref"][n].shape and
                  torch.allclose(fx["got"][n].float(), fx["ref"][n].float(), atol=ATOL, rtol=RTOL))
        if not ok:
            bad.append(n)
    assert not bad, f"out of tolerance: {bad}"
