"""Machinery, not the thesis: the seed-and-trial study's statistics and report. study.json (reproduce.py --study
writes it) -> the study table, study.md and study.png; `eval.py report --study` rebuilds them from it alone.

The thesis gives no intervals over training seeds (a departure, see eval.py's docstring). Two kinds of interval sit
beside each other, and a difference is called significant only where BOTH exclude 0:
  * hierarchical_bootstrap resamples seeds, then trials within each seed (percentile intervals; paired across
    variants when they share seeds and trials, as the study's do; 10,000 replicates by default);
  * seed_t_interval: a paired Student t interval over the per-seed differences (k seeds, k - 1 degrees of freedom).
    With 3 seeds a percentile bootstrap has few distinct seed resamples and over-calls a seed-dependent zero effect
    (simulated: 14-19 % of the time instead of 5 %); the t interval does not, at the price of width.
Each comparison also carries its minimum detectable effect at 80 % power (mde80, from the seed-level spread), and
each task the design effect of its evaluation layouts (trials within one layout are correlated, so 100 trials on 4
layouts carry far fewer independent outcomes). claims_table turns the comparisons into verdicts on the thesis's
claims under one rule (CLAIM_RULE). The tasks' stages come from eval.py as a TaskSpec (machinery/trial_log.py).
"""
import json
import math
import os
import re
import sys
from typing import NamedTuple

import numpy as np

from machinery.cli import read_json, write_png
from machinery.tables import LABEL, markdown_table
from machinery.trial_log import validate_trial


def study_columns(task, spec):
    """The stages the seed study compares: identification (each task's first stage: Target ID, approach, ...), grasp
    and the final stage (the multicolour task's is its grasp: wrong cube is an error count)."""
    stages = spec.stages[task]
    if "grasp" not in stages:
        raise ValueError(f"{task} has no grasp stage (its stages: {', '.join(stages)}); the seed study "
                         "compares Target ID, grasp, Grasp | ID and the final stage")
    return stages[0], "grasp", "grasp" if task == "pickplace-multicolor" else stages[-1]


class Bootstrap(NamedTuple):
    """hierarchical_bootstrap's result, per variant (`model`)."""
    names: tuple        # metric names: target_id, grasp, grasp_given_id, final_<stage>
    point: dict         # variant -> point values (4,)
    boot: dict          # variant -> replicates (reps, 4)
    sizes: dict         # variant -> [trials per seed]
    paired: bool        # one draw served every variant
    per_seed: dict      # variant -> {seed: point values (4,)}


def hierarchical_bootstrap(trials, spec, seed_key="train_seed", reps=10_000, rng_seed=0):
    """Per replicate and per variant (`model`): draw training seeds (`seed_key`) with replacement, then the layouts
    of each drawn seed with replacement (a record's `cluster`, else every trial its own layout), pool their trials
    and recompute Target ID, grasp, Grasp | ID and the final stage (ratios of totals). `trials`: validated records
    of ONE task. Paired when every variant has the same seeds and, per seed, the same trials (config and number, as
    in the study): one draw serves every variant, so the spread they share cancels in a difference, as in a paired
    test; otherwise each variant is drawn on its own.
    Returns a Bootstrap."""
    if len({t["task"] for t in trials}) > 1:
        raise ValueError("bootstrap_vs_control compares one task at a time")
    cols = study_columns(trials[0]["task"], spec)
    rows, clusters = {}, {}                                     # variant -> seed -> {trial: scores (3,) / layout}
    for t in trials:
        key = (str(t.get("config")), str(t.get("trial")))      # a trial: its configuration and number within it
        if key in rows.setdefault(t["model"], {}).setdefault(t.get(seed_key), {}):
            raise ValueError(f"{t['model']}: trial {key[1]} of config {key[0]} appears twice for {seed_key} "
                             f"{t.get(seed_key)}")
        rows[t["model"]][t.get(seed_key)][key] = [t[c] for c in cols]
        clusters.setdefault(t["model"], {}).setdefault(t.get(seed_key), {})[key] = str(t.get("cluster", key))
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

    def layouts(v):             # per seed (in `order`), the trial indices of each layout, layouts in trial order
        out = []
        for k in order[v]:
            by = {}
            for j, tr in enumerate(sorted(rows[v][k])):
                by.setdefault(clusters[v][k][tr], []).append(j)
            out.append([np.asarray(g) for g in by.values()])
        return out
    groups = {v: layouts(v) for v in rows}

    def draw(g):                # per seed's layouts -> [(seed index, trial indices)]; one trial per layout: as trials
        return [(i, np.concatenate([g[i][c] for c in rng.integers(0, len(g[i]), len(g[i]))]))
                for i in rng.integers(0, len(g), len(g))]

    def replicate(seeds, d):
        return metrics(np.concatenate([seeds[i][j] for i, j in d]))

    if paired:                                                  # one draw of seeds, then layouts, for all variants
        draws = [draw(next(iter(groups.values()))) for _ in range(reps)]
        boot = {v: np.array([replicate(s, d) for d in draws]) for v, s in data.items()}
    else:
        boot = {v: np.array([replicate(s, draw(groups[v])) for _ in range(reps)]) for v, s in data.items()}
    return Bootstrap(names=("target_id", "grasp", "grasp_given_id", "final_" + cols[2]),
                     point={v: metrics(np.concatenate(s)) for v, s in data.items()},
                     boot=boot,
                     sizes={v: list(map(len, s)) for v, s in data.items()},
                     paired=paired,
                     per_seed={v: {str(k): metrics(x) for k, x in zip(order[v], s)} for v, s in data.items()})

