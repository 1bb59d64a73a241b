"""Visual-thought decoder f_psi, its guidance heads g and the guidance losses (thesis §3, Eq. 17-27).

The decoder reads X-VLA's contextualised vision-language tokens Z (the BART encoder output over
[primary-view image tokens; instruction tokens], Eq. 11) and turns them into M visual-thought tokens T that are
trained to reproduce an expert's structure:

  * DINOv2 alignment (Eq. 26): M = N_DINO patch tokens, D_T = D_DINO = 768, no head, MSE against the teacher's
    normalised patch tokens.
  * CeDiRNet reconstruction (Eq. 27): M = H_g*W_g tokens on a grid, a linear projection to D_H channels, one
    dense head predicting the two direction channels (sin, cos) at grid resolution, bilinear upsampling to the
    teacher's resolution, MSE (optionally masked where the teacher marks pixels as ignored).
  * several targets at once: the weighted sum of Eq. 25 (`guide_loss`).

Run it:
    python decoder.py                      # tiny demo: shapes through both heads on random Z (CPU, < 1 s)
    python decoder.py --preset dino        # the §7.2 DINOv2 decoder (4 layers, D_T 768, FFN 8x): shapes + params
    python decoder.py --preset cedirnet    # the §7.2 CeDiRNet decoder (1 layer, 32x32 grid)
Training lives in train.py (implicit stage 1, Eq. 38, with distill.py's figures; implicit / explicit, Eq. 39-40).
Bare "§x.y" and "Eq. n" are the thesis's; "facts X1.2" / "facts E1.2" are sections of docs/facts.md.

Dimension legend: B batch; N_z VLM tokens in Z (primary-view image + instruction tokens); D_z VLM width (1024 =
BART d_model at full); M visual-thought queries/tokens = H_g*W_g (row-major grid: token m at row m // W_g, column
m % W_g); D_T token width; D_H CeDiRNet latent channels; C teacher channels (2: sin, cos); H, W teacher map size.

Departures from the thesis (it leaves these open; each is flagged where it is made):
    * p_rho (Eq. 18) is "a residual two-layer MLP"; D_z != D_T, so the residual path is a linear map:
      Z~ = W_s Z + W_2 GELU(W_1 Z).
    * attention heads: 12 for D_T = 768 (head width 64, as DINOv2 ViT-B), 8 for the CeDiRNet decoder;
      the thesis does not give them.
    * CeDiRNet decoder width D_T = 256, FFN ratio 4, D_H = 64 (CeDiRNet's own head width, facts E1.2)
      and the dense head Conv3x3-GELU-Conv3x3: the thesis names only "a linear projection" and "a single dense
      multi-channel head".
    * Eq. 21 has no LayerNorm on the cross-attention input and T gets no final LayerNorm; we follow the equations
      literally. No dropout. Z~ gets no extra position encoding (Z already carries X-VLA's), so the decoder treats
      Z as a set; the learned queries Q^(0) are what fix each output token's place on the grid.
"""
import argparse
from dataclasses import dataclass, asdict, replace

import torch
import torch.nn as nn
import torch.nn.functional as F


# ----------------------------------------------------------------------------------------------------------
# Config and presets (§7.2)
# ----------------------------------------------------------------------------------------------------------

