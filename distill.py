"""distill.py -- expert-aligned visual-thought distillation on a frozen X-VLA (thesis §7.2, §8.2; Eq. 17-27, 38).

The X-VLA backbone is loaded and frozen; its vision-language tokens Z (Eq. 11) are computed for every frame and a
visual-thought decoder (+ head) is trained to reproduce an expert teacher: L_total = L_guide (Eq. 38), with
L_guide = sum_k lambda_k D_k (Eq. 25) when several teachers are given. Reports train / val loss like Tables 9-10,
draws Figure 8 (input, teacher tokens, decoded tokens in one shared 3-component PCA) and Figure 9 (target vs
predicted sin / cos maps with the corners localised from each), and saves the decoders under `decoder.<name>.`
next to the (unchanged) X-VLA weights, so `train.py --init OUT` continues from it.

Teachers (--teacher, comma-separated for Eq. 25):
    oracle-dino       toy world: per-patch class histograms of the simulator's segmentation, fixed random projection
                      to D_T (experts.oracle_semantic_patch_features) -- an ORACLE, not DINOv2
    oracle-cedirnet   toy world: exact (sin, cos) maps toward the annotated cloth corners (CeDiRNet convention)
    dino              DINOv2 ViT-B/14 with the official weights (--dino-weights dinov2_vitb14_pretrain.pth)
    cedirnet          maps a real CeDiRNet produced, one file per frame (--cedirnet-maps DIR, experts.py format:
                      DIR/{episode_index:06d}_{frame_index:06d}.npy, frame_index = the recorded frame's index)

Run it:
    # fresh clone, toy world, tiny preset, CPU (about a minute): a tiny random-init X-VLA unless --init is given
    python distill.py --teacher oracle-cedirnet --task cloth-corner-fold --out runs/distill_ced
    python distill.py --teacher oracle-dino,oracle-cedirnet --data data_cache/ccf --init runs/base --out runs/dist
    # the thesis's runs (§7.2): DINOv2 4 layers / D_T 768 / FFN 8x, 3K steps; CeDiRNet 1 layer / 32x32, 2.5K steps
    python distill.py --preset thesis --teacher dino --dino-weights dinov2_vitb14_pretrain.pth \\
        --init CKPT_OF_TASK_BASELINE --data LEROBOT_DIR --out runs/dino_distill
    python distill.py --preset thesis --teacher cedirnet --cedirnet-maps MAPS_DIR --init CLOTH_BASELINE \\
        --data LEROBOT_DIR --out runs/ced_distill
    torchrun --standalone --nproc_per_node=8 distill.py --preset thesis ...   (--batch-size is the GLOBAL batch)
    add --resume to continue an interrupted run from OUT/train_state.pt

Outputs in --out: model.safetensors (`model.` hub-layout X-VLA, frozen and unchanged; `decoder.<name>.` decoders),
config.json (the init checkpoint's config + "decoders" + "distill"), train_state.pt (resume), metrics.csv,
results.json / results.md (Table 9/10 rows), fig8_dino.png, fig9_cedirnet.png.

Dimension legend: B batch, N_z VLM tokens, D_z VLM width, M decoder tokens (H_g x W_g), D_T token width,
H x W teacher map size (the render size of the annotations, or the CeDiRNet map size), S model image size.

Choices where the thesis is silent (flagged): AdamW with the X-VLA/LeRobot betas (0.9, 0.99), no weight decay,
grad-norm clip 10 and a constant lr (§7.2 gives one number); lambda_k = 1; validation on held-out episodes (data.py
split); the decoder cross-attends to all of Z, text padding included (as X-VLA's own action transformer does);
the hand-crafted localiser's threshold for predicted maps is 1.0 (half the perfect-field score of 2.0).
Under DDP the logged train loss is rank 0's share of the batch, and every rank runs the same validation batches
(exact, not sharded); the data order after --resume is reseeded from the step (not bit-identical to an
uninterrupted run).

Citations: bare "§7.2", "Eq. 25", "Table 9" are the thesis's; "facts E1.5" is that section of docs/facts.md.
"""
import argparse
from contextlib import nullcontext
import csv
import json
import os
import sys
import time
from dataclasses import dataclass, asdict, replace

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel as DDP
from torch.utils.data import DataLoader, DistributedSampler

from model import XVLA, XVLAConfig, save_checkpoint, load_checkpoint, WordTokenizer, BartTokenizer
from decoder import DecoderConfig, VisualThoughtDecoder, feature_alignment_loss, dense_reconstruction_loss, guide_loss
import experts

TEACHERS = ("oracle-dino", "oracle-cedirnet", "dino", "cedirnet")
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


# ----------------------------------------------------------------------------------------------------------
# Config and presets (§7.2)
# ----------------------------------------------------------------------------------------------------------

