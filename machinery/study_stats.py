"""Machinery, not the thesis: the seed-and-trial study's statistics and report. study.json (reproduce.py --study
writes it) -> the study table, study.md and study.png; `eval.py report --study` rebuilds them from it alone.

The thesis gives no intervals over training seeds (a departure, see eval.py's docstring): hierarchical_bootstrap
resamples seeds, then trials within each seed (percentile intervals; paired across variants when they share seeds
and trials, as the study's do), for bootstrap_vs_control and the study table (study_table). The tasks' stages come
from eval.py as a TaskSpec (machinery/trial_log.py).
"""
import json
import os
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


def hierarchical_bootstrap(trials, spec, seed_key="train_seed", reps=2000, rng_seed=0):
    """Per replicate and per variant (`model`): draw training seeds (`seed_key`) with replacement, then the trials
    of each drawn seed with replacement, pool them and recompute Target ID, grasp, Grasp | ID and the final stage
    (ratios of totals). `trials`: validated records of ONE task. Paired when every variant has the same seeds and,
    per seed, the same trials (config and number, as in the study): one draw serves every variant, so the spread
    they share cancels in a difference, as in a paired test; otherwise each variant is drawn on its own.
    Returns a Bootstrap."""
    if len({t["task"] for t in trials}) > 1:
        raise ValueError("bootstrap_vs_control compares one task at a time")
    cols = study_columns(trials[0]["task"], spec)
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
    return Bootstrap(names=("target_id", "grasp", "grasp_given_id", "final_" + cols[2]),
                     point={v: metrics(np.concatenate(s)) for v, s in data.items()},
                     boot=boot,
                     sizes={v: list(map(len, s)) for v, s in data.items()},
                     paired=paired,
                     per_seed={v: {str(k): metrics(x) for k, x in zip(order[v], s)} for v, s in data.items()})


def percentile_ci(x):
    """95% percentile interval of bootstrap replicates (reps, k) per column; None where no replicate is defined
    (Grasp | ID of a variant that never identified the target)."""
    ok = ~np.isnan(x).all(0)
    lo, hi = (np.nanpercentile(x[:, ok], q, axis=0) for q in (2.5, 97.5))
    it = iter(zip(lo.tolist(), hi.tolist()))
    return [list(next(it)) if o else None for o in ok]


def bootstrap_vs_control(trials, control, spec, seed_key="train_seed", reps=2000, rng_seed=0):
    """Each variant's difference from `control` in Target ID, grasp, Grasp | ID and the final stage, with a 95%
    interval from hierarchical_bootstrap (trial-only for one seed: `seeds` says so; None where undefined).
    Returns {variant: {"seeds": k, "trials": n, metric: {"diff", "ci95", "excludes_0"}}}."""
    return differences(hierarchical_bootstrap(trials, spec, seed_key, reps, rng_seed), control)


def differences(bootstrap, control):
    """A Bootstrap -> bootstrap_vs_control's {variant: ...} against `control` (one bootstrap serves every
    reference: the study compares with control and control4k from the same replicates)."""
    point, boot, sizes = bootstrap.point, bootstrap.boot, bootstrap.sizes
    if control not in point:
        raise ValueError(f"control {control!r} has no trials; variants are {', '.join(point)}")
    fin = lambda x: float(x) if np.isfinite(x) else None
    out = {}
    for v in [v for v in point if v != control]:
        cis = percentile_ci(boot[v] - boot[control])                                    # (reps, 4) differences
        out[v] = dict(seeds=len(sizes[v]), trials=sum(sizes[v]), paired=bootstrap.paired, **{
            m: dict(diff=fin(point[v][j] - point[control][j]), ci95=ci,
                    excludes_0=bool(ci is not None and (ci[0] > 0 or ci[1] < 0))) for j, (m, ci) in
            enumerate(zip(bootstrap.names, cis))})
    return out


# ----------------------------------------------------------------------------------------------------------
# study.json -> table, study.md, study.png

STUDY_MARK = "# Seed-and-trial study"
STUDY_REFS = ("control", "control4k", "baseline")   # +3K: implicit's compute-matched reference; +4K: the explicit
#   stage's; baseline: does a continuation move the policy at all (by more than seed noise)?


def study_refs(variant):
    """The references a study variant is compared with (study.json's `compared_with`, study.md's tables): control
    for every variant, control4k for the explicit ones, baseline for every continuation; never itself."""
    return [r for r in STUDY_REFS if r != variant and (r != "control4k" or variant.startswith("explicit-"))]


def study_records(study, spec):
    """{task: validated trial records} of a study.json: `model` is the variant, `train_seed` the training seed."""
    out = {}
    for e in study["trials"]:
        rec = dict(model=e["variant"], task=e["task"], config=e["eval_config"], trial=e["trial"],
                   train_seed=e["train_seed"], **{k: e[k] for k in spec.stages[e["task"]] + ("commanded", "distractor",
                                                                                               "side") if k in e})
        out.setdefault(e["task"], []).append(validate_trial(rec, spec))
    return out


