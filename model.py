"""X-VLA-0.9B in plain PyTorch: same modules, same math, same state-dict names as `lerobot/xvla-base`.

Thesis §2 (Eq. 1-16) on upstream facts from LeRobot 0.6.1 / 0.4.4 and the official 2toINF/X-VLA code; "facts Xn.n"
("facts L4") is a section of docs/facts.md, naming its source. `full` is xvla-base; `tiny` shrinks it for a laptop CPU.

Run it:
    python model.py demo                          # tiny preset: forward + 10-step sample, shapes, parameter count
    python model.py keys --preset full            # hub-layout state dict, one `key [d0, d1, ...]` per line
    python model.py params --preset full          # parameter count (built on the meta device, no memory)
    python model.py check PATH/TO/CHECKPOINT_DIR  # strict-load a folder (ours, LeRobot's, or the real xvla-base
                                                  # downloaded beforehand: 879,482,456 parameters) and sample once

Dimensions: B batch, V camera views (3; slot 0 = primary), H x W pixels, h x w DaViT output grid, N_img = 1 + h*w
tokens per view (pooled token first), L text tokens (50), N = N_img + L VLM tokens, D_vlm BART width, C chunk (30),
A action dim (20, ee6d), P proprio dim (20), D_h action-transformer width, M soft prompts, T sequence length.

Departures from the thesis text (the code follows X-VLA, which the thesis builds on):
  * Flow time: X-VLA's t = 1 - lambda (t = 1 noise, t = 0 data); the network predicts the clean chunk (x0), not Eq. 3's
    velocity; inference is X-VLA's re-noising loop, not Eq. 4's Euler step. Both forms: `flow_form="x0"|"velocity"`.
  * Invalid camera slots are NOT run through DaViT (the thesis: the zero placeholder is "passed through the visual
    encoder"); as in LeRobot/X-VLA their tokens are exact zeros.
  * Image resize is torch's antialiased bicubic: close to, but not bit-equal with, PIL's BICUBIC.
  * The BPE pre-tokenizer uses Python `re` classes for GPT-2's \\p{L} / \\p{N} (the same on ASCII/Latin text).
"""
import argparse
import contextlib
import json
import math
import os
import pathlib
import re
import shutil
import sys
import time
from collections import Counter, OrderedDict
from dataclasses import asdict, dataclass, fields, replace

import torch
import torch.nn as nn
import torch.nn.functional as F


# ==== Config =========================================================================================================

PRESETS = {
    "full": {},   # exactly lerobot/xvla-base (facts X1.1-X1.2): the XVLAConfig defaults below
    # CPU-trainable in the toy world (2 cores, minutes); 630,744 parameters. 64 px through three stages of total stride
    # 16 leave a 4x4 grid (17 tokens/view), still a map for a decoder; num_domains 30 keeps full's domain ids valid.
    "tiny": dict(image_size=64, dim_embed=(16, 32, 64), depths=(1, 1, 1), num_heads=(1, 2, 4), num_groups=(1, 2, 4),
                 patch_size=(7, 3, 3), patch_stride=(4, 2, 2), patch_padding=(3, 1, 1),
                 patch_prenorm=(False, True, True), window_size=4, drop_path_rate=0.0, projection_dim=64,
                 image_pos_embed_max=8, max_temporal_embeddings=4, vocab_size=64, d_model=64, encoder_layers=2,
                 encoder_heads=4, encoder_ffn_dim=128, max_position_embeddings=128, text_dropout=0.0,
                 attention_dropout=0.0, activation_dropout=0.0, hidden=64, depth=4, heads=4, len_soft_prompts=8,
                 dim_time=16, max_len_seq=192, head_dropout=0.0),
}


@dataclass
class XVLAConfig:
    # ---- inputs / outputs ----------------------------------------------------------------------------
    image_size: int = 224          # official X-VLA resizes every view to 224x224 (facts X5)
    num_views: int = 3             # xvla-base expects 3 view slots (facts X1.1)
    chunk: int = 30                # actions per chunk (facts X1.1)
    action_dim: int = 20           # ee6d, two arms x [xyz, rot6d, gripper] (facts X4)
    proprio_dim: int = 20          # pinned by the parameter count (facts X0)
    max_text_len: int = 50         # tokenizer max_length (official processor, facts X1.1)
    num_denoising_steps: int = 10  # facts X3
    flow_form: str = "x0"          # "x0" = X-VLA (facts X3); "velocity" = thesis Eq. 3-4
    # ---- DaViT vision tower (facts X1.2; Florence-2-large), one entry per stage -----------------------
    dim_embed: tuple = (256, 512, 1024, 2048)
    depths: tuple = (1, 1, 9, 1)
    num_heads: tuple = (8, 16, 32, 64)
    num_groups: tuple = (8, 16, 32, 64)
    patch_size: tuple = (7, 3, 3, 3)
    patch_stride: tuple = (4, 2, 2, 2)
    patch_padding: tuple = (3, 1, 1, 1)
    patch_prenorm: tuple = (False, True, True, True)
    window_size: int = 12
    vision_mlp_ratio: float = 4.0  # hard-coded 4 in the vendored code (facts X1.2)
    qkv_bias: bool = True
    drop_path_rate: float = 0.1
    # ---- image projector (facts X1.4) ------------------------------------------------------------------
    projection_dim: int = 1024     # must equal d_model: image tokens are concatenated with text embeddings
    image_pos_embed_max: int = 50  # learned 2-D table: the final grid may be at most 50 x 50
    max_temporal_embeddings: int = 100
    # ---- BART-large encoder (facts X1.2, X1.5) ---------------------------------------------------------
    vocab_size: int = 51289
    d_model: int = 1024
    encoder_layers: int = 12
    encoder_heads: int = 16
    encoder_ffn_dim: int = 4096
    max_position_embeddings: int = 4096   # pinned by the parameter count (facts X0)
    text_dropout: float = 0.1
    attention_dropout: float = 0.1
    activation_dropout: float = 0.1
    pad_token_id: int = 1
    bos_token_id: int = 0
    eos_token_id: int = 2
    # ---- soft-prompted action transformer (facts X2) ---------------------------------------------------
    hidden: int = 1024
    depth: int = 24
    heads: int = 16
    mlp_ratio: float = 4.0
    num_domains: int = 30
    len_soft_prompts: int = 32
    dim_time: int = 32
    max_len_seq: int = 512
    head_dropout: float = 0.1      # attention and MLP dropout in the action transformer (training only)

    @staticmethod
    def preset(name):
        return XVLAConfig(**PRESETS[name])

    def grid(self):
        """DaViT output grid side for a square image: conv arithmetic floor((g + 2p - k)/s) + 1 per stage."""
        g = self.image_size
        for k, s, p in zip(self.patch_size, self.patch_stride, self.patch_padding):
            g = (g + 2 * p - k) // s + 1
        return g

    def tokens_per_view(self):
        return 1 + self.grid() ** 2            # pooled token + h*w grid (facts X1.4)

    def seq_len(self):                         # before soft prompts: [actions; VLM (view 1 + text); views 2..V], Eq. 14
        return self.chunk + self.max_text_len + self.num_views * self.tokens_per_view()

    def to_dict(self):
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    @staticmethod
    def from_dict(d):                          # ours: {"field": value, ...}, lists for the per-stage tuples
        return config_from_json({"model": d})

    @staticmethod
    def from_json(d):                          # a parsed config.json, any of its three layouts (config_from_json)
        return config_from_json(d)


# ==== Vision: DaViT (facts X1.3) -- E_v = E_vis(I_v), Eq. 7 ==========================================================

class DropPath(nn.Module):
    """Stochastic depth per sample (training only), rescaled by 1/keep like timm's."""

    def __init__(self, p=0.0):
        super().__init__()
        self.p = float(p)

    def forward(self, x):
        if self.p == 0.0 or not self.training:
            return x
        keep = 1.0 - self.p
        return x * x.new_empty((x.shape[0],) + (1,) * (x.dim() - 1)).bernoulli_(keep) / keep


def tokens_to_map(x, hw):
    """(N, H*W, C) tokens -> the same memory seen as an (N, C, H, W) map in channels-last layout: no copy, and the
    convolutions below keep that layout, so their output reads back as tokens without a copy either (measured:
    the depthwise convs 5-35% faster, bit-identical outputs)."""
    return x.reshape(x.shape[0], hw[0], hw[1], x.shape[2]).permute(0, 3, 1, 2)   # (N, C, H, W), channels-last strides


class ConvEmbed(nn.Module):
    """Patch embedding: Conv2d with a LayerNorm before it (pre-norm, stages >= 1) or after it (stage 0)."""

    def __init__(self, c_in, c_out, k, s, p, pre_norm):
        super().__init__()
        self.proj = nn.Conv2d(c_in, c_out, k, s, p)
        self.pre_norm = pre_norm
        self.norm = nn.LayerNorm(c_in if pre_norm else c_out)        # eps 1e-5 everywhere (facts X1.3)

    def forward(self, x, hw=None):
        if x.dim() == 3:                                             # tokens (N, H*W, C_in) from the last stage
            x = tokens_to_map(self.norm(x) if self.pre_norm else x, hw)
        x = self.proj(x)                                             # (N, C_out, h, w)
        hw = tuple(x.shape[-2:])
        x = x.flatten(2).transpose(1, 2)                             # (N, h*w, C_out), row-major
        return (x if self.pre_norm else self.norm(x)), hw


