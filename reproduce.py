"""reproduce.py -- the thesis's whole experimental lineage on the toy world, one command, resumable.

Run it:
    python reproduce.py --out runs/repro                              # tiny preset, all four tasks, 2-core CPU
    python reproduce.py --out runs/repro --dry-run                    # print the stage plan and the commands only
    python reproduce.py --out runs/repro --tasks pickplace-multicolor --trials 24
    python reproduce.py --preset full --xvla-base DIR_OF_lerobot_xvla-base --tokenizer DIR --out runs/full
    python reproduce.py --study --out runs/study --jobs 2         # 6 training seeds x 15 variants x 64 trials
    python eval.py report --study runs/study/study.json          # study.md + study.png again from study.json alone
Run it again with the same --out to resume: finished stages (a done-marker in OUT/stages/) are reused, an
interrupted training run continues from its train state, a partial dataset folder is completed. --out must be
absent, empty or an earlier run of this script (it has OUT/stages/); anything else is refused unless --force.
Every flag is checked before any work: a bad value is one line on stderr and exit code 2.

Stages, in the thesis's order (§7.2, §8; each one a subprocess of the stage's own CLI, log in OUT/logs/):
    data/T            python data.py generate           toy datasets (Table 1 tasks)
    adapt             train.py --regime baseline --stage adapt   from scratch (tiny) or lerobot/xvla-base (full)
                      on pickplace-orange (§7.2 "adaptation"), evaluated on pickplace-orange (Table 3)
    baseline/T        train.py --regime baseline --stage task   from adapt, one per task (Tables 4-8, 2)
    check-colours     the learning target: the multicolour baseline over every training-colour pair and side
                      (--colour-check-trials, eval.py --layouts train-colours)
    check             the same baseline over --check-trials trials of the thesis layouts (familiarity view)
    distill/T         distill.py, frozen task baseline: oracle-dino on the cube task, oracle-cedirnet on the cloth
                      tasks (§8.2, Tables 9-10, Figs. 8-9; the toy oracles stand in for DINOv2 / CeDiRNet)
    control/T         train.py --regime control from the baseline: the compute-matched "+3K" (§8.3.1)
    implicit/T        train.py --regime implicit --stage 2 from distill/T (Eq. 39, Table 11)
    explicit-F/T      train.py --regime explicit --fusion F from implicit/T, cloth tasks only (§8.3.2, Table 12):
                      F = concat, concat-gated, selected, selected-gated, and hidden (the hidden-guidance control)
    control4k/T       train.py --regime control --stage explicit from implicit/T: Table 12's "+4K" (VLM frozen)
    eval/M/T          eval.py sim on every model M of task T (Tables 3-8, 13-20), JSONL trial records
    report            OUT/results.md and OUT/results.json
The seed-and-trial study (--study, recipe.STUDY): the cloth-corner-box lineage from data generation on, once per
training seed S (--study-seeds, default 0-5) in OUT/seed-S (stages seed-S/<stage>); every variant (STUDY_VARIANTS:
baseline, control "+3K", implicit at three lambdas, concat, selected, the hidden control that trains the VLM,
control4k "+4K", the positive / negative controls and the positive controls' steering checks; --study-variants
cuts or extends it) evaluated on the same --study-trials (64) sampled layouts (one eval.py --seed, --seed); its
explicit stage on recipe.STUDY_EXPLICIT's budget; no adaptation evaluation or learning checks;
--study-multicolour adds the multicolour lineage on the first 3 seeds. Then OUT/study.json (every trial, command,
commit, machine, stage times), OUT/study.md and OUT/study.png (write_study: intervals over seeds and trials).
Outputs: OUT/data/T, OUT/ckpt/<stage>, OUT/eval/<model>__<task>.jsonl, OUT/film/*.png, OUT/logs/<stage>.log,
OUT/stages/<stage>.json (done-markers with the command and its seconds), OUT/results.md, OUT/results.json.

Dimension legend: T task, M model (a checkpoint folder), N trials per evaluation.
Choices (flagged): toy oracles replace DINOv2/CeDiRNet (no downloads); the CeDiRNet decoder is distilled per
cloth task from that task's baseline (the thesis distils one from the cloth-folding policy, §7.2); the tiny
preset's dataset sizes and step counts are ours (recipe.py, with the reason for each); every child gets
OMP_NUM_THREADS=1 (bench.py: two OpenMP threads on a shared 2-core box ran tiny steps 30-60x slower); on Linux
the stage scripts are forked from this process with torch already imported (~2 s of CPU saved per stage; the same
outputs byte for byte; REPRODUCE_FORK=0 starts a fresh interpreter per stage instead).
"""
import json
import os
import shlex
import subprocess
import sys
import time
from collections import Counter
from dataclasses import asdict, dataclass, field, replace

import recipe
from eval import KNOWN_COLOURS, SPEC, STAGES, TASKS, read_trials, wilson
from machinery.cli import OneLineParser, check_output, refuse, write_json_atomic
from machinery.study_stats import STEERED, study_columns, study_refs, write_study

HERE = os.path.dirname(os.path.abspath(__file__))
CLOTH = ("cloth-corner-box", "cloth-corner-fold")
FUSIONS = ("concat", "concat-gated", "selected", "selected-gated")
SHORT = dict(zip(TASKS, ("ppo", "ppm", "ccb", "ccf")))             # folder / stage-name suffix per task