@dataclass
class DistillConfig:
    steps: int = 3000             # §7.2: DINOv2 3K, CeDiRNet 2.5K
    batch_size: int = 64          # §7.2: batch 64 (GLOBAL: all ranks together)
    lr: float = 1e-3              # §7.2: 1e-3
    betas: tuple = (0.9, 0.99)    # X-VLA/LeRobot AdamW (the thesis trains with LeRobot); not in the thesis
    weight_decay: float = 0.0
    grad_clip: float = 10.0
    log_every: int = 50
    val_every: int = 500
    save_every: int = 500
    val_batches: int = 50
    seed: int = 1337

    @staticmethod
    def preset(name, teachers=()):
        if name == "thesis":
            steps = 2500 if set(teachers) <= {"cedirnet", "oracle-cedirnet"} else 3000
            return DistillConfig(steps=steps)
        if name == "tiny":   # toy world on one CPU core in ~20 s; larger lr for a small fresh decoder (our choice)
            return DistillConfig(steps=300, batch_size=8, lr=3e-3, log_every=25, val_every=100, save_every=100,
                                 val_batches=8)
        raise ValueError(f"unknown distill preset {name!r}; use 'tiny' or 'thesis'")


def decoder_for(teacher, preset, d_z):
    """Decoder name and config per teacher: `dino` / `cedirnet` names (train.py's `decoder.<name>.` prefix)."""
    name = "dino" if teacher in ("dino", "oracle-dino") else "cedirnet"
    if teacher == "dino" or preset == "thesis":
        cfg = DecoderConfig.preset(name, d_z=d_z)           # real DINOv2: M = 256, D_T = 768 whatever the backbone
    else:
        cfg = DecoderConfig.preset(name + "-tiny", d_z=d_z)
    return name, cfg


# ----------------------------------------------------------------------------------------------------------
# Teachers: targets Y* for a batch, cached once per frame
# ----------------------------------------------------------------------------------------------------------

def to_uint8(images):
    """ImageNet-normalised (B, 3, S, S) -> uint8 (B, S, S, 3)."""
    mean = torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(1, 3, 1, 1)
    x = (images.detach().float().cpu() * std + mean).clamp(0, 1)
    return (x * 255).round().to(torch.uint8).permute(0, 2, 3, 1)


class Targets:
    """teacher name -> (Y (B, ...), valid (B, H, W) or None) for a batch; each frame computed once (TeacherCache)."""

    def __init__(self, teachers, decoders, args):
        self.teachers, self.decoders, self.num_classes = teachers, decoders, args.num_classes
        # memory cache at toy scale; at the thesis's scale (DINOv2: 256 x 768 floats a frame) only on disk if asked
        self.cache = experts.TeacherCache(args.teacher_cache, memory=args.preset == "tiny")
        self.dino = experts.DinoV2Teacher(args.dino_weights, device=args.teacher_device or args.device) \
            if "dino" in teachers else None
        if "cedirnet" in teachers and args.cedirnet_maps is None:
            raise SystemExit("--teacher cedirnet needs --cedirnet-maps DIR (one CeDiRNet map per frame); "
                             "use --teacher oracle-cedirnet for the toy world's exact corner annotations")
        self.maps = experts.CeDiRNetMapFolder(args.cedirnet_maps) if "cedirnet" in teachers else None

    def __call__(self, batch):
        ep, fr = batch["episode_index"].tolist(), batch["frame_index"].tolist()
        keys = [f"ep{e:06d}_fr{f:06d}" for e, f in zip(ep, fr)]
        out = {}
        for teacher in self.teachers:
            name, dec = self.decoders[teacher]
            if teacher == "oracle-cedirnet":
                if "corners_px" not in batch:
                    raise SystemExit("--teacher oracle-cedirnet needs a toy dataset with corner annotations "
                                     "(batch['corners_px']); this dataset has none")
                H, W = batch["segmentation"].shape[-2:] if "segmentation" in batch else batch["images"].shape[-2:]
                pairs = [self.cache.get("ced_" + k, experts.oracle_direction_targets,
                                        batch["corners_px"][i].numpy(), int(H), int(W)) for i, k in enumerate(keys)]
                Y = torch.stack([torch.from_numpy(p[0]) for p in pairs])                     # (B, 2, H, W)
                V = torch.stack([torch.from_numpy(p[1]) for p in pairs])                     # (B, H, W)
            elif teacher == "cedirnet":
                Y = torch.stack([torch.from_numpy(self.cache.get("cedmap_" + k, self.maps, ep[i], fr[i]))
                                 for i, k in enumerate(keys)])                              # (B, 2, H, W)
                V = None                                                                    # dense teacher
            elif teacher == "oracle-dino":
                if "segmentation" not in batch:
                    raise SystemExit("--teacher oracle-dino needs a toy dataset with segmentation annotations")
                Y = torch.stack([torch.from_numpy(self.cache.get(
                    "dino_" + k, experts.oracle_semantic_patch_features, batch["segmentation"][i].numpy(),
                    tuple(dec.grid), self.num_classes, dec.d_t)) for i, k in enumerate(keys)])  # (B, M, D_T)
                V = None
            else:                                                                           # real DINOv2
                got = [self.cache.peek("dinov2_" + k) for k in keys]
                todo = [i for i, v in enumerate(got) if v is None]
                if todo:                                                                    # one batched forward
                    frames = to_uint8(batch["images"][todo, 0])                             # primary view (n,S,S,3)
                    for i, E in zip(todo, self.dino(frames)):
                        got[i] = self.cache.put("dinov2_" + keys[i], E)
                Y = torch.stack([torch.from_numpy(np.asarray(v)) for v in got])              # (B, N_DINO, 768)
                V = None
            out[teacher] = (Y, V)
        return out


