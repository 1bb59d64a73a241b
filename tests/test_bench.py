"""bench.py at its smallest settings: the table and JSON it writes, FLOP counts and memory against hand
computations, and its bad-input errors. No timing asserts (speed itself is what bench.py reports).

reproduce.py's bookkeeping: the stage plan follows the thesis's lineage, done-markers make a rerun reuse
finished stages, a failing stage stops with its name and log and keeps what was done, an interrupted training run
resumes with --resume, and the learning check counts as a hand computation does. Those stages are tiny
`python -c` children, so nothing is trained here."""
import json
import os
import re
import subprocess
import sys

import pytest
import torch

import bench
import reproduce
from conftest import refused
from reproduce import Stage, build_plan, ReproConfig

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    path = str(tmp_path_factory.mktemp("bench") / "bench.json")
    report = bench.main(["--quick", "--json", path])
    with open(path) as f:
        return report, json.load(f)


def test_quick_run_writes_machine_table_and_json(quick):
    report, js = quick
    m = js["machine"]
    assert m["cores"] == os.cpu_count() and m["torch"] == torch.__version__ and m["cpu"]
    assert m["torch_threads"] == 1                                  # --threads default
    assert not [r for r in js["rows"] if r["what"] == "section failed"], "a bench section raised"
    sections = {r["section"] for r in js["rows"]}
    assert {"matmul", "train", "infer", "ik", "control", "render", "datagen"} <= sections
    md = bench.Table()
    md.rows = js["rows"]
    assert len(md.markdown().splitlines()) == len(js["rows"]) + 2
    # the full preset is skipped at --quick, and says so instead of vanishing from the table
    assert any(r["what"] == "full preset" and "skipped" in r["note"] for r in js["rows"])


def test_ratios_are_value_over_same_run_baseline(quick):
    _, js = quick
    res, rows = js["results"], {r["what"]: r for r in js["rows"]}
    ik = res["ik"]
    warm = next(r for w, r in rows.items() if w.startswith("warm-started tick"))
    assert warm["ratio"] == pytest.approx(ik["warm_s"] / ik["cold_s"])
    # targets are FK of in-limit joints, so every one is reachable: a warm start must converge on all of them
    assert ik["warm_converged"] == 1.0
    c = res["control"]
    tick = next(r for w, r in rows.items() if w.startswith("Controller.tick"))
    assert tick["ratio"] == pytest.approx(c["tick_s"] / (c["read_s"] + c["ik_s"] + c["write_s"]))
    assert c["ok"] == c["ticks"]                                    # fault-free emulated bus: every cycle succeeds
    t = res["train_tiny_b2"]
    assert t["achieved_flops_per_s"] == pytest.approx(t["flops"] / t["step"]["median"])
    # the two quick-preset batches (the README's performance table tracks B = 8 and 32): twice the samples,
    # about twice the FLOPs
    assert res["train_tiny_b4"]["flops"] / t["flops"] == pytest.approx(2.0, rel=0.05)
    inf = res["infer_tiny"]
    assert inf["steps"] == 10 and inf["realtime_budget_s"] == pytest.approx(4.0)   # 30 actions at 7.5 Hz
    d = res["datagen"]
    assert d["episodes"] == 1 and d["per_episode_s"] > 0


class _Linear(torch.nn.Module):
    """y = W x + b; the step's loss is sum(y), the only input needs no gradient."""

    def __init__(self, i, o):
        super().__init__()
        self.lin = torch.nn.Linear(i, o)

    def forward(self, x, images=None):
        return {"total": self.lin(x).sum()}


def test_flop_count_matches_hand_computation():
    B, i, o = 4, 64, 32
    table = bench.Table()
    r = bench.bench_train("linear", _Linear(i, o), {"x": torch.randn(B, i), "images": torch.zeros(B, 1)}, 1,
                          "adamw", None, table, lambda s: None)
    # forward x W^T: 2 B i o; backward dL/dW = dy^T x: 2 B i o; no dL/dx (x needs no grad)
    assert r["flops"] == 4 * B * i * o
    assert r["params"] == i * o + o


