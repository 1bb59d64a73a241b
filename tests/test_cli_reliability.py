"""The command lines when a run is resumed, asked for too much, or stopped from outside (README "Safety and failure
behaviour", "Command lines"): `eval.py sim --append` records each trial of a plan once and refuses another plan's
log, `eval.py report` does not count a duplicate trial, --trials and robot.py demo's --ticks are bounded before
anything is allocated, and every CLI's top-level handler (machinery/cli_guard.py) turns the project's errors, an
unwritable --out, a closed pipe and Ctrl-C into one line (or none) and the right exit code.

The `if __name__ == "__main__":` blocks themselves are run: in this process with runpy (a function monkeypatched to
fail), or as a subprocess (a closed pipe, SIGINT, a memory limit)."""
import errno
import json
import os
import resource
import runpy
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import data
import eval as ev
import robot
from conftest import ROOT, refused

SIM6 = ["sim", "--policy", "expert", "--task", "cloth-corner-box", "--trials", "6", "--batch", "2",
        "--time-limit", "1"]


def run_main(script, argv, monkeypatch, capsys):
    """SCRIPT's real `if __name__ == "__main__":` block, in this process: (exit code, stderr)."""
    monkeypatch.setattr(sys, "argv", [script] + list(argv))
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        runpy.run_path(os.path.join(ROOT, script), run_name="__main__")
    return e.value.code, capsys.readouterr().err


def lines(path):
    return open(path, encoding="utf-8").read().splitlines()


# ---------------------------------------------------------------- eval.py sim --append: each trial of a plan once

def test_append_after_an_interruption_records_each_trial_once(tmp_path, monkeypatch, capsys):
    """Stopped after two of three lockstep groups, the same command with --append runs only the third: the log
    is then line for line the uninterrupted run's, and the report counts n = 6 (it counted 10)."""
    ref, cut = str(tmp_path / "ref.jsonl"), str(tmp_path / "cut.jsonl")
    ev.main(SIM6 + ["--out", ref])
    calls, real = [], ev.run_group

    def stopped_at_the_third_group(*a, **k):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(*a, **k)

    monkeypatch.setattr(ev, "run_group", stopped_at_the_third_group)
    with pytest.raises(KeyboardInterrupt):
        ev.main(SIM6 + ["--out", cut])
    assert len(lines(cut)) == 4
    monkeypatch.setattr(ev, "run_group", real)
    capsys.readouterr()
    ev.main(SIM6 + ["--out", cut, "--append"])
    assert "2 trial(s) appended" in capsys.readouterr().err
    assert lines(cut) == lines(ref)
    assert ev.main(["report", cut])["expert"]["cloth-corner-box"]["n"] == 6
    ev.main(SIM6 + ["--out", cut, "--append"])                      # all there: nothing is run or added
    assert lines(cut) == lines(ref)


def test_append_with_a_filmstrip_films_the_trials_it_runs(tmp_path):
    """Resumed with --filmstrip: a row for each filmed trial run now (the two of the last group), not an IndexError;
    with every trial already there, no filmstrip and no word of one."""
    from PIL import Image
    log, film = str(tmp_path / "t.jsonl"), tmp_path / "f.png"
    ev.main(SIM6[:6] + ["4"] + SIM6[7:] + ["--out", log])
    ev.main(SIM6 + ["--out", log, "--append", "--filmstrip", str(film), "--film-trials", "6"])
    assert Image.open(film).size[1] == 2 * (64 + 12)                 # two rows of 64 px frames under 12 px captions
    film.unlink()
    ev.main(SIM6 + ["--out", log, "--append", "--filmstrip", str(film), "--film-trials", "6"])
    assert not film.exists() and len(lines(log)) == 6


def test_append_refuses_another_plans_log_in_one_line(tmp_path, capsys):
    """A log whose trials of this model and task were run with another --seed (world seeds) or other rollout
    settings is refused before any trial, the file unchanged; another model's trials are added beside."""
    log = str(tmp_path / "t.jsonl")
    ev.main(SIM6[:6] + ["2"] + SIM6[7:] + ["--out", log])
    before = open(log, "rb").read()
    assert "another plan" in (err := refused(capsys, ev.main, SIM6 + ["--out", log, "--append", "--seed", "1"]))
    assert "seed" in err
    assert "replan" in refused(capsys, ev.main, SIM6 + ["--out", log, "--append", "--replan", "10"])
    assert "time_limit" in refused(capsys, ev.main, SIM6 + ["--out", log, "--append", "--time-limit", "5"])
    assert "image_size" in refused(capsys, ev.main, SIM6 + ["--out", log, "--append", "--image-size", "96"])
    assert open(log, "rb").read() == before
    ev.main(SIM6 + ["--out", log, "--append", "--name", "other"])
    assert [json.loads(x)["model"] for x in lines(log)] == ["expert"] * 2 + ["other"] * 6


