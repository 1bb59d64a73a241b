"""eval.py: staged metrics against the thesis's own tables (hand-built trial files), Wilson intervals against a
hand computation, malformed input, and closed-loop rollouts with stand-in policies."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from conftest import ROOT, refused
import eval as ev
from machinery import real_arm, study_stats, tables


# ---------------------------------------------------------------- hand-built trial files from the thesis's tables

def cloth_trials(model, task, per_config, third):
    """per_config: list of (target_id count, [grasp score per trial x4], third-stage scores x4 or count)."""
    out = []
    for c, (tid, grasps, thirds) in enumerate(per_config, 1):
        if isinstance(thirds, int):
            thirds = [int(i < thirds) for i in range(4)]
        for i in range(4):
            out.append({"model": model, "task": task, "config": c, "trial": i, "target_id": int(i < tid),
                        "grasp": grasps[i], third: thirds[i]})
    return out


# Table 17: Explicit Selected Layers and Baseline on cloth-corner-box (per-config Target ID, Grasp, Placement).
SEL_BOX = cloth_trials("Explicit Selected Layers", "cloth-corner-box",
                       [(4, [1, 1, 0, 0], 4), (4, [1, 0, 0, 0], 1), (3, [1, 0.5, 0, 0], 2), (3, [1, 0, 0, 0], 4)],
                       "placement")
BASE_BOX = cloth_trials("Baseline", "cloth-corner-box",
                        [(0, [0] * 4, 4), (4, [1, 0, 0, 0], 1), (0, [0] * 4, 4), (0, [0] * 4, 4)], "placement")
# Table 19 baseline on cloth-corner-fold: grasp 3, 2, 2, 2.5; fold 3, 0, 0, 0; target ID 4, 4, 3, 4.
BASE_FOLD = cloth_trials("Baseline", "cloth-corner-fold",
                         [(4, [1, 1, 1, 0], [1, 1, 1, 0]), (4, [1, 1, 0, 0], [0] * 4), (3, [1, 1, 0, 0], [0] * 4),
                          (4, [1, 1, 0.5, 0], [0] * 4)], "fold")
# Table 3: acquisition 4, 3, 4, 1 and drop 3, 2, 4, 1 of 4 per position.
ORANGE = [{"model": "Vanilla X-VLA", "task": "pickplace-orange", "config": c, "trial": i,
           "acquisition": int(i < a), "drop": int(i < d)}
          for c, (a, d) in enumerate([(4, 3), (3, 2), (4, 4), (1, 1)], 1) for i in range(4)]

# Tables 13 / 14: per commanded/distractor pair, (approach L, approach R, grasp L, grasp R) of 4 each.
PAIRS = [("orange", "blue"), ("blue", "orange"), ("orange", "red"), ("red", "orange"), ("red", "yellow"),
         ("yellow", "red")]
VANILLA_MC = [(4, 4, 4, 4), (4, 4, 2, 3), (4, 0, 3, 0), (4, 0, 1, 0), (4, 4, 3, 3), (4, 4, 4, 1)]
IMPLICIT_MC = [(4, 4, 4, 1), (4, 4, 4, 3), (4, 2, 3, 0), (4, 1, 3, 1), (4, 4, 4, 0), (4, 4, 4, 2)]
# Tables 15 / 16: the implicit model's 5 wrong-cube approaches are all right-side, 2 with a known commanded colour
# (orange/red R: both non-approaches) and 3 unknown (red/orange R: all three non-approaches).


def multicolor_trials(model, counts, wrong_on_right_failures=False):
    out = []
    for ci, ((cmd, dis), (al, ar, gl, gr)) in enumerate(zip(PAIRS, counts)):
        for side, a, g in (("L", al, gl), ("R", ar, gr)):
            for i in range(4):
                wrong = int(wrong_on_right_failures and side == "R" and i >= a)
                out.append({"model": model, "task": "pickplace-multicolor", "config": f"{cmd}/{dis}",
                            "trial": i + (4 if side == "R" else 0), "commanded": cmd, "distractor": dis,
                            "side": side, "approach": int(i < a), "grasp": int(i < g), "wrong_cube": wrong})
    return out


VAN_MC = multicolor_trials("Vanilla X-VLA", VANILLA_MC)
IMP_MC = multicolor_trials("Implicit X-VLA", IMPLICIT_MC, wrong_on_right_failures=True)


def write_jsonl(path, records, extra_lines=()):
    with open(path, "w") as f:
        for r in records:
            f.write(json.dumps(r) + "\n")
        for line in extra_lines:
            f.write(line + "\n")


# ---------------------------------------------------------------- definitions

def test_cloth_box_conditional_metrics_table18():
    s = ev.summarise(SEL_BOX + BASE_BOX)
    sel, base = s["Explicit Selected Layers"]["cloth-corner-box"], s["Baseline"]["cloth-corner-box"]
    assert sel["n"] == 16 and sel["totals"] == {"target_id": 14, "grasp": 5.5, "placement": 11}
    assert sel["grasp_given_id"] == pytest.approx(5.5 / 14) and round(sel["grasp_given_id"], 3) == 0.393
    assert sel["uncredited_placement"] == pytest.approx(5.5)          # 11 - 5.5
    assert sel["rates"]["grasp"] == pytest.approx(0.34375)             # 34.4% in Table 17
    assert base["grasp_given_id"] == pytest.approx(0.25) and base["uncredited_placement"] == pytest.approx(12)
    assert sel["per_config"]["3"] == {"n": 4, "totals": {"target_id": 3, "grasp": 1.5, "placement": 2}}
    assert "drop_given_acquisition" not in sel and "by_familiarity" not in sel


def test_cloth_fold_grasp_given_id_table20():
    f = ev.summarise(BASE_FOLD)["Baseline"]["cloth-corner-fold"]
    assert f["totals"] == {"target_id": 15, "grasp": 9.5, "fold": 3}
    assert round(f["grasp_given_id"], 3) == 0.633                      # 9.5 / 15 = 63.3%
    assert "uncredited_placement" not in f


def test_orange_drop_given_acquisition_table3():
    o = ev.summarise(ORANGE)["Vanilla X-VLA"]["pickplace-orange"]
    assert o["totals"] == {"acquisition": 12, "drop": 10}
    assert round(o["drop_given_acquisition"], 3) == 0.833              # 10 / 12
    assert o["rates"] == {"acquisition": 0.75, "drop": 0.625}
    md = tables.render_markdown(ev.summarise(ORANGE), ev.SPEC)
    # Table 3's per-position conditional column: 3/4 = 75.0%, 2/3 = 66.7%, 4/4, 1/1 = 100.0%
    for row in ("| Position 1 | 4/4 | 3/4 | 75.0% |", "| Position 2 | 3/4 | 2/4 | 66.7% |",
                "| Position 4 | 1/4 | 1/4 | 100.0% |", "| Total | 12/16 (75.0%) | 10/16 (62.5%) | 83.3% |"):
        assert row in md


def test_multicolor_groupings_tables15_16():
    s = ev.summarise(VAN_MC + IMP_MC)
    v, i = s["Vanilla X-VLA"]["pickplace-multicolor"], s["Implicit X-VLA"]["pickplace-multicolor"]
    assert v["n"] == 48 and v["totals"] == {"approach": 40, "grasp": 28, "wrong_cube": 0}
    # Table 15, vanilla: known 20/24 approach 16/24 grasp; unknown 20/24, 12/24
    assert v["by_familiarity"] == {"known": {"n": 24, "totals": {"approach": 20, "grasp": 16, "wrong_cube": 0}},
                                   "unknown": {"n": 24, "totals": {"approach": 20, "grasp": 12, "wrong_cube": 0}}}
    # Table 16, vanilla: left 24/24, 17/24; right 16/24, 11/24
    assert v["by_position"]["L"]["totals"] == {"approach": 24, "grasp": 17, "wrong_cube": 0}
    assert v["by_position"]["R"]["totals"] == {"approach": 16, "grasp": 11, "wrong_cube": 0}
    # Tables 15 / 16, implicit: known 22, 15, 2 wrong; unknown 21, 14, 3; left 24, 22, 0; right 19, 7, 5
    assert i["by_familiarity"]["known"]["totals"] == {"approach": 22, "grasp": 15, "wrong_cube": 2}
    assert i["by_familiarity"]["unknown"]["totals"] == {"approach": 21, "grasp": 14, "wrong_cube": 3}
    assert i["by_position"]["L"]["totals"] == {"approach": 24, "grasp": 22, "wrong_cube": 0}
    assert i["by_position"]["R"]["totals"] == {"approach": 19, "grasp": 7, "wrong_cube": 5}
    assert i["rates"]["wrong_cube"] == pytest.approx(5 / 48)           # 10.4%
    assert v["by_pair"]["orange/red"]["familiarity"] == "K/U" and v["by_pair"]["red/orange"]["familiarity"] == "U/K"
    md = tables.render_markdown(s, ev.SPEC)
    # Table 13 row for Orange / Red: vanilla 4/4 0/4 4/8, implicit 4/4 2/4 6/8
    assert "| Orange / Red | K/U | 4/4 | 0/4 | 4/8 | 4/4 | 2/4 | 6/8 |" in md
    assert "| Total |  | 24/24 (100.0%) | 16/24 (66.7%) | 40/48 (83.3%) | 24/24 (100.0%) | 19/24 (79.2%) | 43/48 (89.6%) |" in md


def test_black_is_known_and_other_colours_unknown():
    assert ev.familiarity("black") == "known" and ev.familiarity("blue") == "known"
    assert ev.familiarity("red") == "unknown" and ev.familiarity("yellow") == "unknown"
    import sim                                   # report keeps its own copies so it runs without the toy world
    assert tuple(sim.TASKS) == ev.TASKS and set(sim.TRAIN_COLOURS) == set(ev.KNOWN_COLOURS)


# ---------------------------------------------------------------- intervals

def test_wilson_against_hand_computation():
    # Wilson: (p + z^2/2n -/+ z sqrt(p(1-p)/n + z^2/4n^2)) / (1 + z^2/n), z = 1.959964, z^2 = 3.841459.
    # 12/16: p = .75, denom = 1.240091, centre = (.75 + .120046)/1.240091 = .701598,
    #        half = 1.959964 * sqrt(.01171875 + .00375143) / 1.240091 = .196585  ->  [.5050, .8982]
    lo, hi = ev.wilson(12, 16)
    assert lo == pytest.approx(0.5050, abs=2e-4) and hi == pytest.approx(0.8982, abs=2e-4)
    # 0/16: centre = half = .120046/1.240091 = .096804 -> [0, .1936];  16/16 -> [.8064, 1]
    assert ev.wilson(0, 16) == pytest.approx([0.0, 0.1936], abs=2e-4)
    assert ev.wilson(16, 16) == pytest.approx([0.8064, 1.0], abs=2e-4)
    # 10/12 (P(drop | acq) of Table 3): p = .833333, denom = 1.320122, centre = (.833333+.160061)/1.320122 = .752502,
    #        half = 1.959964 * sqrt(.011574 + .006669) / 1.320122 = .200537  ->  [.5520, .9530]
    assert ev.wilson(10, 12) == pytest.approx([0.5520, 0.9530], abs=2e-4)
    # partial credit, fractional k = 5.5 of 16: p = .34375, centre = (.34375 + .120046)/1.240091 = .374002,
    #        half = 1.959964 * sqrt(.014099 + .003751) / 1.240091 = .211163  ->  [.1628, .5852]
    s = ev.summarise(SEL_BOX)["Explicit Selected Layers"]["cloth-corner-box"]
    assert s["ci95"]["grasp"] == pytest.approx([0.1628, 0.5852], abs=2e-4)
    assert s["ci95"]["target_id"] == pytest.approx(ev.wilson(14, 16))
    assert ev.wilson(0, 0) is None


# ---------------------------------------------------------------- side-by-side Markdown and bold best

def test_markdown_side_by_side_marks_best_per_column():
    md = tables.render_markdown(ev.summarise(SEL_BOX + BASE_BOX), ev.SPEC)
    # Table 17 Total rows: selected layers best on Target ID and Grasp, baseline best on Placement
    assert "| Total | **14/16 (87.5%)** | **5.5/16 (34.4%)** | 11/16 (68.8%) |" in md
    assert "| Total | 4/16 (25.0%) | 1/16 (6.3%) | **13/16 (81.3%)** |" in md
    # Table 18: lower uncredited placement is better -> 5.5/16 bold, 12/16 not
    assert "| **5.5/16** |" in md and "| 12/16 |" in md
    assert "Grasp \\| ID" in md  # pipe escaped so the table keeps its columns
    for table in md.split("\n\n"):
        rows = [r for r in table.splitlines() if r.startswith("|")]
        if rows:
            widths = {r.replace("\\|", "").count("|") for r in rows}
            assert len(widths) == 1, table


def test_single_model_or_ties_have_no_bold():
    assert "**" not in tables.render_markdown(ev.summarise(ORANGE), ev.SPEC)
    twin = [dict(r, model="Copy") for r in ORANGE]
    assert "**" not in tables.render_markdown(ev.summarise(ORANGE + twin), ev.SPEC)


# ---------------------------------------------------------------- bad input and the CLI

def test_malformed_lines_reported_with_numbers_rest_counted(tmp_path, capsys):
    p = tmp_path / "trials.jsonl"
    good = SEL_BOX[:3]
    with open(p, "w") as f:
        f.write(json.dumps(good[0]) + "\n")
        f.write("{not json\n")                                                       # line 2
        f.write(json.dumps(good[1]) + "\n")
        f.write(json.dumps(dict(good[2], grasp=0.7)) + "\n")                         # line 4: not 0/0.5/1
        f.write("\n")
        f.write(json.dumps({k: v for k, v in good[2].items() if k != "placement"}) + "\n")  # line 6
        f.write(json.dumps(dict(good[2], task="folding")) + "\n")                    # line 7
        f.write(json.dumps(good[2]) + "\n")
    trials, problems = ev.read_trials([str(p)])
    assert len(trials) == 3
    assert [q.split(":")[1] for q in problems] == ["2", "4", "6", "7"]
    assert "0.7" in problems[1] and "placement" in problems[2] and "folding" in problems[3]
    out_json = tmp_path / "summary.json"
    ev.main(["report", str(p), "--json", str(out_json)])
    r = capsys.readouterr()
    assert f"{p}:2:" in r.err and f"{p}:7:" in r.err and "4 malformed" in r.err
    summary = json.loads(out_json.read_text())
    assert summary["Explicit Selected Layers"]["cloth-corner-box"]["n"] == 3
    assert "## cloth-corner-box" in r.out


def test_cli_several_files_and_errors(tmp_path, capsys):
    a, b = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    write_jsonl(a, VAN_MC + ORANGE)
    write_jsonl(b, IMP_MC)
    out_json = tmp_path / "s.json"
    ev.main(["report", str(a), str(b), "--json", str(out_json)])
    s = json.loads(out_json.read_text())
    assert list(s) == ["Vanilla X-VLA", "Implicit X-VLA"] and set(s["Vanilla X-VLA"]) == {"pickplace-multicolor",
                                                                                             "pickplace-orange"}
    mc = s["Implicit X-VLA"]["pickplace-multicolor"]
    assert set(mc) >= {"n", "totals", "rates", "ci95", "per_config", "by_familiarity", "by_position"}
    assert mc["per_config"]["orange/red"] == {"n": 8, "totals": {"approach": 6, "grasp": 3, "wrong_cube": 2}}
    assert "nope.jsonl" in refused(capsys, ev.main, ["report", str(tmp_path / "nope.jsonl")])
    junk = tmp_path / "junk.jsonl"
    junk.write_text("hello\n[1, 2]\n")
    with pytest.raises(SystemExit) as e:
        ev.main(["report", str(junk)])
    err = capsys.readouterr().err
    assert e.value.code == 2 and ":1:" in err and ":2:" in err and "no valid trials" in err


def test_non_utf8_deeply_nested_and_unprintable_lines_are_skipped_with_file_line(tmp_path, capsys):
    """One such line is skipped with FILE:LINE, not a traceback (UnicodeDecodeError / RecursionError) losing all."""
    p = tmp_path / "t.jsonl"
    good = [json.dumps(r).encode() for r in SEL_BOX[:2]]
    p.write_bytes(b"\n".join([good[0], b'{"model": "caf\xe9"}', b"[" * 100000 + b"]" * 100000,
                              json.dumps(dict(SEL_BOX[2], model="\ud800")).encode(), good[1]]) + b"\n")
    trials, problems = ev.read_trials([str(p)])
    assert len(trials) == 2 and [q.split(":")[1] for q in problems] == ["2", "3", "4"]
    assert "not UTF-8 text (byte 0xe9 at column 15)" in problems[0] and "nested too deeply" in problems[1]
    summary = ev.cmd_report(ev.build_parser().parse_args(["report", str(p)]))
    assert summary["Explicit Selected Layers"]["cloth-corner-box"]["n"] == 2
    assert f"{p}:3:" in capsys.readouterr().err


def test_config_1_and_string_1_are_one_configuration():
    """per_config keys are text, so 1 and "1" are one configuration and never overwrite each other."""
    recs = [dict(SEL_BOX[0], config=1, trial=0), dict(SEL_BOX[1], config="1", trial=1), dict(SEL_BOX[4], config=2)]
    s = ev.summarise([ev.validate_trial(r) for r in recs])["Explicit Selected Layers"]["cloth-corner-box"]
    # SEL_BOX[0], [1]: target_id 1, 1; grasp 1, 1; placement 1, 1.  SEL_BOX[4]: 1, 1, 1 (config 2's first trial)
    assert s["per_config"] == {"1": {"n": 2, "totals": {"target_id": 2, "grasp": 2.0, "placement": 2}},
                               "2": {"n": 1, "totals": {"target_id": 1, "grasp": 1.0, "placement": 1}}}
    assert sum(c["n"] for c in s["per_config"].values()) == s["n"] == 3
    assert list(ev.summarise([dict(r, config=c) for r, c in zip(SEL_BOX, [10, 9, "b", "a"])])[
        "Explicit Selected Layers"]["cloth-corner-box"]["per_config"]) == ["9", "10", "a", "b"]


def test_report_refuses_its_own_input_and_foreign_files(tmp_path, capsys):
    """`report X --json X` is refused (it would overwrite its input); --json over another kind of file needs --force."""
    x, foreign, summ = tmp_path / "x.jsonl", tmp_path / "config.json", tmp_path / "s.json"
    write_jsonl(x, ORANGE)
    foreign.write_text('{"hidden": 64}\n')
    before = x.read_bytes()
    assert "is also an input" in refused(capsys, ev.main, ["report", str(x), "--json", str(x)])
    assert "is also an input" in refused(capsys, ev.main, ["report", str(x), "--json", str(x), "--force"])
    assert "other than an eval.py summary" in refused(capsys, ev.main, ["report", str(x), "--json", str(foreign)])
    assert "is a folder" in refused(capsys, ev.main, ["report", str(x), "--json", str(tmp_path)])
    assert x.read_bytes() == before and foreign.read_text() == '{"hidden": 64}\n'
    ev.main(["report", str(x), "--json", str(summ)])
    ev.main(["report", str(x), "--json", str(summ)])                    # its own kind: replaced without --force
    ev.main(["report", str(x), "--json", str(foreign), "--force"])
    assert json.loads(foreign.read_text())["Vanilla X-VLA"]["pickplace-orange"]["n"] == 16
    assert sorted(os.listdir(tmp_path)) == ["config.json", "s.json", "x.jsonl"]     # no temporary files left


def test_sim_writers_refuse_what_is_not_theirs(tmp_path, capsys):
    """--out / --json / --filmstrip of `eval.py sim` refuse an input, a folder or a file of another kind (unless
    --force), before any trial is run; nothing already there changes."""
    notes, log = tmp_path / "notes.txt", tmp_path / "t.jsonl"
    notes.write_text("my notes\n")
    base = ["sim", "--policy", "expert", "--task", "cloth-corner-box", "--trials", "1", "--time-limit", "1"]
    run = lambda *extra: ev.main(base + list(extra))
    assert "other than a trial log" in refused(capsys, run, "--out", str(notes), "--append")
    assert "is a folder" in refused(capsys, run, "--out", str(tmp_path))
    assert "is also an input" in refused(capsys, run, "--out", str(log), "--json", str(log))
    assert "other than a PNG image" in refused(capsys, run, "--out", str(log), "--filmstrip", str(notes))
    assert "other than an eval.py summary" in refused(capsys, run, "--out", str(log), "--json", str(notes))
    assert notes.read_text() == "my notes\n" and not log.exists()
    run("--out", str(log))
    assert "exists; pass --append" in refused(capsys, run, "--out", str(log))
    run("--out", str(log), "--append", "--trials", "2")     # its own kind: added to (trial 0, there, is not rerun)
    assert len(log.read_text().splitlines()) == 2
    run("--out", str(notes), "--force")                                 # replaced on request
    assert [ev.validate_trial(json.loads(l))["model"] for l in notes.read_text().splitlines()] == ["expert"]


SIM = ["sim", "--policy", "expert", "--task", "cloth-corner-box"]
ROBOT = ["robot", "--policy", "rest", "--task", "pickplace-orange", "--port", "emulated"]
OFFLINE = ["offline", "--ckpt", ROOT, "--data", ROOT]


@pytest.mark.parametrize("argv, says", [
    (SIM + ["--trials", "0"], "--trials 0"), (SIM + ["--trials", "abc"], "'abc'"), (SIM + ["--replan", "0"], "--replan 0"),
    (SIM + ["--replan", "31"], "--replan 31 exceeds the policy's chunk of 30"), (SIM + ["--batch", "0"], "--batch 0"),
    (SIM + ["--workers", "-2"], "--workers -2"), (SIM + ["--seed", "-1"], "--seed -1"),
    (SIM + ["--time-limit", "0"], "--time-limit 0"), (SIM + ["--time-limit", "nan"], "--time-limit nan"),
    (SIM + ["--light", "1", "inf"], "--light inf"), (SIM + ["--cam-jitter", "-0.1"], "--cam-jitter -0.1"),
    (SIM + ["--colour-temp", "0"], "--colour-temp 0"), (SIM + ["--image-size", "8"], "--image-size 8"),
    (SIM + ["--film-trials", "0"], "--film-trials 0"), (SIM + ["--threads", "0"], "--threads 0"),
    (SIM + ["--device", "gpu"], "--device 'gpu'"), (SIM + ["--name", ""], "--name must not be empty"),
    (["sim", "--policy", "expert", "--task", "folding"], "'folding'"),
    (SIM + ["--layouts", "train-colours"], "--layouts train-colours is for pickplace-multicolor"),
    (["sim", "--task", "cloth-corner-box"], "--ckpt DIR is required"),
    (["sim", "--task", "cloth-corner-box", "--ckpt", "/nonexistent/ck"], "--ckpt /nonexistent/ck is not a folder"),
    (ROBOT + ["--control-hz", "0"], "--control-hz 0"), (ROBOT + ["--home-seconds", "-1"], "--home-seconds -1"),
    (ROBOT + ["--cameras", "wrist=fake"], "--cameras wrist=fake"), (ROBOT + ["--cameras", "left=/dev/video0"], "left="),
    (ROBOT + ["--calibration", "/nonexistent/cal.json"], "--calibration /nonexistent/cal.json does not exist"),
    (ROBOT[:-1] + ["/dev/ttyNOPE9"], "--port /dev/ttyNOPE9 does not exist"), (ROBOT + ["--replan", "0"], "--replan 0"),
    (OFFLINE + ["--batch-size", "0"], "--batch-size 0"), (OFFLINE + ["--max-batches", "0"], "--max-batches 0"),
    (["offline", "--ckpt", ROOT, "--data", "/nonexistent/ds"], "--data /nonexistent/ds is not a folder"),
    (OFFLINE + ["--dino-weights", "/nonexistent/w.pth"], "--dino-weights /nonexistent/w.pth does not exist"),
    (["report", "/nonexistent/t.jsonl"], "/nonexistent/t.jsonl' does not exist")])
def test_every_value_flag_is_checked_before_any_work(argv, says, capsys, tmp_path, monkeypatch):
    """Each bad value is refused in one line naming it, exit code 2, before anything runs or is written."""
    monkeypatch.chdir(tmp_path)                                         # a default --out would land here
    assert says in refused(capsys, ev.main, argv)
    assert os.listdir(tmp_path) == []


def test_cli_refusal_is_one_line_and_exit_code_2():
    r = subprocess.run([sys.executable, os.path.join(ROOT, "eval.py")] + SIM + ["--trials", "-3"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [
        "eval.py sim: --trials -3 is out of range; give a number from 1 to 100000"], r.stderr


# ---------------------------------------------------------------- hierarchical bootstrap over training seeds

def seeded(model, seed, target_ids, grasps):
    return [{"model": model, "task": "cloth-corner-box", "config": i % 4, "trial": i, "train_seed": seed,
             "target_id": t, "grasp": g, "placement": t} for i, (t, g) in enumerate(zip(target_ids, grasps))]


def boot_part(d):
    """The bootstrap's part of a comparison (the seed-level t interval beside it: tests/test_study_stats.py)."""
    return {k: d[k] for k in ("diff", "ci95", "excludes_0")}


