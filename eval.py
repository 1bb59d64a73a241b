"""eval.py — the thesis's staged evaluation as a program (§7.1, §8.1.2, §8.4, §9; Tables 3–8, 13–20).

Commands (tiny CPU runs; at full scale the same with a full-preset checkpoint and --device cuda --threads 8)
    python eval.py report runs/baseline.jsonl runs/implicit.jsonl --json out/summary.json > out/tables.md
    python eval.py report --study runs/study/study.json      # reproduce.py --study's table and PNG, from it alone
    python eval.py sim --policy expert --task pickplace-multicolor               # 48 trials, the Table 4 layout
    python eval.py sim --ckpt runs/base --task cloth-corner-fold --trials 100 --filmstrip runs/base_film.png
    python eval.py sim --ckpt runs/base --task cloth-corner-box --light 0.6 1.0 1.4 --cam-jitter 0 0.01  # sweeps
    python eval.py sim --ckpt runs/base-ppm --task pickplace-multicolor --layouts train-colours --trials 120
    python eval.py robot --ckpt runs/base --task pickplace-orange --port /dev/ttyACM0 --calibration cal.json \
        --cameras primary=/dev/video0 wrist=/dev/video2         # real SO-101; the operator scores each stage
    python eval.py robot --ckpt runs/base --task pickplace-orange --port emulated --dry-run   # no hardware at all
    python eval.py offline --ckpt runs/base --data data_cache/ccf     # held-out validation losses (Tables 2, 11, 12)

The file follows a trial record: its format, the statistics and tables of `report`, then `sim`, `robot`, `offline`.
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
ratios take the conditioning count as n. Over training seeds (issue 16): hierarchical_bootstrap resamples seeds,
then trials within each seed (percentile intervals; paired across variants when they share seeds and trials, as
the study's do), for bootstrap_vs_control and the study table (study_table).

Rollouts (choices where the thesis is silent, flagged): trials cycle over sim.eval_layouts (default 4 per layout:
the thesis's 16 / 48 / 16 / 16), each with its own world seed; the whole 30-action chunk runs before re-planning
(LeRobot's X-VLA n_action_steps = 30; --replan k otherwise); episodes last sim.EPISODE_SECONDS (Table 1 average
durations), scored by sim.World.score(). On the real arm the 7.5 Hz actions are interpolated to 30 Hz; the operator
scores each stage while the arm holds the scene, then it drives home. Tables: "k/n (p%)" is a total k of n trials
(partial credit sums scores: "5.5/16 (34.4%)" is a mean of 0.344, Table 17); bold marks the best model per column
(lowest wrong cube / uncredited placement) when models differ. Every file goes through write_atomic; a bad
flag or output path is refused before any work (docs/conventions.md "Errors"): one line, exit code 2.
"""
import argparse
import functools
import io
import json
import math
import os
import re
import sys
from dataclasses import dataclass, replace

import numpy as np

# ----------------------------------------------------------------------------------------------------------
# Trial format (docs/conventions.md "Trial logs")

TASKS = ("pickplace-orange", "pickplace-multicolor", "cloth-corner-box", "cloth-corner-fold")
STAGES = {  # task -> stage fields, in the thesis's column order
    "pickplace-orange": ("acquisition", "drop"),                   # Table 3
    "pickplace-multicolor": ("approach", "grasp", "wrong_cube"),   # Tables 4-6
    "cloth-corner-box": ("target_id", "grasp", "placement"),       # Table 7
    "cloth-corner-fold": ("target_id", "grasp", "fold")}           # Table 8
PARTIAL = {("cloth-corner-box", "grasp"), ("cloth-corner-fold", "grasp"), ("cloth-corner-fold", "fold")}
LOWER_IS_BETTER = {"wrong_cube", "uncredited_placement"}
LABEL = {"acquisition": "Acquisition", "drop": "Drop", "approach": "Approach", "grasp": "Grasp",
         "wrong_cube": "Wrong cube", "target_id": "Target ID", "placement": "Placement", "fold": "Fold",
         "drop_given_acquisition": "P(Drop | Acq.)", "grasp_given_id": "Grasp | ID",
         "uncredited_placement": "Uncredited placement"}
GIVEN = {"drop_given_acquisition": ("drop", "acquisition"),    # conditional ratio -> (numerator, condition)
         "grasp_given_id": ("grasp", "target_id")}            # Table 3; Tables 18, 20
KNOWN_COLOURS = ("orange", "blue", "black")  # multicolour training colours (Table 1, §7.1.2)
Z95 = 1.959963984540054  # Phi^-1(0.975)


def validate_trial(rec):
    """Check one decoded JSON line against the trial format. Returns the cleaned record; raises ValueError."""
    if not isinstance(rec, dict):
        raise ValueError(f"expected a JSON object, got {type(rec).__name__}")
    json.dumps(rec, ensure_ascii=False).encode("utf-8")     # a lone surrogate (\ud800) could not be printed later
    for key in ("model", "task", "config", "trial"):
        if key not in rec:
            raise ValueError(f"missing field '{key}'")
    if not isinstance(rec["model"], str) or not rec["model"]:
        raise ValueError(f"'model' must be a non-empty string, got {rec['model']!r}")
    task = rec["task"]
    if task not in STAGES:
        raise ValueError(f"unknown task {task!r}; expected one of {', '.join(TASKS)}")
    for key, types, what in (("config", (str, int), "a string or an integer"), ("trial", int, "an integer")):
        if isinstance(rec[key], bool) or not isinstance(rec[key], types):
            raise ValueError(f"'{key}' must be {what}, got {rec[key]!r}")
    out = dict(rec)
    for s in STAGES[task]:
        if s not in rec:
            raise ValueError(f"task {task} needs stage field '{s}'")
        v, allowed = rec[s], ((0, 0.5, 1) if (task, s) in PARTIAL else (0, 1))   # true/false count as 1/0
        if not isinstance(v, (int, float)) or v not in allowed:
            raise ValueError(f"stage '{s}' = {rec[s]!r}; expected one of {', '.join(map(str, allowed))}")
        out[s] = float(v) if (task, s) in PARTIAL else int(v)
    if task == "pickplace-multicolor":
        for key in ("commanded", "distractor"):
            if not isinstance(rec.get(key), str) or not rec[key]:
                raise ValueError(f"multicolour trials need a colour name in '{key}', got {rec.get(key)!r}")
            out[key] = rec[key].lower()
        if rec.get("side") not in ("L", "R"):
            raise ValueError(f"'side' must be \"L\" or \"R\" (side of the commanded cube), got {rec.get('side')!r}")
    return out


def read_trials(paths):
    """Read JSONL trial files. A bad line (not UTF-8, not JSON, nested too deeply, not a trial) is skipped with a
    problem 'FILE:LINE: reason', so one broken line never loses the rest. Returns (trials in file order, problems)."""
    trials, problems, seen = [], [], set()
    for path in paths:
        with open(path, "rb") as f:
            for lineno, raw in enumerate(f, 1):
                try:
                    line = raw.decode("utf-8")
                    if not line.strip():
                        continue
                    rec = validate_trial(json.loads(line))
                except (ValueError, RecursionError) as e:    # UnicodeDecodeError, JSONDecodeError are ValueErrors
                    why = (f"not UTF-8 text (byte {raw[e.start]:#04x} at column {e.start + 1})"
                           if isinstance(e, UnicodeDecodeError) else
                           f"not valid JSON ({e.msg} at column {e.colno})" if isinstance(e, json.JSONDecodeError) else
                           "JSON nested too deeply for a trial record" if isinstance(e, RecursionError) else str(e))
                    problems.append(f"{path}:{lineno}: {why}; line skipped")
                    continue
                key = (rec["model"], rec["task"], config_id(rec), rec["trial"])
                if key in seen:  # counted, but a file given twice is a common slip worth a word
                    problems.append(f"{path}:{lineno}: duplicate trial (model, task, config, trial) = {key}; "
                                    "counted again")
                seen.add(key)
                trials.append(rec)
    return trials, problems


