"""eval.py — the thesis's staged evaluation as a program (§7.1, §8.1.2, §8.4, §9; Tables 3–8, 13–20).

Commands
    # thesis-style tables from trial logs (one JSON object per line, format in DESIGN.md "Trial logs")
    python eval.py report runs/baseline.jsonl runs/implicit.jsonl --json out/summary.json > out/tables.md

Every trial is scored stage by stage, as the thesis does, because a single success rate hides where a policy
fails (§9 "Identification and manipulation are dissociable"):

    task                  stages (0/1 unless marked)                       derived metrics
    pickplace-orange      acquisition, drop                                P(drop | acquisition)        Table 3
    pickplace-multicolor  approach, grasp, wrong_cube                      by familiarity / position     Tables 4-6, 13-16
    cloth-corner-box      target_id, grasp (0/0.5/1), placement            Grasp | ID, uncredited place. Tables 7, 17, 18
    cloth-corner-fold     target_id, grasp (0/0.5/1), fold (0/0.5/1)       Grasp | ID                    Tables 8, 19, 20

Definitions (DESIGN.md, thesis Table 3/18/20 captions), all over totals of the trials in a group:
    P(drop | acquisition) = sum(drop) / sum(acquisition)          Table 3: 10 / 12 = 83.3%
    Grasp | ID            = sum(grasp) / sum(target_id)           Table 18: 5.5 / 14 = 39.3%
    uncredited placement  = sum(placement) - sum(grasp)           Table 18: 11 - 5.5 = 5.5 (a count, not clipped at 0)
A ratio whose denominator is 0 is reported as null / "–".
Familiarity (Tables 5, 15): a commanded colour is "known" if it is in the multicolour training data (orange, blue,
black, Table 1 / §7.1.2), "unknown" otherwise (red, yellow). Position (Tables 6, 16): side "L"/"R" of the commanded cube.

95% intervals
    0/1 stages: Wilson score interval, z = 1.959964 (the 97.5% normal quantile).
    partial-credit stages (grasp, fold in {0, 0.5, 1}): the same Wilson formula with the fractional success
        count k = sum(score). This is conservative: a score bounded in [0, 1] with mean p has variance
        <= p(1-p), the Bernoulli variance Wilson assumes, so the interval is at least as wide as needed.
        (Departure: the thesis reports no intervals at all; with 16 trials per model they are wide.)
    The conditional ratios get the same interval with the conditioning count as n (shown in Markdown only).

Layout legend: n = trials in a group; "k/n (p%)" = total k of n trials; partial-credit totals are sums of scores,
so "5.5/16 (34.4%)" is a mean score of 0.344 (Table 17 caption). Bold marks the best model per column (lowest
for wrong cube and uncredited placement), only when two or more models are compared.
"""
import argparse
import json
import math
import os
import sys

# ----------------------------------------------------------------------------------------------------------
# Trial format (DESIGN.md "Trial logs")

TASKS = ("pickplace-orange", "pickplace-multicolor", "cloth-corner-box", "cloth-corner-fold")
STAGES = {  # task -> stage fields, in the thesis's column order
    "pickplace-orange": ("acquisition", "drop"),                   # Table 3
    "pickplace-multicolor": ("approach", "grasp", "wrong_cube"),   # Tables 4-6
    "cloth-corner-box": ("target_id", "grasp", "placement"),       # Table 7
    "cloth-corner-fold": ("target_id", "grasp", "fold"),           # Table 8
}
PARTIAL = {("cloth-corner-box", "grasp"), ("cloth-corner-fold", "grasp"), ("cloth-corner-fold", "fold")}
LOWER_IS_BETTER = {"wrong_cube", "uncredited_placement"}
LABEL = {"acquisition": "Acquisition", "drop": "Drop", "approach": "Approach", "grasp": "Grasp",
         "wrong_cube": "Wrong cube", "target_id": "Target ID", "placement": "Placement", "fold": "Fold",
         "drop_given_acquisition": "P(Drop | Acq.)", "grasp_given_id": "Grasp | ID",
         "uncredited_placement": "Uncredited placement"}
