"""Machinery, not the thesis: train.py's run folder -- what may be written where, resume's flag rules, the data
order that makes resume exact, metrics.csv / val.json and the printed log, the tokenizer copy, every RNG state as
plain data, and the check of every value-taking flag.

train.py calls these by name; a student reading the training loop never needs to open this file. The rules (README
"Safety and failure behaviour"): --out is new, empty or (with --resume) this run's own, anything else only with
--force; --resume refuses a flag that differs from the saved run except --steps and the log / val / save intervals;
a bad flag value is one line naming it before anything is read or written; --out has one writer at a time (its
lock file, RunLock).
"""
import contextlib
import csv
import io
import json
import math
import os
import random
import re
import socket
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader

from machinery.checkpoints import settle
from machinery.files import check_output_path, folder_lock, write_atomic
from machinery.zstore import check_z_store

TOKENIZER_FILES = ("tokenizer.json", "vocab.json", "merges.txt", "tokenizer_config.json")
METRIC_COLUMNS = ["step", "split", "lr", "total", "act", "position_loss", "rotate6D_loss", "gripper_loss",
                  "guide_cedirnet", "guide_dino", "samples", "seconds"]
# flags that define a run: --resume refuses a different value (None = not given: the saved value is used)
RUN_FLAGS = ("regime", "stage", "fusion", "init", "data", "preset", "guide", "guide_source", "layers",
             "detach_guidance", "freeze_vlm", "train_vlm", "domain_id", "val_fraction", "early_frames", "early_repeat",
             "lambdas", "num_classes", "dino_weights", "cedirnet_maps")
MAY_CHANGE = ("steps", "log_every", "val_every", "save_every", "val_batches")   # applied on --resume
# value-taking flags and their lower bounds (None: > 0), checked before any work
INT_RANGES = (("steps", 1), ("batch_size", 1), ("grad_accum", 1), ("log_every", 1), ("val_every", 1),
              ("save_every", 1), ("val_batches", 1), ("warmup", 0), ("decay_steps", 0), ("early_frames", 0),
              ("early_repeat", 1), ("num_workers", 0), ("threads", 0), ("domain_id", 0), ("num_classes", 1))
FLOAT_RANGES = (("lr", None), ("grad_clip", None), ("lr_min", 0), ("vlm_lr_mult", 0), ("fusion_lr_mult", 0),
                ("weight_decay", 0), ("lambda_guide", 0), ("val_fraction", 0), ("vision_dropout", 0))


def need(ok, flag, v, what):
    if not ok:
        raise ValueError(f"--{flag.replace('_', '-')} {v}: {what}")


def check_flags(args):
    """One line naming the bad value, before anything is read or written (ValueError -> exit 2)."""
    for k, lo in INT_RANGES:
        need(getattr(args, k) is None or getattr(args, k) >= lo, k, getattr(args, k), f"must be an integer >= {lo}")
    for k, lo in FLOAT_RANGES:
        v = getattr(args, k)
        need(v is None or math.isfinite(v) and (v >= 0 if lo == 0 else v > 0), k, v,
             f"must be a finite number {'>= 0' if lo == 0 else '> 0'}")
    need(args.val_fraction < 1, "val_fraction", args.val_fraction, "must be below 1 (the share of episodes held out)")
    need(args.vision_dropout is None or args.vision_dropout < 1, "vision_dropout", args.vision_dropout,
         "must be below 1 (the share of samples that do not see the VLM tokens)")
    need(args.seed is None or 0 <= args.seed < 2 ** 32 - 4096, "seed", args.seed, "must be in [0, 2^32 - 4096)")
    need(not args.layers or min(args.layers) >= 0, "layers", " ".join(map(str, args.layers or [])), "0-based, >= 0")
    for name, _, v in (kv.partition("=") for kv in args.lambdas.split(",") if kv):
        need(name and re.fullmatch(r"\d+(\.\d*)?(e-?\d+)?", v), "lambdas", f"{name}={v}", "expected name=number >= 0")
    for flag, isdir in (("dino_weights", False), ("cedirnet_maps", True), ("tokenizer", True)):
        path = getattr(args, flag)
        need(path is None or (os.path.isdir(path) if isdir else os.path.isfile(path)), flag, path, "does not exist" +
             (" (dinov2_vitb14_pretrain.pth, the official DINOv2 ViT-B/14 weights)" if flag == "dino_weights" else ""))
    need(set(args.guide.split("+")) <= {"cedirnet", "dino"}, "guide", args.guide, "use cedirnet, dino or cedirnet+dino")
    if args.resume and args.force:
        raise ValueError("--resume continues the run in --out, --force starts over in it: give one of them")
    check_z_store(args)


def run_flags(args):
    path = lambda v: os.path.abspath(v) if v not in (None, "scratch") else v
    return {k: path(getattr(args, k)) if k in ("init", "data", "dino_weights", "cedirnet_maps") else getattr(args, k)
            for k in RUN_FLAGS}