def test_peak_memory_sees_adamw_state():
    # A fresh process so no memory freed by other tests is reused: a 2000x2000 Linear (16 MB of weights) under
    # AdamW must hold grads + exp_avg + exp_avg_sq = 3x the weights on top of them during the step (plus
    # the single-tensor update's temporaries, sqrt(v) and its quotient: up to 2x the largest tensor more).
    code = ("import sys, torch; sys.path.insert(0, '.'); import bench\n"
            "class M(torch.nn.Module):\n"
            "    def __init__(self):\n        super().__init__(); self.lin = torch.nn.Linear(2000, 2000)\n"
            "    def forward(self, x, images=None):\n        return {'total': self.lin(x).sum()}\n"
            "r = bench.bench_train('m', M(), {'x': torch.randn(2, 2000), 'images': torch.zeros(2, 1)}, 1, 'adamw',"
            " None, bench.Table(), lambda s: None)\n"
            "print((r['peak_rss_bytes'] - r['rss_before_bytes']) / (4 * r['params']))\n")
    p = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    extra = float(p.stdout.strip().splitlines()[-1])                # extra resident bytes / weight bytes
    assert 3.0 <= extra < 6.5


def test_full_preset_memory_estimate_uses_the_hub_parameter_count():
    from model import XVLAConfig
    need, n = bench.full_memory_estimate(XVLAConfig.preset("full"), 1, "adamw")
    assert n == 879_482_456                                         # xvla-base (tests/fixtures/xvla_full_keys.txt)
    assert need == n * 16 + 3_000_000_000
    need_sgd, _ = bench.full_memory_estimate(XVLAConfig.preset("full"), 2, "sgd")
    assert need_sgd == n * 8 + 6_000_000_000


def test_headline_lists_the_issue_17_figures_with_the_machine(quick, capsys):
    report, js = quick
    figures = [f for f, _, _ in js["headline"]]
    assert figures == ["tiny train step B=2 (adamw)", "tiny train step B=4 (adamw)",
                       "tiny action chunk B=1 (VLM + 10 passes)", "IK per target (warm-started 30 fps path)",
                       "control tick over the emulated bus"]
    ticks = float(js["headline"][-1][1].split()[0])                  # ticks/s = 1 / median tick
    assert ticks == pytest.approx(1 / js["results"]["control"]["tick_s"], rel=0.01)
    assert bench.machine_line(js["machine"]).startswith(f"machine: {js['machine']['cpu']}, {os.cpu_count()} cores")


@pytest.mark.parametrize("argv, says", [
    (["--full-batch", "-1"], "--full-batch -1"), (["--reps", "0"], "--reps 0"), (["--threads", "-1"], "--threads -1"),
    (["--only", "gpu"], "'gpu'"), (["--reps", "x"], "'x'")])
def test_bad_flags_name_the_value(argv, says, capsys):
    """A bad flag: one line, exit code 2, before anything is measured (--reps 0 used to become 1 silently)."""
    assert says in refused(capsys, bench.main, argv)
    with pytest.raises(ValueError, match="unknown bench preset 'huge'"):
        bench.BenchConfig.preset("huge")


def test_json_refuses_a_file_bench_did_not_write(tmp_path, capsys):
    """--json over another kind of file (or a folder) is refused unless --force; nothing changes."""
    notes = tmp_path / "notes.json"
    notes.write_text('{"mine": 1}')
    assert "other than a bench.py report" in refused(capsys, bench.main, ["--quick", "--only", "render", "--json",
                                                                          str(notes)])
    assert "is a folder" in refused(capsys, bench.main, ["--quick", "--only", "render", "--json", str(tmp_path)])
    assert notes.read_text() == '{"mine": 1}'
    bench.main(["--quick", "--only", "render", "--json", str(notes), "--force"])
    bench.main(["--quick", "--only", "render", "--json", str(notes)])        # its own kind now: replaced freely
    assert {"machine", "rows", "headline"} <= set(json.loads(notes.read_text()))


