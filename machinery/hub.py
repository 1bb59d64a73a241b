"""Machinery, not the thesis: the X-VLA hub formats. The three config.json layouts (ours, LeRobot's
`"type": "xvla"`, the reference fixture's), LeRobot 0.6's native key names renamed to the hub's, loading a
hub-layout state dict strictly, and `load_xvla`, a checkpoint folder -> model. The model's classes are passed in
(model.py imports this module, so it imports nothing of model.py)."""
import os
import re
from collections import OrderedDict
from dataclasses import fields, replace

import torch

from machinery.checkpoints import CheckpointError, load_checkpoint
from machinery.checks import check_config


def config_from_json(d, cls):
    """A parsed config.json -> cls (model.XVLAConfig), checked: ours ({"model": {...}}), LeRobot's ("type": "xvla")
    or a reference fixture's layout."""
    d = d if isinstance(d, dict) else {}
    if "model" in d:
        m, names = d["model"], {f.name for f in fields(cls)}
        if not isinstance(m, dict):
            raise ValueError(f"config 'model' must be a JSON object of XVLAConfig fields, not {type(m).__name__}")
        if set(m) - names:
            raise ValueError(f"unknown XVLAConfig field(s) {sorted(set(m) - names)}; known fields: {sorted(names)}")
        return check_config(cls(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in m.items()}))
    if d.get("type") == "xvla":
        return config_from_lerobot(d, cls)
    if "vision" in d and "head" in d:
        return config_from_fixture(d, cls)
    raise ValueError("config.json has neither a 'model' section, a LeRobot 'type': 'xvla', nor a fixture layout; "
                     "cannot tell the architecture")


def _pick(src, names):
    """{our field: src[their key]} for each key `src` gives (not null); JSON lists become the per-stage tuples."""
    got = {ours: src[theirs] for ours, theirs in names.items() if src.get(theirs) is not None}
    return {k: (tuple(v) if isinstance(v, list) else v) for k, v in got.items()}


# XVLAConfig field -> its key in a foreign config.json (facts X1.1-X1.2, X7; tests/fixtures/xvla_tiny/README.md)
_HEAD_KEYS = dict(chunk="chunk_size", hidden="hidden_size", depth="depth", heads="num_heads", mlp_ratio="mlp_ratio",
                  num_domains="num_domains", len_soft_prompts="len_soft_prompts", dim_time="dim_time",
                  max_len_seq="max_len_seq", num_denoising_steps="num_denoising_steps")
_TEXT_KEYS = dict(vocab_size="vocab_size", d_model="d_model", encoder_layers="encoder_layers",
                  encoder_heads="encoder_attention_heads", encoder_ffn_dim="encoder_ffn_dim",
                  max_position_embeddings="max_position_embeddings")
_DROPOUT_KEYS = dict(text_dropout="dropout", attention_dropout="attention_dropout",
                     activation_dropout="activation_dropout")
_VISION_KEYS = {k: k for k in ("dim_embed", "depths", "num_heads", "num_groups", "patch_size", "patch_stride",
                               "patch_padding", "patch_prenorm", "window_size", "projection_dim", "drop_path_rate")}


def config_from_fixture(d, cls):
    """A reference fixture's config.json (tests/fixtures/xvla_tiny/README.md) -> XVLAConfig; an absent field keeps
    the full preset's value, absent dropouts are 0.0 (facts X1.2)."""
    tc = d.get("florence_config_hub_format", {}).get("text_config", {})
    return check_config(replace(
        cls(), **_pick(d["io"], dict(image_size="image_size", num_views="num_views", max_text_len="text_len")),
        **_pick(d["head"], dict(_HEAD_KEYS, action_dim="dim_action", proprio_dim="dim_proprio")),
        **_pick(d["vision"], dict(_VISION_KEYS, vision_mlp_ratio="mlp_ratio", qkv_bias="qkv_bias",
                                  image_pos_embed_max="image_pos_embed_max",
                                  max_temporal_embeddings="max_temporal_embeddings")),
        **_pick(d["text"], dict(_TEXT_KEYS, pad_token_id="pad_token_id", bos_token_id="bos_token_id",
                                eos_token_id="eos_token_id")),
        **{ours: tc.get(theirs, 0.0) for ours, theirs in _DROPOUT_KEYS.items()}))


