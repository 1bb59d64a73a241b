"""The one output rule (README "Safety and failure behaviour", Writers), as every writer keeps it.

An output is a regular file, or an absent path, of the writer's own kind. Never a device, a FIFO, a socket or a
symbolic link, and never one of the command's inputs or a file inside an input folder: both refused even with
--force, with real paths compared. An existing file of another kind is replaced only with --force. To judge an
existing file's kind the check reads a bounded prefix of it. A path taken from a file (study.json's "plot") is a
bare PNG file name in that file's folder. `data.py show` never writes over its own dataset. The atomic writer
itself refuses anything but a regular file, as the last line of defence. Every refusal is one line, exit code 2,
and the target is left as it was.

References: the file kinds and bytes before each refused command, tracemalloc's peak for the bounded read, and a
signal.alarm deadline instead of a hang on a FIFO. No test touches /dev/null or /dev/zero: the special files are
made in tmp_path.
"""
import contextlib
import json
import os
import shutil
import signal
import socket
import stat
import sys
import tracemalloc

import numpy as np
import pytest

import data
import eval as ev
from conftest import FIXTURES, refused
from machinery import cli, files, study_stats

INSTRUCTION = "Pick up a visible corner of the cloth and fold it over to the opposite side"
TRIAL = {"model": "m", "task": "pickplace-orange", "config": 1, "trial": 0, "acquisition": 1, "drop": 0}
SIM = ["sim", "--policy", "expert", "--task", "cloth-corner-box", "--trials", "1", "--time-limit", "1"]


@contextlib.contextmanager
def deadline(seconds):
    """Raise TimeoutError instead of hanging (a blocked open() of a FIFO is interrupted by the alarm)."""
    def ring(*_):
        raise TimeoutError(f"still running after {seconds} s (blocked on a FIFO?)")
    old = signal.signal(signal.SIGALRM, ring)
    signal.alarm(seconds)
    try:
        yield
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def kind_of(path):
    return stat.S_IFMT(os.lstat(path).st_mode)


def special(tmp_path, kind):
    """A FIFO, a socket, a character device (a null-device clone, root only) or a symlink to a file, in tmp_path.
    Returns (path, what stays true of it after a refused write)."""
    p = tmp_path / f"s_{kind}"
    if kind == "fifo":
        os.mkfifo(p)
    elif kind == "socket":
        s = socket.socket(socket.AF_UNIX)
        try:
            s.bind(str(p))
        except OSError as e:                                    # e.g. a tmp path over the 108-byte limit
            pytest.skip(f"no unix socket here: {e}")
        finally:
            s.close()
    elif kind == "chardev":
        try:
            os.mknod(p, stat.S_IFCHR | 0o600, os.makedev(1, 3))
        except (OSError, AttributeError) as e:
            pytest.skip(f"os.mknod needs root: {e}")
    else:
        target = tmp_path / "link_target.json"
        target.write_text("keep me\n")
        os.symlink(target, p)
    mode = kind_of(p)
    unchanged = lambda: kind_of(p) == mode and (kind != "symlink" or (tmp_path / "link_target.json").read_text()
                                                 == "keep me\n")
    return p, unchanged


def toy_folder(root, episodes=2, n=6):
    rng = np.random.default_rng(0)
    w = data.ToyWriter(str(root), "cloth-corner-fold", 7.5, (32, 32))
    for e in range(episodes):
        img = rng.integers(0, 256, (n, 32, 32, 3), dtype=np.uint8)
        ee = np.zeros((n, 20), np.float32)
        ee[:, 3:9] = [1, 0, 0, 1, 0, 0]
        joints = rng.normal(0, 1, (n, 6)).astype(np.float32)
        w.add({"observation.state": joints, "action": joints, "observation.ee6d": ee, "action.ee6d": ee,
               "observation.images.front": img, "observation.images.wrist": img,
               "annotations.corners_px": rng.uniform(2, 30, (n, 4, 2)).astype(np.float32),
               "annotations.segmentation": rng.integers(0, 7, (n, 32, 32)).astype(np.uint8)}, INSTRUCTION, seed=e)
    return str(root)