@dataclass
class ReproConfig:
    data_preset: str = "tiny"         # data.py generate --preset (render size; tiny = 64 px = the tiny model's input)
    train_preset: str = "tiny"        # train.py / distill.py --preset
    episodes: dict = field(default_factory=dict)   # task -> episodes (empty: data.py's preset)
    steps: dict = field(default_factory=dict)      # stage kind (or "kind/task") -> optimizer steps (empty: preset)
    decay: dict = field(default_factory=dict)      # kind (or "kind/task") -> cosine horizon (default: steps)
    batch: dict = field(default_factory=dict)      # stage kind -> batch size (empty: the preset's)
    task_args: dict = field(default_factory=dict)  # task -> extra train.py argv for every training run on it
    data_args: dict = field(default_factory=dict)  # task -> extra data.py generate argv
    trials: int = 0                   # per evaluation; 0 = eval.py's default (4 per thesis layout)
    check_trials: int = 200           # multicolour baseline on the thesis layouts (half command a known colour)
    colour_check_trials: int = 120    # ... on every training-colour pair (the learning target; 10 per layout)
    threads: int = 1

    @staticmethod
    def preset(name):
        if name == "full":            # the thesis's scale: Table 1 episode counts, §7.2 steps (train.py thesis)
            return ReproConfig(data_preset="full", train_preset="thesis", check_trials=200, colour_check_trials=120)
        if name == "tiny":
            # recipe.py's numbers (the reasons are there), as the flags this script has always passed: data.py's and
            # train.py's tiny presets read the same numbers, so a stage's flags restate what its preset resolves
            per_task = lambda field, kinds: {f"{k}/{t}": tiny_row(k, t)[field] for t in recipe.TASKS for k in kinds
                                             if tiny_row(k, t).get(field) != tiny_row(k).get(field)}
            early = {t: tiny_row("baseline", t) for t in recipe.TASKS}
            return ReproConfig(
                episodes={t: d["episodes"] for t, d in recipe.DATA.items()},
                steps=dict({k: tiny_row(k)["steps"] for k in ROWS}, **per_task("steps", ROWS)),
                decay=dict({k: tiny_row(k)["decay_steps"] for k in ("adapt", "baseline")},
                           **per_task("decay_steps", ("adapt", "baseline"))),
                batch={"baseline": tiny_row("baseline")["batch_size"]},
                task_args={t: ["--early-frames", str(e["early_frames"]), "--early-repeat", str(e["early_repeat"])]
                           for t, e in early.items() if e.get("early_frames")},
                data_args={t: ["--counterparts"] for t, d in recipe.DATA.items() if d.get("counterparts")})
        raise ValueError(f"unknown preset {name!r}; use 'tiny' or 'full'")


# the training stage kinds of the plan -> train.py's regime rows, the keys of recipe.py's TRAIN and TASKS
ROWS = {"adapt": "baseline/adapt", "baseline": "baseline/task", "distill": "implicit/1", "control": "control/implicit",
        "implicit": "implicit/2", "explicit": "explicit/fusion", "control4k": "control/explicit"}


def tiny_row(kind, task=None):
    """recipe.py's numbers for a training stage kind on `task`'s data: TRAIN's row with TASKS' changes."""
    return dict(recipe.TRAIN[ROWS[kind]], **recipe.TASKS.get(task, {}).get(ROWS[kind], {}))


# ----------------------------------------------------------------------------------------------------------
# The stage plan

@dataclass
class Stage:
    name: str                         # unique, also the log / marker file name ('/' -> '__')
    kind: str                         # data | train | distill | eval | check
    cmd: list                         # argv of the child process
    out: str                          # the folder or file the stage produces
    resume: list = field(default_factory=list)    # extra argv when `out` holds an interrupted run
    meta: dict = field(default_factory=dict)      # model / task / what it is (for the report)

    @property
    def key(self):
        return self.name.replace("/", "__")


def _py(script):
    # children run with cwd = this folder; the script is named relatively so a done-marker (which stores the
    # command) stays valid when the checkout moves
    return [sys.executable, script]


