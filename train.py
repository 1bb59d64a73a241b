"""train.py -- every policy-training regime of the thesis in one script (§4, §6, §7.2, §8.3; Eq. 36-40).

    --regime baseline   L_act only (Eq. 37). --stage adapt: the adaptation run on pickplace-orange from --init
                        (an X-VLA checkpoint folder or `scratch`); --stage task: the task baseline (cosine 1e-4 -> 1e-5).
    --regime implicit   --stage 1: decoder + head on the frozen VLM/policy, L_guide only (Eq. 38; distill.py does
                        the same with its visualisations). --stage 2: VLM, action transformer and decoder jointly,
                        L_act + lambda*L_guide (Eq. 39); the action interface is the native one.
    --regime control    a baseline continued with the implicit regime's optimisation and no guidance loss (§8.3.1,
                        the "+3K" control; from an implicit checkpoint: Table 12's "Baseline" row, "+4K").
    --regime explicit   VLM frozen; action transformer + fusion + decoder on L_act(guided) + lambda*L_guide
                        (Eq. 40) with --fusion concat|concat-gated|selected|selected-gated (fusion.py), or
                        --fusion hidden: the §8.3.2 hidden-guidance control (decoder trained, nothing injected;
                        the VLM trains so L_guide keeps regularising it -- add --freeze-vlm for the other reading).

Run the toy-world pipeline in the thesis's order (tiny preset, CPU; each run well under a few minutes, --threads 1
is fastest on a shared box):
    python data.py generate --task pickplace-orange --preset tiny --out data_cache/ppo
    python data.py generate --task cloth-corner-fold --preset tiny --out data_cache/ccf
    python train.py --regime baseline --stage adapt --init scratch    --data data_cache/ppo --out runs/adapt
    python train.py --regime baseline --stage task  --init runs/adapt --data data_cache/ccf --out runs/base
    python train.py --regime implicit --stage 1 --guide cedirnet --init runs/base --data data_cache/ccf --out runs/dist
        (or: python distill.py --teacher oracle-cedirnet --init runs/base --data data_cache/ccf --out runs/dist)
    python train.py --regime control            --init runs/base --data data_cache/ccf --out runs/control
    python train.py --regime implicit --stage 2 --init runs/dist --data data_cache/ccf --out runs/implicit
    python train.py --regime explicit --fusion concat         --init runs/implicit --data data_cache/ccf --out runs/concat
    python train.py --regime explicit --fusion concat-gated   --init runs/implicit --data data_cache/ccf --out runs/concat-g
    python train.py --regime explicit --fusion selected       --init runs/implicit --data data_cache/ccf --out runs/sel
    python train.py --regime explicit --fusion selected-gated --init runs/implicit --data data_cache/ccf --out runs/sel-g
    python train.py --regime explicit --fusion hidden         --init runs/implicit --data data_cache/ccf --out runs/hidden
    python train.py --regime control --steps 120 --init runs/implicit --data data_cache/ccf --out runs/control4k
        (Table 12's "Baseline" row: the implicit checkpoint continued as long as the explicit runs, no guidance)
    python train.py --regime baseline --stage task --init runs/adapt --data data_cache/ppm --out runs/base-ppm
        --steps 4000 --decay-steps 5000 --batch-size 16 --early-frames 20 --early-repeat 4   (one command line:
        the multicolour baseline as reproduce.py trains it, the colour-decision frames drawn 4x as often)
Full scale: add --preset thesis (X-VLA-0.9B, §7.2 numbers), --init DIR_OF_lerobot/xvla-base for the adaptation run,
a LeRobot folder as --data, and --dino-weights / --cedirnet-maps for the real teachers. Multi-GPU:
    torchrun --standalone --nproc_per_node=8 train.py --preset thesis ...   (--batch-size stays the GLOBAL batch)
Resume an interrupted run exactly: the same command plus --resume (reads OUT/train_state.pt).

Outputs in --out (docs/conventions.md "Checkpoints"): model.safetensors (X-VLA under `model.` in the hub layout,
decoders under `decoder.<name>.`, fusion under `fusion.`), config.json (model/decoder/fusion configs, regime, train
config, proprio statistics, domain id), train_state.pt (optimizer, scheduler, step, RNG), metrics.csv (train and
val rows) and val.json (every validation: position / orientation / gripper / guidance losses, Tables 2, 11, 12).

Optimisation (X-VLA's recipe as LeRobot's XVLAAdamW implements it, facts X7.6 -- the thesis trained with
LeRobot, §7.2): AdamW betas (0.9, 0.99), weight decay 0, grad-norm clip 10, VLM learning rate x0.1, linear warmup
then cosine. DEPARTURE: the 0.1 multiplier goes to the `vlm.` module only; LeRobot's substring match on "vlm" also
slows `transformer.vlm_proj`.

Domain id (--domain-id): X-VLA has no soft-prompt row for SO-101 (facts X5, X7.7: ids 0-18 are assigned,
20-27 are commented out upstream, 19-29 unassigned). Default: the last row, num_domains - 1 (29 at full): never
assigned upstream, not in the commented-out block, and not 19, the next id upstream would hand out. The id is
written to config.json and an --init checkpoint's id is kept unless --domain-id is given.

Dimension legend: B batch (per rank, per micro-step), C chunk (30), 20 ee6d, S image size, M_g guidance tokens,
D_g decoder width. Flow-matching time follows X-VLA (x_t = t*eps + (1-t)*a, t = 1 is noise; docs/conventions.md
"Flow-matching time").

Departures / choices where the thesis is silent (flagged again where made): lambda_guide = 1; warmup 1000 steps
(LeRobot's X-VLA default) for adaptation/baseline and none for the short continuations (implicit, control,
explicit, stage 1); one constant lr where §7.2 gives one number; L_act gradients reach the decoder through G in
the explicit regime unless --detach-guidance; noise (t, eps) is drawn per global batch position from a per-step
seed so DDP and single-process runs see the same noise and --resume is exact.

Bare "§x.y", "Eq. n" and "Table n" are the thesis's; "facts Xn.n" is a section of docs/facts.md (upstream X-VLA /
LeRobot facts, each with its source).
"""
import argparse
import contextlib
import csv
import functools
import json
import math
import os
import random
import sys
import time
from dataclasses import dataclass, asdict, replace

import numpy as np
import torch
import torch.nn as nn
import torch.distributed as dist
from torch.utils.data import DataLoader, DistributedSampler

from model import (XVLA, XVLAConfig, save_checkpoint, load_checkpoint, flow_matching_loss, sample_x0, sample_euler,
                   ee6d_preprocess, ee6d_postprocess, EE6D_GRIPPER as GRIPPER_DIMS)
from decoder import VisualThoughtDecoder, DecoderConfig
from fusion import GuidanceFusion, FusionConfig, guided_forward, MODES as FUSION_MODES

REGIMES = ("baseline", "control", "implicit", "explicit")


# ----------------------------------------------------------------------------------------------------------
# Config and presets (thesis §7.2 / docs/conventions.md "Configs"; tiny = CPU teaching scale)
# ----------------------------------------------------------------------------------------------------------

