"""Machinery, not the thesis: eval.py's flag checks. Every value-taking flag of every subcommand and every output
path is checked before any work; a bad one is refused in one line with exit code 2, nothing written
(docs/conventions.md "Errors"). The tasks' stages come from eval.py as a TaskSpec (machinery/trial_log.py).
"""
import math
import os

from machinery.cli import check_output, is_png, is_summary, is_trial_log, own_json, read_json, refuse
from machinery.files import read_prefix
from machinery.real_arm import camera_specs
from machinery.study_stats import STUDY_MARK, plot_name


def sweep_points(args, base):
    """[(light, jitter, model name, filmstrip path)] of `eval.py sim`: one model row per sweep point."""
    pts = [(l, j) for l in args.light for j in args.cam_jitter]
    root, ext = os.path.splitext(args.filmstrip or "")
    return [(l, j, base if len(pts) == 1 else f"{base} light={l:g} jitter={j:g}",
             args.filmstrip and (args.filmstrip if len(pts) == 1 else f"{root}_l{l:g}_j{j:g}{ext}")) for l, j in pts]


MAX_TRIALS = 100_000  # the thesis runs 16-120 trials per task; the plan is a list made before the first trial, so
# --trials 10**12 ran into MemoryError instead of a refusal (100,000 rollouts take days even with the expert)
RANGES = {  # flag -> (lowest, highest) accepted; NaN fails both comparisons
    "trials": (1, MAX_TRIALS), "replan": (1, math.inf), "batch": (1, math.inf), "workers": (1, 256),
    "film_trials": (1, math.inf), "threads": (1, 1024), "batch_size": (1, math.inf), "max_batches": (1, math.inf),
    "image_size": (16, 2048),                                       # sim.World renders at least 16 px
    "seed": (0, 2 ** 32 - 1),                                       # world seeds are seed * 100003 + trial >= 0
    "time_limit": (0.1, 3600.0), "home_seconds": (0.0, 600.0), "control_hz": (7.5, 1000.0),   # >= the data rate
    "light": (0.01, 100.0), "cam_jitter": (0.0, 0.5), "colour_temp": (1000.0, 40000.0)}


def model_name(args):
    """The model name of `eval.py sim`/`robot`'s records: --name, else the stand-in's or the checkpoint folder's."""
    return args.name or (args.policy if args.policy != "ckpt" else os.path.basename(os.path.normpath(args.ckpt)))


def resume(args, log, plan):
    """`eval.py sim --append` on an existing log: the trial_keys of this run's `plan` (eval.trial_plan) already in
    `log` (a TrialLog), which the rollout skips, so an interrupted run continued with the same command records each
    trial once. A recorded trial of this plan's model, task, config and trial number with another world seed
    (--seed; trial i's world is seed * 100003 + i, as eval.run_group seeds it) or another rollout setting
    (--replan, --light, --colour-temp, --cam-jitter, --time-limit, --layouts, --image-size, --ckpt) belongs to
    another plan: refused in one line, before any trial (a field the old record lacks is not compared)."""
    done = set()
    for light, jitter, name, _ in sweep_points(args, model_name(args)):
        for i, (config, _, trial) in enumerate(plan):
            key = (name, args.task, str(config), trial)
            old = log.recorded.get(key)
            if old is None:
                continue
            want = dict(seed=args.seed * 100003 + i, replan=args.replan, light=float(light),
                        colour_temp=float(args.colour_temp), cam_jitter=float(jitter), time_limit=args.time_limit,
                        layouts=args.layouts, **log.extra)
            if args.image_size is not None:                 # else the checkpoint's render size, known later
                want["image_size"] = int(args.image_size)
            for f in (f for f in want if f in old and old[f] != want[f]):
                why = (f"its world seed is {old[f]!r}, --seed {args.seed} gives {want[f]}" if f == "seed" else
                       f"its {f} is {old[f]!r}, this run's {want[f]!r}")
                refuse(f"eval.py sim: --append: {args.out} holds {name} {args.task} config {config} trial {trial} "
                       f"from another plan ({why}); resume with that plan's flags, or give --name or --out for a new "
                       f"run, --force to replace the log")
            done.add(key)
    return done