def test_bootstrap_identical_variants_straddle_zero():
    ctrl = [r for s in range(3) for r in seeded("control", s, [1, 0, 1, 0] * 10, [1, 0, 0.5, 0] * 10)]
    same = [dict(r, model="same") for r in ctrl]
    b = study_stats.bootstrap_vs_control(ctrl + same, "control", ev.SPEC)["same"]
    assert (b["seeds"], b["trials"], b["paired"]) == (3, 120, True)
    for m in ("target_id", "grasp", "grasp_given_id", "final_placement"):    # paired: every replicate draws the
        assert boot_part(b[m]) == dict(diff=0.0, ci95=[0.0, 0.0], excludes_0=False), (m, b[m])   # same trials
        assert b[m]["t95"] == [0.0, 0.0] and not b[m]["significant"]
    # the same scores under other trial numbers: no pairing, so the two are drawn apart and the interval opens
    apart = [dict(r, trial=r["trial"] + 1000) for r in same]
    u = study_stats.bootstrap_vs_control(ctrl + apart, "control", ev.SPEC)["same"]
    assert u["paired"] is False
    for m in ("target_id", "grasp", "grasp_given_id", "final_placement"):
        assert u[m]["diff"] == 0.0 and u[m]["ci95"][0] < 0 < u[m]["ci95"][1] and not u[m]["excludes_0"], (m, u[m])
    again = study_stats.bootstrap_vs_control(ctrl + apart, "control", ev.SPEC)["same"]
    assert again == u                                                   # fixed RNG seed: reproducible