def build_plan(cfg, out, tasks=TASKS, xvla_base=None, tokenizer=None, seed=0, eval_seed=None, study=False):
    """The stages in the thesis's order for `tasks` (the adaptation stage always runs on pickplace-orange).
    `seed` seeds data generation and training, `eval_seed` (default: `seed`) the evaluations' trial plan.
    study: the seed-and-trial study's plan (recipe.STUDY): evaluations on sampled layouts, implicit at the other
    lambdas, the hidden control that trains the VLM, and the positive / negative controls (CONTROL_VARIANTS)."""
    for t in tasks:
        if t not in TASKS:
            raise ValueError(f"--tasks {t!r} is not a thesis task; choose from {', '.join(TASKS)}")
    D = lambda t: os.path.join(out, "data", SHORT[t])
    C = lambda s: os.path.join(out, "ckpt", s)
    plan, models = [], []                                      # models: (stage name, ckpt, task, kind)
    extra_tok = ["--tokenizer", tokenizer] if tokenizer else []

    def data(t):
        cmd = _py("data.py") + ["generate", "--task", t, "--preset", cfg.data_preset, "--out", D(t),
                                "--seed", str(seed), "--no-progress"]
        if t in cfg.episodes:
            cmd += ["--episodes", str(cfg.episodes[t])]
        cmd += list(cfg.data_args.get(t, ()))
        plan.append(Stage(f"data/{SHORT[t]}", "data", cmd, D(t), meta=dict(task=t)))

    def train(name, kind, t, init, regime, extra=(), model_label=None, steps=None):
        cmd = _py("train.py") + ["--regime", regime, "--init", init, "--data", D(t), "--out", C(name),
                                 "--preset", cfg.train_preset, "--seed", str(seed)] + list(extra) + extra_tok
        steps = steps or cfg.steps.get(f"{kind}/{t}", cfg.steps.get(kind))  # a per-task count overrides the kind's
        if steps:
            cmd += ["--steps", str(steps)]
            if kind in ("adapt", "baseline"):                  # keep the schedule's shape at the shorter length
                decay = cfg.decay.get(f"{kind}/{t}", cfg.decay.get(kind, steps))
                cmd += ["--decay-steps", str(decay)]
        if kind in cfg.batch:
            cmd += ["--batch-size", str(cfg.batch[kind])]
        cmd += list(cfg.task_args.get(t, ()))
        plan.append(Stage(name, "train", cmd, C(name), resume=["--resume"],
                          meta=dict(task=t, regime=regime, model=model_label or name, init=init)))
        models.append((name, C(name), t, kind))

    def explicit(name, kind, t, regime, extra):
        """An explicit-stage run (a fusion, a hidden control, control4k, a study control): from the implicit
        checkpoint as §8.3.2, or in the study its own recipe (recipe.STUDY_EXPLICIT: the reasons)."""
        x = recipe.STUDY_EXPLICIT
        if not study:
            return train(name, kind, t, C(f"implicit/{SHORT[t]}"), regime, extra)
        fusion = extra[extra.index("--fusion") + 1] if "--fusion" in extra else "hidden"
        drop = x["vision_dropout_concat" if fusion.startswith("concat") else "vision_dropout"]   # G enters: hide Z
        flags = [f for k, v in x.items() if k not in ("init", "steps", "vision_dropout", "vision_dropout_concat")
                 for f in (f"--{k.replace('_', '-')}", f"{v:g}")] + \
            (["--vision-dropout", f"{drop:g}"] if fusion != "hidden" else [])
        zs = os.path.join(out, "zstore", f"{SHORT[t]}.safetensors")   # one per seed and task: the first run builds
        frozen = ["--cache-z", "--z-store", zs] if "--train-vlm" not in extra else []   # exact for a frozen VLM
        train(name, kind, t, C(f"{x['init']}/{SHORT[t]}"), regime, list(extra) + flags + frozen, steps=x["steps"])

    def evaluate(name, t, trials=None, check=False, layouts=None, steer=False):
        label = name.replace("/", "-")
        if steer:                                              # the positive control's steering check
            label = f"{name.split('/')[0]}{STEERED}-{SHORT[t]}"
        layouts = layouts or (recipe.STUDY["layouts"] if study else "thesis")
        colours = layouts == "train-colours"
        suffix = ("__check" if check else "") + ("_colours" if colours else "")
        path = os.path.join(out, "eval", f"{label}__{SHORT[t]}{suffix}.jsonl")
        n = trials if trials is not None else cfg.trials
        cmd = _py("eval.py") + ["sim", "--ckpt", C(name), "--task", t, "--out", path, "--name", label,
                                "--seed", str((seed if eval_seed is None else eval_seed) + check),
                                "--threads", str(cfg.threads)]
        if not check:                                          # a filmstrip of the first trials of each model
            cmd += ["--filmstrip", os.path.join(out, "film", f"{label}__{SHORT[t]}.png")]
        cmd += (["--trials", str(n)] if n else []) + (["--layouts", layouts] if layouts != "thesis" else [])
        cmd += ["--steer"] if steer else []
        stage = (("check-colours/" if colours else "check/") if check else "eval/") + f"{label}/{SHORT[t]}"
        plan.append(Stage(stage, "check" if check else "eval", cmd, path, meta=dict(task=t, model=label,
                                                                                 layouts=layouts)))

    for t in dict.fromkeys(("pickplace-orange",) + tuple(tasks)):
        data(t)
    train("adapt", "adapt", "pickplace-orange", xvla_base or "scratch", "baseline", ["--stage", "adapt"], "adaptation")
    evaluate("adapt", "pickplace-orange")
    others = [t for t in tasks if t != "pickplace-orange"]         # the adaptation task has no later stages
    for t in others:
        b = f"baseline/{SHORT[t]}"
        train(b, "baseline", t, C("adapt"), "baseline", ["--stage", "task"])
        evaluate(b, t)
        for n, layouts in ((cfg.colour_check_trials, "train-colours"), (cfg.check_trials, "thesis")):
            if t == "pickplace-multicolor" and n:                 # the learning check, then the familiarity view
                evaluate(b, t, trials=n, check=True, layouts=layouts)
    for t in others:
        teacher = "oracle-cedirnet" if t in CLOTH else "oracle-dino"
        name = f"distill/{SHORT[t]}"
        cmd = _py("distill.py") + ["--teacher", teacher, "--init", C(f"baseline/{SHORT[t]}"), "--data", D(t),
                                   "--out", C(name), "--preset", cfg.train_preset, "--seed", str(seed)] + extra_tok
        if teacher == "oracle-dino":
            # the oracle's random projection depends on the class count: use train.py's (len(sim.SEG)) so the
            # implicit stage aligns the decoder to the same targets it was distilled on (distill.py defaults to 8)
            import sim
            cmd += ["--num-classes", str(len(sim.SEG))]
        if "distill" in cfg.steps:
            cmd += ["--steps", str(cfg.steps["distill"])]
        plan.append(Stage(name, "distill", cmd, C(name), resume=["--resume"], meta=dict(task=t, teacher=teacher)))
    for t in others:
        s, guide = SHORT[t], ("cedirnet" if t in CLOTH else "dino")
        train(f"control/{s}", "control", t, C(f"baseline/{s}"), "control")
        evaluate(f"control/{s}", t)
        train(f"implicit/{s}", "implicit", t, C(f"distill/{s}"), "implicit", ["--stage", "2", "--guide", guide])
        evaluate(f"implicit/{s}", t)
        for lam in recipe.STUDY["lambdas"] if study else ():        # lambda_guide: the thesis gives none
            name = f"implicit-l{lam:g}/{s}"
            train(name, "implicit", t, C(f"distill/{s}"), "implicit",
                  ["--stage", "2", "--guide", guide, "--lambda-guide", f"{lam:g}"])
            evaluate(name, t)
    for t in [t for t in tasks if t in CLOTH]:
        s = SHORT[t]
        for f in FUSIONS + ("hidden",):
            name = f"explicit-{f}/{s}"
            explicit(name, "explicit", t, "explicit", ["--fusion", f, "--guide-source", "cedirnet"])
            evaluate(name, t)
        if study:           # the one hidden control with a path from L_guide to the actions: the VLM trains too
            explicit(f"explicit-hidden-vlm/{s}", "explicit", t, "explicit",
                     ["--fusion", "hidden", "--guide-source", "cedirnet", "--train-vlm"])
            evaluate(f"explicit-hidden-vlm/{s}", t)
        explicit(f"control4k/{s}", "control4k", t, "control", ["--stage", "explicit"])
        evaluate(f"control4k/{s}", t)
    for t in [t for t in tasks if study and t in CONTROL_TASKS]:
        s = SHORT[t]
        if t not in CLOTH:                  # the positive controls' reference on the explicit stage's budget
            explicit(f"control4k/{s}", "control4k", t, "control", ["--stage", "explicit"])
            evaluate(f"control4k/{s}", t)
        for variant, (fusion, source) in CONTROL_VARIANTS.items():
            if t in CLOTH or variant.startswith("positive-"):     # the multicolour task: the positive control only
                explicit(f"{variant}/{s}", "explicit", t, "explicit", ["--fusion", fusion, "--guide-source", source])
                evaluate(f"{variant}/{s}", t)
                if t in CLOTH and variant.startswith("positive-"):   # does this run read its G at all?
                    evaluate(f"{variant}/{s}", t, steer=True)
    return plan, models


# ----------------------------------------------------------------------------------------------------------
# Running stages: done-markers, logs, resume, clear failure

class StageFailed(RuntimeError):
    pass


def marker_path(out, stage):
    return os.path.join(out, "stages", stage.key + ".json")


def _load(path):
    with open(path, encoding="utf-8") as f:
        return json.load(f)


def _prepare_retry(stage):
    """argv for a stage whose previous attempt was interrupted (no done-marker, output present). A checkpoint save
    cut between its two renames is finished first, so the stage resumes instead of starting over."""
    if stage.kind in ("train", "distill"):
        from machinery.checkpoints import settle
        settle(stage.out)
    files = os.listdir(stage.out) if os.path.isdir(stage.out) else []
    if stage.kind in ("train", "distill") and (any(f.startswith("train_state") for f in files)
                                               or "model.safetensors" in files):
        return stage.cmd + stage.resume                        # exact resume (train.py / distill.py --resume)
    if stage.kind in ("eval", "check") and os.path.exists(stage.out):
        keep, i = stage.out + ".partial", 1                    # eval.py refuses to overwrite: keep the old lines
        while os.path.exists(keep):                            # ... and those of any earlier interruption
            keep, i = f"{stage.out}.partial{i}", i + 1
        os.replace(stage.out, keep)
    return stage.cmd          # nothing, or only logs: a fresh start; data.py generate completes a partial folder