def config_from_lerobot(d, cls):
    """LeRobot's config.json ("type": "xvla") -> the full preset with the fields it overrides."""
    fc = d.get("florence_config") or {}
    vc, tc = fc.get("vision_config") or {}, fc.get("text_config") or {}
    over = dict(_pick(d, dict(_HEAD_KEYS, proprio_dim="max_state_dim", action_dim="max_action_dim",
                              num_views="num_image_views")), **_pick(tc, _TEXT_KEYS))
    if tc:                                                           # dropouts a hub config omits are 0.0 (facts X1.2)
        over.update({ours: tc.get(theirs, 0.0) for ours, theirs in _DROPOUT_KEYS.items()})
    # Vision keys come in two spellings (facts X1.2): the hub's vendored Florence-2 format (`dim_embed`, nested
    # `image_pos_embed` / `visual_temporal_embedding`) and the native transformers format LeRobot 0.6.1's
    # save_pretrained writes (`embed_dim`, flat `max_position_embeddings` / `max_temporal_embeddings`, and `mlp_ratio`
    # / `qkv_bias`, which the vendored code hard-codes). Either loads; where both are given they must agree.
    pos, tmp = vc.get("image_pos_embed") or {}, vc.get("visual_temporal_embedding") or {}
    hub = dict(_pick(vc, _VISION_KEYS), **_pick(pos, {"image_pos_embed_max": "max_pos_embeddings"}),
               **_pick(tmp, {"max_temporal_embeddings": "max_temporal_embeddings"}))
    native = _pick(vc, dict(dim_embed="embed_dim", image_pos_embed_max="max_position_embeddings", qkv_bias="qkv_bias",
                            max_temporal_embeddings="max_temporal_embeddings", vision_mlp_ratio="mlp_ratio"))
    for k in native:
        if k in hub and hub[k] != native[k]:
            raise ValueError(f"florence_config.vision_config gives {k} twice with different values ({hub[k]!r} in the "
                             f"hub spelling, {native[k]!r} in the native one); keep one")
    over.update(native, **hub)
    if d.get("resize_imgs_with_padding"):
        over["image_size"] = d["resize_imgs_with_padding"][0]
    return check_config(replace(cls(), **over))


# LeRobot >= 0.6's in-memory names (native transformers Florence2) -> hub names: facts X6.2's renames, undone in order
_NATIVE_TO_HUB = [(r"_block\.conv([12])\.", r"_block.conv\1.fn.dw."),
                  (r"_block\.(window|channel)_attn\.", r"_block.\1_attn.fn."),
                  (r"spatial_block\.norm1\.", "spatial_block.window_attn.norm."),
                  (r"channel_block\.norm1\.", "channel_block.channel_attn.norm."),
                  (r"_block\.ffn\.", "_block.ffn.fn.net."), (r"_block\.norm2\.", "_block.ffn.norm."),
                  (r"(vision_tower\.convs\.\d+)\.conv\.", r"\1.proj."),
                  (r"multi_modal_projector\.(image_proj_norm|visual_temporal_embed)\.", r"\1."),
                  (r"multi_modal_projector\.image_position_embed\.", "image_pos_embed."),
                  (r"^model\.vlm\.language_model\.(?!model\.|final_logits_bias$)", "model.vlm.language_model.model.")]


def native_to_hub(sd):
    """Keys outside `model.vlm.` pass through; the projection, a bias-free Linear there, is stored transposed."""
    out = OrderedDict()
    for k, v in sd.items():
        if k == "model.vlm.multi_modal_projector.image_projection.weight":
            k, v = "model.vlm.image_projection", v.t()
        elif k.startswith("model.vlm."):
            for pattern, repl in _NATIVE_TO_HUB:
                k = re.sub(pattern, repl, k)
        out[k] = v
    return out


def _kind(dtype):
    return "float" if dtype.is_floating_point else "bool" if dtype == torch.bool else "integer"


def cast_checked(name, v, like, source):
    """File tensor `v` cast to the dtype of the module's `like`: refused with one line naming it when its dtype kind
    differs (integers or booleans for a float parameter: a relabelled header, not weights) or when it is not finite
    after the cast (an F64 1e300 is finite in the file and inf in float32)."""
    if _kind(v.dtype) != _kind(like.dtype):
        raise CheckpointError(f"{source}: tensor {name!r} is {str(v.dtype)[6:]} in the file, the model's is "
                              f"{str(like.dtype)[6:]}; its dtype label is wrong or it is not this model's tensor -- "
                              f"use the checkpoint as it was saved")
    c = v.to(like.dtype)
    if c.is_floating_point() and not bool(torch.isfinite(c).all()):
        raise CheckpointError(f"{source}: tensor {name!r} is not finite as {str(like.dtype)[6:]} (NaN, inf, or "
                              f"{str(v.dtype)[6:]} values beyond its range); the file is damaged or was converted "
                              f"wrongly -- use an earlier checkpoint")
    return c