# ----------------------------------------------------------------------------------------------------------
# Figures 8 and 9 (PNG with pillow only)
# ----------------------------------------------------------------------------------------------------------

def pca_rgb(groups):
    """One shared 3-component PCA over all token sets (list of (M, D)), each mapped to RGB in [0, 1] with the same
    per-component 1st/99th-percentile range, so equal colours mean equal features across teacher and student."""
    X = torch.cat([torch.as_tensor(g).float() for g in groups])                       # (sum M, D)
    mu = X.mean(0, keepdim=True)
    _, _, Vh = torch.linalg.svd(X - mu, full_matrices=False)
    P = Vh[:3].T                                                                       # (D, 3)
    proj = (X - mu) @ P
    if proj.shape[1] < 3:
        proj = torch.cat([proj, torch.zeros(len(proj), 3 - proj.shape[1])], 1)
    lo, hi = torch.quantile(proj, 0.01, dim=0), torch.quantile(proj, 0.99, dim=0)
    rgb = ((proj - lo) / (hi - lo).clamp_min(1e-8)).clamp(0, 1)
    out, i = [], 0
    for g in groups:
        out.append(rgb[i:i + len(g)].numpy())
        i += len(g)
    return out


def diverging(v):
    """[-1, 1] -> RGB uint8: blue (-1), white (0), red (+1)."""
    v = np.clip(np.asarray(v, np.float32), -1, 1)[..., None]
    blue, white, red = np.array([40, 80, 220]), np.array([255, 255, 255]), np.array([220, 40, 40])
    rgb = np.where(v >= 0, white + v * (red - white), white + (-v) * (blue - white))
    return rgb.astype(np.uint8)


def _panel(arr, size):
    from PIL import Image
    return Image.fromarray(np.asarray(arr, np.uint8)).resize((size, size), Image.NEAREST)


def _grid_png(rows, titles, path, size=128):
    from PIL import Image, ImageDraw
    pad, head = 4, 16
    W = len(titles) * (size + pad) + pad
    H = head + len(rows) * (size + pad) + pad
    sheet = Image.new("RGB", (W, H), (255, 255, 255))
    d = ImageDraw.Draw(sheet)
    for j, t in enumerate(titles):
        d.text((pad + j * (size + pad), 2), t, fill=(0, 0, 0))
    for i, row in enumerate(rows):
        for j, im in enumerate(row):
            sheet.paste(im, (pad + j * (size + pad), head + pad + i * (size + pad)))
    tmp = path + ".tmp.png"
    sheet.save(tmp)
    os.replace(tmp, path)


def figure8(images_u8, E, E_hat, grid, path, size=128):
    """Figure 8 style: input | teacher tokens | decoded tokens, all tokens in one shared PCA -> RGB."""
    gh, gw = grid
    n = len(E)
    colours = pca_rgb([e for e in E] + [e for e in E_hat])
    rows = []
    for i in range(n):
        t = (colours[i].reshape(gh, gw, 3) * 255).astype(np.uint8)
        s = (colours[n + i].reshape(gh, gw, 3) * 255).astype(np.uint8)
        rows.append([_panel(images_u8[i], size), _panel(t, size), _panel(s, size)])
    _grid_png(rows, ["input", "teacher tokens (PCA)", "decoded tokens (PCA)"], path, size)


def _mark(im, pts, src_hw, colour):
    from PIL import ImageDraw
    d = ImageDraw.Draw(im)
    sy, sx = im.size[1] / src_hw[0], im.size[0] / src_hw[1]
    for x, y, _ in pts:
        cx, cy = (x + 0.5) * sx, (y + 0.5) * sy
        d.line([(cx - 4, cy), (cx + 4, cy)], fill=colour, width=2)
        d.line([(cx, cy - 4), (cx, cy + 4)], fill=colour, width=2)
    return im


