"""reproduce.py --study without training: the plan of every training seed, study.json written from
synthetic trial logs, every figure recomputed from study.json alone (eval.py report --study), significance
statements that agree with their intervals, the PNG, resuming from done-markers, and the flags' refusals."""
import json
import os
import shutil
from dataclasses import replace

import pytest
from PIL import Image

import eval as ev
from machinery import study_stats
import recipe
import reproduce
from conftest import refused
from reproduce import ReproConfig, build_study_plan

STUDY = ["baseline", "control", "implicit", "implicit-l10", "implicit-l100", "explicit-concat", "explicit-selected",
         "explicit-hidden-vlm", "control4k", "positive-concat", "positive-concat-steered", "positive-selected",
         "positive-selected-steered", "negative-selected", "negative-point-selected"]
CONTROLS = {"positive-concat": ("concat", "oracle-target"), "positive-selected": ("selected", "oracle-target"),
            "negative-selected": ("selected", "oracle-random-corner"),
            "negative-point-selected": ("selected", "oracle-random-point")}
VARIANTS = ["baseline", "control", "implicit", "explicit-concat", "explicit-concat-gated", "explicit-selected",
            "explicit-selected-gated", "explicit-hidden", "control4k"]


def _arg(cmd, flag):
    return cmd[cmd.index(flag) + 1]