def show(capsys, *args):
    """`python data.py show ...` in-process: (exit code, stderr lines)."""
    capsys.readouterr()
    try:
        code = data.main(["show", *map(str, args)])
    except SystemExit as e:                                     # argparse (an unknown flag)
        code = e.code
    return code, capsys.readouterr().err.strip().splitlines()


def snapshot(folder):
    return {os.path.relpath(os.path.join(d, f), folder): open(os.path.join(d, f), "rb").read()
            for d, _, names in os.walk(folder) for f in names}


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return toy_folder(tmp_path_factory.mktemp("out_rule") / "toy")


@pytest.fixture(scope="module")
def run_dir(toy, tmp_path_factory):
    """A train.py checkpoint folder (one tiny step)."""
    import train
    out = str(tmp_path_factory.mktemp("out_rule_run") / "run")
    train.run(train.parse_args(["--regime", "baseline", "--stage", "adapt", "--init", "scratch", "--data", toy,
                                "--out", out, "--steps", "1", "--batch-size", "4", "--val-fraction", "0"]))
    return out


# ---------------------------------------------------------------- 1. data.py show --out

def test_show_never_writes_over_its_own_dataset(tmp_path, capsys):
    """--out on index.json, an episode file or a LeRobot folder's meta/ data/ videos/ is refused, even with
    --force; the dataset stays byte for byte and readable. The default DIR/contact_sheet.png still works."""
    root = toy_folder(tmp_path / "toy")
    before = snapshot(root)
    for target in ("index.json", "episodes/episode_000000.npz", "episodes/new.png"):
        for force in ((), ("--force",)):
            code, err = show(capsys, root, "--out", os.path.join(root, target), *force)
            assert code == 2 and len(err) == 1 and "input" in err[0] and target in err[0], (target, force, err)
    assert snapshot(root) == before
    data.open_dataset(root)                                     # still a dataset
    lr = shutil.copytree(os.path.join(FIXTURES, "lerobot_so101_v30"), tmp_path / "lr")
    lr_before = snapshot(lr)
    for target in ("meta/info.json", "data/chunk-000/file-000.parquet",
                   "videos/observation.images.front/chunk-000/file-000.mp4", "meta/sheet.png"):
        code, err = show(capsys, lr, "--out", os.path.join(lr, target), "--force")
        assert code == 2 and len(err) == 1 and "input" in err[0], (target, err)
    assert snapshot(lr) == lr_before
    for _ in range(2):                                          # the default: a PNG of its own kind, replaced
        assert show(capsys, root) == (0, [])
    sheet = os.path.join(root, "contact_sheet.png")
    assert cli.is_png(sheet) and set(snapshot(root)) == set(before) | {"contact_sheet.png"}


def test_show_out_needs_force_over_another_file_and_never_takes_a_special_file(tmp_path, capsys):
    """An existing non-PNG --out is replaced only with --force; a PNG is replaced; a FIFO, socket, device node or
    symlink is refused even with --force and stays what it was."""
    root = toy_folder(tmp_path / "toy")
    notes = tmp_path / "notes.txt"
    notes.write_text("my notes\n")
    code, err = show(capsys, root, "--out", notes)
    assert code == 2 and len(err) == 1 and "--force" in err[0] and notes.read_text() == "my notes\n"
    assert show(capsys, root, "--out", notes, "--force") == (0, []) and cli.is_png(notes)
    assert show(capsys, root, "--out", notes) == (0, [])       # now a PNG: its own kind
    for kind in ("fifo", "socket", "chardev", "symlink"):
        p, unchanged = special(tmp_path, kind)
        with deadline(20):
            code, err = show(capsys, root, "--out", p, "--force")
        assert code == 2 and len(err) == 1 and unchanged(), (kind, err)


# ---------------------------------------------------------------- 2. --force and special files