def figure9(images_u8, Y, Y_hat, path, size=128, threshold=1.0):
    """Figure 9 style: input | target sin | target cos | predicted sin | predicted cos, with corners localised by
    the hand-crafted CeDiRNet localiser (facts E1.5): target's in green, prediction's in yellow."""
    rows = []
    for i in range(len(Y)):
        hw = Y[i].shape[-2:]
        widths = tuple(w for w in (3, 9, 15, 21, 31, 51, 65) if w <= max(hw))  # facts E1.6: kernels <= map size
        c_t = experts.localize_corners(Y[i], widths=widths, threshold=threshold)
        c_p = experts.localize_corners(Y_hat[i], widths=widths, threshold=threshold)
        inp = _mark(_mark(_panel(images_u8[i], size), c_t, hw, (0, 200, 0)), c_p, hw, (255, 210, 0))
        panels = [inp]
        for arr, pts in ((Y[i][0], c_t), (Y[i][1], c_t), (Y_hat[i][0], c_p), (Y_hat[i][1], c_p)):
            panels.append(_mark(_panel(diverging(arr), size), pts, hw, (0, 0, 0)))
        rows.append(panels)
    _grid_png(rows, ["input + corners", "target sin", "target cos", "pred sin", "pred cos"], path, size)


# ----------------------------------------------------------------------------------------------------------
# Setup helpers
# ----------------------------------------------------------------------------------------------------------

def setup_ddp(device_arg):
    """nanoGPT pattern: torchrun sets RANK / LOCAL_RANK / WORLD_SIZE; otherwise one process."""
    if int(os.environ.get("RANK", -1)) == -1:
        return False, 0, 1, torch.device(device_arg)
    backend = "nccl" if torch.cuda.is_available() else "gloo"
    dist.init_process_group(backend=backend)
    rank, local, world = int(os.environ["RANK"]), int(os.environ["LOCAL_RANK"]), int(os.environ["WORLD_SIZE"])
    device = torch.device(f"cuda:{local}") if torch.cuda.is_available() else torch.device("cpu")
    if device.type == "cuda":
        torch.cuda.set_device(device)
    return True, rank, world, device


def load_backbone(args, device):
    """A frozen X-VLA: --init checkpoint folder, or a tiny random-init one for toy runs."""
    if args.init:
        xvla, init_config = XVLA.from_pretrained(args.init, device=device)
    elif args.resume and os.path.isfile(os.path.join(args.out, "model.safetensors")):
        xvla, init_config = XVLA.from_pretrained(args.out, device=device)     # the run's own (frozen) backbone
    else:
        if args.preset != "tiny":                                             # a random 0.9B backbone is useless
            raise SystemExit("--preset thesis distils from a trained X-VLA: pass --init CHECKPOINT_DIR "
                             "(e.g. the task baseline written by train.py)")
        cfg = XVLAConfig.preset("tiny")
        torch.manual_seed(args.seed if args.seed is not None else 0)
        xvla, init_config = XVLA(cfg).to(device), {"model": cfg.to_dict()}
        print("WARNING: no --init given: distilling from a tiny RANDOM-INIT X-VLA (a teaching run; pass --init for "
              "a trained backbone)", file=sys.stderr)
    xvla.eval().requires_grad_(False)                                         # frozen backbone (Eq. 38)
    return xvla, init_config


def make_tokenizer(args, cfg):
    if cfg.vocab_size <= 1000:                                                # the tiny preset's word vocabulary
        return WordTokenizer()
    folder = args.tokenizer or args.init
    return BartTokenizer.from_folder(folder)


def copy_tokenizer(src, out):
    """Carry the BART tokenizer files along, so `train.py --init OUT` / eval.py find them next to the weights."""
    import shutil
    if not src or os.path.abspath(src) == os.path.abspath(out):
        return
    for f in ("tokenizer.json", "vocab.json", "merges.txt", "tokenizer_config.json"):
        if os.path.isfile(os.path.join(src, f)) and not os.path.isfile(os.path.join(out, f)):
            shutil.copyfile(os.path.join(src, f), os.path.join(out, f))


def ensure_toy_dataset(args):
    """--data DIR if given; else a small toy dataset generated once under data_cache/ (data.py generate)."""
    if args.data:
        return args.data
    import data
    out = os.path.join("data_cache", f"distill_{args.task}_tiny")
    if not os.path.isfile(os.path.join(out, "index.json")):
        print(f"generating a tiny toy dataset for {args.task} in {out} (once)")
        rc = data.main(["generate", "--task", args.task, "--preset", "tiny", "--out", out,
                        "--episodes", str(args.toy_episodes)])
        if rc:
            sys.exit(f"distill.py: generating the toy dataset in {out} failed (data.py exit code {rc}); see above")
    return out


def infinite(loader, sampler):
    epoch = 0
    while True:
        if sampler is not None:
            sampler.set_epoch(epoch)
        for b in loader:
            yield b
        epoch += 1