# ---- seed-level inference: Student t from the incomplete beta function (numpy has no t quantile) ------------

def _betacf(a, b, x):
    """Continued fraction of the regularised incomplete beta function (modified Lentz; Numerical Recipes §6.4)."""
    tiny = 1e-300
    c = 1.0
    d = 1.0 - (a + b) * x / (a + 1.0)
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 300):
        for aa in (m * (b - m) * x / ((a + 2 * m - 1) * (a + 2 * m)),
                   -(a + m) * (a + b + m) * x / ((a + 2 * m) * (a + 2 * m + 1))):
            d = 1.0 + aa * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + aa / c
            c = c if abs(c) > tiny else tiny
            h *= d * c
        if abs(d * c - 1.0) < 1e-15:
            break
    return h


def t_cdf(x, df):
    """P(T <= x) for Student's t with df degrees of freedom: P(|T| > |x|) = I_{df/(df+x^2)}(df/2, 1/2)."""
    if x == 0:
        return 0.5
    a, b, z = df / 2.0, 0.5, df / (df + x * x)
    front = math.exp(math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b) + a * math.log(z) + b * math.log1p(-z))
    if z < (a + 1.0) / (a + b + 2.0):
        two_tail = front * _betacf(a, b, z) / a
    else:
        two_tail = 1.0 - front * _betacf(b, a, 1.0 - z) / b
    return 1.0 - two_tail / 2.0 if x > 0 else two_tail / 2.0


def t_quantile(p, df):
    """The p quantile (0.5 < p < 1) of Student's t, by bisection on t_cdf (t_quantile(0.975, 2) = 4.303)."""
    lo, hi = 0.0, 1e6
    for _ in range(200):
        mid = (lo + hi) / 2.0
        if t_cdf(mid, df) < p:
            lo = mid
        else:
            hi = mid
    return (lo + hi) / 2.0


def seed_t_interval(diffs):
    """Per-seed paired differences (k,) -> (mean, 95% Student t interval, mde80), or (mean, None, None) with fewer
    than 2 seeds. mde80: the smallest true mean difference this test detects with 80 % power at the 5 % level,
    (t_0.975 + t_0.80; k - 1) * sd / sqrt(k) -- the usual approximation to the noncentral t, from the observed sd."""
    d = np.asarray([x for x in diffs if x is not None and np.isfinite(x)], float)
    if len(d) == 0:
        return None, None, None
    mean = float(d.mean())
    if len(d) < 2:
        return mean, None, None
    se = float(d.std(ddof=1)) / math.sqrt(len(d))
    half = t_quantile(0.975, len(d) - 1) * se
    return mean, [mean - half, mean + half], (t_quantile(0.975, len(d) - 1) + t_quantile(0.80, len(d) - 1)) * se


def layout_design_effect(recs, stage):
    """Trials within one evaluation layout are correlated. One-way ANOVA intra-class correlation of `stage` over
    the layouts within each variant x seed cell, pooled over cells; design effect 1 + (m - 1) * ICC (m trials per
    layout); effective trials = trials / design effect. Also counts the cells that score 0 or 100 %. A layout is
    the record's `cluster` (the layout it recorded) where it has one, else its `config`."""
    cells = {}
    for r in recs:
        key = str(r.get("cluster", r["config"]))
        cells.setdefault((r["model"], str(r.get("train_seed"))), {}).setdefault(key, []).append(r[stage])
    msb = msw = dfb = dfw = 0.0
    sizes, extreme, total = [], 0, 0
    for by_layout in cells.values():
        groups = [np.asarray(g, float) for g in by_layout.values()]
        if len(groups) < 2:
            continue
        grand = np.concatenate(groups).mean()
        msb += sum(len(g) * (g.mean() - grand) ** 2 for g in groups)
        msw += sum(((g - g.mean()) ** 2).sum() for g in groups)
        dfb += len(groups) - 1
        dfw += sum(len(g) - 1 for g in groups)
        sizes += [len(g) for g in groups]
        extreme += sum(g.mean() in (0.0, 1.0) for g in groups)
        total += len(groups)
    if not sizes:
        return None
    m, icc, deff = 1.0, None, 1.0                   # one trial per layout (sampled layouts): no clustering at all
    if dfw > 0:
        m = float(np.mean(sizes))
        between, within = msb / dfb, msw / dfw
        icc = (between - within) / (between + (m - 1) * within) if between + (m - 1) * within > 0 else 0.0
        icc = max(icc, 0.0)
        deff = 1.0 + (m - 1.0) * icc
    per_cell = float(np.mean([sum(len(g) for g in c.values()) for c in cells.values()]))
    return dict(stage=stage, layouts=len({k for c in cells.values() for k in c}), trials_per_layout=m, icc=icc,
                design_effect=deff, trials_per_cell=per_cell, effective_trials_per_cell=per_cell / deff,
                extreme_cells=extreme, cells=total)

