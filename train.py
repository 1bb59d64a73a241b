"""train.py -- every policy-training regime of the thesis in one script (§4, §6, §7.2, §8.3; Eq. 36-40).

A regime is a row of REGIMES below, printed at start-up: which parts train (the rest is frozen), which loss, the
thesis's (§7.2) and the tiny hyperparameters (recipe.py's, for the data's toy task: the numbers behind the README's
Results). --regime R --stage S picks row R/S (explicit: --fusion hidden picks explicit/hidden, any other --fusion
explicit/fusion). The model is policy.py's Policy; this file adds the loop.

The toy-world lineage in the thesis's order, as reproduce.py trains it (tiny preset, CPU, minutes per run;
--threads 1 is fastest on a shared box; README.md lists the data commands and the multicolour baseline):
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
import math
import os
import random
import sys
import time
from dataclasses import dataclass, asdict, replace

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel as DDP
from torch.utils.data import DataLoader

import recipe
from machinery.checkpoints import save_checkpoint, load_checkpoint
from model import XVLAConfig
from decoder import guide_loss
from fusion import MODES
from policy import ACT_TERMS, build_policy, make_tokenizer, Teachers, oracle_classes, to_device, flow_noise, evaluate
from data import toy_task
from machinery.runs import (BatchStream, RunLog, check_flags, claim_out, copy_tokenizer, dropout_noise, gather_rng,
                            need, parameter_table, restore_train_state, resume_config, run_flags, stop_if_non_finite)
from machinery.zstore import fill_z_cache

FUSIONS = MODES + ("hidden",)           # --fusion: how G enters (fusion.py), or hidden: nothing injected (a control)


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
    fusion_lr_mult: float = 1.0   # the NEW fusion parameters (P_g, E_pos^g, gates) at this x lr (ours; thesis silent)
    betas: tuple = (0.9, 0.99)    # LeRobot XVLAAdamW (facts X7.6); official X-VLA uses (0.9, 0.95)
    weight_decay: float = 0.0     # LeRobot XVLAAdamW
    grad_clip: float = 10.0       # LeRobot XVLAAdamW (official X-VLA: 1.0)
    lambda_guide: float = 1.0     # Eq. 39-40; the thesis gives no value (our choice)
    vision_dropout: float = 0.0   # share of samples acting on G alone, no Z (ours, not the thesis: recipe.STUDY)
    log_every: int = 50
    val_every: int = 1000
    save_every: int = 1000
    val_batches: int = 50         # at most this many validation batches per validation
    seed: int = 1337

    def to_dict(self):
        return dict(asdict(self), betas=list(self.betas))


SHORT = dict(batch_size=16, lr=5e-5, lr_min=5e-5, warmup=0, val_every=500, save_every=500)   # §7.2 continuations

# Columns. trains: the parts that get gradients (the rest is frozen). act / guide: L_act (Eq. 5) / L_guide (Eq. 25)
# in the loss. inject: G enters the action transformer (fusion.py). decoders: none | new (one per --guide) | need
# (the --init's) | kept (if any: then only measured). vlm_flag: --train-vlm may add the VLM (the other reading of
# the explicit-stage controls). thesis: §7.2 (fields not given keep TrainConfig's); tiny: recipe.py's TRAIN[key].
REGIMES = {
    "baseline/adapt": dict(trains="vlm transformer", act=1, guide=0, inject=0, decoders="none",
                           loss="L_act (Eq. 37): adaptation on pickplace-orange",
                           thesis=dict(steps=45000, lr=1e-4, lr_min=1e-4, val_every=2500, save_every=2500)),
    "baseline/task": dict(trains="vlm transformer", act=1, guide=0, inject=0, decoders="none", default=1,
                          loss="L_act (Eq. 37): the task baseline",       # §7.2: cosine to 1e-5 over 30K, stop at 15K
                          thesis=dict(steps=15000, lr=1e-4, lr_min=1e-5, decay_steps=30000)),
    "implicit/1": dict(trains="decoder", act=0, guide=1, inject=0, decoders="new",  # §7.2: CeDiRNet 2.5K, DINOv2 3K
                       loss="L_guide (Eq. 38): decoder on the frozen model",
                       thesis=dict(steps=2500, steps_dino=3000, lr=1e-3, lr_min=1e-3, warmup=0, val_every=500,
                                   save_every=500)),
    "implicit/2": dict(trains="vlm transformer decoder", act=1, guide=1, inject=0, decoders="need", default=1,
                       loss="L_act + λ L_guide (Eq. 39), native actions", thesis=dict(SHORT, steps=3000)),
    "control/implicit": dict(trains="vlm transformer", act=1, guide=0, inject=0, decoders="kept", default=1,
                             loss="L_act (Eq. 37): the +3K control (§8.3.1)", thesis=dict(SHORT, steps=3000)),
    "explicit/fusion": dict(trains="transformer decoder fusion", act=1, guide=1, inject=1, decoders="need",
                            loss="L_act(G) + λ L_guide (Eq. 40), VLM frozen", thesis=dict(SHORT, steps=4000)),
    "explicit/hidden": dict(trains="transformer decoder", act=1, guide=1, inject=0, decoders="need", vlm_flag=1,
                            loss="L_act + λ L_guide, nothing injected (§8.3.2)", thesis=dict(SHORT, steps=4000)),
    "control/explicit": dict(trains="transformer", act=1, guide=0, inject=0, decoders="kept", vlm_flag=1,
                             loss="L_act (Eq. 37): Table 12's +4K control", thesis=dict(SHORT, steps=4000)),
}
STAGES = {r: [k.split("/")[1] for k in REGIMES if k.startswith(r + "/")] for r in ("baseline", "implicit", "control")}


def train_preset(preset, key, guide="cedirnet", task=None):
    """The row's hyperparameters as a TrainConfig (decay_steps 0 -> steps): at --preset thesis its §7.2 ones, at tiny
    recipe.py's (TRAIN[key]) with the recipe's changes for the toy `task` the data holds (TASKS[task][key])."""
    if preset == "thesis":
        hp = dict(REGIMES[key]["thesis"])
        if hp.get("steps_dino") and guide != "cedirnet":                     # a DINOv2 decoder is distilled longer
            hp["steps"] = hp["steps_dino"]
    else:
        hp = dict(recipe.TRAIN[key], **recipe.TASKS.get(task, {}).get(key, {}))
    return TrainConfig(**{k: v for k, v in hp.items() if k in asdict(TrainConfig())})   # not steps_dino, early_*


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
    """AdamW, up to three groups: the VLM at vlm_lr_mult x lr (facts X7.6), the fusion module at fusion_lr_mult x lr
    (it starts from scratch inside a trained model, so a continuation's small lr barely moves it), the rest at lr."""
    part = lambda n: "vlm" if n.startswith("xvla.vlm.") else "fusion" if n.startswith("fusion.") else "rest"
    groups = []
    for name, m in (("rest", 1.0), ("fusion", tcfg.fusion_lr_mult), ("vlm", tcfg.vlm_lr_mult)):
        ps = [p for n, p in policy.named_parameters() if p.requires_grad and part(n) == name]
        if ps:
            groups.append(dict(params=ps, base_lr=tcfg.lr * m, lr=tcfg.lr * m))
    kw = dict(lr=tcfg.lr, betas=tuple(tcfg.betas), weight_decay=tcfg.weight_decay)
    try:                            # one fused kernel per group; torch < 2.4 has it on CUDA only: then the foreach form
        return torch.optim.AdamW(groups, fused=True, **kw)
    except RuntimeError:
        return torch.optim.AdamW(groups, foreach=True, **kw)


# ---- The run: setup (DDP, the starting point, the data) -> loop -> save ----

@contextlib.contextmanager
def ddp_processes():
    """The one DDP setup (nanoGPT pattern): torchrun sets RANK/LOCAL_RANK/WORLD_SIZE; one process per device."""
    if int(os.environ.get("RANK", -1)) == -1:
        yield False, 0, 0, 1
        return
    dist.init_process_group(backend="nccl" if torch.cuda.is_available() else "gloo")
    rank, local, world = dist.get_rank(), int(os.environ.get("LOCAL_RANK", 0)), dist.get_world_size()
    if torch.cuda.is_available():
        torch.cuda.set_device(local)
    try:
        yield True, rank, local, world
    finally:
        dist.destroy_process_group()


def start_point(args, key, world):
    """(train state, init (tensors, config), TrainConfig): --resume reads --out, else --init and hyperparameters."""
    if args.resume:
        tensors, saved, state = load_checkpoint(args.out, config_check=XVLAConfig.from_json)
        if state is None:
            raise FileNotFoundError(f"--resume: {args.out} holds no train state; start the run without --resume")
        tcfg, init = TrainConfig(**resume_config(args, saved, state)), (tensors, saved)
    else:
        if args.init != "scratch" and not os.path.isdir(args.init):
            raise FileNotFoundError(f"--init {args.init!r} is neither 'scratch' nor a checkpoint folder; train the "
                                    f"stage before it first (see the commands at the top of train.py)")
        state, init = None, (load_checkpoint(args.init, with_train_state=False, config_check=XVLAConfig.from_json)[:2]
                             if args.init != "scratch" else None)
        tcfg = hyperparameters(args, key, toy_task(args.data) if args.preset == "tiny" else None)
    if tcfg.batch_size % (world * tcfg.grad_accum):
        raise ValueError(f"--batch-size {tcfg.batch_size} must be divisible by ranks ({world}) x --grad-accum "
                         f"({tcfg.grad_accum})")
    return state, init, tcfg


def hyperparameters(args, key, task=None):
    """A new run's TrainConfig: the row's at --preset (tiny: recipe.py's, with its changes for the toy `task` the data
    holds), then every flag given. --early-frames / --early-repeat not given: the recipe's too, else off."""
    tiny = recipe.TASKS.get(task, {}).get(key, {}) if args.preset == "tiny" else {}
    args.early_frames = tiny.get("early_frames", 0) if args.early_frames is None else args.early_frames
    args.early_repeat = tiny.get("early_repeat", 1) if args.early_repeat is None else args.early_repeat
    return replace(train_preset(args.preset, key, args.guide, task),
                   **{k: getattr(args, k) for k in asdict(TrainConfig()) if getattr(args, k, None) is not None})


def build_data(args, mcfg, tokenizer):
    """Training and held-out views of --data (split by episode, data.py), proprio stats from the training split."""
    from data import DataConfig, TrainView, open_dataset, split_episodes
    dcfg = replace(DataConfig.preset("full" if args.preset == "thesis" else "tiny"), image_size=mcfg.image_size, chunk=
                   mcfg.chunk, max_len=mcfg.max_text_len, num_views=mcfg.num_views, val_fraction=args.val_fraction)
    if args.data is None or not os.path.isdir(args.data):
        raise FileNotFoundError(f"--data {args.data!r} is not a dataset folder; make one with e.g. "
                                f"`python data.py generate --task cloth-corner-fold --preset tiny --out {args.data}`")
    ds = open_dataset(args.data, tolerance_s=dcfg.tolerance_s)
    ds.load_all() if hasattr(ds, "load_all") else None
    tr_eps, va_eps = split_episodes(ds.num_episodes, dcfg.val_fraction, dcfg.seed)
    train = TrainView(ds, dcfg, tr_eps, tokenizer=tokenizer)
    val = TrainView(ds, dcfg, va_eps, stats=train.stats, tokenizer=tokenizer) if va_eps else None
    train.oversample_start(args.early_frames or 0, args.early_repeat or 1)   # training split only (None: off)
    ids = lambda eps: [int(ds.episodes[e]["episode_index"]) for e in eps]
    return train, val, dict(train.config_dict(), data=os.path.abspath(args.data), train_episodes=ids(tr_eps),
                            val_episodes=ids(va_eps))


def make_teachers(args, policy, config, device):
    """Teacher targets for the run's decoders (None without decoders); memory cache at toy scale only."""
    return None if not len(policy.decoders) else Teachers(
        policy.decoders, args.dino_weights, args.cedirnet_maps, num_classes=config["oracle_num_classes"],
        device=args.teacher_device or device, cache_dir=args.teacher_cache, memory=args.preset == "tiny")


def run(args, data=None, config_extra=None):
    """One training run: setup -> loop (log / validate / save on schedule) -> done. `data` = (train_set, val_set or
    None, data_config) replaces --data (tests); `config_extra` is merged into config.json (distill.py)."""
    key = check_args(args)
    row = REGIMES[key]
    with ddp_processes() as (ddp, rank, local, world), claim_out(args, rank, ddp):   # check_out + --out's lock
        t0 = time.time()
        log = print if rank == 0 else (lambda *a, **k: None)
        device = torch.device(args.device or (f"cuda:{local}" if torch.cuda.is_available() else "cpu"))
        torch.set_num_threads(args.threads or torch.get_num_threads())
        state, init, tcfg = start_point(args, key, world)
        start = int(state["step"]) if state else 0
        icfg = init[1] if init is not None else {}
        for seed_all in (torch.manual_seed, np.random.seed, random.seed):
            seed_all(tcfg.seed + rank)                                        # per-rank seed offset (nanoGPT)
        if device.type == "cuda":
            torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = True

        # the policy: the row's parts train (--freeze-vlm / --train-vlm change them), the rest is frozen
        parts = set(row["trains"].split()) - ({"vlm"} if args.freeze_vlm else set())
        parts |= {"vlm"} if args.train_vlm else set()
        policy, mcfg = build_policy(init, device, preset=args.preset, decoders=row["decoders"],
                                    guide=args.guide.split("+"), full_dino=bool(args.dino_weights),
                                    fusion_mode=args.fusion if row["inject"] else None, layers=args.layers,
                                    guide_source=args.guide_source, parts=parts, use_act=row["act"],
                                    detach_guidance=args.detach_guidance, cache_z=args.cache_z,
                                    source=f"--init {args.out if args.resume else args.init}")
        policy.vision_dropout = tcfg.vision_dropout
        lambdas = {k: float(v) for k, _, v in (kv.partition("=") for kv in args.lambdas.split(",") if kv)}
        if set(lambdas) - set(policy.decoders):
            raise ValueError(f"--lambdas names {sorted(set(lambdas) - set(policy.decoders))}, but this run's "
                             f"decoders are {sorted(policy.decoders)}")
        domain_id = args.domain_id if args.domain_id is not None else icfg.get("domain_id", mcfg.num_domains - 1)
        if not 0 <= domain_id < mcfg.num_domains:
            raise ValueError(f"--domain-id {domain_id} is outside the model's {mcfg.num_domains} soft-prompt rows")

        # the data: micro-batches in DistributedSampler's order (B per rank), the held-out split on rank 0
        train_set, val_set, data_conf = data or build_data(args, mcfg, make_tokenizer(mcfg, args.tokenizer or (
            args.init if args.init != "scratch" else None)))
        fill_z_cache(policy, (train_set, val_set), args.z_store, device, log, keep_images=bool(args.dino_weights))
        micro = tcfg.batch_size // world // tcfg.grad_accum
        stream = BatchStream(train_set, micro, rank, world, tcfg.seed, args.num_workers, start * tcfg.grad_accum)
        val_loader = (DataLoader(val_set, batch_size=micro, shuffle=False, num_workers=args.num_workers)
                      if val_set is not None and rank == 0 else None)

        # config.json: what inference and the next stage need, and the lineage of runs this one descends from
        config = {"model": mcfg.to_dict(), "regime": args.regime, "stage": args.stage, "fusion_mode": args.fusion,
                  "freeze_vlm": args.freeze_vlm, "trainable": sorted(policy.parts), "args": run_flags(args),
                  "regime_row": {k: row[k] for k in ("trains", "loss", "decoders")}, "train": tcfg.to_dict(),
                  "fusion": policy.fusion.cfg.to_dict() if policy.fusion is not None else None,
                  "decoders": {n: d.cfg.to_dict() for n, d in policy.decoders.items()}, "domain_id": domain_id,
                  "guide_source": policy.guide_source, "guide": args.guide if len(policy.decoders) else None,
                  "norm_stats": {k: data_conf[k] for k in ("proprio_mean", "proprio_std") if k in data_conf},
                  "data": data_conf, "oracle_num_classes": args.num_classes or oracle_classes(icfg),
                  "init": args.init if state is None else icfg.get("init"),
                  "run": f"explicit/{args.fusion}" if args.regime == "explicit" else key,
                  "lineage": icfg.get("lineage", []) + ([icfg["run"]] if "run" in icfg and state is None else []),
                  **(config_extra or {})}
        teachers = make_teachers(args, policy, config, device)
        optimizer = make_optimizer(policy, tcfg)
        log(f"{regime_table(key)}\nregime {key} fusion {args.fusion} | model {mcfg.hidden}x{mcfg.depth} | {world} "
            f"rank(s) x {tcfg.grad_accum} micro-steps x {micro} = batch {tcfg.batch_size} | device {device} | domain "
            f"id {domain_id} | steps {start} -> {tcfg.steps}\n{parameter_table(policy)}")
        if rank == 0:
            os.makedirs(args.out, exist_ok=True)
            copy_tokenizer(args, args.out)                                    # so eval.py / the next stage find it
        model = torch.compile(policy) if args.compile else policy
        if ddp:
            model = DDP(model, device_ids=[local] if device.type == "cuda" else None)
        if state is not None:
            restore_train_state(state, optimizer, args.out, rank, world, device, log)
        runlog = RunLog(args, config, rank, world, ddp, start, state is not None, t0)   # metrics.csv, val.json
        autocast = (lambda: torch.autocast("cuda", dtype=torch.bfloat16)) if device.type == "cuda" else \
            contextlib.nullcontext                                            # bf16 on GPU only, fp32 on CPU
        first_bad = torch.full((), 2 ** 62, dtype=torch.int64, device=device)  # first non-finite step, on the device
        saved_step = start
        policy.train()

        # the loop: one optimizer step per grad_accum micro-batches; losses stay on the device except to be logged
        for step in range(start, tcfg.steps):
            n = step + 1
            is_log = n % tcfg.log_every == 0 or n == tcfg.steps or n == start + 1
            is_val, is_save = (n % tcfg.val_every == 0 or n == tcfg.steps), n % tcfg.save_every == 0 or n == tcfg.steps
            for g in optimizer.param_groups:                                  # warmup + cosine (lr_factor)
                g["lr"] = g["base_lr"] * lr_factor(step, tcfg)
            sums, finite = {}, torch.ones((), dtype=torch.bool, device=device)
            for m in range(tcfg.grad_accum):
                cpu = next(stream)
                targets = teachers(cpu, device) if teachers is not None else {}
                batch = to_device(cpu, device, domain_id)
                B = batch["action"].shape[0]
                positions = torch.arange(B) * world + rank                    # this rank's slots in the global batch
                t, eps = flow_noise(tcfg.seed, step, m, positions, B * world, mcfg.chunk, mcfg.action_dim, device)
                batch["vision_u"] = dropout_noise(tcfg.seed, step, m, positions, B * world).to(device)   # (B,)
                if ddp:
                    model.require_backward_grad_sync = m == tcfg.grad_accum - 1
                with autocast():
                    out = model(batch, t, eps, targets)
                total = total_loss(out, row, tcfg.lambda_guide, lambdas)
                (total / tcfg.grad_accum).backward()
                finite = finite & torch.isfinite(total.detach())
                if is_log:                                                    # means over the micro-steps
                    for k, v in dict(out, act=sum(out[k] for k in ACT_TERMS if k in out), total=total).items():
                        sums[k] = sums.get(k, 0.0) + float(v.detach() if torch.is_tensor(v) else v) / tcfg.grad_accum
            gnorm = torch.nn.utils.clip_grad_norm_([p for p in policy.parameters() if p.requires_grad], tcfg.grad_clip)
            first_bad = torch.where(finite & torch.isfinite(gnorm), first_bad, torch.clamp(first_bad, max=step + 1))
            optimizer.step()
            optimizer.zero_grad(set_to_none=True)
            lr = optimizer.param_groups[0]["lr"]
            if is_log or is_val or is_save:
                stop_if_non_finite(first_bad, n, ddp, args.out, saved_step)
            if is_log:
                runlog.train(n, sums, gnorm, lr)
            if is_val and val_loader is not None:                             # rank 0, when there is a val split
                res = evaluate(policy, val_loader, teachers, device, domain_id, tcfg.val_batches, tcfg.seed, autocast)
                res["total"] = total_loss(res, row, tcfg.lambda_guide, lambdas)
                runlog.val(n, res, lr)
            if is_save:
                rng = gather_rng(device, ddp, world)                          # every rank's, for an exact resume
                if rank == 0:
                    ts = {"step": n, "optimizer": optimizer.state_dict(), "rng": rng, "train": tcfg.to_dict()}
                    save_checkpoint(args.out, policy.checkpoint_tensors(), dict(config, step=n), ts)
                saved_step = n
        log(f"done: {args.out} (step {tcfg.steps})")
        return policy


# ---- CLI: every value-taking flag is checked before any work ----

def check_args(args):
    """One line naming the bad value, before anything is read or written (ValueError -> exit 2); -> the row key."""
    check_flags(args)                                                         # the values' ranges, paths, names
    if args.stage is None:
        args.stage = next((k.split("/")[1] for k, r in REGIMES.items() if k.startswith(args.regime + "/")
                           and r.get("default")), "-")
    if args.regime == "explicit":
        need(args.fusion in FUSIONS, "fusion", args.fusion, f"--regime explicit needs one of {', '.join(FUSIONS)}")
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
    return key


def parse_args(argv=None):
    ap = argparse.ArgumentParser(description="Train X-VLA in one of the thesis's regimes (see the module docstring).")
    A = ap.add_argument
    A("--regime", required=True, choices=("baseline", "control", "implicit", "explicit"),
      help="which experiment of §7.2 / §8.3 (a row of the table printed at start-up)")
    A("--stage", default=None, help="baseline: adapt | task (default); implicit: 1 (decoder on the frozen model, "
      "Eq. 38) | 2 (joint, Eq. 39, default); control: implicit (+3K, default) | explicit (Table 12's +4K)")
    A("--fusion", default=None, choices=FUSIONS, help="explicit only: how G enters the action "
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
    A("--cedirnet-maps", default=None, help="folder of real CeDiRNet maps (machinery.teacher_files.CeDiRNetMapFolder)")
    A("--num-classes", type=int, default=None, help="toy DINO oracle: classes of its projection (default: --init's)")
    A("--teacher-cache", default=None, help="folder to keep teacher targets across runs (.npy)")
    A("--teacher-device", default=None, help="device of the DINOv2 teacher (default: --device)")
    A("--cache-z", action="store_true", help="frozen VLM: keep each frame's VLM tokens in memory (exact, faster)")
    A("--z-store", default=None, help="with --cache-z: a file of every frame's Z for later runs (machinery/zstore.py)")
    A("--tokenizer", default=None, help="folder with the BART tokenizer files (full preset)")
    A("--val-fraction", type=float, default=0.1, help="held-out episodes (thesis §8.1)")
    A("--early-frames", type=int, default=None, help="oversample the first N frames (7.5 Hz) of each training episode: "
      "on the multicolour task only those chunks depend on the colour word (ours; default recipe.py's, else 0 = off)")
    A("--early-repeat", type=int, default=None, help="how often those frames are drawn (default recipe.py's, else 1)")
    A("--num-workers", type=int, default=0, help="DataLoader workers per rank")
    A("--device", default=None, help="default: cuda:LOCAL_RANK when available, else cpu")
    A("--compile", action="store_true", help="torch.compile the policy (GPU runs)")
    A("--threads", type=int, default=0, help="CPU threads (0: torch's default); 1 is fastest for tiny runs")
    A("--wandb", default=None, help="also log to this Weights & Biases project (when installed)")
    for name, typ, why in (("steps", int, "optimizer steps"), ("batch-size", int, "GLOBAL batch per step"),
                           ("grad-accum", int, "micro-steps per step"), ("lr", float, "peak lr"), ("lr-min", float,
                           "cosine end lr"), ("warmup", int, "linear warmup steps"), ("decay-steps", int, "cosine "
                           "horizon (0 = steps)"), ("vlm-lr-mult", float, "VLM lr multiplier (X-VLA: 0.1)"),
                           ("fusion-lr-mult", float, "lr multiplier of the new fusion module"),
                           ("grad-clip", float, "grad-norm clip (10)"), ("weight-decay", float, "AdamW weight decay"),
                           ("lambda-guide", float, "L_guide weight (Eq. 39-40)"), ("vision-dropout", float, "share "
                           "of samples whose VLM tokens the action transformer does not see (a fusion's G must carry "
                           "the scene; the study's explicit recipe, README)"), ("log-every", int, "log interval"),
                           ("val-every", int, "validation interval"), ("save-every", int, "checkpoint interval"),
                           ("val-batches", int, "max val batches"), ("seed", int, "seed (rank r: seed + r)")):
        A(f"--{name}", type=typ, default=None, help=f"override the regime's {why}")
    return ap.parse_args(argv)


if __name__ == "__main__":
    from machinery.cli_guard import cli
    sys.exit(cli(lambda argv: run(parse_args(argv)), "train.py"))    # one line for an error, 130 on Ctrl-C
