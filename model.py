"""X-VLA-0.9B in plain PyTorch: same modules, same math, same state-dict names as `lerobot/xvla-base`.

Thesis §2 (Eq. 1-16) on upstream facts from LeRobot 0.6.1 / 0.4.4 and the official 2toINF/X-VLA code; "facts Xn.n"
("facts L4") is a section of docs/facts.md, naming its source. `full` is xvla-base; `tiny` shrinks it for a laptop CPU.

Run it:
    python model.py demo                          # tiny preset: forward + 10-step sample, shapes, parameter count
    python model.py keys --preset full            # hub-layout state dict, one `key [d0, d1, ...]` per line
    python model.py params --preset full          # parameter count (built on the meta device, no memory)
    python model.py check PATH/TO/CHECKPOINT_DIR  # strict-load ours, LeRobot's or the real xvla-base; sample once

Dimensions: B batch, V camera views (3, tiny 2; slot 0 = primary), H x W pixels, h x w DaViT output grid, N_img = 1 +
h*w tokens per view (pooled token first), L text tokens (50, tiny 20), N = N_img + L VLM tokens, D_vlm BART width, C
chunk (30), A action dim (20, ee6d), P proprio dim (20), D_h action-transformer width, M soft prompts, T seq. length.

Departures from the thesis, as in X-VLA: t = 1 - lambda, and the net predicts the clean chunk ("Flow matching" below;
`flow_form="velocity"` is Eq. 3-4); invalid camera slots give exact-zero tokens instead of passing through DaViT.
"""
import math
import time
from collections import OrderedDict
from dataclasses import asdict, dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

from machinery.checks import check_batch, check_config, check_inputs
from machinery.fast_ops import gelu_tanh
from machinery.hub import config_from_json
from machinery.init_weights import basic_init, fresh_init
from machinery.safetensors_io import load_safetensors, save_safetensors   # noqa: F401 -- model.load_safetensors etc.


# ==== Config =========================================================================================================