def test_report_does_not_count_a_duplicate_trial(tmp_path, capsys):
    """A trial recorded twice (same model, task, config, trial) is counted once; the second line is named."""
    log = tmp_path / "t.jsonl"
    ev.main(SIM6 + ["--out", str(log)])
    log.write_text(log.read_text() + lines(log)[2] + "\n")        # 7 lines for 6 trials
    capsys.readouterr()
    assert ev.main(["report", str(log)])["expert"]["cloth-corner-box"]["n"] == 6
    err = capsys.readouterr().err
    assert f"{log}:7: duplicate trial" in err and "not counted" in err and f"{log}:3" in err, err


# ---------------------------------------------------------------- bounds before allocation

def limited(argv, gib=1.5):
    """A subprocess under a 1.5 GiB address-space limit (today's code ran out of memory, not into a refusal)."""
    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (int(gib * 2 ** 30),) * 2)
    return subprocess.run([sys.executable] + argv, capture_output=True, text=True, timeout=120, preexec_fn=limit,
                          cwd=ROOT)


@pytest.mark.parametrize("argv, says", [
    (["eval.py", "sim", "--policy", "expert", "--task", "cloth-corner-box", "--trials", str(10 ** 12)],
     "--trials 1000000000000 is out of range; give a number from 1 to 100000"),
    (["eval.py", "robot", "--policy", "rest", "--task", "pickplace-orange", "--port", "emulated", "--trials",
      str(10 ** 12)], "--trials 1000000000000 is out of range; give a number from 1 to 100000"),
    (["robot.py", "demo", "--emulated", "--ticks", str(10 ** 8)], "--ticks 100000000")])
def test_huge_counts_are_refused_in_one_line_before_allocation(argv, says, tmp_path):
    r = limited([os.path.join(ROOT, argv[0])] + argv[1:])
    err = r.stderr.strip()
    assert r.returncode == 2 and len(err.splitlines()) == 1 and says in err, (r.returncode, err[-2000:])


def test_demo_bound_is_stated():
    from machinery.so101_cli import MAX_DEMO_TICKS
    assert MAX_DEMO_TICKS == 100_000
    r = limited([os.path.join(ROOT, "robot.py"), "demo", "--help"])
    assert "100000" in r.stdout.replace(",", ""), r.stdout


# ---------------------------------------------------------------- one line where a traceback was