def test_dry_run_plans_every_seed_from_data_generation_on(tmp_path, capsys):
    out = str(tmp_path / "study")
    plan = reproduce.main(["--study", "--dry-run", "--out", out])
    printed = capsys.readouterr().out
    # per seed: the 22 of the honest lineage, minus explicit-hidden's and the two gated fusions' 6, plus implicit at 2
    # more lambdas, the hidden control that trains the VLM, 4 controls (2 stages each) and 2 steering checks
    assert "192 stages" in printed and "32 per training seed x 6 seeds" in printed
    assert not os.path.exists(out)                                       # a dry run writes nothing
    names, outs = [s.name for s in plan], [s.out for s in plan]
    assert len(set(names)) == len(names) and len(set(outs)) == len(outs)
    for s in range(6):
        mine = [st for st in plan if st.name.startswith(f"seed-{s}/")]
        root = os.path.join(out, f"seed-{s}") + os.sep
        assert [st.name for st in mine[:3]] == [f"seed-{s}/data/ppo", f"seed-{s}/data/ccb", f"seed-{s}/adapt"]
        for st in mine:                                                  # the whole lineage inside OUT/seed-S
            assert st.out.startswith(root) and all(not c.startswith(out) or c.startswith(root) for c in st.cmd)
            if st.kind != "eval":
                assert _arg(st.cmd, "--seed") == str(s), st.name       # data and training seeded by S
        evals = [st for st in mine if st.kind == "eval"]
        assert [reproduce.variant_of(st) for st in evals] == STUDY
        explicit_stage = [st for st in mine if st.kind == "train" and st.name.split("/")[1] in
                          ("explicit-concat", "explicit-selected", "explicit-hidden-vlm", "control4k", *CONTROLS)]
        assert len(explicit_stage) == 8
        for st in explicit_stage:                  # one recipe (recipe.STUDY_EXPLICIT): the stage-1 checkpoint on
            v = st.name.split("/")[1]              # the baseline's budget; only runs that fuse a G hide Z sometimes
            assert _arg(st.cmd, "--init").endswith(os.path.join("ckpt", "distill", "ccb"))
            assert [_arg(st.cmd, f) for f in ("--steps", "--lr", "--lr-min", "--decay-steps", "--batch-size",
                                              "--val-every", "--save-every")] == \
                ["1000", "0.001", "0.0001", "2000", "16", "250", "250"]
            fuses = v in CONTROLS or v in ("explicit-concat", "explicit-selected")
            drop = "0.5" if "concat" in v else "0.25"           # concat reads G less readily (recipe.py)
            assert (_arg(st.cmd, "--vision-dropout") == drop) if fuses else "--vision-dropout" not in st.cmd
            assert ("--cache-z" in st.cmd) == (v != "explicit-hidden-vlm")      # exact only for a frozen VLM
            if "--cache-z" in st.cmd:        # one Z store per seed and task: same VLM (stage 1's), same data
                assert _arg(st.cmd, "--z-store") == os.path.join(root, "zstore", "ccb.safetensors")
            else:
                assert "--z-store" not in st.cmd
            if v in CONTROLS:                                            # the fusions' stage, G from the world
                assert (_arg(st.cmd, "--regime"), _arg(st.cmd, "--fusion"), _arg(st.cmd, "--guide-source")) == \
                    ("explicit", *CONTROLS[v])
        for st in evals:                                   # the same 64 sampled layouts everywhere
            assert (_arg(st.cmd, "--trials"), _arg(st.cmd, "--seed"), _arg(st.cmd, "--task"),
                    _arg(st.cmd, "--layouts")) == ("64", "0", "cloth-corner-box", "sampled")
            steered = reproduce.variant_of(st).endswith("-steered")
            assert ("--steer" in st.cmd) == steered       # the steering check: the positive control's checkpoint
            assert _arg(st.cmd, "--ckpt").endswith(os.path.join("ckpt", reproduce.variant_of(st).replace(
                "-steered", ""), "ccb"))
        for st in [st for st in mine if st.kind == "train" and st.name.split("/")[1].startswith("implicit-l")]:
            assert _arg(st.cmd, "--lambda-guide") == st.name.split("/")[1][len("implicit-l"):]   # 10, 100
        hv = next(st for st in mine if st.name == f"seed-{s}/explicit-hidden-vlm/ccb")
        assert "--train-vlm" in hv.cmd and _arg(hv.cmd, "--fusion") == "hidden"
    assert not [st for st in plan if st.kind == "check"]                 # no multicolour learning checks
    # the seeds interleaved stage by stage: every seed's data first, the last seed's lineage not left to the end
    assert [st.name for st in plan[:12]] == [f"seed-{s}/data/{t}" for t in ("ppo", "ccb") for s in range(6)]
    assert {st.meta["train_seed"] for st in plan[-6:]} == set(range(6))
    more = reproduce.main(["--study", "--dry-run", "--out", out, "--study-seeds", "4", "7", "--study-trials", "40",
                           "--study-multicolour", "--seed", "3"])
    ppm = [st for st in more if st.kind == "eval" and st.meta["task"] == "pickplace-multicolor"]
    assert [(st.meta["train_seed"], reproduce.variant_of(st)) for st in sorted(ppm, key=lambda st: st.meta[
        "train_seed"])] == [
        (s, v) for s in (4, 7) for v in ("baseline", "control", "implicit", "implicit-l10", "implicit-l100",
                                          "control4k", "positive-concat", "positive-selected")]
    mc_explicit = [st for st in more if st.kind == "train" and st.name.endswith(("control4k/ppm", "positive-concat/ppm",
                                                                                  "positive-selected/ppm"))]
    assert len(mc_explicit) == 6 and all(          # the cloth recipe, on the multicolour data with its early frames
        _arg(st.cmd, "--steps") == "1000" and _arg(st.cmd, "--init").endswith(os.path.join("distill", "ppm")) and
        _arg(st.cmd, "--early-frames") == "20" and ("--vision-dropout" in st.cmd) == ("positive" in st.name)
        for st in mc_explicit)
    steps = {st.name.split("/")[1]: _arg(st.cmd, "--steps") for st in more
             if st.kind == "train" and st.name.endswith("/ppm")}
    assert steps["baseline"] == str(recipe.TASKS["pickplace-multicolor"]["baseline/task"]["steps"])
    assert int(steps["control"]) * 5 == int(steps["implicit"]) * 5 == int(steps["baseline"])   # 20 %, as §7.2
    six = reproduce.main(["--study", "--dry-run", "--out", out, "--study-multicolour"])
    assert {st.meta["train_seed"] for st in six if st.meta.get("task") == "pickplace-multicolor"} == {0, 1, 2}
    assert {(_arg(st.cmd, "--trials"), _arg(st.cmd, "--seed")) for st in more if st.kind == "eval"} == {("40", "3")}
    assert not [st for st in more if st.kind == "check"]
    cut = reproduce.main(["--study", "--dry-run", "--out", out, "--study-variants", "control", "explicit-concat"])
    assert [st.name for st in cut if st.name.startswith("seed-2/")] == [f"seed-2/{n}" for n in (
        "data/ppo", "data/ccb", "adapt", "baseline/ccb", "distill/ccb", "control/ccb", "eval/control-ccb/ccb",
        "explicit-concat/ccb", "eval/explicit-concat-ccb/ccb")]     # only what the two need (explicit: from distill)


