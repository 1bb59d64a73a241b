"""bench.py -- speed and memory of the parts that matter, each figure a ratio against a baseline measured in the
same process, plus the absolute numbers and the machine they came from.

Run it:
    python bench.py --quick                          # smallest settings, seconds (what tests/test_bench.py runs)
    python bench.py --json runs/bench.json           # everything; the full-preset step needs ~20 GB free RAM
    python bench.py --full-batch 0                   # skip the full preset (879 M parameters) entirely
    python bench.py --only ik control render         # a subset of sections

Sections (name: what is timed -- the same-run baseline its ratio is against):
    matmul    square fp32 matmul FLOP/s: the machine's reference rate for every "achieved FLOP/s" below
    train     one optimizer step (forward + backward + grad clip + AdamW), tiny preset at B = 8 and 32, full preset
              -- the forward alone; achieved FLOP/s (torch.utils.flop_counter) -- the matmul rate; peak resident
              memory (VmHWM, reset through /proc/self/clear_refs) -- the weights' own bytes
    infer     one action chunk, B = 1 (VLM once + 10 transformer passes) -- a VLM pass and a transformer pass timed
              alone; the 4 s a 30-action chunk lasts at 7.5 Hz (thesis §7.2); peak resident memory as above
    ik        robot.ik per control tick warm-started along a smooth path -- the same targets from a cold seed;
              placo (if installed) to robot.ik's own stopping rule, and ikpy (if installed), on the same path
    control   Controller.tick over EmulatedSO101 (SYNC_READ + IK + SYNC_WRITE) -- its parts alone; the 30 fps budget
    render    sim.World.observe() frames/s at 128x128 and 224x224 -- 128x128
    datagen   toy dataset generation (data.py generate) seconds per episode -- one expert rollout, nothing written
Not timed here, read from finished runs (`--stages BEFORE AFTER`): two reproduce.py outputs' stage seconds (a
results.json, or a study.json's one seed with --stages-seed S), CPU by stage kind and the elapsed wall -- BEFORE's.
    python bench.py --stages results/main-job/results.json runs/repro/results.json
A closing "figures" table repeats those the README's performance table tracks, then the machine line
(the load average before and after: the development machine's 2 cores are shared). Medians over repetitions (min
kept in --json). Legend: B batch, V views (3), S image size, C chunk (30), 20 ee6d action dims. Departure: the step
is plain torch AdamW with train.py's betas (0.9, 0.99) and one parameter group (train.py's 0.1x VLM group changes
nothing about cost); data loading is not part of it.
"""
import calendar
import json
import os
import platform
import statistics
import sys
import tempfile
import time
import warnings
from dataclasses import asdict, dataclass, field

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

import data
import robot
import sim
from machinery.calibration import DEFAULT_CALIBRATION
from machinery.cli import OneLineParser, check_output, own_json, read_json, refuse
from machinery.so101_arm import SO101
from machinery.so101_emulator import EmulatedSO101
from machinery.files import write_atomic
from model import XVLA, XVLAConfig, build_meta

SECTIONS = ("matmul", "train", "infer", "ik", "control", "render", "datagen")


@dataclass
class BenchConfig:
    matmul_n: int = 2048          # 2n^3 = 17 GFLOP per product: long enough to reach the BLAS plateau
    matmul_reps: int = 5
    tiny_batches: tuple = (8, 32)  # train.py's tiny preset batch, and the larger one the README tracks
    tiny_reps: int = 10
    full_batch: int = 1           # 0 = skip the full preset (train + infer)
    full_reps: int = 2            # each full step is ~10-60 s on a 2-core CPU
    full_optim: str = "adamw"     # "sgd" keeps no optimizer state (8 bytes/param less) when RAM is short
    infer_reps: int = 3
    ik_ticks: int = 300           # 10 s of 30 fps commands
    ik_random: int = 100          # random reachable poses (cold start, convergence rate)
    control_ticks: int = 120
    render_frames: int = 20
    render_sizes: tuple = (128, 224)
    datagen_episodes: int = 2

    @staticmethod
    def preset(name):
        if name == "default":
            return BenchConfig()
        if name == "quick":       # seconds: the smoke test; no full preset
            return BenchConfig(matmul_n=256, matmul_reps=2, tiny_batches=(2, 4), tiny_reps=2, full_batch=0,
                               infer_reps=1, ik_ticks=20, ik_random=5, control_ticks=10, render_frames=2,
                               datagen_episodes=1)
        raise ValueError(f"unknown bench preset {name!r}; use 'default' or 'quick'")


# ---------- Measuring helpers, and matmul: the reference rate

def _kib(path, key):
    """A "Key: N kB" line of /proc/meminfo or /proc/self/status in bytes (None off Linux)."""
    try:
        with open(path) as f:
            return next(int(l.split()[1]) * 1024 for l in f if l.startswith(key + ":"))
    except (OSError, StopIteration):
        return None