# ----------------------------------------------------------------------------------------------------------
# reproduce.py
# ----------------------------------------------------------------------------------------------------------

def _arg(cmd, flag):
    return cmd[cmd.index(flag) + 1]


def test_plan_follows_the_thesis_lineage(tmp_path):
    plan, models = build_plan(ReproConfig.preset("tiny"), str(tmp_path))
    names = [s.name for s in plan]
    pos = {n: i for i, n in enumerate(names)}
    assert len(names) == len(set(names)) and len({s.out for s in plan}) == len(plan)   # no two stages share output
    # datasets first, then adaptation, then task baselines, distillation, control/implicit, explicit
    assert max(i for i, s in enumerate(plan) if s.kind == "data") < pos["adapt"]
    for t in ("ppm", "ccb", "ccf"):
        assert pos["adapt"] < pos[f"baseline/{t}"] < pos[f"distill/{t}"] < pos[f"implicit/{t}"]
        assert pos[f"baseline/{t}"] < pos[f"control/{t}"]
    for t in ("ccb", "ccf"):                                            # §8.3.2: cloth tasks only
        for f in ("concat", "concat-gated", "selected", "selected-gated", "hidden"):
            assert pos[f"implicit/{t}"] < pos[f"explicit-{f}/{t}"]
    assert not any(n.startswith("explicit") and n.endswith("/ppm") for n in names)
    by_out = {s.out: s for s in plan}
    for s in plan:
        if s.kind in ("train", "distill"):                              # every --init is an earlier stage's output
            init = _arg(s.cmd, "--init")
            if init != "scratch":
                assert init in by_out and pos[by_out[init].name] < pos[s.name], s.name
            data = _arg(s.cmd, "--data")
            assert data in by_out and by_out[data].kind == "data" and pos[by_out[data].name] < pos[s.name]
        if s.kind in ("eval", "check"):                                 # every evaluation is of an earlier model
            ck = by_out[_arg(s.cmd, "--ckpt")]
            assert ck.kind == "train" and pos[ck.name] < pos[s.name] and _arg(s.cmd, "--task") == ck.meta["task"]
    for s in plan:                          # the multicolour decision frames are oversampled in every run on that task
        if s.kind == "train":
            assert ("--early-frames" in s.cmd) == (s.meta["task"] == "pickplace-multicolor"), s.name
    trained = {s.out for s in plan if s.kind == "train"}
    evaluated = {_arg(s.cmd, "--ckpt") for s in plan if s.kind == "eval"}
    assert trained == evaluated                                         # every model is evaluated
    # the adaptation stage runs on pickplace-orange even when only one other task is asked for
    plan2, _ = build_plan(ReproConfig.preset("tiny"), str(tmp_path), tasks=("cloth-corner-fold",))
    assert _arg(next(s for s in plan2 if s.name == "adapt").cmd, "--data").endswith(os.path.join("data", "ppo"))
    with pytest.raises(ValueError, match="'cloth-folding' is not a thesis task"):
        build_plan(ReproConfig.preset("tiny"), str(tmp_path), tasks=("cloth-folding",))


def _stage(tmp_path, name, code, kind="data"):
    out = str(tmp_path / "o" / name)
    return Stage(name, kind, [sys.executable, "-c", code, out], out)