@pytest.mark.parametrize("argv, says", [
    (["--study", "--study-trials", "0"], "--study-trials 0 must be at least 1"),
    (["--study", "--study-seeds", "1", "1"], "--study-seeds 1 1 must be distinct"),
    (["--study", "--study-seeds", "-1"], "--study-seeds -1"), (["--study-trials", "50"], "add --study"),
    (["--study-multicolour"], "add --study"), (["--study", "--trials", "5"], "--study fixes"),
    (["--study", "--tasks", "cloth-corner-fold"], "--study fixes"),
    (["--study", "--study-variants", "implicit"], "must include control"),
    (["--study-variants", "control"], "add --study"), (["--study", "--study-variants", "dino"], "'dino'")])
def test_study_flags_are_refused_in_one_line(argv, says, tmp_path, capsys):
    assert says in refused(capsys, reproduce.main, ["--out", str(tmp_path / "run")] + argv)
    assert not os.listdir(tmp_path)


def scores(variant, seed, i):
    """Synthetic outcomes: control never identifies, implicit always places; baseline identifies every other trial,
    grasps half of those; explicit ones 75% identification except that seed 2 of explicit-hidden never does."""
    if variant == "control":
        return 0, 0.0, 0
    if variant == "implicit":
        return 1, 1.0, 1
    if variant == "baseline":
        return (1, 1.0 if i % 4 == 0 else 0.0, 0) if i % 2 == 0 else (0, 0.0, 0)
    if variant == "explicit-hidden" and seed == 2:
        return 0, 0.0, 0
    return (1, 0.5, 1) if i % 4 else (0, 0.0, 0)


# Validation L_act per (training-stage name, seed): the baseline's seeds spread (sd 0.01); control is 0.05 below
# its baseline on every seed (moved), implicit 0.002 above or below (not moved: signs differ, well inside the sd).
VAL_ACT = {"baseline": lambda s: 0.10 + 0.01 * s, "control": lambda s: 0.05 + 0.01 * s,
           "implicit": lambda s: 0.10 + 0.01 * s + (0.002 if s % 2 else -0.002)}


