"""eval.py — the thesis's staged evaluation as a program (§7.1, §8.1.2, §8.4, §9; Tables 3–8, 13–20).

Commands (tiny CPU runs; at full scale the same with a full-preset checkpoint and --device cuda --threads 8)
    python eval.py report runs/baseline.jsonl runs/implicit.jsonl --json out/summary.json > out/tables.md
    python eval.py report --study runs/study/study.json      # reproduce.py --study's table and PNG, from it alone
    python eval.py sim --policy expert --task pickplace-multicolor               # 48 trials, the Table 4 layout
    python eval.py sim --ckpt runs/base --task cloth-corner-fold --trials 100 --filmstrip runs/base_film.png
    python eval.py sim --ckpt runs/base --task cloth-corner-box --light 0.6 1.0 1.4 --cam-jitter 0 0.01  # sweeps
    python eval.py sim --ckpt runs/base-ppm --task pickplace-multicolor --layouts train-colours --trials 120
    python eval.py sim --ckpt runs/positive --task cloth-corner-box --layouts sampled --steer  # reads its G?
    python eval.py robot --ckpt runs/base --task pickplace-orange --port /dev/ttyACM0 --calibration cal.json \
        --cameras primary=/dev/video0 wrist=/dev/video2         # real SO-101; the operator scores each stage
    python eval.py robot --ckpt runs/base --task pickplace-orange --port emulated --dry-run   # no hardware at all
    python eval.py offline --ckpt runs/base --data data_cache/ccf     # held-out validation losses (Tables 2, 11, 12)

The file follows a trial: its stages and metrics (`report`), the policies, the rollouts (`sim`), `robot`, `offline`.
Legend: B worlds stepped together (one batched policy call), C chunk (30 actions = 4 s at 7.5 Hz), 20 ee6d (xyz,
rot6d, gripper 1 = closed, second arm zeros), S model image size, k = --replan actions executed per policy call.

Each trial is scored stage by stage, as the thesis does: one success rate hides where a policy fails (§9
"Identification and manipulation are dissociable"). Derived metrics are ratios of totals over a group of trials:
    pickplace-orange      acquisition, drop                    P(drop | acq.) = Σdrop / Σacq.  Table 3: 10/12 = 83.3%
    pickplace-multicolor  approach, grasp, wrong_cube          by familiarity, by position     Tables 4-6, 13-16
    cloth-corner-box      target_id, grasp (0/.5/1), placement Grasp | ID = Σgrasp / Σtarget_id  Table 18: 5.5/14;
                          uncredited placement = Σplacement − Σgrasp (a count, not clipped)   Table 18: 11 − 5.5
    cloth-corner-fold     target_id, grasp (0/.5/1), fold (0/.5/1)    Grasp | ID             Tables 8, 19, 20
A ratio over 0 is null / "–"; known colours, positions and config keys: docs/conventions.md "Trial logs".
95% intervals (departure: the thesis gives none): Wilson, z = 1.959964; for partial-credit stages with the
fractional count k = Σscore, conservative since a score in [0, 1] with mean p has variance <= p(1-p); conditional
ratios take the conditioning count as n. Over training seeds: machinery/study_stats.py (seeds, then trials).

Rollouts (choices where the thesis is silent, flagged): trials cycle over sim.eval_layouts (default 4 per layout:
the thesis's 16 / 48 / 16 / 16), each with its own world seed; the whole 30-action chunk runs before re-planning
(LeRobot's X-VLA n_action_steps = 30; --replan k otherwise); episodes last sim.EPISODE_SECONDS (Table 1 average
durations), scored by sim.World.score(). On the real arm the 7.5 Hz actions are interpolated to 30 Hz; the operator
scores each stage while the arm holds the scene, then it drives home.

Machinery, not the thesis, is in machinery/: trial_log.py (the trial format), tables.py (markdown), study_stats.py
(the seed study), rollout_io.py (worker processes, filmstrip), real_arm.py (cameras, the arm loop), eval_flags.py
(a bad flag or output path is refused before any work: one line, exit code 2), cli.py (the output writers).
"""
import functools
import math
import os
import re
import sys
from dataclasses import dataclass, replace

import numpy as np

from machinery import real_arm
from machinery import rollout_io
from machinery import trial_log
from machinery.cli import OneLineParser, read_json, refuse, refusing, write_json_atomic
from machinery.eval_flags import check_args, resume, sweep_points
from machinery.study_stats import rebuild_study
from machinery.tables import ci_text, markdown_table, render_markdown   # ci_text: README exercise 7 imports it
from machinery.trial_log import TaskSpec, config_id