def test_done_markers_reuse_and_failure_keeps_finished_stages(tmp_path):
    out = str(tmp_path / "run")
    count = str(tmp_path / "count.txt")
    # each stage appends its name to count.txt and writes its output file; stage b fails while FAIL exists
    code = ("import os, sys; open(%r, 'a').write(os.path.basename(sys.argv[1]) + '\\n');"
            "os.makedirs(os.path.dirname(sys.argv[1]), exist_ok=True); open(sys.argv[1], 'w').write('x')") % count
    fail = str(tmp_path / "FAIL")
    code_b = ("import os, sys; open(%r, 'a').write('b\\n');"
              "sys.exit('boom: b cannot run') if os.path.exists(%r) else open(sys.argv[1], 'w').write('x')") % (count, fail)
    plan = [_stage(tmp_path, "a", code), _stage(tmp_path, "b", code_b), _stage(tmp_path, "c", code)]
    open(fail, "w").close()
    logs = []
    with pytest.raises(reproduce.StageFailed) as e:
        reproduce.run_pipeline(plan, out, log=logs.append)
    msg = str(e.value)
    assert "stage b failed (exit code 1)" in msg and "boom: b cannot run" in msg
    assert os.path.join(out, "logs", "b.log") in msg
    assert os.path.isfile(reproduce.marker_path(out, plan[0])) and not os.path.isfile(reproduce.marker_path(out, plan[1]))
    assert open(count).read().split() == ["a", "b"]                    # c never started
    os.remove(fail)
    reproduce.run_pipeline(plan, out, log=logs.append)
    assert open(count).read().split() == ["a", "b", "b", "c"]          # a reused, b retried, c run
    reproduce.run_pipeline(plan, out, log=logs.append)
    assert open(count).read().split() == ["a", "b", "b", "c"]          # everything reused
    m = json.load(open(reproduce.marker_path(out, plan[2])))
    assert m["cmd"] == plan[2].cmd and m["seconds"] >= 0
    # a stage whose command changed is not reused
    plan[2].cmd = plan[2].cmd + ["--changed"]
    reproduce.run_pipeline(plan, out, log=logs.append)
    assert open(count).read().split() == ["a", "b", "b", "c", "c"]


def test_interrupted_runs_resume(tmp_path):
    out = tmp_path / "ckpt"
    st = Stage("implicit/ccb", "train", ["python", "train.py", "--out", str(out)], str(out), resume=["--resume"])
    assert reproduce._prepare_retry(st) == st.cmd                       # nothing there: a fresh start
    out.mkdir()
    (out / "metrics.csv").write_text("step\n")
    assert reproduce._prepare_retry(st) == st.cmd                       # only a log: the child starts afresh
    (out / "model.safetensors").write_bytes(b"")
    (out / "train_state.pt").write_bytes(b"")
    assert reproduce._prepare_retry(st) == st.cmd + ["--resume"]
    ev = tmp_path / "e.jsonl"
    ev.write_text('{"trial": 0}\n')
    es = Stage("eval/x/ccb", "eval", ["python", "eval.py", "sim"], str(ev))
    assert reproduce._prepare_retry(es) == es.cmd
    assert not ev.exists() and (tmp_path / "e.jsonl.partial").read_text() == '{"trial": 0}\n'   # nothing lost
    ev.write_text('{"trial": 1}\n')                                     # a second interruption keeps both
    reproduce._prepare_retry(es)
    assert (tmp_path / "e.jsonl.partial").read_text() == '{"trial": 0}\n'
    assert (tmp_path / "e.jsonl.partial1").read_text() == '{"trial": 1}\n'
    # the pickle-free train state (safetensors + JSON) is recognised as a train state too
    os.remove(out / "train_state.pt")
    os.remove(out / "model.safetensors")
    (out / "train_state.json").write_text("{}")
    assert reproduce._prepare_retry(st) == st.cmd + ["--resume"]