def seed_sd(values):
    """Sample sd (ddof 1) of per-seed values; None with fewer than two seeds."""
    return float(np.std(values, ddof=1)) if len(values) > 1 else None


def study_table(study, spec, reps=2000):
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
        table[task] = dict(stages=list(cols), metrics=list(bs.names), variants=variants, vs=vs)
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
    out = dict(per_seed=by, baseline_seed_sd=seed_sd(list(base.values())), vs_baseline={})
    for v, seeds in by.items():
        d = [seeds[s] - base[s] for s in seeds if v != "baseline" and s in base]
        if d:
            mean, noise = float(np.mean(d)), out["baseline_seed_sd"]
            out["vs_baseline"][v] = dict(per_seed=d, mean=mean, min=min(d), max=max(d), moved=bool(
                noise is not None and (all(x > 0 for x in d) or all(x < 0 for x in d)) and abs(mean) > noise))
    return out


def metric_label(cols, m):
    """A metric's column label; `cols`: the task's study_columns (the table's `stages`)."""
    return {"target_id": LABEL[cols[0]], "grasp": "Grasp", "grasp_given_id": "Grasp | ID"}.get(
        m, f"Final ({LABEL[cols[2]]})")


def pts(x, sign=False):
    """0.1234 -> '12.3' (percentage points), '+12.3' with sign; None -> '–'."""
    return "–" if x is None else f"{100 * x:+.1f}" if sign else f"{100 * x:.1f}"


def verdict(v, ref, d, task, cols, names):
    """One plain sentence per comparison: which differences are significant at the 95% level, and which way."""
    up = [metric_label(cols, m) for m in names if d[m]["excludes_0"] and d[m]["diff"] > 0]
    down = [metric_label(cols, m) for m in names if d[m]["excludes_0"] and d[m]["diff"] < 0]
    same = [metric_label(cols, m) for m in names if not d[m]["excludes_0"]]
    parts = ([f"significantly higher {', '.join(up)}"] if up else []) + \
            ([f"significantly lower {', '.join(down)}"] if down else []) + \
            ([f"no significant difference in {', '.join(same)}"] if same else [])
    return f"- {v} vs {ref} ({task}, {d['seeds']} seeds, {d['trials']} trials): " + "; ".join(parts) + "."


def study_markdown(study, table):
    c = study.get("config", {})
    title = STUDY_MARK + " (issue 16)"          # study.md's first line, as the published study.md has it
    md = [title, "", f"Command: `{study.get('command')}`  ", f"Commit: {study.get('commit')}  ",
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
        verdicts = []
        for ref, comp in t["vs"].items():
            paired = "paired: the same seeds' lineages on the same trials" if all(
                d.get("paired") for d in comp.values()) else "unpaired"
            md += [f"Difference vs {ref} (percentage points, hierarchical bootstrap 95% interval, {paired}; "
                   "significant = the interval excludes 0):", "",
                   markdown_table(["Variant", "Seeds", "Trials"] + labels,
                                  [[v, str(d["seeds"]), str(d["trials"])] + [dcell(d[m]) for m in names]
                                   for v, d in comp.items()]), ""]
            verdicts += [verdict(v, ref, d, task, t["stages"], names) for v, d in comp.items()]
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
            md += [markdown_table(["Variant"] + [f"seed {s}" for s in seeds] + ["vs baseline: mean [min, max]",
                                                                               "moved"], rows), ""]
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


def write_study(study, folder, spec, reps=2000):
    """study.md and study.png in `folder` from study["trials"]; returns the recomputed table."""
    from model import write_atomic
    table = study_table(study, spec, reps)
    md = study_markdown(study, table)
    if not table:                            # a study stopped (--until) before its first evaluation finished
        md += "\nNo evaluation has finished yet: run the same command again to go on.\n"
    write_atomic(os.path.join(folder, "study.md"), md + "\n")
    if table:
        study_plot(table, os.path.join(folder, study.get("plot", "study.png")))
    return table


def rebuild_study(path, spec):
    """`eval.py report --study`: study.md and its PNG rebuilt beside study.json from it alone, study.md printed, and
    whether the recomputed table equals the stored one said on stderr. Returns the table."""
    study = read_json(path)
    table = write_study(study, os.path.dirname(os.path.abspath(path)), spec)
    with open(os.path.join(os.path.dirname(os.path.abspath(path)), "study.md"), encoding="utf-8") as f:
        print(f.read(), end="")
    same = json.loads(json.dumps(table)) == study.get("table")
    print(f"eval.py: study.md and {study.get('plot', 'study.png')} rebuilt beside {path}; the recomputed "
          f"table {'equals' if same else 'DIFFERS FROM'} the one stored in it", file=sys.stderr)
    return table