# ----------------------------------------------------------------------------------------------------------
# The tasks and their stages (§7.1; trial records: docs/conventions.md "Trial logs")

TASKS = ("pickplace-orange", "pickplace-multicolor", "cloth-corner-box", "cloth-corner-fold")
STAGES = {  # task -> stage fields, in the thesis's column order
    "pickplace-orange": ("acquisition", "drop"),                   # Table 3
    "pickplace-multicolor": ("approach", "grasp", "wrong_cube"),   # Tables 4-6
    "cloth-corner-box": ("target_id", "grasp", "placement"),       # Table 7
    "cloth-corner-fold": ("target_id", "grasp", "fold")}           # Table 8
PARTIAL = {("cloth-corner-box", "grasp"), ("cloth-corner-fold", "grasp"), ("cloth-corner-fold", "fold")}
GIVEN = {"drop_given_acquisition": ("drop", "acquisition"),    # conditional ratio -> (numerator, condition)
         "grasp_given_id": ("grasp", "target_id")}            # Table 3; Tables 18, 20
KNOWN_COLOURS = ("orange", "blue", "black")  # multicolour training colours (Table 1, §7.1.2)
Z95 = 1.959963984540054  # Phi^-1(0.975)


# ----------------------------------------------------------------------------------------------------------
# Staged metrics

def wilson(k, n, z=Z95):
    """Wilson score interval for k successes in n trials (k may be fractional, see docstring). [low, high]."""
    if n <= 0:
        return None
    p, denom = k / n, 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(max(p * (1 - p), 0.0) / n + z * z / (4 * n * n)) / denom
    return [max(0.0, centre - half), min(1.0, centre + half)]


def ratio(a, b):
    return a / b if b else None


SPEC = TaskSpec(stages=STAGES, partial=PARTIAL, given=GIVEN, wilson=wilson)   # what the machinery needs


def validate_trial(rec):
    """One decoded JSON line checked against the trial format: the cleaned record, or ValueError."""
    return trial_log.validate_trial(rec, SPEC)


def read_trials(paths):
    """(trials in file order, problems) of JSONL trial files; a bad line is skipped with 'FILE:LINE: reason'."""
    return trial_log.read_trials(paths, SPEC)


def _totals(trials, stages):
    return {s: sum(t[s] for t in trials) for s in stages}


def _groups(trials, stages, key, order=None):
    """{group: {n, totals}} for key(trial), in `order` (only groups present) or in order of first appearance."""
    by = {}
    for t in trials:
        by.setdefault(key(t), []).append(t)
    return {g: {"n": len(by[g]), "totals": _totals(by[g], stages)} for g in (order or by) if g in by}


def familiarity(colour):
    return "known" if colour in KNOWN_COLOURS else "unknown"


def summarise_task(task, trials):
    """The {task: summary} entry of the report JSON (docs/conventions.md "Trial logs") of one model on one task."""
    stages, n = STAGES[task], len(trials)
    tot = _totals(trials, stages)
    configs = sorted({config_id(t) for t in trials},
                     key=lambda c: (0, int(c), "") if re.fullmatch(r"-?\d+", c) else (1, 0, c))
    s = {"n": n, "totals": tot, "rates": {k: tot[k] / n for k in stages},
         "ci95": {k: wilson(tot[k], n) for k in stages}, "per_config": _groups(trials, stages, config_id, configs)}
    s.update({g: ratio(tot[a], tot[b]) for g, (a, b) in GIVEN.items() if b in stages})
    if task == "cloth-corner-box":
        s["uncredited_placement"] = tot["placement"] - tot["grasp"]                        # Table 18
    if task == "pickplace-multicolor":
        pair = lambda t: f"{t['commanded']}/{t['distractor']}"
        s["by_familiarity"] = _groups(trials, stages, lambda t: familiarity(t["commanded"]), ("known", "unknown"))  # T5
        s["by_position"] = _groups(trials, stages, lambda t: t["side"], ("L", "R"))                                 # T6
        s["by_pair"] = _groups(trials, stages, pair)       # extra (not in docs/conventions.md): Table 4's rows
        for p, e in s["by_pair"].items():
            e["familiarity"] = "/".join(familiarity(c)[0].upper() for c in p.split("/"))
            sides = _groups([t for t in trials if pair(t) == p], stages, lambda t: t["side"])
            e.update({g: sides.get(g, {"n": 0, "totals": _totals([], stages)}) for g in ("L", "R")})
    return s