def test_learning_check_counts_and_intervals():
    """The target is read on the training-colour records; the thesis layouts only add the familiarity groups."""
    import eval as ev
    thesis = ([dict(commanded="orange", distractor="blue", approach=1, grasp=1, wrong_cube=0)] * 60 +
              [dict(commanded="blue", distractor="orange", approach=1, grasp=0, wrong_cube=0)] * 30 +
              [dict(commanded="orange", distractor="red", approach=0, grasp=0, wrong_cube=1)] * 10 +
              [dict(commanded="red", distractor="yellow", approach=0, grasp=0, wrong_cube=0)] * 100)
    colours = ([dict(commanded="black", distractor="orange", approach=1, grasp=1, wrong_cube=0)] * 90 +
               [dict(commanded="orange", distractor="black", approach=0, grasp=1, wrong_cube=1)] * 10)
    c = reproduce.learning_check(thesis, colours)
    k = c["thesis layouts, known commanded colour"]
    assert k["n"] == 100 and k["approach"] == pytest.approx(0.9) and k["grasp"] == pytest.approx(0.6)
    assert c["thesis layouts, known/known pair"]["n"] == 90 and c["thesis layouts, all"]["n"] == 200
    assert k["approach_ci95"] == pytest.approx(ev.wilson(90, 100))     # eval.py's Wilson, written independently
    g = c["training colours, every pair and side"]
    assert (g["n"], g["approach"], g["grasp"], g["wrong_cube"]) == (100, pytest.approx(0.9), 1.0, pytest.approx(0.1))
    assert c["met"]                                                     # 90% approach, 100% grasp over 100 trials
    assert not reproduce.learning_check(thesis * 5, colours[:99])["met"]   # fewer than 100 training-colour trials
    assert not reproduce.learning_check(thesis, colours[5:] + colours[-5:])["met"]   # approach 85%
    assert not reproduce.learning_check(thesis)["met"]                  # no training-colour check: not met


@pytest.mark.parametrize("argv, says", [
    (["--trials", "0"], "--trials 0 must be at least 1"), (["--check-trials", "-1"], "--check-trials -1"),
    (["--colour-check-trials", "-5"], "--colour-check-trials -5"), (["--threads", "0"], "--threads 0"),
    (["--jobs", "0"], "--jobs 0"), (["--seed", "-1"], "--seed -1"), (["--jobs", "two"], "'two'"),
    (["--tasks", "cloth-folding"], "'cloth-folding'"), (["--tasks", "cloth-corner-box", "cloth-corner-box"], "twice"),
    (["--preset", "full"], "--xvla-base"), (["--xvla-base", "/nonexistent/xb"], "--xvla-base /nonexistent/xb"),
    (["--tokenizer", "/nonexistent/tok"], "--tokenizer /nonexistent/tok"), (["--preset", "huge"], "'huge'"),
    (["--until", "nope"], "--until 'nope' is not a stage")])
def test_cli_errors_name_the_bad_value(argv, says, tmp_path, capsys):
    """Every flag checked before any work; one line, exit code 2, nothing written."""
    assert says in refused(capsys, reproduce.main, ["--out", str(tmp_path / "run")] + argv)
    assert not os.listdir(tmp_path)


def test_out_refuses_a_folder_that_is_not_a_run(tmp_path, capsys):
    """--out on an unrelated non-empty folder, a file or the checkout itself is refused (unless --force
    for the first); an empty folder and an earlier run (OUT/stages/) are accepted."""
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("my thesis")
    for out, says in ((mine, "other than an earlier reproduce.py run"), (mine / "thesis.tex", "is a file"),
                      (ROOT, "is also an input")):
        assert says in refused(capsys, reproduce.main, ["--out", str(out), "--tasks", "pickplace-orange",
                                                        "--report-only"])
    assert os.listdir(mine) == ["thesis.tex"] and (mine / "thesis.tex").read_text() == "my thesis"
    run = tmp_path / "run"
    (run / "stages").mkdir(parents=True)
    for out in (run, tmp_path / "new"):
        assert [s.name for s in reproduce.main(["--out", str(out), "--tasks", "pickplace-orange", "--dry-run"])] == [
            "data/ppo", "adapt", "eval/adapt/ppo"]
    reproduce.main(["--out", str(mine), "--tasks", "pickplace-orange", "--report-only", "--force"])
    assert (mine / "results.md").is_file() and (mine / "thesis.tex").read_text() == "my thesis"
    assert not (tmp_path / "new").exists() and os.listdir(run) == ["stages"]   # a dry run writes nothing


