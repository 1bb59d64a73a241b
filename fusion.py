"""Guided action transformer: visual-thought tokens fused into X-VLA's flow-matching transformer (thesis §5, Eq. 28-35).

The native X-VLA action transformer runs on X^(0) = concat([C~; Z~; U~] + E_pos, S_d) (Eq. 14). The explicit
regime (§4.2) adds the decoder's token grid G (M_g x D_g, §5.3), projected to the transformer width by P_g
(Eq. 31), in one of four ways (Fig. 3):

    concat          X_g^(0) = [C~; G~; Z~; U~; S_d]                           Eq. 32   (every block sees G~)
    concat-gated    X_g^(0) = [C~; alpha G~; Z~; U~; S_d],
                    alpha   = sigmoid(h_gate(Pool([Z~; U~]), Pool(G~)))       Eq. 33-34
    selected        at each block l in I_sel: run the block on [C~^(l); G~; Z~^(l); U~^(l); S_d^(l)]
                    and keep only the native tokens afterwards                 Eq. 35   (other blocks: native)
    selected-gated  as `selected`, with a per-layer gate alpha^(l) computed from that layer's native visual
                    tokens Z~^(l), U~^(l) (Eq. 33), applied where it survives the block (below)

The §8.3.2 hidden-guidance control is a training regime (train.py), not a fusion: nothing is injected. With
`guidance=None` (or no fusion module) guided_forward is exactly the native model (tests/test_fusion.py checks
bitwise equality).

A finding about Eq. 34 in selected layers, and the gate used instead. The action transformer's blocks are pre-LN
(x + Attn(LN1 x), then + MLP(LN2 x)) and selected-layer guidance tokens live for one block only. Scaling them by
alpha is then undone by LN1 (LN(alpha g) = LN(g) up to LayerNorm's eps), the only path by which they reach the
native tokens, and the scaled residual alpha g is dropped with the tokens after the block. Measured with random
weights (the transformer of model.py, B = 2 tiny / 1 full): moving alpha from 1 to 0.5 moves the actions by 5e-5
(tiny) and 7e-6 (full preset) of guidance's whole effect, |a(alpha=1) - a(alpha=0.5)| / |a(alpha=1) - a(no G)|,
against 0.26 / 0.33 for concat-gated, whose scaled tokens stay in the residual stream of every block. So
`selected-gated` applies alpha to the attention the native tokens pay to the guidance keys instead (a departure from
the thesis text, which gives only Eq. 34): log alpha is added to those keys' logits (gate_form "attention", the
default), so alpha -> 0 is the native block, alpha = 1 is ungated `selected`, and alpha weighs the guidance keys
against the native ones in between (the same 1 -> 0.5 move: 0.40 tiny, 0.16 full). gate_form "scale" keeps Eq. 34
literally, for comparison.

Positions of the inserted tokens (our choice; the thesis does not say). The native table E_pos has 512 rows at
the full preset and is added to [C~; Z~; U~] inside `transformer.embed` exactly as in X-VLA, so the native tokens
keep the positions the pretrained transformer was trained on (C~ at 0..C-1, Z~ right after, then U~) even though
G~ now sits between C~ and Z~ in the sequence. The guidance tokens do not take rows of E_pos (1024 CeDiRNet
tokens would not even fit: 230 + 1024 > 512); they get their own learned table E_pos^g (M_g x D_h), initialised
to zero so at the start they carry, like the soft prompts, no positional signal beyond what the decoder's
per-query identity already encodes. E_pos^g is added once to G~ (before the gate).

Other choices (thesis silent): P_g is one Linear(D_g, D_h) (Eq. 31); Pool is the token mean; h_gate is
Linear(2 D_h, D_h) - GELU - Linear(D_h, 1) with the last layer zero-initialised, so alpha starts at 0.5 for every
input; `selected` indices are 0-based positions in `transformer.blocks` (thesis: "layers 6, 12, 18 of the
24-layer X-VLA action transformer", §8.3.2); the gated selected variant has one gate per selected layer; the last
block computes only the C action rows the head reads (model.py TransformerBlock n_out).

Run it:
    python fusion.py                  # tiny demo: output shapes, sequence lengths per block, every mode (~1 s)
    python fusion.py --preset full    # the full transformer (24 blocks, 1024 wide), 32x32 CeDiRNet grid (~2 min)
Training lives in train.py (--regime explicit --fusion ...). Bare "§x.y" and "Eq. n" are the thesis's; "facts X2"
is a section of docs/facts.md (upstream X-VLA facts, each with its source).

Dimension legend:
    B    batch               C    action chunk (30 full)          H    transformer width D_h (1024 full)
    M_g  guidance tokens (H_g*W_g; 32*32 full)                    D_g  decoder token width D_T
    N_z  VLM tokens in Z     N_u  auxiliary-view tokens in U      P    soft prompts (32 full)
    T    native sequence length = C + N_z + N_u + P
"""
import argparse
from dataclasses import dataclass, asdict