def percentile_ci(x):
    """95% percentile interval of bootstrap replicates (reps, k) per column; None where no replicate is defined
    (Grasp | ID of a variant that never identified the target)."""
    ok = ~np.isnan(x).all(0)
    lo, hi = (np.nanpercentile(x[:, ok], q, axis=0) for q in (2.5, 97.5))
    it = iter(zip(lo.tolist(), hi.tolist()))
    return [list(next(it)) if o else None for o in ok]


def bootstrap_vs_control(trials, control, spec, seed_key="train_seed", reps=10_000, rng_seed=0):
    """Each variant's difference from `control` in Target ID, grasp, Grasp | ID and the final stage, with a 95%
    interval from hierarchical_bootstrap (trial-only for one seed: `seeds` says so; None where undefined).
    Returns {variant: {"seeds": k, "trials": n, metric: {"diff", "ci95", "excludes_0"}}}."""
    return differences(hierarchical_bootstrap(trials, spec, seed_key, reps, rng_seed), control)


def differences(bootstrap, control):
    """A Bootstrap -> bootstrap_vs_control's {variant: ...} against `control` (one bootstrap serves every
    reference: the study compares with control and control4k from the same replicates). Per metric: `diff` (pooled
    point difference), `ci95` (bootstrap) and `excludes_0` (it excludes 0), `seed_mean` / `t95` / `mde80`
    (seed_t_interval over the seeds both variants have), and `significant`: both intervals exclude 0."""
    point, boot, sizes = bootstrap.point, bootstrap.boot, bootstrap.sizes
    if control not in point:
        raise ValueError(f"control {control!r} has no trials; variants are {', '.join(point)}")
    fin = lambda x: float(x) if np.isfinite(x) else None
    out = {}
    for v in [v for v in point if v != control]:
        cis = percentile_ci(boot[v] - boot[control])                                    # (reps, 4) differences
        seeds = [s for s in bootstrap.per_seed[v] if s in bootstrap.per_seed[control]]
        out[v] = dict(seeds=len(sizes[v]), trials=sum(sizes[v]), paired=bootstrap.paired)
        for j, (m, ci) in enumerate(zip(bootstrap.names, cis)):
            per_seed = [bootstrap.per_seed[v][s][j] - bootstrap.per_seed[control][s][j] for s in seeds]
            mean, t95, mde = seed_t_interval(per_seed)
            boot_out = bool(ci is not None and (ci[0] > 0 or ci[1] < 0))
            t_out = bool(t95 is not None and (t95[0] > 0 or t95[1] < 0))
            out[v][m] = dict(diff=fin(point[v][j] - point[control][j]), ci95=ci, excludes_0=boot_out,
                             seed_mean=mean, t95=t95, mde80=mde, significant=boot_out and t_out)
    return out


# ----------------------------------------------------------------------------------------------------------
# study.json -> table, study.md, study.png

STUDY_MARK = "# Seed-and-trial study"
STUDY_REFS = ("control", "control4k", "baseline")   # +3K: implicit's compute-matched reference; +4K: the explicit
#   stage's; baseline: does a continuation move the policy at all (by more than seed noise)?


POSITIVE, NEGATIVE = "positive-", "negative-"   # controls: privileged guidance (the answer) / shuffled guidance
STEERED = "-steered"      # a positive control evaluated with G toward another corner (eval.py sim --steer)


def study_refs(variant):
    """The references a study variant is compared with (study.json's `compared_with`, study.md's tables): control
    for every variant, control4k for the explicit ones, baseline for every continuation; never itself. A steered
    evaluation only with its own unsteered checkpoint (the steering check)."""
    if variant.endswith(STEERED):
        return [variant[:-len(STEERED)]]
    fused = variant.startswith(("explicit-", POSITIVE, NEGATIVE))     # trained as the explicit stage is
    return [r for r in STUDY_REFS if r != variant and (r != "control4k" or fused)]


