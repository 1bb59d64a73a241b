"""Machinery, not the thesis: validation of a model config (before any module is built) and of the ids given to a
model, each fault one ValueError line naming the value."""
import math
from dataclasses import fields


def check_config(cfg):
    """Every field's type and size, then the rules tying fields together: one ValueError naming the field, raised
    before any module is built. Returns cfg."""
    stages = len(cfg.dim_embed) if isinstance(cfg.dim_embed, tuple) else 0
    for f in fields(cfg):
        v, low = getattr(cfg, f.name), (0 if f.name.endswith("_token_id") or f.name == "patch_padding" else 1)
        number = type(v) in (int, float) and math.isfinite(v)
        if f.type is tuple:
            kind, what = (bool, "true/false") if f.name == "patch_prenorm" else (int, f"ints >= {low}")
            ok = isinstance(v, tuple) and len(v) == stages > 0 and all(type(e) is kind and e >= low * (kind is int)
                                                                        for e in v)
            want = f"a list of {stages or 'one or more'} {what}, one per DaViT stage"
        elif f.type is int:
            ok, want = type(v) is int and v >= low, f"an int >= {low}"
        elif f.type is float and "drop" in f.name:
            ok, want = number and 0 <= v < 1, "a number in [0, 1)"
        elif f.type is float:
            ok, want = number and v > 0, "a positive number"
        elif f.type is bool:
            ok, want = type(v) is bool, "true or false"
        else:
            ok, want = v in ("x0", "velocity"), "'x0' or 'velocity'"
        if not ok:
            raise ValueError(f"XVLAConfig.{f.name} = {v!r}: must be {want}")
    rules = [(cfg.projection_dim == cfg.d_model, "projection_dim must equal d_model (facts X1.4)"),
             (cfg.action_dim == 20, "action_dim must be 20, the ee6d action space (facts X4)"),
             (cfg.hidden % cfg.heads == 0, f"hidden {cfg.hidden} must be a multiple of heads {cfg.heads}"),
             (cfg.d_model % cfg.encoder_heads == 0,
              f"d_model {cfg.d_model} must be a multiple of encoder_heads {cfg.encoder_heads}")]
    rules += [(c % h == 0 and c % g == 0, f"dim_embed[{i}] = {c} must be a multiple of num_heads[{i}] and "
               f"num_groups[{i}]") for i, (c, h, g) in enumerate(zip(cfg.dim_embed, cfg.num_heads, cfg.num_groups))]
    for ok, msg in rules:
        if not ok:
            raise ValueError(f"XVLAConfig: {msg}")
    return cfg


def check_inputs(cfg, input_ids, domain_id):
    """Clear errors for ids the embedding tables would reject with an opaque IndexError."""
    if input_ids.numel() and int(input_ids.max()) >= cfg.vocab_size:
        raise ValueError(f"token id {int(input_ids.max())} >= vocab_size {cfg.vocab_size}: the tokenizer does "
                         f"not match the model (WordTokenizer for tiny presets, BartTokenizer for full)")
    if domain_id.numel() and not (0 <= int(domain_id.min()) and int(domain_id.max()) < cfg.num_domains):
        raise ValueError(f"domain_id {domain_id.tolist()} outside [0, {cfg.num_domains}): the model has "
                         f"{cfg.num_domains} soft-prompt rows")


def check_batch(input_ids, images, image_mask):
    """The shapes XVLA.forward_vlm takes: images (B, V, 3, H, W), image_mask (B, V), input_ids (B, L)."""
    assert images.dim() == 5 and images.shape[2] == 3, f"images must be (B, V, 3, H, W), got {tuple(images.shape)}"
    B, V = images.shape[:2]
    assert image_mask.shape == (B, V), f"image_mask must be (B, V) = {(B, V)}, got {tuple(image_mask.shape)}"
    assert input_ids.shape[0] == B, f"input_ids batch {input_ids.shape[0]} != images batch {B}"