@dataclass
class TrainConfig:
    steps: int = 15000            # optimizer steps
    batch_size: int = 64          # GLOBAL batch per optimizer step (all ranks x micro-steps)
    grad_accum: int = 1           # micro-steps per optimizer step
    lr: float = 1e-4
    lr_min: float = 1e-5          # cosine end value
    warmup: int = 1000            # linear warmup steps (LeRobot X-VLA default, facts X7.6)
    decay_steps: int = 0          # cosine horizon; 0 = steps (the task baseline decays over 30K, stops at 15K, §7.2)
    vlm_lr_mult: float = 0.1      # X-VLA / LeRobot: VLM at 0.1x lr (facts X7.6)
    betas: tuple = (0.9, 0.99)    # LeRobot XVLAAdamW (facts X7.6); official X-VLA uses (0.9, 0.95)
    weight_decay: float = 0.0     # LeRobot XVLAAdamW
    grad_clip: float = 10.0       # LeRobot XVLAAdamW (official X-VLA: 1.0)
    lambda_guide: float = 1.0     # Eq. 39-40; the thesis gives no value (our choice)
    log_every: int = 50
    val_every: int = 1000
    save_every: int = 1000
    val_batches: int = 50         # at most this many validation batches per validation
    seed: int = 1337

    def to_dict(self):
        d = asdict(self)
        d["betas"] = list(self.betas)
        return d


def train_preset(preset, regime, stage, guide="cedirnet"):
    """Hyperparameters of one run. thesis: §7.2 (sources in the comments); tiny: toy world on a 2-core CPU."""
    if preset == "thesis":
        if regime == "baseline" and stage == "adapt":   # §7.2: 45K steps, batch 64, lr 1e-4 (one lr given)
            return TrainConfig(steps=45000, batch_size=64, lr=1e-4, lr_min=1e-4, warmup=1000, decay_steps=45000,
                               val_every=2500, save_every=2500)
        if regime == "baseline":                        # §7.2: 15K steps, 1e-4 cosine toward 1e-5 over 30K, batch 64
            return TrainConfig(steps=15000, batch_size=64, lr=1e-4, lr_min=1e-5, warmup=1000, decay_steps=30000)
        if regime == "implicit" and stage == "1":       # §7.2 distillation: DINOv2 3K / CeDiRNet 2.5K, batch 64, 1e-3
            steps = 2500 if guide == "cedirnet" else 3000
            return TrainConfig(steps=steps, batch_size=64, lr=1e-3, lr_min=1e-3, warmup=0, decay_steps=steps,
                               val_every=500, save_every=500)
        if regime in ("implicit", "control"):           # §7.2: 3K steps, lr 5e-5, batch 16
            return TrainConfig(steps=3000, batch_size=16, lr=5e-5, lr_min=5e-5, warmup=0, decay_steps=3000,
                               val_every=500, save_every=500)
        if regime == "explicit":                        # §7.2: 4K steps, lr 5e-5, batch 16, VLM frozen
            return TrainConfig(steps=4000, batch_size=16, lr=5e-5, lr_min=5e-5, warmup=0, decay_steps=4000,
                               val_every=500, save_every=500)
    if preset == "tiny":    # same shapes of schedule, 10x lr (small random-init model), a few hundred steps
        # vlm_lr_mult 1: the tiny VLM starts from scratch, there is no pretrained representation for X-VLA's 0.1x
        # to protect (measured: the multicolour baseline only grounded the colour word with the full lr).
        common = dict(batch_size=8, log_every=10, val_every=50, save_every=50, val_batches=8, vlm_lr_mult=1.0)
        if regime == "baseline" and stage == "adapt":
            return TrainConfig(steps=300, lr=1e-3, lr_min=1e-3, warmup=20, decay_steps=300, **common)
        if regime == "baseline":
            return TrainConfig(steps=200, lr=1e-3, lr_min=1e-4, warmup=20, decay_steps=400, **common)
        if regime == "implicit" and stage == "1":
            return TrainConfig(steps=150, lr=3e-3, lr_min=3e-3, warmup=0, decay_steps=150, **common)
        # Continuations (control / implicit / explicit) start a fresh AdamW on a trained policy: the thesis's own
        # lr (5e-5) with a short warmup. Measured on cloth-corner-box (16 trials, eval.py sim): from a baseline that
        # grasped 15/16, 100 control steps at 5e-4 without warmup dropped it to 3.5/16; at 5e-5 + 20 warmup, 16/16.
        if regime in ("implicit", "control"):
            return TrainConfig(steps=100, lr=5e-5, lr_min=5e-5, warmup=20, decay_steps=100, **common)
        if regime == "explicit":
            return TrainConfig(steps=120, lr=5e-5, lr_min=5e-5, warmup=20, decay_steps=120, **common)
    raise ValueError(f"no training preset for preset={preset!r} regime={regime!r} stage={stage!r}")


def lr_factor(step, cfg: TrainConfig):
    """Linear warmup to lr, then cosine from lr to lr_min over decay_steps (held at lr_min after). Multiplier on lr."""
    if cfg.warmup > 0 and step < cfg.warmup:
        return (step + 1) / cfg.warmup
    p = min(1.0, (step - cfg.warmup) / max(1, cfg.decay_steps - cfg.warmup))
    return (cfg.lr_min + 0.5 * (cfg.lr - cfg.lr_min) * (1 + math.cos(math.pi * p))) / cfg.lr


# ----------------------------------------------------------------------------------------------------------
# Which modules train in each regime (§6.3, §7.2)
# ----------------------------------------------------------------------------------------------------------

def trainable_parts(regime, stage, fusion_mode):
    """Set of top-level parts that get gradients: vlm, transformer, decoder, fusion."""
    if regime in ("baseline", "control"):
        return {"vlm", "transformer"}                          # Eq. 37 (control: a decoder, if any, is only measured)
    if regime == "implicit":
        return {"decoder"} if stage == "1" else {"vlm", "transformer", "decoder"}     # Eq. 38 / Eq. 39
    if regime == "explicit" and fusion_mode == "hidden":
        # §8.3.2 hidden-guidance control: it "retains the auxiliary regularization of the implicit guidance
        # strategy", which needs L_guide to reach the backbone, so the VLM trains as in Eq. 39 (with the VLM frozen
        # the decoder could not affect the policy at all: --freeze-vlm gives that reading). Nothing is injected.
        return {"vlm", "transformer", "decoder"}
    if regime == "explicit":                                   # Eq. 40: VLM frozen
        return {"transformer", "decoder", "fusion"}
    raise ValueError(f"unknown regime {regime!r}; choose one of {', '.join(REGIMES)}")


# ----------------------------------------------------------------------------------------------------------
# The policy: X-VLA + visual-thought decoders + fusion, one module so DDP sees one forward
# ----------------------------------------------------------------------------------------------------------