def config_id(trial):
    """A configuration's key: its text, so config 1 and "1" are one configuration (see the docstring)."""
    return str(trial["config"])


# ----------------------------------------------------------------------------------------------------------
# Statistics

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


def study_columns(task):
    """The stages issue 16 compares: identification (each task's first stage: Target ID, approach, ...), grasp and
    the final stage (the multicolour task's is its grasp: wrong cube is an error count)."""
    if "grasp" not in STAGES[task]:
        raise ValueError(f"{task} has no grasp stage (its stages: {', '.join(STAGES[task])}); the seed study "
                         "compares Target ID, grasp, Grasp | ID and the final stage")
    return STAGES[task][0], "grasp", "grasp" if task == "pickplace-multicolor" else STAGES[task][-1]


def hierarchical_bootstrap(trials, seed_key="train_seed", reps=2000, rng_seed=0):
    """Per replicate and per variant (`model`): draw training seeds (`seed_key`) with replacement, then the trials
    of each drawn seed with replacement, pool them and recompute Target ID, grasp, Grasp | ID and the final stage
    (ratios of totals). `trials`: validated records of ONE task. Paired when every variant has the same seeds and,
    per seed, the same trials (config and number, as in the study): one draw serves every variant, so the spread
    they share cancels in a difference, as in a paired test; otherwise each variant is drawn on its own.
    Returns (metric names, {variant: point values (4,)}, {variant: replicates (reps, 4)}, {variant: [trials per
    seed]}, paired, {variant: {seed: point values (4,)}})."""
    if len({t["task"] for t in trials}) > 1:
        raise ValueError("bootstrap_vs_control compares one task at a time")
    cols = study_columns(trials[0]["task"])
    rows = {}                                                   # variant -> seed -> {trial: scores (3,)}
    for t in trials:
        key = (str(t.get("config")), str(t.get("trial")))      # a trial: its configuration and number within it
        if key in rows.setdefault(t["model"], {}).setdefault(t.get(seed_key), {}):
            raise ValueError(f"{t['model']}: trial {key[1]} of config {key[0]} appears twice for {seed_key} "
                             f"{t.get(seed_key)}")
        rows[t["model"]][t.get(seed_key)][key] = [t[c] for c in cols]
    layout = lambda seeds: sorted((str(s), sorted(tr)) for s, tr in seeds.items())
    paired = all(len(set(map(str, seeds))) == len(seeds) for seeds in rows.values()) and \
        len({str(layout(seeds)) for seeds in rows.values()}) == 1   # same seeds, same trials in every variant
    order = {v: sorted(seeds, key=lambda k: (len(str(k)), str(k))) for v, seeds in rows.items()}   # 2 before 10
    data = {v: [np.asarray([tr[k] for k in sorted(tr)], float) for tr in map(seeds.get, order[v])]  # (n_s, 3)
            for v, seeds in rows.items()}                                          # per seed, trials sorted

    def metrics(scores):                                        # (n, 3) -> Target ID, grasp, Grasp | ID, final
        tot, n = scores.sum(0), len(scores)
        return np.array([tot[0] / n, tot[1] / n, tot[1] / tot[0] if tot[0] else np.nan, tot[2] / n])

    rng = np.random.default_rng(rng_seed)

    def draw(seeds):                                            # [(n_s, 3)] -> [(seed index, trial indices)]
        return [(i, rng.integers(0, len(seeds[i]), len(seeds[i]))) for i in rng.integers(0, len(seeds), len(seeds))]

    def replicate(seeds, d):
        return metrics(np.concatenate([seeds[i][j] for i, j in d]))

    if paired:                                                  # one draw of seeds, then trials, for all variants
        draws = [draw(next(iter(data.values()))) for _ in range(reps)]
        boot = {v: np.array([replicate(s, d) for d in draws]) for v, s in data.items()}
    else:
        boot = {v: np.array([replicate(s, draw(s)) for _ in range(reps)]) for v, s in data.items()}  # (reps, 4)
    point = {v: metrics(np.concatenate(s)) for v, s in data.items()}
    per_seed = {v: {str(k): metrics(x) for k, x in zip(order[v], s)} for v, s in data.items()}
    return ("target_id", "grasp", "grasp_given_id", "final_" + cols[2]), point, boot, \
        {v: list(map(len, s)) for v, s in data.items()}, paired, per_seed


def percentile_ci(x):
    """95% percentile interval of bootstrap replicates (reps, k) per column; None where no replicate is defined
    (Grasp | ID of a variant that never identified the target)."""
    ok = ~np.isnan(x).all(0)
    lo, hi = (np.nanpercentile(x[:, ok], q, axis=0) for q in (2.5, 97.5))
    it = iter(zip(lo.tolist(), hi.tolist()))
    return [list(next(it)) if o else None for o in ok]


def bootstrap_vs_control(trials, control, seed_key="train_seed", reps=2000, rng_seed=0):
    """Issue 16: each variant's difference from `control` in Target ID, grasp, Grasp | ID and the final stage, with
    a 95% interval from hierarchical_bootstrap (trial-only for one seed: `seeds` says so; None where undefined).
    Returns {variant: {"seeds": k, "trials": n, metric: {"diff", "ci95", "excludes_0"}}}."""
    return differences(hierarchical_bootstrap(trials, seed_key, reps, rng_seed), control)


def differences(bootstrap, control):
    """hierarchical_bootstrap's result -> bootstrap_vs_control's {variant: ...} against `control` (one bootstrap
    serves every reference: the study compares with control and control4k from the same replicates)."""
    names, point, boot, sizes, paired, _ = bootstrap
    if control not in point:
        raise ValueError(f"control {control!r} has no trials; variants are {', '.join(point)}")
    fin = lambda x: float(x) if np.isfinite(x) else None
    out = {}
    for v in [v for v in point if v != control]:
        cis = percentile_ci(boot[v] - boot[control])                                    # (reps, 4) differences
        out[v] = dict(seeds=len(sizes[v]), trials=sum(sizes[v]), paired=paired, **{
            m: dict(diff=fin(point[v][j] - point[control][j]), ci95=ci,
                    excludes_0=bool(ci is not None and (ci[0] > 0 or ci[1] < 0))) for j, (m, ci) in
            enumerate(zip(names, cis))})
    return out


# ----------------------------------------------------------------------------------------------------------
# Markdown tables in the thesis's layout

def num(x):
    """12 -> '12', 5.5 -> '5.5' (partial-credit sums are multiples of 0.5)."""
    return str(int(round(x))) if abs(x - round(x)) < 1e-9 else f"{x:g}"


def pct(x):
    """0.0625 -> '6.3%': half-up like the thesis's tables (format() would round half to even: '6.2%')."""
    return "–" if x is None else f"{math.floor(1000 * x + 0.5 + 1e-9) / 10:.1f}%"


def ci_text(ci):
    return "" if ci is None else f" [{pct(ci[0])[:-1]}, {pct(ci[1])}]"


def frac(g, stage, rate=False):
    """'k/n', or 'k/n (p%)' with rate=True, for a {n, totals} group; '–' for an empty one."""
    if not g or not g["n"]:
        return "–"
    return f"{num(g['totals'][stage])}/{g['n']}" + (f" ({pct(g['totals'][stage] / g['n'])})" if rate else "")


def _bold_best(rows, cols, values):
    """rows: list of cell lists; cols {column: metric name}; values[r][c] the number compared (None = not
    comparable). Bolds the best per column when at least two rows have a value and they differ."""
    for c, name in cols.items():
        vals = [(r, values[r][c]) for r in range(len(rows)) if values[r][c] is not None]
        if len(vals) < 2 or max(v for _, v in vals) - min(v for _, v in vals) < 1e-12:
            continue                                                           # all equal: nobody is best
        best = (min if name in LOWER_IS_BETTER else max)(v for _, v in vals)
        for r, v in vals:
            if abs(v - best) < 1e-12:
                rows[r][c] = f"**{rows[r][c]}**"


