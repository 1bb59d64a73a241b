"""Exercise 1: One prediction, two readings (§2, Eq. 2–4; `model.py` "Flow matching").

X-VLA's network predicts the clean chunk; the thesis writes the velocity form. They are the same output read two
ways (the code below):

Then: the x0 MSE is the velocity MSE weighted by t². Which noise levels does X-VLA's loss weigh least? Read
`flow_matching_loss` and say why the gripper target stays the clean chunk in both forms.

Run it from any folder: python exercises/01_flow_readings.py
"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))   # the repository root

import torch
from model import stratified_t
a, eps = torch.randn(4, 30, 20), torch.randn(4, 30, 20)      # a data chunk A and its noise A^0 (B, C, 20)
t = torch.tensor([0.1, 0.4, 0.7, 1.0]).view(4, 1, 1)         # X-VLA time: t = 1 - lambda, t = 1 is pure noise
x_t = t * eps + (1 - t) * a                                  # Eq. 2
v_hat = torch.randn_like(a)                                  # any velocity prediction (Eq. 3's target: a - eps)
a_hat = x_t + t * v_hat                                      # the same prediction read as a clean chunk (x0 form)
assert torch.allclose(a_hat - a, t * (v_hat - (a - eps)), atol=1e-5)   # x0 error = t * velocity error
print(stratified_t(8, u=torch.tensor([0.3])))               # training times: evenly spaced, one random offset