KNOWN_COLOURS = ("orange", "blue", "black")  # multicolour training colours (Table 1, §7.1.2)
Z95 = 1.959963984540054  # Phi^-1(0.975)


def validate_trial(rec):
    """Check one decoded JSON line against the trial format. Returns the cleaned record; raises ValueError."""
    if not isinstance(rec, dict):
        raise ValueError(f"expected a JSON object, got {type(rec).__name__}")
    for key in ("model", "task", "config", "trial"):
        if key not in rec:
            raise ValueError(f"missing field '{key}'")
    if not isinstance(rec["model"], str) or not rec["model"]:
        raise ValueError(f"'model' must be a non-empty string, got {rec['model']!r}")
    task = rec["task"]
    if task not in STAGES:
        raise ValueError(f"unknown task {task!r}; expected one of {', '.join(TASKS)}")
    cfg = rec["config"]
    if isinstance(cfg, bool) or not isinstance(cfg, (str, int)):
        raise ValueError(f"'config' must be a string or an integer, got {cfg!r}")
    if isinstance(rec["trial"], bool) or not isinstance(rec["trial"], int):
        raise ValueError(f"'trial' must be an integer, got {rec['trial']!r}")
    out = dict(rec)
    for s in STAGES[task]:
        if s not in rec:
            raise ValueError(f"task {task} needs stage field '{s}'")
        v = rec[s]
        allowed = (0, 0.5, 1) if (task, s) in PARTIAL else (0, 1)
        if isinstance(v, bool):
            v = int(v)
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


def read_trials(paths, warn=None):
    """Read JSONL trial files. Bad lines are reported as 'FILE:LINE: reason' through warn() and skipped, so one
    broken line never loses the rest. Returns (trials in file order, list of problem strings)."""
    trials, problems, seen = [], [], set()
    for path in paths:
        with open(path, encoding="utf-8") as f:
            for lineno, line in enumerate(f, 1):
                if not line.strip():
                    continue
                try:
                    rec = validate_trial(json.loads(line))
                except json.JSONDecodeError as e:
                    problems.append(f"{path}:{lineno}: not valid JSON ({e.msg} at column {e.colno}); line skipped")
                    continue
                except ValueError as e:
                    problems.append(f"{path}:{lineno}: {e}; line skipped")
                    continue
                key = (rec["model"], rec["task"], str(rec["config"]), rec["trial"])
                if key in seen:  # counted, but a file given twice is a common slip worth a word
                    problems.append(f"{path}:{lineno}: duplicate trial (model, task, config, trial) = {key}; counted again")
                seen.add(key)
                trials.append(rec)
    if warn is not None:
        for p in problems:
            warn(p)
    return trials, problems


# ----------------------------------------------------------------------------------------------------------
# Statistics

def wilson(k, n, z=Z95):
    """Wilson score interval for k successes in n trials (k may be fractional, see docstring). (low, high)."""
    if n <= 0:
        return None
    p = k / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(max(p * (1 - p), 0.0) / n + z * z / (4 * n * n)) / denom
    return [max(0.0, centre - half), min(1.0, centre + half)]


def ratio(a, b):
    return a / b if b else None


def _totals(trials, stages):
    return {s: sum(t[s] for t in trials) for s in stages}


def _config_key(c):
    return (0, c, "") if isinstance(c, int) else (1, 0, str(c))


def familiarity(colour):
    return "known" if colour in KNOWN_COLOURS else "unknown"