def study_records(study, spec):
    """{task: validated trial records} of a study.json: `model` is the variant, `train_seed` the training seed."""
    out = {}
    for e in study["trials"]:
        rec = dict(model=e["variant"], task=e["task"], config=e["eval_config"], trial=e["trial"],
                   train_seed=e["train_seed"], **{k: e[k] for k in spec.stages[e["task"]] + ("commanded", "distractor",
                                                                                               "side") if k in e})
        if "layout" in e:    # sampled multicolour layouts repeat (12 pair x side draws, jitter from the trial seed)
            rec["cluster"] = json.dumps(e["layout"], sort_keys=True)
        out.setdefault(e["task"], []).append(validate_trial(rec, spec))
    return out


def miss_kinds(trials):
    """{variant: counts} of a cloth task's Target ID misses from study.json's trials (those that record where the
    attempt went, sim.World.score): a wrong corner (the attempt nearest another corner), a short reach (nearest the
    target, but more than the 5 cm rule away) or no attempt; and the median attempt-to-target distance (cm)."""
    out = {}
    for e in trials:
        if "target_corner" not in e:
            continue
        o = out.setdefault(e["variant"], dict(trials=0, misses=0, wrong_corner=0, short_reach=0, no_attempt=0, cm=[]))
        o["trials"] += 1
        if e.get("attempt_to_target_cm") is not None:
            o["cm"].append(e["attempt_to_target_cm"])
        if e["target_id"]:
            continue
        o["misses"] += 1
        kind = "no_attempt" if e.get("nearest_corner") is None else \
            "short_reach" if e["nearest_corner"] == e["target_corner"] else "wrong_corner"
        o[kind] += 1
    for o in out.values():
        cm = o.pop("cm")
        o["median_cm"] = float(np.median(cm)) if cm else None
    return out


def seed_sd(values):
    """Sample sd (ddof 1) of per-seed values; None with fewer than two seeds."""
    return float(np.std(values, ddof=1)) if len(values) > 1 else None


def study_table(study, spec, reps=10_000):
    """Every figure of study.md from study.json's trials alone: per task and variant the pooled metrics (Wilson,
    trials only), per-seed values and their spread, each metric's 95% interval over seeds and trials (the
    hierarchical bootstrap), and the differences vs control (every variant) and vs control4k (explicit ones)."""
    table = {}
    for task, recs in study_records(study, spec).items():
        cols = study_columns(task, spec)
        bs = hierarchical_bootstrap(recs, spec, reps=reps)
        level = {v: percentile_ci(b) for v, b in bs.boot.items()}
        variants = {}
        for v in bs.point:
            mine = [r for r in recs if r["model"] == v]
            per_seed = {s: [None if np.isnan(x) else float(x) for x in p] for s, p in bs.per_seed[v].items()}
            k, g, f = (sum(r[c] for r in mine) for c in cols)
            n, metrics = len(mine), {}
            for j, (m, x, den) in enumerate(zip(bs.names, (k, g, g, f), (n, n, k, n))):
                vals = [p[j] for p in per_seed.values() if p[j] is not None]
                metrics[m] = dict(value=x / den if den else None, k=x, n=den, wilson95=spec.wilson(x, den),
                                  ci95_seeds=level[v][j], per_seed=[p[j] for p in per_seed.values()],
                                  seed_min=min(vals, default=None), seed_max=max(vals, default=None),
                                  seed_sd=seed_sd(vals))
            variants[v] = dict(trials=n, seeds=list(per_seed), **metrics)
        vs = {ref: {v: d for v, d in differences(bs, ref).items() if ref in study_refs(v)}
              for ref in STUDY_REFS if ref in bs.point}
        pairs = {f"{v} - {ref}": differences(bs, ref)[v] for v, ref, t in CLAIM_PAIRS
                 if t == task and v in bs.point and ref in bs.point}
        steer = {v: differences(bs, study_refs(v)[0])[v] for v in bs.point
                 if v.endswith(STEERED) and study_refs(v)[0] in bs.point}
        table[task] = dict(stages=list(cols), metrics=list(bs.names), variants=variants, vs=vs, pairs=pairs,
                           layouts=layout_design_effect(recs, cols[0]))
        if steer:
            table[task]["steering"] = steer
        kinds = miss_kinds([e for e in study["trials"] if e["task"] == task])
        if kinds:
            table[task]["misses"] = kinds
        if any(e["task"] == task for e in study.get("val", [])):
            table[task]["val"] = val_table([e for e in study["val"] if e["task"] == task])
    return table