import torch
import torch.nn as nn
import torch.nn.functional as F

MODES = ("concat", "concat-gated", "selected", "selected-gated")
GATE_FORMS = ("attention", "scale")          # how selected-gated applies alpha (module docstring)


# ----------------------------------------------------------------------------------------------------------
# Config
# ----------------------------------------------------------------------------------------------------------

@dataclass
class FusionConfig:
    mode: str = "concat"        # one of MODES
    d_guide: int = 256          # D_g: width of the decoder tokens G (decoder.py "cedirnet" preset: D_T = 256)
    hidden: int = 1024          # D_h: action-transformer width (facts X2)
    n_guide: int = 1024         # M_g = H_g*W_g: 32x32 CeDiRNet grid (§7.2)
    layers: tuple = (6, 12, 18)  # I_sel, 0-based block indices (§8.3.2: "layers 6, 12, 18 of the 24")
    gate_form: str = "attention"  # selected-gated only: "attention" (log alpha on G~'s logits) or "scale" (Eq. 34)

    @staticmethod
    def preset(name, mode="concat", **kw):
        presets = {
            "full": dict(d_guide=256, hidden=1024, n_guide=1024, layers=(6, 12, 18)),
            # the tiny X-VLA has 4 blocks (tests/fixtures/xvla_tiny); selecting 1 and 3 leaves blocks 0 and 2 native,
            # so the tests can tell selected from unselected blocks.
            "tiny": dict(d_guide=32, hidden=32, n_guide=64, layers=(1, 3)),
        }
        if name not in presets:
            raise ValueError(f"unknown fusion preset {name!r}; choose one of {sorted(presets)}")
        d = dict(presets[name], mode=mode)
        d.update(kw)
        return FusionConfig(**d)

    def to_dict(self):
        d = asdict(self)
        d["layers"] = list(self.layers)
        return d

    @staticmethod
    def from_dict(d):
        d = dict(d)
        d["layers"] = tuple(d["layers"])
        d.setdefault("gate_form", "scale")      # saved before gate_form existed: that run used Eq. 34 literally
        return FusionConfig(**d)


# ----------------------------------------------------------------------------------------------------------
# P_g, the gate, and the fusion operators
# ----------------------------------------------------------------------------------------------------------

class Gate(nn.Module):
    """h_gate of Eq. 33: a scalar relevance weight per sample from pooled native visual tokens and pooled G~."""

    def __init__(self, hidden):
        super().__init__()
        self.fc1 = nn.Linear(2 * hidden, hidden)
        self.fc2 = nn.Linear(hidden, 1)
        nn.init.zeros_(self.fc2.weight)     # alpha = sigmoid(0) = 0.5 at init (our choice, see docstring)
        nn.init.zeros_(self.fc2.bias)

    def logit(self, vis, g):                                                  # vis (B, N_z+N_u, H), g (B, M_g, H)
        pooled = torch.cat([vis.mean(1), g.mean(1)], dim=-1)                  # (B, 2H)   Pool([Z~;U~]), Pool(G~)
        return self.fc2(F.gelu(self.fc1(pooled)))[:, :, None]                 # (B, 1, 1) h_gate(...)

    def forward(self, vis, g):
        return torch.sigmoid(self.logit(vis, g))                              # (B, 1, 1) alpha_t, Eq. 33