def summarise_task(task, trials):
    """One {task: summary} entry of the DESIGN.md JSON for the trials of one model on one task."""
    stages = STAGES[task]
    n = len(trials)
    totals = _totals(trials, stages)
    summ = {"n": n, "totals": totals,
            "rates": {s: totals[s] / n for s in stages},
            "ci95": {s: wilson(totals[s], n) for s in stages}}
    configs = sorted({t["config"] for t in trials}, key=_config_key)
    summ["per_config"] = {}
    for c in configs:
        sub = [t for t in trials if t["config"] == c]
        summ["per_config"][str(c)] = {"n": len(sub), "totals": _totals(sub, stages)}
    if task == "pickplace-orange":
        summ["drop_given_acquisition"] = ratio(totals["drop"], totals["acquisition"])      # Table 3
    if task in ("cloth-corner-box", "cloth-corner-fold"):
        summ["grasp_given_id"] = ratio(totals["grasp"], totals["target_id"])               # Tables 18, 20
    if task == "cloth-corner-box":
        summ["uncredited_placement"] = totals["placement"] - totals["grasp"]               # Table 18
    if task == "pickplace-multicolor":
        def groups(keyfn, order):
            out = {}
            for g in order:
                sub = [t for t in trials if keyfn(t) == g]
                if sub:
                    out[g] = {"n": len(sub), "totals": _totals(sub, stages)}
            return out
        summ["by_familiarity"] = groups(lambda t: familiarity(t["commanded"]), ("known", "unknown"))  # Table 5
        summ["by_position"] = groups(lambda t: t["side"], ("L", "R"))                                 # Table 6
        # Extra (not in DESIGN.md's list): Table 4's rows, commanded/distractor pair x side.
        pairs = []
        for t in trials:
            if (t["commanded"], t["distractor"]) not in pairs:
                pairs.append((t["commanded"], t["distractor"]))
        summ["by_pair"] = {}
        for cmd, dis in pairs:
            sub = [t for t in trials if (t["commanded"], t["distractor"]) == (cmd, dis)]
            entry = {"n": len(sub), "totals": _totals(sub, stages),
                     "familiarity": familiarity(cmd)[0].upper() + "/" + familiarity(dis)[0].upper()}
            for side in ("L", "R"):
                ss = [t for t in sub if t["side"] == side]
                entry[side] = {"n": len(ss), "totals": _totals(ss, stages)}
            summ["by_pair"][f"{cmd}/{dis}"] = entry
    return summ


def summarise(trials):
    """{model: {task: summary}} with models in order of first appearance (DESIGN.md JSON)."""
    out = {}
    for t in trials:
        out.setdefault(t["model"], {}).setdefault(t["task"], None)
    for model in out:
        for task in out[model]:
            out[model][task] = summarise_task(task, [t for t in trials if t["model"] == model and t["task"] == task])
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


def _bold_best(rows, cols, values):
    """rows: list of cell lists; values[r][c] the number compared for column c (None = not comparable).
    Bolds the best per column when at least two rows have a value."""
    for c in cols:
        vals = [(r, values[r][c]) for r in range(len(rows)) if values[r][c] is not None]
        if len(vals) < 2:
            continue
        name = cols[c]
        best = (min if name in LOWER_IS_BETTER else max)(v for _, v in vals)
        for r, v in vals:
            if abs(v - best) < 1e-12:
                rows[r][c] = f"**{rows[r][c]}**"


def _table(header, rows):
    esc = lambda cells: "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"  # "Grasp | ID"
    lines = [esc(header), "|" + "---|" * len(header)] + [esc(r) for r in rows]
    return "\n".join(lines)


