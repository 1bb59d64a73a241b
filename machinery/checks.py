"""Machinery, not the thesis: validation of a model config (before any module is built), of the rest of a
checkpoint's config.json (domain id, proprio statistics, decoder and fusion sections) and of the ids given to a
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


def _number(v):
    return type(v) in (int, float) and math.isfinite(v)


def _check_section(d, cls, where, optional=()):
    """A saved dataclass config (a decoder's, the fusion's): every field of `cls` (bar `optional`), each of its
    default's type -- ints >= 1, positive numbers, strings, lists of ints (>= 0 for layers, >= 1 and two for grid)."""
    if not isinstance(d, dict):
        raise ValueError(f"{where} must be a JSON object of {cls.__name__} fields, not {d!r}")
    names = [f.name for f in fields(cls)]
    missing, unknown = [n for n in names if n not in d and n not in optional], sorted(set(d) - set(names))
    if missing or unknown:
        raise ValueError(f"{where} " + "; ".join(([f"lacks {missing}"] if missing else []) + ([
            f"has unknown {unknown} ({cls.__name__} fields: {names})"] if unknown else [])) + "; the file is damaged")
    for f in (f for f in fields(cls) if f.name in d):
        v, kind, low = d[f.name], type(f.default), 0 if f.name == "layers" else 1
        ok = {int: lambda: type(v) is int and v >= 1, float: lambda: _number(v) and v > 0,
              str: lambda: isinstance(v, str),
              tuple: lambda: isinstance(v, list) and len(v) > 0 and (f.name != "grid" or len(v) == 2) and
              all(type(e) is int and e >= low for e in v)}.get(kind, lambda: True)()
        if not ok:
            raise ValueError(f"{where}.{f.name} = {v!r}: must be " + {
                int: "an int >= 1", float: "a positive number", str: "a string",
                tuple: f"a list of {'two ' if f.name == 'grid' else ''}ints >= {low}"}[kind])


def check_run_config(config, mcfg, source, decoder_cls, fusion_cls):
    """A checkpoint's config.json beyond its model section, checked at load before any module is built (README
    "Safety and failure behaviour"): domain_id an int row of the model's soft prompts; the proprio statistics
    (norm_stats, data) proprio_dim finite numbers, std > 0; each decoder section a whole `decoder_cls` of the
    model's width; the fusion section a whole `fusion_cls` (gate_form may be absent: older runs). None: scratch.
    Returns mcfg."""
    if not config:
        return mcfg
    where = f"{source}: config.json"
    dom = config.get("domain_id")
    if "domain_id" in config and not (type(dom) is int and 0 <= dom < mcfg.num_domains):
        raise ValueError(f"{where} domain_id {dom!r}: must be an int in [0, {mcfg.num_domains}), a soft-prompt row "
                         f"of the model")
    for sec in ("norm_stats", "data"):
        stats = config.get(sec)
        if sec == "norm_stats" and stats is not None and not isinstance(stats, dict):
            raise ValueError(f"{where} norm_stats must be an object with proprio_mean and proprio_std, not {stats!r}")
        for k in ("proprio_mean", "proprio_std") if isinstance(stats, dict) else ():
            v = stats.get(k)
            if k not in stats:
                continue
            if not isinstance(v, list) or len(v) != mcfg.proprio_dim:
                raise ValueError(f"{where} {sec}.{k} has {len(v) if isinstance(v, list) else v!r} value(s), the "
                                 f"model's proprio_dim is {mcfg.proprio_dim}; the file is damaged -- retrain or "
                                 f"restore it")
            bad = next((i for i, x in enumerate(v) if not (_number(x) and (x > 0 or k == "proprio_mean"))), None)
            if bad is not None:
                raise ValueError(f"{where} {sec}.{k}[{bad}] = {v[bad]!r}: must be a finite number"
                                 f"{' > 0' if k == 'proprio_std' else ''}; the file is damaged -- retrain or "
                                 f"restore it")
    decs = config.get("decoders")
    if decs is not None and not isinstance(decs, dict):
        raise ValueError(f"{where} decoders must be an object of name -> DecoderConfig fields, not {decs!r}")
    for name, d in (decs or {}).items():
        _check_section(d, decoder_cls, f"{where} decoders.{name}")
        if d["d_z"] != mcfg.d_model:
            raise ValueError(f"{where} decoders.{name}.d_z = {d['d_z']}: must be the model's d_model {mcfg.d_model}")
    fus = config.get("fusion")
    if fus is not None:
        _check_section(fus, fusion_cls, f"{where} fusion", optional=("gate_form",))
        if fus["hidden"] != mcfg.hidden:
            raise ValueError(f"{where} fusion.hidden = {fus['hidden']}: must be the model's hidden {mcfg.hidden}")
    if not isinstance(config.get("guide_source"), (str, type(None))):
        raise ValueError(f"{where} guide_source {config['guide_source']!r}: must be a decoder name or null")
    return mcfg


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