class ZCache:
    """Z of a frozen, deterministic (eval-mode, no augmentation) backbone is a function of the frame: with
    enabled=True it is computed once per (episode, frame) and kept on the CPU (tiny: 67 x 64 floats a frame; at
    the full preset 307 x 1024 floats = 1.3 MB a frame, so it is off by default there)."""

    def __init__(self, enabled):
        self.enabled, self.store = enabled, {}

    def __call__(self, xvla, batch, device):
        keys = list(zip(batch["episode_index"].tolist(), batch["frame_index"].tolist()))
        if self.enabled and all(k in self.store for k in keys):
            return torch.stack([self.store[k] for k in keys]).to(device)
        with torch.no_grad():
            Z = xvla.forward_vlm(batch["input_ids"].to(device), batch["images"].to(device),
                                 batch["image_mask"].to(device))["vlm_features"].float()   # Z (B, N_z, D_z)
        if self.enabled:
            for k, z in zip(keys, Z.cpu()):
                self.store[k] = z
        return Z


vlm_tokens = ZCache(False)


class DecodeAndPredict(torch.nn.Module):
    """f_psi then g in ONE forward, so DDP sees every parameter used inside its forward call."""

    def __init__(self, dec):
        super().__init__()
        self.dec = dec

    def forward(self, Z, out_hw=None):
        T = self.dec(Z)                                                       # (B, M, D_T)  Eq. 17
        return T, self.dec.predict(T, out_hw)                                 # Y_hat        Eq. 23


def batch_losses(runners, teachers, xvla, batch, targets, device):
    """runners: teacher -> (decoder name, DecodeAndPredict or its DDP wrapper). Returns ({name: loss}, outputs)."""
    Z = vlm_tokens(xvla, batch, device)
    Ys = targets(batch)
    losses, outs = {}, {}
    for teacher in teachers:
        name, run = runners[teacher]
        Y, V = Ys[teacher]
        Y = Y.to(device)
        V = V.to(device) if V is not None else None
        T, Y_hat = run(Z, Y.shape[-2:] if Y.dim() == 4 else None)
        if Y.dim() == 4:                                                      # CeDiRNet map (B, 2, H, W)
            losses[name] = dense_reconstruction_loss(Y_hat.float(), Y, V)     # Eq. 27 (masked where ignored)
        else:                                                                 # DINO tokens (B, M, D_T)
            losses[name] = feature_alignment_loss(T.float(), Y)               # Eq. 26
        outs[name] = (T, Y_hat, Y, V)
    return losses, outs


class TargetPrior:
    """Running mean of the training targets per decoder: the best input-independent prediction. Its validation
    loss says how much of the decoder's fit is read from Z rather than from the dataset's average target."""

    def __init__(self):
        self.sum, self.n = {}, {}

    def update(self, outs):
        for name, (_, _, Y, _) in outs.items():
            s = Y.detach().float().sum(0)
            if name in self.sum and self.sum[name] is not None and self.sum[name].shape != s.shape:
                self.sum[name] = None                                         # targets change size: no prior
            elif self.sum.get(name, 0) is not None:
                self.sum[name] = s if name not in self.sum else self.sum[name] + s
                self.n[name] = self.n.get(name, 0) + Y.shape[0]

    def loss(self, name, Y, V):
        if self.sum.get(name) is None:
            return float("nan")
        P = (self.sum[name] / self.n[name]).expand_as(Y)
        return float(dense_reconstruction_loss(P, Y, V) if Y.dim() == 4 else feature_alignment_loss(P, Y))


# ----------------------------------------------------------------------------------------------------------
# Main
# ----------------------------------------------------------------------------------------------------------

def build_argparser():
    ap = argparse.ArgumentParser(description="Distil visual-thought decoders from a frozen X-VLA (§7.2, §8.2).")
    ap.add_argument("--teacher", default="oracle-cedirnet",
                    help=f"one or more of {TEACHERS}, comma-separated (several = Eq. 25 weighted sum)")
    ap.add_argument("--lambdas", default="", help="Eq. 25 weights as name=value,... (names dino, cedirnet); default 1")
    ap.add_argument("--preset", default="tiny", choices=["tiny", "thesis"],
                    help="tiny: toy world on a CPU; thesis: §7.2 decoders and 3K/2.5K steps, batch 64, lr 1e-3")
    ap.add_argument("--init", default=None, help="X-VLA checkpoint folder to freeze (train.py output or hub folder)")
    ap.add_argument("--data", default=None, help="dataset folder (toy or LeRobot); default: generate a tiny toy one")
    ap.add_argument("--task", default="cloth-corner-fold", help="toy task when --data is not given")
    ap.add_argument("--toy-episodes", type=int, default=6, help="episodes of the generated toy dataset")
    ap.add_argument("--out", required=True, help="output checkpoint folder")
    ap.add_argument("--resume", action="store_true", help="continue from OUT/train_state.pt")
    ap.add_argument("--dino-weights", default=None, help="dinov2_vitb14_pretrain.pth for --teacher dino")
    ap.add_argument("--cedirnet-maps", default=None, help="folder of real CeDiRNet maps for --teacher cedirnet")
    ap.add_argument("--teacher-cache", default=None, help="folder to keep teacher outputs across runs (.npy)")
    ap.add_argument("--teacher-device", default=None, help="device of the DINOv2 teacher (default: --device)")
    ap.add_argument("--num-classes", type=int, default=None,
                    help="oracle-dino: segmentation classes of the random projection (default: sim.py's label count, "
                         "the same as train.py's oracle, so implicit training aligns to the distilled targets)")
    ap.add_argument("--tokenizer", default=None, help="BART tokenizer folder (default: the --init folder)")
    ap.add_argument("--steps", type=int, default=None, help="override the preset's optimizer steps")
    ap.add_argument("--batch-size", type=int, default=None, help="override the GLOBAL batch size")
    ap.add_argument("--lr", type=float, default=None, help="override the learning rate")
    ap.add_argument("--val-every", type=int, default=None, help="override the validation interval")
    ap.add_argument("--log-every", type=int, default=None, help="override the train-log interval (steps)")
    ap.add_argument("--val-batches", type=int, default=None, help="override the batches per validation")
    ap.add_argument("--seed", type=int, default=None, help="override the seed")
    ap.add_argument("--num-workers", type=int, default=0, help="DataLoader workers (0: in the main process)")
    ap.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    ap.add_argument("--amp", action="store_true", help="bfloat16 autocast on CUDA (the backbone and decoders)")
    ap.add_argument("--cache-z", type=int, default=None,
                    help="1: keep each frame's Z in memory (frozen backbone, so exact); default on for tiny only")
    ap.add_argument("--fig-rows", type=int, default=4, help="frames in the Figure 8/9 PNGs")
    ap.add_argument("--no-tqdm", action="store_true", help="plain log lines only")
    return ap