@dataclass
class DecoderConfig:
    d_z: int = 1024            # D_z: X-VLA's BART d_model (facts X1.2; tests/fixtures/xvla_full_keys.txt)
    d_t: int = 768             # D_T: = D_DINO for the DINOv2 decoder (§3.3, §7.2)
    grid: tuple = (16, 16)     # (H_g, W_g): M = H_g*W_g queries; 16x16 = N_DINO at 224 px / patch 14
    num_layers: int = 4        # L (§7.2: 4 for DINOv2, 1 for CeDiRNet)
    num_heads: int = 12        # not in the thesis (see module docstring)
    ffn_ratio: int = 8         # §7.2: "FFN layer has a 8 to 1 ratio" (DINOv2 decoder)
    head: str = "dino"         # "dino" (no head, Eq. 26) | "cedirnet" (dense head, Eq. 27)
    d_h: int = 64              # D_H: CeDiRNet latent channels (not in the thesis)
    out_channels: int = 2      # C_CED = 2 (sin, cos)
    query_init_std: float = 0.02

    @property
    def num_queries(self):
        return self.grid[0] * self.grid[1]

    @staticmethod
    def preset(name, d_z=None):
        """Named presets. d_z overrides the VLM width (e.g. the tiny X-VLA's d_model)."""
        presets = {
            # §7.2 "For the DINOv2 target, each task-specific decoder consists of 4 layers ... hidden dimension of
            # the tokens matches that of the expert (768) and the FFN layer has a 8 to 1 ratio".
            "dino": DecoderConfig(d_t=768, grid=(16, 16), num_layers=4, num_heads=12, ffn_ratio=8, head="dino"),
            # §7.2 "The decoder is single layer and has ... 32x32 tokens, which represent a 32x32 grid from which
            # the predictions are up-sampled to match the expert's dense maps size".
            "cedirnet": DecoderConfig(d_t=256, grid=(32, 32), num_layers=1, num_heads=8, ffn_ratio=4, head="cedirnet"),
            # tiny presets for CPU teaching runs and tests (d_z: the tiny X-VLA's d_model, set below)
            "dino-tiny": DecoderConfig(d_t=32, grid=(4, 4), num_layers=2, num_heads=4, ffn_ratio=4, head="dino"),
            "cedirnet-tiny": DecoderConfig(d_t=32, grid=(8, 8), num_layers=1, num_heads=4, ffn_ratio=4,
                                           head="cedirnet", d_h=16),
        }
        if name not in presets:
            raise ValueError(f"unknown decoder preset {name!r}; choose one of {sorted(presets)}")
        if d_z is None:                     # the VLM width of the matching X-VLA preset (model.py is the source)
            from model import XVLAConfig
            d_z = XVLAConfig.preset("tiny" if name.endswith("-tiny") else "full").d_model
        return replace(presets[name], d_z=d_z)

    def to_dict(self):
        d = asdict(self)
        d["grid"] = list(self.grid)
        return d

    @staticmethod
    def from_dict(d):
        d = dict(d)
        d["grid"] = tuple(d["grid"])
        return DecoderConfig(**d)


# ----------------------------------------------------------------------------------------------------------
# Building blocks
# ----------------------------------------------------------------------------------------------------------