def test_paired_bootstrap_separates_a_small_shared_gain_that_seed_spread_hides():
    # control's Target ID differs a lot between training seeds (20%, 50%, 80%); the variant identifies 3 more of
    # each seed's 40 trials (+7.5 points on every seed). Paired (same lineages, same trials), the seed spread
    # cancels: every replicate's difference is a mean of per-trial gains in {0, 1} -> [+2.5, +15] or so, > 0.
    # Unpaired, the seed-to-seed sd of about 30 points swamps the gain and the interval straddles 0.
    ctrl, var = [], []
    for s, k in enumerate((8, 20, 32)):
        ids = [1] * k + [0] * (40 - k)
        ctrl += seeded("control", s, ids, ids)
        var += seeded("v", s, [1] * (k + 3) + [0] * (37 - k), ids)
    p = study_stats.bootstrap_vs_control(ctrl + var, "control", ev.SPEC)["v"]["target_id"]
    assert p["diff"] == pytest.approx(0.075) and p["excludes_0"] and 0.0 < p["ci95"][0] < 0.075 < p["ci95"][1]
    apart = [dict(r, trial=r["trial"] + 1000) for r in var]
    u = study_stats.bootstrap_vs_control(ctrl + apart, "control", ev.SPEC)["v"]["target_id"]
    assert u["diff"] == pytest.approx(0.075) and not u["excludes_0"] and u["ci95"][0] < -0.1