def fake_study(out, trials=20, seeds=(0, 1, 2), done=None):
    """A study plan whose finished stages have done-markers and, for evaluations, eval.py-like trial logs."""
    cfg = replace(ReproConfig.preset("tiny"), trials=trials)
    plan, _ = build_study_plan(cfg, out, seeds, variants=tuple(VARIANTS))        # the honest variants and refs
    for st in plan:
        if done is not None and not done(st):
            continue
        if st.kind == "train" and st.name.endswith("/ccb"):                # a val.json like train.py's
            os.makedirs(st.out, exist_ok=True)
            v, s = st.name.split("/")[1], st.meta["train_seed"]
            act = VAL_ACT.get(v, lambda s: 0.1)(s)
            with open(os.path.join(st.out, "val.json"), "w") as f:
                json.dump([dict(act=0.5, step=50), dict(act=act, total=act + 0.1, step=100)], f)
        if st.kind == "eval":
            os.makedirs(os.path.dirname(st.out), exist_ok=True)
            v, s = reproduce.variant_of(st), st.meta["train_seed"]
            with open(st.out, "w") as f:
                for i, (config, _, k) in enumerate(ev.trial_plan("cloth-corner-box", trials)):
                    t, g, p = scores(v, s, i)
                    near = 3 if t else (1 if i % 3 == 0 else 3)       # every third miss a wrong corner
                    f.write(json.dumps(dict(model=st.meta["model"], task="cloth-corner-box", config=config, trial=k,
                                            target_id=t, grasp=g, placement=p, seed=i, steps=10, target_corner=3,
                                            nearest_corner=near, attempt_to_target_cm=2.0 if t else 9.0)) + "\n")
        reproduce.write_json_atomic(dict(name=st.name, cmd=st.cmd, seconds=60.0, cpu_seconds=30.0, finished="now"),
                                    reproduce.marker_path(out, st))
    return cfg, plan


@pytest.fixture(scope="module")
def study(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("study"))
    cfg, plan = fake_study(out)
    res = reproduce.collect_study(plan, out, cfg, ["--study", "--out", out], (0, 1, 2), 0)
    return out, res


def test_study_json_holds_every_trial_and_the_machine(study):
    out, res = study
    js = json.load(open(os.path.join(out, "study.json")))
    assert js == json.loads(json.dumps(res))
    assert js["command"] == f"python reproduce.py --study --out {out}" and js["date"]
    assert js["commit"] is None or len(js["commit"]) == 40
    assert {"cpu", "cores", "torch", "platform"} <= set(js["machine"])
    assert js["config"]["seeds"] == [0, 1, 2] and js["config"]["trials"] == 20 and js["config"]["eval_seed"] == 0
    assert [v["variant"] for v in js["variants"]] == VARIANTS
    assert js["variants"][3]["compared_with"] == ["control", "control4k", "baseline"] and \
        js["variants"][2]["compared_with"] == ["control", "baseline"] and js["variants"][0]["compared_with"] == \
        ["control"]
    assert len(js["trials"]) == 9 * 3 * 20 and js["same_trial_plan"] == {"cloth-corner-box": True}
    for t in js["trials"]:
        assert {"variant", "train_seed", "eval_config", "trial", "trial_seed", "target_id", "grasp", "final",
                "final_stage"} <= set(t) and t["final_stage"] == "placement" and t["final"] == t["placement"]
    assert len(js["stages"]) == 66 and js["stages"]["seed-1/adapt"] == dict(seconds=60.0, cpu_seconds=30.0)


def test_misses_are_told_apart_from_the_trials_alone(study):
    """study.json keeps where each cloth attempt went; the misses table counts wrong corners and short reaches from
    it (the fake trials: a miss on trial i is a wrong corner when i is a multiple of 3)."""
    out, res = study
    js = json.load(open(os.path.join(out, "study.json")))
    assert all({"target_corner", "nearest_corner", "attempt_to_target_cm"} <= set(t) for t in js["trials"])
    for v, o in res["table"]["cloth-corner-box"]["misses"].items():
        mine = [t for t in js["trials"] if t["variant"] == v]
        misses = [t for t in mine if not t["target_id"]]
        wrong = sum(1 for t in misses if t["nearest_corner"] == 1)
        assert (o["trials"], o["misses"], o["wrong_corner"], o["short_reach"]) == (
            len(mine), len(misses), wrong, len(misses) - wrong), v
    assert "Target ID misses by kind" in open(os.path.join(out, "study.md")).read()