def _reused(stage, out, log):
    """The done-marker of a stage if it was finished with the same command, else None."""
    mpath = marker_path(out, stage)
    if os.path.isfile(mpath):
        done = _load(mpath)
        if done.get("cmd") == stage.cmd:
            log(f"[done] {stage.name} ({done['seconds']:.0f} s earlier run)")
            return dict(done, reused=True)
        log(f"[redo] {stage.name}: its command changed since it was marked done")
    return None


# A stage script run as `python X.py ...` spends ~2 s of CPU importing torch before its first line of work (53
# stages: ~2 CPU-minutes of the main job). On Linux the runner imports torch and the stage scripts' modules once and
# forks each such stage from itself: the child sets the stage's environment, argv, cwd and log, and runs the script
# as __main__ exactly as `python X.py` would, with nothing done in the parent but imports (no torch op, so no
# OpenMP pool to inherit). Other commands, other systems (macOS frameworks are not fork-safe once loaded, Windows has
# no fork) and REPRODUCE_FORK=0 start a fresh interpreter.
FORKABLE = ("data.py", "train.py", "distill.py", "eval.py")


def _forkable(cmd):
    return (sys.platform.startswith("linux") and os.environ.get("REPRODUCE_FORK", "1") != "0" and len(cmd) >= 2
            and cmd[0] == sys.executable and cmd[1] in FORKABLE)


def _preload(env):
    """The parent's one-time imports, under the children's thread settings (OpenMP reads them when loaded)."""
    if "torch" not in sys.modules:
        os.environ.update({k: env[k] for k in ("OMP_NUM_THREADS", "MKL_NUM_THREADS") if k in env})
    import torch  # noqa: F401                   # what the stage scripts import (not the scripts: they are run)
    import torch.distributed, torch.utils.data  # noqa: F401,E401
    import torch._dynamo, torch.nn.parallel  # noqa: F401,E401  # AdamW's first construction imports these: ~1.6 s CPU
    import data, decoder, experts, fusion, model, policy, robot, sim  # noqa: F401,E401
    import machinery.checkpoints, machinery.figures, machinery.runs  # noqa: F401,E401


class _Forked:                          # what run_pipeline / _finish use of a Popen: the pid and the exit code
    def __init__(self, pid):
        self.pid, self.returncode = pid, None


def _fork_stage(cmd, lf, env):
    _preload(env)
    sys.stdout.flush()
    sys.stderr.flush()
    pid = os.fork()
    if pid:
        return _Forked(pid)
    code = 1
    try:                                                       # the child: become `python X.py args` in HERE
        import io
        import runpy
        import signal
        import torch
        signal.signal(signal.SIGINT, signal.default_int_handler)
        os.dup2(lf.fileno(), 1)
        os.dup2(lf.fileno(), 2)
        sys.stdout, sys.stderr = (io.TextIOWrapper(io.FileIO(fd, "w", closefd=False), line_buffering=True,
                                                   encoding="utf-8", errors="backslashreplace") for fd in (1, 2))
        os.chdir(HERE)
        os.environ.clear()
        os.environ.update(env)
        torch.set_num_threads(int(env.get("OMP_NUM_THREADS", torch.get_num_threads())))
        sys.argv = list(cmd[1:])
        sys.path[0] = HERE
        runpy.run_path(cmd[1], run_name="__main__")
        code = 0
    except SystemExit as e:                                    # sys.exit(n) / sys.exit("message"), as python does
        if isinstance(e.code, int) or e.code is None:
            code = e.code or 0
        else:
            print(e.code, file=sys.stderr)
    except BaseException:
        import traceback
        traceback.print_exc()
    finally:
        try:
            sys.stdout.flush()
            sys.stderr.flush()
        finally:
            os._exit(code)                                     # no parent atexit handlers, no parent buffers


def _start(stage, out, env, log):
    cmd = _prepare_retry(stage)
    os.makedirs(os.path.join(out, "logs"), exist_ok=True)
    lpath = os.path.join(out, "logs", stage.key + ".log")
    log(f"[run ] {stage.name}  (log {os.path.relpath(lpath, out)})")
    lf = open(lpath, "a")
    print(f"\n$ {shlex.join(cmd)}", file=lf, flush=True)
    if _forkable(cmd):
        p = _fork_stage(cmd, lf, dict(os.environ) if env is None else env)
    else:
        p = subprocess.Popen(cmd, stdout=lf, stderr=subprocess.STDOUT, cwd=HERE, env=env)
    return dict(stage=stage, proc=p, log=lf, lpath=lpath, t0=time.time())


def _finish(job, status, ru, out, log):
    """A child has exited (os.wait4 gave its status and OWN rusage): write the marker or raise StageFailed."""
    stage, lpath = job["stage"], job["lpath"]
    job["log"].close()
    code = os.waitstatus_to_exitcode(status)
    job["proc"].returncode = code                                   # reaped by os.wait4, tell Popen
    dt = time.time() - job["t0"]
    cpu = ru.ru_utime + ru.ru_stime     # the child's CPU seconds: what the stage costs on an idle machine (one
    #                                     thread per child), whatever else shares the cores
    if code != 0:
        try:
            with open(lpath) as f:
                tail = "".join(f.readlines()[-8:])
        except OSError:                                             # the log went missing: report without it
            tail = ""
        n_done = len([f for f in os.listdir(os.path.join(out, "stages")) if f.endswith(".json")])
        raise StageFailed(f"stage {stage.name} failed (exit code {code}) after {dt:.0f} s; its log is {lpath}; "
                          f"the {n_done} finished stage(s) are kept -- fix the cause and run the same command again "
                          f"to resume.\n--- last lines of the log ---\n{tail}")
    done = dict(name=stage.name, cmd=stage.cmd, seconds=dt, cpu_seconds=cpu,
                finished=time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime()))
    write_json_atomic(done, marker_path(out, stage))
    log(f"[ ok ] {stage.name}  {dt:.0f} s wall, {cpu:.0f} s CPU")
    return done


def dependencies(plan):
    """stage name -> names of the earlier stages whose output its command reads (--init, --data, --ckpt)."""
    by_out, deps = {}, {}
    for st in plan:
        deps[st.name] = [by_out[c] for c in st.cmd if c in by_out]
        by_out.setdefault(st.out, st.name)
    return deps