def check_args(args, spec):
    """Every value-taking flag of every subcommand, before any work: one line and exit code 2 on a bad one. Also
    fills in the default --out of sim/robot, so the output checks see the path that will be written."""
    summary = lambda q: is_summary(q, spec)
    trial_log = lambda q: is_trial_log(q, spec)
    p = f"eval.py {args.cmd}"
    for k, (lo, hi) in RANGES.items() if args.cmd != "report" else ():
        v = getattr(args, k, None)
        for x in (v if isinstance(v, list) else [] if v is None else [v]):
            if not lo <= x <= hi:
                refuse(f"{p}: --{k.replace('_', '-')} {x} is out of range; give a number "
                       + (f"of at least {lo:g}" if hi == math.inf else f"from {lo:g} to {hi:g}"))
    if getattr(args, "ckpt", None):                  # a save cut between its two renames: finished before the look
        from machinery.checkpoints import settle     # (imports torch: only when a checkpoint is named)
        settle(args.ckpt)
    for flag, what in (("ckpt", "train.py checkpoint"), ("data", "dataset")):
        path = getattr(args, flag, None)
        if path is not None and not os.path.isdir(path):
            refuse(f"{p}: --{flag} {path} is not a folder; pass a {what} folder")
    for flag in ("calibration", "dino_weights", "cedirnet_maps"):
        path = getattr(args, flag, None)
        if path is not None and not os.path.exists(path):
            refuse(f"{p}: --{flag.replace('_', '-')} {path} does not exist")
    if getattr(args, "policy", "ckpt") == "ckpt" and args.cmd in ("sim", "robot") and not args.ckpt:
        refuse(f"{p}: --ckpt DIR is required unless --policy {'expert or ' if args.cmd == 'sim' else ''}rest is given")
    if getattr(args, "steer", False) and args.policy != "ckpt":
        refuse(f"{p}: --steer points a positive-control checkpoint's guidance elsewhere; "
               f"--policy {args.policy} has none")
    if getattr(args, "name", None) == "":
        refuse(f"{p}: --name must not be empty")
    if getattr(args, "device", "cpu") != "cpu":
        import torch
        try:
            dev = torch.device(args.device)
        except (RuntimeError, ValueError):
            refuse(f"{p}: --device {args.device!r} is not a torch device; use cpu, cuda or cuda:N")
        if dev.type == "cuda" and not torch.cuda.is_available():
            refuse(f"{p}: --device {args.device} asked for, but torch sees no CUDA device; use --device cpu")
    force = getattr(args, "force", False)
    if args.cmd == "report":
        if bool(args.trials) == bool(args.study):
            refuse(f"{p}: give trial JSONL files or --study FILE (one of the two)")
        if args.study:
            d = read_json(args.study) if os.path.isfile(args.study) else None
            if not (isinstance(d, dict) and isinstance(d.get("trials"), list)):
                refuse(f"{p}: --study {args.study} is not a study.json (reproduce.py --study writes one)")
            folder = os.path.dirname(os.path.abspath(args.study))
            try:
                plot = plot_name(d, args.study)
            except ValueError as e:
                refuse(f"{p}: {e}")
            check_output(p, "--study", os.path.join(folder, "study.md"), "a study table",
                         lambda q: (read_prefix(q, 64) or b"").startswith(STUDY_MARK.encode()), force, [args.study])
            check_output(p, "--study", os.path.join(folder, plot), "a PNG image", is_png, force, [args.study])
        for t in args.trials:
            if not os.path.isfile(t):
                refuse(f"{p}: trial file {t!r} does not exist; pass the JSONL written by 'eval.py sim' or 'robot'")
        check_output(p, "--json", args.json, "an eval.py summary", summary, force, args.trials)
    if args.cmd in ("sim", "robot"):
        if args.cmd == "sim" and args.layouts == "train-colours" and args.task != "pickplace-multicolor":
            refuse(f"{p}: --layouts {args.layouts} is for pickplace-multicolor, not {args.task}")
        if args.cmd == "sim" and args.layouts == "sampled" and args.task in ("pickplace-orange",):
            refuse(f"{p}: --layouts sampled is for the cloth tasks and pickplace-multicolor, not {args.task}")
        if args.cmd == "robot":
            camera_specs(args.cameras)
            if args.port != "emulated" and args.port.startswith("/dev/") and not os.path.exists(args.port):
                refuse(f"{p}: --port {args.port} does not exist; is the arm plugged in (ls /dev/ttyACM* /dev/ttyUSB*)?")
            if args.port != "emulated" and not args.calibration:
                refuse(f"{p}: a real arm needs --calibration FILE (python robot.py calibrate writes one).")
        name = model_name(args)
        suffix = "_robot" if args.cmd == "robot" else ""
        args.out = args.out or os.path.join("runs", "eval", f"{name}_{args.task}{suffix}.jsonl")
        check_output(p, "--out", args.out, "a trial log", trial_log, force,
                     [args.ckpt, getattr(args, "calibration", None)])
        if args.cmd == "sim" and os.path.exists(args.out) and not (args.append or force):
            refuse(f"{p}: {args.out} exists; pass --append to add to it, --force to replace it, or --out another file")
    if args.cmd == "sim":
        check_output(p, "--json", args.json, "an eval.py summary", summary, force, [args.ckpt, args.out])
        for *_, film in sweep_points(args, "x"):
            check_output(p, "--filmstrip", film, "a PNG image", is_png, force, [args.ckpt, args.out, args.json])
    if args.cmd == "offline":
        check_output(p, "--json", args.json, "eval.py offline numbers",
                     lambda q: "position_loss" in (own_json(q) or {}), force, [args.ckpt, args.data])