def reset_peak_rss():
    """Reset VmHWM to the current RSS (Linux >= 4.0: write 5 to clear_refs). False where not possible."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            return f.write("5") == 1
    except OSError:
        return False


def _loadavg():
    return [round(x, 2) for x in os.getloadavg()] if hasattr(os, "getloadavg") else None


def machine_info():
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next(l.split(":", 1)[1].strip() for l in f if l.startswith("model name"))
    except (OSError, StopIteration):
        cpu = platform.processor() or "unknown CPU"
    return dict(cpu=cpu, cores=os.cpu_count(), torch_threads=torch.get_num_threads(), torch=torch.__version__,
                numpy=np.__version__, python=platform.python_version(), platform=platform.platform(),
                mem_total_gb=round((_kib("/proc/meminfo", "MemTotal") or 0) / 2**30, 1), loadavg_start=_loadavg(),
                date_utc=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()))


def machine_line(m):
    """One line naming the machine a measurement came from (also reproduce.py's results.md)."""
    return (f"machine: {m['cpu']}, {m['cores']} cores, {m['mem_total_gb']} GiB, torch {m['torch']} "
            f"({m['torch_threads']} threads), python {m['python']}; load {m['loadavg_start']} -> "
            f"{m.get('loadavg_end', _loadavg())}; {m['date_utc']}")


def timed(fn, reps, warmup=1):
    """Run fn warmup + reps times; per-rep wall seconds -> dict(median, min, reps)."""
    ts = []
    for _ in range(warmup + reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return dict(median=statistics.median(ts[warmup:]), min=min(ts[warmup:]), reps=reps)


@dataclass
class Table:
    """Rows of (section, what, value, unit, ratio, against); ratio = value / baseline value unless stated."""
    rows: list = field(default_factory=list)

    def add(self, section, what, value, unit, ratio=None, against="", note=""):
        self.rows.append(dict(section=section, what=what, value=value, unit=unit, ratio=ratio, against=against,
                              note=note))

    def markdown(self):
        lines = ["| section | measurement | value | unit | ratio | against |", "|---|---|---:|---|---:|---|"]
        for r in self.rows:
            v, what = r["value"], r["what"] + (f" ({r['note']})" if r["note"] else "")
            vs = "–" if v is None else (f"{v:.4g}" if isinstance(v, float) else str(v))
            rs = "" if r["ratio"] is None else f"{r['ratio']:.3g}"
            lines.append(f"| {r['section']} | {what} | {vs} | {r['unit']} | {rs} | {r['against']} |")
        return "\n".join(lines)


def bench_matmul(cfg, table, log):
    n = cfg.matmul_n
    a, b = torch.randn(n, n), torch.randn(n, n)
    t = timed(lambda: torch.mm(a, b), cfg.matmul_reps)
    rate = 2 * n ** 3 / t["median"]
    table.add("matmul", f"fp32 {n}x{n} @ {n}x{n}", rate / 1e9, "GFLOP/s", note=f"{t['median'] * 1e3:.1f} ms")
    log(f"matmul {n}: {rate / 1e9:.1f} GFLOP/s")
    return dict(n=n, flops_per_s=rate, time=t)


# ---------- train / infer: X-VLA at the tiny and full presets on a synthetic batch of the data.py batch format

def synthetic_batch(mcfg, B, seed=0):
    g = torch.Generator().manual_seed(seed)
    S, V = mcfg.image_size, mcfg.num_views
    images = torch.randn(B, V, 3, S, S, generator=g)                # (B, V, 3, S, S) ImageNet-normalised scale
    images[:, 2:] = 0.0                                             # empty slots past primary + wrist ("Views")
    mask = torch.tensor([[True, True] + [False] * (V - 2)]).expand(B, V).clone()  # (B, V)
    ids = torch.randint(3, mcfg.vocab_size, (B, mcfg.max_text_len), generator=g)  # (B, L): 50 full, 20 tiny
    ids[:, 12:] = mcfg.pad_token_id                                 # a Table 1 instruction is ~12 tokens
    action = torch.randn(B, mcfg.chunk, mcfg.action_dim, generator=g)  # (B, C, 20)
    action[..., [9, 19]] = (action[..., [9, 19]] > 0).float()
    return dict(input_ids=ids, images=images, image_mask=mask, domain_id=torch.full((B,), mcfg.num_domains - 1),
                proprio=torch.randn(B, mcfg.proprio_dim, generator=g), action=action)


def full_memory_estimate(mcfg, B, optim):
    """Bytes a full-preset step needs: weights + grads (+ 2 AdamW moments) + an activation allowance measured on
    this code base (~3 GB at B=1, 224 px, 2 valid views; scaled linearly in B)."""
    n = build_meta(mcfg).num_parameters()
    return n * 4 * (2 + (2 if optim == "adamw" else 0)) + int(3e9) * B, n


def _peak_row(table, section, name, peak, rss0, model):
    if peak is not None and rss0 is not None:
        w = sum(p.numel() * p.element_size() for p in model.parameters())
        table.add(section, f"{name} peak RSS", peak / 2**30, "GiB", (peak - rss0) / w,
                  "weights (extra bytes during the call / weight bytes)")


def bench_train(name, model, batch, reps, optim, matmul_rate, table, log):
    model.train()
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-4, betas=(0.9, 0.99), weight_decay=0.0, foreach=False) \
        if optim == "adamw" else torch.optim.SGD(params, lr=1e-4)

    def step():
        opt.zero_grad(set_to_none=True)
        model(**batch)["total"].backward()
        torch.nn.utils.clip_grad_norm_(params, 10.0)                # train.py grad clip (LeRobot XVLAAdamW)
        opt.step()

    rss0, counter = _kib("/proc/self/status", "VmRSS") if reset_peak_rss() else None, FlopCounterMode(display=False)
    with counter:                                                   # first step: counts FLOPs, allocates state
        first = timed(step, 1, warmup=0)["median"]
    flops = counter.get_total_flops()
    t_step = timed(step, reps, warmup=0)
    peak = _kib("/proc/self/status", "VmHWM") if rss0 is not None else None
    with torch.no_grad():
        t_fwd = timed(lambda: model(**batch), reps, warmup=0)
    B, achieved = batch["images"].shape[0], flops / t_step["median"]
    table.add("train", f"{name} step, B={B}, {optim}", t_step["median"] * 1e3, "ms",
              t_step["median"] / t_fwd["median"], "forward alone (no grad)")
    table.add("train", f"{name} B={B} achieved", achieved / 1e9, "GFLOP/s",
              achieved / matmul_rate if matmul_rate else None, "matmul rate", note=f"{flops / 1e9:.1f} GFLOP/step")
    _peak_row(table, "train", f"{name} B={B}", peak, rss0, model)
    log(f"train {name} B={B}: step {t_step['median']:.3f} s (first {first:.2f} s), fwd {t_fwd['median']:.3f} s, "
        f"{flops / 1e9:.1f} GFLOP, peak RSS {None if peak is None else round(peak / 2**30, 2)} GiB")
    opt.zero_grad(set_to_none=True)                                 # free the grads before the next model
    return dict(name=name, batch=B, optim=optim, step=t_step, forward=t_fwd, first_step_s=first, flops=flops,
                achieved_flops_per_s=achieved, peak_rss_bytes=peak, rss_before_bytes=rss0,
                params=sum(p.numel() for p in params))


def bench_infer(name, model, reps, table, log):
    model.eval()
    mcfg, b = model.cfg, synthetic_batch(model.cfg, 1, seed=1)
    args = (b["input_ids"], b["images"], b["image_mask"])
    rss0 = _kib("/proc/self/status", "VmRSS") if reset_peak_rss() else None
    with torch.no_grad():
        eps, t = model.sample_noise(1), torch.full((1,), 0.5)
        chunk = timed(lambda: model.generate_actions(*args, b["domain_id"], b["proprio"], eps=eps), reps)
        peak = _kib("/proc/self/status", "VmHWM") if rss0 is not None else None
        vlm = model.forward_vlm(*args)
        t_vlm = timed(lambda: model.forward_vlm(*args), reps)
        t_pass = timed(lambda: model.transformer(b["domain_id"], vlm["vlm_features"], vlm["aux_visual_inputs"],
                                                 eps, b["proprio"], t), reps)
    steps, budget = mcfg.num_denoising_steps, mcfg.chunk / 7.5     # 30 actions at 7.5 Hz = 4 s (thesis §7.2)
    c, v, p = chunk["median"], t_vlm["median"], t_pass["median"]
    table.add("infer", f"{name} action chunk (VLM + {steps} passes), B=1", c * 1e3, "ms", c / (v + steps * p),
              f"VLM + {steps} x pass timed alone")
    for what, t in (("VLM pass", v), ("transformer pass", p)):
        table.add("infer", f"{name} {what}", t * 1e3, "ms", t / c, "chunk")
    table.add("infer", f"{name} chunk vs real time", c, "s", c / budget, f"{budget:g} s a chunk lasts at 7.5 Hz")
    _peak_row(table, "infer", f"{name} chunk", peak, rss0, model)
    log(f"infer {name}: chunk {c:.3f} s, vlm {v:.3f} s, pass {p:.4f} s")
    return dict(name=name, chunk=chunk, vlm=t_vlm, transformer_pass=t_pass, steps=steps, realtime_budget_s=budget,
                peak_rss_bytes=peak)


def bench_models(cfg, matmul_rate, table, log, do_train=True, do_infer=True):
    torch.manual_seed(0)
    tiny = XVLA(XVLAConfig.preset("tiny"))
    res = {"infer_tiny": bench_infer("tiny", tiny, max(cfg.infer_reps, 3), table, log)} if do_infer else {}
    for B in cfg.tiny_batches if do_train else ():
        res[f"train_tiny_b{B}"] = bench_train("tiny", tiny, synthetic_batch(tiny.cfg, B), cfg.tiny_reps, "adamw",
                                              matmul_rate, table, log)
    del tiny
    mcfg, optim, avail = XVLAConfig.preset("full"), cfg.full_optim, _kib("/proc/meminfo", "MemAvailable")
    need, n = full_memory_estimate(mcfg, cfg.full_batch, optim) if cfg.full_batch > 0 else (0, 0)
    if do_train and avail is not None and need > avail and optim == "adamw":
        log(f"full preset: AdamW needs ~{need / 2**30:.1f} GiB, {avail / 2**30:.1f} GiB available -> SGD step instead")
        optim, need = "sgd", full_memory_estimate(mcfg, cfg.full_batch, "sgd")[0]
    skip = "skipped (--full-batch 0)" if cfg.full_batch <= 0 else None if avail is None or need <= avail else \
        f"skipped: needs ~{need / 2**30:.1f} GiB, {avail / 2**30:.1f} GiB available"
    if skip:
        table.add("train", "full preset", None, "", note=skip)
        log("full preset " + skip)
        return res
    t0 = time.perf_counter()
    torch.manual_seed(0)
    full = XVLA(mcfg)
    log(f"full preset built: {n:,} parameters in {time.perf_counter() - t0:.1f} s")
    if do_infer:
        res["infer_full"] = bench_infer("full", full, cfg.infer_reps, table, log)
    if do_train:
        tf = res["train_full"] = bench_train("full", full, synthetic_batch(mcfg, cfg.full_batch), cfg.full_reps,
                                             optim, matmul_rate, table, log)
        if tt := res.get(f"train_tiny_b{cfg.tiny_batches[0]}"):
            rt, rf = tf["step"]["median"] / tt["step"]["median"], tf["flops"] / tt["flops"]
            table.add("train", "full / tiny step time", rt, "x", rt / rf, f"FLOP ratio full / tiny ({rf:.0f}x)",
                      note=f"tiny B={tt['batch']}, full B={tf['batch']}")
    return res


# ---------- ik / control: robot.py

def joint_path(n, fps=30.0):
    """A smooth reachable joint path of n ticks (about 0.3 Hz sweeps of every joint around REST_Q)."""
    s = np.arange(n)[:, None] / fps
    amp, freq = np.array([0.7, 0.35, 0.35, 0.3, 0.8]), np.array([0.23, 0.31, 0.37, 0.29, 0.41])
    return robot.REST_Q + amp * np.sin(2 * np.pi * freq * s)        # (n, 5) rad


def solve_ik(targets, warm):
    """robot.ik on each target, seeded by the last solution (warm) or REST_Q -> (median s, converged, iterations)."""
    q, ts, infos = robot.REST_Q.copy(), [], []
    for T in targets:
        t0 = time.perf_counter()
        q, info = robot.ik(T, q if warm else robot.REST_Q)
        ts.append(time.perf_counter() - t0)
        infos.append(info)
    success, iters = np.mean([(i["success"], i["iters"]) for i in infos], axis=0)
    return statistics.median(ts), float(success), float(iters)


def bench_ik(cfg, table, log):
    targets = robot.fk(joint_path(cfg.ik_ticks))                    # (n, 4, 4)
    (tw, conv_w, it_w), (tc, conv_c, it_c) = solve_ik(targets, True), solve_ik(targets, False)
    table.add("ik", f"warm-started tick ({len(targets)} poses, 30 fps path)", tw * 1e3, "ms", tw / tc,
              "cold REST_Q seed, same poses", note=f"{it_w:.1f} vs {it_c:.1f} iterations")
    table.add("ik", "warm convergence rate", conv_w, "fraction", conv_w / conv_c if conv_c else None,
              "cold convergence rate")
    lo, hi = 0.8 * robot.JOINT_LIMITS_RAD.T                         # (5,) each: well inside the limits
    tr, conv_r, _ = solve_ik(robot.fk(np.random.default_rng(0).uniform(lo, hi, (cfg.ik_random, 5))), False)
    table.add("ik", f"random reachable pose, cold ({cfg.ik_random} poses)", tr * 1e3, "ms", tr / tw, "warm tick",
              note=f"converged {conv_r:.2f}")
    log(f"ik: warm {tw * 1e3:.2f} ms ({conv_w:.3f}), cold {tc * 1e3:.2f} ms ({conv_c:.3f}), random {tr * 1e3:.2f} ms "
        f"({conv_r:.3f})")
    return dict(warm_s=tw, cold_s=tc, warm_converged=conv_w, cold_converged=conv_c, warm_iters=it_w, cold_iters=it_c,
                random_s=tr, random_converged=conv_r, placo=bench_placo(targets, table),
                ikpy=bench_ikpy(targets, tw, table))


def bench_placo(targets, table, rounds=3):
    """placo (optional, pip install placo; LeRobot's IK backend) on the same warm-started path behind robot.ik's
    interface: the seed written and the joints read back every target, solve(True) + update_kinematics repeated
    until robot.ik's own stop (a tenth of its tolerances: 0.05 mm and 1e-3 rad). Blocks of both alternate (rounds
    pairs); the ratio is the median over pairs of robot.ik's block median / placo's. Not installed -> one row."""
    urdf = os.path.join(os.path.dirname(os.path.abspath(__file__)), "assets", "so101", "so101_new_calib_nomesh.urdf")
    try:
        with warnings.catch_warnings():                              # its hppfcl -> coal rename notice
            warnings.simplefilter("ignore", DeprecationWarning)
            import placo
    except ImportError:
        table.add("ik", "placo on the same path", None, "", note="placo not installed")
        return None
    arm = placo.RobotWrapper(urdf, placo.Flags.ignore_collisions)
    solver = placo.KinematicsSolver(arm)
    solver.mask_fbase(True)
    task = solver.add_frame_task("gripper_frame_link", np.eye(4))
    task.configure("gripper_frame_link", "soft", 1.0, 0.1)                # robot.ik's rot_weight 0.1 m/rad
    pos, ori = task.position(), task.orientation()

    def placo_block():
        q, ts, ok, steps = robot.REST_Q.copy(), [], 0, 0
        for T in targets:
            t0 = time.perf_counter()
            for name, v in zip(robot.JOINT_NAMES, q.tolist()):
                arm.set_joint(name, v)
            arm.update_kinematics()
            task.T_world_frame = T
            for it in range(100):
                pos.update(), ori.update()
                if pos.error_norm() < 5e-5 and ori.error_norm() < 1e-3:
                    break
                solver.solve(True)
                arm.update_kinematics()
            q = np.array([arm.get_joint(name) for name in robot.JOINT_NAMES])
            ts.append(time.perf_counter() - t0)
            Tq = robot.fk(q)
            ok += np.linalg.norm(Tq[:3, 3] - T[:3, 3]) < 5e-4
            steps += it
        return statistics.median(ts), ok / len(targets), steps / len(targets)

    pairs = [(solve_ik(targets, True), placo_block()) for _ in range(rounds)]
    ratio = statistics.median(a[0] / b[0] for a, b in pairs)
    ours, t = (statistics.median(p[k][0] for p in pairs) for k in (0, 1))
    conv, steps = pairs[-1][1][1:]
    table.add("ik", "warm-started tick beside placo", ours * 1e3, "ms", ratio,
              "placo, same path, robot.ik's interface and stop", note=f"median of {rounds} alternating pairs; placo "
              f"{t * 1e3:.3f} ms, converged {conv:.2f}, {steps:.2f} steps")
    return dict(tick_s=t, ours_tick_s=ours, ratio_ours_over_placo=ratio, converged=conv, steps=steps)


def bench_ikpy(targets, t_ours, table):
    """ikpy (optional, pip install ikpy) on the same warm-started path. Not installed here -> one table row."""
    urdf = os.path.join(os.path.dirname(os.path.abspath(__file__)), "assets", "so101", "so101_new_calib_nomesh.urdf")
    try:
        from ikpy.chain import Chain
        chain = Chain.from_urdf_file(urdf, base_elements=["base_link"], last_link_vector=None)
        active = sum(l.joint_type != "fixed" for l in chain.links)
        q_full, ts, ok = np.zeros(len(chain.links)), [], []
        for T in targets:
            t0 = time.perf_counter()
            q_full = chain.inverse_kinematics(T[:3, 3], T[:3, :3], orientation_mode="all", initial_position=q_full)
            ts.append(time.perf_counter() - t0)
            ok.append(np.linalg.norm(chain.forward_kinematics(q_full)[:3, 3] - T[:3, 3]) < 5e-4)
        t = statistics.median(ts)
        table.add("ik", "ikpy warm-started tick", t * 1e3, "ms", t / t_ours, "robot.ik warm tick",
                  note=f"pos converged {np.mean(ok):.2f}; {active} active links")
        return dict(tick_s=t, converged=float(np.mean(ok)))
    except Exception as e:                          # not installed, or ikpy's URDF parsing differs across versions
        missing = isinstance(e, ImportError)
        table.add("ik", "ikpy on the same path", None, "",
                  note="ikpy not installed" if missing else f"ikpy failed: {type(e).__name__}: {e}"[:120])
        return None if missing else dict(error=str(e))


def bench_control(cfg, table, log):
    emu = EmulatedSO101(seed=0)
    arm = SO101(robot.FeetechBus(emu), DEFAULT_CALIBRATION)
    arm.connect()
    ctl = robot.Controller(arm)
    T = robot.fk(joint_path(cfg.control_ticks))
    actions = np.pad(robot.pose_to_ee6d(T, np.zeros(len(T))), ((0, 0), (0, 10)))   # (n, 20): no second arm
    dt = 1.0 / ctl.cfg.fps
    ticks, ok = [], 0
    for a in actions:
        t0 = time.perf_counter()
        ok += bool(ctl.tick(a)["ok"])
        ticks.append(time.perf_counter() - t0)
        emu.advance(dt)                                             # simulated clock, outside the timer
    # the parts alone, on the same bus: SYNC_READ of 6 servos, warm IK along the same path, SYNC_WRITE of 6 goals
    laps, q = [], arm.read_joints()[0]
    for Tk in T:
        t0 = time.perf_counter()
        raw = arm.read_raw()
        t1 = time.perf_counter()
        q, _ = robot.ik(Tk, q, rot_weight=ctl.cfg.rot_weight, limits=ctl.limits)
        t2 = time.perf_counter()
        arm.write_goal_raw(raw)
        laps.append((t1 - t0, t2 - t1, time.perf_counter() - t2))
        emu.advance(dt)
    tick, rd, ik_t, wr = (statistics.median(t) for t in (ticks, *zip(*laps)))  # medians: tick, then its parts
    table.add("control", f"Controller.tick over the emulated bus ({len(ticks)} ticks)", tick * 1e3, "ms",
              tick / (rd + ik_t + wr), "sync read + IK + sync write timed alone", note=f"{ok}/{len(ticks)} ok")
    for what, t in (("sync read (6 servos)", rd), ("IK (warm)", ik_t), ("sync write (6 goals)", wr)):
        table.add("control", what, t * 1e3, "ms", t / tick, "tick")
    table.add("control", "tick vs 30 fps budget", tick * 1e3, "ms", tick / dt, f"{dt * 1e3:.1f} ms")
    table.add("control", "ticks per second (1 / median tick)", 1.0 / tick, "1/s", 1.0 / tick / 1000.0,
              "1,000 ticks/s (the speed target for a 30-60 fps loop with room to spare)")
    log(f"control: tick {tick * 1e3:.2f} ms = read {rd * 1e3:.2f} + ik {ik_t * 1e3:.2f} + write {wr * 1e3:.2f}")
    return dict(tick_s=tick, read_s=rd, ik_s=ik_t, write_s=wr, ok=ok, ticks=len(ticks))


# ---------- render / datagen: sim.py and data.py

def bench_render(cfg, table, log):
    res = {}
    for task in ("pickplace-multicolor", "cloth-corner-fold"):
        for size in cfg.render_sizes:
            w = sim.World(task, seed=0, image_size=size)
            w.reset()
            fps, fps_ann = (1.0 / timed(lambda: w.observe(annotations=ann), cfg.render_frames)["median"]
                            for ann in (False, True))
            res[f"{task}@{size}"] = dict(fps=fps, fps_annotated=fps_ann)
            base = res[f"{task}@{cfg.render_sizes[0]}"]["fps"]     # the first (smallest) size of this task
            table.add("render", f"{task} {size}x{size} (primary + wrist)", fps, "frames/s", fps / base,
                      f"{cfg.render_sizes[0]}x{cfg.render_sizes[0]} same task",
                      note=f"with annotations {fps_ann:.1f} fps")
    log("render: " + ", ".join(f"{k} {v['fps']:.1f} fps" for k, v in res.items()))
    return res


def bench_datagen(cfg, table, log):
    """Seconds per episode of data.generate_toy (tiny preset; failed expert demos are redone and count)."""
    task, n, size = "pickplace-multicolor", cfg.datagen_episodes, data.ToyConfig.preset("tiny").image_size
    w = sim.World(task, seed=0, image_size=size)
    w.reset()
    ex, t0 = sim.Expert(w), time.perf_counter()
    while not ex.done and not w.done:
        w.observe()
        w.step(ex.act())
    roll = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        data.generate_toy(task=task, out=os.path.join(tmp, "ds"), episodes=n, preset="tiny", seed=0)
    per = (time.perf_counter() - t0) / n
    table.add("datagen", f"{task} episode (data.py generate_toy, tiny, {size} px)", per, "s", per / roll,
              "one expert rollout with observe(), nothing written", note=f"{n} episodes")
    log(f"datagen: {per:.2f} s/episode, rollout {roll:.2f} s")
    return dict(task=task, episodes=n, per_episode_s=per, rollout_s=roll)


# ---------- Run

# ---------- stages: where a reproduce.py run's time went, one run against another (read, not timed)

def stage_kind(name):
    """reproduce.py's stage names -> its kinds: data/ eval/ check/ check-colours/ distill/, every other one trains
    (a study's "seed-S/" prefix is skipped)."""
    head = name.split("/")[1 if name.startswith("seed-") and "/" in name else 0]
    return {"check-colours": "check"}.get(head, head if head in ("data", "eval", "check", "distill") else "train")


def stage_times(path, seed=None):
    """A reproduce.py output's stage seconds: results.json (the main job) or study.json (seed: that seed's stages)
    -> dict(stages, cpu / wall seconds by kind and in all, elapsed wall from the stages' finish times or None)."""
    d = read_json(path)                                               # a study.json is megabytes: read it whole
    if not isinstance(d, dict) or not isinstance(d.get("stages"), dict):
        raise ValueError(f"{path}: not a reproduce.py results.json / study.json (no 'stages')")
    st = d["stages"]
    if seed is not None:
        pre = f"seed-{seed}/"
        st = {k[len(pre):]: v for k, v in st.items() if k.startswith(pre)}
        if not st:
            raise ValueError(f"{path}: no stages of seed {seed}")
    kinds = {}
    for name, v in st.items():
        k = kinds.setdefault(stage_kind(name), dict(cpu=0.0, wall=0.0, n=0))
        k["cpu"], k["wall"], k["n"] = k["cpu"] + v["cpu_seconds"], k["wall"] + v["seconds"], k["n"] + 1
    ends = [(calendar.timegm(time.strptime(v["finished"], "%Y-%m-%d %H:%M:%S UTC")), v["seconds"]) for v in st.values()
            if "finished" in v]
    elapsed = max(e for e, _ in ends) - min(e - s for e, s in ends) if len(ends) == len(st) else None
    return dict(stages=len(st), kinds=kinds, cpu=sum(k["cpu"] for k in kinds.values()),
                wall=sum(k["wall"] for k in kinds.values()), elapsed=elapsed, commit=d.get("commit"))


def bench_stages(before, after, table, log, seed=None):
    """Stage CPU minutes by kind, AFTER / BEFORE (same machine type for the ratio to mean anything)."""
    b, a = stage_times(before, seed), stage_times(after, seed)
    what = "one study seed" if seed is not None else "run"
    for k in sorted(set(b["kinds"]) | set(a["kinds"])):
        vb, va = b["kinds"].get(k, {}).get("cpu", 0.0), a["kinds"].get(k, {}).get("cpu", 0.0)
        table.add("stages", f"{what}: {k} CPU", va / 60, "min", va / vb if vb else None, f"{vb / 60:.1f} min before")
    table.add("stages", f"{what}: all stages CPU ({a['stages']} vs {b['stages']} stages)", a["cpu"] / 60, "min",
              a["cpu"] / b["cpu"], f"{b['cpu'] / 60:.1f} min before")
    if a["elapsed"] and b["elapsed"]:
        table.add("stages", f"{what}: elapsed wall, first start to last finish", a["elapsed"] / 60, "min",
                  a["elapsed"] / b["elapsed"], f"{b['elapsed'] / 60:.1f} min before")
    log(f"stages: {a['cpu'] / 60:.1f} vs {b['cpu'] / 60:.1f} CPU min ({a['cpu'] / b['cpu']:.2f}x)")
    return dict(before=b, after=a, seed=seed)


def headline(res):
    """The figures the README's performance table tracks, picked from this run: [(figure, value, detail)]."""
    gib = lambda b: "" if b is None else f"peak RSS {b / 2**30:.1f} GiB"
    out = [(f"{v['name']} train step B={v['batch']} ({v['optim']})", f"{v['step']['median'] * 1e3:.0f} ms",
            gib(v["peak_rss_bytes"])) for k, v in res.items() if k.startswith("train_")]
    out += [(f"{v['name']} action chunk B=1 (VLM + {v['steps']} passes)", f"{v['chunk']['median'] * 1e3:.0f} ms",
             gib(v["peak_rss_bytes"])) for k, v in res.items() if k.startswith("infer_")]
    ik, ctl = res.get("ik") or {}, res.get("control") or {}
    if "warm_s" in ik:
        out.append(("IK per target (warm-started 30 fps path)", f"{ik['warm_s'] * 1e3:.3f} ms",
                    f"converged {ik['warm_converged']:.0%}, {ik['warm_iters']:.1f} iterations"))
    if "tick_s" in ctl:
        out.append(("control tick over the emulated bus", f"{1 / ctl['tick_s']:.0f} ticks/s",
                    f"median tick {ctl['tick_s'] * 1e3:.2f} ms, {ctl['ok']}/{ctl['ticks']} ok"))
    return out


def run(cfg, only=SECTIONS, log=print, stages=None, stages_seed=None):
    table, res, info = Table(), {}, machine_info()
    log(machine_line(info))
    if stages:
        res["stages"] = bench_stages(*stages, table, log, seed=stages_seed)
    if "matmul" in only or "train" in only:
        res["matmul"] = bench_matmul(cfg, table, log)
    rate = res.get("matmul", {}).get("flops_per_s")
    if "train" in only or "infer" in only:
        res.update(bench_models(cfg, rate, table, log, do_train="train" in only, do_infer="infer" in only))
    for name, fn in dict(ik=bench_ik, control=bench_control, render=bench_render, datagen=bench_datagen).items():
        if name in only:
            try:
                res[name] = fn(cfg, table, log)
            except Exception as e:                                  # one broken section must not hide the others
                table.add(name, "section failed", None, "", note=f"{type(e).__name__}: {e}"[:160])
                res[name] = dict(error=f"{type(e).__name__}: {e}")
                log(f"{name}: FAILED {type(e).__name__}: {e}")
    info["loadavg_end"] = _loadavg()
    return dict(machine=info, config=asdict(cfg), rows=table.rows, results=res, headline=headline(res)), table


def main(argv=None):
    ap = OneLineParser(prog="bench.py", description="Speed and memory as ratios against same-run baselines.")
    ap.add_argument("--quick", action="store_true", help="smallest settings (seconds; the smoke test), no full preset")
    ap.add_argument("--json", default=None, help="also write machine, config, table rows and raw numbers here")
    ap.add_argument("--force", action="store_true", help="replace a --json file that bench.py did not write")
    ap.add_argument("--only", nargs="+", default=list(SECTIONS), choices=SECTIONS + ("stages",),
                    help="run only these sections (stages: nothing timed, only the --stages comparison)")
    ap.add_argument("--full-batch", type=int, help="batch of the full-preset step (default 1; 0 skips it: ~20 GB RAM)")
    ap.add_argument("--full-optim", choices=["adamw", "sgd"],
                    help="optimizer of the full step; sgd saves the 7 GB of AdamW moments (auto when RAM is short)")
    ap.add_argument("--reps", type=int, help="override the repetitions of the tiny train step")
    ap.add_argument("--stages", nargs=2, metavar=("BEFORE", "AFTER"), help="also compare two finished reproduce.py "
                    "runs' stage CPU by kind (results.json or study.json; --only stages: this alone)")
    ap.add_argument("--stages-seed", type=int, help="with study.json files: compare this training seed's stages")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (0 = torch's default). Default 1: on a "
                    "shared 2-core machine two OpenMP threads spin while other jobs hold the cores (30-60x slower)")
    a = ap.parse_args(argv)
    for flag, v, lo, why in (("--threads", a.threads, 0, " (0 = torch's default)"), ("--reps", a.reps, 1, ""),
                             ("--full-batch", a.full_batch, 0, " (0 skips the full preset)")):
        if v is not None and v < lo:
            refuse(f"bench.py: {flag} {v} must be at least {lo}{why}")
    check_output("bench.py", "--json", a.json, "a bench.py report",
                 lambda p: isinstance(own_json(p), dict) and {"machine", "rows"} <= set(own_json(p)), a.force)
    if a.threads > 0:
        torch.set_num_threads(a.threads)
    cfg = BenchConfig.preset("quick" if a.quick else "default")
    for k, v in (("full_batch", a.full_batch), ("full_optim", a.full_optim), ("tiny_reps", a.reps)):
        setattr(cfg, k, getattr(cfg, k) if v is None else v)
    torch.manual_seed(0)
    if "stages" in a.only and not a.stages:
        refuse("bench.py: --only stages compares two finished runs: give them as --stages BEFORE AFTER")
    for p in a.stages or ():
        if not os.path.isfile(p):
            refuse(f"bench.py: --stages {p}: no such file (a reproduce.py results.json or study.json)")
    report, table = run(cfg, only=tuple(a.only), log=lambda s: print(s, file=sys.stderr, flush=True),
                        stages=a.stages, stages_seed=a.stages_seed)
    print(table.markdown())
    print("\nFigures the README's performance table tracks:\n\n| figure | value | detail |\n|---|---:|---|")
    print("\n".join(f"| {f} | {v} | {d} |" for f, v, d in report["headline"]))
    print("\n" + machine_line(report["machine"]))
    if a.json:
        os.makedirs(os.path.dirname(os.path.abspath(a.json)), exist_ok=True)
        write_atomic(a.json, json.dumps(data.json_safe(report), indent=1, allow_nan=False))
        print(f"wrote {a.json}", file=sys.stderr)
    return report


if __name__ == "__main__":
    from machinery.cli_guard import cli
    sys.exit(cli(main, "bench.py"))