def val_table(entries):
    """Validation L_act (each checkpoint's last val.json entry: the seed's held-out episodes, fixed noise) per
    variant and training seed, and each continuation's per-seed difference from its own baseline (same seed, same
    validation batches). `moved`: every seed's difference has the same sign and their mean exceeds the baseline's
    seed-to-seed sd (a continuation must move the policy by more than seed noise)."""
    by = {}
    for e in entries:
        by.setdefault(e["variant"], {})[str(e["train_seed"])] = float(e["val_act"])
    base = by.get("baseline", {})
    shares = {}
    for e in entries:
        if e.get("val_guide_share"):
            shares.setdefault(e["variant"], []).append(float(e["val_guide_share"]))
    out = dict(per_seed=by, baseline_seed_sd=seed_sd(list(base.values())), vs_baseline={})
    if shares:
        out["guide_share"] = {v: float(np.mean(x)) for v, x in shares.items()}
    for v, seeds in by.items():
        d = [seeds[s] - base[s] for s in seeds if v != "baseline" and s in base]
        if d:
            mean, noise = float(np.mean(d)), out["baseline_seed_sd"]
            out["vs_baseline"][v] = dict(per_seed=d, mean=mean, min=min(d), max=max(d), moved=bool(
                noise is not None and (all(x > 0 for x in d) or all(x < 0 for x in d)) and abs(mean) > noise))
    return out


def per_seed_diffs(t, v, ref, metric="target_id"):
    """A variant's per-seed difference from `ref` on `metric`, over the seeds both have (a study_table task entry)."""
    a, b = t["variants"][v], t["variants"][ref]
    mine = dict(zip(a["seeds"], a[metric]["per_seed"]))
    return [mine[s] - x for s, x in zip(b["seeds"], b[metric]["per_seed"]) if s in mine]


def metric_label(cols, m):
    """A metric's column label; `cols`: the task's study_columns (the table's `stages`)."""
    return {"target_id": LABEL[cols[0]], "grasp": "Grasp", "grasp_given_id": "Grasp | ID"}.get(
        m, f"Final ({LABEL[cols[2]]})")


def pts(x, sign=False):
    """0.1234 -> '12.3' (percentage points), '+12.3' with sign; None -> '–'."""
    return "–" if x is None else f"{100 * x:+.1f}" if sign else f"{100 * x:.1f}"


def verdict(v, ref, d, task, cols, names):
    """One plain sentence per comparison: which differences are significant at the 95% level (both the bootstrap
    and the seed-level t interval exclude 0), and which way."""
    up = [metric_label(cols, m) for m in names if d[m]["significant"] and d[m]["diff"] > 0]
    down = [metric_label(cols, m) for m in names if d[m]["significant"] and d[m]["diff"] < 0]
    same = [metric_label(cols, m) for m in names if not d[m]["significant"]]
    parts = ([f"significantly higher {', '.join(up)}"] if up else []) + \
            ([f"significantly lower {', '.join(down)}"] if down else []) + \
            ([f"no significant difference in {', '.join(same)}"] if same else [])
    return f"- {v} vs {ref} ({task}, {d['seeds']} seeds, {d['trials']} trials): " + "; ".join(parts) + "."

# ---- the thesis's claims, each a comparison of the study, judged by one rule -------------------------------

CLAIM_RULE = ("Significant = both the paired bootstrap and the seed-level t interval exclude 0. A significant "
              "difference in the thesis's direction supports that direction; one against it is the opposite "
              "direction. A difference that is not significant is 'not reproduced here, effects above X points "
              "excluded' (X: the farthest end of the two intervals in the thesis's direction) ONLY where the "
              "positive control (privileged guidance that carries the answer, trained and evaluated as the fusions "
              "are) lifts the same metric over its reference significantly by at least X; otherwise the study "
              "cannot tell 'no effect' from 'this test cannot see one': 'cannot test'. A comparison that involves "
              "a fusion of the decoder's G is read at all only where the negative control (G without the answer, "
              "trained as the fusions are) does not itself differ significantly from control4k on that metric; "
              "where it does, the explicit stage's recipe and not the guidance's content can move a fused "
              "variant: 'cannot test'.")