class Policy(nn.Module):
    """forward(batch, t, eps, targets) -> dict of scalar losses. `xvla` is model.py's XVLA, `decoders` a ModuleDict
    name -> VisualThoughtDecoder (empty for the baseline), `fusion` a GuidanceFusion or None. `guide_source` names
    the decoder whose tokens T are the guidance G (§5.3: the CeDiRNet token grid)."""

    def __init__(self, xvla, decoders=None, fusion=None, guide_source=None, parts=("vlm", "transformer"),
                 use_act=True, detach_guidance=False):
        super().__init__()
        self.xvla = xvla
        self.decoders = decoders if decoders is not None else nn.ModuleDict()
        self.fusion = fusion
        self.guide_source = guide_source
        self.parts = set(parts)
        self.use_act = use_act
        self.detach_guidance = detach_guidance
        for name, mod in self.part_modules().items():
            if mod is not None:
                mod.requires_grad_(name in self.parts)

    def train(self, mode=True):
        """Frozen parts stay in eval mode (no dropout / drop-path on a frozen VLM, so its Z is deterministic as in
        distillation); our choice, the thesis only says "frozen"."""
        super().train(mode)
        for name, mod in self.part_modules().items():
            if mod is not None and name not in self.parts:
                mod.eval()
        return self

    def part_modules(self):
        return {"vlm": self.xvla.vlm, "transformer": self.xvla.transformer,
                "decoder": self.decoders if len(self.decoders) else None, "fusion": self.fusion}

    def injects(self):
        return self.fusion is not None and self.fusion.cfg.mode != "hidden"

    def transformer_fn(self, guidance=None):
        """The (guided) action transformer with X-VLA's call signature, for flow matching and sampling."""
        return functools.partial(guided_forward, self.xvla.transformer, self.fusion, guidance=guidance)

    def encode(self, batch, need_guide):
        """VLM pass (no graph when the VLM is frozen) and the decoders. Returns Z, U, {name: T}."""
        with torch.set_grad_enabled(torch.is_grad_enabled() and "vlm" in self.parts):
            vlm = self.xvla.forward_vlm(batch["input_ids"], batch["images"], batch["image_mask"])
        Z, U = vlm["vlm_features"], vlm["aux_visual_inputs"]                  # (B, N_z, D), (B, N_u, D)
        tokens = {}
        for name, dec in self.decoders.items():
            if need_guide or (self.injects() and name == self.guide_source):
                with torch.set_grad_enabled(torch.is_grad_enabled() and "decoder" in self.parts):
                    tokens[name] = dec(Z)                                     # (B, M, D_T)  Eq. 17
        return Z, U, tokens

    def forward(self, batch, t, eps, targets=None):
        targets = targets or {}
        Z, U, tokens = self.encode(batch, need_guide=bool(targets))
        out = {}
        for name, (Y, valid) in targets.items():                              # Eq. 24-27, one term per expert
            out[f"guide_{name}"] = decoder_loss(self.decoders[name], tokens[name], Y, valid)
        if self.use_act:
            G = None
            if self.injects():
                G = tokens[self.guide_source]                                 # (B, M_g, D_g)  Eq. 28
                G = G.detach() if self.detach_guidance else G
            out.update(act_losses(self, Z, U, batch, t, eps, G))
        return out

    @torch.no_grad()
    def generate_actions(self, batch, steps=None, eps=None):
        """X-VLA's sampler through the (guided) transformer: (B, C, 20), sigmoid on the gripper dims."""
        cfg = self.xvla.cfg
        steps = steps or cfg.num_denoising_steps
        Z, U, tokens = self.encode(batch, need_guide=False)                   # the VLM and decoder run once
        G = tokens.get(self.guide_source) if self.injects() else None
        if eps is None:
            eps = torch.randn(Z.shape[0], cfg.chunk, cfg.action_dim, dtype=Z.dtype, device=Z.device)
        denoise = self.denoiser(Z, U, batch, G)
        if cfg.flow_form == "x0":
            a = sample_x0(denoise, eps, steps)
        else:
            a = sample_euler(denoise, eps, steps, gripper_dims=GRIPPER_DIMS)
        return ee6d_postprocess(a)

    def denoiser(self, Z, U, batch, G=None):
        """denoise(x_t, t) -> (B, C, 20) for model.py's flow-matching functions; the gripper channels of x_t and
        proprio are zeroed first (ee6d preprocess, facts X3)."""
        fn = self.transformer_fn(G)

        def denoise(x_t, t):
            p, x = ee6d_preprocess(batch["proprio"], x_t)
            return fn(batch["domain_id"], Z, U, x, p, t)
        return denoise


def act_losses(policy, Z, U, batch, t, eps, G=None):
    """L_act (Eq. 5 / facts X3-X4) through model.py's flow_matching_loss: x_t = t*eps + (1-t)*a, ee6d losses."""
    out = flow_matching_loss(policy.denoiser(Z, U, batch, G), batch["action"], t=t, eps=eps,
                             form=policy.xvla.cfg.flow_form)
    return {k: out[k] for k in ("position_loss", "rotate6D_loss", "gripper_loss")}


def decoder_loss(dec, T, Y, valid):
    """Eq. 26 (DINOv2: T vs teacher tokens) or Eq. 27 (CeDiRNet: head(T) upsampled vs teacher map)."""
    from decoder import feature_alignment_loss, dense_reconstruction_loss
    if dec.head is None:
        return feature_alignment_loss(T.float(), Y)
    return dense_reconstruction_loss(dec.predict(T, out_hw=Y.shape[-2:]).float(), Y, valid)


def total_loss(out, lambda_guide, use_act):
    guide = sum(v for k, v in out.items() if k.startswith("guide_"))         # Eq. 25 with lambda_k = 1
    if not use_act:
        return 0.0, guide, guide                                               # Eq. 38 (stage 1): L_guide alone
    act = sum(out[k] for k in ("position_loss", "rotate6D_loss", "gripper_loss"))
    return act, guide, act + lambda_guide * guide                              # Eq. 37 (lambda 0) / 39 / 40


# ----------------------------------------------------------------------------------------------------------
# Teachers: the expert targets Y* of Eq. 24 (toy-world oracles by default, the real experts on request)
# ----------------------------------------------------------------------------------------------------------

class Teachers:
    """Per-batch expert targets for each decoder. cedirnet: CeDiRNet maps from --cedirnet-maps, else the analytic
    direction field of the annotated corners (experts.py oracle, exact in the toy world). dino: DINOv2 ViT-B/14 with
    --dino-weights, else the toy-world ORACLE (per-patch class histograms of the segmentation, projected)."""

    def __init__(self, decoders, dino_weights=None, cedirnet_maps=None, num_classes=8, device="cpu"):
        import experts
        self.experts = experts
        self.decoders = decoders
        self.num_classes = num_classes
        self.dino = experts.DinoV2Teacher(dino_weights, device=device) if dino_weights and "dino" in decoders else None
        self.maps = experts.CeDiRNetMapFolder(cedirnet_maps) if cedirnet_maps else None
        self.cache = experts.TeacherCache(memory=True)

    def __call__(self, batch, device):
        out = {}
        ep, fr = batch["episode_index"].tolist(), batch["frame_index"].tolist()
        keys = [f"ep{e:06d}_fr{f:06d}" for e, f in zip(ep, fr)]
        for name, dec in self.decoders.items():
            if dec.head is not None:                                          # CeDiRNet (Eq. 27)
                Ys, Vs = [], []
                for i, k in enumerate(keys):
                    if self.maps is not None:
                        Y = self.maps(ep[i], fr[i])                          # read per step (full-size maps)
                        V = np.ones(Y.shape[-2:], bool)
                    else:
                        if "corners_px" not in batch:
                            raise ValueError("the CeDiRNet guide needs corner annotations (batch['corners_px']) or "
                                             "--cedirnet-maps DIR; this dataset has neither")
                        H, W = self._hw(batch)
                        fn, a = self.experts.oracle_direction_targets, (batch["corners_px"][i].numpy(), H, W)
                        # memoise small (toy) maps only: a full-size map per frame would not fit in memory
                        Y, V = self.cache.get("ced_" + k, fn, *a) if H * W <= 128 * 128 else fn(*a)
                    Ys.append(torch.as_tensor(Y)), Vs.append(torch.as_tensor(V))
                out[name] = (torch.stack(Ys).to(device), torch.stack(Vs).to(device))
            else:                                                             # DINOv2 alignment (Eq. 26)
                if self.dino is not None:
                    frames = to_uint8(batch["images"][:, 0])                  # primary view (B, S, S, 3)
                    Y = torch.as_tensor(self.dino(frames))
                else:
                    if "segmentation" not in batch:
                        raise ValueError("the DINOv2 guide needs --dino-weights PATH (real teacher) or a toy dataset "
                                         "with segmentation annotations for the oracle")
                    Y = torch.stack([torch.as_tensor(self.cache.get(
                        "dino_" + k, self.experts.oracle_semantic_patch_features, batch["segmentation"][i].numpy(),
                        tuple(dec.cfg.grid), self.num_classes, dec.cfg.d_t)) for i, k in enumerate(keys)])
                out[name] = (Y.to(device), None)
        return out

    @staticmethod
    def _hw(batch):
        if "segmentation" in batch:
            return tuple(batch["segmentation"].shape[-2:])                    # render resolution of the annotations
        return tuple(batch["images"].shape[-2:])