def test_report_from_finished_stages(tmp_path):
    """results.md / results.json from markers, a val.json and trial logs (eval.py report renders the tables)."""
    out = str(tmp_path)
    plan, models = build_plan(ReproConfig.preset("tiny"), out, tasks=("pickplace-orange",))
    adapt, ev = plan[1], plan[2]
    os.makedirs(adapt.out)
    with open(os.path.join(adapt.out, "val.json"), "w") as f:
        json.dump([dict(step=10, act=9.0), dict(step=20, act=2.5, position_loss=1.25)], f)
    os.makedirs(os.path.dirname(ev.out))
    with open(ev.out, "w") as f:                                        # 3 trials: 2 acquisitions, 1 drop
        for i, (acq, drop) in enumerate([(1, 1), (1, 0), (0, 0)]):
            f.write(json.dumps(dict(model="adapt", task="pickplace-orange", config=i, trial=0, acquisition=acq,
                                    drop=drop)) + "\n")
    for st, sec in ((plan[0], 60.0), (adapt, 120.0), (ev, 30.0)):
        reproduce.write_json_atomic(dict(name=st.name, cmd=st.cmd, seconds=sec, cpu_seconds=sec / 2, finished="now"),
                              reproduce.marker_path(out, st))
    res = reproduce.write_report(plan, models, out, {}, ReproConfig.preset("tiny"), ["--out", out])
    assert res["seconds_total"] == 210.0 and res["cpu_seconds_total"] == 105.0
    assert res["val"]["adapt"]["act"] == 2.5                            # the LAST validation of the run
    s = res["eval"]["pickplace-orange"]["adapt"]["pickplace-orange"]
    assert s["n"] == 3 and s["totals"]["acquisition"] == 2 and s["drop_given_acquisition"] == pytest.approx(0.5)
    md = open(os.path.join(out, "results.md")).read()
    assert "3 of 3 stages done" in md and "| adapt | pickplace-orange | 20 | 2.5 | 1.25 |" in md
    assert json.load(open(os.path.join(out, "results.json")))["stages"]["adapt"]["cpu_seconds"] == 60.0


def test_forked_stages_match_fresh_interpreters(tmp_path, monkeypatch):
    """A stage script forked from the runner (torch imported once) writes what `python data.py ...` writes, with the
    same exit code and error line on bad input, run from the repository whatever the caller's cwd, and its own CPU
    time in the marker."""
    def plan(tag):
        o = str(tmp_path / tag)
        gen = Stage("data/ppo", "data", [sys.executable, "data.py", "generate", "--task", "pickplace-orange",
                                         "--preset", "tiny", "--out", o + "/ppo", "--seed", "3", "--no-progress",
                                         "--episodes", "2"], o + "/ppo")
        bad = Stage("data/bad", "data", [sys.executable, "data.py", "generate", "--task", "cloth-folding",
                                         "--out", o + "/bad"], o + "/bad")
        return o, gen, bad
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    res = {}
    monkeypatch.chdir(tmp_path)                                              # the stage must still find data.py
    for fork in ("1", "0"):
        monkeypatch.setenv("REPRODUCE_FORK", fork)
        o, gen, bad = plan("fork" if fork == "1" else "fresh")
        assert reproduce._forkable(gen.cmd) == (fork == "1" and sys.platform.startswith("linux"))
        done = reproduce.run_pipeline([gen], o, env=env, log=lambda s: None)
        assert done["data/ppo"]["cpu_seconds"] > 0
        with pytest.raises(reproduce.StageFailed) as e:
            reproduce.run_pipeline([bad], o, env=env, log=lambda s: None)
        files = {}
        for root, _, names in os.walk(gen.out):
            for n in names:
                with open(os.path.join(root, n), "rb") as f:
                    files[os.path.relpath(os.path.join(root, n), gen.out)] = f.read()
        res[fork] = files, re.sub(r"after \d+ s", "after N s", str(e.value).replace(o, "O"))
    assert res["1"][0] and res["1"][0] == res["0"][0]                        # byte for byte, every file
    assert res["1"][1] == res["0"][1] and "(exit code 2)" in res["1"][1] and "cloth-folding" in res["1"][1]