def test_table_matches_hand_computed_numbers(study):
    _, res = study
    t = res["table"]["cloth-corner-box"]
    imp, base, hid = (t["variants"][v] for v in ("implicit", "baseline", "explicit-hidden"))
    assert imp["target_id"]["value"] == 1.0 and imp["target_id"]["wilson95"] == pytest.approx(ev.wilson(60, 60))
    assert imp["target_id"]["ci95_seeds"] == [1.0, 1.0] and imp["target_id"]["seed_sd"] == 0.0
    assert base["target_id"]["value"] == 0.5 and base["grasp"]["value"] == 0.25          # 5 of 20 per seed
    assert base["grasp_given_id"]["value"] == 0.5 and base["grasp_given_id"]["n"] == 30
    assert hid["target_id"]["per_seed"] == [0.75, 0.75, 0.0] and hid["target_id"]["seed_min"] == 0.0
    assert hid["target_id"]["seed_sd"] == pytest.approx(0.4330127)                      # sd of (.75, .75, 0)
    assert hid["grasp_given_id"]["per_seed"] == [0.5, 0.5, None]                         # 7.5 / 15
    d = t["vs"]["control"]["implicit"]                                                     # all 1 vs all 0
    assert {k: d["target_id"][k] for k in ("diff", "ci95", "excludes_0", "t95", "significant")} == dict(
        diff=1.0, ci95=[1.0, 1.0], excludes_0=True, t95=[1.0, 1.0], significant=True)   # every seed +1: sd 0
    assert d["final_placement"]["diff"] == 1.0 and d["grasp_given_id"]["diff"] is None     # control's 0/0
    assert d["paired"] is True                       # same seeds, same trial numbers in every variant
    assert set(t["vs"]["control"]) == set(VARIANTS) - {"control"}
    assert set(t["vs"]["control4k"]) == {v for v in VARIANTS if v.startswith("explicit-")}
    assert set(t["vs"]["baseline"]) == set(VARIANTS) - {"baseline"}
    w = t["vs"]["control4k"]["explicit-concat"]["target_id"]       # identical trials, drawn together: exactly 0
    assert (w["diff"], w["ci95"], w["excludes_0"], w["t95"], w["significant"]) == (0.0, [0.0, 0.0], False, [0.0, 0.0],
                                                                                    False)
    b = t["vs"]["baseline"]["control"]["target_id"]                # 0.0 vs 0.5 on every seed, paired trials:
    assert b["diff"] == -0.5 and b["excludes_0"] and b["ci95"][1] < -0.25   # sd of the paired mean ~0.065
    h = t["vs"]["control4k"]["explicit-hidden"]["target_id"]          # seed 2 never identifies: wide, not signif.
    assert h["diff"] == pytest.approx(-0.25) and h["ci95"][0] < -0.5 and h["ci95"][1] >= 0 and not h["excludes_0"]
    # per-seed differences (0, 0, -0.75): mean -0.25, sd 0.433, t(0.975; 2) = 4.303 -> half-width 1.0757 (by hand)
    assert h["seed_mean"] == pytest.approx(-0.25) and h["t95"] == pytest.approx([-1.3257, 0.8257], abs=1e-4)
    assert h["mde80"] == pytest.approx((4.3027 + 1.0607) * 0.4330127 / 3 ** 0.5, abs=1e-3) and not h["significant"]


def test_validation_losses_against_the_baseline_by_seed(study):
    out, res = study
    assert {(e["variant"], e["train_seed"]) for e in res["val"]} >= {("baseline", 0), ("control", 2)}
    assert all(e["step"] == 100 for e in res["val"])                      # the last val.json entry, not the first
    vt = res["table"]["cloth-corner-box"]["val"]
    assert vt["per_seed"]["baseline"] == pytest.approx({"0": 0.10, "1": 0.11, "2": 0.12})
    assert vt["baseline_seed_sd"] == pytest.approx(0.01)                  # sd of (.10, .11, .12), ddof 1
    c, i = vt["vs_baseline"]["control"], vt["vs_baseline"]["implicit"]
    assert c["per_seed"] == pytest.approx([-0.05] * 3) and c["mean"] == pytest.approx(-0.05) and c["moved"]
    assert i["mean"] == pytest.approx(-0.002 / 3) and (i["min"], i["max"]) == pytest.approx((-0.002, 0.002))
    assert not i["moved"] and "baseline" not in vt["vs_baseline"]
    md = open(os.path.join(out, "study.md")).read()
    assert "| control | 0.0500 | 0.0600 | 0.0700 | -0.0500 [-0.0500, -0.0500] | yes |" in md
    assert "seed-to-seed sd (0.0100)" in md


