"""Machinery, not the thesis: the markdown tables of `eval.py report` in the thesis's layouts (Tables 3-8, 13-20),
drawn from eval.summarise's {model: {task: summary}}.

"k/n (p%)" is a total k of n trials (partial credit sums scores: "5.5/16 (34.4%)" is a mean of 0.344, Table 17);
bold marks the best model per column (lowest wrong cube / uncredited placement) when models differ. The tasks'
stages come from eval.py as a TaskSpec (machinery/trial_log.py).
"""
import math
import re

LOWER_IS_BETTER = {"wrong_cube", "uncredited_placement"}
LABEL = {"acquisition": "Acquisition", "drop": "Drop", "approach": "Approach", "grasp": "Grasp",
         "wrong_cube": "Wrong cube", "target_id": "Target ID", "placement": "Placement", "fold": "Fold",
         "drop_given_acquisition": "P(Drop | Acq.)", "grasp_given_id": "Grasp | ID",
         "uncredited_placement": "Uncredited placement"}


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


def markdown_table(header, rows):
    esc = lambda cells: "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"  # "Grasp | ID"
    return "\n".join([esc(header), "|" + "---|" * len(header)] + [esc(r) for r in rows])


def config_table(task, models, summary, spec):
    """Tables 3, 7, 8, 17, 19: per-configuration rows stacked per model, then a Total row."""
    stages = spec.stages[task]
    cond = ["drop_given_acquisition"] if task == "pickplace-orange" else []     # Table 3's last column
    cname = "Position" if task == "pickplace-orange" else "Config."
    header = ["Model", cname] + [LABEL[s] + (" Score" if (task, s) in spec.partial and s == "grasp" else "")
                                 for s in stages] + [LABEL[c] for c in cond]
    rows, totals, vals = [], [], []
    for m in models:
        s = summary[m][task]
        for i, (c, pc) in enumerate(s["per_config"].items()):
            label = f"{cname.rstrip('.')} {c}" if re.fullmatch(r"-?\d+", c) else c
            conditional = [[pc["totals"][k] for k in spec.given[c]] for c in cond]     # [numerator, condition]
            rows.append([m if i == 0 else "", label] + [frac(pc, st) for st in stages] +
                        [pct(a / b if b else None) for a, b in conditional])
        totals.append(["" if s["per_config"] else m, "Total"] + [frac(s, st, True) for st in stages] +
                      [pct(s[c]) for c in cond])
        vals.append([None, None] + [s["rates"][st] for st in stages] + [s[c] for c in cond])
        rows.append(totals[-1])                                  # the same list: bolding below shows in `rows`
    _bold_best(totals, {2 + j: name for j, name in enumerate(list(stages) + cond)}, vals)
    return markdown_table(header, rows)


def summary_table(task, models, summary, spec):
    """Tables 18 and 20 layout (one row per model), with 95% intervals and the conditional metrics."""
    stages = spec.stages[task]
    extra = [e for e in list(spec.given) + ["uncredited_placement"] if e in summary[models[0]][task]]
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
                numer, den = (s["totals"][k] for k in spec.given[e])
                rows[-1].append(f"{pct(s[e])} ({num(numer)}/{num(den)}){ci_text(spec.wilson(numer, den))}")
                vals[-1].append(s[e])
    _bold_best(rows, {2 + j: st for j, st in enumerate(list(stages) + extra)}, vals)
    return markdown_table(header, rows)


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
    return markdown_table(header, rows)


def group_table(kind, models, summary, spec):
    """Tables 5, 6, 15, 16: approach / grasp / wrong cube by familiarity or by position, models side by side."""
    stages = spec.stages["pickplace-multicolor"]
    ss = [summary[m]["pickplace-multicolor"] for m in models]
    title, names = {"by_familiarity": ("Cmd. color", {"known": "Known", "unknown": "Unknown"}),
                    "by_position": ("Cmd. position", {"L": "Left", "R": "Right"})}[kind]
    header = [title] + [f"{m} {LABEL[s]}" for m in models for s in stages]
    rows = [[gname] + [frac(s[kind].get(g), st) for s in ss for st in stages] for g, gname in names.items()]
    rows.append(["Total"] + [frac(s, st, True) for s in ss for st in stages])
    return markdown_table(header, rows)


def render_markdown(summary, spec):
    """Every table of `eval.py report` for a {model: {task: summary}}, tasks in the thesis's order."""
    out = []
    for task in spec.stages:
        models = [m for m in summary if task in summary[m]]
        if not models:
            continue
        out.append(f"## {task}\n")
        if task == "pickplace-multicolor":
            for title, kind in (("Target identification (approach), Table 4/13 layout", "approach"),
                                ("Target acquisition (grasp), Table 4/14 layout", "grasp"),
                                ("By colour familiarity (Table 5/15; known = orange, blue, black)", "by_familiarity"),
                                ("By commanded-cube position (Table 6/16)", "by_position")):
                table = (pair_table(kind, models, summary) if kind in ("approach", "grasp") else
                         group_table(kind, models, summary, spec))
                out += [f"{title}:\n", table, ""]
        else:
            out += [config_table(task, models, summary, spec), ""]
        out += ["Totals with 95% intervals (Wilson; fractional for partial-credit stages) and conditional metrics:\n",
                summary_table(task, models, summary, spec), ""]
    return "\n".join(out)