def test_parallel_jobs_respect_dependencies(tmp_path):
    """--jobs 2: a stage starts only after the stages whose output it reads; a failure lets the others finish."""
    out = str(tmp_path / "run")
    a_out = str(tmp_path / "o" / "a")
    slow = "import sys, time, os; time.sleep(1.0); os.makedirs(os.path.dirname(sys.argv[1]), exist_ok=True); open(sys.argv[1], 'w').write('x')"
    need_a = "import sys, os; assert os.path.exists(%r), 'a not done'; open(sys.argv[1], 'w').write('x')" % a_out
    a = Stage("a", "data", [sys.executable, "-c", slow, a_out], a_out)
    b = Stage("b", "data", [sys.executable, "-c", "import sys; sys.exit('b broke')", str(tmp_path / "o" / "b")],
              str(tmp_path / "o" / "b"))
    c = Stage("c", "train", [sys.executable, "-c", need_a, str(tmp_path / "o" / "c"), "--init", a_out],
              str(tmp_path / "o" / "c"))
    assert reproduce.dependencies([a, b, c]) == {"a": [], "b": [], "c": ["a"]}
    with pytest.raises(reproduce.StageFailed, match="stage b failed"):
        reproduce.run_pipeline([a, b, c], out, log=lambda s: None, jobs=2)
    assert os.path.isfile(reproduce.marker_path(out, a))                # a was running when b failed: kept
    assert not os.path.isfile(reproduce.marker_path(out, c))            # c was not started after the failure
    b.cmd = [sys.executable, "-c", "import sys; open(sys.argv[1], 'w').write('x')", b.out]
    reproduce.run_pipeline([a, b, c], out, log=lambda s: None, jobs=2)
    assert all(os.path.isfile(reproduce.marker_path(out, s)) for s in (a, b, c))


def test_report_renders_the_learning_check_from_both_check_stages(tmp_path):
    """results.md/json: the target is read on the check-colours stage's trials, the thesis layouts add rows."""
    out = str(tmp_path)
    plan, models = build_plan(ReproConfig.preset("tiny"), out, tasks=("pickplace-multicolor",))
    chk = {s.meta["layouts"]: s for s in plan if s.kind == "check"}
    assert set(chk) == {"thesis", "train-colours"} and "--layouts" in chk["train-colours"].cmd
    rows = {"train-colours": [dict(commanded="black", distractor="blue", approach=1, grasp=1, wrong_cube=0)] * 95 +
                             [dict(commanded="orange", distractor="black", approach=0, grasp=0, wrong_cube=1)] * 5,
            "thesis": [dict(commanded="orange", distractor="red", approach=0, grasp=1, wrong_cube=1)] * 4}
    for lay, st in chk.items():
        os.makedirs(os.path.dirname(st.out), exist_ok=True)
        with open(st.out, "w") as f:                                  # trial records (docs/conventions.md)
            f.writelines(json.dumps(dict(r, model="b", task="pickplace-multicolor", config="c", trial=i, side="L"))
                         + "\n" for i, r in enumerate(rows[lay]))
            f.write("{torn line\n")                                     # skipped, as eval.py report skips it
        reproduce.write_json_atomic(dict(name=st.name, cmd=st.cmd, seconds=1.0, cpu_seconds=1.0, finished="now"),
                              reproduce.marker_path(out, st))
    res = reproduce.write_report(plan, models, out, {}, ReproConfig.preset("tiny"), ["--out", out])
    assert res["check"]["met"] and res["check"]["training colours, every pair and side"]["n"] == 100
    md = open(os.path.join(out, "results.md")).read()
    assert "**MET.**" in md
    assert "| training colours, every pair and side | 100 | 95.0% [89, 98] | 95.0% [89, 98] | 5.0% [2, 11] |" in md
    assert "| thesis layouts, known commanded colour | 4 | 0.0% [0, 49] | 100.0% [51, 100] | 100.0% [51, 100] |" in md