def oracle_classes(config):
    """Class count of the toy DINO oracle's random projection: the one the decoder was distilled with (train.py
    stage 1 or distill.py's --num-classes), else sim.py's segmentation labels."""
    if config.get("oracle_num_classes"):
        return int(config["oracle_num_classes"])
    if (config.get("distill") or {}).get("num_classes"):
        return int(config["distill"]["num_classes"])
    import sim
    return len(sim.SEG)


def to_uint8(images):
    """ImageNet-normalised (B, 3, S, S) -> uint8 (B, S, S, 3) (for the DINOv2 teacher's own preprocessing)."""
    mean = torch.tensor((0.485, 0.456, 0.406)).view(1, 3, 1, 1)
    std = torch.tensor((0.229, 0.224, 0.225)).view(1, 3, 1, 1)
    x = (images.float().cpu() * std + mean).clamp(0, 1)
    return (x * 255).round().to(torch.uint8).permute(0, 2, 3, 1)


# ----------------------------------------------------------------------------------------------------------
# Noise, data order, DDP
# ----------------------------------------------------------------------------------------------------------

def flow_noise(seed, step, micro, positions, global_batch, chunk, dim, device):
    """(t, eps) for the samples at `positions` of one global micro-batch. Everything is drawn for the whole global
    micro-batch from a generator seeded by (seed, step, micro), so every rank / a resumed run sees the same noise
    for the same sample position. t is X-VLA's stratified draw over the global batch (facts X3)."""
    g = torch.Generator().manual_seed(int(seed) * 1_000_003 + int(step) * 1009 + int(micro))
    u = torch.rand(1, generator=g)
    t = (u + torch.arange(global_batch) / global_batch) % (1 - 1e-5)          # (B_global,)
    eps = torch.randn(global_batch, chunk, dim, generator=g)                  # (B_global, C, 20)
    return t[positions].to(device), eps[positions].to(device)


class ResumableSampler(DistributedSampler):
    """torch's DistributedSampler (shuffle per epoch with set_epoch, disjoint shards per rank), able to start in
    the middle of an epoch so --resume sees exactly the batches the uninterrupted run would have seen."""

    def __init__(self, dataset, num_replicas, rank, seed):
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=True, seed=seed, drop_last=True)
        self.skip = 0

    def __iter__(self):
        return iter(list(super().__iter__())[self.skip:])

    def __len__(self):
        return super().__len__() - self.skip


class BatchStream:
    """Endless micro-batches; position = global micro-step index, so a resumed run continues mid-epoch."""

    def __init__(self, dataset, micro_batch, rank, world, seed, num_workers, start_micro=0):
        self.sampler = ResumableSampler(dataset, world, rank, seed)
        self.per_epoch = self.sampler.num_samples // micro_batch
        if self.per_epoch == 0:
            raise ValueError(f"the training set has {len(dataset)} samples, fewer than one micro-batch of "
                             f"{micro_batch} per rank x {world} ranks; lower --batch-size or use more episodes")
        self.dataset, self.micro_batch, self.num_workers, self.seed = dataset, micro_batch, num_workers, seed
        self.epoch, offset = divmod(start_micro, self.per_epoch)
        self._start(offset)

    def _start(self, offset):
        self.sampler.set_epoch(self.epoch)
        self.sampler.skip = offset * self.micro_batch
        g = torch.Generator().manual_seed(self.seed + self.epoch)   # DataLoader draws its base seed from here,
        self.it = iter(DataLoader(self.dataset, batch_size=self.micro_batch, sampler=self.sampler,  # not from torch's
                                  drop_last=True, num_workers=self.num_workers, generator=g))      # global RNG
        self.left = self.per_epoch - offset

    def __next__(self):
        if self.left == 0:
            self.epoch += 1
            self._start(0)
        self.left -= 1
        return next(self.it)


def to_device(batch, device, domain_id):
    out = {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items()}
    out["domain_id"] = torch.full_like(out["domain_id"], domain_id)          # the SO-101 prompt row (--domain-id)
    return out


def setup_ddp():
    """nanoGPT pattern: torchrun sets RANK/LOCAL_RANK/WORLD_SIZE; one process per device, gloo on CPU."""
    if int(os.environ.get("RANK", -1)) == -1:
        return False, 0, 0, 1
    backend = "nccl" if torch.cuda.is_available() else "gloo"
    dist.init_process_group(backend=backend)
    rank, local, world = dist.get_rank(), int(os.environ.get("LOCAL_RANK", 0)), dist.get_world_size()
    if torch.cuda.is_available():
        torch.cuda.set_device(local)
    return True, rank, local, world


# ----------------------------------------------------------------------------------------------------------
# Checkpoints (docs/conventions.md "Checkpoints") and building the policy for a regime
# ----------------------------------------------------------------------------------------------------------

def policy_tensors(policy):
    tensors = dict(policy.xvla.hub_state_dict())                              # `model.` hub layout
    for name, dec in policy.decoders.items():
        tensors.update({f"decoder.{name}.{k}": v for k, v in dec.state_dict().items()})
    if policy.fusion is not None:
        tensors.update({f"fusion.{k}": v for k, v in policy.fusion.state_dict().items()})
    return {k: v.detach().contiguous().cpu() for k, v in tensors.items()}


def load_prefixed(module, tensors, prefix, source):
    sd = {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}
    if not sd:
        raise KeyError(f"{source} has no tensors under {prefix!r}")
    module.load_state_dict(sd, strict=True)


def read_init(path):
    """--init: `scratch` -> None; a folder -> (tensors, config). Ours have config['model']; a LeRobot/hub X-VLA
    folder (`"type": "xvla"`) is read with model.py's LeRobot config reader."""
    if path in (None, "scratch"):
        return None
    if not os.path.isdir(path):
        raise FileNotFoundError(f"--init {path!r} is neither 'scratch' nor a checkpoint folder; train the stage "
                                f"before it first (see the commands at the top of train.py)")
    tensors, config, _ = load_checkpoint(path, with_train_state=False)
    return tensors, config


def model_config(init, preset):
    if init is None:
        return XVLAConfig.preset("full" if preset == "thesis" else "tiny")
    config = init[1]
    if isinstance(config.get("model"), dict):
        return XVLAConfig.from_dict(config["model"])
    if config.get("type") == "xvla":
        return XVLAConfig.from_lerobot_json(config)
    if "vision" in config and "head" in config:                              # a parity-fixture folder (xvla_tiny)
        return XVLAConfig.from_fixture_json(config)
    return XVLAConfig.preset("full")        # a bare hub folder without a usable config: lerobot/xvla-base numbers


