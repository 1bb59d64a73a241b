"""Teachers for the visual-thought decoder: DINOv2 ViT-B/14, CeDiRNet-convention direction maps, toy-world oracles.

  * DINOv2 ViT-B/14 (`dinov2_vitb14`, no registers), loading the official `dinov2_vitb14_pretrain.pth` strictly
    under its own key names (facts E2.1-E2.4); its normalised patch tokens are the Eq. 26 target. Without the
    weights it stops and says how to get them: it never hands out random features as "DINOv2".
  * CeDiRNet (the Eq. 27 target): `cedirnet_targets`, the analytic (sin, cos) field toward the nearest corner in
    the repo's convention (facts E1.3/E1.6); `localize_corners`, its 1-D-kernel localisation (facts E1.5);
  * Toy-world ORACLES (not DINOv2, not CeDiRNet), computed only from what those experts would see in the primary
    image: per-patch histograms of sim.py's appearance labels (object kind and cube colour, never which cube the
    instruction names) stand in for DINOv2 features; direction maps to every corner visible in the image (in the
    frame, not under another cloth layer, not hidden by the arm; never told which one the expert demonstrates)
    stand in for CeDiRNet's predictions.
Reading a real CeDiRNet's map files and caching a teacher's outputs per frame are machinery, in
machinery/teacher_files.py (`CeDiRNetMapFolder`, `TeacherCache`).

Run it:
    python experts.py keys                          # DINOv2 ViT-B/14 state-dict names and shapes (official layout)
    python experts.py dinov2 --weights PATH.pth --image IMG.png   # patch tokens of one image (needs real weights)
    python experts.py cedirnet --height 48 --width 64 --corners 10,12 50,30   # direction field + localisation
Get the DINOv2 weights (~330 MB): wget https://dl.fbaipublicfiles.com/dinov2/dinov2_vitb14/dinov2_vitb14_pretrain.pth

Dimensions: B batch; H, W image / map rows and columns; P = 14 patch; h, w = H/14, W/14 patch grid; N = h*w
tokens; D = 768 DINOv2 width; K corners; C toy segmentation classes. A point is (x, y) = (column, row) in pixel
indices, no +0.5 (CeDiRNet's convention, facts E1.3). "facts E1.3" is that section of docs/facts.md.
"""
import argparse
import math
import os
import sys

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from machinery.images import IMAGENET_MEAN, IMAGENET_STD        # the DINOv2 eval normalisation (facts E2.3)

# ------------------------------------------- DINOv2 ViT-B/14 (facts E2.1-E2.4; hub builder `dinov2_vitb14`)
DINOV2_URL = "https://dl.fbaipublicfiles.com/dinov2/dinov2_vitb14/dinov2_vitb14_pretrain.pth"


class DinoAttention(nn.Module):
    def __init__(self, dim=768, heads=12):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)                                    # rows [q; k; v] (facts E2.4)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x):                                                     # (B, T, D)
        B, T, D = x.shape
        qkv = self.qkv(x).view(B, T, 3, self.heads, D // self.heads).permute(2, 0, 3, 1, 4)  # (3, B, h, T, 64)
        y = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])            # scale 64^-0.5 (default)
        return self.proj(y.transpose(1, 2).reshape(B, T, D))


class DinoBlock(nn.Module):
    """Pre-norm block with LayerScale. ModuleDict / ParameterDict give the official names (mlp.fc1, ls1.gamma)
    without a class each; the trained gammas are loaded."""

    def __init__(self, dim=768, heads=12, mlp_ratio=4):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)                              # eps 1e-6 (facts E2.1)
        self.attn = DinoAttention(dim, heads)
        self.ls1 = nn.ParameterDict({"gamma": nn.Parameter(torch.ones(dim))})
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = nn.ModuleDict({"fc1": nn.Linear(dim, mlp_ratio * dim), "fc2": nn.Linear(mlp_ratio * dim, dim)})
        self.ls2 = nn.ParameterDict({"gamma": nn.Parameter(torch.ones(dim))})

    def forward(self, x):
        x = x + self.ls1.gamma * self.attn(self.norm1(x))
        return x + self.ls2.gamma * self.mlp.fc2(F.gelu(self.mlp.fc1(self.norm2(x))))   # exact GELU (nn.GELU)