@pytest.mark.parametrize("kind", ["fifo", "socket", "chardev", "symlink"])
def test_force_never_replaces_a_device_fifo_socket_or_symlink(kind, tmp_path, capsys):
    """eval.py report --json, eval.py sim --json / --filmstrip and bench.py --json with --force refuse a special
    file in one line and leave it in place; write_atomic itself refuses one (the last line of defence)."""
    import bench
    log = tmp_path / "t.jsonl"
    log.write_text(json.dumps(TRIAL) + "\n")
    p, unchanged = special(tmp_path, kind)
    commands = [(ev.main, ["report", str(log), "--json", str(p), "--force"]),
                (ev.main, SIM + ["--out", str(tmp_path / "o.jsonl"), "--json", str(p), "--force"]),
                (ev.main, SIM + ["--out", str(tmp_path / "o.jsonl"), "--filmstrip", str(p), "--force"]),
                (bench.main, ["--quick", "--only", "render", "--json", str(p), "--force"])]
    for fn, argv in commands:
        with deadline(60):
            err = refused(capsys, fn, argv)
        assert str(p) in err and "--force" in err and unchanged(), (argv, err)
    with pytest.raises(files.OutputError, match="not a regular file"):
        files.write_atomic(str(p), b"x")
    assert unchanged() and sorted(os.listdir(tmp_path)) == sorted(
        ["t.jsonl", p.name] + (["link_target.json"] if kind == "symlink" else []))


# ---------------------------------------------------------------- 3. never over an input

def test_outputs_never_land_on_or_inside_an_input(run_dir, toy, tmp_path, capsys):
    """train.py --init RUN --out RUN --force, eval.py sim --ckpt RUN --out RUN/model.safetensors --force (or any
    path inside RUN, or through a symlinked alias of RUN) are refused; the checkpoint stays byte for byte."""
    import train
    before = snapshot(run_dir)
    alias = tmp_path / "alias"
    os.symlink(run_dir, alias)
    for init, out in ((run_dir, run_dir), (str(alias), run_dir), ("scratch", os.path.join(toy, "run"))):
        args = train.parse_args(["--regime", "baseline", "--init", init, "--data", toy, "--out", out, "--force",
                                 "--steps", "1", "--batch-size", "4", "--val-fraction", "0"])
        with pytest.raises(ValueError, match="input"):
            train.run(args)
    sim = ["sim", "--ckpt", run_dir, "--task", "cloth-corner-fold", "--trials", "1", "--time-limit", "1", "--force"]
    for flag, path in (("--out", os.path.join(run_dir, "model.safetensors")), ("--out", alias / "config.json"),
                       ("--out", os.path.join(run_dir, "new.jsonl")),
                       ("--filmstrip", os.path.join(run_dir, "film.png"))):
        extra = [] if flag == "--out" else ["--out", str(tmp_path / "t.jsonl")]
        err = refused(capsys, ev.main, sim + [flag, str(path)] + extra)
        assert "input" in err and str(path) in err, err
    assert snapshot(run_dir) == before and not os.path.exists(os.path.join(toy, "run"))


# ---------------------------------------------------------------- 4. study.json's "plot"

def study_file(folder, plot):
    trials = [dict(variant="control", task="cloth-corner-box", eval_config=c, trial=i, train_seed=s,
                   target_id=(i + s) % 2, grasp=1, placement=0) for s in (0, 1) for c in (1, 2) for i in range(3)]
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "study.json").write_text(json.dumps(dict(trials=trials, plot=plot)))
    return folder / "study.json"


@pytest.mark.parametrize("plot", ["../x.png", "ABS", 5, "sub/x.png", "x.txt", "", None, "study.json"])
def test_study_plot_is_a_bare_png_name_in_the_study_folder(plot, tmp_path, capsys):
    """"plot" outside the study folder (../, absolute, a subfolder), not a string, not a .png: one line naming it,
    with or without --force; nothing is written, the file outside keeps its bytes."""
    (tmp_path / "x.png").write_text("not mine\n")
    plot = str(tmp_path / "x.png") if plot == "ABS" else plot
    path = study_file(tmp_path / "study", plot)
    for force in ([], ["--force"]):
        err = refused(capsys, ev.main, ["report", "--study", str(path)] + force)
        assert '"plot"' in err and "file name" in err, err
    assert (tmp_path / "x.png").read_text() == "not mine\n" and os.listdir(tmp_path / "study") == ["study.json"]
    with pytest.raises(ValueError, match='"plot"'):            # reproduce.py's writer goes through the same check
        study_stats.write_study(json.loads(path.read_text()), str(tmp_path / "study"), ev.SPEC, reps=10)
    assert os.listdir(tmp_path / "study") == ["study.json"]


