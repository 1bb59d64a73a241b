"""Machinery, not the thesis: the PNG drawing behind distill.py's Figures 8 and 9 (pillow only) -- a shared PCA
to RGB, a diverging colour map, nearest-neighbour panels, a titled grid sheet written atomically, corner marks.

distill.py's figure8 / figure9 say what each figure shows; these helpers only draw it.
"""
import io

import numpy as np
import torch

from machinery.files import write_atomic


def pca_rgb(groups):
    """One shared 3-component PCA over all token sets (list of (M, D)), each mapped to RGB in [0, 1] with the same
    per-component 1st/99th-percentile range, so equal colours mean equal features across teacher and student."""
    X = torch.cat([torch.as_tensor(g).float() for g in groups])                       # (sum M, D)
    mu = X.mean(0, keepdim=True)
    _, _, Vh = torch.linalg.svd(X - mu, full_matrices=False)
    proj = (X - mu) @ Vh[:3].T                                                         # (sum M, <= 3)
    if proj.shape[1] < 3:
        proj = torch.cat([proj, torch.zeros(len(proj), 3 - proj.shape[1])], 1)
    lo, hi = torch.quantile(proj, 0.01, dim=0), torch.quantile(proj, 0.99, dim=0)
    rgb = ((proj - lo) / (hi - lo).clamp_min(1e-8)).clamp(0, 1).numpy()
    ends = np.cumsum([len(g) for g in groups])
    return [rgb[e - len(g):e] for g, e in zip(groups, ends)]


def diverging(v):
    """[-1, 1] -> RGB uint8: blue (-1), white (0), red (+1)."""
    v = np.clip(np.asarray(v, np.float32), -1, 1)[..., None]
    blue, white, red = np.array([40, 80, 220]), np.array([255, 255, 255]), np.array([220, 40, 40])
    return np.where(v >= 0, white + v * (red - white), white + (-v) * (blue - white)).astype(np.uint8)


def panel(arr, size):
    """An (H, W, 3) uint8 array as a size x size pillow image (nearest neighbour: tokens stay square)."""
    from PIL import Image
    return Image.fromarray(np.asarray(arr, np.uint8)).resize((size, size), Image.NEAREST)


def grid_png(rows, titles, path, size=128):
    """Rows of equal panels under one line of column titles, written to `path` as a PNG (atomically)."""
    from PIL import Image, ImageDraw
    pad, head = 4, 16
    sheet = Image.new("RGB", (len(titles) * (size + pad) + pad, head + len(rows) * (size + pad) + pad), (255,) * 3)
    d = ImageDraw.Draw(sheet)
    for j, t in enumerate(titles):
        d.text((pad + j * (size + pad), 2), t, fill=(0, 0, 0))
    for i, row in enumerate(rows):
        for j, im in enumerate(row):
            sheet.paste(im, (pad + j * (size + pad), head + pad + i * (size + pad)))
    buf = io.BytesIO()
    sheet.save(buf, format="PNG")
    write_atomic(path, buf.getvalue())


def mark(im, pts, src_hw, colour):
    """A small cross on `im` at each (x, y, score) point given in a src_hw (H, W) map's pixels."""
    from PIL import ImageDraw
    d = ImageDraw.Draw(im)
    sy, sx = im.size[1] / src_hw[0], im.size[0] / src_hw[1]
    for x, y, _ in pts:
        cx, cy = (x + 0.5) * sx, (y + 0.5) * sy
        d.line([(cx - 4, cy), (cx + 4, cy)], fill=colour, width=2)
        d.line([(cx, cy - 4), (cx, cy + 4)], fill=colour, width=2)
    return im