def test_eval_zero_length_checkpoint_is_one_line(tmp_path, monkeypatch, capsys):
    ck = tmp_path / "ck"
    ck.mkdir()
    (ck / "model.safetensors").write_bytes(b"")
    (ck / "config.json").write_text("{}")
    code, err = run_main("eval.py", ["sim", "--ckpt", str(ck), "--task", "cloth-corner-box", "--trials", "1",
                                     "--out", str(tmp_path / "t.jsonl")], monkeypatch, capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert "model.safetensors" in err and "too short" in err and not (tmp_path / "t.jsonl").exists()


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = str(tmp_path_factory.mktemp("toy") / "ccf")
    assert data.main(["generate", "--task", "cloth-corner-fold", "--preset", "tiny", "--out", root, "--episodes",
                      "3", "--no-progress"]) == 0
    return root


TRAIN = ["--regime", "baseline", "--stage", "adapt", "--init", "scratch", "--steps", "2", "--batch-size", "2",
         "--log-every", "1", "--val-every", "100", "--save-every", "1"]


@pytest.mark.parametrize("fault, says", [("read-only", "Read-only file system"), ("full", "No space left"),
                                         ("under-a-file", "Not a directory")])
def test_train_unwritable_out_is_one_line(fault, says, toy, tmp_path, monkeypatch, capsys):
    """A read-only --out (Errno 30), a full disk (Errno 28 from fsync) and a --out under a file: one line, exit 2."""
    out = str(tmp_path / "run")
    if fault == "read-only":
        real = os.makedirs

        def makedirs(path, *a, **k):
            if os.path.abspath(path).startswith(out):
                raise OSError(errno.EROFS, os.strerror(errno.EROFS), path)
            return real(path, *a, **k)
        monkeypatch.setattr(os, "makedirs", makedirs)
    elif fault == "full":
        def fsync(fd):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        monkeypatch.setattr(os, "fsync", fsync)
    else:
        (tmp_path / "file").write_text("x")
        out = str(tmp_path / "file" / "run")
    code, err = run_main("train.py", TRAIN + ["--data", toy, "--out", out], monkeypatch, capsys)
    assert code == 2 and len(err.strip().splitlines()) == 1 and says in err and "Traceback" not in err, err


def test_refusals_keep_their_text(toy, tmp_path, monkeypatch, capsys):
    """The guard changes nothing else: train.py's refusals still say "error: ..." with exit code 2."""
    code, err = run_main("train.py", TRAIN + ["--data", toy, "--out", str(tmp_path / "r"), "--steps", "0"],
                         monkeypatch, capsys)
    assert code == 2 and err.startswith("error: --steps 0") and len(err.strip().splitlines()) == 1, err


@pytest.mark.parametrize("argv", [["model.py", "keys", "--preset", "tiny"], ["robot.py", "demo", "--emulated"],
                                  ["eval.py", "report"]])
def test_closed_pipe_exits_quietly(argv, tmp_path):
    """`python model.py keys | head -1`: the reader left; the command stops without a word and with the status a
    shell shows for a program a closed pipe stopped (141 = 128 + SIGPIPE), as data.py and git do."""
    if argv[0] == "eval.py":
        log = tmp_path / "t.jsonl"
        log.write_text("".join(json.dumps({"model": "m", "task": "pickplace-orange", "config": 0, "trial": i,
                                           "acquisition": 1, "drop": 0}) + "\n" for i in range(4)))
        argv = argv + [str(log)]
    r, w = os.pipe()
    os.close(r)                                             # the reader is gone before anything is written
    try:
        p = subprocess.run([sys.executable, os.path.join(ROOT, argv[0])] + argv[1:], stdout=w,
                           stderr=subprocess.PIPE, text=True, cwd=ROOT, timeout=300)
    finally:
        os.close(w)
    assert (p.returncode, p.stderr) == (141, ""), p.stderr[-2000:]


def interrupt_when(argv, ready, tmp_path, wait=120):
    """Start SCRIPT in its own process group, wait until ready() (it is past its imports and working), send SIGINT
    to the group as a terminal's Ctrl-C does (worker processes too): (exit code, stderr)."""
    p = subprocess.Popen([sys.executable] + argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                         cwd=str(tmp_path), env=dict(os.environ, PYTHONUNBUFFERED="1"), start_new_session=True)
    t0 = time.time()
    while not ready() and p.poll() is None and time.time() - t0 < 120:
        time.sleep(0.05)
    assert p.poll() is None, p.communicate()[1][-2000:]
    os.killpg(p.pid, signal.SIGINT)
    try:
        _, err = p.communicate(timeout=wait)
    except subprocess.TimeoutExpired:
        os.killpg(p.pid, signal.SIGKILL)
        p.communicate()
        raise AssertionError(f"still running {wait} s after Ctrl-C")
    return p.returncode, err


@pytest.mark.parametrize("workers", ["1", "2"])
def test_ctrl_c_in_eval_sim_is_one_line_and_keeps_whole_groups(workers, tmp_path):
    """Ctrl-C: one line, exit code 130, whole groups kept; with --workers 2 the worker processes stop too (they
    hung the pool's join, which waited for tasks the interrupted workers had dropped)."""
    out = tmp_path / "t.jsonl"
    argv = [os.path.join(ROOT, "eval.py")] + SIM6[:6] + ["400"] + SIM6[7:] + ["--out", str(out), "--workers", workers]
    code, err = interrupt_when(argv, out.exists, tmp_path, wait=30)
    last = err.strip().splitlines()[-1]
    assert code == 130 and "Traceback" not in err and last.startswith("interrupted; ") and "--append" in last, err
    kept = len(lines(out))
    assert kept >= 2 and kept % 2 == 0                              # whole groups of 2, no torn line


def test_ctrl_c_in_train_is_one_line(toy, tmp_path):
    out = tmp_path / "run"
    argv = [os.path.join(ROOT, "train.py")] + TRAIN + ["--steps", "100000", "--data", toy, "--out", str(out)]
    code, err = interrupt_when(argv, lambda: os.path.exists(out / "model.safetensors"), tmp_path)
    assert code == 130 and err.strip().splitlines() == [
        "interrupted; the checkpoints already saved in --out are kept, --resume continues from the last"], err


# ---------------------------------------------------------------- robot.py ik's texts

def test_ik_says_a_non_finite_pose_is_not_finite():
    T = np.eye(4)
    T[0, 3] = np.nan
    with pytest.raises(ValueError, match="not finite") as e:
        robot.ik(T)
    assert "got shape" not in str(e.value)


def test_ik_command_refuses_a_negative_rot_weight(capsys):
    assert "--rot-weight -1" in refused(capsys, robot.main, ["ik", "0.2", "0", "0.1", "--rot-weight", "-1"])


def test_a_deeply_nested_calibration_file_is_one_line(tmp_path, capsys):
    """A calibration JSON nested 100,000 deep used to end `robot.py read` in a RecursionError traceback."""
    import robot
    from conftest import refused
    bad = tmp_path / "cal.json"
    bad.write_text('{"a":' * 100_000 + "1" + "}" * 100_000)
    from machinery.cli_guard import cli
    err = refused(capsys, lambda: sys.exit(cli(robot.main, "robot.py",
                                               ["read", "--port", "emulated", "--calibration", str(bad)])))
    assert "nested too deeply" in err


def test_sim_and_data_refuse_bad_input_in_one_line(tmp_path, capsys):
    """sim.py's parser printed its usage block on a bad choice (five lines); data.py called an existing non-folder
    'does not exist'."""
    import data
    import sim
    from conftest import refused
    from machinery.cli_guard import cli
    assert "invalid choice: 'nope'" in refused(capsys, lambda: sys.exit(cli(sim.main, "sim.py",
                                                                          ["demo", "--task", "nope"])))
    f = tmp_path / "file"
    f.write_text("x")
    assert f"{f} is not a folder" in refused(capsys, lambda: sys.exit(data.cli(["info", str(f)])))