def test_study_plot_bare_name_is_written_beside_study_json(tmp_path, capsys):
    path = study_file(tmp_path / "study", "mine.png")
    ev.main(["report", "--study", str(path)])
    assert cli.is_png(tmp_path / "study" / "mine.png") and not (tmp_path / "study.png").exists()


# ---------------------------------------------------------------- 5. bounded reads, no hang

def test_output_check_reads_a_bounded_prefix_and_never_blocks_on_a_fifo(tmp_path, capsys):
    """A 64 MiB one-line file as --out is judged from a prefix (tracemalloc peak well under its size) and refused
    as another kind; a symlink to it is refused as a symlink; a FIFO --out / --json is refused at once (no open);
    a real trial log longer than the prefix is still recognised as one."""
    big = tmp_path / "big.bin"
    with open(big, "wb") as f:
        f.truncate(64 << 20)                                    # sparse: 64 MiB of zeros, no newline
    tracemalloc.start()
    try:
        err = refused(capsys, ev.main, SIM + ["--out", str(big), "--append"])
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert "other than a trial log" in err and peak < 16 << 20, (err, peak)
    os.symlink(big, tmp_path / "link.jsonl")
    assert "symbolic link" in refused(capsys, ev.main, SIM + ["--out", str(tmp_path / "link.jsonl"), "--append"])
    os.mkfifo(tmp_path / "fifo")
    log = tmp_path / "t.jsonl"
    log.write_text(json.dumps(TRIAL) + "\n")
    with deadline(20):
        for argv in (SIM + ["--out", str(tmp_path / "fifo"), "--append"], ["report", str(log), "--json",
                                                                            str(tmp_path / "fifo")]):
            assert "FIFO" in refused(capsys, ev.main, argv)
    assert stat.S_ISFIFO(os.lstat(tmp_path / "fifo").st_mode) and os.path.getsize(big) == 64 << 20
    long_log = tmp_path / "long.jsonl"
    line = json.dumps(TRIAL) + "\n"
    long_log.write_text(line * ((files.OWN_PREFIX // len(line)) + 1000))
    assert os.path.getsize(long_log) > files.OWN_PREFIX and cli.is_trial_log(str(long_log), ev.SPEC)


def test_sim_score_jsonl_takes_no_special_file(tmp_path, capsys):
    """`sim.py score --jsonl` appended through the atomic writer only; a FIFO there now gets one line before any
    episode runs (no hang, nothing replaced)."""
    import sim
    from machinery.cli_guard import cli
    fifo = tmp_path / "f"
    os.mkfifo(fifo)
    err = refused(capsys, lambda: sys.exit(cli(sim.main, "sim.py", ["score", "--task", "cloth-corner-box",
                                                                      "--episodes", "1", "--jsonl", str(fifo)])))
    assert "FIFO" in err and stat.S_ISFIFO(os.lstat(fifo).st_mode)


def test_robot_calibrate_refuses_a_special_file_before_the_arm_moves(tmp_path, capsys):
    """`robot.py calibrate --calibration PATH` checked PATH only when writing, after the operator had moved every
    joint through its range; a FIFO or symlink there is now refused in one line before the bus is touched."""
    import robot
    from machinery.cli_guard import cli
    link = tmp_path / "cal.json"
    os.symlink(tmp_path / "elsewhere.json", link)
    err = refused(capsys, lambda: sys.exit(cli(robot.main, "robot.py",
                                               ["calibrate", "--port", "emulated", "--calibration", str(link)])))
    assert "symbolic link" in err and os.path.islink(link)