def summarise(trials):
    """{model: {task: summary}} with models in order of first appearance (docs/conventions.md "Trial logs")."""
    out = {}
    for t in trials:
        out.setdefault(t["model"], {}).setdefault(t["task"], []).append(t)
    return {m: {task: summarise_task(task, ts) for task, ts in tasks.items()} for m, tasks in out.items()}


# ----------------------------------------------------------------------------------------------------------
# Policies for closed-loop rollouts: act(worlds, observations) -> (B, C, 20) absolute ee6d chunks

class ExpertPolicy:
    """sim.py's scripted expert as a stand-in policy (privileged: reads the true object state, no images)."""
    name, needs_obs = "expert", False

    def __init__(self, chunk=30):
        import sim
        self.sim, self.chunk, self.experts = sim, chunk, {}

    def start(self, worlds):                   # a new group of episodes: one expert per world (old ones released)
        self.experts = {id(w): self.sim.Expert(w) for w in worlds}

    def act(self, worlds, observations):
        return np.stack([self.experts[id(w)].chunk(self.chunk) for w in worlds])   # (B, C, 20)

    def finished(self, world):                 # the plan has ended back at rest: nothing more can change
        e = self.experts.get(id(world))
        return e is not None and e.done


class RestPolicy:
    """Holds the start/rest pose with the jaws open: the 'does nothing' floor every stage must beat."""
    name, needs_obs = "rest", False

    def __init__(self, chunk=30):
        import robot
        import sim
        a = np.zeros(20)
        a[:10] = robot.pose_to_ee6d(robot.fk(sim.SIM_REST_Q), 0.0)              # gripper 0 = open
        self.chunk_ = np.repeat(a[None], chunk, 0)                             # (C, 20)

    def act(self, worlds, observations):
        return np.stack([self.chunk_] * len(worlds))


class CheckpointPolicy:
    """A train.py checkpoint folder. Inputs are built as data.TrainView builds training samples (primary in slot 0,
    wrist in slot 1, slot 2 empty; proprio normalised with the checkpoint's statistics; its domain id, tokenizer),
    actions by policy.Policy.generate_actions (X-VLA's 10 steps, guided if the checkpoint has a fusion module)."""
    needs_obs = True

    def __init__(self, ckpt, device="cpu", seed=0, steer=False):
        import torch
        from policy import load_policy, make_tokenizer
        self.torch, self.device = torch, torch.device(device)
        self.policy, self.config = load_policy(ckpt, device)
        self.cfg = self.policy.xvla.cfg
        data = self.config.get("data") or {}
        self.stats = self.config.get("norm_stats") or {k: data[k] for k in ("proprio_mean", "proprio_std") if k in data}
        if set(self.stats) != {"proprio_mean", "proprio_std"}:
            raise ValueError(f"{ckpt}/config.json has no proprio statistics (norm_stats); it was not written by "
                             f"train.py, so the policy's inputs cannot be normalised as in training")
        self.domain_id = int(self.config.get("domain_id", data.get("domain_id", self.cfg.num_domains - 1)))
        self.max_len = int(data.get("max_len", 50))
        self.use_wrist = data.get("wrist_camera", "wrist") is not None
        self.tokenizer = make_tokenizer(self.cfg, ckpt)
        from machinery.study_controls import CONTROLS, control_inputs
        self.control_inputs = control_inputs if self.policy.guide_source in CONTROLS else None
        if steer:                                          # the manipulation check: G toward another corner
            if self.policy.guide_source != "oracle-target":
                has = repr(self.policy.guide_source) if self.policy.fusion is not None else "no guidance"
                raise ValueError(f"--steer needs a positive-control checkpoint (guide source oracle-target); "
                                 f"{ckpt} injects {has}")
            self.policy.guide_source = "oracle-other-corner"
        self.steer = self.policy.guide_source if steer else None             # what G pointed at, in the records
        self.name = os.path.basename(os.path.normpath(ckpt))
        self.gen = torch.Generator().manual_seed(seed)                        # flow-matching noise, reproducible
        # render the toy world at the training data's size (then resized to S exactly as in training)
        self.render_size, index = self.cfg.image_size, os.path.join(str(data.get("data", "")), "index.json")
        if data.get("source_format") == "toy" and os.path.isfile(index):
            self.render_size = int(read_json(index)["image_size"][0])

    def reseed(self, seed):
        self.gen.manual_seed(int(seed))

    def batch(self, observations):
        from machinery.images import preprocess_images
        from data import prepare_proprio
        torch, S, B = self.torch, self.cfg.image_size, len(observations)
        V = self.cfg.num_views                                                # primary, wrist, then zero slots
        images = torch.zeros(B, V, 3, S, S)                                   # (B, V, 3, S, S)
        images[:, 0] = preprocess_images(np.stack([o["primary"] for o in observations]), S)
        if self.use_wrist:
            images[:, 1] = preprocess_images(np.stack([o["wrist"] for o in observations]), S)
        proprio = np.stack([prepare_proprio(np.asarray(o["state_ee6d"], np.float32), self.stats)
                            for o in observations])
        ids = self.tokenizer.encode_batch([o["instruction"] for o in observations], max_len=self.max_len)
        mask = torch.tensor([[True, self.use_wrist] + [False] * (V - 2)] * B)   # (B, V)
        batch = {"images": images, "image_mask": mask,
                 "input_ids": ids, "domain_id": torch.full((B,), self.domain_id, dtype=torch.long),
                 "proprio": torch.from_numpy(proprio).float()}
        return {k: v.to(self.device) for k, v in batch.items()}

    def act(self, worlds, observations):
        eps = self.torch.randn(len(observations), self.cfg.chunk, self.cfg.action_dim, generator=self.gen)
        batch = self.batch(observations)
        if self.control_inputs is not None:                # the study's controls read the world's annotations
            batch.update(self.control_inputs(worlds, observations, self.device))
        a = self.policy.generate_actions(batch, eps=eps.to(self.device))   # (B, C, 20)
        return a.float().cpu().numpy()