def check_out(args):
    """--out is new or empty, or (--resume) a train.py run folder; anything else only with --force. Never an input
    (--init, --data, ...) nor inside an input folder, never a file, FIFO or device: the one output rule
    (machinery/files.py check_output_path), refused even with --force. Reads only."""
    out, conf = args.out, {}
    check_output_path("--out", out, folder=True, inputs=[args.init if args.init != "scratch" else None, args.data,
                                                         args.tokenizer, args.dino_weights, args.cedirnet_maps])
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


def _alive(pid):
    try:
        os.kill(pid, 0)                                                       # signal 0: asks, sends nothing
    except ProcessLookupError:
        return False
    except PermissionError:                                                   # another user's process
        return True
    return True


class RunLock:
    """--out's lock file `.lock`, as git's index.lock: created with O_CREAT|O_EXCL, holding "PID HOST"; a second
    writer is refused naming the holder; a lock whose pid is no longer alive on this host (a killed run) is taken
    over with one line on stderr. The checkpoint swap carries it along (a hard link in the new set)."""
    NAME = ".lock"

    def __init__(self, out):
        self.out, self.path = out, os.path.join(out, self.NAME)
        self.host, self.mine, self.made = socket.gethostname(), f"{os.getpid()} {socket.gethostname()}\n", False

    def holder(self):
        """(pid or None, host or None, text) of the lock file, or None when there is none."""
        try:
            with open(self.path, encoding="utf-8", errors="replace") as f:
                text = f.read()
        except (FileNotFoundError, NotADirectoryError):                      # (--out a file: check_out says so)
            return None
        parts = text.split()
        pid = int(parts[0]) if len(parts) == 2 and parts[0].isdigit() and int(parts[0]) > 0 else None
        return pid, parts[1] if pid else None, text

    def refuse(self, held):
        pid, host, _ = held or (None, None, "")
        raise FileExistsError(f"--out {self.out} is in use by pid {pid} on {host} (its lock {self.path}); wait for "
                              f"that run to end or choose another --out; if no such process is running, delete the "
                              f"lock" if pid else f"--out {self.out} is locked ({self.path} names no pid: a run is "
                              f"starting, or the file is damaged); if no run is using --out, delete the lock")

    def check(self):
        """Before check_out (which must not see a stale lock): refuse a live holder, take over a dead one."""
        for _ in range(3):
            held = self.holder()
            if held is None:
                return
            pid, host, _ = held
            if pid is None or host != self.host or _alive(pid):
                self.refuse(held)
            with folder_lock(os.path.dirname(os.path.abspath(self.out))):   # one takeover at a time
                if self.holder() == held:                                     # nobody took it over meanwhile
                    os.remove(self.path)
                    print(f"note: {self.path} was left by pid {pid} on {host}, which is no longer running; taking "
                          f"it over", file=sys.stderr)
                    return

    def acquire(self):
        self.made = not os.path.isdir(self.out)
        os.makedirs(self.out, exist_ok=True)
        try:
            fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:                                               # another run got here first
            self.refuse(self.holder())
        try:
            os.write(fd, self.mine.encode())
        finally:
            os.close(fd)

    def release(self):
        """Remove the lock if it is still ours; a run folder this run made and left empty goes too."""
        held = self.holder()
        if held is not None and held[2] == self.mine:
            with contextlib.suppress(FileNotFoundError):
                os.remove(self.path)
        if self.made:
            with contextlib.suppress(OSError):
                os.rmdir(self.out)                                            # only if empty


@contextlib.contextmanager
def claim_out(args, rank=0, ddp=False):
    """check_out(args), then --out is this run's alone until the run ends (README "Safety and failure behaviour"):
    a save cut between its two renames in --out or --init is finished first (checkpoints.settle), so resume and
    --init see the last complete set; rank 0 holds --out's RunLock. DDP: every rank checks --out before the lock."""
    lock = RunLock(args.out) if rank == 0 else None
    if lock is not None:
        settle(args.out)
        settle(args.init)
        lock.check()
    if ddp:
        dist.barrier()
    check_out(args)
    if ddp:
        dist.barrier()
    if lock is not None:
        lock.acquire()
    try:
        yield
    finally:
        if lock is not None:
            lock.release()


def resume_config(args, saved, state):
    """The saved run's train hyperparameters (a dict of TrainConfig fields) with the MAY_CHANGE flags applied; any
    other differing flag is refused. A run flag not given takes the saved value (set on `args`)."""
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
    hp = dict(tsaved, **{k: getattr(args, k) for k in MAY_CHANGE if getattr(args, k) is not None})
    if hp["steps"] < int(state["step"]):
        raise ValueError(f"--resume: {args.out} is already at step {state['step']}; pass --steps above that")
    return hp


def dropout_noise(seed, step, micro, positions, global_batch):
    """(B,) uniforms choosing the samples TrainConfig.vision_dropout hides (policy.Policy.forward), keyed like
    policy.flow_noise by (seed, step, micro) and the global position on a generator of their own: a resumed run,
    another rank count or another validation interval draws the same masks (drawn from the global RNG, they moved
    with every validation batch)."""
    g = torch.Generator().manual_seed(int(seed) * 1_000_003 + int(step) * 1009 + int(micro) + 2 ** 40)
    return torch.rand(global_batch, generator=g)[positions]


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