def test_bootstrap_large_difference_excludes_zero_and_seed_spread_widens_it():
    ctrl = [r for s in range(3) for r in seeded("control", s, [1, 0, 0, 0] * 25, [0] * 100)]      # ID 25%, grasp 0
    good = [r for s in range(3) for r in seeded("good", s, [1, 1, 1, 0] * 25, [1, 1, 0, 0] * 25)]  # ID 75%, grasp 50%
    b = study_stats.bootstrap_vs_control(ctrl + good, "control", ev.SPEC)["good"]
    assert b["target_id"]["diff"] == pytest.approx(0.5) and b["target_id"]["excludes_0"]
    assert b["grasp"]["diff"] == pytest.approx(0.5) and b["grasp_given_id"]["diff"] == pytest.approx(2 / 3)
    lo, hi = b["target_id"]["ci95"]
    # trials alone: sd of a difference of two 300-trial proportions = sqrt(.75*.25/300 * 2) = 0.035 -> about +/-0.07
    assert 0.40 < lo < 0.46 and 0.54 < hi < 0.60
    # the same trials, but seed 0 of "good" never identifies: seeds now disagree and the interval must widen
    spread = [dict(r, target_id=0) if r["train_seed"] == 0 else r for r in good]
    w = study_stats.bootstrap_vs_control(ctrl + spread, "control", ev.SPEC)["good"]["target_id"]
    assert w["ci95"][1] - w["ci95"][0] > 2 * (hi - lo)