def _table(header, rows):
    esc = lambda cells: "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"  # "Grasp | ID"
    return "\n".join([esc(header), "|" + "---|" * len(header)] + [esc(r) for r in rows])


def config_table(task, models, summary):
    """Tables 3, 7, 8, 17, 19: per-configuration rows stacked per model, then a Total row."""
    stages = STAGES[task]
    cond = ["drop_given_acquisition"] if task == "pickplace-orange" else []     # Table 3's last column
    cname = "Position" if task == "pickplace-orange" else "Config."
    header = ["Model", cname] + [LABEL[s] + (" Score" if (task, s) in PARTIAL and s == "grasp" else "")
                                 for s in stages] + [LABEL[c] for c in cond]
    rows, totals, vals = [], [], []
    for m in models:
        s = summary[m][task]
        for i, (c, pc) in enumerate(s["per_config"].items()):
            label = f"{cname.rstrip('.')} {c}" if re.fullmatch(r"-?\d+", c) else c
            rows.append([m if i == 0 else "", label] + [frac(pc, st) for st in stages] +
                        [pct(ratio(*(pc["totals"][k] for k in GIVEN[c]))) for c in cond])
        totals.append(["" if s["per_config"] else m, "Total"] + [frac(s, st, True) for st in stages] +
                      [pct(s[c]) for c in cond])
        vals.append([None, None] + [s["rates"][st] for st in stages] + [s[c] for c in cond])
        rows.append(totals[-1])                                  # the same list: bolding below shows in `rows`
    _bold_best(totals, {2 + j: name for j, name in enumerate(list(stages) + cond)}, vals)
    return _table(header, rows)


def summary_table(task, models, summary):
    """Tables 18 and 20 layout (one row per model), with 95% intervals and the conditional metrics."""
    stages = STAGES[task]
    extra = [e for e in list(GIVEN) + ["uncredited_placement"] if e in summary[models[0]][task]]
    header = ["Model", "n"] + [f"{LABEL[s]} (95% CI)" for s in stages] + [LABEL[e] for e in extra]
    rows, vals = [], []
    for m in models:
        s = summary[m][task]
        rows.append([m, str(s["n"])] + [frac(s, st, True) + ci_text(s["ci95"][st]) for st in stages])
        vals.append([None, None] + [s["rates"][st] for st in stages])
        for e in extra:
            if e == "uncredited_placement":
                rows[-1].append(f"{num(s[e])}/{s['n']}")
                vals[-1].append(s[e] / s["n"])
            else:
                numer, den = (s["totals"][k] for k in GIVEN[e])
                rows[-1].append(f"{pct(s[e])} ({num(numer)}/{num(den)}){ci_text(wilson(numer, den))}")
                vals[-1].append(s[e])
    _bold_best(rows, {2 + j: st for j, st in enumerate(list(stages) + extra)}, vals)
    return _table(header, rows)


def pair_table(stage, models, summary):
    """Tables 4, 13, 14: one row per commanded/distractor pair, L / R / Tot. per model, side by side."""
    ss = [summary[m]["pickplace-multicolor"] for m in models]
    pairs = list(dict.fromkeys(p for s in ss for p in s["by_pair"]))
    header = ["Commanded / distractor", "Fam."] + [f"{m} {c}" for m in models for c in ("L", "R", "Tot.")]
    rows = []
    for p in pairs:
        fam = next(s["by_pair"][p]["familiarity"] for s in ss if p in s["by_pair"])
        e = [s["by_pair"].get(p) for s in ss]
        rows.append([" / ".join(w.capitalize() for w in p.split("/")), fam] +
                    [frac(g, stage) for x in e for g in ((x["L"], x["R"], x) if x else (None,) * 3)])
    rows.append(["Total", ""] + [frac(g, stage, True) for s in ss
                                 for g in (s["by_position"].get("L"), s["by_position"].get("R"), s)])
    return _table(header, rows)


def group_table(kind, models, summary):
    """Tables 5, 6, 15, 16: approach / grasp / wrong cube by familiarity or by position, models side by side."""
    stages, ss = STAGES["pickplace-multicolor"], [summary[m]["pickplace-multicolor"] for m in models]
    title, names = {"by_familiarity": ("Cmd. color", {"known": "Known", "unknown": "Unknown"}),
                    "by_position": ("Cmd. position", {"L": "Left", "R": "Right"})}[kind]
    header = [title] + [f"{m} {LABEL[s]}" for m in models for s in stages]
    rows = [[gname] + [frac(s[kind].get(g), st) for s in ss for st in stages] for g, gname in names.items()]
    rows.append(["Total"] + [frac(s, st, True) for s in ss for st in stages])
    return _table(header, rows)


def render_markdown(summary):
    out = []
    for task in TASKS:
        models = [m for m in summary if task in summary[m]]
        if not models:
            continue
        out.append(f"## {task}\n")
        if task == "pickplace-multicolor":
            for title, table, arg in (("Target identification (approach), Table 4/13 layout", pair_table, "approach"),
                                      ("Target acquisition (grasp), Table 4/14 layout", pair_table, "grasp"),
                                      ("By colour familiarity (Table 5/15; known = orange, blue, black)", group_table,
                                       "by_familiarity"),
                                      ("By commanded-cube position (Table 6/16)", group_table, "by_position")):
                out += [f"{title}:\n", table(arg, models, summary), ""]
        else:
            out += [config_table(task, models, summary), ""]
        out += ["Totals with 95% intervals (Wilson; fractional for partial-credit stages) and conditional metrics:\n",
                summary_table(task, models, summary), ""]
    return "\n".join(out)


# ----------------------------------------------------------------------------------------------------------
# The seed-and-trial study (issue 16): study.json -> table, study.md, study.png (reproduce.py --study writes it)

STUDY_MARK = "# Seed-and-trial study"
STUDY_REFS = ("control", "control4k", "baseline")   # +3K: implicit's compute-matched reference; +4K: the explicit
#   stage's; baseline: does a continuation move the policy at all (issue 15: by more than seed noise)?


def study_refs(variant):
    """The references a study variant is compared with (study.json's `compared_with`, study.md's tables): control
    for every variant, control4k for the explicit ones, baseline for every continuation; never itself."""
    return [r for r in STUDY_REFS if r != variant and (r != "control4k" or variant.startswith("explicit-"))]


def study_records(study):
    """{task: validated trial records} of a study.json: `model` is the variant, `train_seed` the training seed."""
    out = {}
    for e in study["trials"]:
        rec = dict(model=e["variant"], task=e["task"], config=e["eval_config"], trial=e["trial"],
                   train_seed=e["train_seed"], **{k: e[k] for k in STAGES[e["task"]] + ("commanded", "distractor",
                                                                                          "side") if k in e})
        out.setdefault(e["task"], []).append(validate_trial(rec))
    return out


def seed_sd(values):
    """Sample sd (ddof 1) of per-seed values; None with fewer than two seeds."""
    return float(np.std(values, ddof=1)) if len(values) > 1 else None