class RunLog:
    """The run's log: metrics.csv and val.json (rank 0 rewrites them whole after each row; a resumed run keeps the
    rows up to its checkpoint), the optional Weights & Biases run (--wandb) and the printed lines."""

    def __init__(self, args, config, rank, world, ddp, start, resumed, t0):
        self.out, self.rank, self.world, self.ddp, self.t0 = args.out, rank, world, ddp, t0
        self.print = print if rank == 0 else (lambda *a, **k: None)
        vjson = Path(args.out, "val.json")                                    # rows up to the checkpoint's step
        self.rows = [x for x in read_metrics(args.out, None) if x["step"] <= start] if resumed else []
        self.vals = [v for v in json.loads(vjson.read_text()) if v["step"] <= start] if resumed and vjson.is_file() \
            else []
        self.wb = None
        if rank == 0 and args.wandb:
            try:
                import wandb
                self.wb = wandb.init(project=args.wandb, config=config, resume="allow")
            except ImportError:
                self.print("--wandb given but wandb is not installed: logging to metrics.csv only")

    def train(self, step, sums, gnorm, lr):
        """A training step's losses (means over the micro-steps, then over the ranks): a row and a printed line."""
        keys = sorted(sums)
        vals = torch.tensor([sums[k] for k in keys], dtype=torch.float64)
        if self.ddp:                                                          # mean over ranks for the log
            dist.all_reduce(vals)
        vals /= self.world
        row, dt = dict(zip(keys, vals.tolist())), time.time() - self.t0
        if self.rank == 0:
            self.rows.append(dict(row, step=step, split="train", lr=lr, seconds=dt))
            write_rows(self.out, self.rows, self.vals)
        if self.wb is not None:
            self.wb.log({f"train/{k}": v for k, v in row.items()} | {"lr": lr}, step=step)
        terms = " ".join(f"{k} {row[k]:.4g}" for k in keys if k != "total")
        self.print(f"step {step:6d} | loss {row['total']:.4f} | {terms} | gnorm {float(gnorm):.3g} | lr {lr:.3g} | "
                   f"{dt:.1f}s")

    def val(self, step, res, lr):
        """A validation's losses (rank 0): a metrics.csv row, a val.json entry and a printed line."""
        self.rows.append(dict(res, step=step, split="val", lr=lr))
        self.vals.append(dict(res, step=step))
        write_rows(self.out, self.rows, self.vals)
        self.print(f"val  step {step:6d} | " + " ".join(f"{k} {v:.4g}" for k, v in res.items() if k != "samples"))


def parameter_table(policy):
    """The printed table of trainable and total parameters per part (a frozen part: 0 trainable)."""
    mods = [(n, m) for n, m in policy.part_modules().items() if n != "decoder"]
    mods[2:2] = [(f"decoder.{n}", d) for n, d in policy.decoders.items()]
    count = lambda m, trainable: sum(p.numel() for p in m.parameters() if p.requires_grad or not trainable)
    return "\n".join([f"{'module':22s} {'trainable':>14s} {'total':>14s}"] +
                      [f"{n:22s} {count(m, True):14,d} {count(m, False):14,d}" for n, m in mods])


def stop_if_non_finite(first_bad, step, ddp, out, saved_step):
    """Stop before anything is written once a loss or gradient went NaN/inf (one host sync, at log/val/save)."""
    bad = first_bad.clone()
    if ddp:
        dist.all_reduce(bad, op=dist.ReduceOp.MIN)
    if int(bad) <= step:
        raise ValueError(f"the loss or gradient became NaN/inf at step {int(bad)}; stopped before saving, "
                         f"{out} keeps step {saved_step}; lower --lr or check --data")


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


def gather_rng(device, ddp, world):
    """Every rank's RNG state, for rank 0 to save (an exact resume)."""
    rng = [capture_rng(device)] * world
    if ddp:
        dist.all_gather_object(rng, rng[0])
    return rng


def restore_train_state(state, optimizer, out, rank, world, device, log):
    """--resume: the optimizer's state and this rank's RNG streams from the saved train state."""
    sd = state["optimizer"]                           # parameter ids as ints (a JSON-backed store gives strings)
    optimizer.load_state_dict(dict(sd, state={int(k): v for k, v in sd["state"].items()}))
    if len(state["rng"]) != world:
        log(f"note: {out} was saved by {len(state['rng'])} rank(s), resuming on {world}: RNG streams restart from "
            f"rank 0's (the data order and flow-matching noise stay exact)")
    restore_rng(state["rng"][rank] if len(state["rng"]) == world else state["rng"][0], device)


def restore_rng(st, device):
    (keys, pos, has_gauss, gauss), (version, state, py_gauss) = st["numpy"], st["python"]
    torch.set_rng_state(st["torch"])
    np.random.set_state(("MT19937", keys.numpy().astype(np.uint32), pos, has_gauss, gauss))
    random.setstate((version, tuple(state.tolist()), py_gauss))
    if device.type == "cuda" and "cuda" in st:
        torch.cuda.set_rng_state(st["cuda"], device)