class DinoV2ViTB14(nn.Module):
    """DINOv2 ViT-B/14 with the official state-dict names (175 tensors, 86,580,480 parameters)."""

    def __init__(self, dim=768, depth=12, heads=12, patch=14, pos_grid=37, interpolate_offset=0.1):
        super().__init__()
        self.patch, self.interpolate_offset = patch, interpolate_offset
        # parameters first, in this order: they lead the official state dict (fixtures/dinov2_vitb14_keys.txt)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, 1 + pos_grid * pos_grid, dim))  # 518/14 = 37 -> 1369 + CLS
        self.mask_token = nn.Parameter(torch.zeros(1, dim))                   # iBOT masking only; unused here
        self.patch_embed = nn.ModuleDict({"proj": nn.Conv2d(3, dim, kernel_size=patch, stride=patch)})  # 14x14, bias
        self.blocks = nn.ModuleList(DinoBlock(dim, heads) for _ in range(depth))   # block_chunks=0 naming
        self.norm = nn.LayerNorm(dim, eps=1e-6)

    def forward(self, x):
        """x (B, 3, H, W) ImageNet-normalised -> normalised patch tokens E (B, N, D), the CLS token discarded:
        DINOv2's forward_features(x)["x_norm_patchtokens"] (thesis §3.3, the Eq. 26 teacher; no registers)."""
        B, _, H, W = x.shape
        assert H % self.patch == 0 and W % self.patch == 0, f"image {H}x{W} is not a multiple of {self.patch}"
        t = self.patch_embed.proj(x).flatten(2).transpose(1, 2)               # (B, N, D), row-major tokens
        t = torch.cat([self.cls_token.expand(B, -1, -1), t], dim=1)           # (B, 1+N, D)
        pos = interpolate_pos_embed(self.pos_embed, H // self.patch, W // self.patch, self.interpolate_offset)
        t = t + pos.to(t.dtype)                                               # added before any register tokens
        for blk in self.blocks:
            t = blk(t)
        return self.norm(t)[:, 1:]                                            # (B, N, D)


def interpolate_pos_embed(pos_embed, h, w, offset=0.1):
    """pos_embed (1, 1+G*G, D) -> (1, 1+h*w, D), DINOv2's interpolate_pos_encoding (facts E2.2): bicubic, antialias
    off, and the 0.1 offset passed as a *scale factor* ((h + 0.1)/37), which fixes the sampling grid
    src = (i + 0.5)/s - 0.5. Same grid and square target: returned as is (as DINOv2 does)."""
    n = pos_embed.shape[1] - 1
    G = int(round(math.sqrt(n)))
    assert G * G == n, f"pos_embed has {n} patch positions, not a square grid"
    if h * w == n and h == w:
        return pos_embed
    D = pos_embed.shape[-1]
    grid = pos_embed[:, 1:].float().reshape(1, G, G, D).permute(0, 3, 1, 2)   # (1, D, G, G), fp32 as DINOv2
    out = F.interpolate(grid, scale_factor=((h + offset) / G, (w + offset) / G), mode="bicubic",
                        align_corners=False, antialias=False)                 # (1, D, h, w)
    assert out.shape[-2:] == (h, w), f"interpolated grid {tuple(out.shape[-2:])} != ({h}, {w})"
    out = out.permute(0, 2, 3, 1).reshape(1, h * w, D).to(pos_embed.dtype)
    return torch.cat([pos_embed[:, :1], out], dim=1)                          # (1, 1+h*w, D)


def load_dinov2(path, device="cpu", dtype=torch.float32):
    """Build DinoV2ViTB14 and load `dinov2_vitb14_pretrain.pth` strictly (torch.load weights_only=True)."""
    if path is None or not os.path.isfile(path):
        raise FileNotFoundError(f"DINOv2 weights not found at {path!r}: download the official ViT-B/14 checkpoint "
                                f"with `wget {DINOV2_URL}` and pass its path (distill.py --dino-weights, experts.py "
                                f"--weights); without it, use the toy-world oracle (distill.py --teacher oracle-dino).")
    sd = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(sd, dict) and "model" in sd and "pos_embed" not in sd:
        sd = sd["model"]                                                      # tolerate {"model": state_dict}
    with torch.device("meta"):                  # no 86M-parameter random init: every tensor comes from the file
        model = DinoV2ViTB14()
    want = model.state_dict()
    missing, extra = [k for k in want if k not in sd], [k for k in sd if k not in want]
    if missing or extra:
        raise ValueError(f"{path!r} is not a plain dinov2_vitb14 state dict: missing {missing[:5]}, unexpected "
                         f"{extra[:5]}; use the non-register checkpoint {DINOV2_URL}")
    if bad := [k for k, v in want.items() if tuple(sd[k].shape) != tuple(v.shape)]:
        raise ValueError(f"{path!r}: tensor shapes differ from ViT-B/14, e.g. {bad[0]} is {tuple(sd[bad[0]].shape)}, "
                         f"expected {tuple(want[bad[0]].shape)}")
    model.load_state_dict({k: sd[k].float() for k in want}, strict=True, assign=True)
    return model.to(device=device, dtype=dtype).eval().requires_grad_(False)


def dinov2_preprocess(images, size=224, mode="resize"):
    """uint8 (..., H, W, 3) array/tensor -> float (..., 3, size, size), ImageNet-normalised (facts E2.3).

    mode="resize" (default): the whole frame bicubic-resized to size x size, the same view X-VLA's primary camera
    gets, so DINOv2 patch (r, c) covers the same image region as the policy's image token (r, c).
    mode="center_crop": DINOv2's own eval transform, Resize(shorter side 256/224*size) then CenterCrop(size)."""
    x = torch.as_tensor(np.asarray(images)) if not torch.is_tensor(images) else images
    if x.dtype != torch.uint8 or x.shape[-1] != 3:
        raise ValueError(f"images must be uint8 (..., H, W, 3), got {x.dtype} {tuple(x.shape)}")
    if size % 14:
        raise ValueError(f"size {size} is not a multiple of DINOv2's patch size 14")
    lead = x.shape[:-3]
    x = x.reshape(-1, *x.shape[-3:]).permute(0, 3, 1, 2).float() / 255.0     # (B, 3, H, W) in [0, 1]
    if mode == "resize":
        x = F.interpolate(x, size=(size, size), mode="bicubic", align_corners=False, antialias=True)
    elif mode == "center_crop":
        H, W = x.shape[-2:]
        short = round(size * 256 / 224)
        nh, nw = (short, max(short, round(W * short / H))) if H <= W else (max(short, round(H * short / W)), short)
        x = F.interpolate(x, size=(nh, nw), mode="bicubic", align_corners=False, antialias=True)
        x = x[..., (nh - size) // 2:(nh - size) // 2 + size, (nw - size) // 2:(nw - size) // 2 + size]
    else:
        raise ValueError(f"unknown preprocessing mode {mode!r}; use 'resize' or 'center_crop'")
    x = (x.clamp(0, 1) - torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)) / torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    return x.reshape(*lead, 3, size, size)


class DinoV2Teacher:
    """Callable teacher: uint8 frames (B, H, W, 3) -> normalised patch tokens (B, (size/14)^2, 768) float32 numpy."""

    def __init__(self, weights_path, device="cpu", size=224, mode="resize"):
        self.model = load_dinov2(weights_path, device)
        self.device, self.size, self.mode = device, size, mode

    @torch.no_grad()
    def __call__(self, frames):
        x = dinov2_preprocess(frames, self.size, self.mode).to(self.device)
        return self.model(x).float().cpu().numpy()


def state_dict_lines(module):
    return [f"{k} [{', '.join(str(d) for d in v.shape)}]" for k, v in module.state_dict().items()]


# ------------------------------------------- CeDiRNet direction targets and localisation (facts E1.3, E1.5, E1.6)

def cedirnet_targets(corners, height, width, ignore_px=3):
    """Direction field toward the nearest corner in CeDiRNet's convention (facts E1.6).

    corners: (K, 2) pixel positions (x = column, y = row; floats allowed) in THIS map's pixel frame.
    Returns (target float32 (2, H, W) = (sin, cos), valid bool (H, W)):
        sin = (cx - x)/R, cos = (cy - y)/R for the nearest corner (Voronoi), R = 0 -> (0, 1);
        valid False inside each corner's ignore box |dx| < 3 and |dy| < 3 (5x5 pixels at integer corners).
    No visible corner: target all (0, 0) and valid all True (the repo's "no direction" label)."""
    if height <= 0 or width <= 0:
        raise ValueError(f"map size {height}x{width} must be positive")
    c = np.asarray(corners, dtype=np.float64).reshape(-1, 2) if corners is not None else np.zeros((0, 2))
    x, y = c[:, 0], c[:, 1]          # off-image (NaN fails every test) removed; the repo's (0, 0) means "no center"
    c = c[(x >= 0) & (x < width) & (y >= 0) & (y < height) & ((x > 0) | (y > 0))]
    if len(c) == 0:
        return np.zeros((2, height, width), np.float32), np.ones((height, width), bool)
    yy, xx = np.mgrid[0:height, 0:width].astype(np.float64)                  # integer pixel coords, no +0.5
    d2 = (c[None, None, :, 0] - xx[..., None]) ** 2 + (c[None, None, :, 1] - yy[..., None]) ** 2   # (H, W, K)
    k = d2.argmin(-1)                                                         # Voronoi: nearest corner
    dx, dy = c[k, 0] - xx, c[k, 1] - yy                                       # (H, W)
    R = np.hypot(dx, dy)
    sin, cos = dx / np.maximum(R, 1e-12), np.where(R > 0, dy / np.maximum(R, 1e-12), 1.0)  # R = 0: atan2 0 -> (0, 1)
    # ignore box of every corner (the repo masks around each center, not only the assigned one)
    near = (np.abs(c[:, 0] - xx[..., None]) < ignore_px) & (np.abs(c[:, 1] - yy[..., None]) < ignore_px)  # (H, W, K)
    return np.stack([sin, cos]).astype(np.float32), ~near.any(-1)


def localize_corners(field, widths=(3, 9, 15, 21, 31, 51, 65), threshold=0.1, min_distance=5, smooth_sigma=None):
    """Hand-crafted CeDiRNet localisation (facts E1.5). field (2, H, W) = (sin, cos), numpy or torch.

    Per width w: k = [+1]*(w//2) + [0] + [-1]*(w//2), divided by w-1; response = rows-conv(cos, k) +
    cols-conv(sin, k) (cross-correlation: pixels above/left weigh +1). Max over widths, ReLU, optional Gaussian
    smoothing, local maxima in a (2*min_distance+1)^2 window above `threshold`. A perfect field scores 2.0 at a
    corner. Returns (K, 3) float32 rows (x, y, score), highest score first."""
    f = torch.as_tensor(field).float()
    assert f.dim() == 3 and f.shape[0] >= 2, f"field must be (2, H, W), got {tuple(f.shape)}"
    S, C = f[0][None, None], f[1][None, None]                                 # (1, 1, H, W)
    resp = torch.zeros_like(C)                             # the max over widths starts at 0: that is the ReLU
    for w in widths:
        half = w // 2
        k = torch.cat([torch.ones(half), torch.zeros(1), -torch.ones(half)]) / (w - 1)   # (w,)
        r = F.conv2d(C, k.view(1, 1, w, 1), padding=(half, 0)) + F.conv2d(S, k.view(1, 1, 1, w), padding=(0, half))
        resp = torch.maximum(resp, r)                                         # merge scales by max
    if smooth_sigma:
        ks = 2 * math.ceil(3 * smooth_sigma) + 1
        g = torch.exp(-0.5 * ((torch.arange(ks) - ks // 2) / smooth_sigma) ** 2)
        g = g / g.sum()
        resp = F.conv2d(F.conv2d(resp, g.view(1, 1, ks, 1), padding=(ks // 2, 0)), g.view(1, 1, 1, ks),
                        padding=(0, ks // 2))
    peak = (resp == F.max_pool2d(resp, 2 * min_distance + 1, stride=1, padding=min_distance)) & (resp > threshold)
    ys, xs = torch.nonzero(peak[0, 0], as_tuple=True)
    rows = torch.stack([xs.float(), ys.float(), resp[0, 0, ys, xs]], 1)     # (K, 3)
    return rows[torch.argsort(rows[:, 2], descending=True)].numpy().astype(np.float32)


# ------------------------------------------- Toy-world ORACLES (what the primary image shows; not DINOv2 / CeDiRNet)

def oracle_semantic_patch_features(segmentation, grid, num_classes, dim=None, seed=0):
    """Per-patch class histograms of a segmentation map: (H, W) int -> (h*w, num_classes) float32, row-major
    patches, each row summing to 1. With dim: a fixed random projection (seeded, N(0, 1/num_classes) entries) to
    (h*w, dim), a stand-in for D_DINO-wide features. An ORACLE for the Eq. 26 alignment in the toy world."""
    seg = np.asarray(segmentation)
    if seg.ndim != 2:
        raise ValueError(f"segmentation must be (H, W) int, got shape {seg.shape}")
    if seg.min() < 0 or seg.max() >= num_classes:
        raise ValueError(f"segmentation labels span [{seg.min()}, {seg.max()}] but num_classes is {num_classes}")
    gh, gw = (grid, grid) if np.isscalar(grid) else tuple(grid)
    H, W = seg.shape
    rows, cols = (np.arange(H) * gh) // H, (np.arange(W) * gw) // W           # patch row / column of each pixel
    cell = rows[:, None] * gw + cols[None, :]                                 # (H, W) patch index
    hist = np.zeros((gh * gw, num_classes), np.float64)
    np.add.at(hist, (cell.ravel(), seg.ravel().astype(np.int64)), 1.0)
    hist /= hist.sum(1, keepdims=True)
    if dim is None:
        return hist.astype(np.float32)
    P = np.random.default_rng(seed).standard_normal((num_classes, dim)) / math.sqrt(num_classes)
    return (hist @ P).astype(np.float32)                                      # (h*w, dim)


def oracle_direction_targets(corners, height, width, src_hw=None, ignore_px=3):
    """ORACLE CeDiRNet-style target from the simulator's exact corner annotations (x, y pixels of an src_hw
    image, default the map's own size): cedirnet_targets on the (height, width) map. Returns (target, valid)."""
    c = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
    if src_hw is not None and tuple(src_hw) != (height, width):               # pixel-centre aligned resize
        c = (c + 0.5) * np.array([width / src_hw[1], height / src_hw[0]]) - 0.5
    return cedirnet_targets(c, height, width, ignore_px)


# ------------------------------------------- CLI

def _main(argv=None):
    ap = argparse.ArgumentParser(description="Expert teachers: DINOv2 ViT-B/14 and CeDiRNet direction maps.")
    sub = ap.add_subparsers(dest="cmd", required=True)
    sub.add_parser("keys", help="print the DINOv2 ViT-B/14 state dict (official names), one 'key [shape]' a line")
    d = sub.add_parser("dinov2", help="patch tokens of one image with the real weights")
    d.add_argument("--weights", default="dinov2_vitb14_pretrain.pth", help=f"official checkpoint ({DINOV2_URL})")
    d.add_argument("--image", required=True, help="an RGB image file")
    d.add_argument("--size", type=int, default=224, help="input side; 224 gives the thesis's 16x16 = 256 tokens")
    c = sub.add_parser("cedirnet", help="analytic direction field for given corners, then localise them back")
    c.add_argument("--height", type=int, default=48)
    c.add_argument("--width", type=int, default=64)
    c.add_argument("--corners", nargs="+", default=["10,12", "50,30"], help="x,y pixel pairs")
    args = ap.parse_args(argv)
    try:
        if args.cmd == "keys":
            with torch.device("meta"):                                        # no memory, no init cost
                m = DinoV2ViTB14()
            print("\n".join(state_dict_lines(m)))
            sd = m.state_dict()
            print(f"# {len(sd)} tensors, {sum(v.numel() for v in sd.values()):,} parameters", file=sys.stderr)
        elif args.cmd == "dinov2":
            from PIL import Image
            E = DinoV2Teacher(args.weights, size=args.size)(np.asarray(Image.open(args.image).convert("RGB"))[None])
            print(f"patch tokens {E.shape}, mean {E.mean():.4f}, std {E.std():.4f}")
        elif args.cmd == "cedirnet":
            try:
                corners = [(float(x), float(y)) for x, y in (c.split(",") for c in args.corners)]
            except ValueError:
                raise ValueError(f"--corners {' '.join(args.corners)!r}: give x,y pixel pairs such as 10,12 50,30")
            target, valid = cedirnet_targets(corners, args.height, args.width)
            print(f"target {target.shape} {target.dtype}, ignored pixels {(~valid).sum()}")
            for x, y, sc in localize_corners(target):
                print(f"corner at x={x:.0f} y={y:.0f} score {sc:.3f}")
    except (OSError, ValueError) as e:                       # missing weights / image, bad values: one line, exit 2
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    from machinery.cli_guard import cli
    sys.exit(cli(_main, "experts.py"))