class GuidanceFusion(nn.Module):
    """The trainable fusion parameters: P_g (Eq. 31), the guidance position table, and the gate(s) (Eq. 33)."""

    def __init__(self, cfg: FusionConfig):
        super().__init__()
        if cfg.mode not in MODES:
            raise ValueError(f"unknown fusion mode {cfg.mode!r}; choose one of {', '.join(MODES)} (the hidden-guidance "
                             f"control is a training regime, not a fusion)")
        if cfg.gate_form not in GATE_FORMS:
            raise ValueError(f"unknown gate_form {cfg.gate_form!r}; choose one of {', '.join(GATE_FORMS)}")
        self.cfg = cfg
        self.P_g = nn.Linear(cfg.d_guide, cfg.hidden)                         # Eq. 31
        self.pos_g = nn.Parameter(torch.zeros(1, cfg.n_guide, cfg.hidden))    # E_pos^g (see module docstring)
        self.gate = Gate(cfg.hidden) if cfg.mode == "concat-gated" else None
        self.gates = (nn.ModuleList(Gate(cfg.hidden) for _ in cfg.layers)
                      if cfg.mode == "selected-gated" else None)

    def project(self, G):                                                     # G (B, M_g, D_g)
        assert G.dim() == 3 and G.shape[1:] == (self.cfg.n_guide, self.cfg.d_guide), \
            f"guidance must be (B, {self.cfg.n_guide}, {self.cfg.d_guide}), got {tuple(G.shape)}"
        return self.P_g(G) + self.pos_g                                       # (B, M_g, H)  G~ = P_g(G), Eq. 31


def insert_guidance(x, g, n_act):
    """[C~; G~; rest] (Eq. 32 / 35): put the guidance tokens right after the n_act control tokens."""
    return torch.cat([x[:, :n_act], g, x[:, n_act:]], dim=1)                  # (B, T + M_g, H)


def remove_guidance(x, n_act, m):
    """Drop the temporary guidance segment again (Eq. 35: only the native token streams continue)."""
    return torch.cat([x[:, :n_act], x[:, n_act + m:]], dim=1)                 # (B, T, H)


def guidance_key_bias(log_alpha, n_act, m, T):
    """(B, 1, 1, T + m) attention-logit bias for [C~; G~; rest]: log alpha on the m guidance keys, 0 elsewhere, so
    every query's attention weight on a guidance key is multiplied by alpha before the softmax renormalises."""
    B = log_alpha.shape[0]
    return torch.cat([log_alpha.new_zeros(B, 1, 1, n_act), log_alpha.view(B, 1, 1, 1).expand(B, 1, 1, m),
                      log_alpha.new_zeros(B, 1, 1, T - n_act)], dim=-1)


def guided_forward(transformer, fusion, domain_id, vlm_features, aux_visual_inputs, action_with_noise, proprio, t,
                   guidance=None):
    """The guided action transformer as a function of (native transformer, fusion params, native inputs, G).
    guidance None or fusion None: exactly the native X-VLA computation (Eq. 14-15)."""
    tr = transformer
    if guidance is None or fusion is None:                                    # native X-VLA, Eq. 14-15
        return tr(domain_id, vlm_features, aux_visual_inputs, action_with_noise, proprio, t)   # (B, C, 20)
    x, n_act = tr.embed(domain_id, vlm_features, aux_visual_inputs, action_with_noise, proprio, t)  # (B, T, H)
    cfg, mode = fusion.cfg, fusion.cfg.mode
    n_vis = vlm_features.shape[1] + aux_visual_inputs.shape[1]                # N_z + N_u native visual tokens
    assert x.shape[1] > n_act + n_vis, "embed must return [C~; Z~; U~] + E_pos followed by the soft prompts"
    g = fusion.project(guidance.to(x.dtype))                                  # (B, M_g, H)  Eq. 31
    m, last = g.shape[1], len(tr.blocks) - 1
    if mode == "concat-gated":
        g = fusion.gate(x[:, n_act:n_act + n_vis], g) * g                     # Eq. 33-34: alpha (B, 1, 1) scales G~
    if mode.startswith("concat"):
        x = insert_guidance(x, g, n_act)                                      # (B, T + M_g, H)  Eq. 32
    sel = {l: i for i, l in enumerate(cfg.layers)} if mode.startswith("selected") else {}
    if sel and (max(cfg.layers) > last or min(cfg.layers) < 0):
        raise ValueError(f"selected layers {list(cfg.layers)} out of range for {len(tr.blocks)} blocks "
                         f"(0-based indices); pass --layers with values in 0..{last}")
    for l, blk in enumerate(tr.blocks):
        n_out = n_act if l == last else None                                  # the head reads the C action rows only
        if l not in sel:
            x = blk(x, n_out=n_out)                                           # native block (or a concat one)
            continue
        g_l, bias = g, None
        if mode == "selected-gated":
            logit = fusion.gates[sel[l]].logit(x[:, n_act:n_act + n_vis], g)  # (B, 1, 1) from Z~^(l), U~^(l), Eq. 33
            if cfg.gate_form == "scale":
                g_l = torch.sigmoid(logit) * g                                # Eq. 34 literally: LN1 cancels it
            else:
                bias = guidance_key_bias(F.logsigmoid(logit), n_act, m, x.shape[1])   # log alpha on G~'s keys
        y = blk(insert_guidance(x, g_l, n_act), n_out=n_out, attn_bias=bias)  # (B, T + M_g, H)  Eq. 35
        x = y if l == last else remove_guidance(y, n_act, m)                  # (B, T, H)
    return tr.head(x, domain_id, n_act)                                       # (B, C, 20)  Eq. 15