def test_bootstrap_single_seed_is_a_trial_bootstrap():
    one = seeded("control", 0, [1] * 10, [1] * 10) + seeded("v", 0, [1] * 10, [0] * 10)  # no spread within a seed
    b = study_stats.bootstrap_vs_control(one, "control", ev.SPEC)["v"]
    assert b["seeds"] == 1 and b["target_id"]["ci95"] == [0.0, 0.0] and b["grasp"]["ci95"] == [-1.0, -1.0]
    with pytest.raises(ValueError, match="control 'nope' has no trials"):
        study_stats.bootstrap_vs_control(one, "nope", ev.SPEC)


def test_bootstrap_refuses_a_task_without_grasp_and_leaves_undefined_ratios_none():
    orange = [{"model": m, "task": "pickplace-orange", "config": 0, "trial": i, "acquisition": 1, "drop": 0}
              for m in ("control", "v") for i in range(4)]
    with pytest.raises(ValueError, match="pickplace-orange has no grasp stage .*acquisition, drop"):
        study_stats.bootstrap_vs_control(orange, "control", ev.SPEC)
    never = seeded("control", 0, [0] * 10, [0] * 10) + seeded("v", 0, [1] * 10, [1] * 10)   # control: 0/0 IDs
    b = study_stats.bootstrap_vs_control(never, "control", ev.SPEC)["v"]
    assert boot_part(b["grasp_given_id"]) == dict(diff=None, ci95=None, excludes_0=False)
    assert boot_part(b["target_id"]) == dict(diff=1.0, ci95=[1.0, 1.0], excludes_0=True)
    assert b["target_id"]["t95"] is None and not b["target_id"]["significant"]    # one seed: no interval over seeds