def test_stage_comparison_sums_cpu_by_kind_and_reads_one_study_seed(tmp_path, capsys):
    """bench.py --stages: hand-made stage records, every figure a hand sum."""
    def stage(s, cpu, finished=None):
        return dict(seconds=s, cpu_seconds=cpu, **({"finished": finished} if finished else {}))
    before = {"stages": {"data/ppo": stage(60, 50, "2026-12-25 10:01:00 UTC"),
                         "baseline/ppm": stage(600, 590, "2026-12-25 10:11:00 UTC"),
                         "eval/baseline-ppm/ppm": stage(30, 30, "2026-12-25 10:11:30 UTC"),
                         "check-colours/baseline-ppm/ppm": stage(60, 60, "2026-12-25 10:12:30 UTC")}}
    after = {"stages": {"data/ppo": stage(60, 40, "2026-12-25 11:01:00 UTC"),
                        "baseline/ppm": stage(300, 295, "2026-12-25 11:06:00 UTC"),
                        "eval/baseline-ppm/ppm": stage(15, 15, "2026-12-25 11:06:15 UTC"),
                        "check-colours/baseline-ppm/ppm": stage(30, 30, "2026-12-25 11:06:45 UTC")}}
    study = {"stages": {f"seed-{s}/{k}": v for s in (0, 1) for k, v in after["stages"].items()}}
    paths = []
    for name, d in (("before", before), ("after", after), ("study", study)):
        paths.append(str(tmp_path / f"{name}.json"))
        with open(paths[-1], "w") as f:
            json.dump(d, f)
    assert [bench.stage_kind(k) for k in before["stages"]] == ["data", "train", "eval", "check"]
    assert [bench.stage_kind(k) for k in ("seed-3/eval/control-ccb/ccb", "seed-3/data/ccb", "seed-3/baseline/ccb")] == \
        ["eval", "data", "train"]                                   # a study's whole run, not one seed
    t = bench.stage_times(paths[0])
    assert t["kinds"]["train"] == dict(cpu=590, wall=600, n=1) and t["cpu"] == 730 and t["wall"] == 750
    assert t["elapsed"] == 750                                    # 10:00:00 (first start) to 10:12:30
    table = bench.Table()
    res = bench.bench_stages(paths[0], paths[1], table, lambda s: None)
    rows = {r["what"]: r for r in table.rows}
    assert rows["run: train CPU"]["ratio"] == pytest.approx(295 / 590)
    assert rows["run: all stages CPU (4 vs 4 stages)"]["ratio"] == pytest.approx(380 / 730)
    assert rows["run: elapsed wall, first start to last finish"]["ratio"] == pytest.approx(405 / 750)
    seed1 = bench.stage_times(paths[2], seed=1)
    assert seed1["stages"] == 4 and seed1["cpu"] == 380 and res["after"]["cpu"] == 380
    with pytest.raises(ValueError, match="no stages of seed 2"):
        bench.stage_times(paths[2], seed=2)
    assert "--stages BEFORE AFTER" in refused(capsys, bench.main, ["--only", "stages"])
    assert "no such file" in refused(capsys, bench.main, ["--only", "stages", "--stages", paths[0], "nope.json"])
