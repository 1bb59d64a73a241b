"""Exercise 2: Two samplers (§2, Eq. 4; `sample_x0`, `sample_euler`).

Given the exact answer, both samplers find it:

Then: with many chunks possible from one image, a trained network predicts an average. Replace `a` in the oracles by
the mean of two chunks and compare what the two samplers return; why does X-VLA re-use the same eps at every step?

Run it from any folder: python exercises/02_two_samplers.py
"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))   # the repository root

import torch
from model import sample_x0, sample_euler
a, eps = torch.randn(2, 30, 20), torch.randn(2, 30, 20)
x0_oracle = lambda x_t, t: a                                 # a perfect x0 network for one data point
v_oracle = lambda x_t, t: (a - x_t) / t.view(-1, 1, 1)      # its velocity: x_t moves straight towards a
assert torch.allclose(sample_x0(x0_oracle, eps, steps=10), a)
for K in (1, 2, 10):                                         # Euler is exact on a straight path, for any K
    assert torch.allclose(sample_euler(v_oracle, eps, steps=K), a, atol=1e-5)