# ---------------------------------------------------------------- closed loop in the toy world (sim.py)

@pytest.fixture
def one_thread():
    """Tiny tensors: one intra-op thread, far faster when other processes share the cores."""
    import torch
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def stage_rates(records, task):
    return {s: sum(r[s] for r in records) / len(records) for s in ev.STAGES[task]}


@pytest.mark.parametrize("task", ["pickplace-orange", "pickplace-multicolor", "cloth-corner-box", "cloth-corner-fold"])
def test_expert_scores_at_least_95_percent_on_every_stage(task):
    import sim
    n_layouts = len(sim.eval_layouts(task))
    records, _ = ev.rollout(task, ev.ExpertPolicy(), trials=n_layouts, seed=0, progress=False)  # each layout once
    assert sorted({str(r["config"]) for r in records}) == sorted(str(c) for c, _ in sim.eval_layouts(task))
    rates = stage_rates(records, task)
    for s, v in rates.items():
        if s == "wrong_cube":
            assert v <= 0.05, rates
        else:
            assert v >= 0.95, (s, rates, records)
    trials, problems = [], []
    for r in records:                                    # a valid trial line (docs/conventions.md "Trial logs")
        trials.append(ev.validate_trial(json.loads(json.dumps(r))))
    assert ev.summarise(trials)["expert"][task]["n"] == n_layouts


def test_train_colour_layouts_command_every_training_colour_on_both_sides():
    """--layouts train-colours (the learning check): the 12 ordered pairs of orange/blue/black x L/R, each set up
    as named (the commanded cube on that side) and solved by the expert."""
    import sim
    plan = ev.trial_plan("pickplace-multicolor", 12, "train-colours")
    assert {(kw["commanded"], kw["distractor"], kw["side"]) for _, kw, _ in plan} == {
        (c, d, s) for c in ("orange", "blue", "black") for d in ("orange", "blue", "black") if c != d for s in "LR"}
    records, _ = ev.rollout("pickplace-multicolor", ev.ExpertPolicy(), trials=12, seed=0, progress=False,
                            layouts="train-colours")
    for r, (name, kw, _) in zip(records, plan):
        assert r["config"] == name and (r["commanded"], r["distractor"], r["side"]) == (kw["commanded"],
                                                                                        kw["distractor"], kw["side"])
    assert sum(r["approach"] for r in records) == 12 and sum(r["wrong_cube"] for r in records) == 0
    with pytest.raises(ValueError, match="multicolour layouts"):
        ev.trial_plan("cloth-corner-box", 4, "train-colours")


@pytest.mark.parametrize("task", ["pickplace-orange", "pickplace-multicolor", "cloth-corner-box", "cloth-corner-fold"])
def test_rest_pose_scores_zero_on_acquisition_and_target_stages(task):
    records, _ = ev.rollout(task, ev.RestPolicy(), trials=2, seed=1, time_limit=4.0, progress=False)
    first = {"pickplace-orange": ("acquisition", "drop"), "pickplace-multicolor": ("approach", "grasp", "wrong_cube"),
             "cloth-corner-box": ("target_id", "grasp", "placement"), "cloth-corner-fold": ("target_id", "grasp", "fold")}
    for r in records:
        assert all(r[s] == 0 for s in first[task]), r
        assert r["steps"] == 30                          # 4 s time limit at the 7.5 Hz control rate