def config_table(task, models, summary):
    """Tables 3, 7, 8, 17, 19: per-configuration rows stacked per model, then a Total row."""
    stages = STAGES[task]
    cond = "drop_given_acquisition" if task == "pickplace-orange" else None
    cname = "Position" if task == "pickplace-orange" else "Config."
    header = ["Model", cname] + [LABEL[s] + (" Score" if (task, s) in PARTIAL and s == "grasp" else "")
                                 for s in stages] + ([LABEL[cond]] if cond else [])
    rows, total_rows, total_vals = [], [], []
    for m in models:
        s = summary[m][task]
        for i, (c, pc) in enumerate(s["per_config"].items()):
            label = f"{cname.rstrip('.')} {c}" if c.lstrip("-").isdigit() else c
            row = [m if i == 0 else "", label] + [f"{num(pc['totals'][st])}/{pc['n']}" for st in stages]
            if cond:
                row.append(pct(ratio(pc["totals"]["drop"], pc["totals"]["acquisition"])))
            rows.append(row)
        row = ["" if s["per_config"] else m, "Total"] + [
            f"{num(s['totals'][st])}/{s['n']} ({pct(s['rates'][st])})" for st in stages]
        vals = {2 + j: s["rates"][st] for j, st in enumerate(stages)}
        if cond:
            row.append(pct(s[cond]))
            vals[2 + len(stages)] = s[cond]
        rows.append(row)
        total_rows.append(len(rows) - 1)
        total_vals.append(vals)
    cols = {2 + j: st for j, st in enumerate(stages)}
    if cond:
        cols[2 + len(stages)] = cond
    sub = [rows[i] for i in total_rows]
    _bold_best(sub, cols, [[v.get(c) for c in range(len(header))] for v in total_vals])
    for i, r in zip(total_rows, sub):
        rows[i] = r
    return _table(header, rows)


def summary_table(task, models, summary):
    """Tables 18 and 20 layout (one row per model), with 95% intervals and the conditional metrics."""
    stages = STAGES[task]
    extra = {"pickplace-orange": ["drop_given_acquisition"], "cloth-corner-box": ["grasp_given_id", "uncredited_placement"],
             "cloth-corner-fold": ["grasp_given_id"], "pickplace-multicolor": []}[task]
    header = ["Model", "n"] + [f"{LABEL[s]} (95% CI)" for s in stages] + [LABEL[e] for e in extra]
    rows, vals = [], []
    for m in models:
        s = summary[m][task]
        row = [m, str(s["n"])] + [f"{num(s['totals'][st])}/{s['n']} ({pct(s['rates'][st])}){ci_text(s['ci95'][st])}"
                                  for st in stages]
        v = [None, None] + [s["rates"][st] for st in stages]
        for e in extra:
            if e == "uncredited_placement":
                row.append(f"{num(s[e])}/{s['n']}")
                v.append(s[e] / s["n"])
            else:
                den = s["totals"]["acquisition" if e == "drop_given_acquisition" else "target_id"]
                numer = s["totals"]["drop" if e == "drop_given_acquisition" else "grasp"]
                row.append(f"{pct(s[e])} ({num(numer)}/{num(den)}){ci_text(wilson(numer, den))}")
                v.append(s[e])
        rows.append(row)
        vals.append(v)
    cols = {2 + j: st for j, st in enumerate(list(stages) + extra)}
    _bold_best(rows, cols, vals)
    return _table(header, rows)


def pair_table(stage, models, summary):
    """Tables 4, 13, 14: one row per commanded/distractor pair, L / R / Tot. per model, side by side."""
    task = "pickplace-multicolor"
    pairs = []
    for m in models:
        for p in summary[m][task]["by_pair"]:
            if p not in pairs:
                pairs.append(p)
    header = ["Commanded / distractor", "Fam."] + [f"{m} {c}" for m in models for c in ("L", "R", "Tot.")]
    rows = []
    for p in pairs:
        fam = next(summary[m][task]["by_pair"][p]["familiarity"] for m in models if p in summary[m][task]["by_pair"])
        row = [" / ".join(w.capitalize() for w in p.split("/")), fam]
        for m in models:
            e = summary[m][task]["by_pair"].get(p)
            for g in (e["L"], e["R"], e) if e else ({"n": 0},) * 3:
                row.append(f"{num(g['totals'][stage])}/{g['n']}" if g["n"] else "–")
        rows.append(row)
    row = ["Total", ""]
    for m in models:
        s = summary[m][task]
        for g in (s["by_position"].get("L"), s["by_position"].get("R"), s):
            row.append("–" if not g else
                       f"{num(g['totals'][stage])}/{g['n']} ({pct(g['totals'][stage] / g['n'])})")
    rows.append(row)
    return _table(header, rows)