# (claim, thesis numbers, task, variant, reference, metric, thesis's direction: +1 / -1 / 0 = none given)
CLAIMS = [
    ("Implicit guidance raises Target ID over the compute-matched control (Table 17)", "75.0% vs 50.0% (+25)",
     "cloth-corner-box", "implicit", "control", "target_id", 1),
    ("Explicit selected-layer guidance raises Target ID most (Table 17; its control is labelled 'Control (+4K)' "
     "while Table 11's is 15K + 3K: compared here with both)", "87.5% vs 50.0% (+37.5)",
     "cloth-corner-box", "explicit-selected", "control4k", "target_id", 1),
    ("(the same claim against the +3K control)", "87.5% vs 50.0% (+37.5)",
     "cloth-corner-box", "explicit-selected", "control", "target_id", 1),
    ("(the same claim with the explicit recipe held fixed: against the same fusion of a G drawn without looking at "
     "the scene, so vision dropout and the fused tokens cancel)", "87.5% vs 50.0% (+37.5)",
     "cloth-corner-box", "explicit-selected", "negative-point-selected", "target_id", 1),
    ("(the same claim at lambda_guide = 10)", "75.0% vs 50.0% (+25)",
     "cloth-corner-box", "implicit-l10", "control", "target_id", 1),
    ("(the same claim at lambda_guide = 100)", "75.0% vs 50.0% (+25)",
     "cloth-corner-box", "implicit-l100", "control", "target_id", 1),
    ("Implicit gives the best Grasp | ID (Table 18)", "66.7% vs 50.0% (+16.7)",
     "cloth-corner-box", "implicit", "control", "grasp_given_id", 1),
    ("Concatenation degrades the policy (Tables 17-20, 'collapsed')", "12.5% vs 50.0% Target ID (-37.5)",
     "cloth-corner-box", "explicit-concat", "control4k", "target_id", -1),
    ("How guidance is injected matters (§9): selected beats concat", "87.5% vs 12.5% Target ID (+75)",
     "cloth-corner-box", "explicit-selected", "explicit-concat", "target_id", 1),
    ("Extra training alone helps (baseline -> control, Table 17)", "25.0% -> 50.0% Target ID (+25)",
     "cloth-corner-box", "control", "baseline", "target_id", 1),
    ("The gate changes selected-layer fusion (Eq. 33-35)", "validation losses only (Table 12)",
     "cloth-corner-box", "explicit-selected-gated", "explicit-selected", "target_id", 0),
    ("A hidden guidance control that trains the VLM differs from +4K (§8.3.2, --train-vlm)", "Table 12 only",
     "cloth-corner-box", "explicit-hidden-vlm", "control4k", "target_id", 0),
    ("Multicolour: implicit raises approach over the vanilla baseline (Tables 13-16)", "83.3% -> 89.6% (+6.3)",
     "pickplace-multicolor", "implicit", "baseline", "target_id", 1),
]
CLAIM_PAIRS = [(v, ref, task) for _, _, task, v, ref, _, _ in CLAIMS]
UNTESTABLE = [
    ("Hidden guidance control (§8.3.2)", "Table 12 only",
     "a structural finding, not a comparison: with the VLM frozen -- as the explicit stage (§6.3) freezes it, so "
     "the thesis's hidden run too -- L_guide has no path to the actions, and the hidden run IS the +4K run "
     "(identical on every trial in the 3-seed study at commit e995003; --study-variants explicit-hidden runs it "
     "again); only a hidden control that trains the VLM (--train-vlm) could differ, and the study compares that "
     "one"),
    ("Multicolour: a left-side bias; familiarity matters little (Tables 15-16)", "L 100% / R 66.7%; known ~ unknown",
     "cannot test: a side bias is a property of the real rig, and colour familiarity one of a pretrained "
     "vocabulary, which a from-scratch toy model does not have"),
    ("Cloth corner-folding (Tables 19-20)", "ID 93.8-100%, fold 18.8-34.4%", "cannot test: not in the study"),
]


def positive_lift(t, metric):
    """The smallest lower end (over both interval kinds and every positive-control variant) of the positive
    controls' lift over their reference (control4k, else control) on `metric`; None unless every positive control
    in the task's table lifts it significantly. The size of effect this test has shown it can see."""
    ref = "control4k" if "control4k" in t["vs"] else "control"
    lifts = [d[metric] for v, d in t["vs"].get(ref, {}).items() if v.startswith(POSITIVE)]
    if not lifts or not all(x["significant"] and x["diff"] > 0 for x in lifts):
        return None
    return min(min(x["ci95"][0], x["t95"][0]) for x in lifts)


FUSED = ("explicit-concat", "explicit-selected")     # variants that fuse the decoder's G (gated ones included)


def negative_shift(t, metric):
    """The negative controls' difference from control4k on `metric` where one is significant (the largest in size),
    else None: then G without the answer moves the metric by itself under the explicit stage's recipe."""
    sig = [d[metric] for v, d in t["vs"].get("control4k", {}).items()
           if v.startswith(NEGATIVE) and d[metric]["significant"]]
    return max(sig, key=lambda x: abs(x["diff"]))["diff"] if sig else None


def claim_verdict(d, direction, lift, shift=None):
    """CLAIM_RULE for one comparison `d` (a differences() entry's metric), the thesis's direction, the positive
    control's lift (positive_lift) and, for a comparison with a fused variant, the negative control's shift
    (negative_shift)."""
    if d is None or d["ci95"] is None:
        return "cannot test: not in this study"
    if shift is not None:
        return (f"cannot test: G without the answer moves this metric by {pts(shift, True)} points by itself on this "
                "recipe (negative control - control4k)")
    if d["significant"]:
        if direction == 0:
            return "differs"
        return "supports the direction" if d["diff"] * direction > 0 else "opposite direction"
    ends = d["ci95"] + (d["t95"] or [])
    x = max(abs(e) for e in ends) if direction == 0 else max(0.0, max(e * direction for e in ends))
    if lift is None:
        return "cannot test: no positive control shows this test can see an effect"
    if lift < x:
        return f"cannot test: the positive control's lift ({pts(lift)} points) is below the effects left open"
    return f"not reproduced here: effects above {pts(x)} points excluded"