class Attention(nn.Module):
    """Multi-head attention, queries from x, keys/values from ctx (self-attention when ctx is x)."""

    def __init__(self, d, num_heads):
        super().__init__()
        assert d % num_heads == 0, f"width {d} not divisible by {num_heads} heads"
        self.h = num_heads
        self.q, self.k, self.v, self.o = (nn.Linear(d, d) for _ in range(4))

    def forward(self, x, ctx, ctx_mask=None):
        B, M, D = x.shape                                                     # (B, M, D)
        N = ctx.shape[1]
        q = self.q(x).view(B, M, self.h, D // self.h).transpose(1, 2)         # (B, h, M, D/h)
        k = self.k(ctx).view(B, N, self.h, D // self.h).transpose(1, 2)       # (B, h, N, D/h)
        v = self.v(ctx).view(B, N, self.h, D // self.h).transpose(1, 2)       # (B, h, N, D/h)
        attn_mask = None if ctx_mask is None else ctx_mask[:, None, None, :]  # (B, 1, 1, N) True = attend
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=attn_mask)      # (B, h, M, D/h)
        return self.o(y.transpose(1, 2).reshape(B, M, D))                     # (B, M, D)


class ResidualMLPProjection(nn.Module):
    """p_rho of Eq. 18: residual two-layer MLP from D_z to D_T (the skip path is linear since D_z != D_T)."""

    def __init__(self, d_in, d_out):
        super().__init__()
        self.skip = nn.Linear(d_in, d_out)     # W_s (departure: the thesis does not say how the residual is sized)
        self.fc1 = nn.Linear(d_in, d_out)      # W_1
        self.fc2 = nn.Linear(d_out, d_out)     # W_2

    def forward(self, z):                                                     # (B, N_z, D_z)
        return self.skip(z) + self.fc2(F.gelu(self.fc1(z)))                   # (B, N_z, D_T)  Eq. 18


class DecoderLayer(nn.Module):
    """One query-refinement layer: Eq. 20 (pre-LN self-attn), Eq. 21 (residual cross-attn), Eq. 22 (pre-LN FFN)."""

    def __init__(self, d, num_heads, ffn_ratio):
        super().__init__()
        self.ln_sa = nn.LayerNorm(d)
        self.self_attn = Attention(d, num_heads)
        self.cross_attn = Attention(d, num_heads)
        self.ln_ffn = nn.LayerNorm(d)
        self.ffn = nn.Sequential(nn.Linear(d, ffn_ratio * d), nn.GELU(), nn.Linear(ffn_ratio * d, d))

    def forward(self, Q, Z_t, z_mask=None):                                   # Q (B, M, D_T), Z_t (B, N_z, D_T)
        h = self.ln_sa(Q)
        Q_bar = Q + self.self_attn(h, h)                                      # Eq. 20
        R = Q_bar + self.cross_attn(Q_bar, Z_t, z_mask)                       # Eq. 21 (no LN, as written)
        return R + self.ffn(self.ln_ffn(R))                                   # Eq. 22


class CeDiRNetHead(nn.Module):
    """g of Eq. 23 for CeDiRNet: token grid -> D_H x H_g x W_g -> dense head -> (sin, cos) at grid resolution."""

    def __init__(self, cfg):
        super().__init__()
        self.grid = tuple(cfg.grid)
        self.proj = nn.Linear(cfg.d_t, cfg.d_h)                               # "linearly projected" (§3.3)
        # g_omega: "a single dense multi-channel head" (§3.3); shape after CeDiRNet's own head (Conv3x3 -> act ->
        # Conv3x3 to n outputs, facts E1.2), without its upsampling, which is done bilinearly below.
        self.dense = nn.Sequential(nn.Conv2d(cfg.d_h, cfg.d_h, 3, padding=1), nn.GELU(),
                                   nn.Conv2d(cfg.d_h, cfg.out_channels, 3, padding=1))

    def forward(self, T, out_hw=None):                                        # T (B, M, D_T)
        B, M, _ = T.shape
        Hg, Wg = self.grid
        assert M == Hg * Wg, f"{M} tokens do not fill a {Hg}x{Wg} grid"
        F_lat = self.proj(T).transpose(1, 2).reshape(B, -1, Hg, Wg)           # (B, D_H, H_g, W_g)
        Y = self.dense(F_lat)                                                 # (B, C, H_g, W_g)
        if out_hw is not None and tuple(out_hw) != (Hg, Wg):
            Y = F.interpolate(Y, size=tuple(out_hw), mode="bilinear", align_corners=False)  # (B, C, H, W)
        return Y


# ----------------------------------------------------------------------------------------------------------
# The visual-thought decoder f_psi (Eq. 17-22) with its head
# ----------------------------------------------------------------------------------------------------------

class VisualThoughtDecoder(nn.Module):
    """T = f_psi(Z) (Eq. 17). `forward` returns the visual-thought tokens T (B, M, D_T); `predict` applies the
    head g (identity for DINOv2, Eq. 26; the dense CeDiRNet head for Eq. 27); `target_loss` gives D_k (Eq. 24)."""

    def __init__(self, cfg: DecoderConfig):
        super().__init__()
        if cfg.head not in ("dino", "cedirnet"):
            raise ValueError(f"unknown decoder head {cfg.head!r}; use 'dino' or 'cedirnet'")
        self.cfg = cfg
        self.proj = ResidualMLPProjection(cfg.d_z, cfg.d_t)                               # p_rho, Eq. 18
        self.queries = nn.Parameter(torch.randn(cfg.num_queries, cfg.d_t) * cfg.query_init_std)  # Q^(0), Eq. 19
        self.layers = nn.ModuleList(DecoderLayer(cfg.d_t, cfg.num_heads, cfg.ffn_ratio)
                                    for _ in range(cfg.num_layers))
        self.head = CeDiRNetHead(cfg) if cfg.head == "cedirnet" else None

    def forward(self, Z, z_mask=None):
        """Z (B, N_z, D_z) float, z_mask (B, N_z) bool (True = real token, e.g. not text padding) -> T (B, M, D_T)."""
        assert Z.dim() == 3 and Z.shape[-1] == self.cfg.d_z, f"Z must be (B, N_z, {self.cfg.d_z}), got {tuple(Z.shape)}"
        Z_t = self.proj(Z)                                                    # (B, N_z, D_T)  Eq. 18
        Q = self.queries.unsqueeze(0).expand(Z.shape[0], -1, -1)              # (B, M, D_T)    Eq. 19
        for layer in self.layers:
            Q = layer(Q, Z_t, z_mask)                                         # Eq. 20-22
        return Q                                                              # T (B, M, D_T)  Eq. 17

    def predict(self, T, out_hw=None):
        """Y_hat = g(T) (Eq. 23): T itself for DINOv2 (E_hat = T), (B, 2, H, W) for CeDiRNet."""
        return T if self.head is None else self.head(T, out_hw)

    def target_loss(self, T, target, valid=None):
        """D_k of Eq. 24 from the tokens T (B, M, D_T): the head's prediction against the teacher's target (Eq. 26
        for DINOv2 tokens (B, M, D_T), Eq. 27 for a CeDiRNet map (B, 2, H, W) with optional valid (B, H, W) bool).
        The one decoder-loss dispatch of the project (train.py, distill.py, eval.py). Returns (loss, Y_hat)."""
        Y_hat = self.predict(T, out_hw=target.shape[-2:] if self.head is not None else None)
        return prediction_loss(Y_hat, target, valid), Y_hat


# ----------------------------------------------------------------------------------------------------------
# Losses (Eq. 25-27)
# ----------------------------------------------------------------------------------------------------------

def feature_alignment_loss(E_hat, E):
    """Eq. 26: MSE over the N_DINO patch tokens and D_DINO channels, averaged over the batch."""
    assert E_hat.shape == E.shape, f"decoded tokens {tuple(E_hat.shape)} vs teacher tokens {tuple(E.shape)}"
    return F.mse_loss(E_hat, E)


def dense_reconstruction_loss(Y_hat, Y, valid=None):
    """Eq. 27: MSE over C x H x W. With `valid` (B, H, W) bool, pixels the teacher marks as ignored (CeDiRNet's
    5x5 box around a corner, facts E1.3) are left out and the mean is over the remaining ones; with all
    pixels valid this equals Eq. 27 exactly."""
    assert Y_hat.shape == Y.shape, f"prediction {tuple(Y_hat.shape)} vs teacher map {tuple(Y.shape)}"
    sq = (Y_hat - Y) ** 2                                                     # (B, C, H, W)
    if valid is None:
        return sq.mean()
    assert valid.shape == (Y.shape[0],) + tuple(Y.shape[-2:]), f"valid mask {tuple(valid.shape)} vs {tuple(Y.shape)}"
    w = valid.to(sq.dtype).unsqueeze(1)                                       # (B, 1, H, W)
    return (sq * w).sum() / (w.sum() * Y.shape[1]).clamp_min(1.0)


def prediction_loss(Y_hat, Y, valid=None):
    """Eq. 26 for token targets (B, M, D_T), Eq. 27 for dense maps (B, C, H, W); float32 whatever Y_hat's dtype."""
    if Y.dim() == 3:
        return feature_alignment_loss(Y_hat.float(), Y)
    return dense_reconstruction_loss(Y_hat.float(), Y, valid)


def guide_loss(losses, weights=None):
    """Eq. 25: L_guide = sum_k lambda_k D_k. losses: {name: scalar}, weights: {name: lambda_k} (default 1)."""
    weights = weights or {}
    unknown = set(weights) - set(losses)
    if unknown:
        raise ValueError(f"weights given for {sorted(unknown)} but no such loss; losses are {sorted(losses)}")
    return sum(weights.get(k, 1.0) * v for k, v in losses.items())


# ----------------------------------------------------------------------------------------------------------
# Demo
# ----------------------------------------------------------------------------------------------------------

if __name__ == "__main__":
    ap = argparse.ArgumentParser(description="Visual-thought decoder demo: shapes through f_psi and its head.")
    ap.add_argument("--preset", default=None,
                    help="decoder preset (dino, cedirnet, dino-tiny, cedirnet-tiny); default: both tiny ones")
    ap.add_argument("--d-z", type=int, default=None, help="VLM width D_z (default: the preset's)")
    ap.add_argument("--n-z", type=int, default=None, help="number of VLM tokens (default: 1+16*16+50 at full)")
    args = ap.parse_args()
    torch.manual_seed(0)
    names = [args.preset] if args.preset else ["dino-tiny", "cedirnet-tiny"]
    for name in names:
        cfg = DecoderConfig.preset(name, d_z=args.d_z)
        dec = VisualThoughtDecoder(cfg).eval()
        # full width: 1 pooled + 16x16 image tokens (a 512 px view; 7x7 at 224 px, facts X1.4) + 50 text tokens
        n_z = args.n_z or (1 + 16 * 16 + 50 if cfg.d_z >= 512 else 1 + 4 * 4 + 50)
        Z = torch.randn(2, n_z, cfg.d_z)                                      # (B, N_z, D_z)
        with torch.no_grad():
            T = dec(Z)                                                        # (B, M, D_T)
            Y = dec.predict(T, (224, 224) if cfg.d_z >= 512 else (32, 32))
        print(f"[{name}] params {sum(p.numel() for p in dec.parameters()):,}  Z {tuple(Z.shape)} -> T {tuple(T.shape)}"
              f" -> Y_hat {tuple(Y.shape)}")