def run_pipeline(plan, out, env=None, log=print, only=None, jobs=1):
    """Run the plan: stages start in plan order as soon as the stages they read are done, at most `jobs` at a
    time. `only`: a predicate on stage names (the others are not run; stages that need them must find them done).
    A failure lets the running stages finish (their work is kept), then raises StageFailed."""
    for d in ("stages", "film", "eval"):
        os.makedirs(os.path.join(out, d), exist_ok=True)
    deps = dependencies(plan)
    timings, todo, running, failure = {}, [], {}, None
    for st in (st for st in plan if only is None or only(st.name)):
        done = _reused(st, out, log)
        if done is not None:
            timings[st.name] = done
        else:
            todo.append(st)
    by_name = {s.name: s for s in plan}
    finished = lambda n: n in timings or os.path.isfile(marker_path(out, by_name[n]))
    while todo or running:
        for st in list(todo):                                      # after a failure todo is empty: nothing new starts
            if len(running) >= jobs:
                break
            if all(finished(d) for d in deps[st.name]):
                todo.remove(st)
                job = _start(st, out, env, log)
                running[job["proc"].pid] = job
            elif jobs == 1:
                break                                              # strictly in order when sequential
        if not running:
            if todo:                                               # nothing can start: a needed stage is missing
                st = todo[0]
                miss = [d for d in deps[st.name] if not finished(d)]
                raise StageFailed(f"stage {st.name} needs {', '.join(miss)}, which is not done and not selected")
            break
        pid, status, ru = os.wait4(-1, 0)
        job = running.pop(pid, None)
        if job is None:
            continue                                               # not one of ours (e.g. a report subprocess)
        try:
            timings[job["stage"].name] = _finish(job, status, ru, out, log)
        except StageFailed as e:
            failure, todo = failure or e, []
    if failure is not None:
        raise failure
    return timings


# ----------------------------------------------------------------------------------------------------------
# The report: results.md + results.json

def learning_check(records, colour_records=()):
    """Approach / grasp of the multicolour baseline. The target (issue: "with known colours ... over >= 100 trials")
    is read on `colour_records` (eval.py --layouts train-colours); `records` (thesis layouts) add the familiarity
    view, where a known commanded colour also meets the unseen red (a generalisation test, not the trained task)."""
    out = {}
    groups = {"training colours, every pair and side": list(colour_records),
              "thesis layouts, known commanded colour": [r for r in records if r.get("commanded") in KNOWN_COLOURS],
              "thesis layouts, known/known pair": [r for r in records if r.get("commanded") in KNOWN_COLOURS
                                                   and r.get("distractor") in KNOWN_COLOURS],
              "thesis layouts, all": list(records)}
    for g, rs in groups.items():
        out[g] = dict(n=len(rs))
        for s in ("approach", "grasp", "wrong_cube"):
            k = sum(float(r.get(s, 0)) for r in rs)
            out[g].update({s: k / len(rs) if rs else None, s + "_ci95": wilson(k, len(rs))})
    main = out["training colours, every pair and side"]
    out["target"] = dict(approach=0.9, grasp=0.7, min_trials=100)
    out["met"] = bool(main["n"] >= 100 and (main["approach"] or 0) >= 0.9 and (main["grasp"] or 0) >= 0.7)
    return out


