"""Exercise 3: The expert signal is a field (§3.3, Eq. 27; `experts.py`).

CeDiRNet's target points every pixel toward its nearest cloth corner; a fixed convolution turns the field back into
corners:

Then: add Gaussian noise to `Y` (a decoder's reconstruction is never exact) and count what `localize_corners`
returns; which of its knobs (`threshold`, `smooth_sigma`) keeps the two corners and drops the false ones?

Run it from any folder: python exercises/03_cedirnet_field.py
"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))   # the repository root

import numpy as np
from experts import cedirnet_targets, localize_corners
corners = np.array([[12.0, 10.0], [50.0, 40.0]])              # two cloth corners (x = column, y = row) in pixels
Y, valid = cedirnet_targets(corners, height=64, width=64)     # Y* (2, H, W) = (sin, cos) toward the nearest corner
print(Y[:, 10, 2], Y[:, 30, 50])                              # left of corner 1: (1, 0); above corner 2: (0, 1)
assert np.allclose(Y[:, 10, 2], [1, 0]) and np.allclose(Y[:, 30, 50], [0, 1])
found = localize_corners(Y)                                   # CeDiRNet's fixed convolution: (x, y, score) rows
print(found[:3])
assert np.allclose(sorted(found[:2, :2].tolist()), corners, atol=1)   # the two corners come back, to a pixel