def group_table(kind, models, summary):
    """Tables 5, 6, 15, 16: approach / grasp / wrong cube by familiarity or by position, models side by side."""
    task, stages = "pickplace-multicolor", STAGES["pickplace-multicolor"]
    names = {"by_familiarity": {"known": "Known", "unknown": "Unknown"}, "by_position": {"L": "Left", "R": "Right"}}[kind]
    first = "Cmd. color" if kind == "by_familiarity" else "Cmd. position"
    header = [first] + [f"{m} {LABEL[s]}" for m in models for s in stages]
    rows = []
    for g, gname in names.items():
        row = [gname]
        for m in models:
            e = summary[m][task][kind].get(g)
            row += [f"{num(e['totals'][s])}/{e['n']}" if e else "–" for s in stages]
        rows.append(row)
    row = ["Total"]
    for m in models:
        s = summary[m][task]
        row += [f"{num(s['totals'][st])}/{s['n']} ({pct(s['rates'][st])})" for st in stages]
    rows.append(row)
    return _table(header, rows)


def render_markdown(summary):
    out = []
    for task in TASKS:
        models = [m for m in summary if task in summary[m]]
        if not models:
            continue
        out.append(f"## {task}\n")
        if task == "pickplace-multicolor":
            out += ["Target identification (approach), Table 4/13 layout:\n", pair_table("approach", models, summary), "",
                    "Target acquisition (grasp), Table 4/14 layout:\n", pair_table("grasp", models, summary), "",
                    "By colour familiarity (Table 5/15; known = orange, blue, black):\n",
                    group_table("by_familiarity", models, summary), "",
                    "By commanded-cube position (Table 6/16):\n", group_table("by_position", models, summary), ""]
        else:
            out += [config_table(task, models, summary), ""]
        out += ["Totals with 95% intervals (Wilson; fractional for partial-credit stages) and conditional metrics:\n",
                summary_table(task, models, summary), ""]
    return "\n".join(out)


def write_json_atomic(obj, path):
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        json.dump(obj, f, indent=2)
        f.write("\n")
    os.replace(tmp, path)


# ----------------------------------------------------------------------------------------------------------
# CLI

def cmd_report(args):
    def warn(msg):
        print(f"eval.py: {msg}", file=sys.stderr)
    for p in args.trials:
        if not os.path.isfile(p):
            sys.exit(f"eval.py report: trial file {p!r} does not exist; pass the JSONL written by 'eval.py sim' or 'robot'.")
    trials, problems = read_trials(args.trials, warn=warn)
    bad = sum(1 for p in problems if p.endswith("line skipped"))
    if bad:
        warn(f"{bad} malformed line(s) skipped; {len(trials)} trial(s) counted")
    if not trials:
        sys.exit(f"eval.py report: no valid trials in {', '.join(args.trials)}; see the line numbers above.")
    summary = summarise(trials)
    print(render_markdown(summary))
    if args.json:
        write_json_atomic(summary, args.json)
        warn(f"summary written to {args.json}")
    return summary


def build_parser():
    ap = argparse.ArgumentParser(description="Staged evaluation of VLA policies (thesis §7.1, §8).")
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("report", help="thesis-style tables from trial JSONL files")
    r.add_argument("trials", nargs="+", help="JSONL trial logs; several files/models are shown side by side")
    r.add_argument("--json", default=None, help="also write the {model: {task: summary}} JSON here (DESIGN.md)")
    r.set_defaults(func=cmd_report)
    return ap


if __name__ == "__main__":
    a = build_parser().parse_args()
    a.func(a)