def write_report(plan, models, out, timings, cfg, argv, env=None):
    """OUT/results.md and OUT/results.json from what the stages left behind (works on a partial run too)."""
    import bench                                                # the machine line of every measurement here
    from machinery.files import write_atomic
    res = dict(command="python reproduce.py " + " ".join(argv), date_utc=time.strftime("%Y-%m-%d %H:%M UTC",
               time.gmtime()), machine=dict(bench.machine_info(), torch_threads=cfg.threads),  # as each child runs
               config=asdict(cfg), stages={}, eval={}, val={}, check=None, distill={})
    md = ["# Toy-world reproduction results", "", f"Command: `{res['command']}`  ", f"Date: {res['date_utc']}  ",
          "M" + bench.machine_line(res["machine"])[1:], ""]
    # stage timings: where the time goes
    marks = {st.name: _load(marker_path(out, st)) for st in plan if os.path.isfile(marker_path(out, st))}
    by_kind, rows = {}, []
    for st in plan:
        m = marks.get(st.name)
        if m is None:
            res["stages"][st.name] = dict(status="not done")
            rows.append(f"| {st.name} | {st.kind} | not done |  |")
            continue
        cpu = m.get("cpu_seconds")
        res["stages"][st.name] = dict(seconds=m["seconds"], cpu_seconds=cpu, finished=m["finished"], status="done")
        w, c = by_kind.get(st.kind, (0.0, 0.0))
        by_kind[st.kind] = (w + m["seconds"], c + (cpu or 0.0))
        rows.append(f"| {st.name} | {st.kind} | {m['seconds']:.0f} | {'' if cpu is None else f'{cpu:.0f}'} |")
    res["seconds_total"] = total = sum(w for w, _ in by_kind.values())
    res["cpu_seconds_total"] = cpu_total = sum(c for _, c in by_kind.values())
    res["seconds_by_kind"] = {k: dict(wall=w, cpu=c) for k, (w, c) in by_kind.items()}
    order = sorted(by_kind.items(), key=lambda kv: -kv[1][1])                  # most CPU first
    kinds = ", ".join(f"{k} {w / 60:.1f} / {c / 60:.1f}" for k, (w, c) in order)
    md += ["## Stages", "", f"{len(marks)} of {len(plan)} stages done: {total / 60:.1f} min wall, {cpu_total / 60:.1f} "
           f"min CPU (each child runs one thread, so CPU time is what the stages cost on an idle machine; wall time "
           f"also counts whatever else shared the cores). By kind (wall / CPU min): {kinds}.", "",
           "| stage | kind | wall s | CPU s |", "|---|---|---:|---:|"] + rows + [""]

    # learning check
    done = lambda st: os.path.isfile(st.out) and st.name in marks
    chk = {st.meta.get("layouts", "thesis"): read_trials([st.out])[0] for st in plan if st.kind == "check" and done(st)}
    if chk:
        c = res["check"] = learning_check(chk.get("thesis", []), chk.get("train-colours", []))
        md += ["## Learning check: multicolour baseline", "",
               "Target (issue): approach >= 90% and grasp >= 70% over >= 100 trials with known colours, read on "
               "every pair of the training colours (orange, blue, black) on both sides. "
               f"**{'MET' if c['met'] else 'NOT MET'}.** The thesis layouts follow (familiarity of the commanded "
               "colour; orange/red pits a known colour against an unseen one).", "",
               "| trials | n | approach [95% CI] | grasp [95% CI] | wrong cube |", "|---|---:|---|---|---|"]
        for g, r in ((k, v) for k, v in c.items() if isinstance(v, dict) and "n" in v):
            ci = lambda s: "–" if r[s] is None else \
                f"{100 * r[s]:.1f}% [{100 * r[s + '_ci95'][0]:.0f}, {100 * r[s + '_ci95'][1]:.0f}]"
            md.append(f"| {g} | {r['n']} | {ci('approach')} | {ci('grasp')} | {ci('wrong_cube')} |")
        md.append("")

    # thesis tables per task: eval.py report over every model's JSONL for that task
    md += ["## Closed-loop evaluation (eval.py sim; thesis Tables 3-8, 13-20 layout)", ""]
    for t in TASKS:
        evals = [st for st in plan if st.kind == "eval" and st.meta["task"] == t]
        files = [st.out for st in evals if done(st)]
        if not files:
            continue
        jpath = os.path.join(out, "eval", f"summary__{SHORT[t]}.json")
        p = subprocess.run(_py("eval.py") + ["report"] + files + ["--json", jpath], capture_output=True, text=True,
                           cwd=HERE, env=env)
        if p.returncode == 0:                                  # eval.py's Markdown opens with "## <task>"
            md += [p.stdout.strip(), ""]
            res["eval"][t] = _load(jpath)
        else:
            why = (p.stderr.strip().splitlines() or [p.returncode])[-1]
            md += [f"## {t}", "", f"(eval.py report failed: {why})", ""]
        for st in evals:
            fp = os.path.join(out, "film", os.path.basename(st.out).replace(".jsonl", ".png"))
            if os.path.isfile(fp):
                md.append(f"![{st.meta['model']} {t}]({os.path.relpath(fp, out)})")
        md.append("")

    # validation losses (Tables 2, 11, 12)
    md += ["## Validation losses (last validation of each run; Tables 2, 11, 12)", ""]
    keys, vrows = [], []
    for name, ckpt, t, kind in models:
        vpath = os.path.join(ckpt, "val.json")
        v = (_load(vpath) or [None])[-1] if os.path.isfile(vpath) else None         # the run's last validation
        if v is not None:
            res["val"][name] = v
            keys += [k for k in v if k not in keys and isinstance(v[k], (int, float)) and k != "samples"]
            vrows.append((name, t, v))
    if vrows:
        md += ["| run | task | " + " | ".join(keys) + " |", "|---|---|" + "---:|" * len(keys)]
        fmt = lambda x: "–" if x is None else (f"{x:.4g}" if isinstance(x, float) else str(x))
        md += [f"| {n} | {t} | " + " | ".join(fmt(v.get(k)) for k in keys) + " |" for n, t, v in vrows]
    md.append("")

    # decoder distillation (Tables 9-10, Figs. 8-9): distill.py's own results.md and PNGs
    md += ["## Decoder distillation (distill.py; Tables 9-10, Figs. 8-9)", ""]
    for st in (st for st in plan if st.kind == "distill" and st.name in marks):
        md += [f"### {st.name} ({st.meta['teacher']})", ""]
        rp, jp = os.path.join(st.out, "results.md"), os.path.join(st.out, "results.json")
        if os.path.isfile(rp):
            with open(rp, encoding="utf-8") as f:
                md += [f.read().strip(), ""]
        if os.path.isfile(jp):
            res["distill"][st.name] = _load(jp)
        md += [f"![{st.name} {fig}]({os.path.relpath(os.path.join(st.out, fig), out)})"
               for fig in ("fig8_dino.png", "fig9_cedirnet.png") if os.path.isfile(os.path.join(st.out, fig))] + [""]
    write_json_atomic(res, os.path.join(out, "results.json"))
    write_atomic(os.path.join(out, "results.md"), "\n".join(md) + "\n")
    return res


# ----------------------------------------------------------------------------------------------------------
# The seed-and-trial study: the cloth-corner-box lineage re-run per training seed, every variant
# evaluated on the same trial plan; study.json holds every trial, eval.py turns it into study.md / study.png

STUDY_SEEDS, STUDY_TRIALS = tuple(recipe.STUDY["seeds"]), recipe.STUDY["trials"]
# The controls (machinery/study_controls.py): privileged guidance toward the demonstrated corner / commanded cube
# (positive), and a field toward a random visible corner (negative: same statistics, no information), each through
# the fusions' parameters on the explicit stage's budget. Never an honest variant.
CONTROL_VARIANTS = {"positive-concat": ("concat", "oracle-target"),
                    "positive-selected": ("selected", "oracle-target"),
                    "negative-concat": ("concat", "oracle-random-corner"),
                    "negative-selected": ("selected", "oracle-random-corner"),
                    "negative-point-selected": ("selected", "oracle-random-point")}    # (fusion, guide source)
CONTROL_TASKS = ("cloth-corner-box", "pickplace-multicolor")
STUDY_CHOICES = ("baseline", "control", "implicit") + \
    tuple(f"implicit-l{lam:g}" for lam in recipe.STUDY["lambdas"]) + tuple(f"explicit-{f}" for f in FUSIONS) + \
    ("explicit-hidden", "explicit-hidden-vlm", "control4k") + tuple(CONTROL_VARIANTS) + \
    tuple(v + STEERED for v in CONTROL_VARIANTS if v.startswith("positive-"))        # the steering checks
# On request only (--study-variants): explicit-hidden (VLM frozen: the +4K run trial for trial, README "Seed-and-
# trial study"), the gated fusions and the concat negative control (each an explicit-stage run per seed, no claim rests
# on them alone: the gate row reads "cannot test")
ON_REQUEST = ("explicit-hidden", "explicit-concat-gated", "explicit-selected-gated", "negative-concat")
STUDY_VARIANTS = tuple(v for v in STUDY_CHOICES if v not in ON_REQUEST)


