"""train.py -- every policy-training regime of the thesis in one script (§4, §6, §7.2, §8.3; Eq. 36-40).

A regime is a row of REGIMES below, printed at start-up: which parts train (the rest is frozen), which loss, the
thesis's (§7.2) and the tiny hyperparameters. --regime R --stage S picks row R/S (explicit: --fusion hidden picks
explicit/hidden, any other --fusion explicit/fusion). The model is policy.py's Policy; this file adds the loop.

The toy-world lineage in the thesis's order (tiny preset, CPU, each run a few minutes at most; --threads 1 is
fastest on a shared box; README.md lists the data commands and the multicolour baseline):
    python train.py --regime baseline --stage adapt --init scratch    --data data_cache/ppo --out runs/adapt
    python train.py --regime baseline --stage task  --init runs/adapt --data data_cache/ccf --out runs/base
    python train.py --regime implicit --stage 1 --guide cedirnet --init runs/base --data data_cache/ccf --out runs/dist
        (distill.py runs the same stage and adds Tables 9/10 and Figs. 8/9)
    python train.py --regime control            --init runs/base --data data_cache/ccf --out runs/control
    python train.py --regime implicit --stage 2 --init runs/dist --data data_cache/ccf --out runs/implicit
    python train.py --regime explicit --fusion concat --init runs/implicit --data data_cache/ccf --out runs/concat
        (likewise --fusion concat-gated | selected | selected-gated | hidden, the hidden-guidance control)
    python train.py --regime control --stage explicit --init runs/implicit --data data_cache/ccf --out runs/control4k
        (Table 12's "Baseline" row: the implicit checkpoint continued as long as the explicit runs, no guidance)
Full scale: --preset thesis (X-VLA-0.9B, §7.2), --init DIR_OF_lerobot/xvla-base, a LeRobot folder as --data,
--dino-weights / --cedirnet-maps for the real teachers; multi-GPU: torchrun --standalone --nproc_per_node=8
train.py --preset thesis ... (--batch-size stays the GLOBAL batch).
Resume exactly: the same command plus --resume (a flag left out keeps the saved value; a different one is refused,
except --steps and the log / val / save intervals). --out must be new, empty or (with --resume) this run's own;
--force writes into another folder. A non-finite batch, weight or loss stops the run before anything is saved.

Outputs in --out (docs/conventions.md "Checkpoints"): model.safetensors, config.json (configs, regime row, flags,
norm stats, domain id), the train state (optimizer, step, RNG; no pickle), metrics.csv, val.json (each validation's
position / orientation / gripper / guidance losses, Tables 2, 11, 12).

Optimisation: X-VLA's recipe as LeRobot's XVLAAdamW implements it (facts X7.6; the thesis used LeRobot, §7.2):
AdamW (0.9, 0.99), no weight decay, grad-norm clip 10, VLM lr x0.1, warmup then cosine. DEPARTURE: the 0.1 goes to
`vlm.` only (LeRobot's substring match also slows `transformer.vlm_proj`). Domain id: X-VLA has no SO-101 row
(facts X5, X7.7: 0-18 assigned, 20-27 commented out upstream); default num_domains - 1 (29), never assigned and not
19, the next id upstream would hand out; an --init checkpoint's id is kept unless --domain-id is given.

Choices where the thesis is silent (flagged where made): lambda_guide = 1; warmup 1000 (LeRobot's) for adaptation
and baseline, none for the §7.2 continuations; one constant lr where §7.2 gives one number; L_act reaches the
decoder through G unless --detach-guidance; the explicit-stage controls train what the fusion runs train (VLM
frozen; --train-vlm: the other reading); noise (t, eps) per global batch position from a per-step seed (DDP = one
process, --resume exact). "§x.y", "Eq. n", "Table n": the thesis; "facts Xn.n": docs/facts.md. B: batch per rank.
"""
import argparse
import contextlib
import csv
import io
import json
import math
import os
import random
import re
import sys
import time
import types
from dataclasses import dataclass, asdict, replace
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader

from machinery.checkpoints import save_checkpoint, load_checkpoint
from machinery.files import write_atomic
from model import XVLAConfig
from decoder import guide_loss
from fusion import MODES as _FUSION_MODES
from policy import ACT_TERMS, build_policy, make_tokenizer, Teachers, oracle_classes, to_device, flow_noise, evaluate

FUSIONS = tuple(m for m in _FUSION_MODES if m != "hidden")                  # how G enters (fusion.py)


# ---- The regime table: the one place a regime is defined (§4, §6.3, §7.2, §8.3) ----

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
        return dict(asdict(self), betas=list(self.betas))


# Tiny rows: TINY + the row. vlm_lr_mult 1: the tiny VLM starts from scratch, no pretrained representation for
# X-VLA's 0.1x to protect (measured: the multicolour baseline only grounded the colour word with the full lr).
# Continuations: a fresh AdamW on a trained policy at the thesis's 5e-5 with a warmup (cloth-corner-box, 16 trials:
# from a baseline grasping 15/16, 100 control steps at 5e-4 without warmup gave 3.5/16; at 5e-5 + 20 warmup, 16/16).
TINY = dict(batch_size=8, log_every=10, val_every=50, save_every=50, val_batches=8, vlm_lr_mult=1.0, warmup=20)
SHORT = dict(batch_size=16, lr=5e-5, lr_min=5e-5, warmup=0, val_every=500, save_every=500)   # §7.2 continuations
TINY_SHORT = dict(lr=5e-5, lr_min=5e-5)