def make_policy(args):
    if getattr(args, "threads", None):
        import torch
        torch.set_num_threads(args.threads)        # tiny models: 1 thread is ~20x faster than 2 on a busy 2-core box
    stand_in = {"expert": ExpertPolicy, "rest": RestPolicy}.get(args.policy)
    return stand_in() if stand_in else refusing("eval.py", CheckpointPolicy, args.ckpt, args.device, args.seed,
                                                getattr(args, "steer", False))


# ----------------------------------------------------------------------------------------------------------
# Closed-loop rollouts in the toy world (sim.py; its World drives robot.py's Controller over EmulatedSO101)

def trial_plan(task, trials=None, family="thesis", seed=0):
    """sim.eval_layouts(task, family) cycled, 4 per layout by default (§7.1): [(config, layout kwargs, trial number
    within config)]. family="train-colours": every training-colour pair (reproduce.py's learning check);
    "sampled": a layout of its own per trial (sim.sampled_eval_layouts, drawn from `seed`; the study's plan)."""
    import sim
    if family == "sampled":
        return [(name, kw, 0) for name, kw in sim.sampled_eval_layouts(task, trials or 100, seed)]
    layouts = sim.eval_layouts(task, family)
    n = 4 * len(layouts) if trials is None else int(trials)
    return [(*layouts[i % len(layouts)], i // len(layouts)) for i in range(n)]


@dataclass
class RolloutConfig:
    """Knobs of one closed-loop evaluation (flags of `eval.py sim`)."""
    replan: int = 30             # actions executed per policy call (X-VLA/LeRobot n_action_steps = 30)
    image_size: int = 64         # render size of both cameras (the training data's, see CheckpointPolicy)
    light: float = 1.0           # brightness (sim.Light); robustness sweep knob
    colour_temp: float = 6500.0  # K; 6500 = neutral (sim.Light)
    cam_jitter: float = 0.0      # primary-camera pose jitter std (m)
    time_limit: float = None     # s per episode; None = sim.EPISODE_SECONDS (Table 1 average durations)
    batch: int = 16              # worlds stepped in lockstep, one batched policy call per re-plan
    film: int = 0                # filmstrip frames are kept for the first `film` trials
    film_every: int = 12         # control steps between filmstrip frames (1.6 s)
    layouts: str = "thesis"      # thesis | train-colours (multicolour learning check) | sampled (one per trial)


def run_group(task, policy, plan, group, seed, rc, model):
    """Episodes plan[i] for i in group, in lockstep: the worlds that need a chunk get it from one batched policy
    call, then each executes one action per control step (sim.World.step: robot.py's Controller over the emulated
    bus) until its time limit or the policy's finished(). Returns (records, {trial index: [(t, primary uint8)]})."""
    import sim
    seeds = [seed * 100003 + i for i in group]                # world seeds; the noise seed is per group, so
    if hasattr(policy, "reseed"):                             # results are the same for any --workers
        policy.reseed(seeds[0])
    worlds = []
    for i, s in zip(group, seeds):
        w = sim.World(task, seed=s, image_size=rc.image_size, camera_jitter=rc.cam_jitter,   # reset to the trial's
                      light=sim.Light(brightness=rc.light, colour_temp_k=rc.colour_temp),   # layout: one build
                      config=plan[i][0], layout=plan[i][1])
        if rc.time_limit is not None:
            w.max_steps = int(round(rc.time_limit * w.control_hz))
        worlds.append(w)
    if hasattr(policy, "start"):
        policy.start(worlds)
    finished = getattr(policy, "finished", lambda world: False)        # optional: the expert can end early
    frames, chunks, k_in, active = {}, [None] * len(group), [0] * len(group), list(range(len(group)))
    while active:
        need = [b for b in active if chunks[b] is None or k_in[b] >= rc.replan]
        if need:
            obs = [worlds[b].observe(annotations=False) if policy.needs_obs else None for b in need]
            out = policy.act([worlds[b] for b in need], obs)                   # (len(need), C, 20)
            assert out.shape[0] == len(need) and out.shape[1] >= rc.replan and out.shape[2] == 20, out.shape
            for b, a in zip(need, out):
                chunks[b], k_in[b] = a, 0
        for b in list(active):
            if group[b] < rc.film and worlds[b].t % rc.film_every == 0:
                frames.setdefault(group[b], []).append((worlds[b].t, worlds[b].observe(False)["primary"]))
            worlds[b].step(chunks[b][k_in[b]])                                 # IK -> EMA -> bus, one control step
            k_in[b] += 1
            if worlds[b].done or finished(worlds[b]):
                active.remove(b)
    records = []
    for w, i, s in zip(worlds, group, seeds):
        if i < rc.film:
            frames.setdefault(i, []).append((w.t, w.observe(annotations=False)["primary"]))
        rec = w.score(model=model, trial=plan[i][2])
        if rc.layouts == "sampled":                                            # the trial's own layout, recorded
            rec["layout"] = {k: list(v) if isinstance(v, tuple) else v for k, v in plan[i][1].items()}
        rec.update(seed=int(s), steps=int(w.t), seconds=round(w.t / w.control_hz, 3), replan=int(rc.replan),
                   light=float(rc.light), colour_temp=float(rc.colour_temp), cam_jitter=float(rc.cam_jitter),
                   image_size=int(rc.image_size), time_limit=rc.time_limit, layouts=rc.layouts)
        if getattr(policy, "steer", None):
            rec["steer"] = policy.steer                                        # G was pointed away from the target
        ctl = getattr(w.arm, "ctl", None)                                      # sim.EmulatedArm's robot.Controller
        if ctl is not None:
            rec["ik_failures"] = int(ctl.stats["ik_failures"])
        records.append(rec)
    return records, frames


def rollout(task, policy, trials=None, seed=0, rc=None, model=None, on_group=None, progress=True, workers=1,
            make_policy_fn=None, recorded=(), **overrides):
    """`trials` episodes (trial_plan) in lockstep groups of rc.batch worlds, here or over `workers` processes (each
    builds its policy with make_policy_fn), skipping a group whose trial keys are all `recorded` (a resumed run).
    Keyword overrides set RolloutConfig fields; on_group(records) runs as each group ends. -> (records, frames)."""
    from tqdm import tqdm
    rc = replace(rc or RolloutConfig(), **overrides)
    plan = trial_plan(task, trials, rc.layouts, seed)
    model = model or policy.name
    groups = [list(range(g, min(g + rc.batch, len(plan)))) for g in range(0, len(plan), rc.batch)]
    groups = [g for g in groups if not all((model, task, str(plan[i][0]), plan[i][2]) in recorded for i in g)]
    records, frames = [], {}
    jobs = [(task, plan, g, seed, rc, model) for g in groups]
    with rollout_io.group_results(run_group, policy, jobs, workers, make_policy_fn) as results, \
            tqdm(total=len(plan), desc=f"{model} {task}", unit="trial", file=sys.stderr, disable=not progress) as bar:
        for g, (recs, fr) in zip(groups, results):                             # groups finish in trial order
            frames.update({len(records) + k: fr[i] for k, i in enumerate(g) if i in fr})   # keyed as `records`
            records += recs
            if on_group is not None:
                on_group(recs)                                                 # written as soon as its group ends
            bar.update(len(recs))
    return records, frames


# ----------------------------------------------------------------------------------------------------------
# The commands: sim, robot, offline (Tables 2, 11, 12), report; the parser

def cmd_sim(args):
    """Closed-loop trials, written as each lockstep group ends (the whole --out file rewritten atomically, so an
    interrupted run keeps every finished group, never a torn line; the same command with --append runs the rest)."""
    check_args(args, SPEC)                                          # every flag and output path, before any work
    policy = make_policy(args)
    chunk = policy.cfg.chunk if hasattr(policy, "cfg") else 30                 # the stand-ins plan 30 actions
    if args.replan > chunk:
        refuse(f"eval.py sim: --replan {args.replan} exceeds the policy's chunk of {chunk} actions")
    extra = {"ckpt": os.path.abspath(args.ckpt)} if args.policy == "ckpt" else {}   # check_args: --ckpt is given
    log = trial_log.TrialLog(args.out, args.append, extra, SPEC)               # one line per finished trial
    recorded = resume(args, log, trial_plan(args.task, args.trials, args.layouts))   # --append: what is there
    all_records = []
    for light, jit, name, film in sweep_points(args, args.name or policy.name):
        rc = RolloutConfig(replan=args.replan, image_size=args.image_size or getattr(policy, "render_size", 64),
                           light=light, colour_temp=args.colour_temp, cam_jitter=jit, time_limit=args.time_limit,
                           batch=args.batch, film=args.film_trials if film else 0, layouts=args.layouts)
        recs, frames = rollout(args.task, policy, args.trials, args.seed, rc, name, log.write, workers=args.workers,
                               make_policy_fn=functools.partial(make_policy, args), recorded=recorded)
        all_records += recs
        if film and frames:                          # none when --append finds the filmed trials already there
            rollout_io.filmstrip(frames, recs, film, SPEC)
            print(f"eval.py: filmstrip written to {film}", file=sys.stderr)
    done = "appended to" if log.old else "written to"
    print(f"eval.py: {log.added} trial(s) {done} {args.out}", file=sys.stderr)
    names = {name for *_, name, _ in sweep_points(args, args.name or policy.name)}
    summary = summarise([t for t in read_trials([args.out])[0] if t["model"] in names and t["task"] == args.task])
    print(render_markdown(summary, SPEC))
    if args.json:
        write_json_atomic(summary, args.json)
    return summary, all_records


def cmd_robot(args, input_fn=input, print_fn=print):
    """Trials on the real SO-101, the same policy and trial plan as `sim`: the operator sets each scene up and scores
    each stage (§7.1 criteria) while the arm holds it; machinery/real_arm.py runs the loop (cameras, the 7.5 Hz
    chunks interpolated for robot.py's Controller, torque off on every exit, --dry-run sends nothing)."""
    check_args(args, SPEC)
    policy = make_policy(args)
    return real_arm.run_on_arm(args, policy, trial_plan(args.task, args.trials), SPEC, input_fn, print_fn)


def cmd_offline(args):
    """Position / orientation / gripper (+ guidance, with decoders) losses of a checkpoint on held-out episodes with
    its own normalisation statistics and fixed flow-matching noise (policy.evaluate, as train.py validates)."""
    import torch
    from data import DataConfig, TrainView, open_dataset
    from policy import load_policy, evaluate, Teachers, oracle_classes
    from torch.utils.data import DataLoader
    check_args(args, SPEC)
    torch.set_num_threads(args.threads)
    policy, config = refusing("eval.py offline", load_policy, args.ckpt, args.device)
    conf = config.get("data") or {}
    ds = open_dataset(args.data)
    if hasattr(ds, "load_all"):
        ds.load_all()
    index = {int(ds.episodes[e]["episode_index"]): e for e in range(ds.num_episodes)}
    same = os.path.abspath(args.data) == conf.get("data")
    if args.episodes == "val" and same and conf.get("val_episodes"):
        episodes = [index[i] for i in conf["val_episodes"] if i in index]     # the run's own held-out split
    else:
        episodes = list(range(ds.num_episodes))                               # another dataset: all of it is held out
    mcfg, dev = policy.xvla.cfg, torch.device(args.device)
    own = {k: conf.get(k) if same else None for k in ("gripper_threshold", "primary_camera", "wrist_camera")}
    dcfg = DataConfig(image_size=mcfg.image_size, chunk=mcfg.chunk, max_len=int(conf.get("max_len", 50)),
                      num_views=mcfg.num_views, **own)
    stats = config.get("norm_stats") or {k: conf[k] for k in ("proprio_mean", "proprio_std")}
    loader = DataLoader(TrainView(ds, dcfg, episodes, stats=stats), batch_size=args.batch_size, shuffle=False)
    teachers = (Teachers(policy.decoders, args.dino_weights, args.cedirnet_maps, num_classes=oracle_classes(config),
                         device=dev) if len(policy.decoders) else None)   # the classes the decoder was distilled on
    domain_id = int(config.get("domain_id", mcfg.num_domains - 1))
    res = evaluate(policy, loader, teachers, dev, domain_id, args.max_batches or 10 ** 9,
                   int(config.get("train", {}).get("seed", 0)))
    res.update(checkpoint=os.path.abspath(args.ckpt), data=os.path.abspath(args.data), episodes=len(episodes),
               split="held-out (the run's val split)" if (args.episodes == "val" and same) else "all episodes")
    cols = [("position_loss", "Pos."), ("rotate6D_loss", "Orient."), ("gripper_loss", "Grip.")] + \
           [(k, k[len("guide_"):]) for k in sorted(res) if k.startswith("guide_")]
    row = [os.path.basename(os.path.normpath(args.ckpt)), str(len(episodes)), str(res["samples"])]
    print(markdown_table(["Checkpoint", "Episodes", "Samples"] + [c[1] for c in cols],
                         [row + [f"{res[k]:.3f}" for k, _ in cols]]))
    if args.json:
        write_json_atomic(res, args.json)
    return res


def cmd_report(args):
    """The thesis-layout tables (and --json summary) of trial logs; --study: study.md and its PNG again."""
    check_args(args, SPEC)
    if args.study:                                  # every figure again from study.json alone
        return rebuild_study(args.study, SPEC)
    warn = lambda msg: print(f"eval.py: {msg}", file=sys.stderr)
    trials, problems = read_trials(args.trials)
    for p in problems:
        warn(p)
    bad = sum(1 for p in problems if p.endswith("line skipped"))
    if bad:
        warn(f"{bad} malformed line(s) skipped; {len(trials)} trial(s) counted")
    if not trials:
        refuse(f"eval.py report: no valid trials in {', '.join(args.trials)}; see the line numbers above.")
    summary = summarise(trials)
    print(render_markdown(summary, SPEC))
    if args.json:
        write_json_atomic(summary, args.json)
        warn(f"summary written to {args.json}")
    return summary


def build_parser():
    ap = OneLineParser(prog="eval.py", description="Staged evaluation of VLA policies (thesis §7.1, §8).")
    sub = ap.add_subparsers(dest="cmd", required=True, parser_class=OneLineParser)
    r = sub.add_parser("report", help="thesis-style tables from trial JSONL files")
    r.add_argument("trials", nargs="*", help="JSONL trial logs; several files/models are shown side by side")
    r.add_argument("--study", help="reproduce.py --study's study.json: rebuild study.md and its PNG from it alone")
    r.add_argument("--json", help="also write the {model: {task: summary}} JSON (docs/conventions.md)")
    r.add_argument("--force", action="store_true", help="replace a --json (--study: study.md, PNG) of another kind")
    r.set_defaults(func=cmd_report)

    s = sub.add_parser("sim", help="closed-loop rollouts in the toy world under the thesis's evaluation layouts")
    r = sub.add_parser("robot", help="the same loop on a real SO-101, the operator scores each stage")
    o = sub.add_parser("offline", help="validation losses per component on held-out episodes (Tables 2, 11, 12)")
    for p, cmd in ((s, "sim"), (r, "robot")):
        p.add_argument("--ckpt", help="train.py checkpoint folder (not needed with --policy expert|rest)")
        p.add_argument("--task", required=True, choices=TASKS, help="which thesis task (instruction, layouts, stages)")
        p.add_argument("--trials", type=int, default=None,
                       help="trials in all, cycled over the layouts (default 4 per layout: the thesis's 16/48/16/16)")
        p.add_argument("--replan", type=int, default=30,
                       help="actions executed per policy call (X-VLA/LeRobot n_action_steps = 30: the whole chunk)")
        p.add_argument("--time-limit", type=float, default=None,
                       help="seconds per episode (default sim.EPISODE_SECONDS, the Table 1 average durations)")
        p.add_argument("--seed", type=int, default=0, help="world jitter and flow-matching noise seed")
        p.add_argument("--name", help="model name in the records (default: checkpoint folder name)")
        p.add_argument("--force", action="store_true", help="write --out (and --json, --filmstrip) even over a file "
                                                            "of another kind; sim: replace an existing --out")
    for p in (s, r, o):
        p.add_argument("--device", default="cpu", help="torch device for the policy (cpu, cuda)")
        p.add_argument("--threads", type=int, default=1, help="torch CPU threads (tiny runs best on 1; raise for full)")
    s.add_argument("--policy", default="ckpt", choices=("ckpt", "expert", "rest"),
                   help="expert / rest: stand-ins without a checkpoint (upper and lower reference)")
    s.add_argument("--layouts", default="thesis", choices=("thesis", "train-colours", "sampled"),
                   help="thesis: §7.1's layouts; train-colours: every pair of the multicolour training colours on "
                        "both sides (the thesis's pairs never command black); sampled: a layout of its own per "
                        "trial, drawn from --seed (the study's plan: more independent outcomes than 4 layouts)")
    s.add_argument("--steer", action="store_true", help="positive-control checkpoints: G points at the visible "
                   "corner farthest from the target (a policy that reads G follows it: see nearest_corner)")
    s.add_argument("--light", type=float, nargs="+", default=[1.0],
                   help="lighting brightness level(s); several = a robustness sweep, one model row per level")
    s.add_argument("--cam-jitter", type=float, nargs="+", default=[0.0],
                   help="primary-camera pose jitter std in metres (eye and target); several = a sweep (§9)")
    s.add_argument("--colour-temp", type=float, default=6500.0, help="light colour temperature in K (6500 = neutral)")
    s.add_argument("--image-size", type=int, default=None,
                   help="render size (default: the checkpoint's toy training data's, else the model's input size)")
    s.add_argument("--workers", type=int, default=1,
                   help="processes, each stepping its own groups of --batch worlds (results do not depend on it)")
    s.add_argument("--batch", type=int, default=16, help="worlds stepped in lockstep; one policy call per re-plan")
    s.add_argument("--out", help="trial JSONL (default runs/eval/NAME_TASK.jsonl)")
    s.add_argument("--append", action="store_true", help="add to an existing --out trial log instead of refusing")
    s.add_argument("--json", help="also write the report's JSON summary here")
    s.add_argument("--filmstrip", help="PNG of the first --film-trials rollouts")
    s.add_argument("--film-trials", type=int, default=4, help="how many trials the filmstrip shows")
    s.set_defaults(func=cmd_sim)

    r.add_argument("--policy", default="ckpt", choices=("ckpt", "rest"), help="rest: hold the start pose (checks)")
    r.add_argument("--port", required=True, help="serial device (/dev/ttyACM0...) or 'emulated' (the emulated bus)")
    r.add_argument("--calibration", help="LeRobot calibration JSON of the arm (robot.py calibrate)")
    r.add_argument("--cameras", nargs="+", default=["primary=fake", "wrist=fake"],
                   help="primary=/dev/videoN wrist=/dev/videoM (PyAV v4l2), or =fake for a test pattern")
    r.add_argument("--dry-run", action="store_true", help="read-only: reports the register writes a real run would "
                   "make, prints every goal; no EEPROM write, no goal, no torque change")
    r.add_argument("--control-hz", type=float, default=30.0,
                   help="controller rate; actions (7.5 Hz) are interpolated to it (30 Hz = LeRobot's loop)")
    r.add_argument("--home-seconds", type=float, default=3.0, help="seconds to drive home after each trial")
    r.add_argument("--out", help="trial JSONL (appended; default runs/eval/NAME_TASK_robot.jsonl)")
    r.set_defaults(func=cmd_robot)

    o.add_argument("--ckpt", required=True, help="train.py checkpoint folder")
    o.add_argument("--data", required=True, help="dataset folder (toy or LeRobot)")
    o.add_argument("--episodes", default="val", choices=("val", "all"),
                   help="val: the run's held-out split when --data is its training data; all: every episode")
    o.add_argument("--batch-size", type=int, default=16, help="evaluation batch")
    o.add_argument("--max-batches", type=int, help="stop after this many batches (quick looks)")
    o.add_argument("--dino-weights", help="DINOv2 ViT-B/14 weights for the dino guidance loss")
    o.add_argument("--cedirnet-maps", help="precomputed CeDiRNet maps for the cedirnet guidance loss")
    o.add_argument("--json", help="also write the numbers here")
    o.add_argument("--force", action="store_true", help="replace a --json file that eval.py offline did not write")
    o.set_defaults(func=cmd_offline)
    return ap


def main(argv=None):
    args = build_parser().parse_args(argv)
    return args.func(args)                                  # each command first runs check_args


if __name__ == "__main__":
    from machinery.cli_guard import cli
    sys.exit(cli(main, "eval.py"))             # one line for an error, 130 on Ctrl-C, 141 on a closed pipe