def test_significance_statements_agree_with_the_intervals(study):
    out, res = study
    md = open(os.path.join(out, "study.md")).read()
    t = res["table"]["cloth-corner-box"]
    for ref, comp in t["vs"].items():
        for v, d in comp.items():
            for m in t["metrics"]:
                ci = d[m]["ci95"]
                assert d[m]["excludes_0"] == (ci is not None and (ci[0] > 0 or ci[1] < 0)), (ref, v, m)
                t95 = d[m]["t95"]
                both = d[m]["excludes_0"] and t95 is not None and (t95[0] > 0 or t95[1] < 0)
                assert d[m]["significant"] == both, (ref, v, m)
    lines = [l for l in md.splitlines() if l.startswith("- ")]
    assert len(lines) == 8 + 5 + 8
    assert "- implicit vs control (cloth-corner-box, 3 seeds, 60 trials): significantly higher Target ID, Grasp, " \
           "Final (Placement); no significant difference in Grasp | ID." in lines
    assert any(l.startswith("- explicit-concat vs control4k") and "no significant difference in Target ID, Grasp, "
               "Grasp | ID, Final (Placement)." in l for l in lines)
    assert "| implicit | 3 | 60 | +100.0 B[+100.0, +100.0] t[+100.0, +100.0] mde 0.0 significant |" in md


def test_report_recomputes_everything_from_study_json_alone(study, tmp_path, capsys):
    out, res = study
    alone = tmp_path / "copy"
    alone.mkdir()
    shutil.copy(os.path.join(out, "study.json"), alone / "study.json")        # no JSONL, no checkpoints, no markers
    capsys.readouterr()
    table = ev.main(["report", "--study", str(alone / "study.json")])
    cap = capsys.readouterr()
    assert json.loads(json.dumps(table)) == res["table"] and "equals the one stored" in cap.err
    assert (alone / "study.md").read_text() == open(os.path.join(out, "study.md")).read() == cap.out
    img = Image.open(alone / "study.png")
    img.verify()
    size = study_stats.study_plot_size(res["table"])
    assert Image.open(alone / "study.png").size == size == (860, 26 + 22 + 22 * 9 + 12)
    assert open(os.path.join(out, "study.png"), "rb").read() == (alone / "study.png").read_bytes()
    # a study.json whose stored table was tampered with is reported, not trusted
    js = json.load(open(alone / "study.json"))
    js["table"]["cloth-corner-box"]["variants"]["implicit"]["target_id"]["value"] = 0.5
    (alone / "study.json").write_text(json.dumps(js))
    ev.main(["report", "--study", str(alone / "study.json")])
    assert "DIFFERS FROM" in capsys.readouterr().err


def test_report_study_refusals(tmp_path, capsys):
    bad = tmp_path / "x.json"
    bad.write_text("{}")
    assert "is not a study.json" in refused(capsys, ev.main, ["report", "--study", str(bad)])
    assert "one of the two" in refused(capsys, ev.main, ["report"])
    (tmp_path / "study.json").write_text(json.dumps(dict(trials=[])))
    (tmp_path / "study.md").write_text("my notes")
    assert "other than a study table" in refused(capsys, ev.main, ["report", "--study", str(tmp_path / "study.json")])
    assert (tmp_path / "study.md").read_text() == "my notes"