# Columns. trains: the parts that get gradients (the rest is frozen). act / guide: L_act (Eq. 5) / L_guide (Eq. 25)
# in the loss. inject: G enters the action transformer (fusion.py). decoders: none | new (one per --guide) | need
# (the --init's) | kept (if any: then only measured). vlm_flag: --train-vlm may add the VLM (the other reading of
# the explicit-stage controls). thesis: §7.2 (fields not given keep TrainConfig's). tiny: the toy world.
REGIMES = {
    "baseline/adapt": dict(trains="vlm transformer", act=1, guide=0, inject=0, decoders="none",
                           loss="L_act (Eq. 37): adaptation on pickplace-orange",
                           thesis=dict(steps=45000, lr=1e-4, lr_min=1e-4, val_every=2500, save_every=2500),
                           tiny=dict(steps=300, lr=1e-3, lr_min=1e-3)),
    "baseline/task": dict(trains="vlm transformer", act=1, guide=0, inject=0, decoders="none", default=1,
                          loss="L_act (Eq. 37): the task baseline",       # §7.2: cosine to 1e-5 over 30K, stop at 15K
                          thesis=dict(steps=15000, lr=1e-4, lr_min=1e-5, decay_steps=30000),
                          tiny=dict(steps=200, lr=1e-3, lr_min=1e-4, decay_steps=400)),
    "implicit/1": dict(trains="decoder", act=0, guide=1, inject=0, decoders="new",  # §7.2: CeDiRNet 2.5K, DINOv2 3K
                       loss="L_guide (Eq. 38): decoder on the frozen model",
                       thesis=dict(steps=2500, steps_dino=3000, lr=1e-3, lr_min=1e-3, warmup=0, val_every=500,
                                   save_every=500),
                       tiny=dict(steps=150, lr=3e-3, lr_min=3e-3, warmup=0)),
    "implicit/2": dict(trains="vlm transformer decoder", act=1, guide=1, inject=0, decoders="need", default=1,
                       loss="L_act + λ L_guide (Eq. 39), native actions",
                       thesis=dict(SHORT, steps=3000), tiny=dict(TINY_SHORT, steps=100)),
    "control/implicit": dict(trains="vlm transformer", act=1, guide=0, inject=0, decoders="kept", default=1,
                             loss="L_act (Eq. 37): the +3K control (§8.3.1)",
                             thesis=dict(SHORT, steps=3000), tiny=dict(TINY_SHORT, steps=100)),
    "explicit/fusion": dict(trains="transformer decoder fusion", act=1, guide=1, inject=1, decoders="need",
                            loss="L_act(G) + λ L_guide (Eq. 40), VLM frozen",
                            thesis=dict(SHORT, steps=4000), tiny=dict(TINY_SHORT, steps=120)),
    "explicit/hidden": dict(trains="transformer decoder", act=1, guide=1, inject=0, decoders="need", vlm_flag=1,
                            loss="L_act + λ L_guide, nothing injected (§8.3.2)",
                            thesis=dict(SHORT, steps=4000), tiny=dict(TINY_SHORT, steps=120)),
    "control/explicit": dict(trains="transformer", act=1, guide=0, inject=0, decoders="kept", vlm_flag=1,
                             loss="L_act (Eq. 37): Table 12's +4K control",
                             thesis=dict(SHORT, steps=4000), tiny=dict(TINY_SHORT, steps=120)),
}
STAGES = {r: [k.split("/")[1] for k in REGIMES if k.startswith(r + "/")] for r in ("baseline", "implicit", "control")}


def train_preset(preset, key, guide="cedirnet"):
    """The row's hyperparameters at `preset` (thesis | tiny) as a TrainConfig (decay_steps 0 -> steps)."""
    hp = dict(REGIMES[key]["thesis"] if preset == "thesis" else dict(TINY, **REGIMES[key]["tiny"]))
    steps_dino = hp.pop("steps_dino", None)
    if steps_dino and guide != "cedirnet":                                   # a DINOv2 decoder is distilled longer
        hp["steps"] = steps_dino
    return TrainConfig(**hp)


def regime_table(current=None):
    hp = lambda c: f"{c.steps} x {c.batch_size}, lr {c.lr:g}" + (f"->{c.lr_min:g}" if c.lr_min != c.lr else "")
    lines = [f"  {'regime/stage':17s} {'trains':39s} {'decoders':8s} {'loss':48s} {'thesis (§7.2)':28s} tiny"]
    for k, r in REGIMES.items():
        trains = r["trains"] + (" (+vlm: --train-vlm)" if r.get("vlm_flag") else "")     # 39 characters at most
        lines.append(f"{'>' if k == current else ' '} {k:17s} {trains:39s} {r['decoders']:8s} {r['loss']:48s} "
                     f"{hp(train_preset('thesis', k)):28s} {hp(train_preset('tiny', k))}")
    return "\n".join(lines)


def lr_factor(step, cfg: TrainConfig):
    """Linear warmup to lr, then cosine from lr to lr_min over decay_steps (held at lr_min after). Multiplier on lr."""
    decay = cfg.decay_steps or cfg.steps
    if cfg.warmup > 0 and step < cfg.warmup:
        return (step + 1) / cfg.warmup
    p = min(1.0, (step - cfg.warmup) / max(1, decay - cfg.warmup))
    return (cfg.lr_min + 0.5 * (cfg.lr - cfg.lr_min) * (1 + math.cos(math.pi * p))) / cfg.lr


def total_loss(out, row, lambda_guide, lambdas=None):
    """The row's loss from the terms Policy returns (tensors or floats). Eq. 25: L_guide = sum_k lambda_k D_k."""
    guide = guide_loss({k[len("guide_"):]: v for k, v in out.items() if k.startswith("guide_")}, lambdas) \
        if row["guide"] else 0.0
    if not row["act"]:
        return guide                                                          # Eq. 38: L_guide alone
    return sum(out[k] for k in ACT_TERMS) + lambda_guide * guide              # Eq. 37 / 39 / 40