def build_study_plan(cfg, out, seeds=STUDY_SEEDS, multicolour=False, eval_seed=0, xvla_base=None, tokenizer=None,
                     variants=STUDY_VARIANTS):
    """One sub-run OUT/seed-S per training seed S (build_plan, stages "seed-S/..."), every evaluation with eval.py
    --seed `eval_seed`; without the adaptation evaluation, the learning checks and every stage that the evaluations
    of `variants` do not need (a cut study: e.g. without explicit-hidden)."""
    mc_steps = recipe.STUDY["multicolour_continuation_steps"]               # a thesis-like share of the baseline
    cfg = replace(cfg, check_trials=0, colour_check_trials=0, steps=dict(
        cfg.steps, **{f"{k}/pickplace-multicolor": mc_steps for k in ("control", "implicit")}))
    subs, models = [], []
    for s in seeds:
        first = seeds[:recipe.STUDY["multicolour_seeds"]]                   # the multicolour lineage on these
        tasks = ("cloth-corner-box",) + (("pickplace-multicolor",) if multicolour and s in first else ())
        sub, m = build_plan(cfg, os.path.join(out, f"seed-{s}"), tasks, xvla_base, tokenizer, seed=s,
                            eval_seed=eval_seed, study=True)
        subs.append([replace(st, name=f"seed-{s}/{st.name}", meta=dict(st.meta, train_seed=s)) for st in sub
                     if not (st.kind == "eval" and st.meta["task"] == "pickplace-orange")])
        models += [(f"seed-{s}/{name}", *rest) for name, *rest in m]
    # the seeds interleaved, stage by stage (each seed's own order kept): run_pipeline starts ready stages in plan
    # order, so every seed's lineage advances together and the run ends on short evaluations, not on the last seed's
    # whole lineage with one core idle
    plan = [sub[i] for i in range(max(map(len, subs))) for sub in subs if i < len(sub)]
    deps, need = dependencies(plan), set()
    for st in reversed(plan):                                 # keep the chosen evaluations and what they read
        if st.name in need or st.kind == "eval" and variant_of(st) in variants:
            need.update([st.name] + deps[st.name])
    plan = [st for st in plan if st.name in need]
    return plan, [m for m in models if m[0] in need]


def variant_of(stage):
    """eval/control-ccb/ccb -> 'control' (the stage's model label without its task suffix)."""
    return stage.meta["model"][:-len(SHORT[stage.meta["task"]]) - 1]


def git_commit():
    p = subprocess.run(["git", "rev-parse", "HEAD"], cwd=HERE, capture_output=True, text=True)
    return p.stdout.strip() if p.returncode == 0 else None


def collect_study(plan, out, cfg, argv, seeds, eval_seed):
    """OUT/study.json (every trial of every finished evaluation, machine, commit, stage times) and, through
    machinery/study_stats.py's write_study, OUT/study.md and OUT/study.png; works on a partial study too."""
    import bench
    marks = {st.name: _load(marker_path(out, st)) for st in plan if os.path.isfile(marker_path(out, st))}
    trials, plans = [], {}
    for st in (st for st in plan if st.kind == "eval" and st.name in marks and os.path.isfile(st.out)):
        task, v, s = st.meta["task"], variant_of(st), st.meta["train_seed"]
        ident, _, final = study_columns(task, SPEC)
        for r in read_trials([st.out])[0]:
            e = dict(variant=v, task=task, train_seed=s, eval_config=r["config"], trial=r["trial"],
                     trial_seed=r.get("seed"))
            e.update({k: r[k] for k in STAGES[task] + ("commanded", "distractor", "side", "layout", "target_corner",
                                                    "nearest_corner", "attempt_to_target_cm") if k in r})
            trials.append(dict(e, target_id=r[ident], final=r[final], final_stage=final))   # grasp: a stage field
            plans.setdefault((task, v, s), []).append((str(r["config"]), r["trial"], r.get("seed")))
    val = []                     # each evaluated checkpoint's last validation L_act (train.py's val.json)
    for st in (st for st in plan if st.kind == "eval" and st.name in marks):
        path = os.path.join(st.cmd[st.cmd.index("--ckpt") + 1], "val.json")
        last = (_load(path) or [None])[-1] if os.path.isfile(path) else None
        if last and "act" in last:                # and the guide term's share of the loss it trained on
            share = (last["total"] - last["act"]) / last["total"] if last.get("total") else None
            val.append(dict(variant=variant_of(st), task=st.meta["task"], train_seed=st.meta["train_seed"],
                            step=last.get("step"), val_act=last["act"], val_guide_share=share))
    variants = [dict(task=st.meta["task"], variant=variant_of(st), compared_with=study_refs(variant_of(st)))
                for st in plan if st.kind == "eval" and st.meta["train_seed"] == seeds[0]]
    machine = dict(bench.machine_info(), torch_threads=cfg.threads)        # what each child runs with
    study = dict(command="python reproduce.py " + shlex.join(argv), commit=git_commit(),
                 date=time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), machine=machine,
                 machine_line=bench.machine_line(machine)[len("machine: "):],
                 config=dict(seeds=list(seeds), trials=cfg.trials, eval_seed=eval_seed, repro=asdict(cfg)),
                 variants=variants, same_trial_plan={t: len({tuple(p) for (t2, _, _), p in plans.items() if t2 == t})
                                                     == 1 for t in {k[0] for k in plans}},
                 stages={n: dict(seconds=m["seconds"], cpu_seconds=m.get("cpu_seconds")) for n, m in marks.items()},
                 plot="study.png", trials=trials, val=val)
    study["table"] = json.loads(json.dumps(write_study(study, out, SPEC)))         # exactly what study.json will hold
    write_json_atomic(study, os.path.join(out, "study.json"))
    return study


# ----------------------------------------------------------------------------------------------------------
# CLI

def parse_args(argv=None):
    ap = OneLineParser(prog="reproduce.py", description="Run the thesis pipeline on the toy world (see the docstring).")
    ap.add_argument("--preset", default="tiny", choices=["tiny", "full"],
                    help="tiny: CPU minutes on the toy world; full: X-VLA-0.9B, Table 1 dataset sizes, §7.2 steps")
    ap.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS,
                    help="thesis tasks to run (adaptation always runs)")
    ap.add_argument("--trials", type=int, help="trials per evaluation (default: 4 per thesis layout)")
    ap.add_argument("--check-trials", type=int, help="multicolour baseline trials on the thesis layouts (0 = skip; "
                    "200 gives 102 with a known commanded colour)")
    ap.add_argument("--colour-check-trials", type=int,
                    help="learning-check trials over every training-colour pair (0 = skip; >= 100 for the target)")
    ap.add_argument("--out", default="runs/repro", help="output folder; the same folder resumes a run")
    ap.add_argument("--force", action="store_true", help="use an --out that is neither empty nor an earlier run")
    ap.add_argument("--xvla-base", help="lerobot/xvla-base folder to adapt from (full preset)")
    ap.add_argument("--tokenizer", help="BART tokenizer folder (full preset)")
    ap.add_argument("--seed", type=int, default=recipe.SEED,
                    help="seed of data generation, training and evaluation (--study: of every evaluation)")
    ap.add_argument("--threads", type=int, help="OMP threads per child (default 1, see docstring)")
    ap.add_argument("--jobs", type=int, default=1,
                    help="stages run at once when independent (2 on a 2-core box: each child uses one thread)")
    ap.add_argument("--until", help="stop after the stage of this name (e.g. check/baseline-ppm/ppm)")
    ap.add_argument("--dry-run", action="store_true", help="print the stages and their commands, run nothing")
    ap.add_argument("--report-only", action="store_true", help="rewrite results.md/json from finished stages")
    ap.add_argument("--study", action="store_true", help="the seed-and-trial study on cloth-corner-box: "
                    "OUT/seed-S per training seed, then OUT/study.json, study.md, study.png")
    ap.add_argument("--study-seeds", type=int, nargs="+",
                    help=f"training seeds (default {' '.join(map(str, STUDY_SEEDS))})")
    ap.add_argument("--study-trials", type=int, help=f"trials per variant and seed (default {STUDY_TRIALS})")
    ap.add_argument("--study-variants", nargs="+", choices=STUDY_CHOICES,
                    help="evaluate only these (default all; control is every comparison's reference)")
    ap.add_argument("--study-multicolour", action="store_true",
                    help="add the multicolour lineage on the first 3 seeds (baseline, control, implicit, control4k, "
                    "positive controls; its 2,500-step baseline is ~5 min per seed)")
    return ap.parse_args(argv)