class DepthwiseConv(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.dw = nn.Conv2d(dim, dim, 3, 1, 1, groups=dim)

    def forward(self, x, hw):
        return self.dw(tokens_to_map(x, hw)).flatten(2).transpose(1, 2)   # (N, H*W, C)


class Residual(nn.Module):
    """x + drop_path(fn(norm(x))) -- the vendored `PreNorm` wrapper; conv residuals have no norm, no drop path."""

    def __init__(self, fn, norm=None, drop_path=0.0):
        super().__init__()
        self.norm = norm                                             # registered first: `.norm.*` precedes `.fn.*`
        self.fn = fn
        self.drop_path = DropPath(drop_path)

    def forward(self, x, hw):
        return x + self.drop_path(self.fn(x if self.norm is None else self.norm(x), hw))


class WindowAttention(nn.Module):
    """Multi-head attention inside 12x12 windows of a zero-padded map; padded tokens are NOT masked (facts X1.3)."""

    def __init__(self, dim, heads, window, qkv_bias=True):
        super().__init__()
        self.heads, self.window = heads, window
        self.qkv = nn.Linear(dim, 3 * dim, bias=qkv_bias)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x, hw):
        (N, _, C), (H, W), ws = x.shape, hw, self.window
        ph, pw = (-H) % ws, (-W) % ws
        x = F.pad(x.view(N, H, W, C), (0, 0, 0, pw, 0, ph))          # zero-pad right and bottom, after LN1
        nh, nw = (H + ph) // ws, (W + pw) // ws
        win = x.view(N, nh, ws, nw, ws, C).permute(0, 1, 3, 2, 4, 5).reshape(N * nh * nw, ws * ws, C)
        qkv = self.qkv(win).reshape(win.shape[0], ws * ws, 3, self.heads, C // self.heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])    # scale head_dim^-0.5 (32^-0.5 at full)
        out = self.proj(out.transpose(1, 2).reshape(win.shape))
        out = out.view(N, nh, nw, ws, ws, C).permute(0, 1, 3, 2, 4, 5).reshape(N, nh * ws, nw * ws, C)
        return out[:, :H, :W].reshape(N, H * W, C)                   # crop the padding away


class ChannelAttention(nn.Module):
    """Group-wise attention over channels: A = softmax((q T^-1/2)^T k) is (c x c), T = number of tokens."""

    def __init__(self, dim, groups, qkv_bias=True):
        super().__init__()
        self.groups = groups
        self.qkv = nn.Linear(dim, 3 * dim, bias=qkv_bias)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x, hw):
        N, T, C = x.shape
        q, k, v = self.qkv(x).reshape(N, T, 3, self.groups, C // self.groups).permute(2, 0, 3, 1, 4)   # (N, G, T, c)
        attn = ((q * T ** -0.5).transpose(-1, -2) @ k).softmax(dim=-1)   # (N, G, c, c): token-count scaling
        out = (attn @ v.transpose(-1, -2)).transpose(-1, -2)         # (N, G, T, c)
        return self.proj(out.transpose(1, 2).reshape(N, T, C))


class Mlp(nn.Module):
    def __init__(self, dim, hidden):
        super().__init__()
        self.net = nn.Sequential(OrderedDict(fc1=nn.Linear(dim, hidden), act=nn.GELU(), fc2=nn.Linear(hidden, dim)))

    def forward(self, x, hw=None):
        return self.net(x)                                           # exact (erf) GELU


class Chain(nn.Sequential):
    """Named sub-modules applied in order, each as m(x, hw); the names are the hub keys. A DaViT block is
    Chain(spatial_block, channel_block), each half Chain(conv1, window_attn | channel_attn, conv2, ffn)."""

    def __init__(self, **named):
        super().__init__(OrderedDict(named))

    def forward(self, x, hw):
        for m in self:
            x = m(x, hw)
        return x


class DaViT(nn.Module):
    """Four stages of ConvEmbed + (spatial, channel) block pairs; no final norm, no pooling (facts X1.3)."""

    def __init__(self, cfg):
        super().__init__()
        n = 2 * sum(cfg.depths)             # drop path spread linearly over all 2*sum(depths) halves, in order
        dpr = iter([cfg.drop_path_rate * i / max(n - 1, 1) for i in range(n)])

        def half(i, c, spatial, dp):           # conv residual, attention, conv residual, MLP, built in upstream's order
            conv1 = Residual(DepthwiseConv(c))
            attn = Residual(WindowAttention(c, cfg.num_heads[i], cfg.window_size, cfg.qkv_bias) if spatial else
                            ChannelAttention(c, cfg.num_groups[i], cfg.qkv_bias), nn.LayerNorm(c), dp)
            return Chain(conv1=conv1, **{"window_attn" if spatial else "channel_attn": attn},
                         conv2=Residual(DepthwiseConv(c)),
                         ffn=Residual(Mlp(c, int(c * cfg.vision_mlp_ratio)), nn.LayerNorm(c), dp))
        self.convs, self.blocks, c_in = nn.ModuleList(), nn.ModuleList(), 3
        for i, c in enumerate(cfg.dim_embed):
            self.convs.append(ConvEmbed(c_in, c, cfg.patch_size[i], cfg.patch_stride[i], cfg.patch_padding[i],
                                        cfg.patch_prenorm[i]))
            self.blocks.append(nn.ModuleList(Chain(spatial_block=half(i, c, True, next(dpr)),
                                                   channel_block=half(i, c, False, next(dpr)))
                                             for _ in range(cfg.depths[i])))
            c_in = c

    def forward(self, x):                                            # x: (N, 3, H, W) ImageNet-normalised
        x, hw = x.to(self.convs[0].proj.weight.dtype), None
        for conv, stage in zip(self.convs, self.blocks):
            x, hw = conv(x, hw)
            for block in stage:
                x = block(x, hw)
        return x, hw                                                 # (N, h*w, C_last), row-major over (h, w)


# ==== Projector: Florence-2 image tokens (facts X1.4) ================================================================

class LearnedPos2D(nn.Module):
    """Learned absolute 2-D position: [column table (C - C//2) ; row table (C//2)] added to every grid cell."""

    def __init__(self, dim, num_pos):
        super().__init__()
        self.row_embeddings = nn.Embedding(num_pos, dim // 2)
        self.column_embeddings = nn.Embedding(num_pos, dim - dim // 2)

    def forward(self, h, w):
        n = self.row_embeddings.num_embeddings
        if max(h, w) > n:
            raise ValueError(f"DaViT grid {h}x{w} exceeds the {n}-entry position table; use a smaller image_size")
        col, row = self.column_embeddings.weight[:w], self.row_embeddings.weight[:h]   # (w, C - C//2), (h, C//2)
        return torch.cat([col[None].expand(h, w, -1), row[:, None].expand(h, w, -1)], dim=-1)   # (h, w, C)


def cosine_temporal_table(n, dim):
    """pe[p, 2i] = sin(p 10000^(-2i/dim)), pe[p, 2i+1] = cos(...) (facts X1.4)."""
    pos = torch.arange(n, dtype=torch.float32)[:, None]
    args = pos * torch.exp(torch.arange(0, dim, 2, dtype=torch.float32) * (-math.log(10000.0) / dim))   # (n, dim/2)
    return torch.stack([torch.sin(args), torch.cos(args)], dim=-1).flatten(1)                         # (n, dim)


class CosineTemporal(nn.Module):
    def __init__(self, dim, n):
        super().__init__()
        self.register_buffer("pos_idx_to_embed", cosine_temporal_table(n, dim))     # persistent: in the hub file


# ==== Encoder: BART over [E_1; W] (facts X1.5) -- Eq. 8-11 ===========================================================

class BartAttention(nn.Module):
    def __init__(self, d, heads, dropout):
        super().__init__()
        self.heads, self.dropout = heads, dropout
        self.k_proj, self.v_proj, self.q_proj = nn.Linear(d, d), nn.Linear(d, d), nn.Linear(d, d)   # hub key order
        self.out_proj = nn.Linear(d, d)

    def forward(self, x):
        B, N, D = x.shape
        q, k, v = (p(x).view(B, N, self.heads, D // self.heads).transpose(1, 2)
                   for p in (self.q_proj, self.k_proj, self.v_proj))
        out = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0)
        return self.out_proj(out.transpose(1, 2).reshape(B, N, D))  # all-ones mask: pads are attended (facts X1.5)


class BartEncoderLayer(nn.Module):
    """Post-LN: X = LN(X + SelfAttn(X)); X = LN(X + fc2(GELU(fc1(X)))) -- Eq. 10."""

    def __init__(self, cfg):
        super().__init__()
        d = cfg.d_model
        self.self_attn = BartAttention(d, cfg.encoder_heads, cfg.attention_dropout)
        self.self_attn_layer_norm = nn.LayerNorm(d)
        self.fc1, self.fc2 = nn.Linear(d, cfg.encoder_ffn_dim), nn.Linear(cfg.encoder_ffn_dim, d)
        self.final_layer_norm = nn.LayerNorm(d)
        self.dropout, self.act_dropout = cfg.text_dropout, cfg.activation_dropout

    def forward(self, x):
        x = self.self_attn_layer_norm(x + F.dropout(self.self_attn(x), self.dropout, self.training))
        y = F.dropout(F.gelu(self.fc1(x)), self.act_dropout, self.training)
        return self.final_layer_norm(x + F.dropout(self.fc2(y), self.dropout, self.training))


class BartEncoder(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.max_len = cfg.max_position_embeddings
        self.embed_tokens = nn.Embedding(cfg.vocab_size, cfg.d_model, padding_idx=cfg.pad_token_id)
        self.embed_positions = nn.Embedding(self.max_len + 2, cfg.d_model)   # BART's learned positions start at row 2
        self.layers = nn.ModuleList([BartEncoderLayer(cfg) for _ in range(cfg.encoder_layers)])
        self.layernorm_embedding = nn.LayerNorm(cfg.d_model)
        self.dropout = cfg.text_dropout

    def forward(self, inputs_embeds):                                # R^(0) = [E_1; W]  (B, N, D_vlm), Eq. 9
        N = inputs_embeds.shape[1]
        if N > self.max_len:
            raise ValueError(f"VLM sequence of {N} tokens exceeds max_position_embeddings {self.max_len}; "
                             f"shorten the text or image")
        pos = self.embed_positions(torch.arange(N, device=inputs_embeds.device) + 2)
        x = self.layernorm_embedding(inputs_embeds + pos)           # embed_scale 1.0 (scale_embedding False)
        x = F.dropout(x, self.dropout, self.training)
        for layer in self.layers:                                    # R^(l+1) = Phi^(l)(R^(l)), Eq. 10
            x = layer(x)
        return x                                                     # Z = R^(L), no final LN, Eq. 11


class BartModel(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.encoder = BartEncoder(cfg)

    @property
    def shared(self):
        # The tied token table: one module, so the hub layout (which stores it once, under encoder.embed_tokens)
        # is this module's state dict without renaming, and parameters() counts it once.
        return self.encoder.embed_tokens


class BartLanguageModel(nn.Module):
    """`vlm.language_model`: the BART encoder side (decoder and lm_head deleted, as in X-VLA)."""

    def __init__(self, cfg):
        super().__init__()
        self.register_buffer("final_logits_bias", torch.zeros(1, cfg.vocab_size))   # generation-only: for the layout
        self.model = BartModel(cfg)


class FlorenceVLM(nn.Module):
    """`vlm`: DaViT tower + image projector + BART encoder. Parameter/child order = hub key order."""

    def __init__(self, cfg):
        super().__init__()
        c_last = cfg.dim_embed[-1]
        self.image_projection = nn.Parameter(torch.empty(c_last, cfg.projection_dim))   # used as x @ P
        self.vision_tower = DaViT(cfg)
        self.image_proj_norm = nn.LayerNorm(cfg.projection_dim)
        self.image_pos_embed = LearnedPos2D(c_last, cfg.image_pos_embed_max)
        self.visual_temporal_embed = CosineTemporal(c_last, cfg.max_temporal_embeddings)
        self.language_model = BartLanguageModel(cfg)

    def image_pre_projection(self, tokens, hw):                      # tokens (N, h*w, C_last)
        (N, _, C), (h, w) = tokens.shape, hw
        x = tokens.view(N, h, w, C) + self.image_pos_embed(h, w)      # 2-D learned position
        x = (x + self.visual_temporal_embed.pos_idx_to_embed[0]).view(N, h * w, C)   # cosine temporal row 0 (1 frame)
        return torch.cat([x.mean(dim=1, keepdim=True), x], dim=1)    # (N, 1 + h*w, C): spatial pool first

    def encode_images(self, images):                                 # (N, 3, H, W) -> E (N, N_img, D_vlm), Eq. 7
        tokens, hw = self.vision_tower(images)
        return self.image_proj_norm(self.image_pre_projection(tokens, hw) @ self.image_projection)

    def embed_text(self, input_ids):                                 # W = E_txt(q) (B, L, D_vlm), Eq. 8
        return self.language_model.model.shared(input_ids)


# ==== Action transformer: soft-prompted, domain-aware (facts X2) -- Eq. 13-16 ========================================

def timestep_embedding(t, dim, max_period=100.0):
    """[cos(t f_k), sin(t f_k)], f_k = exp(-ln(max_period) k / (dim/2)); max_period 100, t not scaled (facts X2)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32, device=t.device) / half)
    args = t.float()[:, None] * freqs[None]
    return F.pad(torch.cat([torch.cos(args), torch.sin(args)], dim=-1), (0, dim % 2))   # (B, dim) = tau; odd: 0 last


class DomainAwareLinear(nn.Module):
    """y = x @ W_d + b_d with W_d = fc[d].view(in, out) -- in-major, no transpose (facts X2)."""

    def __init__(self, d_in, d_out, num_domains):
        super().__init__()
        self.d_in, self.d_out = d_in, d_out
        self.fc = nn.Embedding(num_domains, d_in * d_out)
        self.bias = nn.Embedding(num_domains, d_out)
        nn.init.xavier_uniform_(self.fc.weight)
        nn.init.zeros_(self.bias.weight)

    def forward(self, x, domain_id):                                 # x (B, T, in), domain_id (B,)
        W = self.fc(domain_id).view(x.shape[0], self.d_in, self.d_out)
        return x @ W + self.bias(domain_id)[:, None, :]              # (B, T, out)


class Attention(nn.Module):
    def __init__(self, dim, heads, dropout):
        super().__init__()
        self.heads, self.dropout = heads, dropout
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x, n_q=None, bias=None):
        """n_q: queries for the first n_q tokens only (keys/values from all T). bias: None (X-VLA: no mask) or a float
        (B, 1, 1, T) added to the attention logits -- fusion.py's attention gate."""
        B, T, D = x.shape
        q, k, v = self.qkv(x).reshape(B, T, 3, self.heads, D // self.heads).permute(2, 0, 3, 1, 4)
        q = q if n_q is None else q[:, :, :n_q]                      # (B, heads, T or n_q, D/heads)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=bias, dropout_p=self.dropout if self.training else 0.0)
        return self.proj(out.transpose(1, 2).reshape(B, q.shape[2], D))


def gelu_tanh(x):
    """F.gelu(x, approximate="tanh"), X-VLA's MLP activation. Without autograd it is computed as x * sigmoid(2z),
    z = sqrt(2/pi) (x + 0.044715 x^3), since 0.5 (1 + tanh z) = sigmoid(2z): equal to 5e-7 and 1.7-2.2x faster than
    torch 2.13's CPU kernel; with autograd the fused kernel stays, its backward being the faster one."""
    if x.requires_grad:
        return F.gelu(x, approximate="tanh")
    return x * torch.sigmoid(x * (1.5957691216057308 + 0.0713548162726009 * x * x))   # 2 sqrt(2/pi) (1, 0.044715)


class FeedForward(nn.Module):
    def __init__(self, dim, hidden, dropout):
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(dim, hidden), nn.Linear(hidden, dim)
        self.dropout = dropout

    def forward(self, x):
        x = F.dropout(gelu_tanh(self.fc1(x)), self.dropout, self.training)
        return F.dropout(self.fc2(x), self.dropout, self.training)


class TransformerBlock(nn.Module):
    """Pre-LN bidirectional self-attention block: x += Attn(LN1 x); x += MLP(LN2 x)."""

    def __init__(self, dim, heads, mlp_ratio, dropout):
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.attn = Attention(dim, heads, dropout)
        self.mlp = FeedForward(dim, int(dim * mlp_ratio), dropout)

    def forward(self, x, n_out=None, attn_bias=None):
        """n_out: compute only the first n_out output tokens -- for the last block, whose other outputs no one reads
        (the head sees the action tokens only): same values, 40-60% less work in that block."""
        x = (x if n_out is None else x[:, :n_out]) + self.attn(self.norm1(x), n_q=n_out, bias=attn_bias)
        return x + self.mlp(self.norm2(x))


class SoftPromptedTransformer(nn.Module):
    """v_theta(A^lambda | Z, U, s, lambda, S_d) of Eq. 16 -- in X-VLA's form it predicts the clean chunk."""

    def __init__(self, cfg):
        super().__init__()
        Dh = cfg.hidden
        self.cfg = cfg
        self.pos_emb = nn.Parameter(torch.zeros(1, cfg.max_len_seq, Dh))          # E_pos
        self.blocks = nn.ModuleList([TransformerBlock(Dh, cfg.heads, cfg.mlp_ratio, cfg.head_dropout)
                                     for _ in range(cfg.depth)])
        self.vlm_proj = nn.Linear(cfg.d_model, Dh)                   # shared (use_hetero_proj False)
        self.aux_visual_proj = nn.Linear(cfg.d_model, Dh)
        self.norm = nn.LayerNorm(Dh)
        self.action_encoder = DomainAwareLinear(cfg.action_dim + cfg.proprio_dim + cfg.dim_time, Dh,
                                                cfg.num_domains)    # P_d^ctrl
        self.action_decoder = DomainAwareLinear(Dh, cfg.action_dim, cfg.num_domains)   # P_d^out
        self.soft_prompt_hub = nn.Embedding(cfg.num_domains, cfg.len_soft_prompts * Dh)   # S_d
        # X-VLA `basic_init`: xavier_uniform Linear weights, zero biases; pos_emb and soft prompts N(0, 0.02)
        for m in self.modules():
            if isinstance(m, nn.Linear):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
        nn.init.normal_(self.pos_emb, std=0.02)
        nn.init.normal_(self.soft_prompt_hub.weight, std=0.02)

    def embed(self, domain_id, vlm_features, aux_visual_inputs, action_with_noise, proprio, t):
        B, C, _ = action_with_noise.shape
        tau = timestep_embedding(t.reshape(-1).expand(B), self.cfg.dim_time).to(action_with_noise.dtype)  # (B, dt)
        ctrl = torch.cat([action_with_noise, proprio[:, None].expand(B, C, -1),
                          tau[:, None].expand(B, C, -1)], dim=-1)   # [A^lambda; repeat(s); repeat(tau)] (B, C, A+P+dt)
        C_tilde = self.action_encoder(ctrl, domain_id)               # Eq. 13  (B, C, D_h)
        Z_tilde = self.vlm_proj(vlm_features)                        # (B, N, D_h)
        U_tilde = self.aux_visual_proj(aux_visual_inputs)            # (B, N_aux, D_h)
        x = torch.cat([C_tilde, Z_tilde, U_tilde], dim=1)
        T = x.shape[1]
        if T > self.pos_emb.shape[1]:
            raise ValueError(f"action-transformer sequence of {T} tokens exceeds max_len_seq {self.pos_emb.shape[1]}; "
                             f"use fewer views/tokens or a larger max_len_seq")
        S_d = self.soft_prompt_hub(domain_id).view(B, self.cfg.len_soft_prompts, -1)       # (B, M, D_h)
        return torch.cat([x + self.pos_emb[:, :T], S_d], dim=1), C  # Eq. 14: X^(0), soft prompts last, no E_pos

    def head(self, x, domain_id, n_act):
        return self.action_decoder(self.norm(x[:, :n_act]), domain_id)          # Eq. 15 (B, C, A)

    def forward(self, domain_id, vlm_features, aux_visual_inputs, action_with_noise, proprio, t):
        x, n_act = self.embed(domain_id, vlm_features, aux_visual_inputs, action_with_noise, proprio, t)
        for block in self.blocks[:-1]:
            x = block(x)
        return self.head(self.blocks[-1](x, n_out=n_act), domain_id, n_act)


# ==== Flow matching (facts X3; thesis Eq. 2-4) =======================================================================
# X-VLA's time t is the thesis's 1 - lambda: x_t = t*eps + (1-t)*a  ==  A^lambda = (1-lambda)A^0 + lambda*A (Eq. 2)
# with A^0 = eps. Two parametrisations of the same network output:
#   x0 (X-VLA):        the net predicts a_hat, trained with the ee6d loss on a_hat - a.
#   velocity (Eq. 3):  the net predicts v_hat ~ dA/dlambda = a - eps.
# They are interchangeable: a_hat = x_t + t*v_hat  and  v_hat = (a_hat - x_t)/t, since x_t - a = -t*(a - eps);
# hence a_hat - a = t*(v_hat - v), i.e. the x0 MSE is the velocity MSE weighted by t^2 (less weight near data).
# X-VLA's sampler re-noises the latest a_hat with the SAME eps at t = 1, 0.9, ..., 0.1 and returns the last a_hat;
# with a velocity net, Eq. 4 integrates A += v_hat * dlambda from lambda = 0 (eps) to 1 in K Euler steps.
# Gripper channels are classifier logits in both forms (they are zeroed in the input, facts X4).

def stratified_t(batch, u=None, device=None):
    """t = (u + i/B) mod (1 - 1e-5), one u ~ U[0,1) per batch: evenly spaced, low-discrepancy (facts X3)."""
    u = torch.rand(1, device=device) if u is None else u
    return (u + torch.arange(batch, device=u.device) / batch) % (1 - 1e-5)


def flow_matching_loss(denoise, action, t=None, eps=None, form="x0"):
    """Loss of any denoiser `denoise(x_t, t) -> (B, C, A)`; draws u then eps (LeRobot's order) when not given."""
    B, u = action.shape[0], None
    if t is None:
        u = torch.rand(1, device=action.device)
        t = stratified_t(B, u=u)
    eps = torch.randn_like(action) if eps is None else eps
    tt = t.to(action.dtype).view(B, 1, 1)
    x_t = eps * tt + action * (1 - tt)                               # Eq. 2, lambda = 1 - t
    pred = denoise(x_t, t)
    target, grip = (action, None) if form == "x0" else (action - eps, action)   # "velocity": Eq. 3 target A - A^0
    return dict(action_loss(pred, target, gripper_target=grip), pred=pred, x_t=x_t, t=t, eps=eps, u=u)


def sample_x0(denoise, eps, steps=10):
    """X-VLA inference: a_hat = 0; for t = 1, (S-1)/S, ..., 1/S: a_hat = net(t*eps + (1-t)*a_hat, t). Raw output."""
    a_hat = torch.zeros_like(eps)
    for i in range(steps, 0, -1):
        t = torch.full((eps.shape[0],), i / steps, dtype=eps.dtype, device=eps.device)
        a_hat = denoise(eps * t.view(-1, 1, 1) + a_hat * (1 - t.view(-1, 1, 1)), t)   # the same eps at every step
    return a_hat


def sample_euler(denoise, eps, steps=10, gripper_dims=None):
    """Thesis Eq. 4: A^{lambda + 1/K} = A^lambda + v_hat / K from A^0 = eps; gripper dims = last step's logits."""
    A = eps.clone()
    for k in range(steps):
        t = torch.full((eps.shape[0],), 1.0 - k / steps, dtype=eps.dtype, device=eps.device)   # t = 1 - lambda
        v = denoise(A, t)
        A = A + v / steps
    if gripper_dims is not None:
        A[..., list(gripper_dims)] = v[..., list(gripper_dims)]
    return A


# ==== Action space: ee6d (facts X4; thesis Eq. 5) ====================================================================
# layout [L_xyz 0:3, L_rot6d 3:9, L_grip 9, R_xyz 10:13, R_rot6d 13:19, R_grip 19]; single arm -> zeros in 10:20.
EE6D_XYZ = ((0, 3), (10, 13))
EE6D_ROT = ((3, 9), (13, 19))
EE6D_GRIPPER = (9, 19)
XYZ_SCALE, ROT_SCALE, GRIPPER_SCALE = 500.0, 10.0, 1.0               # X-VLA loss scales (facts X4)


def ee6d_preprocess(proprio, x_t):
    """Zero the gripper channels of proprio and the noisy chunk: the gripper is a classifier, never an input."""
    return tuple(x.index_fill(-1, torch.tensor(EE6D_GRIPPER, device=x.device), 0.0) for x in (proprio, x_t))


def ee6d_postprocess(pred):
    out = pred.clone()
    out[..., list(EE6D_GRIPPER)] = torch.sigmoid(pred[..., list(EE6D_GRIPPER)])   # logits -> P(closed)
    return out


def action_loss(pred, action, gripper_target=None):
    """Eq. 5: L_act = 500 MSE(xyz) + 10 MSE(rot6d) + BCE(gripper); each MSE a mean, summed over the two arms."""
    g = action if gripper_target is None else gripper_target
    pos = XYZ_SCALE * sum(F.mse_loss(pred[..., a:b], action[..., a:b]) for a, b in EE6D_XYZ)
    rot = ROT_SCALE * sum(F.mse_loss(pred[..., a:b], action[..., a:b]) for a, b in EE6D_ROT)
    grip = GRIPPER_SCALE * sum(F.binary_cross_entropy_with_logits(pred[..., i], g[..., i])
                               for i in EE6D_GRIPPER) / len(EE6D_GRIPPER)
    return {"position_loss": pos, "rotate6D_loss": rot, "gripper_loss": grip, "total": pos + rot + grip}


# ==== The policy: XVLA (thesis Eq. 1, Fig. 1) ========================================================================

class XVLA(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.cfg = check_config(cfg)
        self.vlm = FlorenceVLM(cfg)
        self.transformer = SoftPromptedTransformer(cfg)
        # Fresh-start init for the Florence/BART side (pretrained runs overwrite it): truncated normal 0.02 for
        # Linear weights and tables, zero biases, LayerNorm 1/0 -- the usual BART/DaViT recipe.
        for m in self.vlm.modules():
            if isinstance(m, nn.Linear):
                nn.init.trunc_normal_(m.weight, std=0.02)
                if m.bias is not None:
                    nn.init.zeros_(m.bias)
            elif isinstance(m, nn.Embedding):
                nn.init.normal_(m.weight, std=0.02)
                if m.padding_idx is not None:
                    nn.init.zeros_(m.weight[m.padding_idx])
        nn.init.trunc_normal_(self.vlm.image_projection, std=0.02)

    # ---- VLM: Z = Phi_VLM(I_1, q), U = [E_2; ...; E_V] ---------------------------------------------------
    def check_inputs(self, input_ids, domain_id):
        """Clear errors for ids the embedding tables would reject with an opaque IndexError."""
        if input_ids.numel() and int(input_ids.max()) >= self.cfg.vocab_size:
            raise ValueError(f"token id {int(input_ids.max())} >= vocab_size {self.cfg.vocab_size}: the tokenizer does "
                             f"not match the model (WordTokenizer for tiny presets, BartTokenizer for full)")
        if domain_id.numel() and not (0 <= int(domain_id.min()) and int(domain_id.max()) < self.cfg.num_domains):
            raise ValueError(f"domain_id {domain_id.tolist()} outside [0, {self.cfg.num_domains}): the model has "
                             f"{self.cfg.num_domains} soft-prompt rows")

    def forward_vlm(self, input_ids, images, image_mask):
        assert images.dim() == 5 and images.shape[2] == 3, f"images must be (B, V, 3, H, W), got {tuple(images.shape)}"
        B, V = images.shape[:2]
        assert image_mask.shape == (B, V), f"image_mask must be (B, V) = {(B, V)}, got {tuple(image_mask.shape)}"
        assert input_ids.shape[0] == B, f"input_ids batch {input_ids.shape[0]} != images batch {B}"
        valid = image_mask.flatten().bool()
        E_valid = self.vlm.encode_images(images.flatten(0, 1)[valid])                   # (n_valid, N_img, D)
        E = E_valid.new_zeros(B * V, *E_valid.shape[1:]).index_put((valid,), E_valid).view(B, V, *E_valid.shape[1:])
        W = self.vlm.embed_text(input_ids)                                              # (B, L, D), Eq. 8
        R0 = torch.cat([E[:, 0], W], dim=1)                                             # Eq. 9 (B, N, D)
        Z = self.vlm.language_model.model.encoder(R0)                                   # Eq. 10-11
        U = E[:, 1:].flatten(1, 2)                                                      # Eq. 12 (B, (V-1)N_img, D)
        return {"vlm_features": Z, "aux_visual_inputs": U, "image_tokens": E}

    def denoiser(self, vlm, domain_id, proprio, transformer=None):
        """denoise(x_t, t) -> (B, C, 20) for the flow-matching functions: the ee6d-preprocessed inputs through the
        action transformer (or a guided one with its signature, fusion.py) on forward_vlm's outputs `vlm`."""
        tf = transformer if transformer is not None else self.transformer

        def denoise(x_t, t):
            p, x = ee6d_preprocess(proprio, x_t)
            return tf(domain_id, vlm["vlm_features"], vlm["aux_visual_inputs"], x, p, t)
        return denoise

    # ---- training: loss dict (position_loss, rotate6D_loss, gripper_loss, total) + the VLM tokens --------
    def forward(self, input_ids, images, image_mask, domain_id, proprio, action, t=None, eps=None,
                transformer=None):
        self.check_inputs(input_ids, domain_id)
        vlm = self.forward_vlm(input_ids, images, image_mask)
        denoise = self.denoiser(vlm, domain_id, proprio, transformer)
        return dict(flow_matching_loss(denoise, action, t=t, eps=eps, form=self.cfg.flow_form), **vlm)

    # ---- inference: (B, C, 20), sigmoid on the gripper dims -------------------------------------------
    @torch.no_grad()
    def generate_actions(self, input_ids, images, image_mask, domain_id, proprio, steps=None, eps=None,
                         transformer=None):
        self.check_inputs(input_ids, domain_id)
        vlm = self.forward_vlm(input_ids, images, image_mask)                          # the VLM runs once
        return self.sample_actions(vlm, domain_id, proprio, steps=steps, eps=eps, transformer=transformer)

    @torch.no_grad()
    def sample_actions(self, vlm, domain_id, proprio, steps=None, eps=None, transformer=None):
        """The one sampler: X-VLA's loop (x0 form) or Euler (velocity form) over denoiser(...) -> (B, C, 20)."""
        steps, Z = steps or self.cfg.num_denoising_steps, vlm["vlm_features"]
        eps = self.sample_noise(Z.shape[0], Z.dtype, Z.device) if eps is None else eps
        denoise = self.denoiser(vlm, domain_id, proprio, transformer)
        return ee6d_postprocess(sample_x0(denoise, eps, steps) if self.cfg.flow_form == "x0" else
                                sample_euler(denoise, eps, steps, gripper_dims=EE6D_GRIPPER))

    def sample_noise(self, batch, dtype=torch.float32, device="cpu"):
        """eps ~ N(0, I) of shape (B, C, A): the draw generate_actions makes (LeRobot: randn(B, chunk, 20))."""
        return torch.randn(batch, self.cfg.chunk, self.cfg.action_dim, dtype=dtype, device=device)

    def num_parameters(self):
        return sum(p.numel() for p in self.parameters())

    # ---- hub layout ----------------------------------------------------------------------------------
    def hub_state_dict(self):
        """Keys exactly as lerobot/xvla-base's model.safetensors: prefix `model.`, token table once."""
        return OrderedDict(("model." + k, v) for k, v in self.state_dict().items())

    def load_hub_state_dict(self, sd, strict=True, source="state dict"):
        """Load the `model.*` keys (other prefixes, e.g. `decoder.`, are their owners'), cast to the model's dtype;
        also LeRobot 0.6's native names (facts X6.2) and the token table as `...encoder.embed_tokens` (hub file) or
        `...model.shared` (HF saves). The two deterministic buffers may be absent (facts X8): they are computed."""
        own, cfg = self.state_dict(), self.cfg
        if any(k.startswith("model.vlm.multi_modal_projector.") for k in sd):   # LeRobot >= 0.6 native names
            sd = native_to_hub(sd)
        sub = {k[len("model."):]: v for k, v in sd.items() if k.startswith("model.")}
        if not sub:
            raise CheckpointError(f"{source}: no key starts with 'model.' ({len(sd)} keys, e.g. {list(sd)[:3]}); "
                                  f"expected the lerobot/xvla-base hub layout")
        alias, emb = "vlm.language_model.model.shared.weight", "vlm.language_model.model.encoder.embed_tokens.weight"
        if alias in sub:
            sub.setdefault(emb, sub.pop(alias))
        sub.setdefault("vlm.language_model.final_logits_bias", torch.zeros(1, cfg.vocab_size))
        sub.setdefault("vlm.visual_temporal_embed.pos_idx_to_embed",
                       cosine_temporal_table(cfg.max_temporal_embeddings, cfg.dim_embed[-1]))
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
                    own[k].copy_(v.to(own[k].dtype))
        return {"missing": missing, "unexpected": unexpected, "wrong_shape": wrong}

    @staticmethod
    def from_pretrained(path, strict=True):
        """A checkpoint folder (ours, or a LeRobot/hub `pretrained_model` folder) -> (model, config dict)."""
        tensors, config, _ = load_checkpoint(path, with_train_state=False)
        try:
            cfg = XVLAConfig.from_json(config)
        except ValueError as e:
            raise ValueError(f"{os.path.join(path, 'config.json')}: {e}") from None
        with torch.device("meta" if strict else "cpu"):     # meta: no init (30 s faster at full); the load fills it
            model = XVLA(cfg)
        model = model.to_empty(device="cpu") if strict else model
        model.load_hub_state_dict(tensors, strict=strict, source=os.path.join(path, "model.safetensors"))
        return model.eval(), config


# ==== Inputs: images and text ========================================================================================
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


def preprocess_images(images, size):
    """uint8 (..., H, W, 3) (or float in [0, 1]) -> float32 (..., 3, size, size): bicubic resize, ImageNet norm."""
    x = torch.as_tensor(images)
    if x.shape[-1] != 3:
        raise ValueError(f"images must be channels-last (..., H, W, 3), got shape {tuple(x.shape)}")
    lead = x.shape[:-3]
    x = x.reshape(-1, *x.shape[-3:]).permute(0, 3, 1, 2)             # (n, 3, H, W)
    x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
    if x.numel() and (x.min() < 0 or x.max() > 1):
        raise ValueError(f"float images must lie in [0, 1] (got {x.min().item():.3g}..{x.max().item():.3g}); "
                         f"pass uint8 frames or divide by 255")
    if tuple(x.shape[-2:]) != (size, size):                          # squash to size x size, no padding (official)
        x = F.interpolate(x, size=(size, size), mode="bicubic", align_corners=False, antialias=True).clamp(0, 1)
    mean, std = (torch.tensor(v, device=x.device).view(1, 3, 1, 1) for v in (IMAGENET_MEAN, IMAGENET_STD))
    return ((x - mean) / std).reshape(*lead, 3, size, size)


def _pad_batch(seqs, max_len, pad_id):
    out = torch.full((len(seqs), max_len), pad_id, dtype=torch.long)
    for i, s in enumerate(seqs):
        out[i, :len(s)] = torch.tensor(s, dtype=torch.long)
    return out                                                       # (B, max_len), right padding


def _bytes_to_unicode():
    """GPT-2 byte-level alphabet: printable bytes map to themselves, the rest to 256 + n, in byte order."""
    keep = set(range(ord("!"), ord("~") + 1)) | set(range(0xA1, 0xAD)) | set(range(0xAE, 0x100))
    others = iter(range(256, 512))
    return {b: chr(b) if b in keep else chr(next(others)) for b in range(256)}


# GPT-2/BART pre-tokenizer; [^\W\d_] = letters, \d = digits (Python stand-ins for \p{L}, \p{N})
_PRETOKENIZE = re.compile(r"""'s|'t|'re|'ve|'m|'ll|'d| ?[^\W\d_]+| ?\d+| ?(?:[^\s\w]|_)+|\s+(?!\S)|\s+""")


class BartTokenizer:
    """Byte-level BPE of BART/Florence-2 (facebook/bart-large ids): <s> text </s>, right-padded with <pad> (1)."""

    def __init__(self, vocab, merges):
        self.vocab = dict(vocab)
        self.ranks = {tuple(m): i for i, m in enumerate(merges)}
        self.byte_map = _bytes_to_unicode()
        self.bos, self.pad = self.vocab.get("<s>", 0), self.vocab.get("<pad>", 1)
        self.eos, self.unk = self.vocab.get("</s>", 2), self.vocab.get("<unk>", 3)
        self.cache = {}

    @staticmethod
    def from_folder(path):
        vj, mt, tj = (os.path.join(path, f) for f in ("vocab.json", "merges.txt", "tokenizer.json"))
        if os.path.exists(vj) and os.path.exists(mt):
            merges = pathlib.Path(mt).read_text(encoding="utf-8").split("\n")
            return BartTokenizer(json.loads(pathlib.Path(vj).read_text(encoding="utf-8")),
                                 [ln.split() for ln in merges if ln.strip() and not ln.startswith("#version")])
        if not os.path.exists(tj):
            raise FileNotFoundError(f"{path}: no vocab.json + merges.txt and no tokenizer.json; point to the "
                                    f"checkpoint's tokenizer folder (e.g. a local copy of facebook/bart-large)")
        tok = json.loads(pathlib.Path(tj).read_text(encoding="utf-8"))
        model = tok.get("model", {})
        if model.get("type") != "BPE":
            raise ValueError(f"{tj}: model type {model.get('type')!r} is not BPE; expected a BART tokenizer")
        vocab = dict(model["vocab"])
        for added in tok.get("added_tokens", []):
            vocab.setdefault(added["content"], added["id"])
        return BartTokenizer(vocab, [m.split(" ") if isinstance(m, str) else m for m in model["merges"]])

    def _bpe(self, word):
        if word not in self.cache:
            parts = list(word)
            while len(parts) > 1:                # merge every occurrence of the best-ranked pair, until none ranks
                rank, i = min((self.ranks.get(pair, math.inf), i) for i, pair in enumerate(zip(parts, parts[1:])))
                if rank == math.inf:
                    break
                a, b = parts[i], parts[i + 1]
                merged, i = [], 0
                while i < len(parts):
                    pair = i + 1 < len(parts) and parts[i] == a and parts[i + 1] == b
                    merged.append(a + b if pair else parts[i])
                    i += 2 if pair else 1
                parts = merged
            self.cache[word] = parts
        return self.cache[word]

    def tokenize(self, text):
        return [t for piece in _PRETOKENIZE.findall(text)
                for t in self._bpe("".join(self.byte_map[b] for b in piece.encode("utf-8")))]

    def encode(self, text, max_len=50):
        ids = [self.vocab.get(tok, self.unk) for tok in self.tokenize(text)]
        return [self.bos] + ids[:max_len - 2] + [self.eos]          # truncation keeps <s> ... </s>

    def encode_batch(self, texts, max_len=50):
        return _pad_batch([self.encode(t, max_len) for t in texts], max_len, self.pad)


# Built-in vocabulary of the tiny presets: the four instructions of thesis Table 1 plus the colour words of §7.1
# (orange/blue/black are trained colours, red/yellow the unseen ones). Ids 0-3 are BART's specials; the list order
# is part of every tiny checkpoint, so only append.
TINY_WORDS = ("pick up orange cube and place inside white box the cloth by a visible corner drop into "
              "of fold it over to opposite side blue black red yellow green left right").split()


class WordTokenizer:
    """Lower-cased words -> ids (unknown words -> <unk> 3), <s> ... </s>, right-padded with <pad> 1."""

    def __init__(self, words=TINY_WORDS):
        self.vocab = {w: i for i, w in enumerate(dict.fromkeys(["<s>", "<pad>", "</s>", "<unk>", *words]))}
        self.bos, self.pad, self.eos, self.unk = 0, 1, 2, 3

    def __len__(self):
        return len(self.vocab)

    def tokenize(self, text):
        return re.findall(r"[a-z0-9]+", text.lower())

    encode, encode_batch = BartTokenizer.encode, BartTokenizer.encode_batch   # the same <s> ... </s> framing, padding


# ==== Checkpoints and hub compatibility: config readers, key renaming, safetensors, atomic checkpoint sets ===========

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


def config_from_json(d):
    """XVLAConfig.from_json: ours ({"model": {...}}), LeRobot's ("type": "xvla") or a reference fixture's layout."""
    d = d if isinstance(d, dict) else {}
    if "model" in d:
        m, names = d["model"], {f.name for f in fields(XVLAConfig)}
        if not isinstance(m, dict):
            raise ValueError(f"config 'model' must be a JSON object of XVLAConfig fields, not {type(m).__name__}")
        if set(m) - names:
            raise ValueError(f"unknown XVLAConfig field(s) {sorted(set(m) - names)}; known fields: {sorted(names)}")
        return check_config(XVLAConfig(**{k: (tuple(v) if isinstance(v, list) else v) for k, v in m.items()}))
    if d.get("type") == "xvla":
        return config_from_lerobot(d)
    if "vision" in d and "head" in d:
        return config_from_fixture(d)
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


def config_from_fixture(d):
    """A reference fixture's config.json (tests/fixtures/xvla_tiny/README.md) -> XVLAConfig; an absent field keeps
    the full preset's value, absent dropouts are 0.0 (facts X1.2)."""
    tc = d.get("florence_config_hub_format", {}).get("text_config", {})
    return check_config(replace(
        XVLAConfig(), **_pick(d["io"], dict(image_size="image_size", num_views="num_views", max_text_len="text_len")),
        **_pick(d["head"], dict(_HEAD_KEYS, action_dim="dim_action", proprio_dim="dim_proprio")),
        **_pick(d["vision"], dict(_VISION_KEYS, vision_mlp_ratio="mlp_ratio", qkv_bias="qkv_bias",
                                  image_pos_embed_max="image_pos_embed_max",
                                  max_temporal_embeddings="max_temporal_embeddings")),
        **_pick(d["text"], dict(_TEXT_KEYS, pad_token_id="pad_token_id", bos_token_id="bos_token_id",
                                eos_token_id="eos_token_id")),
        **{ours: tc.get(theirs, 0.0) for ours, theirs in _DROPOUT_KEYS.items()}))


def config_from_lerobot(d):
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
    return check_config(replace(XVLAConfig(), **over))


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


class CheckpointError(KeyError):
    """A checkpoint that does not fit the model or cannot be trusted (wrong keys, NaNs, a pickled train state);
    prints as plain text, not as a KeyError's repr."""

    def __str__(self):
        return str(self.args[0]) if self.args else ""


# ---- safetensors, without the `safetensors` package ------------------------------------------------------
# File = [u64 little-endian N][N bytes JSON header, space-padded][byte buffer]. Header: name -> {"dtype", "shape",
# "data_offsets": [begin, end]} relative to the buffer, plus optional "__metadata__" (str -> str). The buffer must be
# covered exactly, without holes or overlaps (facts L4; the safetensors README "Format").
_ST_DTYPES = {"F64": torch.float64, "F32": torch.float32, "F16": torch.float16, "BF16": torch.bfloat16,
              "I64": torch.int64, "I32": torch.int32, "I16": torch.int16, "I8": torch.int8, "U8": torch.uint8,
              "BOOL": torch.bool}
_ST_NAMES = {v: k for k, v in _ST_DTYPES.items()}
_MAX_HEADER = 100_000_000                                            # the reference implementation's limit


class SafetensorsError(ValueError):
    pass


def _str_map(d):
    return isinstance(d, dict) and all(isinstance(k, str) and isinstance(v, str) for k, v in d.items())


def _parse_json(raw, path, what, error=ValueError, hook=None):
    """UTF-8 JSON bytes -> a dict, or one `error` line naming `path` (not JSON, nested too deeply, not an object)."""
    try:
        d = json.loads(raw.decode("utf-8"), object_pairs_hook=hook)
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as e:   # RecursionError: nested 200k deep
        why = "nested too deeply" if isinstance(e, RecursionError) else str(e)
        raise error(f"{path}: {what} is not valid UTF-8 JSON ({why})") from None
    if not isinstance(d, dict):
        raise error(f"{path}: {what} holds a JSON {type(d).__name__}, expected an object")
    return d


def load_safetensors(path, with_metadata=False):
    """Read a .safetensors file into CPU tensors, its header checked against the file first (one SafetensorsError
    line naming the fault); tied aliases recorded in __metadata__ (safetensors' save_model) are restored."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{path}: no such safetensors file")
    size = os.path.getsize(path)

    def unique(pairs):                                               # a name given twice: the file is corrupt
        dup = sorted(k for k, n in Counter(k for k, _ in pairs).items() if n > 1)
        if dup:
            raise SafetensorsError(f"{path}: header names {dup} more than once; the file is corrupt")
        return dict(pairs)
    with open(path, "rb") as f:
        head = f.read(8)
        if len(head) < 8:
            raise SafetensorsError(f"{path}: {size} bytes is too short for a safetensors file (needs an 8-byte header "
                                   f"length)")
        n = int.from_bytes(head, "little")                           # u64 little-endian
        if n > _MAX_HEADER or 8 + n > size:
            raise SafetensorsError(f"{path}: header length {n} does not fit the {size}-byte file; the file is "
                                   f"truncated or not safetensors")
        header = _parse_json(f.read(n), path, "the header", SafetensorsError, unique)
        meta = header.pop("__metadata__", None) or {}
        if not _str_map(meta):
            raise SafetensorsError(f"{path}: __metadata__ must map strings to strings; the file is corrupt")
        body, spans = size - 8 - n, []
        for name, info in header.items():
            dt, shape, span = (info.get(k) if isinstance(info, dict) else None
                               for k in ("dtype", "shape", "data_offsets"))
            if not (isinstance(dt, str) and dt in _ST_DTYPES and isinstance(shape, list) and isinstance(span, list)
                    and all(type(d) is int and d >= 0 for d in shape + span) and len(span) == 2):
                raise SafetensorsError(f"{path}: tensor {name!r} needs a 'dtype' this reader supports "
                                       f"({', '.join(_ST_DTYPES)}), a 'shape' and 'data_offsets' (got {info!r})")
            spans.append((*span, name, math.prod(shape) * _ST_DTYPES[dt].itemsize))
        pos = 0                                  # the tensors, ordered by offset, must tile the data section exactly
        for a, b, name, nbytes in sorted(spans):
            if a != pos or b - a != nbytes or b > body:
                raise SafetensorsError(f"{path}: tensor {name!r} spans bytes {a}..{b} of a {body}-byte data "
                                       f"section, expected {pos}..{pos + nbytes}; the file is truncated or corrupt")
            pos = b
        if pos != body:
            raise SafetensorsError(f"{path}: the tensors cover {pos} bytes of a {body}-byte data section; the file "
                                   f"has trailing bytes")
        buf = bytearray(body)
        f.readinto(buf)
    out = {}
    for name, info in header.items():
        dt, (a, b) = _ST_DTYPES[info["dtype"]], info["data_offsets"]
        if b == a:
            out[name] = torch.empty(info["shape"], dtype=dt)
        elif a % dt.itemsize:                                        # unaligned: copy to an aligned buffer
            out[name] = torch.frombuffer(bytearray(buf[a:b]), dtype=dt).reshape(info["shape"])
        else:
            out[name] = torch.frombuffer(buf, dtype=dt, count=(b - a) // dt.itemsize, offset=a).reshape(info["shape"])
    for removed, kept in meta.items():                               # safetensors save_model alias map
        if removed not in out and kept in out:
            out[removed] = out[kept]
    return (out, meta) if with_metadata else out


def save_safetensors(tensors, path, metadata=None):
    """Write tensors in the safetensors format the reference writer's way (alignment-then-name order, 8-byte pad),
    through write_atomic: an existing file is never left half-written."""
    if sys.byteorder != "little":
        raise RuntimeError("safetensors is little-endian; this writer only runs on little-endian machines")
    if metadata is not None and not _str_map(metadata):
        raise SafetensorsError(f"{path}: metadata must map strings to strings, got {metadata!r}")
    for name, t in tensors.items():
        if not isinstance(name, str) or name == "__metadata__":
            raise SafetensorsError(f"{path}: invalid tensor name {name!r}")
        if not isinstance(t, torch.Tensor):
            raise SafetensorsError(f"{path}: {name!r} is a {type(t).__name__}, not a tensor")
        if t.dtype not in _ST_NAMES:
            raise SafetensorsError(f"{path}: tensor {name!r} has dtype {t.dtype}; supported: {sorted(_ST_DTYPES)}")
    items = sorted(((k, t.detach().to("cpu").contiguous()) for k, t in tensors.items()),
                   key=lambda kv: (-kv[1].element_size(), kv[0]))
    header, blobs, pos = ({"__metadata__": dict(metadata)} if metadata else {}), [], 0
    for name, t in items:
        raw = t.reshape(-1).view(torch.uint8).numpy() if t.numel() else b""            # a view: no copy
        header[name] = {"dtype": _ST_NAMES[t.dtype], "shape": list(t.shape), "data_offsets": [pos, pos + len(raw)]}
        blobs.append(raw)
        pos += len(raw)
    hb = json.dumps(header, separators=(",", ":")).encode("utf-8")
    hb += b" " * (-len(hb) % 8)                                      # 8 + N is a multiple of 8
    write_atomic(path, [len(hb).to_bytes(8, "little"), hb] + blobs)


# ---- files and checkpoint sets (docs/conventions.md "Checkpoints") ----------------------------------------

def write_atomic(path, data):
    """The project's one file writer: `data` (str, bytes, or a list of bytes-like chunks written in order, so a big
    file is never joined in memory) goes to a temporary sibling, is fsynced, then renamed over `path` (and the
    folder fsynced), so a reader sees the old file or the new one, never a part of either."""
    data = data.encode("utf-8") if isinstance(data, str) else data
    folder = os.path.dirname(os.path.abspath(path))
    tmp = os.path.join(folder, f".{os.path.basename(path)}.tmp-{os.getpid()}")
    try:
        with open(tmp, "wb") as f:
            f.writelines([data] if isinstance(data, (bytes, bytearray)) else data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    _fsync_dir(folder)


def _fsync_dir(folder):
    """Make a rename inside `folder` durable (skipped where directories cannot be opened, e.g. Windows)."""
    with contextlib.suppress(OSError):
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


# The train state (optimizer moments, scheduler, step, RNG states) is stored without pickle: its tensors in
# train_state.safetensors, its nested structure as JSON in that file's metadata, each tensor replaced by its name.
# Containers keep their kind: a tuple is {"tuple": [...]}, a dict with non-string keys (optimizer.state_dict()'s
# parameter ids) {"items": [[key, value], ...]}, a numpy array (numpy's RNG state) its raw bytes + dtype.
CHECKPOINT_FILES = ("model.safetensors", "config.json", "train_state.safetensors")
LEGACY_TRAIN_STATE = "train_state.pt"                                # pickled; never read (issue: loading runs code)


def _pack(obj, tensors, name):
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    while name in tensors:                                           # (a key holding "/" could collide)
        name += "+"
    if isinstance(obj, torch.Tensor):
        tensors[name] = obj.detach().cpu()
        return {"tensor": name}
    if type(obj).__module__ == "numpy" and hasattr(obj, "tobytes") and not obj.dtype.hasobject:
        tensors[name] = torch.frombuffer(bytearray(obj.tobytes()), dtype=torch.uint8)
        return {"ndarray": name, "dtype": obj.dtype.str, "shape": list(obj.shape)}
    if isinstance(obj, (list, tuple)):
        items = [_pack(v, tensors, f"{name}/{i}") for i, v in enumerate(obj)]
        return {"tuple": items} if isinstance(obj, tuple) else items
    if isinstance(obj, dict) and all(isinstance(k, str) for k in obj):
        return {"dict": {k: _pack(v, tensors, f"{name}/{k}") for k, v in obj.items()}}
    if isinstance(obj, dict):
        return {"items": [[_pack(k, tensors, f"{name}/key{i}"), _pack(v, tensors, f"{name}/{i}")]
                          for i, (k, v) in enumerate(obj.items())]}
    raise TypeError(f"train state {name}: a {type(obj).__name__} cannot be stored without pickle; use tensors, "
                    f"numbers, strings, lists, tuples, dicts and numpy arrays of numbers")


def _unpack(node, tensors):
    if isinstance(node, list):
        return [_unpack(v, tensors) for v in node]
    if not isinstance(node, dict):
        return node
    if "tensor" in node:
        return tensors[node["tensor"]]
    if "ndarray" in node:
        import numpy as np
        return np.frombuffer(tensors[node["ndarray"]].numpy().tobytes(), dtype=node["dtype"]).reshape(node["shape"])
    if "tuple" in node:
        return tuple(_unpack(v, tensors) for v in node["tuple"])
    if "dict" in node:
        return {k: _unpack(v, tensors) for k, v in node["dict"].items()}
    return {_unpack(k, tensors): _unpack(v, tensors) for k, v in node["items"]}


def _settle(path):
    """Finish a save cut between its two renames (`path` gone, the old set moved aside): the new set, complete (it is
    fsynced first), goes into place; the old one is removed. Returns the staging folders `.NAME.ckpt-new`, `-old`."""
    path = os.path.realpath(path)
    new, old = (os.path.join(os.path.dirname(path), f".{os.path.basename(path)}.ckpt-{s}") for s in ("new", "old"))
    if not os.path.isdir(path) and os.path.isdir(old):
        with contextlib.suppress(OSError):                           # another process finished it meanwhile
            os.rename(new if os.path.isdir(new) else old, path)
    if os.path.isdir(path) and os.path.isdir(old):
        shutil.rmtree(old, ignore_errors=True)
    return new, old


def _link(src, dst):                                                 # copytree's copy_function: a hard link, if it can
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def save_checkpoint(path, tensors, config, train_state=None):
    """Folder `path`: model.safetensors, config.json and (if given) train_state.safetensors, written as ONE set
    (docs/conventions.md "Checkpoints"): into the sibling `.NAME.ckpt-new` beside hard links to the folder's other
    files (metrics.csv, PNGs, ...), fsynced, then swapped in by `path` -> `.NAME.ckpt-old`, new -> `path`."""
    path = os.path.realpath(path)                                    # a symlinked run folder is swapped at its target
    if os.getcwd() == path or os.getcwd().startswith(path + os.sep):
        raise ValueError(f"{path}: the checkpoint folder is the current directory, which a save swaps away; "
                         f"run from outside it")
    new, old = _settle(path)
    shutil.rmtree(new, ignore_errors=True)                           # a save cut before its first rename
    os.makedirs(new)
    if os.path.isdir(path):                                          # the folder's other files, links kept as links
        shutil.copytree(path, new, symlinks=True, copy_function=_link, dirs_exist_ok=True,
                        ignore=lambda d, names: CHECKPOINT_FILES + (LEGACY_TRAIN_STATE,) if d == path else ())
    save_safetensors(tensors, os.path.join(new, "model.safetensors"))
    write_atomic(os.path.join(new, "config.json"), json.dumps(config, indent=2, sort_keys=True))
    if train_state is not None:
        ts_tensors = {}
        tree = _pack(train_state, ts_tensors, "state")
        save_safetensors(ts_tensors, os.path.join(new, "train_state.safetensors"),
                         metadata={"format": "textile-vla train state 1", "tree": json.dumps(tree)})
    _fsync_dir(new)
    if os.path.isdir(path):
        os.rename(path, old)
    with contextlib.suppress(FileNotFoundError):                     # a concurrent load finished the swap
        os.rename(new, path)
    _fsync_dir(os.path.dirname(path))
    shutil.rmtree(old, ignore_errors=True)


def load_checkpoint(path, with_train_state=True):
    """-> (tensors, config, train_state or None). Never unpickles: an old train_state.pt is refused, not read.
    A model config in config.json is checked before the weights are read; the weights must be finite."""
    _settle(path)
    st, cj, ts, legacy = (os.path.join(path, f) for f in CHECKPOINT_FILES + (LEGACY_TRAIN_STATE,))
    if not os.path.isfile(st):
        raise FileNotFoundError(f"{path}: no model.safetensors here; pass a checkpoint folder written by "
                                f"save_checkpoint or a LeRobot pretrained_model folder")
    config = _parse_json(pathlib.Path(cj).read_bytes(), cj, "the file") if os.path.isfile(cj) else {}
    if "model" in config or config.get("type") == "xvla":           # one line naming a bad field, before the weights
        try:
            XVLAConfig.from_json(config)
        except ValueError as e:
            raise ValueError(f"{cj}: {e}") from None
    tensors = load_safetensors(st)
    for name, t in tensors.items():
        if t.is_floating_point() and not bool(torch.isfinite(t).all()):
            raise CheckpointError(f"{st}: tensor {name!r} holds NaN or infinite values; the run that wrote it "
                                  f"diverged or the file is damaged -- use an earlier checkpoint")
    if with_train_state and os.path.isfile(ts):
        ts_tensors, meta = load_safetensors(ts, with_metadata=True)
        try:
            return tensors, config, _unpack(json.loads(meta["tree"]), ts_tensors)
        except (KeyError, TypeError, ValueError, AttributeError, RecursionError):
            raise CheckpointError(f"{ts}: not a train state written by save_checkpoint (its 'tree' metadata is "
                                  f"missing or damaged); start the run again without --resume") from None
    if with_train_state and os.path.isfile(legacy):
        raise CheckpointError(f"{legacy}: the train-state format changed (it is no longer a pickle, which could run "
                              f"code when read); this run cannot be resumed -- start it again, or use its weights")
    return tensors, config, None


def save_xvla(path, model, extra_tensors=None, config_extra=None, train_state=None):
    """The X-VLA weights in the hub layout (+ extra prefixed modules) and {"model": cfg, ...} in config.json."""
    extra = extra_tensors or {}
    if any(k.startswith("model.") for k in extra):
        raise ValueError(f"extra tensors {[k for k in extra if k.startswith('model.')]} use the reserved prefix "
                         f"'model.'; use e.g. 'decoder.'")
    save_checkpoint(path, {**model.hub_state_dict(), **extra}, {"model": model.cfg.to_dict(), **(config_extra or {})},
                    train_state)


# ==== CLI ============================================================================================================

def build_meta(cfg):
    with torch.device("meta"):
        return XVLA(cfg)


def _demo():
    torch.manual_seed(0)
    cfg = XVLAConfig.preset("tiny")
    model, tok, B = XVLA(cfg).eval(), WordTokenizer(), 2
    ids = tok.encode_batch(["Pick up orange cube and place inside white box",
                            "Pick up a visible corner of the cloth and fold it over to the opposite side"],
                           cfg.max_text_len)
    images = preprocess_images(torch.randint(0, 256, (B, cfg.num_views, 96, 128, 3), dtype=torch.uint8),
                               cfg.image_size)
    images[:, 2] = 0.0                                                # slot 3: invalid placeholder
    mask = torch.tensor([[True, True, False]] * B)
    domain, proprio = torch.zeros(B, dtype=torch.long), torch.randn(B, cfg.proprio_dim)
    action = torch.randn(B, cfg.chunk, cfg.action_dim)
    action[..., list(EE6D_GRIPPER)] = (action[..., list(EE6D_GRIPPER)] > 0).float()
    out = model(ids, images, mask, domain, proprio, action)
    t0 = time.time()
    sample = model.generate_actions(ids, images, mask, domain, proprio, steps=cfg.num_denoising_steps)
    dt = time.time() - t0
    print(f"preset tiny: {model.num_parameters():,} parameters, grid {cfg.grid()}x{cfg.grid()}, "
          f"{cfg.tokens_per_view()} tokens/view, transformer length {cfg.seq_len()} + {cfg.len_soft_prompts} prompts")
    print(f"input_ids {tuple(ids.shape)}  images {tuple(images.shape)}  image_mask {tuple(mask.shape)}")
    print(f"vlm_features Z {tuple(out['vlm_features'].shape)}  aux_visual_inputs U "
          f"{tuple(out['aux_visual_inputs'].shape)}")
    print("loss " + "  ".join(f"{k} {out[k].item():.4f}" for k in ("position_loss", "rotate6D_loss", "gripper_loss",
                                                                    "total")))
    print(f"sample {tuple(sample.shape)} in {dt * 1000:.0f} ms ({cfg.num_denoising_steps} steps); "
          f"gripper P(closed) {sample[0, 0, 9].item():.3f}")


def _run(args):
    if args.cmd == "keys":
        for name, t in build_meta(XVLAConfig.preset(args.preset)).hub_state_dict().items():
            print(f"{name} [{', '.join(str(d) for d in t.shape)}]")
    elif args.cmd == "params":
        m = build_meta(XVLAConfig.preset(args.preset))
        n, nb = m.num_parameters(), sum(b.numel() for b in m.buffers())
        print(f"{args.preset}: {n:,} parameters + {nb:,} buffer elements = {n + nb:,} file elements")
    elif args.cmd == "demo":
        _demo()
    else:
        model, _ = XVLA.from_pretrained(args.path)
        cfg, B = model.cfg, 1
        ids = _pad_batch([[cfg.bos_token_id, cfg.eos_token_id]], cfg.max_text_len, cfg.pad_token_id)   # empty text
        a = model.generate_actions(ids, torch.randn(B, cfg.num_views, 3, cfg.image_size, cfg.image_size),
                                   torch.ones(B, cfg.num_views, dtype=torch.bool), torch.zeros(B, dtype=torch.long),
                                   torch.zeros(B, cfg.proprio_dim))
        print(f"{args.path}: loaded strictly, {model.num_parameters():,} parameters; sample {tuple(a.shape)}")


def main(argv=None):
    ap = argparse.ArgumentParser(description="X-VLA model: inspect presets, run a demo, check a checkpoint.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    k = sub.add_parser("keys", help="print the hub-layout state dict, one `key [d0, d1, ...]` line per tensor")
    k.add_argument("--preset", default="full", choices=sorted(PRESETS), help="which architecture to enumerate")
    p = sub.add_parser("params", help="print parameter and buffer counts (built on the meta device)")
    p.add_argument("--preset", default="full", choices=sorted(PRESETS), help="which architecture to count")
    sub.add_parser("demo", help="tiny preset: one forward pass and one 10-step sample on random inputs")
    c = sub.add_parser("check", help="strict-load a checkpoint folder and sample once on random inputs")
    c.add_argument("path", help="folder with model.safetensors and config.json")
    args = ap.parse_args(argv)
    try:
        _run(args)
    except (FileNotFoundError, CheckpointError, ValueError) as e:         # a user's mistake: one line, exit code 2
        print(f"model.py {args.cmd}: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    main()