def load_module(module, sd, source, prefix=""):
    """A state dict into `module` strictly (policy.py's decoders and fusion), through cast_checked; missing,
    unexpected or wrongly shaped keys are one CheckpointError line."""
    own = module.state_dict()
    missing, unexpected = [k for k in own if k not in sd], [k for k in sd if k not in own]
    wrong = [f"{prefix}{k} (file {list(sd[k].shape)} vs model {list(own[k].shape)})"
             for k in sd if k in own and sd[k].shape != own[k].shape]
    if missing or unexpected or wrong:
        parts = [f"{len(ks)} {what}: " + ", ".join(ks) for what, ks in
                 (("missing", [prefix + k for k in missing]), ("unexpected", [prefix + k for k in unexpected]),
                  ("with wrong shape", wrong)) if ks]
        raise CheckpointError(f"{source} does not match the module under {prefix!r} -- " + "; ".join(parts))
    module.load_state_dict({k: cast_checked(prefix + k, v, own[k], source) for k, v in sd.items()}, strict=True)


def load_hub_state_dict(model, sd, strict=True, source="state dict"):
    """Load the `model.*` keys into `model` (an XVLA; other prefixes, e.g. `decoder.`, are their owners'), cast to
    the model's dtype (cast_checked: the same dtype kind, finite after the cast); also LeRobot 0.6's native names
    (facts X6.2) and the token table as `...encoder.embed_tokens` (hub file) or `...model.shared` (HF saves). The
    two deterministic buffers may be absent (facts X8): the model computes them."""
    own = model.state_dict()
    if any(k.startswith("model.vlm.multi_modal_projector.") for k in sd):   # LeRobot >= 0.6 native names
        sd = native_to_hub(sd)
    sub = {k[len("model."):]: v for k, v in sd.items() if k.startswith("model.")}
    if not sub:
        raise CheckpointError(f"{source}: no key starts with 'model.' ({len(sd)} keys, e.g. {list(sd)[:3]}); "
                              f"expected the lerobot/xvla-base hub layout")
    alias, emb = "vlm.language_model.model.shared.weight", "vlm.language_model.model.encoder.embed_tokens.weight"
    if alias in sub:
        sub.setdefault(emb, sub.pop(alias))
    for k, v in model.computed_buffers().items():
        sub.setdefault(k, v)
    missing, unexpected = [k for k in own if k not in sub], [k for k in sub if k not in own]
    wrong = [f"{k} (file {list(sub[k].shape)} vs model {list(own[k].shape)})"
             for k in sub if k in own and sub[k].shape != own[k].shape]
    if strict and (missing or unexpected or wrong):
        parts = [f"{len(ks)} {what}: " + ", ".join("model." + k for k in ks) for what, ks in
                 (("missing", missing), ("unexpected", unexpected), ("with wrong shape", wrong)) if ks]
        raise CheckpointError(f"{source} does not match this XVLAConfig -- " + "; ".join(parts) +
                              " -- build the model with the checkpoint's config (or preset) and load again")
    with torch.no_grad():
        for k, v in sub.items():
            if k in own and v.shape == own[k].shape:
                own[k].copy_(cast_checked("model." + k, v, own[k], source))
    return {"missing": missing, "unexpected": unexpected, "wrong_shape": wrong}


def load_xvla(path, model_class, strict=True):
    """A checkpoint folder (ours, or a LeRobot/hub `pretrained_model` folder) -> (model, config dict), the model an
    instance of `model_class` (model.XVLA, built from its `config_class`), in eval mode."""
    read_config = model_class.config_class.from_json
    tensors, config, _ = load_checkpoint(path, with_train_state=False, config_check=read_config)
    try:
        cfg = read_config(config)
    except ValueError as e:
        raise ValueError(f"{os.path.join(path, 'config.json')}: {e}") from None
    with torch.device("meta" if strict else "cpu"):     # meta: no init (30 s faster at full); the load fills it
        model = model_class(cfg)
    model = model.to_empty(device="cpu") if strict else model
    load_hub_state_dict(model, tensors, strict=strict, source=os.path.join(path, "model.safetensors"))
    return model.eval(), config