def claims_table(table):
    """[(claim, thesis numbers, this study's comparison text, verdict)] under CLAIM_RULE, then the rows that are
    not comparisons (UNTESTABLE)."""
    rows = []
    for claim, thesis, task, v, ref, metric, direction in CLAIMS:
        t = table.get(task)
        d = None if t is None else (t["vs"].get(ref, {}).get(v) or t["pairs"].get(f"{v} - {ref}"))
        e = None if d is None else d[metric]
        lift = None if t is None else positive_lift(t, metric)
        shift = negative_shift(t, metric) if t is not None and (v.startswith(FUSED) or ref.startswith(FUSED)) else None
        if e is None or e["ci95"] is None:
            text = "–"
        else:
            text = f"{v} - {ref}: {pts(e['diff'], True)} B[{pts(e['ci95'][0], True)}, {pts(e['ci95'][1], True)}]"
            if e["t95"]:
                text += f" t[{pts(e['t95'][0], True)}, {pts(e['t95'][1], True)}], mde {pts(e['mde80'])}"
        rows.append((claim, thesis, text, claim_verdict(e, direction, lift, shift)))
    return rows + [(claim, thesis, "–", why) for claim, thesis, why in UNTESTABLE]


def study_markdown(study, table):
    c = study.get("config", {})
    md = [STUDY_MARK, "", f"Command: `{study.get('command')}`  ", f"Commit: {study.get('commit')}  ",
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
        f"{pts(d['diff'], True)} B[{pts(d['ci95'][0], True)}, {pts(d['ci95'][1], True)}] " + \
        (f"t[{pts(d['t95'][0], True)}, {pts(d['t95'][1], True)}] mde {pts(d['mde80'])} " if d["t95"] else "") + \
        ("significant" if d["significant"] else "not significant")
    for task, t in table.items():
        names = t["metrics"]
        labels = [metric_label(t["stages"], m) for m in names]
        md += [f"## {task}", "", "Pooled over seeds, with Wilson 95% intervals (trials only) and the hierarchical "
               "bootstrap's 95% interval over seeds and trials (seeds, then trials within each seed; the plot's bars):",
               "", markdown_table(["Variant", "Seeds", "Trials"] + labels,
                                  [[v, str(len(e["seeds"])), str(e["trials"])] + [cell(e[m]) for m in names]
                                   for v, e in t["variants"].items()]), "",
               "Seed to seed (each seed's value, %; then min–max and sd over seeds, percentage points):", "",
               markdown_table(["Variant", "Seeds"] + labels,
                              [[v, " / ".join(e["seeds"])] + [spread(e[m]) for m in names]
                               for v, e in t["variants"].items()]), ""]
        lay = t.get("layouts")
        if lay and lay["icc"] is None:
            md += [f"Layouts: every trial has a layout of its own ({lay['layouts']} distinct layouts over the "
                   f"variants and seeds, the same plan for all), so the {lay['trials_per_cell']:.0f} trials per "
                   "variant and seed are independent outcomes (design effect 1).", ""]
        elif lay:
            md += [f"Layouts: {lay['layouts']} evaluation layouts, {lay['trials_per_layout']:.0f} trials each per "
                   f"variant and seed. Trials on one layout are correlated: the intra-layout correlation of "
                   f"{metric_label(t['stages'], 'target_id')} is {lay['icc']:.2f}, a design effect of "
                   f"{lay['design_effect']:.1f}, so {lay['trials_per_cell']:.0f} trials per variant and seed carry "
                   f"about {lay['effective_trials_per_cell']:.0f} independent outcomes; {lay['extreme_cells']} of "
                   f"{lay['cells']} variant x seed x layout cells score exactly 0 % or 100 %. Every conclusion below "
                   "holds for these layouts only.", ""]
        verdicts = []
        for ref, comp in t["vs"].items():
            paired = "paired: the same seeds' lineages on the same trials" if all(
                d.get("paired") for d in comp.values()) else "unpaired"
            md += [f"Difference vs {ref} (percentage points; B = hierarchical bootstrap 95% interval, {paired}; "
                   "t = paired Student t 95% interval over seeds; mde = the difference detectable with 80% power; "
                   "significant = both intervals exclude 0):", "",
                   markdown_table(["Variant", "Seeds", "Trials"] + labels,
                                  [[v, str(d["seeds"]), str(d["trials"])] + [dcell(d[m]) for m in names]
                                   for v, d in comp.items()]), ""]
            verdicts += [verdict(v, ref, d, task, t["stages"], names) for v, d in comp.items()]
        md += ["Verdict:", ""] + verdicts + [""]
        ref = "control4k" if "control4k" in t["vs"] else "control"
        ctl = {v: d for v, d in t["vs"].get(ref, {}).items() if v.startswith((POSITIVE, NEGATIVE))}
        if ctl:
            md += [f"Controls against {ref} (the positive control carries the answer, the negative one the same "
                   "statistics without it; the positive must be significant for the claims table to read a null "
                   "result as one):", "", markdown_table(["Control", "Seeds"] + labels, [
                       [v, str(d["seeds"])] + [dcell(d[m]) for m in names] for v, d in ctl.items()]), ""]
        if t.get("steering"):
            md += ["Steering check (each positive control evaluated again with G toward the visible corner farthest "
                   "from the target, eval.py sim --steer; steered - unsteered, the same checkpoints and trials): a run "
                   "that reads its G loses Target ID, one that ignores it does not. Per seed, then pooled:", "",
                   markdown_table(["Steered", "Per seed (points)", labels[0] + " (pooled)"], [
                       [v, " / ".join(pts(x, True) for x in per_seed_diffs(t, v, study_refs(v)[0])),
                        dcell(d["target_id"])] for v, d in t["steering"].items()]), ""]
        if t.get("misses"):
            md += ["Target ID misses by kind (trials that record where the attempt went): a wrong corner is an "
                   "identification error, a short reach came down nearest the target corner but more than 5 cm from "
                   "it; guidance that only says which corner cannot lift the second kind:", "",
                   markdown_table(["Variant", "Trials", "Misses", "Wrong corner", "Short reach", "No attempt",
                                   "Median attempt to target (cm)"],
                                  [[v, str(o["trials"]), str(o["misses"]), str(o["wrong_corner"]),
                                    str(o["short_reach"]), str(o["no_attempt"]),
                                    "–" if o["median_cm"] is None else f"{o['median_cm']:.1f}"]
                                   for v, o in t["misses"].items()]), ""]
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
            md += [markdown_table(["Variant"] + [f"seed {s}" for s in seeds] + ["vs baseline: mean [min, max]",
                                                                               "moved"], rows), ""]
            if vt.get("guide_share"):
                md += ["The guide term's share of the loss at each run's last validation (lambda_guide x L_guide / "
                       "total; mean over seeds): " + ", ".join(f"{v} {100 * x:.2f} %" for v, x in
                                                                vt["guide_share"].items()) + ".", ""]
        md += [f"![Target ID and Grasp | ID per variant]({study.get('plot', 'study.png')})", ""]
    if table:
        md += ["## The thesis's claims", "", CLAIM_RULE, "",
               markdown_table(["Thesis claim", "Thesis", "This study (points)", "Verdict"],
                              [list(r) for r in claims_table(table)]), ""]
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
            draw.text((x0, y + 4), metric_label(t["stages"], m) + "  (0-100%, grid every 25%)", fill=(0, 0, 0))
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


def plot_name(study, where):
    """study.json's "plot" (default study.png): a bare PNG file name, written beside study.json. A path taken from a
    file never chooses a folder: a separator, an absolute path, a name not ending .png or not a string is one
    ValueError naming `where`."""
    name = study.get("plot", "study.png")
    if not (isinstance(name, str) and re.fullmatch(r"[^/\\\x00.][^/\\\x00]*\.png", name)):
        raise ValueError(f'{where}: "plot" {json.dumps(name)} must be a bare PNG file name, like "study.png" '
                         f"(written beside study.json, never a path)")
    return name


def write_study(study, folder, spec, reps=10_000):
    """study.md and the plot (plot_name) in `folder` from study["trials"]; returns the recomputed table."""
    from machinery.files import write_atomic
    plot = plot_name(study, os.path.join(folder, "study.json"))
    table = study_table(study, spec, reps)
    md = study_markdown(study, table)
    if not table:                            # a study stopped (--until) before its first evaluation finished
        md += "\nNo evaluation has finished yet: run the same command again to go on.\n"
    write_atomic(os.path.join(folder, "study.md"), md + "\n")
    if table:
        study_plot(table, os.path.join(folder, plot))
    return table


def rebuild_study(path, spec):
    """`eval.py report --study`: study.md and its PNG rebuilt beside study.json from it alone, study.md printed, and
    whether the recomputed table equals the stored one said on stderr. Returns the table."""
    study = read_json(path)
    table = write_study(study, os.path.dirname(os.path.abspath(path)), spec)
    with open(os.path.join(os.path.dirname(os.path.abspath(path)), "study.md"), encoding="utf-8") as f:
        print(f.read(), end="")
    same = json.loads(json.dumps(table)) == study.get("table")
    print(f"eval.py: study.md and {plot_name(study, path)} rebuilt beside {path}; the recomputed "
          f"table {'equals' if same else 'DIFFERS FROM'} the one stored in it", file=sys.stderr)
    return table