def build_policy(args, tcfg, init, device):
    """The modules of a regime, initialised from --init, with the right parts frozen."""
    mcfg = model_config(init, args.preset)
    xvla = XVLA(mcfg)
    src = f"--init {args.init}"
    if init is not None:
        xvla.load_hub_state_dict(init[0], strict=True, source=src)
    icfg = init[1] if init is not None else {}
    regime, stage, mode = args.regime, args.stage, args.fusion

    # decoders: from the init checkpoint, or new ones for implicit stage 1 (Eq. 38)
    decoders = nn.ModuleDict()
    saved = icfg.get("decoders") or {}
    if regime == "implicit" and stage == "1":
        for name in args.guide.split("+"):
            if name in saved:                                                 # continue a stage-1 / distill.py decoder
                dcfg = DecoderConfig.from_dict(saved[name])
            else:
                dcfg = DecoderConfig.preset(name if args.preset == "thesis" else f"{name}-tiny", d_z=mcfg.d_model)
            decoders[name] = VisualThoughtDecoder(dcfg)
            if name in saved:
                load_prefixed(decoders[name], init[0], f"decoder.{name}.", src)
    elif regime in ("implicit", "explicit", "control"):
        if not saved and regime != "control":
            raise ValueError(f"{src} holds no visual-thought decoder; run --regime implicit --stage 1 (or distill.py) "
                             f"first and pass its output as --init")
        for name, d in saved.items():
            decoders[name] = VisualThoughtDecoder(DecoderConfig.from_dict(d))
            load_prefixed(decoders[name], init[0], f"decoder.{name}.", src)

    # fusion (explicit only): P_g, E_pos^g and the gate(s); G = the guide source's token grid (§5.3)
    fusion, guide_source = None, None
    if decoders:
        guide_source = args.guide_source if args.guide_source in decoders else next(iter(decoders))
    if regime == "explicit" and mode != "hidden":                           # hidden: nothing to inject, no params
        dec = decoders[guide_source]
        layers = tuple(args.layers) if args.layers else (
            (6, 12, 18) if mcfg.depth == 24 else tuple(sorted({mcfg.depth // 4, 3 * mcfg.depth // 4})))
        fcfg = FusionConfig(mode=mode, d_guide=dec.cfg.d_t, hidden=mcfg.hidden, n_guide=dec.cfg.num_queries,
                            layers=layers)
        fusion = GuidanceFusion(fcfg)
        old = icfg.get("fusion")
        if old and old.get("mode") == mode and any(k.startswith("fusion.") for k in init[0]):
            if FusionConfig.from_dict(old) != fcfg:
                raise ValueError(f"{src} has fusion {old}, this run asks for {fcfg.to_dict()}; drop --layers or "
                                 f"start from the implicit checkpoint")
            load_prefixed(fusion, init[0], "fusion.", src)                    # continue an explicit run

    parts = trainable_parts(regime, stage, mode) - ({"vlm"} if getattr(args, "freeze_vlm", False) else set())
    use_act = not (regime == "implicit" and stage == "1")
    policy = Policy(xvla, decoders, fusion, guide_source, parts=parts, use_act=use_act,
                    detach_guidance=args.detach_guidance)
    return policy.to(device), mcfg


def parameter_table(policy):
    rows = []
    for name, mod in policy.part_modules().items():
        if mod is None:
            continue
        if name == "decoder":
            for dn, dec in mod.items():
                rows.append((f"decoder.{dn}", dec))
        else:
            rows.append((name, mod))
    lines = [f"{'module':22s} {'trainable':>14s} {'total':>14s}"]
    for name, mod in rows:
        tr = sum(p.numel() for p in mod.parameters() if p.requires_grad)
        lines.append(f"{name:22s} {tr:14,d} {sum(p.numel() for p in mod.parameters()):14,d}")
    return "\n".join(lines)


def make_optimizer(policy, tcfg):
    """AdamW, two groups: the VLM at vlm_lr_mult x lr, everything else at lr (facts X7.6)."""
    vlm, rest = [], []
    for n, p in policy.named_parameters():
        if p.requires_grad:
            (vlm if n.startswith("xvla.vlm.") else rest).append(p)
    groups = [g for g in ({"params": rest, "lr_mult": 1.0}, {"params": vlm, "lr_mult": tcfg.vlm_lr_mult})
              if g["params"]]
    for g in groups:
        g["lr"] = tcfg.lr * g["lr_mult"]
    return torch.optim.AdamW(groups, lr=tcfg.lr, betas=tuple(tcfg.betas), weight_decay=tcfg.weight_decay)


# ----------------------------------------------------------------------------------------------------------
# Validation and metrics files
# ----------------------------------------------------------------------------------------------------------

METRIC_COLUMNS = ["step", "split", "lr", "total", "act", "position_loss", "rotate6D_loss", "gripper_loss",
                  "guide_cedirnet", "guide_dino", "samples", "seconds"]


@torch.no_grad()
def evaluate(policy, loader, teachers, tcfg, device, domain_id, autocast):
    """Held-out episodes: mean of each loss over samples, fixed noise per batch (comparable across runs)."""
    was = policy.training
    policy.eval()
    sums, n = {}, 0
    for i, batch in enumerate(loader):
        if i >= tcfg.val_batches:
            break
        batch = to_device(batch, device, domain_id)
        B = batch["action"].shape[0]
        t, eps = flow_noise(tcfg.seed + 7, 10 ** 6, i, torch.arange(B), B, policy.xvla.cfg.chunk,
                            policy.xvla.cfg.action_dim, device)
        targets = teachers(batch, device) if teachers is not None else {}
        with autocast():
            out = policy(batch, t, eps, targets)
        for k, v in out.items():
            sums[k] = sums.get(k, 0.0) + float(v) * B
        n += B
    policy.train(was)
    res = {k: v / max(n, 1) for k, v in sums.items()}
    res["act"] = sum(res.get(k, 0.0) for k in ("position_loss", "rotate6D_loss", "gripper_loss"))
    res["samples"] = n
    return res


def append_metrics(out_dir, row):
    path = os.path.join(out_dir, "metrics.csv")
    new = not os.path.exists(path)
    with open(path, "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=METRIC_COLUMNS, extrasaction="ignore")
        if new:
            w.writeheader()
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})


def truncate_metrics(out_dir, step):
    """On --resume drop rows logged after the checkpoint (a crash between save and the next save)."""
    path = os.path.join(out_dir, "metrics.csv")
    if os.path.exists(path):
        with open(path, newline="") as f:
            rows = [r for r in csv.DictReader(f) if int(r["step"]) <= step]
        with open(path + ".tmp", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=METRIC_COLUMNS)
            w.writeheader()
            w.writerows(rows)
        os.replace(path + ".tmp", path)
    vpath = os.path.join(out_dir, "val.json")
    if os.path.exists(vpath):
        with open(vpath) as f:
            vals = [v for v in json.load(f) if v["step"] <= step]
        write_json(vpath, vals)


def write_json(path, obj):
    with open(path + ".tmp", "w") as f:
        json.dump(obj, f, indent=2)
    os.replace(path + ".tmp", path)


def read_metrics(out_dir, split="train"):
    """metrics.csv -> list of dict rows of one split (floats), for tests and plots."""
    with open(os.path.join(out_dir, "metrics.csv"), newline="") as f:
        return [{k: (float(v) if v not in ("", None) and k != "split" else v) for k, v in r.items()}
                for r in csv.DictReader(f) if r["split"] == split]


# ----------------------------------------------------------------------------------------------------------
# Data
# ----------------------------------------------------------------------------------------------------------

def make_tokenizer(args, mcfg):
    """tiny: model.py's WordTokenizer (its vocabulary fits the tiny model); full: the checkpoint's BART tokenizer
    (--tokenizer DIR, or the --init folder when it holds vocab.json+merges.txt / tokenizer.json)."""
    from model import BartTokenizer, WordTokenizer
    folder = args.tokenizer or (args.init if args.init not in (None, "scratch") else None)
    has = folder and any(os.path.exists(os.path.join(folder, f)) for f in ("tokenizer.json", "vocab.json"))
    if has:
        return BartTokenizer.from_folder(folder)
    if mcfg.vocab_size >= 50000:
        raise FileNotFoundError(f"the full model needs the BART tokenizer files: pass --tokenizer DIR holding "
                                f"vocab.json + merges.txt (or tokenizer.json) of lerobot/xvla-base")
    return WordTokenizer()


def copy_tokenizer(args, out_dir):
    import shutil
    src = args.tokenizer or (args.init if args.init not in (None, "scratch") else None)
    for f in ("tokenizer.json", "vocab.json", "merges.txt", "tokenizer_config.json"):
        if src and os.path.isfile(os.path.join(src, f)) and os.path.abspath(src) != os.path.abspath(out_dir):
            shutil.copyfile(os.path.join(src, f), os.path.join(out_dir, f))


def build_data(args, mcfg, tokenizer):
    """Training and held-out views of --data (split by episode, data.py), proprio stats from the training split."""
    from data import DataConfig, TrainView, open_dataset, split_episodes
    dcfg = replace(DataConfig.preset("full" if args.preset == "thesis" else "tiny"), image_size=mcfg.image_size,
                   chunk=mcfg.chunk, max_len=mcfg.max_text_len, val_fraction=args.val_fraction)
    if args.data is None or not os.path.isdir(args.data):
        raise FileNotFoundError(f"--data {args.data!r} is not a dataset folder; make one with e.g. "
                                f"`python data.py generate --task cloth-corner-fold --preset tiny --out {args.data}`")
    ds = open_dataset(args.data, tolerance_s=dcfg.tolerance_s)
    if hasattr(ds, "load_all"):
        ds.load_all()
    tr_eps, va_eps = split_episodes(ds.num_episodes, dcfg.val_fraction, dcfg.seed)
    train = TrainView(ds, dcfg, tr_eps, tokenizer=tokenizer)
    val = TrainView(ds, dcfg, va_eps, stats=train.stats, tokenizer=tokenizer) if va_eps else None
    train.oversample_start(args.early_frames, args.early_repeat)   # training split only (default 0, 1: no change)
    conf = train.config_dict()
    conf.update(data=os.path.abspath(args.data), train_episodes=[int(ds.episodes[e]["episode_index"]) for e in tr_eps],
                val_episodes=[int(ds.episodes[e]["episode_index"]) for e in va_eps])
    return train, val, conf


# ----------------------------------------------------------------------------------------------------------
# The run
# ----------------------------------------------------------------------------------------------------------

def resolve_train_config(args):
    tcfg = train_preset(args.preset, args.regime, args.stage, args.guide)
    over = {k: getattr(args, k) for k in ("steps", "batch_size", "grad_accum", "lr", "lr_min", "warmup",
                                          "decay_steps", "vlm_lr_mult", "grad_clip", "weight_decay",
                                          "lambda_guide", "log_every", "val_every", "save_every", "val_batches",
                                          "seed") if getattr(args, k, None) is not None}
    tcfg = replace(tcfg, **over)
    if tcfg.decay_steps <= 0:
        tcfg = replace(tcfg, decay_steps=tcfg.steps)
    return tcfg


def check_args(args):
    if args.regime not in REGIMES:
        raise ValueError(f"--regime {args.regime!r}: choose one of {', '.join(REGIMES)}")
    if args.stage is None:
        args.stage = {"baseline": "task", "implicit": "2"}.get(args.regime, "-")
    ok = {"baseline": ("adapt", "task"), "implicit": ("1", "2")}.get(args.regime, ("-",))
    if args.stage not in ok:
        raise ValueError(f"--stage {args.stage!r} does not exist for --regime {args.regime}; use one of {ok}")
    if args.regime == "explicit" and args.fusion not in FUSION_MODES:
        raise ValueError(f"--regime explicit needs --fusion one of {', '.join(FUSION_MODES)} (got {args.fusion!r})")
    if args.regime != "explicit" and args.fusion is not None:
        raise ValueError(f"--fusion {args.fusion} only applies to --regime explicit")
    for g in args.guide.split("+"):
        if g not in ("cedirnet", "dino"):
            raise ValueError(f"--guide {args.guide!r}: use cedirnet, dino or cedirnet+dino")


def run(args, data=None):
    """One training run. `data` = (train_set, val_set or None, data_config) replaces --data (tests)."""
    check_args(args)
    ddp, rank, local, world = setup_ddp()
    master = rank == 0
    log = print if master else (lambda *a, **k: None)
    try:
        device = torch.device(args.device if args.device else (f"cuda:{local}" if torch.cuda.is_available() else "cpu"))
        if getattr(args, "threads", 0):
            torch.set_num_threads(args.threads)
        out_dir = args.out
        state = None
        if args.resume:
            if not os.path.isfile(os.path.join(out_dir, "train_state.pt")):
                raise FileNotFoundError(f"--resume: {out_dir}/train_state.pt does not exist; start the run without "
                                        f"--resume")
            state = torch.load(os.path.join(out_dir, "train_state.pt"), map_location="cpu", weights_only=False)
        elif os.path.isfile(os.path.join(out_dir, "model.safetensors")):
            raise FileExistsError(f"--out {out_dir} already holds a checkpoint; pass --resume to continue it or "
                                  f"choose another --out (nothing was overwritten)")
        tcfg = resolve_train_config(args)
        if state is not None:                           # the run's own numbers, so the resumed curve is exact;
            saved = dict(state["train"], betas=tuple(state["train"]["betas"]))        # only these may change:
            keep = {k: getattr(args, k) for k in ("steps", "log_every", "val_every", "save_every", "val_batches")
                    if getattr(args, k) is not None}
            tcfg = replace(TrainConfig(**saved), **keep)
        torch.manual_seed(tcfg.seed + rank)                                  # per-rank seed offset (nanoGPT)
        np.random.seed(tcfg.seed + rank)
        random.seed(tcfg.seed + rank)
        if device.type == "cuda":
            torch.backends.cuda.matmul.allow_tf32 = True
            torch.backends.cudnn.allow_tf32 = True
        init = read_init(out_dir if args.resume else args.init)
        if state is not None:
            prev = init[1]
            mine_all = {"regime": args.regime, "stage": args.stage, "fusion_mode": args.fusion,
                        "freeze_vlm": args.freeze_vlm}
            for k, mine in mine_all.items():
                if prev.get(k, False if k == "freeze_vlm" else None) != mine:
                    raise ValueError(f"--resume: {out_dir} was a {k}={prev.get(k)!r} run, this command says {mine!r}")
        policy, mcfg = build_policy(args, tcfg, init, device)
        icfg = init[1] if init is not None else {}
        domain_id = args.domain_id if args.domain_id is not None else icfg.get("domain_id", mcfg.num_domains - 1)
        if not 0 <= domain_id < mcfg.num_domains:
            raise ValueError(f"--domain-id {domain_id} is outside the model's {mcfg.num_domains} soft-prompt rows")

        # data
        if data is None:
            data = build_data(args, mcfg, make_tokenizer(args, mcfg))
        train_set, val_set, data_conf = data
        per_rank = tcfg.batch_size // world
        if tcfg.batch_size % (world * tcfg.grad_accum):
            raise ValueError(f"--batch-size {tcfg.batch_size} must be divisible by ranks ({world}) x "
                             f"--grad-accum ({tcfg.grad_accum})")
        micro = per_rank // tcfg.grad_accum
        start = int(state["step"]) if state is not None else 0
        stream = BatchStream(train_set, micro, rank, world, tcfg.seed, args.num_workers,
                             start_micro=start * tcfg.grad_accum)
        val_loader = (DataLoader(val_set, batch_size=micro, shuffle=False, num_workers=args.num_workers)
                      if val_set is not None and master else None)
        teachers, num_classes = None, oracle_classes(icfg)
        if len(policy.decoders):
            teachers = Teachers(policy.decoders, args.dino_weights, args.cedirnet_maps, num_classes=num_classes,
                                device=device)
        guide_in_loss = args.regime in ("implicit", "explicit")

        opt = make_optimizer(policy, tcfg)
        if not opt.param_groups:
            raise ValueError(f"regime {args.regime} stage {args.stage} leaves nothing to train")
        sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, tcfg))
        if state is not None:
            opt.load_state_dict(state["optimizer"])
            sched.load_state_dict(state["scheduler"])
            truncate_metrics(out_dir, start) if master else None

        log(f"regime {args.regime} stage {args.stage} fusion {args.fusion} | model {mcfg.hidden}x{mcfg.depth} "
            f"| {world} rank(s) x {tcfg.grad_accum} micro-steps x {micro} = batch {tcfg.batch_size} | device {device}"
            f" | domain id {domain_id} | steps {start} -> {tcfg.steps}")
        log(parameter_table(policy))

        config = {"model": mcfg.to_dict(), "regime": args.regime, "stage": args.stage, "fusion_mode": args.fusion,
                  "freeze_vlm": args.freeze_vlm, "trainable": sorted(policy.parts),
                  "fusion": policy.fusion.cfg.to_dict() if policy.fusion is not None else None,
                  "decoders": {n: d.cfg.to_dict() for n, d in policy.decoders.items()},
                  "guide_source": policy.guide_source, "guide": args.guide if len(policy.decoders) else None,
                  "norm_stats": {k: data_conf[k] for k in ("proprio_mean", "proprio_std") if k in data_conf},
                  "data": data_conf, "domain_id": domain_id, "train": tcfg.to_dict(), "oracle_num_classes": num_classes,
                  "init": args.init if state is None else icfg.get("init"),
                  "run": f"{args.regime}" + (f"/{args.stage}" if args.stage != "-" else "") +
                         (f"/{args.fusion}" if args.fusion else "")}
        # lineage: the runs this checkpoint descends from (adaptation -> baseline -> ... -> this one)
        config["lineage"] = icfg.get("lineage", []) if state is not None else (
            icfg.get("lineage", []) + ([icfg["run"]] if "run" in icfg else []) + (["distill"] if "distill" in icfg else []))
        if master:
            os.makedirs(out_dir, exist_ok=True)
            copy_tokenizer(args, out_dir)                                     # so eval.py / the next stage find it

        model = policy
        if args.compile:
            model = torch.compile(model)
        if ddp:
            model = torch.nn.parallel.DistributedDataParallel(model, device_ids=[local] if device.type == "cuda" else None)
        autocast = ((lambda: torch.autocast("cuda", dtype=torch.bfloat16)) if device.type == "cuda"
                    else contextlib.nullcontext)                             # bf16 on GPU only, fp32 on CPU
        if state is not None:
            rng = state["rng"]
            if len(rng) != world:
                log(f"note: {out_dir} was saved by {len(rng)} rank(s), resuming on {world}: RNG streams restart "
                    f"from rank 0's (the data order and flow-matching noise stay exact)")
            restore_rng(rng[rank] if len(rng) == world else rng[0], device)
        trainable = [p for p in policy.parameters() if p.requires_grad]

        def save(step):
            rng = [capture_rng(device)]
            if ddp:                                                           # every rank's RNG, for an exact resume
                rng = [None] * world
                dist.all_gather_object(rng, capture_rng(device))
            if not master:
                return
            ts = {"step": step, "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                  "rng": rng, "train": tcfg.to_dict()}
            save_checkpoint(out_dir, policy_tensors(policy), dict(config, step=step), ts)

        def validate(step):
            if val_loader is None:
                return
            res = evaluate(policy, val_loader, teachers, tcfg, device, domain_id, autocast)
            res["total"] = res["act"] + (tcfg.lambda_guide * sum(v for k, v in res.items() if k.startswith("guide_"))
                                         if guide_in_loss else 0.0)
            append_metrics(out_dir, dict(res, step=step, split="val", lr=sched.get_last_lr()[0]))
            vpath = os.path.join(out_dir, "val.json")
            vals = json.load(open(vpath)) if os.path.exists(vpath) else []
            write_json(vpath, vals + [dict(res, step=step)])
            log(f"val  step {step:6d} | " + " ".join(f"{k} {v:.4g}" for k, v in res.items() if k != "samples"))

        wb = None
        if master and getattr(args, "wandb", None):
            try:
                import wandb
                wb = wandb.init(project=args.wandb, config=config, resume="allow")
            except ImportError:
                log("--wandb given but wandb is not installed: logging to metrics.csv only")
        policy.train()
        t0 = time.time()
        step = start
        while step < tcfg.steps:
            sums = {}
            for m in range(tcfg.grad_accum):
                batch = to_device(next(stream), device, domain_id)
                B = batch["action"].shape[0]
                positions = torch.arange(B) * world + rank                    # this rank's slots in the global batch
                t, eps = flow_noise(tcfg.seed, step, m, positions, B * world, mcfg.chunk, mcfg.action_dim, device)
                targets = teachers(batch, device) if teachers is not None else {}
                if ddp:
                    model.require_backward_grad_sync = m == tcfg.grad_accum - 1
                with autocast():
                    out = model(batch, t, eps, targets)
                act, guide, total = total_loss(out, tcfg.lambda_guide if guide_in_loss else 0.0, policy.use_act)
                (total / tcfg.grad_accum).backward()
                for k, v in dict(out, act=act, total=total).items():
                    sums[k] = sums.get(k, 0.0) + float(v.detach() if torch.is_tensor(v) else v) / tcfg.grad_accum
            gnorm = torch.nn.utils.clip_grad_norm_(trainable, tcfg.grad_clip)
            opt.step()
            opt.zero_grad(set_to_none=True)
            lr = sched.get_last_lr()[0]
            sched.step()
            step += 1
            if step % tcfg.log_every == 0 or step == tcfg.steps or step == start + 1:
                keys = sorted(sums)
                vals = torch.tensor([sums[k] for k in keys], dtype=torch.float64)
                if ddp:                                                       # mean over ranks for the log
                    dist.all_reduce(vals)
                    vals /= world
                row = dict(zip(keys, vals.tolist()))
                dt = time.time() - t0
                append_metrics(out_dir, dict(row, step=step, split="train", lr=lr, seconds=dt)) if master else None
                if wb is not None:
                    wb.log({f"train/{k}": v for k, v in row.items()} | {"lr": lr}, step=step)
                log(f"step {step:6d} | loss {row['total']:.4f} | " +
                    " ".join(f"{k} {row[k]:.4g}" for k in keys if k not in ("total",)) +
                    f" | gnorm {float(gnorm):.3g} | lr {lr:.3g} | {dt:.1f}s")
            if step % tcfg.val_every == 0 or step == tcfg.steps:
                validate(step)
            if step % tcfg.save_every == 0 or step == tcfg.steps:
                save(step)
        log(f"done: {out_dir} (step {step})")
        return policy
    finally:
        if ddp and dist.is_initialized():
            dist.destroy_process_group()


def capture_rng(device):
    st = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if device.type == "cuda":
        st["cuda"] = torch.cuda.get_rng_state(device)
    return st


def restore_rng(st, device):
    torch.set_rng_state(st["torch"])
    np.random.set_state(st["numpy"])
    random.setstate(st["python"])
    if device.type == "cuda" and "cuda" in st:
        torch.cuda.set_rng_state(st["cuda"], device)


def load_policy(path, device="cpu"):
    """A checkpoint folder written by train.py -> (Policy in eval mode, config dict). For eval.py / bench.py."""
    tensors, config, _ = load_checkpoint(path, with_train_state=False)
    args = argparse.Namespace(preset="tiny", init=path, regime="control", stage="-", fusion=None, guide="cedirnet",
                              guide_source=config.get("guide_source"), layers=None, detach_guidance=False)
    if config.get("fusion"):
        args.regime, args.fusion = "explicit", config["fusion"]["mode"]
        args.layers = config["fusion"]["layers"]
    elif config.get("fusion_mode") == "hidden":
        args.regime, args.fusion = "explicit", "hidden"
    policy, _ = build_policy(args, None, (tensors, config), torch.device(device))
    return policy.eval(), config


# ----------------------------------------------------------------------------------------------------------
# CLI
# ----------------------------------------------------------------------------------------------------------

def parse_args(argv=None):
    ap = argparse.ArgumentParser(description="Train X-VLA in one of the thesis's regimes (see the module docstring).")
    ap.add_argument("--regime", required=True, choices=REGIMES, help="which experiment of §7.2 / §8.3 to run")
    ap.add_argument("--stage", default=None,
                    help="baseline: adapt (pickplace-orange adaptation) | task (default); implicit: 1 (decoder on the "
                         "frozen model, Eq. 38) | 2 (joint, Eq. 39, default)")
    ap.add_argument("--fusion", default=None, choices=FUSION_MODES,
                    help="explicit regime only: how G enters the action transformer (fusion.py); hidden = control")
    ap.add_argument("--init", default="scratch",
                    help="checkpoint folder to start from (ours, or a lerobot/xvla-base folder) or 'scratch'")
    ap.add_argument("--data", default=None, help="dataset folder (toy world from data.py generate, or LeRobot)")
    ap.add_argument("--out", required=True,
                    help="checkpoint folder to write (docs/conventions.md \"Checkpoints\" + metrics.csv, val.json)")
    ap.add_argument("--resume", action="store_true", help="continue the run in --out exactly where it stopped")
    ap.add_argument("--preset", default="tiny", choices=["tiny", "thesis"],
                    help="tiny: CPU toy-world scale; thesis: X-VLA-0.9B and the §7.2 numbers")
    ap.add_argument("--guide", default="cedirnet",
                    help="stage-1 decoders: cedirnet (Eq. 27), dino (Eq. 26) or cedirnet+dino (Eq. 25)")
    ap.add_argument("--guide-source", default="cedirnet", help="decoder whose tokens are injected (§5.3: cedirnet)")
    ap.add_argument("--layers", type=int, nargs="+", default=None,
                    help="selected-layer fusion: 0-based block indices (default 6 12 18 at depth 24, §8.3.2)")
    ap.add_argument("--detach-guidance", action="store_true",
                    help="explicit: stop L_act gradients at G, so the decoder learns from L_guide only")
    ap.add_argument("--freeze-vlm", action="store_true",
                    help="keep the VLM frozen whatever the regime (e.g. --fusion hidden with the explicit freezing)")
    ap.add_argument("--domain-id", type=int, default=None,
                    help="soft-prompt row for SO-101 (default: the --init checkpoint's, else num_domains-1 = 29)")
    ap.add_argument("--dino-weights", default=None, help="dinov2_vitb14_pretrain.pth for the real DINOv2 teacher")
    ap.add_argument("--cedirnet-maps", default=None, help="folder of real CeDiRNet maps (experts.CeDiRNetMapFolder)")
    ap.add_argument("--tokenizer", default=None, help="folder with the BART tokenizer files (full preset)")
    ap.add_argument("--val-fraction", type=float, default=0.1, help="held-out episodes (thesis §8.1)")
    ap.add_argument("--early-frames", type=int, default=0,
                    help="oversample the first N frames (7.5 Hz) of every training episode (0 = off): on the "
                         "multicolour task only those chunks depend on the colour word (our addition)")
    ap.add_argument("--early-repeat", type=int, default=1,
                    help="how many times as often those first frames are drawn (with --early-frames)")
    ap.add_argument("--num-workers", type=int, default=0, help="DataLoader workers per rank")
    ap.add_argument("--device", default=None, help="default: cuda:LOCAL_RANK when available, else cpu")
    ap.add_argument("--compile", action="store_true", help="torch.compile the policy (GPU runs)")
    ap.add_argument("--threads", type=int, default=0,
                    help="intra-op CPU threads (0: torch's default); 1 is fastest for tiny runs on a shared box")
    ap.add_argument("--wandb", default=None, help="also log to this Weights & Biases project (when installed)")
    g = ap.add_argument_group("overrides of the preset's TrainConfig")
    for name, typ, why in (("steps", int, "optimizer steps"), ("batch-size", int, "GLOBAL batch per step"),
                           ("grad-accum", int, "micro-steps per optimizer step"), ("lr", float, "peak lr"),
                           ("lr-min", float, "cosine end lr"), ("warmup", int, "linear warmup steps"),
                           ("decay-steps", int, "cosine horizon (0 = steps)"),
                           ("vlm-lr-mult", float, "VLM lr multiplier (X-VLA: 0.1)"),
                           ("grad-clip", float, "grad-norm clip (LeRobot X-VLA: 10)"),
                           ("weight-decay", float, "AdamW weight decay (LeRobot X-VLA: 0)"),
                           ("lambda-guide", float, "weight of L_guide (Eq. 39-40)"),
                           ("log-every", int, "steps between log lines"), ("val-every", int, "steps between validations"),
                           ("save-every", int, "steps between checkpoints"), ("val-batches", int, "max val batches"),
                           ("seed", int, "base seed (rank r uses seed + r)")):
        g.add_argument(f"--{name}", type=typ, default=None, help=why)
    return ap.parse_args(argv)


if __name__ == "__main__":
    try:
        run(parse_args())
    except (ValueError, KeyError, FileNotFoundError, FileExistsError) as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
