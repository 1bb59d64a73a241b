"""Exercise 5: What the gate can and cannot do (§5, Eq. 31–35; `fusion.py`).

Selected-layer fusion inserts the guidance tokens at chosen blocks; the gate's two limits are the native model and
the ungated fusion, and Eq. 34 as written (scaling the tokens) is undone by the block's LayerNorm:

Then: why does scaling survive in `concat-gated` (read `guided_forward`: where do the scaled tokens live)? Run
`python fusion.py` and explain each mode's tokens per block.

Run it from any folder: python exercises/05_gate_limits.py
"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))   # the repository root

import torch
from model import XVLAConfig, SoftPromptedTransformer
from fusion import FusionConfig, GuidanceFusion, GuidedTransformer
torch.manual_seed(0)
cfg = XVLAConfig.preset("tiny")
tr = SoftPromptedTransformer(cfg).eval()                     # random weights: what follows holds for any
B, n = 2, cfg.tokens_per_view()
x = (torch.zeros(B, dtype=torch.long), torch.randn(B, n + cfg.max_text_len, 64),   # domain id, Z (B, N_z, D_vlm)
     torch.randn(B, 2 * n, 64), torch.randn(B, cfg.chunk, 20), torch.randn(B, 20), torch.rand(B))   # U, x_t, s, t
G = torch.randn(B, 64, 32)                                   # decoder tokens (B, M_g, D_g): the tiny 8x8 grid


def guided(mode, alpha_logit=None, **kw):
    torch.manual_seed(1)                                     # the same P_g in every variant
    fus = GuidanceFusion(FusionConfig.preset("tiny", mode=mode, hidden=cfg.hidden, **kw))
    for gate in fus.gates or []:
        torch.nn.init.constant_(gate.fc2.bias, alpha_logit)  # h_gate's output: alpha = sigmoid(alpha_logit)
    with torch.no_grad():
        return GuidedTransformer(tr, fus)(*x, guidance=G)    # (B, C, 20)


with torch.no_grad():
    native = tr(*x)                                          # X-VLA without guidance
selected = guided("selected")                                # G joins blocks 1 and 3 (Eq. 35)
assert torch.allclose(guided("selected-gated", -50.0), native, atol=1e-5)    # alpha -> 0: the native blocks
assert torch.allclose(guided("selected-gated", 50.0), selected, atol=1e-5)   # alpha -> 1: ungated selected
half = guided("selected-gated", 0.0, gate_form="scale")                      # Eq. 34 as written, alpha = 0.5
print("guidance moves the output by", (selected - native).abs().max().item())
print("alpha = 0.5 in Eq. 34's form moves it by", (half - selected).abs().max().item())   # LN1 cancels alpha
assert (half - selected).abs().max() < 1e-3 * (selected - native).abs().max()