def check_args(a):
    """Every flag before any work: a bad one is refused in one line with exit code 2."""
    for flag, v, lo in (("--trials", a.trials, 1), ("--check-trials", a.check_trials, 0), ("--seed", a.seed, 0),
                        ("--colour-check-trials", a.colour_check_trials, 0), ("--threads", a.threads, 1),
                        ("--jobs", a.jobs, 1)):
        if v is not None and v < lo:
            refuse(f"reproduce.py: {flag} {v} must be at least {lo}" + (" (0 skips it)" if "check" in flag else ""))
    if a.study_variants is not None and "control" not in a.study_variants:
        refuse("reproduce.py: --study-variants must include control (every comparison's reference)")
    for flag, v in (("--study-seeds", a.study_seeds), ("--study-trials", a.study_trials),
                    ("--study-variants", a.study_variants), ("--study-multicolour", a.study_multicolour or None)):
        if v is not None and not a.study:
            refuse(f"reproduce.py: {flag} is a --study flag; add --study")
    if a.study and (a.trials is not None or a.tasks != list(TASKS)):
        refuse("reproduce.py: --study fixes its tasks and trials; use --study-trials N (and --study-multicolour)")
    if a.study_trials is not None and a.study_trials < 1:
        refuse(f"reproduce.py: --study-trials {a.study_trials} must be at least 1")
    if a.study_seeds is not None and (min(a.study_seeds) < 0 or len(set(a.study_seeds)) < len(a.study_seeds)):
        refuse(f"reproduce.py: --study-seeds {' '.join(map(str, a.study_seeds))} must be distinct and at least 0")
    if len(set(a.tasks)) < len(a.tasks):
        refuse(f"reproduce.py: --tasks {' '.join(a.tasks)} names a task twice")
    for flag, path in (("--xvla-base", a.xvla_base), ("--tokenizer", a.tokenizer)):
        if path is not None and not os.path.isdir(path):
            refuse(f"reproduce.py: {flag} {path} is not a folder")
    if a.preset == "full" and not a.xvla_base:
        refuse("reproduce.py: --preset full adapts lerobot/xvla-base: pass --xvla-base DIR (and --tokenizer DIR)")
    check_output("reproduce.py", "--out", a.out, "an earlier reproduce.py run (OUT/stages/)",
                 lambda p: not os.listdir(p) or os.path.isdir(os.path.join(p, "stages")), a.force,
                 [a.xvla_base, a.tokenizer], folder=True, protected=[HERE])


def main(argv=None):
    argv = sys.argv[1:] if argv is None else argv
    a = parse_args(argv)
    check_args(a)
    given = {k: getattr(a, k) for k in ("trials", "check_trials", "colour_check_trials", "threads")}
    cfg = replace(ReproConfig.preset(a.preset), **{k: v for k, v in given.items() if v is not None})
    out = os.path.abspath(a.out)
    seeds = tuple(a.study_seeds or STUDY_SEEDS)
    if a.study:
        cfg = replace(cfg, trials=a.study_trials or STUDY_TRIALS)
        plan, models = build_study_plan(cfg, out, seeds, a.study_multicolour, a.seed, a.xvla_base, a.tokenizer,
                                        a.study_variants or STUDY_VARIANTS)
    else:
        plan, models = build_plan(cfg, out, tuple(a.tasks), a.xvla_base, a.tokenizer, a.seed)
    names = [s.name for s in plan]
    if a.until is not None and a.until not in names:
        refuse(f"reproduce.py: --until {a.until!r} is not a stage; --dry-run lists them")
    if a.dry_run:
        for st in plan:
            mark = "done" if os.path.isfile(marker_path(out, st)) else "todo"
            print(f"[{mark}] {st.name:32s} {shlex.join(st.cmd)}")
        kinds = ", ".join(f"{n} {k}" for k, n in Counter(st.kind for st in plan).items())
        print(f"{len(plan)} stages ({kinds})" + (f": {len(plan) // len(seeds)} per training seed x {len(seeds)} "
                                                   f"seeds" if a.study else ""))
        return plan
    env = dict(os.environ, OMP_NUM_THREADS=str(cfg.threads), MKL_NUM_THREADS=str(cfg.threads), PYTHONUNBUFFERED="1")
    os.makedirs(out, exist_ok=True)
    t0 = time.time()
    timings, err = {}, None
    if not a.report_only:
        keep = set(names[:names.index(a.until) + 1 if a.until else len(names)])
        try:
            timings = run_pipeline(plan, out, env=env, only=lambda n: n in keep, jobs=a.jobs)
        except StageFailed as e:
            err = e
        except KeyboardInterrupt:
            err = StageFailed("interrupted; run the same command again to resume")
    if a.study:
        res = collect_study(plan, out, cfg, argv, seeds, a.seed)
        print(f"reproduce.py: {os.path.join(out, 'study.md')} written ({time.time() - t0:.0f} s this call; "
              f"{len(res['trials'])} trials of {len(res['variants'])} variants, {len(res['stages'])} of {len(plan)} "
              "stages done)")
    else:
        res = write_report(plan, models, out, timings, cfg, argv, env=env)
        print(f"reproduce.py: {os.path.join(out, 'results.md')} written ({time.time() - t0:.0f} s this call, "
              f"{res['seconds_total'] / 60:.1f} min wall / {res['cpu_seconds_total'] / 60:.1f} min CPU of stage "
              "time in all)")
    if err is not None:
        print(f"reproduce.py: {err}", file=sys.stderr)
        sys.exit(1)
    return res


if __name__ == "__main__":
    from machinery.cli_guard import cli
    sys.exit(cli(main, "reproduce.py"))