class CountingPolicy:
    """Records every batched call; returns the rest pose so episodes are cheap."""
    name, needs_obs = "counting", True

    def __init__(self):
        self.rest, self.calls = ev.RestPolicy(chunk=30), []

    def act(self, worlds, observations):
        self.calls.append((len(worlds), [w.t for w in worlds], [o["instruction"] for o in observations]))
        return self.rest.act(worlds, observations)

    def finished(self, world):
        return False


def test_replanning_batching_and_time_limit():
    p = CountingPolicy()
    records, frames = ev.rollout("pickplace-multicolor", p, trials=5, replan=7, time_limit=4.0, batch=3,
                                 progress=False, film=2, film_every=10)
    # 5 trials in lockstep groups of 3 and 2; 30 steps each, re-planned at t = 0, 7, 14, 21, 28 -> 5 calls per group
    assert [c[0] for c in p.calls] == [3] * 5 + [2] * 5
    assert [c[1][0] for c in p.calls[:5]] == [0, 7, 14, 21, 28]
    assert all(r["steps"] == 30 and r["replan"] == 7 for r in records)
    # trials cycle over the 12 multicolour layouts; the instruction names the commanded colour (Table 1)
    assert [r["config"] for r in records] == ["orange/blue-L", "orange/blue-R", "blue/orange-L", "blue/orange-R",
                                              "orange/red-L"]
    assert p.calls[0][2][2] == "Pick up blue cube and place inside white box"
    assert sorted(frames) == [0, 1] and [t for t, _ in frames[0]] == [0, 10, 20, 30]


def test_worker_processes_give_the_same_records():
    import functools
    one, _ = ev.rollout("cloth-corner-fold", ev.ExpertPolicy(), trials=3, batch=2, progress=False, time_limit=6.0)
    two, _ = ev.rollout("cloth-corner-fold", ev.ExpertPolicy(), trials=3, batch=2, progress=False, time_limit=6.0,
                        workers=2, make_policy_fn=functools.partial(ev.ExpertPolicy))
    assert one == two and [r["trial"] for r in two] == [0, 0, 0] and [r["config"] for r in two] == [0, 1, 2]


def tiny_checkpoint(path, **data_extra):
    """A random tiny X-VLA saved the way train.py saves one (model config, proprio stats, domain id, data view)."""
    import torch
    from machinery.checkpoints import save_xvla
    from model import XVLA, XVLAConfig
    torch.manual_seed(0)
    cfg = XVLAConfig.preset("tiny")
    save_xvla(str(path), XVLA(cfg), config_extra={
        "norm_stats": {"proprio_mean": [0.0] * 20, "proprio_std": [1.0] * 20}, "domain_id": cfg.num_domains - 1,
        "data": dict({"max_len": 50, "wrist_camera": "observation.images.wrist", "image_size": cfg.image_size},
                     **data_extra)})
    return str(path)


def test_sim_cli_with_a_checkpoint_writes_jsonl_report_and_filmstrip(tmp_path, one_thread, capsys):
    ck = tiny_checkpoint(tmp_path / "ck")
    out, js, film = tmp_path / "t.jsonl", tmp_path / "s.json", tmp_path / "film.png"
    args = ev.build_parser().parse_args(["sim", "--ckpt", ck, "--task", "cloth-corner-box", "--trials", "3",
                                         "--time-limit", "2", "--out", str(out), "--json", str(js),
                                         "--filmstrip", str(film), "--film-trials", "2", "--light", "0.6", "1.0"])
    summary, records = ev.cmd_sim(args)
    lines = out.read_text().splitlines()
    assert len(lines) == 6 and len(records) == 6           # 3 trials x 2 lighting levels, one line each
    assert set(summary) == {"ck light=0.6 jitter=0", "ck light=1 jitter=0"}
    assert json.loads(js.read_text())["ck light=1 jitter=0"]["cloth-corner-box"]["n"] == 3
    from PIL import Image
    for light in ("0.6", "1"):
        im = Image.open(str(tmp_path / f"film_l{light}_j0.png"))
        assert im.size == (3 * 64, 2 * (64 + 12))   # frames at t = 0, 12 and the last (15) x 2 trials + captions
    # refusing to overwrite: the file keeps its 6 lines
    assert "exists; pass --append" in refused(capsys, ev.cmd_sim, args)
    assert len(out.read_text().splitlines()) == 6


# ---------------------------------------------------------------- the real-arm loop against the emulated bus

def test_robot_dry_run_on_the_emulated_bus(tmp_path, one_thread):
    import robot
    from machinery.calibration import MOTOR_IDS, MOTOR_NAMES
    ck = tiny_checkpoint(tmp_path / "ck")
    out = tmp_path / "robot.jsonl"
    answers = iter(["", "1", "0", "1",          # trial 0 of orange/blue-L: run, approach 1, grasp 0, wrong 0... (1)
                    "s",                        # skip the next trial
                    "", "x", "0", "0", "0",     # a bad answer is asked again
                    "q"])                       # quit: torque off, records kept
    printed = []
    args = ev.build_parser().parse_args(["robot", "--ckpt", ck, "--task", "pickplace-multicolor", "--port", "emulated",
                                         "--dry-run", "--time-limit", "0.5", "--home-seconds", "0.5", "--out", str(out)])
    path, emu = ev.cmd_robot(args, input_fn=lambda prompt: next(answers), print_fn=printed.append)
    recs = [json.loads(l) for l in out.read_text().splitlines()]
    assert [(r["config"], r["approach"], r["grasp"], r["wrong_cube"]) for r in recs] == [
        ("orange/blue-L", 1, 0, 1), ("blue/orange-L", 0, 0, 0)]
    assert recs[0]["commanded"] == "orange" and recs[0]["side"] == "L" and recs[0]["dry_run"] is True
    assert [ev.validate_trial(r)["approach"] for r in recs] == [1, 0]
    goals = [p for p in printed if "dry-run goal" in p]
    assert len(goals) == 2 * (15 + 15)          # 0.5 s at 30 Hz + 0.5 s back home, per trial
    assert emu.goal_log == []                   # nothing was sent: the arm never moved
    ids = [MOTOR_IDS[n] for n in MOTOR_NAMES]
    assert all(emu._get(i, "Torque_Enable") == 0 for i in ids)


