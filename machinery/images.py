"""Machinery, not the thesis: camera frames -> model inputs, as X-VLA's image processor does it: each view squashed
to size x size (torch's antialiased bicubic: close to, but not bit-equal with, PIL's BICUBIC), then the ImageNet
normalisation."""
import torch
import torch.nn.functional as F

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