def study_table(study, reps=2000):
    """Every figure of study.md from study.json's trials alone: per task and variant the pooled metrics (Wilson,
    trials only), per-seed values and their spread, each metric's 95% interval over seeds and trials (the
    hierarchical bootstrap), and the differences vs control (every variant) and vs control4k (explicit ones)."""
    table = {}
    for task, recs in study_records(study).items():
        cols = study_columns(task)
        boot_all = hierarchical_bootstrap(recs, reps=reps)
        names, point, boot, _, _, per_seed_all = boot_all
        level = {v: percentile_ci(b) for v, b in boot.items()}
        variants = {}
        for v in point:
            mine = [r for r in recs if r["model"] == v]
            per_seed = {s: [None if np.isnan(x) else float(x) for x in p] for s, p in per_seed_all[v].items()}
            k, g, f = (sum(r[c] for r in mine) for c in cols)
            n, metrics = len(mine), {}
            for j, (m, x, den) in enumerate(zip(names, (k, g, g, f), (n, n, k, n))):
                vals = [p[j] for p in per_seed.values() if p[j] is not None]
                metrics[m] = dict(value=ratio(x, den), k=x, n=den, wilson95=wilson(x, den), ci95_seeds=level[v][j],
                                  per_seed=[p[j] for p in per_seed.values()], seed_min=min(vals, default=None),
                                  seed_max=max(vals, default=None), seed_sd=seed_sd(vals))
            variants[v] = dict(trials=n, seeds=list(per_seed), **metrics)
        vs = {ref: {v: d for v, d in differences(boot_all, ref).items() if ref in study_refs(v)}
              for ref in STUDY_REFS if ref in point}
        table[task] = dict(stages=list(cols), metrics=list(names), variants=variants, vs=vs)
        if any(e["task"] == task for e in study.get("val", [])):
            table[task]["val"] = val_table([e for e in study["val"] if e["task"] == task])
    return table


def val_table(entries):
    """Validation L_act (each checkpoint's last val.json entry: the seed's held-out episodes, fixed noise) per
    variant and training seed, and each continuation's per-seed difference from its own baseline (same seed, same
    validation batches). `moved`: every seed's difference has the same sign and their mean exceeds the baseline's
    seed-to-seed sd (issue 15: a continuation must move the policy by more than seed noise)."""
    by = {}
    for e in entries:
        by.setdefault(e["variant"], {})[str(e["train_seed"])] = float(e["val_act"])
    base = by.get("baseline", {})
    out = dict(per_seed=by, baseline_seed_sd=seed_sd(list(base.values())), vs_baseline={})
    for v, seeds in by.items():
        d = [seeds[s] - base[s] for s in seeds if v != "baseline" and s in base]
        if d:
            mean, noise = float(np.mean(d)), out["baseline_seed_sd"]
            out["vs_baseline"][v] = dict(per_seed=d, mean=mean, min=min(d), max=max(d), moved=bool(
                noise is not None and (all(x > 0 for x in d) or all(x < 0 for x in d)) and abs(mean) > noise))
    return out


def metric_label(task, m):
    cols = study_columns(task)
    return {"target_id": LABEL[cols[0]], "grasp": "Grasp", "grasp_given_id": "Grasp | ID"}.get(
        m, f"Final ({LABEL[cols[2]]})")


def pts(x, sign=False):
    """0.1234 -> '12.3' (percentage points), '+12.3' with sign; None -> '–'."""
    return "–" if x is None else f"{100 * x:+.1f}" if sign else f"{100 * x:.1f}"


def verdict(v, ref, d, task, names):
    """One plain sentence per comparison: which differences are significant at the 95% level, and which way."""
    up = [metric_label(task, m) for m in names if d[m]["excludes_0"] and d[m]["diff"] > 0]
    down = [metric_label(task, m) for m in names if d[m]["excludes_0"] and d[m]["diff"] < 0]
    same = [metric_label(task, m) for m in names if not d[m]["excludes_0"]]
    parts = ([f"significantly higher {', '.join(up)}"] if up else []) + \
            ([f"significantly lower {', '.join(down)}"] if down else []) + \
            ([f"no significant difference in {', '.join(same)}"] if same else [])
    return f"- {v} vs {ref} ({task}, {d['seeds']} seeds, {d['trials']} trials): " + "; ".join(parts) + "."


def study_markdown(study, table):
    c = study.get("config", {})
    md = [STUDY_MARK + " (issue 16)", "", f"Command: `{study.get('command')}`  ", f"Commit: {study.get('commit')}  ",
          f"Date: {study.get('date')}  ", f"Machine: {study.get('machine_line') or study.get('machine')}", "",
          f"Training seeds {c.get('seeds')}, each variant's whole lineage re-run per seed from data generation on; "
          f"{c.get('trials')} evaluation trials per variant and seed, spread evenly over the evaluation "
          f"configurations, the same trial plan (eval.py --seed {c.get('eval_seed')}) for every variant and seed. "
          "Recompute every figure from study.json alone: `python eval.py report --study study.json`.", ""]
    iv = lambda ci: f"[{pts((ci or [None, None])[0])}, {pts((ci or [None, None])[1])}]"
    cell = lambda e: f"{pts(e['value'])}% W{iv(e['wilson95'])} B{iv(e['ci95_seeds'])}"
    spread = lambda e: " / ".join(map(pts, e["per_seed"])) + f"; {pts(e['seed_min'])}–{pts(e['seed_max'])}, " \
                                                           f"sd {pts(e['seed_sd'])}"
    dcell = lambda d: "–" if d["diff"] is None or d["ci95"] is None else \
        f"{pts(d['diff'], True)} [{pts(d['ci95'][0], True)}, {pts(d['ci95'][1], True)}] " + \
        ("significant" if d["excludes_0"] else "not significant")
    for task, t in table.items():
        names = t["metrics"]
        labels = [metric_label(task, m) for m in names]
        md += [f"## {task}", "", "Pooled over seeds, with Wilson 95% intervals (trials only) and the hierarchical "
               "bootstrap's 95% interval over seeds and trials (seeds, then trials within each seed; the plot's bars):",
               "", _table(["Variant", "Seeds", "Trials"] + labels,
                          [[v, str(len(e["seeds"])), str(e["trials"])] + [cell(e[m]) for m in names]
                           for v, e in t["variants"].items()]), "",
               "Seed to seed (each seed's value, %; then min–max and sd over seeds, percentage points):", "",
               _table(["Variant", "Seeds"] + labels, [[v, " / ".join(e["seeds"])] + [spread(e[m]) for m in names]
                                                      for v, e in t["variants"].items()]), ""]
        verdicts = []
        for ref, comp in t["vs"].items():
            paired = "paired: the same seeds' lineages on the same trials" if all(
                d.get("paired") for d in comp.values()) else "unpaired"
            md += [f"Difference vs {ref} (percentage points, hierarchical bootstrap 95% interval, {paired}; "
                   "significant = the interval excludes 0):", "",
                   _table(["Variant", "Seeds", "Trials"] + labels, [[v, str(d["seeds"]), str(d["trials"])] +
                                                                    [dcell(d[m]) for m in names]
                                                                    for v, d in comp.items()]), ""]
            verdicts += [verdict(v, ref, d, task, names) for v, d in comp.items()]
        md += ["Verdict:", ""] + verdicts + [""]
        if "val" in t:
            vt = t["val"]
            seeds = sorted({s for x in vt["per_seed"].values() for s in x}, key=int)
            f4 = lambda x: "–" if x is None else f"{x:.4f}"
            md += ["Validation L_act (Eq. 5; each checkpoint's last validation on its seed's held-out episodes, the "
                   "same batches and noise for every variant of a seed), and each continuation's difference from "
                   "its own baseline. Moved = every seed's difference has the same sign and the mean exceeds the "
                   f"baseline's seed-to-seed sd ({f4(vt['baseline_seed_sd'])}):", ""]
            rows = []
            for v, x in vt["per_seed"].items():
                d = vt["vs_baseline"].get(v)
                rows.append([v] + [f4(x.get(s)) for s in seeds] + (
                    [f"{d['mean']:+.4f} [{d['min']:+.4f}, {d['max']:+.4f}]", "yes" if d["moved"] else "no"]
                    if d else ["–", "–"]))
            md += [_table(["Variant"] + [f"seed {s}" for s in seeds] + ["vs baseline: mean [min, max]", "moved"],
                          rows), ""]
        md += [f"![Target ID and Grasp | ID per variant]({study.get('plot', 'study.png')})", ""]
    st = study.get("stages") or {}
    if st:
        wall, cpu = sum(s["seconds"] for s in st.values()), sum(s.get("cpu_seconds") or 0 for s in st.values())
        md += ["## Stage time", "", f"{len(st)} stages: {wall / 60:.1f} min wall (summed over stages), "
               f"{cpu / 60:.1f} min CPU; the per-stage seconds are in study.json.", ""]
    return "\n".join(md)