def make_optimizer(policy, tcfg):
    """AdamW, two groups: the VLM at vlm_lr_mult x lr, everything else at lr (facts X7.6)."""
    named = [(n.startswith("xvla.vlm."), p) for n, p in policy.named_parameters() if p.requires_grad]
    groups = [dict(params=ps, base_lr=tcfg.lr * m, lr=tcfg.lr * m) for ps, m in
              (([p for vlm, p in named if not vlm], 1.0), ([p for vlm, p in named if vlm], tcfg.vlm_lr_mult)) if ps]
    kw = dict(lr=tcfg.lr, betas=tuple(tcfg.betas), weight_decay=tcfg.weight_decay)
    try:                            # one fused kernel per group; torch < 2.4 has it on CUDA only: then the foreach form
        return torch.optim.AdamW(groups, fused=True, **kw)
    except RuntimeError:
        return torch.optim.AdamW(groups, foreach=True, **kw)


# ---- Data order and DDP ----

class BatchStream:
    """Endless micro-batches in DistributedSampler's order (seeded shuffle per epoch, the tail the ranks do not divide
    dropped, rank r takes every world-th); keyed by the global micro-step, so --resume continues mid-epoch exactly."""

    def __init__(self, dataset, micro_batch, rank, world, seed, num_workers, start_micro=0):
        self.per_epoch = len(dataset) // world // micro_batch
        if self.per_epoch == 0:
            raise ValueError(f"the training set has {len(dataset)} samples, fewer than one micro-batch of "
                             f"{micro_batch} per rank x {world} ranks; lower --batch-size or use more episodes")
        self.dataset, self.micro, self.rank, self.world, self.seed, self.workers = (dataset, micro_batch, rank, world,
                                                                                   seed, num_workers)
        self.epoch, offset = divmod(start_micro, self.per_epoch)
        self._start(offset)

    def _start(self, offset):
        g = torch.Generator().manual_seed(self.seed + self.epoch)
        order = torch.randperm(len(self.dataset), generator=g).tolist()
        mine = order[:len(order) // self.world * self.world][self.rank::self.world][offset * self.micro:]
        g = torch.Generator().manual_seed(self.seed + self.epoch)   # DataLoader draws its base seed from here,
        self.it = iter(DataLoader(self.dataset, batch_size=self.micro, sampler=mine, drop_last=True,  # not from
                                  num_workers=self.workers, generator=g))                          # torch's global RNG
        self.left = self.per_epoch - offset

    def __next__(self):
        if self.left == 0:
            self.epoch += 1
            self._start(0)
        self.left -= 1
        return next(self.it)


def setup_ddp():
    """The one DDP setup (nanoGPT pattern): torchrun sets RANK/LOCAL_RANK/WORLD_SIZE; one process per device."""
    if int(os.environ.get("RANK", -1)) == -1:
        return False, 0, 0, 1
    dist.init_process_group(backend="nccl" if torch.cuda.is_available() else "gloo")
    rank, local, world = dist.get_rank(), int(os.environ.get("LOCAL_RANK", 0)), dist.get_world_size()
    if torch.cuda.is_available():
        torch.cuda.set_device(local)
    return True, rank, local, world


def build_data(args, mcfg, tokenizer):
    """Training and held-out views of --data (split by episode, data.py), proprio stats from the training split."""
    from data import DataConfig, TrainView, open_dataset, split_episodes
    dcfg = replace(DataConfig.preset("full" if args.preset == "thesis" else "tiny"), image_size=mcfg.image_size,
                   chunk=mcfg.chunk, max_len=mcfg.max_text_len, val_fraction=args.val_fraction)
    if args.data is None or not os.path.isdir(args.data):
        raise FileNotFoundError(f"--data {args.data!r} is not a dataset folder; make one with e.g. "
                                f"`python data.py generate --task cloth-corner-fold --preset tiny --out {args.data}`")
    ds = open_dataset(args.data, tolerance_s=dcfg.tolerance_s)
    ds.load_all() if hasattr(ds, "load_all") else None
    tr_eps, va_eps = split_episodes(ds.num_episodes, dcfg.val_fraction, dcfg.seed)
    train = TrainView(ds, dcfg, tr_eps, tokenizer=tokenizer)
    val = TrainView(ds, dcfg, va_eps, stats=train.stats, tokenizer=tokenizer) if va_eps else None
    train.oversample_start(args.early_frames, args.early_repeat)   # training split only (default 0, 1: no change)
    ids = lambda eps: [int(ds.episodes[e]["episode_index"]) for e in eps]
    return train, val, dict(train.config_dict(), data=os.path.abspath(args.data), train_episodes=ids(tr_eps),
                            val_episodes=ids(va_eps))


def make_teachers(args, policy, config, device):
    """Teacher targets for the run's decoders (None without decoders); memory cache at toy scale only."""
    return None if not len(policy.decoders) else Teachers(
        policy.decoders, args.dino_weights, args.cedirnet_maps, num_classes=config["oracle_num_classes"],
        device=args.teacher_device or device, cache_dir=args.teacher_cache, memory=args.preset == "tiny")


# ---- The run folder: what may be written where, metrics, checkpoints, RNG ----

TOKENIZER_FILES = ("tokenizer.json", "vocab.json", "merges.txt", "tokenizer_config.json")
METRIC_COLUMNS = ["step", "split", "lr", "total", "act", "position_loss", "rotate6D_loss", "gripper_loss",
                  "guide_cedirnet", "guide_dino", "samples", "seconds"]
# flags that define a run: --resume refuses a different value (None = not given: the saved value is used)
RUN_FLAGS = ("regime", "stage", "fusion", "init", "data", "preset", "guide", "guide_source", "layers",
             "detach_guidance", "freeze_vlm", "train_vlm", "domain_id", "val_fraction", "early_frames", "early_repeat",
             "lambdas", "num_classes", "dino_weights", "cedirnet_maps")
MAY_CHANGE = ("steps", "log_every", "val_every", "save_every", "val_batches")   # applied on --resume


def run_flags(args):
    path = lambda v: os.path.abspath(v) if v not in (None, "scratch") else v
    return {k: path(getattr(args, k)) if k in ("init", "data", "dino_weights", "cedirnet_maps") else getattr(args, k)
            for k in RUN_FLAGS}


def check_out(args):
    """--out is new or empty, or (--resume) a train.py run folder; anything else only with --force. Reads only."""
    out, conf = args.out, {}
    if os.path.exists(out) and not os.path.isdir(out):
        raise FileExistsError(f"--out {out} is a file; choose a folder")
    entries = sorted(os.listdir(out)) if os.path.isdir(out) else []
    if {"model.safetensors", "config.json"} <= set(entries):
        try:
            conf = json.loads(Path(out, "config.json").read_text(encoding="utf-8"))
        except ValueError:
            pass                                                              # unreadable: not ours
    ours = isinstance(conf, dict) and {"regime", "train", "args"} <= set(conf)
    if args.resume and not ours:
        raise FileNotFoundError(f"--resume: {out} holds no train.py checkpoint; start the run without --resume")
    logs = {"metrics.csv", "val.json", *TOKENIZER_FILES}                   # a run stopped before its first checkpoint:
    ours_early = "metrics.csv" in entries and set(entries) <= logs | {e for e in entries if e.startswith(".")} and \
        Path(out, "metrics.csv").read_text().splitlines()[:1] == [",".join(METRIC_COLUMNS)]      # it starts afresh
    if args.resume or not entries or args.force or ours_early:
        return
    raise FileExistsError(f"--out {out} already holds a train.py run (step {conf.get('step')}); pass --resume to "
                          f"continue it, --force to start over in it, or choose another --out (nothing was changed)"
                          if ours else
                          f"--out {out} is not empty and not a train.py run folder ({', '.join(entries[:4])}"
                          f"{', ...' if len(entries) > 4 else ''}); choose a new or empty folder, or pass --force to "
                          f"write into it (nothing was changed)")


def resume_config(args, saved, state):
    """The saved run's TrainConfig with the MAY_CHANGE flags applied; any other differing flag is refused."""
    prev = saved.get("args", {})
    for k, mine in run_flags(args).items():
        if mine is None and prev.get(k) is not None:
            setattr(args, k, prev[k])                                         # not given: the saved value
        elif mine != prev.get(k):
            raise ValueError(f"--resume: {args.out} was trained with --{k.replace('_', '-')} {prev.get(k)!r}, this "
                             f"command gives {mine!r}; rerun with the saved value or start a new --out")
    tsaved = dict(saved["train"], betas=tuple(saved["train"]["betas"]))
    for k, given in ((k, getattr(args, k, None)) for k in tsaved):
        if given is not None and k not in MAY_CHANGE and given != tsaved[k]:
            raise ValueError(f"--resume: {args.out} was trained with --{k.replace('_', '-')} {tsaved[k]}, this "
                             f"command gives {given}; only --steps and the --*-every / --val-batches intervals may "
                             f"change on --resume")
    tcfg = replace(TrainConfig(**tsaved), **{k: getattr(args, k) for k in MAY_CHANGE if getattr(args, k) is not None})
    if tcfg.steps < int(state["step"]):
        raise ValueError(f"--resume: {args.out} is already at step {state['step']}; pass --steps above that")
    return tcfg


def write_rows(out_dir, rows, vals):
    """metrics.csv and val.json, rewritten whole through write_atomic (a crash leaves the old or the new)."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=METRIC_COLUMNS, extrasaction="ignore")
    w.writeheader()
    w.writerows([{k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in r.items()} for r in rows])
    write_atomic(os.path.join(out_dir, "metrics.csv"), buf.getvalue())
    write_atomic(os.path.join(out_dir, "val.json"), json.dumps(vals, indent=2))


def read_metrics(out_dir, split="train"):
    """metrics.csv -> list of dict rows of one split (floats), for tests, plots and resuming."""
    path = os.path.join(out_dir, "metrics.csv")
    if not os.path.isfile(path):
        return []
    with open(path, newline="") as f:
        return [{k: (float(v) if v not in ("", None) and k != "split" else v) for k, v in r.items()}
                for r in csv.DictReader(f) if split is None or r["split"] == split]


def copy_tokenizer(args, out_dir):
    """Carry the BART tokenizer files along, so eval.py / the next stage find them next to the weights."""
    src = args.tokenizer or (args.init if args.init not in (None, "scratch") else None)
    for f in TOKENIZER_FILES:
        if src and os.path.isfile(os.path.join(src, f)) and os.path.abspath(src) != os.path.abspath(out_dir):
            with open(os.path.join(src, f), "rb") as fh:
                write_atomic(os.path.join(out_dir, f), fh.read())


def capture_rng(device):
    """Every RNG state as tensors and numbers (the train state is stored without pickle)."""
    _, keys, pos, has_gauss, gauss = np.random.get_state()
    version, state, py_gauss = random.getstate()
    st = {"torch": torch.get_rng_state(), "numpy": [torch.from_numpy(keys.astype(np.int64)), int(pos), int(has_gauss),
                                                    float(gauss)], "python": [version, torch.tensor(state), py_gauss]}
    if device.type == "cuda":
        st["cuda"] = torch.cuda.get_rng_state(device)
    return st


def restore_rng(st, device):
    (keys, pos, has_gauss, gauss), (version, state, py_gauss) = st["numpy"], st["python"]
    torch.set_rng_state(st["torch"])
    np.random.set_state(("MT19937", keys.numpy().astype(np.uint32), pos, has_gauss, gauss))
    random.setstate((version, tuple(state.tolist()), py_gauss))
    if device.type == "cuda" and "cuda" in st:
        torch.cuda.set_rng_state(st["cuda"], device)


# ---- The run: setup -> loop -> save ----

def start_point(args, key, world):
    """(train state, init (tensors, config), TrainConfig): --resume reads --out, else --init and the row + flags."""
    if args.resume:
        tensors, saved, state = load_checkpoint(args.out, config_check=XVLAConfig.from_json)
        if state is None:
            raise FileNotFoundError(f"--resume: {args.out} holds no train state; start the run without --resume")
        tcfg, init = resume_config(args, saved, state), (tensors, saved)
    else:
        if args.init != "scratch" and not os.path.isdir(args.init):
            raise FileNotFoundError(f"--init {args.init!r} is neither 'scratch' nor a checkpoint folder; train the "
                                    f"stage before it first (see the commands at the top of train.py)")
        state, init = None, (load_checkpoint(args.init, with_train_state=False, config_check=XVLAConfig.from_json)[:2]
                             if args.init != "scratch" else None)
        tcfg = replace(train_preset(args.preset, key, args.guide),
                       **{k: getattr(args, k) for k in asdict(TrainConfig()) if getattr(args, k, None) is not None})
    if tcfg.batch_size % (world * tcfg.grad_accum):
        raise ValueError(f"--batch-size {tcfg.batch_size} must be divisible by ranks ({world}) x --grad-accum "
                         f"({tcfg.grad_accum})")
    return state, init, tcfg


def setup(args, key, data, config_extra, ddp, rank, local, world):
    """Everything a run needs, in one namespace: config, policy, data stream, teachers, optimizer, output rows."""
    r = types.SimpleNamespace(args=args, key=key, ddp=ddp, rank=rank, world=world, t0=time.time(),
                              log=print if rank == 0 else (lambda *a, **k: None))
    r.device = device = torch.device(args.device or (f"cuda:{local}" if torch.cuda.is_available() else "cpu"))
    torch.set_num_threads(args.threads or torch.get_num_threads())
    check_out(args)
    row = r.row = REGIMES[key]
    state, init, tcfg = start_point(args, key, world)
    r.tcfg, icfg = tcfg, init[1] if init is not None else {}
    for seed_all in (torch.manual_seed, np.random.seed, random.seed):
        seed_all(tcfg.seed + rank)                                            # per-rank seed offset (nanoGPT)
    if device.type == "cuda":
        torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = True
    parts = set(row["trains"].split()) - ({"vlm"} if args.freeze_vlm else set())      # the row's parts, and the
    parts |= {"vlm"} if args.train_vlm else set()                                    # flags' changes to them
    policy, mcfg = build_policy(init, device, preset=args.preset, decoders=row["decoders"], guide=args.guide.split("+"),
                                full_dino=bool(args.dino_weights), fusion_mode=args.fusion if row["inject"] else None,
                                layers=args.layers, guide_source=args.guide_source, parts=parts, use_act=row["act"],
                                detach_guidance=args.detach_guidance, cache_z=args.cache_z,
                                source=f"--init {args.out if args.resume else args.init}")
    r.policy = policy
    r.lambdas = {k: float(v) for k, _, v in (kv.partition("=") for kv in args.lambdas.split(",") if kv)}
    if set(r.lambdas) - set(policy.decoders):
        raise ValueError(f"--lambdas names {sorted(set(r.lambdas) - set(policy.decoders))}, but this run's decoders "
                         f"are {sorted(policy.decoders)}")
    r.domain_id = args.domain_id if args.domain_id is not None else icfg.get("domain_id", mcfg.num_domains - 1)
    if not 0 <= r.domain_id < mcfg.num_domains:
        raise ValueError(f"--domain-id {r.domain_id} is outside the model's {mcfg.num_domains} soft-prompt rows")
    train_set, val_set, data_conf = data or build_data(args, mcfg, make_tokenizer(mcfg, args.tokenizer or (
        args.init if args.init != "scratch" else None)))
    micro, r.start = tcfg.batch_size // world // tcfg.grad_accum, int(state["step"]) if state else 0
    r.stream = BatchStream(train_set, micro, rank, world, tcfg.seed, args.num_workers, r.start * tcfg.grad_accum)
    r.val_loader = (DataLoader(val_set, batch_size=micro, shuffle=False, num_workers=args.num_workers)
                    if val_set is not None and rank == 0 else None)
    r.config = {"model": mcfg.to_dict(), "regime": args.regime, "stage": args.stage, "fusion_mode": args.fusion,
                "freeze_vlm": args.freeze_vlm, "trainable": sorted(policy.parts), "args": run_flags(args),
                "regime_row": {k: row[k] for k in ("trains", "loss", "decoders")}, "train": tcfg.to_dict(),
                "fusion": policy.fusion.cfg.to_dict() if policy.fusion is not None else None,
                "decoders": {n: d.cfg.to_dict() for n, d in policy.decoders.items()}, "domain_id": r.domain_id,
                "guide_source": policy.guide_source, "guide": args.guide if len(policy.decoders) else None,
                "norm_stats": {k: data_conf[k] for k in ("proprio_mean", "proprio_std") if k in data_conf},
                "data": data_conf, "oracle_num_classes": args.num_classes or oracle_classes(icfg),
                "init": args.init if state is None else icfg.get("init"),
                "run": f"explicit/{args.fusion}" if args.regime == "explicit" else key,
                # lineage: the runs this checkpoint descends from (adaptation -> baseline -> ... -> this one)
                "lineage": icfg.get("lineage", []) + ([icfg["run"]] if "run" in icfg and state is None else []),
                **(config_extra or {})}
    r.teachers = make_teachers(args, policy, r.config, device)
    r.opt = make_optimizer(policy, tcfg)
    if state is not None:
        sd = state["optimizer"]                       # parameter ids as ints (a JSON-backed store gives strings)
        r.opt.load_state_dict(dict(sd, state={int(k): v for k, v in sd["state"].items()}))
    vjson = Path(args.out, "val.json")                                        # rows up to the checkpoint's step
    r.rows = [x for x in read_metrics(args.out, None) if x["step"] <= r.start] if state else []
    r.vals = [v for v in json.loads(vjson.read_text()) if v["step"] <= r.start] if state and vjson.is_file() else []
    r.log(f"{regime_table(key)}\nregime {key} fusion {args.fusion} | model {mcfg.hidden}x{mcfg.depth} | {world} "
          f"rank(s) x {tcfg.grad_accum} micro-steps x {micro} = batch {tcfg.batch_size} | device {device} | domain id "
          f"{r.domain_id} | steps {r.start} -> {tcfg.steps}\n{parameter_table(policy)}")
    if rank == 0:
        os.makedirs(args.out, exist_ok=True)
        copy_tokenizer(args, args.out)                                       # so eval.py / the next stage find it
    r.model = torch.compile(policy) if args.compile else policy
    if ddp:
        r.model = torch.nn.parallel.DistributedDataParallel(r.model,
                                                            device_ids=[local] if device.type == "cuda" else None)
    if state is not None:
        if len(state["rng"]) != world:
            r.log(f"note: {args.out} was saved by {len(state['rng'])} rank(s), resuming on {world}: RNG streams "
                  f"restart from rank 0's (the data order and flow-matching noise stay exact)")
        restore_rng(state["rng"][rank] if len(state["rng"]) == world else state["rng"][0], device)
    r.wb = None
    if rank == 0 and args.wandb:
        try:
            import wandb
            r.wb = wandb.init(project=args.wandb, config=r.config, resume="allow")
        except ImportError:
            r.log("--wandb given but wandb is not installed: logging to metrics.csv only")
    r.autocast = (lambda: torch.autocast("cuda", dtype=torch.bfloat16)) if device.type == "cuda" else \
        contextlib.nullcontext                                                # bf16 on GPU only, fp32 on CPU
    r.trainable, r.saved_step = [p for p in policy.parameters() if p.requires_grad], r.start
    r.first_bad = torch.full((), 2 ** 62, dtype=torch.int64, device=device)  # first non-finite step, on the device
    policy.train()
    return r


def parameter_table(policy):
    mods = [(n, m) for n, m in policy.part_modules().items() if n != "decoder"]
    mods[2:2] = [(f"decoder.{n}", d) for n, d in policy.decoders.items()]
    count = lambda m, trainable: sum(p.numel() for p in m.parameters() if p.requires_grad or not trainable)
    return "\n".join([f"{'module':22s} {'trainable':>14s} {'total':>14s}"] +
                     [f"{n:22s} {count(m, True):14,d} {count(m, False):14,d}" for n, m in mods])


def train_step(r, step, keep):
    """One optimizer step over grad_accum micro-batches. The losses stay on the device (no host sync) unless
    `keep` (a logging step): then their means over the micro-steps come back as floats."""
    tcfg, sums, finite = r.tcfg, {}, torch.ones((), dtype=torch.bool, device=r.device)
    for g in r.opt.param_groups:                                              # warmup + cosine (lr_factor)
        g["lr"] = g["base_lr"] * lr_factor(step, tcfg)
    for m in range(tcfg.grad_accum):
        cpu = next(r.stream)
        targets = r.teachers(cpu, r.device) if r.teachers is not None else {}
        batch = to_device(cpu, r.device, r.domain_id)
        B, cfg = batch["action"].shape[0], r.policy.xvla.cfg
        positions = torch.arange(B) * r.world + r.rank                       # this rank's slots in the global batch
        t, eps = flow_noise(tcfg.seed, step, m, positions, B * r.world, cfg.chunk, cfg.action_dim, r.device)
        if r.ddp:
            r.model.require_backward_grad_sync = m == tcfg.grad_accum - 1
        with r.autocast():
            out = r.model(batch, t, eps, targets)
        total = total_loss(out, r.row, tcfg.lambda_guide, r.lambdas)
        (total / tcfg.grad_accum).backward()
        finite = finite & torch.isfinite(total.detach())
        if keep:
            terms = dict(out, act=sum(out[k] for k in ACT_TERMS if k in out), total=total)
            for k, v in terms.items():
                sums[k] = sums.get(k, 0.0) + float(v.detach() if torch.is_tensor(v) else v) / tcfg.grad_accum
    gnorm = torch.nn.utils.clip_grad_norm_(r.trainable, tcfg.grad_clip)
    r.first_bad = torch.where(finite & torch.isfinite(gnorm), r.first_bad, torch.clamp(r.first_bad, max=step + 1))
    r.opt.step()
    r.opt.zero_grad(set_to_none=True)
    return sums, gnorm, r.opt.param_groups[0]["lr"]


def check_finite(r, step):
    """Stop before anything is written once a loss or gradient went NaN/inf (one host sync, at log/val/save)."""
    bad = r.first_bad.clone()
    if r.ddp:
        dist.all_reduce(bad, op=dist.ReduceOp.MIN)
    if int(bad) <= step:
        raise ValueError(f"the loss or gradient became NaN/inf at step {int(bad)}; stopped before saving, "
                         f"{r.args.out} keeps step {r.saved_step}; lower --lr or check --data")


def log_train(r, step, sums, gnorm, lr):
    keys = sorted(sums)
    vals = torch.tensor([sums[k] for k in keys], dtype=torch.float64)
    if r.ddp:                                                                 # mean over ranks for the log
        dist.all_reduce(vals)
    vals /= r.world
    row, dt = dict(zip(keys, vals.tolist())), time.time() - r.t0
    if r.rank == 0:
        r.rows.append(dict(row, step=step, split="train", lr=lr, seconds=dt))
        write_rows(r.args.out, r.rows, r.vals)
    if r.wb is not None:
        r.wb.log({f"train/{k}": v for k, v in row.items()} | {"lr": lr}, step=step)
    r.log(f"step {step:6d} | loss {row['total']:.4f} | " + " ".join(f"{k} {row[k]:.4g}" for k in keys if k != "total")
          + f" | gnorm {float(gnorm):.3g} | lr {lr:.3g} | {dt:.1f}s")


def validate(r, step, lr):
    res = evaluate(r.policy, r.val_loader, r.teachers, r.device, r.domain_id, r.tcfg.val_batches, r.tcfg.seed,
                   r.autocast)
    res["total"] = total_loss(res, r.row, r.tcfg.lambda_guide, r.lambdas)
    r.rows.append(dict(res, step=step, split="val", lr=lr))
    r.vals.append(dict(res, step=step))
    write_rows(r.args.out, r.rows, r.vals)
    r.log(f"val  step {step:6d} | " + " ".join(f"{k} {v:.4g}" for k, v in res.items() if k != "samples"))


def save(r, step):
    rng = [capture_rng(r.device)] * (1 if not r.ddp else r.world)
    if r.ddp:                                                                 # every rank's RNG, for an exact resume
        dist.all_gather_object(rng, rng[0])
    if r.rank == 0:
        ts = {"step": step, "optimizer": r.opt.state_dict(), "rng": rng, "train": r.tcfg.to_dict()}
        save_checkpoint(r.args.out, r.policy.checkpoint_tensors(), dict(r.config, step=step), ts)
    r.saved_step = step


def run(args, data=None, config_extra=None):
    """One training run: setup -> loop (log / validate / save on schedule) -> done. `data` = (train_set, val_set or
    None, data_config) replaces --data (tests); `config_extra` is merged into config.json (distill.py)."""
    key = check_args(args)
    ddp, rank, local, world = setup_ddp()
    try:
        r = setup(args, key, data, config_extra, ddp, rank, local, world)
        tc = r.tcfg
        for step in range(r.start, tc.steps):
            n = step + 1
            is_log, is_val, is_save = (n % tc.log_every == 0 or n == tc.steps or n == r.start + 1,
                                       n % tc.val_every == 0 or n == tc.steps, n % tc.save_every == 0 or n == tc.steps)
            sums, gnorm, lr = train_step(r, step, keep=is_log)
            if is_log or is_val or is_save:
                check_finite(r, n)
            if is_log:
                log_train(r, n, sums, gnorm, lr)
            if is_val and r.val_loader is not None:                          # rank 0, when there is a val split
                validate(r, n, lr)
            if is_save:
                save(r, n)
        r.log(f"done: {args.out} (step {tc.steps})")
        return r.policy
    finally:
        if ddp and dist.is_initialized():
            dist.destroy_process_group()


# ---- CLI: every value-taking flag is checked before any work ----

def check_args(args):
    """One line naming the bad value, before anything is read or written (ValueError -> exit 2); -> the row key."""
    def need(ok, flag, v, what):
        if not ok:
            raise ValueError(f"--{flag.replace('_', '-')} {v}: {what}")
    for k, lo in (("steps", 1), ("batch_size", 1), ("grad_accum", 1), ("log_every", 1), ("val_every", 1),
                  ("save_every", 1), ("val_batches", 1), ("warmup", 0), ("decay_steps", 0), ("early_frames", 0),
                  ("early_repeat", 1), ("num_workers", 0), ("threads", 0), ("domain_id", 0), ("num_classes", 1)):
        need(getattr(args, k) is None or getattr(args, k) >= lo, k, getattr(args, k), f"must be an integer >= {lo}")
    for k, lo in (("lr", None), ("grad_clip", None), ("lr_min", 0), ("vlm_lr_mult", 0), ("weight_decay", 0),
                  ("lambda_guide", 0), ("val_fraction", 0)):
        v = getattr(args, k)
        need(v is None or math.isfinite(v) and (v >= 0 if lo == 0 else v > 0), k, v,
             f"must be a finite number {'>= 0' if lo == 0 else '> 0'}")
    need(args.val_fraction < 1, "val_fraction", args.val_fraction, "must be below 1 (the share of episodes held out)")
    need(args.seed is None or 0 <= args.seed < 2 ** 32 - 4096, "seed", args.seed, "must be in [0, 2^32 - 4096)")
    need(not args.layers or min(args.layers) >= 0, "layers", " ".join(map(str, args.layers or [])), "0-based, >= 0")
    for name, _, v in (kv.partition("=") for kv in args.lambdas.split(",") if kv):
        need(name and re.fullmatch(r"\d+(\.\d*)?(e-?\d+)?", v), "lambdas", f"{name}={v}", "expected name=number >= 0")
    for flag, isdir in (("dino_weights", False), ("cedirnet_maps", True), ("tokenizer", True)):
        path = getattr(args, flag)
        need(path is None or (os.path.isdir(path) if isdir else os.path.isfile(path)), flag, path, "does not exist" +
             (" (dinov2_vitb14_pretrain.pth, the official DINOv2 ViT-B/14 weights)" if flag == "dino_weights" else ""))
    need(set(args.guide.split("+")) <= {"cedirnet", "dino"}, "guide", args.guide, "use cedirnet, dino or cedirnet+dino")
    if args.stage is None:
        args.stage = next((k.split("/")[1] for k, r in REGIMES.items() if k.startswith(args.regime + "/")
                           and r.get("default")), "-")
    if args.regime == "explicit":
        need(args.fusion in FUSIONS + ("hidden",), "fusion", args.fusion, f"--regime explicit needs one of "
             f"{', '.join(FUSIONS + ('hidden',))}")
        need(args.stage == "-", "stage", args.stage, "does not exist for --regime explicit; --fusion picks the row")
    else:
        need(args.stage in STAGES[args.regime], "stage", repr(args.stage), f"does not exist for --regime "
             f"{args.regime}; use one of {', '.join(STAGES[args.regime])}")
        need(args.fusion is None, "fusion", args.fusion, "only applies to --regime explicit")
    key = f"explicit/{'hidden' if args.fusion == 'hidden' else 'fusion'}" if args.regime == "explicit" else \
        f"{args.regime}/{args.stage}"
    if args.train_vlm and (args.freeze_vlm or not REGIMES[key].get("vlm_flag")):
        raise ValueError(f"--train-vlm applies to the explicit-stage controls (explicit/hidden, control/explicit) "
                         f"without --freeze-vlm, not to {key}")
    if args.resume and args.force:
        raise ValueError("--resume continues the run in --out, --force starts over in it: give one of them")
    return key


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description="Train X-VLA in one of the thesis's regimes (see the module docstring).")
    A = ap.add_argument
    A("--regime", required=True, choices=("baseline", "control", "implicit", "explicit"),
      help="which experiment of §7.2 / §8.3 (a row of the table printed at start-up)")
    A("--stage", default=None, help="baseline: adapt | task (default); implicit: 1 (decoder on the frozen model, "
      "Eq. 38) | 2 (joint, Eq. 39, default); control: implicit (+3K, default) | explicit (Table 12's +4K)")
    A("--fusion", default=None, choices=FUSIONS + ("hidden",), help="explicit only: how G enters the action "
      "transformer (fusion.py); hidden: the control, nothing injected")
    A("--init", default="scratch", help="checkpoint folder to start from (ours, or lerobot/xvla-base) or 'scratch'")
    A("--data", default=None, help="dataset folder (toy world from data.py generate, or LeRobot)")
    A("--out", required=True, help="run folder to write: new, empty, or this run's with --resume")
    A("--resume", action="store_true", help="continue the run in --out exactly where it stopped")
    A("--force", action="store_true", help="write into a non-empty --out that is not this run's")
    A("--preset", default="tiny", choices=["tiny", "thesis"], help="tiny: CPU toy world; thesis: X-VLA-0.9B, §7.2")
    A("--guide", default="cedirnet", help="stage-1 decoders: cedirnet (Eq. 27), dino (Eq. 26), cedirnet+dino (Eq. 25)")
    A("--lambdas", default="", help="Eq. 25 weights lambda_k as name=value,... (default 1 each)")
    A("--guide-source", default="cedirnet", help="decoder whose tokens are injected (§5.3: cedirnet)")
    A("--layers", type=int, nargs="+", default=None, help="selected-layer fusion: 0-based blocks (6 12 18 at full)")
    A("--detach-guidance", action="store_true", help="explicit: L_act gradients stop at G (decoder: L_guide only)")
    A("--freeze-vlm", action="store_true", help="keep the VLM frozen whatever the regime")
    A("--train-vlm", action="store_true", help="explicit-stage controls: train the VLM too (§8.3.2's 'retains the "
      "auxiliary regularization' read literally; then not parameter-matched with the fusion runs)")
    A("--domain-id", type=int, default=None, help="soft-prompt row (default: the --init's, else num_domains-1)")
    A("--dino-weights", default=None, help="dinov2_vitb14_pretrain.pth for the real DINOv2 teacher")
    A("--cedirnet-maps", default=None, help="folder of real CeDiRNet maps (experts.CeDiRNetMapFolder)")
    A("--num-classes", type=int, default=None, help="toy DINO oracle: classes of its projection (default: --init's)")
    A("--teacher-cache", default=None, help="folder to keep teacher targets across runs (.npy)")
    A("--teacher-device", default=None, help="device of the DINOv2 teacher (default: --device)")
    A("--cache-z", action="store_true", help="frozen VLM: keep each frame's VLM tokens in memory (exact, faster)")
    A("--tokenizer", default=None, help="folder with the BART tokenizer files (full preset)")
    A("--val-fraction", type=float, default=0.1, help="held-out episodes (thesis §8.1)")
    A("--early-frames", type=int, default=0, help="oversample the first N frames (7.5 Hz) of each training episode: "
      "on the multicolour task only those chunks depend on the colour word (our addition; 0 = off)")
    A("--early-repeat", type=int, default=1, help="how many times as often those frames are drawn")
    A("--num-workers", type=int, default=0, help="DataLoader workers per rank")
    A("--device", default=None, help="default: cuda:LOCAL_RANK when available, else cpu")
    A("--compile", action="store_true", help="torch.compile the policy (GPU runs)")
    A("--threads", type=int, default=0, help="CPU threads (0: torch's default); 1 is fastest for tiny runs")
    A("--wandb", default=None, help="also log to this Weights & Biases project (when installed)")
    for name, typ, why in (("steps", int, "optimizer steps"), ("batch-size", int, "GLOBAL batch per step"),
                           ("grad-accum", int, "micro-steps per step"), ("lr", float, "peak lr"), ("lr-min", float,
                           "cosine end lr"), ("warmup", int, "linear warmup steps"), ("decay-steps", int, "cosine "
                           "horizon (0 = steps)"), ("vlm-lr-mult", float, "VLM lr multiplier (X-VLA: 0.1)"),
                           ("grad-clip", float, "grad-norm clip (10)"), ("weight-decay", float, "AdamW weight decay"),
                           ("lambda-guide", float, "L_guide weight (Eq. 39-40)"), ("log-every", int, "log interval"),
                           ("val-every", int, "validation interval"), ("save-every", int, "checkpoint interval"),
                           ("val-batches", int, "max val batches"), ("seed", int, "seed (rank r: seed + r)")):
        A(f"--{name}", type=typ, default=None, help=f"override the regime's {why}")
    return ap.parse_args(argv)


if __name__ == "__main__":
    try:
        run(parse_args())
    except (ValueError, KeyError, FileNotFoundError, FileExistsError) as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