def test_robot_emulated_arm_moves_and_torque_is_off_after(tmp_path, one_thread):
    import robot
    from machinery.calibration import MOTOR_IDS, MOTOR_NAMES
    answers = iter(["", "1", "1"])
    args = ev.build_parser().parse_args(["robot", "--policy", "rest", "--task", "pickplace-orange", "--port",
                                         "emulated", "--trials", "1", "--time-limit", "1", "--home-seconds", "1.5", "--out",
                                         str(tmp_path / "r.jsonl")])
    _, emu = ev.cmd_robot(args, input_fn=lambda prompt: next(answers), print_fn=lambda *a: None)
    raws = np.array([g[2] for g in emu.goal_log])
    assert len(raws) > 0 and np.ptp(raws) > 50   # goals went over the bus and changed (the arm moved)
    q, _ = emu.true_joints()                     # the emulator powers on at robot.REST_Q; after the trial the
    assert np.allclose(robot.fk(q)[:3, 3], robot.fk(robot.REST_Q)[:3, 3], atol=0.01)   # arm is driven back there
    assert all(emu._get(MOTOR_IDS[n], "Torque_Enable") == 0 for n in MOTOR_NAMES)
    rec = json.loads((tmp_path / "r.jsonl").read_text())
    assert (rec["acquisition"], rec["drop"], rec["robot"]) == (1, 1, True)
    # quitting in the middle of scoring: nothing half-scored is written, the arm still drives home before torque off
    answers = iter(["", "1", "q"])
    _, emu = ev.cmd_robot(args, input_fn=lambda prompt: next(answers), print_fn=lambda *a: None)
    assert len((tmp_path / "r.jsonl").read_text().splitlines()) == 1
    q, _ = emu.true_joints()
    assert np.allclose(robot.fk(q)[:3, 3], robot.fk(robot.REST_Q)[:3, 3], atol=0.01)
    assert all(emu._get(MOTOR_IDS[n], "Torque_Enable") == 0 for n in MOTOR_NAMES)


def test_upsample_chunk_interpolates_poses_and_holds_the_gripper():
    c = np.zeros((2, 20))
    c[0, :3], c[1, :3] = [0.1, 0.0, 0.1], [0.2, 0.0, 0.1]
    c[:, 9] = [0.0, 1.0]
    u = real_arm.upsample_chunk(c, 4)
    assert u.shape == (8, 20)
    assert np.allclose(u[:4, 0], [0.1, 0.125, 0.15, 0.175]) and np.allclose(u[4:, 0], 0.2)
    assert list(u[:, 9]) == [0, 0, 0, 0, 1, 1, 1, 1]


# ---------------------------------------------------------------- offline validation losses

def test_offline_reproduces_train_py_validation(tmp_path, one_thread):
    """eval.py offline rebuilds the held-out view from the checkpoint alone (split, stats, tokenizer, domain id) and
    must give exactly the validation numbers train.py logged at the end of its run."""
    import data
    import train
    rng = np.random.default_rng(0)
    root = str(tmp_path / "toy")
    w = data.ToyWriter(root, "pickplace-orange", 7.5, (64, 64))
    for e in range(5):
        n = 12
        ee = np.zeros((n, 20), np.float32)
        ee[:, :3] = np.linspace([0.2, -0.1, 0.05], [0.25, 0.1, 0.15], n) + rng.normal(0, 0.005, (n, 3))
        ee[:, 3:9] = [1, 0, 0, 1, 0, 0]
        ee[:, 9] = np.arange(n) >= n // 2
        joints = np.cumsum(rng.normal(0, 2, (n, 6)), 0).astype(np.float32)
        img = rng.integers(0, 256, (n, 64, 64, 3), dtype=np.uint8)
        w.add({"observation.state": joints, "action": np.roll(joints, -1, 0), "observation.ee6d": ee,
               "action.ee6d": np.roll(ee, -1, 0), "observation.images.front": img,
               "observation.images.wrist": np.ascontiguousarray(img[:, ::-1])},
              "Pick up orange cube and place inside white box", seed=e)
    ck = str(tmp_path / "ck")
    train.run(train.parse_args(["--regime", "baseline", "--init", "scratch", "--data", root, "--out", ck,
                                "--steps", "1", "--batch-size", "4", "--val-every", "1", "--val-batches", "2",
                                "--log-every", "1", "--save-every", "1"]))
    logged = json.load(open(os.path.join(ck, "val.json")))[-1]
    args = ev.build_parser().parse_args(["offline", "--ckpt", ck, "--data", root, "--batch-size", "4",
                                         "--max-batches", "2", "--json", str(tmp_path / "off.json")])
    res = ev.cmd_offline(args)
    for k in ("position_loss", "rotate6D_loss", "gripper_loss"):
        assert res[k] == pytest.approx(logged[k], rel=1e-6), k
    assert res["samples"] == logged["samples"] and res["episodes"] == 1     # the one held-out episode of 5
    assert json.load(open(tmp_path / "off.json"))["position_loss"] == pytest.approx(res["position_loss"])
    every = ev.cmd_offline(ev.build_parser().parse_args(["offline", "--ckpt", ck, "--data", root, "--episodes", "all"]))
    assert every["episodes"] == 5 and every["samples"] == 5 * 12