def test_study_stopped_before_any_evaluation_writes_json_and_md_without_a_plot(tmp_path):
    out = str(tmp_path / "study")                                       # e.g. --until seed-0/baseline/ccb
    cfg, plan = fake_study(out, done=lambda st: st.kind != "eval" and st.name.startswith("seed-0/"))
    res = reproduce.collect_study(plan, out, cfg, ["--study", "--out", out], (0, 1, 2), 0)
    assert res["trials"] == [] and res["table"] == {} and len(res["stages"]) == 13   # 22 - 9 evaluations
    assert "No evaluation has finished yet" in open(os.path.join(out, "study.md")).read()
    assert json.load(open(os.path.join(out, "study.json")))["trials"] == []
    assert not os.path.exists(os.path.join(out, "study.png"))


def test_resume_reuses_finished_seed_stages(tmp_path, capsys):
    """Seed 0 finished, seed 1 up to its baseline: the rerun lists those as done and run_pipeline reuses their
    markers (starts nothing); a partial study already gives study.json with the finished evaluations."""
    out = str(tmp_path / "study")
    done = lambda st: st.name.startswith("seed-0/") or st.name in ("seed-1/data/ppo", "seed-1/data/ccb", "seed-1/adapt")
    cfg, plan = fake_study(out, trials=100, done=done)
    capsys.readouterr()
    reproduce.main(["--study", "--dry-run", "--out", out, "--study-seeds", "0", "1", "2",
                    "--study-variants", *VARIANTS])
    rows = [l.split()[:2] for l in capsys.readouterr().out.splitlines() if l.startswith("[")]
    assert [n for m, n in rows if m == "[done]"] == [st.name for st in plan if done(st)]
    logs = []
    timings = reproduce.run_pipeline(plan, out, log=logs.append, only=lambda n: done(next(
        st for st in plan if st.name == n)))
    assert len(timings) == 25 and all(t["reused"] for t in timings.values()) and all(l.startswith("[done]")
                                                                                     for l in logs)
    res = reproduce.collect_study(plan, out, cfg, ["--study"], (0, 1, 2), 0)
    assert len(res["trials"]) == 9 * 100 and {t["train_seed"] for t in res["trials"]} == {0}
    assert res["table"]["cloth-corner-box"]["variants"]["control"]["seeds"] == ["0"]


def test_committed_study_is_powered_and_recomputes_from_its_trials():
    """results/study/study.json (the README's study tables): every default study variant on cloth-corner-box over
    >= 6 training seeds and the multicolour lineage over >= 3, 64 trials per variant and seed, each cloth trial on a
    layout of its own (>= 50 distinct per variant and seed), one trial plan per task, and its stored table equals
    the one recomputed from its trials alone."""
    path = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "results", "study", "study.json")
    study = json.load(open(path))
    per = {}
    for t in study["trials"]:
        per.setdefault((t["task"], t["variant"]), {}).setdefault(t["train_seed"], []).append(
            (t["eval_config"], t["trial"], json.dumps(t["layout"], sort_keys=True)))
    assert set(per) == {("cloth-corner-box", v) for v in reproduce.STUDY_VARIANTS} | {
        ("pickplace-multicolor", v) for v in ("baseline", "control", "implicit", "implicit-l10", "implicit-l100",
                                              "control4k", "positive-concat", "positive-selected")}
    assert all(len(s) >= (6 if task == "cloth-corner-box" else 3) for (task, _), s in per.items())
    assert all(len(p) == 64 for s in per.values() for p in s.values())
    assert all(len({lay for _, _, lay in p}) >= 50 for (task, _), s in per.items() for p in s.values()
               if task == "cloth-corner-box")      # multicolour draws one of 12 thesis pair x side layouts per trial
    plans = {task: {tuple(sorted(p)) for (t2, _), s in per.items() if t2 == task for p in s.values()}
             for task, _ in per}
    assert all(len(p) == 1 for p in plans.values())                    # the same trials for every variant and seed
    assert json.loads(json.dumps(study_stats.study_table(study, ev.SPEC))) == study["table"]