def main(argv=None):
    args = build_argparser().parse_args(argv)
    if args.num_classes is None:
        import sim
        args.num_classes = len(sim.SEG)                                       # = train.oracle_classes' fallback
    teachers = [t.strip() for t in args.teacher.split(",") if t.strip()]
    bad = [t for t in teachers if t not in TEACHERS]
    if bad or not teachers:
        raise SystemExit(f"--teacher {args.teacher!r}: unknown {bad}; choose from {TEACHERS}")
    if "dino" in teachers and "oracle-dino" in teachers or "cedirnet" in teachers and "oracle-cedirnet" in teachers:
        raise SystemExit("--teacher: give one DINO-style and/or one CeDiRNet-style teacher, not both of a kind")
    lambdas = {}
    for kv in filter(None, args.lambdas.split(",")):
        k, _, v = kv.partition("=")
        try:
            lambdas[k.strip()] = float(v)
        except ValueError:
            raise SystemExit(f"--lambdas {kv!r}: expected name=number, e.g. dino=0.5") from None

    cfg = DistillConfig.preset(args.preset, teachers)
    over = {k: getattr(args, a) for k, a in (("steps", "steps"), ("batch_size", "batch_size"), ("lr", "lr"),
                                              ("val_every", "val_every"), ("seed", "seed"),
                                              ("val_batches", "val_batches"), ("log_every", "log_every")) if getattr(args, a) is not None}
    if args.preset == "tiny" and "dino" in teachers and "lr" not in over:
        over["lr"] = 1e-3           # the real DINOv2 teacher needs the §7.2-size decoder: use its §7.2 lr
    cfg = replace(cfg, **over)
    ddp, rank, world, device = setup_ddp(args.device)
    master = rank == 0
    if cfg.batch_size % world:
        raise SystemExit(f"--batch-size {cfg.batch_size} is not divisible by the {world} processes")
    torch.manual_seed(cfg.seed + rank)
    np.random.seed(cfg.seed + rank)

    # ---- frozen backbone, data, decoders, teachers -----------------------------------------------------
    global vlm_tokens
    vlm_tokens = ZCache(bool(args.cache_z) if args.cache_z is not None else args.preset == "tiny")
    xvla, init_config = load_backbone(args, device)
    import data as data_mod
    root = ensure_toy_dataset(args) if master or not ddp else None
    if ddp:
        obj = [root]
        dist.broadcast_object_list(obj, src=0)
        root = obj[0]
    dcfg = data_mod.DataConfig.preset("tiny" if xvla.cfg.image_size <= 64 else "full")
    dcfg = replace(dcfg, image_size=xvla.cfg.image_size, batch_size=cfg.batch_size // world, num_workers=0,
                   seed=cfg.seed)
    stats = {k: init_config[k] for k in ("proprio_mean", "proprio_std") if k in init_config} or None
    train_loader0, val_loader, data_conf = data_mod.make_loaders(root, dcfg, tokenizer=make_tokenizer(args, xvla.cfg),
                                                                 stats=stats)
    train_set = train_loader0.dataset
    sampler = DistributedSampler(train_set, shuffle=True, seed=cfg.seed) if ddp else None
    g = torch.Generator().manual_seed(cfg.seed)
    train_loader = DataLoader(train_set, batch_size=dcfg.batch_size, shuffle=sampler is None, sampler=sampler,
                              drop_last=len(train_set) >= cfg.batch_size, generator=g, num_workers=args.num_workers)

    decoders, modules = {}, {}                                                # teacher -> (name, runner); name -> dec
    for t in teachers:
        name, dc = decoder_for(t, args.preset, xvla.cfg.d_model)
        modules[name] = VisualThoughtDecoder(dc).to(device)
        decoders[t] = (name, DecodeAndPredict(modules[name]))
    targets = Targets(teachers, {t: (n, modules[n].cfg) for t, (n, _) in decoders.items()}, args)
    params = [p for m in modules.values() for p in m.parameters()]
    opt = torch.optim.AdamW(params, lr=cfg.lr, betas=cfg.betas, weight_decay=cfg.weight_decay)

    unknown = sorted(set(lambdas) - set(modules))
    if unknown:
        raise SystemExit(f"--lambdas names {unknown} are not decoders of this run; use {sorted(modules)}")

    # ---- resume ------------------------------------------------------------------------------------
    if not args.resume and os.path.isfile(os.path.join(args.out, "train_state.pt")):
        raise SystemExit(f"--out {args.out} already holds a run; pass --resume to continue it or choose a new --out")
    os.makedirs(args.out, exist_ok=True)
    step = 0
    if args.resume:
        ts_path = os.path.join(args.out, "train_state.pt")
        if not os.path.isfile(ts_path):
            raise SystemExit(f"--resume: {ts_path} does not exist; run without --resume to start fresh")
        tensors, _, ts = load_checkpoint(args.out)
        for name, m in modules.items():
            pre = f"decoder.{name}."
            m.load_state_dict({k[len(pre):]: v for k, v in tensors.items() if k.startswith(pre)}, strict=True)
        opt.load_state_dict(ts["optimizer"])
        step = int(ts["step"])
        torch.set_rng_state(ts["rng"]["torch"])
        g.manual_seed(cfg.seed + step)                                        # data order reseeded after resume
        if master:
            print(f"resumed {args.out} at step {step}")
    if ddp:
        decoders = {t: (n, DDP(d, device_ids=[device.index] if device.type == "cuda" else None))
                    for t, (n, d) in decoders.items()}

    amp = torch.autocast("cuda", dtype=torch.bfloat16) if args.amp and device.type == "cuda" else nullcontext()
    metrics_path = os.path.join(args.out, "metrics.csv")
    names = [n for n, _ in decoders.values()]

    def log_row(split, s, vals, total):
        if not master:
            return
        new = not os.path.isfile(metrics_path)
        with open(metrics_path, "a", newline="") as f:
            w = csv.writer(f)
            if new:
                w.writerow(["step", "split", "total"] + names)
            w.writerow([s, split, f"{total:.6f}"] + [f"{vals[n]:.6f}" for n in names])       # decoder losses

    def validate():
        loader = val_loader if val_loader is not None else train_loader
        sums, n = {k: 0.0 for k in names + [f"{k}_prior" for k in names]}, 0
        for m in modules.values():
            m.eval()
        with torch.no_grad(), amp:
            for i, b in enumerate(loader):
                if i >= cfg.val_batches:
                    break
                losses, outs = batch_losses(decoders, teachers, xvla, b, targets, device)
                for k in names:
                    sums[k] += float(losses[k])
                    sums[f"{k}_prior"] += prior.loss(k, outs[k][2], outs[k][3])
                n += 1
        for m in modules.values():
            m.train()
        vals = {k: v / max(1, n) for k, v in sums.items()}
        if ddp:
            t = torch.tensor([vals[k] for k in vals], device=device)
            dist.all_reduce(t)
            vals = {k: float(v) / world for k, v in zip(list(vals), t)}
        return vals, float(guide_loss({k: torch.tensor(vals[k]) for k in names}, lambdas))

    def save(s, final=False):
        if not master:
            return
        tensors = dict(xvla.hub_state_dict())                                 # unchanged, frozen X-VLA
        for name, m in modules.items():
            tensors.update({f"decoder.{name}.{k}": v.detach().cpu().contiguous() for k, v in m.state_dict().items()})
        config = dict(init_config)
        config.setdefault("model", xvla.cfg.to_dict())
        for k, v in data_conf.items():
            config.setdefault(k, v)
        config["decoders"] = {**config.get("decoders", {}), **{n: m.cfg.to_dict() for n, m in modules.items()}}
        config["distill"] = {"teachers": teachers, "lambdas": lambdas, "preset": args.preset,
                             "config": {**asdict(cfg), "betas": list(cfg.betas)}, "init": args.init, "data": root,
                             "num_classes": args.num_classes, "step": s}
        ts = {"optimizer": opt.state_dict(), "step": s, "rng": {"torch": torch.get_rng_state()}}
        save_checkpoint(args.out, tensors, config, ts)
        copy_tokenizer(args.tokenizer or args.init, args.out)

    # ---- training loop (Eq. 38: L_total = L_guide) ------------------------------------------------------
    if master:
        n_par = sum(p.numel() for p in params)
        print(f"distilling {teachers} -> decoders {names} ({n_par:,} params) on {root}: {len(train_set)} train "
              f"frames, steps {cfg.steps}, batch {cfg.batch_size}, lr {cfg.lr}, device {device}, world {world}")
    it = infinite(train_loader, sampler)
    bar = None
    if master and not args.no_tqdm:
        from tqdm import tqdm
        bar = tqdm(total=cfg.steps, initial=step, desc="distill", dynamic_ncols=True)
    run = {k: [] for k in names}
    last_train, last_val = {}, None
    prior = TargetPrior()
    t0 = time.time()
    for m in modules.values():
        m.train()
    while step < cfg.steps:
        b = next(it)
        with amp:
            losses, outs = batch_losses(decoders, teachers, xvla, b, targets, device)
            total = guide_loss(losses, lambdas)                               # Eq. 25 / Eq. 38
        prior.update(outs)
        opt.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        opt.step()
        step += 1
        for k in names:
            run[k].append(losses[k].item())
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{total.item():.4f}")
        if step % cfg.log_every == 0 or step == cfg.steps:
            last_train = {k: float(np.mean(v)) for k, v in run.items()}
            run = {k: [] for k in names}
            tot = float(guide_loss({k: torch.tensor(v) for k, v in last_train.items()}, lambdas))
            log_row("train", step, last_train, tot)
            if master and bar is None:
                print(f"step {step}/{cfg.steps} train " + " ".join(f"{k} {v:.4f}" for k, v in last_train.items())
                      + f" ({time.time() - t0:.1f}s)")
        if step % cfg.val_every == 0 or step == cfg.steps:
            vals, vtot = validate()
            last_val = vals
            log_row("val", step, vals, vtot)
            if master:
                msg = f"step {step} val " + " ".join(f"{k} {vals[k]:.4f} (mean-target {vals[k + '_prior']:.4f})"
                                                     for k in names)
                (bar.write(msg) if bar is not None else print(msg))
        if step % cfg.save_every == 0 or step == cfg.steps:
            save(step)
    if bar is not None:
        bar.close()
    if last_val is None:
        last_val, _ = validate()
    if not last_train:
        last_train = {k: float("nan") for k in names}

    # ---- Tables 9-10 rows, figures -------------------------------------------------------------------
    if master:
        dataset = os.path.basename(os.path.normpath(root))
        rows = [{"regime": f"{'DINO' if n == 'dino' else 'CeDiRNet'} Distillation", "teacher": t, "dataset": dataset,
                 "bs": cfg.batch_size, "step": step, "train_loss": last_train[n], "val_loss": last_val[n],
                 "val_loss_mean_target": last_val.get(f"{n}_prior", float("nan"))}
                for t, (n, _) in decoders.items()]
        with open(os.path.join(args.out, "results.json"), "w") as f:
            json.dump(rows, f, indent=2)
        lines = ["| Regime | Teacher | Dataset | BS | Step | Train loss | Val loss | Val loss, mean target |",
                 "|---|---|---|---|---|---|---|---|"]
        lines += [f"| {r['regime']} | {r['teacher']} | {r['dataset']} | {r['bs']} | {r['step']} | "
                  f"{r['train_loss']:.4f} | {r['val_loss']:.4f} | {r['val_loss_mean_target']:.4f} |" for r in rows]
        open(os.path.join(args.out, "results.md"), "w").write("\n".join(lines) + "\n")
        print("\n".join(lines))
        make_figures(decoders, teachers, xvla, val_loader if val_loader is not None else train_loader, targets,
                     device, args.out, args.fig_rows)
    if ddp:
        dist.destroy_process_group()
    return rows if master else None


@torch.no_grad()
def make_figures(decoders, teachers, xvla, loader, targets, device, out, n_rows):
    ds = loader.dataset                                                       # frames spread over the split
    idx = np.unique(np.linspace(0, len(ds) - 1, n_rows).round().astype(int))
    b = torch.utils.data.default_collate([ds[int(i)] for i in idx])
    for _, run in decoders.values():
        run.eval()
    _, outs = batch_losses(decoders, teachers, xvla, b, targets, device)
    imgs = to_uint8(b["images"][:, 0]).numpy()                               # primary view (B, S, S, 3)
    paths = []
    for t, (name, run) in decoders.items():
        dec = (run.module if isinstance(run, DDP) else run).dec
        T, Y_hat, Y, _ = outs[name]
        if dec.head is None:
            paths.append(os.path.join(out, "fig8_dino.png"))
            figure8(imgs, Y.float().cpu().numpy(), T.float().cpu().numpy(), dec.cfg.grid, paths[-1])
        else:
            paths.append(os.path.join(out, "fig9_cedirnet.png"))
            figure9(imgs, Y.float().cpu().numpy(), Y_hat.float().cpu().numpy(), paths[-1])
    return paths


if __name__ == "__main__":
    main()