class GuidedTransformer(nn.Module):
    """X-VLA's SoftPromptedTransformer with guidance. Same call as the native one plus `guidance=` (B, M_g, D_g);
    pass it to XVLA.forward / generate_actions as `transformer=functools.partial(guided, guidance=G)`.

    The native transformer is held as `self.transformer` (not copied: it is the XVLA's own module) and run piece by
    piece through its `embed` / `blocks` / `head` split (model.py). Inside a bigger module that already owns the
    XVLA (policy.py's Policy), call `guided_forward` instead so the transformer is not registered twice."""

    def __init__(self, transformer, fusion: GuidanceFusion = None):
        super().__init__()
        self.transformer = transformer
        self.fusion = fusion

    def forward(self, domain_id, vlm_features, aux_visual_inputs, action_with_noise, proprio, t, guidance=None):
        return guided_forward(self.transformer, self.fusion, domain_id, vlm_features, aux_visual_inputs,
                              action_with_noise, proprio, t, guidance=guidance)


def count_params(module):
    return sum(p.numel() for p in module.parameters())


# ----------------------------------------------------------------------------------------------------------
# Demo
# ----------------------------------------------------------------------------------------------------------

if __name__ == "__main__":
    from model import XVLAConfig, SoftPromptedTransformer

    ap = argparse.ArgumentParser(description="Guided-transformer demo: shapes and per-block sequence lengths.")
    ap.add_argument("--preset", default="tiny", choices=["tiny", "full"],
                    help="X-VLA / fusion preset (full: 24 blocks, 1024 wide, ~1.2 GB, minutes on 2 cores)")
    args = ap.parse_args()
    torch.manual_seed(0)
    mcfg = XVLAConfig.preset(args.preset)
    tr = SoftPromptedTransformer(mcfg).eval()                                 # random weights: shapes only
    fcfg0 = FusionConfig.preset(args.preset, hidden=mcfg.hidden)
    B, n_img = (1 if args.preset == "full" else 2), mcfg.tokens_per_view()
    Z = torch.randn(B, n_img + mcfg.max_text_len, mcfg.d_model)               # (B, N_z, D_vlm) primary view + text
    U = torch.randn(B, (mcfg.num_views - 1) * n_img, mcfg.d_model)            # (B, N_u, D_vlm) other view slots
    x_t = torch.randn(B, mcfg.chunk, mcfg.action_dim)                         # (B, C, 20)
    s = torch.randn(B, mcfg.proprio_dim)                                      # (B, 20)
    t = torch.rand(B)
    dom = torch.full((B,), mcfg.num_domains - 1, dtype=torch.long)
    G = torch.randn(B, fcfg0.n_guide, fcfg0.d_guide)                          # (B, M_g, D_g)
    lens = []
    hooks = [blk.register_forward_pre_hook(lambda m, a: lens.append(a[0].shape[1])) for blk in tr.blocks]
    with torch.no_grad():
        native = tr(dom, Z, U, x_t, s, t)
        T0 = lens[0]                                                          # native sequence length
        print(f"native          out {tuple(native.shape)}  tokens per block {sorted(set(lens))} "
              f"(C {mcfg.chunk} + N_z {Z.shape[1]} + N_u {U.shape[1]} + prompts {mcfg.len_soft_prompts}); "
              f"G {tuple(G.shape)}")
        for mode in MODES:
            torch.manual_seed(1)                                              # the same P_g in every mode
            fus = GuidanceFusion(FusionConfig.preset(args.preset, mode=mode, hidden=mcfg.hidden))
            lens.clear()
            out = GuidedTransformer(tr, fus)(dom, Z, U, x_t, s, t, guidance=G)
            longer = [i for i, n in enumerate(lens) if n > T0]
            print(f"{mode:15s} out {tuple(out.shape)}  fusion params {count_params(fus):,}  tokens per block "
                  f"{sorted(set(lens))}  blocks with G {longer}  "
                  f"max|out-native| {(out - native).abs().max():.3g}")
    for h in hooks:
        h.remove()