PLOT = dict(width=860, label=170, title=26, row=22, axis=22, margin=12)   # px of study_plot's layout


def study_plot_size(table):
    p = PLOT
    return p["width"], sum(p["title"] + p["axis"] + p["row"] * len(t["variants"]) + p["margin"] for t in table.values())


def study_plot(table, path):
    """PNG: per task and variant, Target ID and Grasp | ID (two panels, 0-100%): each seed's value (grey dots), the
    pooled value (black) and its 95% interval over seeds and trials (the hierarchical bootstrap, a bar)."""
    from PIL import Image, ImageDraw
    p = PLOT
    img = Image.new("RGB", study_plot_size(table), (255, 255, 255))
    draw = ImageDraw.Draw(img)
    pw = (p["width"] - p["label"] - 3 * p["margin"]) // 2                     # one panel's width
    y = 0
    for task, t in table.items():
        draw.text((4, y + 6), f"{task}: pooled (black) with its 95% interval over seeds and trials, seeds (grey)",
                  fill=(0, 0, 0))
        y += p["title"]
        x0s = [p["label"] + p["margin"] + i * (pw + p["margin"]) for i in range(2)]
        for x0, m in zip(x0s, ("target_id", "grasp_given_id")):
            draw.text((x0, y + 4), metric_label(task, m) + "  (0-100%, grid every 25%)", fill=(0, 0, 0))
            bottom = y + p["axis"] + p["row"] * len(t["variants"])
            for gx in (x0 + q * pw // 100 for q in range(0, 101, 25)):            # grid every 25%
                draw.line([(gx, y + p["axis"]), (gx, bottom)], fill=(220, 220, 220))
        y += p["axis"]
        for v, e in t["variants"].items():
            cy = y + p["row"] // 2
            draw.text((4, cy - 6), v, fill=(0, 0, 0))
            for x0, m in zip(x0s, ("target_id", "grasp_given_id")):
                X = lambda f: x0 + int(round(min(max(f, 0.0), 1.0) * pw))
                if e[m]["ci95_seeds"] is not None:
                    lo, hi = e[m]["ci95_seeds"]
                    draw.line([(X(lo), cy), (X(hi), cy)], fill=(40, 90, 200), width=3)
                    for b in (lo, hi):
                        draw.line([(X(b), cy - 5), (X(b), cy + 5)], fill=(40, 90, 200), width=2)
                for s in [s for s in e[m]["per_seed"] if s is not None]:
                    draw.ellipse([X(s) - 3, cy - 8, X(s) + 3, cy - 2], fill=(150, 150, 150))
                if e[m]["value"] is not None:
                    draw.rectangle([X(e[m]["value"]) - 3, cy - 3, X(e[m]["value"]) + 3, cy + 3], fill=(0, 0, 0))
            y += p["row"]
        y += p["margin"]
    write_png(img, path)


def write_study(study, folder, reps=2000):
    """study.md and study.png in `folder` from study["trials"]; returns the recomputed table."""
    from machinery.files import write_atomic
    table = study_table(study, reps)
    md = study_markdown(study, table)
    if not table:                            # a study stopped (--until) before its first evaluation finished
        md += "\nNo evaluation has finished yet: run the same command again to go on.\n"
    write_atomic(os.path.join(folder, "study.md"), md + "\n")
    if table:
        study_plot(table, os.path.join(folder, study.get("plot", "study.png")))
    return table


# ----------------------------------------------------------------------------------------------------------
# Writing outputs and refusing bad input (issue 14): one line on stderr, exit code 2, nothing written

def refuse(msg):
    print(msg, file=sys.stderr)
    raise SystemExit(2)


class OneLineParser(argparse.ArgumentParser):
    def error(self, message):      # argparse prints its usage too; a refusal is one line (exit code 2 either way)
        refuse(f"{self.prog}: {message} (--help lists the flags)")


def write_json_atomic(obj, path):
    """JSON through write_atomic, the project's one file writer (imported late: `report` needs no torch)."""
    from machinery.files import write_atomic
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    write_atomic(path, json.dumps(obj, indent=2) + "\n")


def write_png(img, path):
    """A PIL image as PNG through write_atomic (study_plot, filmstrip)."""
    from machinery.files import write_atomic
    buf = io.BytesIO()
    img.save(buf, format="PNG")
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    write_atomic(path, buf.getvalue())


def read_json(path):
    """The decoded JSON file, or None when it is not UTF-8 JSON."""
    try:
        with open(path, "rb") as f:
            return json.loads(f.read().decode("utf-8"))
    except (OSError, ValueError, RecursionError):
        return None


def is_summary(path):                # `report --json`: {model: {task: {n, totals, ...}}}
    d = read_json(path)
    return isinstance(d, dict) and bool(d) and all(
        isinstance(v, dict) and v and all(k in STAGES and isinstance(s, dict) and "totals" in s for k, s in v.items())
        for v in d.values())


def is_trial_log(path):              # a trial JSONL: empty, or more valid trial lines than bad ones
    trials, problems = read_trials([path])
    return os.path.getsize(path) == 0 or len(trials) > sum(p.endswith("skipped") for p in problems)


def is_png(path):
    with open(path, "rb") as f:
        return f.read(8) == b"\x89PNG\r\n\x1a\n"


def check_output(prog, flag, path, what, own, force=False, inputs=(), folder=False):
    """Refuse to write `path` when it is one of `inputs` (even with --force), a folder where a file is wanted (or the
    reverse), or holds something `own(path)` does not recognise as `what` (unless --force)."""
    if path is None:
        return
    if any(os.path.realpath(path) == os.path.realpath(i) for i in inputs if i):
        refuse(f"{prog}: {flag} {path} is also an input of this command; write the output to another path")
    if os.path.exists(path) and os.path.isdir(path) != folder:
        kinds = ("file", "folder") if folder else ("folder", "file")
        refuse(f"{prog}: {flag} {path} is a {kinds[0]}; give a {kinds[1]} path")
    if os.path.exists(path) and not force and not own(path):
        refuse(f"{prog}: {flag} {path} already holds something other than {what}; pass --force to replace it, "
               f"or choose another path (nothing was written)")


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

    def __init__(self, ckpt, device="cpu", seed=0):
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
        images = torch.zeros(B, 3, 3, S, S)                                   # (B, V, 3, S, S)
        images[:, 0] = preprocess_images(np.stack([o["primary"] for o in observations]), S)
        if self.use_wrist:
            images[:, 1] = preprocess_images(np.stack([o["wrist"] for o in observations]), S)
        proprio = np.stack([prepare_proprio(np.asarray(o["state_ee6d"], np.float32), self.stats)
                            for o in observations])
        ids = self.tokenizer.encode_batch([o["instruction"] for o in observations], max_len=self.max_len)
        batch = {"images": images, "image_mask": torch.tensor([[True, self.use_wrist, False]] * B),  # (B, V)
                 "input_ids": ids, "domain_id": torch.full((B,), self.domain_id, dtype=torch.long),
                 "proprio": torch.from_numpy(proprio).float()}
        return {k: v.to(self.device) for k, v in batch.items()}

    def act(self, worlds, observations):
        eps = self.torch.randn(len(observations), self.cfg.chunk, self.cfg.action_dim, generator=self.gen)
        a = self.policy.generate_actions(self.batch(observations), eps=eps.to(self.device))   # (B, C, 20)
        return a.float().cpu().numpy()


def make_policy(args):
    if getattr(args, "threads", None):
        import torch
        torch.set_num_threads(args.threads)        # tiny models: 1 thread is ~20x faster than 2 on a busy 2-core box
    stand_in = {"expert": ExpertPolicy, "rest": RestPolicy}.get(args.policy)
    return stand_in() if stand_in else CheckpointPolicy(args.ckpt, args.device, args.seed)


# ----------------------------------------------------------------------------------------------------------
# Closed-loop rollouts in the toy world (sim.py; its World drives robot.py's Controller over EmulatedSO101)

def trial_plan(task, trials=None, family="thesis"):
    """sim.eval_layouts(task, family) cycled, 4 per layout by default (§7.1): [(config, layout kwargs, trial number
    within config)]. family="train-colours": every training-colour pair (reproduce.py's learning check)."""
    import sim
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
    layouts: str = "thesis"      # sim.eval_layouts family: thesis | train-colours (multicolour learning check)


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
        w = sim.World(task, seed=s, image_size=rc.image_size, camera_jitter=rc.cam_jitter,
                      light=sim.Light(brightness=rc.light, colour_temp_k=rc.colour_temp))
        w.reset(config=plan[i][0], seed=s, **plan[i][1])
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
        rec.update(seed=int(s), steps=int(w.t), seconds=round(w.t / w.control_hz, 3), replan=int(rc.replan),
                   light=float(rc.light), colour_temp=float(rc.colour_temp), cam_jitter=float(rc.cam_jitter))
        ctl = getattr(w.arm, "ctl", None)                                      # sim.EmulatedArm's robot.Controller
        if ctl is not None:
            rec["ik_failures"] = int(ctl.stats["ik_failures"])
        records.append(rec)
    return records, frames


_WORKER = {}


def _worker_init(make, threads):
    import torch
    torch.set_num_threads(threads)
    _WORKER["policy"] = make()


def _worker_group(job):
    return run_group(*job[:1], _WORKER["policy"], *job[1:])


def rollout(task, policy, trials=None, seed=0, rc=None, model=None, on_group=None, progress=True, workers=1,
            make_policy_fn=None, **overrides):
    """`trials` episodes (trial_plan) in lockstep groups of rc.batch worlds, here or over `workers` processes (each
    builds its policy with make_policy_fn). Keyword overrides set RolloutConfig fields; on_group(records) runs as
    each group ends. Returns (records in trial order, filmstrip frames)."""
    from tqdm import tqdm
    rc = replace(rc or RolloutConfig(), **overrides)
    plan = trial_plan(task, trials, rc.layouts)
    model = model or policy.name
    groups = [list(range(g, min(g + rc.batch, len(plan)))) for g in range(0, len(plan), rc.batch)]
    records, frames, pool = [], {}, None
    if workers > 1:
        import multiprocessing as mp
        import torch
        ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
        pool = ctx.Pool(workers, _worker_init, (make_policy_fn, torch.get_num_threads()))
        results = pool.imap(_worker_group, [(task, plan, g, seed, rc, model) for g in groups])
    else:
        results = (run_group(task, policy, plan, g, seed, rc, model) for g in groups)
    try:
        with tqdm(total=len(plan), desc=f"{model} {task}", unit="trial", file=sys.stderr, disable=not progress) as bar:
            for recs, fr in results:                                           # groups finish in trial order
                frames.update(fr)
                records += recs
                if on_group is not None:
                    on_group(recs)                                             # written as soon as its group ends
                bar.update(len(recs))
    finally:
        if pool is not None:
            pool.close()
            pool.join()
    return records, frames


def filmstrip(frames, records, path, columns=8):
    """PNG: one row per filmed trial, `columns` frames evenly spread over its episode, captioned with the
    trial's configuration and stage scores."""
    from PIL import Image, ImageDraw
    rows = sorted(frames)
    if not rows:
        return
    h, w = frames[rows[0]][0][1].shape[:2]
    cap, columns = 12, min(columns, max(len(frames[i]) for i in rows))
    sheet = Image.new("RGB", (columns * w, len(rows) * (h + cap)), (255, 255, 255))
    draw = ImageDraw.Draw(sheet)
    for r, i in enumerate(rows):
        fr = frames[i]
        pick = np.unique(np.linspace(0, len(fr) - 1, min(columns, len(fr))).round().astype(int))
        for c, k in enumerate(pick):
            sheet.paste(Image.fromarray(fr[k][1]), (c * w, r * (h + cap) + cap))
        rec = records[i]
        stages = " ".join(f"{s}={num(rec[s])}" for s in STAGES[rec["task"]])
        draw.text((2, r * (h + cap)), f"{rec['config']} #{rec['trial']}: {stages}", fill=(0, 0, 0))
    write_png(sheet, path)


def sweep_points(args, base):
    """[(light, jitter, model name, filmstrip path)] of `eval.py sim`: one model row per sweep point."""
    pts = [(l, j) for l in args.light for j in args.cam_jitter]
    root, ext = os.path.splitext(args.filmstrip or "")
    return [(l, j, base if len(pts) == 1 else f"{base} light={l:g} jitter={j:g}",
             args.filmstrip and (args.filmstrip if len(pts) == 1 else f"{root}_l{l:g}_j{j:g}{ext}")) for l, j in pts]


def cmd_sim(args):
    """Closed-loop trials, written as each lockstep group ends (the whole --out file rewritten atomically, so an
    interrupted run keeps every finished group and never leaves a torn line)."""
    check_args(args)                                          # every flag and output path, before any work
    policy = make_policy(args)
    chunk = policy.cfg.chunk if hasattr(policy, "cfg") else 30                 # the stand-ins plan 30 actions
    if args.replan > chunk:
        refuse(f"eval.py sim: --replan {args.replan} exceeds the policy's chunk of {chunk} actions")
    from machinery.files import write_atomic
    old = b""
    if args.append and os.path.exists(args.out):
        with open(args.out, "rb") as f:
            old = f.read()
        old += b"\n" if old and not old.endswith(b"\n") else b""               # a torn last line stays on its own
    lines, all_records = [], []

    def write(recs):                                                           # one line per finished trial
        for rec in recs:
            if args.policy == "ckpt":                                          # check_args: --ckpt is given
                rec["ckpt"] = os.path.abspath(args.ckpt)
            lines.append(json.dumps(rec) + "\n")
        write_atomic(args.out, old + "".join(lines).encode("utf-8"))
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    for light, jit, name, film in sweep_points(args, args.name or policy.name):
        rc = RolloutConfig(replan=args.replan, image_size=args.image_size or getattr(policy, "render_size", 64),
                           light=light, colour_temp=args.colour_temp, cam_jitter=jit, time_limit=args.time_limit,
                           batch=args.batch, film=args.film_trials if film else 0, layouts=args.layouts)
        recs, frames = rollout(args.task, policy, args.trials, args.seed, rc, name, write, workers=args.workers,
                               make_policy_fn=functools.partial(make_policy, args))
        all_records += recs
        if film:
            filmstrip(frames, recs, film)
            print(f"eval.py: filmstrip written to {film}", file=sys.stderr)
    print(f"eval.py: {len(all_records)} trial(s) {'appended to' if old else 'written to'} {args.out}", file=sys.stderr)
    names = {r["model"] for r in all_records}
    summary = summarise([t for t in read_trials([args.out])[0] if t["model"] in names and t["task"] == args.task])
    print(render_markdown(summary))
    if args.json:
        write_json_atomic(summary, args.json)
    return summary, all_records


# ----------------------------------------------------------------------------------------------------------
# The real arm: cameras, the same loop through robot.py's Controller, operator scoring into the same JSONL

class FakeCamera:
    """Deterministic test pattern (moving gradient + frame counter bar) for --dry-run without cameras."""

    def __init__(self, name, height=480, width=640):
        self.name, self.h, self.w, self.k = name, height, width, 0

    def read(self):
        self.k += 1
        y, x = np.mgrid[0:self.h, 0:self.w]
        img = np.stack([(x + 7 * self.k) % 256, (y + 3 * self.k) % 256, np.full_like(x, 40 * len(self.name) % 256)], -1)
        img[: self.h // 20, : (self.k * 13) % self.w] = 255
        return img.astype(np.uint8)                                         # (H, W, 3)

    def close(self):
        pass


class V4L2Camera:
    """A V4L2 device through PyAV (optional extra). A thread keeps decoding so read() returns the newest frame,
    not one that waited in the driver's queue while the arm moved."""

    def __init__(self, device, width=640, height=480, fps=30):
        import threading
        try:
            import av
        except ImportError:
            refuse("eval.py robot: camera capture needs PyAV: pip install av (requirements-extras.txt), "
                   "or pass --cameras primary=fake wrist=fake for a dry run")
        try:
            self.container = av.open(device, format="v4l2",
                                     options={"video_size": f"{width}x{height}", "framerate": str(fps)})
        except Exception as e:  # av raises its own error classes per platform
            refuse(f"eval.py robot: cannot open camera {device!r} ({e}); check `v4l2-ctl --list-devices`")
        self.latest, self.stop, self.err, self.ready = None, False, None, threading.Event()
        threading.Thread(target=self._loop, daemon=True).start()

    def _loop(self):
        try:
            for frame in self.container.decode(video=0):
                self.latest = frame.to_ndarray(format="rgb24")      # a new array per frame: swapped, never mutated
                self.ready.set()
                if self.stop:
                    break
        except Exception as e:                  # reported by read(): a camera lost mid-trial must not hang it
            self.err = e
            self.ready.set()

    def read(self, timeout_s=2.0):
        if not self.ready.wait(timeout_s) or self.latest is None:
            raise RuntimeError(f"camera gave no frame in {timeout_s} s ({self.err})")
        return self.latest.copy()

    def close(self):
        self.stop = True
        self.container.close()


def camera_specs(specs):
    """['primary=/dev/video0', 'wrist=fake'] -> {'primary': '/dev/video0', 'wrist': 'fake'}; refuses bad entries."""
    out = dict(s.partition("=")[::2] for s in specs)
    bad = [s for s in specs if s.partition("=")[0] not in ("primary", "wrist") or not s.partition("=")[2]]
    if bad or "primary" not in out:
        refuse(f"eval.py robot: --cameras {' '.join(specs)}: give primary=DEVICE (the frontal view, slot 1 of X-VLA) "
               f"and optionally wrist=DEVICE, DEVICE a /dev/videoN path or 'fake'")
    return out


def open_cameras(specs):
    """['primary=/dev/video0', 'wrist=/dev/video2' | 'wrist=fake'] -> {'primary': cam, 'wrist': cam}."""
    cams = {n: FakeCamera(n) if src == "fake" else V4L2Camera(src) for n, src in camera_specs(specs).items()}
    cams.setdefault("wrist", FakeCamera("wrist-missing"))
    return cams


def upsample_chunk(chunk, factor):
    """(C, 20) poses at the data rate -> (C*factor, 20) at the control rate: xyz and rot6d linear from the current
    target to the next (ee6d_to_pose re-orthonormalises rot6d), gripper held. The thesis runs the arm smoothly with
    an EMA (§9); ticking 4x per 7.5 Hz action keeps each servo step small."""
    chunk = np.asarray(chunk, dtype=np.float64)
    nxt = np.concatenate([chunk[1:], chunk[-1:]])
    s = (np.arange(factor) / factor)[None, :, None]                           # (1, f, 1)
    out = chunk[:, None] + s * (nxt - chunk)[:, None]                         # (C, f, 20)
    out[..., [9, 19]] = chunk[:, None, [9, 19]]                               # grippers held, not interpolated
    return out.reshape(-1, chunk.shape[1])


def ask(input_fn, prompt, allowed):
    """Operator prompt until the answer is one of `allowed` (strings); 'q' quits (torque goes off)."""
    while True:
        a = input_fn(prompt).strip().lower()
        if a in allowed:
            return a
        if a == "q":
            raise KeyboardInterrupt
        print(f"  please answer one of {', '.join(allowed)} (q quits)")


def score_prompt(task, input_fn):
    """One operator answer per stage (§7.1 criteria) -> {stage: value}."""
    hints = {"grasp": "1 = within 2 cm of the target corner, 0.5 = 2-5 cm, 0 = elsewhere / no grasp",
             "fold": "1 = corners within 2 cm, 0.5 = 2-5 cm, 0 = otherwise",
             "wrong_cube": "1 = it approached the non-commanded cube"}
    out = {}
    for s in STAGES[task]:
        allowed = ("0", "0.5", "1") if (task, s) in PARTIAL else ("0", "1")
        a = ask(input_fn, f"  {LABEL[s]} [{'/'.join(allowed)}]{' (' + hints[s] + ')' if s in hints else ''}: ", allowed)
        out[s] = float(a) if (task, s) in PARTIAL else int(a)
    return out


def cmd_robot(args, input_fn=input, print_fn=print):
    """Trials on the arm: the operator sets each scene up, the policy runs closed loop for the time limit (Ctrl-C
    ends a trial early), the operator scores each stage on the scene as it was left (the arm holds its pose), the
    arm drives back to its start pose, the record is appended at once; torque goes off on every exit (robot.SO101).
    --dry-run: the bus is read-only (robot.SO101 dry_run); it reports the register writes a real run would make,
    prints every goal and sends nothing that changes a servo (no EEPROM write, no Goal_Position, no torque change)."""
    import robot
    import sim
    check_args(args)
    policy = make_policy(args)
    emu = robot.EmulatedSO101() if args.port == "emulated" else None
    try:
        cal = robot.DEFAULT_CALIBRATION if emu is not None else robot.load_calibration(args.calibration)
    except robot.CalibrationError as e:
        refuse(f"eval.py robot: {e}")
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    cams = open_cameras(args.cameras)
    hz = float(args.control_hz)
    factor = max(1, int(round(hz / 7.5)))                                      # data rate 7.5 Hz (§7.2)
    limit = args.time_limit or sim.EPISODE_SECONDS[args.task]
    advance = emu.advance if emu is not None else None                         # emulator: simulated clock
    written = 0
    try:                                      # the arm session; SO101's exit switches torque off on any path
        with robot.SO101(robot.FeetechBus(args.port if emu is None else emu), cal, dry_run=args.dry_run) as arm:
            writes = arm.connect()
            if args.dry_run:                                                       # report; the bus is read-only
                for sid, name, reg, now, want in writes:
                    print_fn(f"  dry run: a real run would write servo {sid} ({name}) {reg} {now} -> {want}")
                print_fn(f"  dry run: {len(writes)} register write(s) differ" if writes else
                         "  dry run: the servos' registers already match the calibration and configuration")
                send = arm.write_goal_raw                                          # clamps only, sends nothing

                def dry_write(raw):
                    raw = send(raw)
                    print_fn(f"    dry-run goal raw {raw.tolist()} (ids 1-6: {', '.join(robot.MOTOR_NAMES)})")
                    return raw
                arm.write_goal_raw = dry_write
            ctl = robot.Controller(arm, robot.ControlConfig(fps=hz))
            with open(args.out, "a", encoding="utf-8") as f:
                try:
                    for cfg, kw, k in trial_plan(args.task, args.trials):
                        instruction = sim.INSTRUCTIONS[args.task].format(color=kw.get("commanded", "orange"))
                        where = (f"{kw['commanded']} cube on the {kw['side']} (image left = robot's right), "
                                 f"{kw['distractor']} cube on the other side" if "commanded" in kw else f"layout {cfg}")
                        if ask(input_fn, f"trial {k} of config {cfg}: set up {where}; ENTER = run, s = skip: ",
                               ("", "s")) == "s":
                            continue
                        ctl.reset()
                        start = ctl.observe()["ee6d"]
                        t_run, steps = 0.0, 0
                        try:
                            while t_run < limit:
                                state = np.concatenate([ctl.observe()["ee6d"], np.zeros(10)]).astype(np.float32)
                                obs = dict(primary=cams["primary"].read(), wrist=cams["wrist"].read(), state_ee6d=state,
                                           instruction=instruction)
                                chunk = policy.act([None], [obs])[0][:args.replan]                     # (k, 20)
                                ticks = upsample_chunk(chunk, factor)[:max(1, int(round((limit - t_run) * hz)))]
                                res = ctl.run_chunk(ticks[:, :10], advance=advance)
                                t_run += len(res) / hz
                                steps += -(-len(res) // factor)
                        except KeyboardInterrupt:
                            print_fn("  trial stopped by the operator")
                        rec = dict(model=args.name or policy.name, task=args.task, config=cfg, trial=int(k),
                                   **{key: kw[key] for key in ("commanded", "distractor", "side") if key in kw})
                        try:                                          # the arm holds the final scene while it is scored
                            rec.update(score_prompt(args.task, input_fn))
                        finally:                                  # then (also on q) back to the start pose, torque on
                            home = np.repeat(start[None], max(1, int(args.home_seconds * hz)), 0)
                            ctl.run_chunk(home, advance=advance)
                        rec.update(robot=True, dry_run=bool(args.dry_run), seconds=round(t_run, 2), steps=steps,
                                   replan=int(args.replan), controller=dict(ctl.stats))
                        f.write(json.dumps(rec) + "\n")
                        f.flush()
                        written += 1
                except (KeyboardInterrupt, EOFError) as e:
                    print_fn(("operator input ended" if isinstance(e, EOFError) else "stopped by the operator") +
                             "; torque goes off, the trials scored so far are kept")
    except (robot.BusError, robot.SafetyStop) as e:                           # one line, not a traceback
        refuse(f"eval.py robot: the arm stopped ({e}); {written} trial(s) appended to {args.out}")
    finally:
        for c in cams.values():
            c.close()
    print_fn(f"{written} trial(s) appended to {args.out}")
    return args.out, emu


# ----------------------------------------------------------------------------------------------------------
# Offline: validation losses on held-out episodes (Tables 2, 11, 12)

def cmd_offline(args):
    """Position / orientation / gripper (+ guidance, with decoders) losses of a checkpoint on held-out episodes with
    its own normalisation statistics and fixed flow-matching noise (policy.evaluate, as train.py validates)."""
    import torch
    from data import DataConfig, TrainView, open_dataset
    from policy import load_policy, evaluate, Teachers, oracle_classes
    from torch.utils.data import DataLoader
    check_args(args)
    torch.set_num_threads(args.threads)
    policy, config = load_policy(args.ckpt, args.device)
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
    dcfg = DataConfig(image_size=mcfg.image_size, chunk=mcfg.chunk, max_len=int(conf.get("max_len", 50)), **own)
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
    print(_table(["Checkpoint", "Episodes", "Samples"] + [c[1] for c in cols],
                 [[os.path.basename(os.path.normpath(args.ckpt)), str(len(episodes)), str(res["samples"])] +
                  [f"{res[k]:.3f}" for k, _ in cols]]))
    if args.json:
        write_json_atomic(res, args.json)
    return res


# ----------------------------------------------------------------------------------------------------------
# CLI

def cmd_report(args):
    check_args(args)
    if args.study:                                  # issue 16: every figure again from study.json alone
        study = read_json(args.study)
        table = write_study(study, os.path.dirname(os.path.abspath(args.study)))
        with open(os.path.join(os.path.dirname(os.path.abspath(args.study)), "study.md"), encoding="utf-8") as f:
            print(f.read(), end="")
        same = json.loads(json.dumps(table)) == study.get("table")
        print(f"eval.py: study.md and {study.get('plot', 'study.png')} rebuilt beside {args.study}; the recomputed "
              f"table {'equals' if same else 'DIFFERS FROM'} the one stored in it", file=sys.stderr)
        return table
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
    print(render_markdown(summary))
    if args.json:
        write_json_atomic(summary, args.json)
        warn(f"summary written to {args.json}")
    return summary


RANGES = {  # flag -> (lowest, highest) accepted; NaN fails both comparisons
    "trials": (1, math.inf), "replan": (1, math.inf), "batch": (1, math.inf), "workers": (1, 256),
    "film_trials": (1, math.inf), "threads": (1, 1024), "batch_size": (1, math.inf), "max_batches": (1, math.inf),
    "image_size": (16, 2048),                                       # sim.World renders at least 16 px
    "seed": (0, 2 ** 32 - 1),                                       # world seeds are seed * 100003 + trial >= 0
    "time_limit": (0.1, 3600.0), "home_seconds": (0.0, 600.0), "control_hz": (7.5, 1000.0),   # >= the data rate
    "light": (0.01, 100.0), "cam_jitter": (0.0, 0.5), "colour_temp": (1000.0, 40000.0)}


def check_args(args):
    """Every value-taking flag of every subcommand, before any work (issue 14): one line and exit code 2 on a bad
    one. Also fills in the default --out of sim/robot, so the output checks see the path that will be written."""
    p = f"eval.py {args.cmd}"
    for k, (lo, hi) in RANGES.items() if args.cmd != "report" else ():
        v = getattr(args, k, None)
        for x in (v if isinstance(v, list) else [] if v is None else [v]):
            if not lo <= x <= hi:
                refuse(f"{p}: --{k.replace('_', '-')} {x} is out of range; give a number "
                       + (f"of at least {lo:g}" if hi == math.inf else f"from {lo:g} to {hi:g}"))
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
            check_output(p, "--study", os.path.join(folder, "study.md"), "a study table",
                         lambda q: open(q, encoding="utf-8", errors="replace").read(40).startswith(STUDY_MARK), force)
            check_output(p, "--study", os.path.join(folder, d.get("plot", "study.png")), "a PNG image", is_png, force)
        for t in args.trials:
            if not os.path.isfile(t):
                refuse(f"{p}: trial file {t!r} does not exist; pass the JSONL written by 'eval.py sim' or 'robot'")
        check_output(p, "--json", args.json, "an eval.py summary", is_summary, force, args.trials)
    if args.cmd in ("sim", "robot"):
        if args.cmd == "sim" and args.layouts != "thesis" and args.task != "pickplace-multicolor":
            refuse(f"{p}: --layouts {args.layouts} is for pickplace-multicolor, not {args.task}")
        if args.cmd == "robot":
            camera_specs(args.cameras)
            if args.port != "emulated" and args.port.startswith("/dev/") and not os.path.exists(args.port):
                refuse(f"{p}: --port {args.port} does not exist; is the arm plugged in (ls /dev/ttyACM* /dev/ttyUSB*)?")
            if args.port != "emulated" and not args.calibration:
                refuse(f"{p}: a real arm needs --calibration FILE (python robot.py calibrate writes one).")
        name = args.name or (args.policy if args.policy != "ckpt" else os.path.basename(os.path.normpath(args.ckpt)))
        suffix = "_robot" if args.cmd == "robot" else ""
        args.out = args.out or os.path.join("runs", "eval", f"{name}_{args.task}{suffix}.jsonl")
        check_output(p, "--out", args.out, "a trial log", is_trial_log, force, [args.ckpt])
        if args.cmd == "sim" and os.path.exists(args.out) and not (args.append or force):
            refuse(f"{p}: {args.out} exists; pass --append to add to it, --force to replace it, or --out another file")
    if args.cmd == "sim":
        check_output(p, "--json", args.json, "an eval.py summary", is_summary, force, [args.ckpt, args.out])
        for *_, film in sweep_points(args, "x"):
            check_output(p, "--filmstrip", film, "a PNG image", is_png, force, [args.ckpt, args.out, args.json])
    if args.cmd == "offline":
        check_output(p, "--json", args.json, "eval.py offline numbers",
                     lambda q: "position_loss" in (read_json(q) or {}), force, [args.ckpt, args.data])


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
    s.add_argument("--layouts", default="thesis", choices=("thesis", "train-colours"),
                   help="thesis: §7.1's layouts; train-colours: every pair of the multicolour training colours on "
                        "both sides (the thesis's pairs never command black)")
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
    r.add_argument("--port", required=True, help="serial device (/dev/ttyACM0...) or 'emulated' (robot.EmulatedSO101)")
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
    main()