PRESETS = {
    "full": {},   # exactly lerobot/xvla-base (facts X1.1-X1.2): the XVLAConfig defaults below
    # CPU-trainable in the toy world, 630,744 parameters; 64 px: a 4x4 grid (17 tokens/view), still a map. 2 views,
    # 20 text tokens: the toy world's cameras (the 3rd slot was empty) and Table 1's longest instruction (18)
    "tiny": dict(image_size=64, num_views=2, max_text_len=20, dim_embed=(16, 32, 64), depths=(1, 1, 1),
                 num_heads=(1, 2, 4), num_groups=(1, 2, 4), patch_size=(7, 3, 3), patch_stride=(4, 2, 2),
                 patch_padding=(3, 1, 1), patch_prenorm=(False, True, True), window_size=4, drop_path_rate=0.0,
                 projection_dim=64, image_pos_embed_max=8, max_temporal_embeddings=4, vocab_size=64, d_model=64,
                 encoder_layers=2, encoder_heads=4, encoder_ffn_dim=128, max_position_embeddings=128, text_dropout=0.0,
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
    def preset(name): return XVLAConfig(**PRESETS[name])              # PRESETS above

    def grid(self):
        """DaViT output grid side for a square image: conv arithmetic floor((g + 2p - k)/s) + 1 per stage."""
        g = self.image_size
        for k, s, p in zip(self.patch_size, self.patch_stride, self.patch_padding):
            g = (g + 2 * p - k) // s + 1
        return g

    def tokens_per_view(self):                 # pooled token + h*w grid (facts X1.4)
        return 1 + self.grid() ** 2

    def seq_len(self):                         # before soft prompts: [actions; VLM (view 1 + text); views 2..V], Eq. 14
        return self.chunk + self.max_text_len + self.num_views * self.tokens_per_view()

    def to_dict(self):
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    @staticmethod
    def from_json(d):                          # a parsed config.json, any of its three layouts (machinery/hub.py)
        return config_from_json(d, XVLAConfig)


# ==== Vision: DaViT (facts X1.3) -- E_v = E_vis(I_v), Eq. 7 ==========================================================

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


def tokens_to_map(x, hw):
    """(N, H*W, C) tokens -> the same memory seen as an (N, C, H, W) channels-last map: no copy, and the convolutions
    keep that layout, so their output reads back as tokens without a copy either (5-35% faster, bit-identical)."""
    return x.reshape(x.shape[0], hw[0], hw[1], x.shape[2]).permute(0, 3, 1, 2)   # (N, C, H, W), channels-last strides


class DepthwiseConv(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.dw = nn.Conv2d(dim, dim, 3, 1, 1, groups=dim)

    def forward(self, x, hw):
        return self.dw(tokens_to_map(x, hw)).flatten(2).transpose(1, 2)   # (N, H*W, C)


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
        self.heads = heads
        self.window = window
        self.qkv = nn.Linear(dim, 3 * dim, bias=qkv_bias)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x, hw):
        N, _, C = x.shape
        H, W = hw
        ws = self.window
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
        self.convs, self.blocks = nn.ModuleList(), nn.ModuleList()
        c_in = 3
        for i, c in enumerate(cfg.dim_embed):
            self.convs.append(ConvEmbed(c_in, c, cfg.patch_size[i], cfg.patch_stride[i], cfg.patch_padding[i],
                                        cfg.patch_prenorm[i]))
            self.blocks.append(nn.ModuleList(Chain(spatial_block=half(i, c, True, next(dpr)),
                                                   channel_block=half(i, c, False, next(dpr)))
                                             for _ in range(cfg.depths[i])))
            c_in = c

    def forward(self, x):                                            # x: (N, 3, H, W) ImageNet-normalised
        x = x.to(self.convs[0].proj.weight.dtype)
        hw = None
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
        self.heads = heads
        self.dropout = dropout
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
        # The tied token table is one module: stored once (encoder.embed_tokens) in the hub file and in parameters()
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
        N, _, C = tokens.shape
        h, w = hw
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
        self.heads = heads
        self.dropout = dropout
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


class FeedForward(nn.Module):
    def __init__(self, dim, hidden, dropout):
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(dim, hidden), nn.Linear(hidden, dim)
        self.dropout = dropout

    def forward(self, x):
        x = F.dropout(gelu_tanh(self.fc1(x)), self.dropout, self.training)   # tanh-approximate GELU
        return F.dropout(self.fc2(x), self.dropout, self.training)


class TransformerBlock(nn.Module):
    """Pre-LN bidirectional self-attention block: x += Attn(LN1 x); x += MLP(LN2 x)."""

    def __init__(self, dim, heads, mlp_ratio, dropout):
        super().__init__()
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.attn = Attention(dim, heads, dropout)
        self.mlp = FeedForward(dim, int(dim * mlp_ratio), dropout)

    def forward(self, x, n_out=None, attn_bias=None):
        """n_out: only the first n_out output tokens (the last block: the head reads the action tokens only)."""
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
        basic_init(self)                                             # X-VLA's initialisation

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
    B = action.shape[0]
    u = None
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
XYZ_SCALE = 500.0                                                    # X-VLA loss scales (facts X4)
ROT_SCALE = 10.0
GRIPPER_SCALE = 1.0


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
    config_class = XVLAConfig                      # what machinery/hub.py's load_xvla reads config.json into

    def __init__(self, cfg):
        super().__init__()
        self.cfg = check_config(cfg)
        self.vlm = FlorenceVLM(cfg)
        self.transformer = SoftPromptedTransformer(cfg)
        fresh_init(self.vlm)                                         # pretrained runs overwrite it

    # ---- VLM: Z = Phi_VLM(I_1, q), U = [E_2; ...; E_V] ---------------------------------------------------
    def forward_vlm(self, input_ids, images, image_mask):
        check_batch(input_ids, images, image_mask)
        B, V = images.shape[:2]                                      # images (B, V, 3, H, W), image_mask (B, V)
        valid = image_mask.flatten().bool()
        E_valid = self.vlm.encode_images(images.flatten(0, 1)[valid])                   # (n_valid, N_img, D)
        E = E_valid.new_zeros(B * V, *E_valid.shape[1:]).index_put((valid,), E_valid).view(B, V, *E_valid.shape[1:])
        W = self.vlm.embed_text(input_ids)                                              # (B, L, D), Eq. 8
        R0 = torch.cat([E[:, 0], W], dim=1)                                             # Eq. 9 (B, N, D)
        Z = self.vlm.language_model.model.encoder(R0)                                   # Eq. 10-11
        U = E[:, 1:].flatten(1, 2)                                                      # Eq. 12 (B, (V-1)N_img, D)
        return {"vlm_features": Z, "aux_visual_inputs": U, "image_tokens": E}

    def denoiser(self, vlm, domain_id, proprio, transformer=None):
        """denoise(x_t, t) -> (B, C, 20): ee6d inputs through the (or fusion.py's guided) transformer on `vlm`."""
        tf = transformer if transformer is not None else self.transformer

        def denoise(x_t, t):
            p, x = ee6d_preprocess(proprio, x_t)
            return tf(domain_id, vlm["vlm_features"], vlm["aux_visual_inputs"], x, p, t)
        return denoise

    # ---- training: loss dict (position_loss, rotate6D_loss, gripper_loss, total) + the VLM tokens --------
    def forward(self, input_ids, images, image_mask, domain_id, proprio, action, t=None, eps=None,
                transformer=None):
        check_inputs(self.cfg, input_ids, domain_id)
        vlm = self.forward_vlm(input_ids, images, image_mask)
        denoise = self.denoiser(vlm, domain_id, proprio, transformer)
        return dict(flow_matching_loss(denoise, action, t=t, eps=eps, form=self.cfg.flow_form), **vlm)

    # ---- inference: (B, C, 20), sigmoid on the gripper dims -------------------------------------------
    @torch.no_grad()
    def generate_actions(self, input_ids, images, image_mask, domain_id, proprio, steps=None, eps=None,
                         transformer=None):
        check_inputs(self.cfg, input_ids, domain_id)
        vlm = self.forward_vlm(input_ids, images, image_mask)                          # the VLM runs once
        return self.sample_actions(vlm, domain_id, proprio, steps=steps, eps=eps, transformer=transformer)

    @torch.no_grad()
    def sample_actions(self, vlm, domain_id, proprio, steps=None, eps=None, transformer=None):
        """The one sampler: X-VLA's loop (x0 form) or Euler (velocity form) over denoiser(...) -> (B, C, 20)."""
        steps = steps or self.cfg.num_denoising_steps
        Z = vlm["vlm_features"]
        eps = self.sample_noise(Z.shape[0], Z.dtype, Z.device) if eps is None else eps
        denoise = self.denoiser(vlm, domain_id, proprio, transformer)
        return ee6d_postprocess(sample_x0(denoise, eps, steps) if self.cfg.flow_form == "x0" else
                                sample_euler(denoise, eps, steps, gripper_dims=EE6D_GRIPPER))

    def sample_noise(self, batch, dtype=torch.float32, device="cpu"):
        """eps ~ N(0, I) of shape (B, C, A): the draw generate_actions makes (LeRobot: randn(B, chunk, 20))."""
        return torch.randn(batch, self.cfg.chunk, self.cfg.action_dim, dtype=dtype, device=device)

    def num_parameters(self):
        return sum(p.numel() for p in self.parameters())

    def hub_state_dict(self):
        """Keys exactly as lerobot/xvla-base's model.safetensors: prefix `model.`, token table once."""
        return OrderedDict(("model." + k, v) for k, v in self.state_dict().items())

    def computed_buffers(self):
        """The two hub-file buffers that are functions of the config (facts X8), which a file may omit."""
        return {"vlm.language_model.final_logits_bias": torch.zeros(1, self.cfg.vocab_size),
                "vlm.visual_temporal_embed.pos_idx_to_embed":
                    cosine_temporal_table(self.cfg.max_temporal_embeddings, self.cfg.dim_embed[-1])}


# ==== Demo and command line ===========================================================================================

def build_meta(cfg):
    with torch.device("meta"):
        return XVLA(cfg)


def _demo():
    from machinery.images import preprocess_images                  # the inputs' machinery, as data.py's
    from machinery.tokenizers import WordTokenizer
    torch.manual_seed(0)
    cfg = XVLAConfig.preset("tiny")
    model = XVLA(cfg).eval()
    B = 2
    ids = WordTokenizer().encode_batch(["Pick up orange cube and place inside white box",
                                        "Pick up a visible corner of the cloth and fold it over to the opposite side"],
                                       cfg.max_text_len)
    frames = torch.randint(0, 256, (B, cfg.num_views, 96, 128, 3), dtype=torch.uint8)   # uint8 (B, V, H, W, 3)
    images = preprocess_images(frames, cfg.image_size)                # (B, V, 3, S, S)
    images[:, 2:] = 0.0                                               # slots past primary + wrist: placeholders
    mask = torch.tensor([[True, True] + [False] * (cfg.num_views - 2)] * B)
    domain = torch.zeros(B, dtype=torch.long)
    proprio = torch.randn(B, cfg.proprio_dim)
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
    how = {"x0": "target: the clean chunk a; sampler: X-VLA's re-noising loop (sample_x0)",
           "velocity": "target: the velocity a - eps (Eq. 3); sampler: Euler steps (sample_euler, Eq. 4)"}
    print(f"flow form {cfg.flow_form}: {how[cfg.flow_form]}; t = 1 is noise")


def main(argv=None):
    """The commands of the module docstring (argument parsing, one-line errors: machinery/model_cli.py)."""
    from machinery.model_cli import model_cli
    model_cli(argv, XVLA, PRESETS, _demo)


if __name__ == "__main__":
    from machinery.cli_guard import cli
    raise SystemExit(cli(main, "model.py"))                   # `keys | head -1`: quiet, exit code 141
