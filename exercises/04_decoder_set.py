"""Exercise 4: The decoder reads Z as a set (§3, Eq. 17–23; `decoder.py`).

Learned queries cross-attend to X-VLA's tokens; nothing in the decoder encodes their order:

Then: where does the spatial layout the CeDiRNet head reconstructs come from? (Look at `FlorenceVLM` in model.py.)
Change `grid` in the `cedirnet-tiny` preset and follow the shapes.

Run it from any folder: python exercises/04_decoder_set.py
"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))   # the repository root

import torch
from decoder import DecoderConfig, VisualThoughtDecoder
torch.manual_seed(0)
dec = VisualThoughtDecoder(DecoderConfig.preset("cedirnet-tiny", d_z=64)).eval()
Z = torch.randn(2, 67, 64)                                   # VLM tokens (B, N_z, D_z): 17 image + 50 text, tiny
with torch.no_grad():
    T = dec(Z)                                               # visual-thought tokens (B, M, D_T), Eq. 17
    T_shuffled = dec(Z[:, torch.randperm(67)])               # the same tokens of Z, in another order
    Y_hat = dec.predict(T, out_hw=(64, 64))                  # the (sin, cos) direction map, Eq. 23
print(tuple(T.shape), tuple(Y_hat.shape))
assert torch.allclose(T, T_shuffled, atol=1e-5)              # Z is read as a set: order carries nothing
