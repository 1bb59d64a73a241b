"""data.py refuses bad dataset folders with one line (README "Safety and failure behaviour"), before any work.

Every folder here is built in tmp_path: LeRobot v3.0 ones from a copy of tests/fixtures/lerobot_so101_v30, v2.1 ones
with test_data.build_v21 (pyarrow + PyAV directly), toy ones with data.ToyWriter and then edited by hand. Each test
states the rule it checks; the CLI ones use conftest.refused (exit code 2, one stderr line, no traceback).
"""
import json
import os
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from conftest import ROOT, refused
from test_data import FIX, _copy_fixture, _toy_arrays, build_v21

import data

TASK = "Pick up orange cube and place inside white box"


def cli(*argv):
    """data.py's command line as `python data.py ...` runs it: exits with its code."""
    sys.exit(data.cli(list(argv)))


def _edit_json(path, fn):
    d = json.loads(open(path).read())
    fn(d)
    open(path, "w").write(json.dumps(d))


def _edit_parquet(path, column, fn, type=None):
    """Replace one column of a parquet file by fn(its values as a Python list)."""
    t = pq.read_table(path)
    values = fn(t[column].to_pylist())
    i = t.column_names.index(column)
    pq.write_table(t.set_column(i, column, pa.array(values, type or t.schema.field(column).type)), path)


def _v30(tmp_path, **info):
    """A copy of the v3.0 fixture with meta/info.json's top-level keys replaced by `info`."""
    dst = _copy_fixture(tmp_path)
    _edit_json(dst / "meta" / "info.json", lambda d: d.update(info))
    return dst


def _toy(tmp_path, lengths=(6, 6, 6), fps=7.5):
    """A toy folder of len(lengths) episodes written by ToyWriter (64 x 64 images)."""
    root = tmp_path / "toy"
    w = data.ToyWriter(str(root), "pickplace-orange", fps, (64, 64))
    for e, n in enumerate(lengths):
        w.add({k: v[:n] for k, v in _toy_arrays(max(n, 1), seed=e).items()}, TASK, seed=e)
    return root


def _edit_npz(root, e, fn):
    """Rewrite toy episode e's npz with fn(dict of its arrays) (ToyWriter would refuse these arrays)."""
    p = root / "episodes" / f"episode_{e:06d}.npz"
    with np.load(p) as z:
        arrays = {k: z[k] for k in z.files}
    fn(arrays)
    np.savez_compressed(p, **arrays)


# ---- 1. fps is bounded to 1..1000 Hz, checked when the folder is opened --------------------------------------
@pytest.mark.parametrize("fps", [1e-4, 0.5, 1e6, 0, -30, float("nan"), float("inf"), None, "30", True])
def test_fps_outside_1_to_1000_hz_is_refused_when_opened(tmp_path, capsys, fps):
    """fps 1e-4 made the 7.5 Hz resampling allocate 1.5 GiB for 368 frames; fps 1e6 leaves one sample per episode;
    NaN failed late with 'cannot convert float NaN to integer', null with a traceback. The frame table is made
    consistent with the fps (timestamp = frame_index / fps), so only the fps bound can refuse it."""
    dst = _v30(tmp_path, fps=fps)
    if isinstance(fps, float) and np.isfinite(fps) and fps > 0:
        _edit_parquet(dst / "data" / "chunk-000" / "file-000.parquet", "timestamp",
                      lambda ts: [round(t * 30) / fps for t in ts])
    with pytest.raises(data.DatasetError, match=r"fps .*1\.\.1000 Hz"):
        data.open_dataset(str(dst))
    assert "1..1000 Hz" in refused(capsys, cli, "info", str(dst))


def test_toy_fps_outside_the_bound_is_refused(tmp_path):
    for fps in (1e-4, 1e6):
        root = _toy(tmp_path / str(fps), lengths=(2,), fps=fps)
        with pytest.raises(data.DatasetError, match=r"index.json: fps .*1\.\.1000 Hz"):
            data.TrainView(str(root), data.DataConfig.preset("tiny"))


# ---- 2. dataset content must agree with what the folder declares ------------------------------------------------
def test_toy_episode_without_action_ee6d_refuses_the_mixed_dataset(tmp_path, capsys):
    """The dataset has ee6d poses in every episode or uses FK for all; episode 1 alone falling back to FK would
    train on two different pose sources. Without ee6d declared anywhere, FK is used for every episode."""
    root = _toy(tmp_path)
    _edit_npz(root, 1, lambda a: a.pop("action.ee6d"))
    with pytest.raises(data.DatasetError, match=r"episode 1 .*'action.ee6d'.*every episode"):
        data.TrainView(str(root), data.DataConfig.preset("tiny"))
    assert "episode 1 " in refused(capsys, cli, "batch", str(root))
    # the same data with action.ee6d in no episode and not declared: FK for all, no error
    for e in (0, 2):
        _edit_npz(root, e, lambda a: a.pop("action.ee6d"))
    _edit_json(root / "index.json", lambda d: d["features"].pop("action.ee6d"))
    view = data.TrainView(str(root), data.DataConfig.preset("tiny"))
    s, a = data.episode_ee6d(view.ds, 0, view.gripper_threshold)
    from robot import fk
    j = view.ds.episode_arrays(0)["action"]
    np.testing.assert_allclose(a[:, :3], fk(np.deg2rad(j[:, :5].astype(np.float64)))[:, :3, 3], atol=1e-5)


def test_toy_image_of_another_size_than_declared_is_refused(tmp_path, capsys):
    root = _toy(tmp_path)
    _edit_npz(root, 2, lambda a: a.update({"observation.images.front": a["observation.images.front"][:, :32]}))
    with pytest.raises(data.DatasetError, match=r"episode 2 .*'observation.images.front'.*\(32, 64, 3\).*\[64, 64"):
        data.frame_summary(data.open_dataset(str(root)), 12)
    assert "(32, 64, 3)" in refused(capsys, cli, "frame", str(root), "12")


def test_declared_shape_must_match_the_stored_width(tmp_path, capsys):
    root = _toy(tmp_path)                                   # toy: [7] declared, 20 numbers stored per frame
    _edit_json(root / "index.json", lambda d: d["features"]["observation.ee6d"].update(shape=[7]))
    with pytest.raises(data.DatasetError, match=r"'observation.ee6d'.*20 numbers per frame.*\[7\]"):
        data.frame_summary(data.open_dataset(str(root)), 0)
    dst = _copy_fixture(tmp_path)                           # LeRobot: [7] declared, 6 joints stored
    _edit_json(dst / "meta" / "info.json", lambda d: d["features"]["observation.state"].update(shape=[7]))
    with pytest.raises(data.DatasetError, match=r"'observation.state'.*6 numbers per frame.*\[7\]"):
        data.open_dataset(str(dst))
    assert "[7]" in refused(capsys, cli, "info", str(dst))


def test_string_typed_column_is_refused(tmp_path, capsys):
    """Numbers stored as text were read as numbers (toy) or silently dropped (LeRobot: 'info' listed the feature,
    'frame' left it out, 'batch' said it was missing)."""
    root = _toy(tmp_path)
    _edit_npz(root, 0, lambda a: a.update({"observation.state": a["observation.state"].astype(str)}))
    with pytest.raises(data.DatasetError, match=r"episode 0 .*'observation.state'.*text"):
        data.frame_summary(data.open_dataset(str(root)), 0)
    dst = _copy_fixture(tmp_path)
    _edit_parquet(dst / "data" / "chunk-000" / "file-000.parquet", "observation.state",
                  lambda v: [json.dumps(x) for x in v], pa.string())
    with pytest.raises(data.DatasetError, match=r"'observation.state'.*string.*float32"):
        data.open_dataset(str(dst))
    assert "string" in refused(capsys, cli, "info", str(dst))


# ---- 3. one line, never a traceback ----------------------------------------------------------------------------
def test_generate_out_an_existing_file_is_refused(tmp_path, capsys):
    f = tmp_path / "notes.txt"
    f.write_text("mine")
    for out in (f, f / "sub"):
        err = refused(capsys, cli, "generate", "--task", "pickplace-orange", "--out", str(out), "--episodes", "1",
                      "--no-progress")
        assert "is a file" in err and f.read_text() == "mine"


def _episodes_parquet(dst):
    return dst / "meta" / "episodes" / "chunk-000" / "file-000.parquet"


BAD_METADATA = {   # name -> (edit of a v3.0 fixture copy, words the one line must hold)
    "episode_index null": (lambda d: _edit_parquet(_episodes_parquet(d), "episode_index", lambda v: [0, None, 2]),
                           "'episode_index' is None"),
    "length null": (lambda d: _edit_parquet(_episodes_parquet(d), "length", lambda v: [24, None, 36]),
                    "'length' is None"),
    "features a list": (lambda d: _edit_json(d / "meta" / "info.json",
                                             lambda i: i.update(features=list(i["features"]))),
                        "'features' must be an object"),
    "feature a string": (lambda d: _edit_json(d / "meta" / "info.json",
                                              lambda i: i["features"].update(action="float32")),
                         "features['action'] must be an object"),
    "shape a string": (lambda d: _edit_json(d / "meta" / "info.json",
                                            lambda i: i["features"]["action"].update(shape="6")),
                       "shape must be a list"),
    "video_path unknown field": (lambda d: _edit_json(d / "meta" / "info.json",
                                                      lambda i: i.update(video_path=i["video_path"] + "{camera}")),
                                 "video_path"),
    "data_path unknown field": (lambda d: _edit_json(d / "meta" / "info.json",
                                                     lambda i: i.update(data_path="data/{episode_index}.parquet")),
                                "data_path"),
    "fps null": (lambda d: _edit_json(d / "meta" / "info.json", lambda i: i.update(fps=None)), "fps"),
}


@pytest.mark.parametrize("name", list(BAD_METADATA))
def test_malformed_lerobot_metadata_gives_one_line(tmp_path, capsys, name):
    edit, words = BAD_METADATA[name]
    dst = _copy_fixture(tmp_path)
    edit(dst)
    with pytest.raises(data.DatasetError, match="."):
        data.open_dataset(str(dst))
    assert words in refused(capsys, cli, "info", str(dst)), name


def test_v21_episode_index_null_gives_one_line(tmp_path, capsys):
    root = build_v21(tmp_path / "v21")
    rows = [json.loads(t) for t in open(f"{root}/meta/episodes.jsonl")]
    rows[1]["episode_index"] = None
    open(f"{root}/meta/episodes.jsonl", "w").write("".join(json.dumps(r) + "\n" for r in rows))
    assert "meta/episodes.jsonl" in refused(capsys, cli, "info", root)


def test_deeply_nested_json_is_refused(tmp_path, capsys):
    nested = "[" * 100000 + "]" * 100000                   # valid JSON that Python's parser cannot recurse into
    root = _toy(tmp_path, lengths=(3,))
    (root / "index.json").write_text(nested)
    assert "nested" in refused(capsys, cli, "info", str(root))
    dst = _copy_fixture(tmp_path)
    for name in ("stats.json", "info.json"):
        (dst / "meta" / name).write_text(nested)
        with pytest.raises(data.DatasetError, match=f"{name} .*nested"):
            data.open_dataset(str(dst))
    assert "nested" in refused(capsys, cli, "info", str(dst))


def test_zero_length_episode_is_refused(tmp_path, capsys):
    """An episode without frames gave 'cannot reshape array of size 0' when training started."""
    root = _toy(tmp_path, lengths=(6, 0, 6))
    with pytest.raises(data.DatasetError, match=r"episode 1 has no frames"):
        data.open_dataset(str(root))
    assert "episode 1 has no frames" in refused(capsys, cli, "batch", str(root))
    v21 = build_v21(tmp_path / "v21", lengths=(12, 0))
    assert "episode 1 has no frames" in refused(capsys, cli, "info", v21)


def test_video_shorter_than_its_frame_table_says_so(tmp_path):
    """Episode 1's window moved past the end of the shared mp4: the message says the video is too short, and offers
    no --tolerance-s (train.py has no such flag, and no tolerance makes a missing frame appear)."""
    dst = _copy_fixture(tmp_path)
    col = "videos/observation.images.front/from_timestamp"
    _edit_parquet(_episodes_parquet(dst), col, lambda v: [v[0], v[1] + 100.0, v[2]])
    with pytest.raises(data.TimestampError, match=r"shorter than the frame table") as e:
        data.frame_summary(data.open_dataset(str(dst)), 30)
    assert "--tolerance-s" not in str(e.value) and "re-encode" in str(e.value)


def test_timestamp_jitter_message_names_the_commands_with_a_tolerance(tmp_path):
    """A frame 0.4 frame off its slot: the message names data.py's --tolerance-s (info, frame, batch) and says what
    train.py does (it has no such flag), for the video and for the frame table."""
    dst = _copy_fixture(tmp_path)
    col = "videos/observation.images.front/from_timestamp"
    _edit_parquet(_episodes_parquet(dst), col, lambda v: [v[0], v[1] + 0.4 / 30, v[2]])
    with pytest.raises(data.TimestampError) as e:
        data.frame_summary(data.open_dataset(str(dst)), 30)
    with pytest.raises(data.TimestampError) as t:
        data.open_dataset(build_v21(tmp_path / "v21", shift=(1, 4, 0.01)))
    for msg in (str(e.value), str(t.value)):
        assert "data.py info/frame/batch --tolerance-s" in msg and "train.py" in msg, msg


# ---- 4. the command line: Ctrl-C and a closed pipe ---------------------------------------------------------------
def test_ctrl_c_exits_130_with_one_line(monkeypatch, capsys):
    def interrupted(*a, **k):
        raise KeyboardInterrupt
    monkeypatch.setattr(data, "open_dataset", interrupted)
    with pytest.raises(SystemExit) as e:
        cli("info", FIX)
    err = capsys.readouterr().err.strip()
    assert e.value.code == 130 and err == "interrupted", err


@pytest.mark.parametrize("argv", [["info", FIX], ["frame", FIX, "3"], ["info", FIX, "--json"]])
def test_closed_pipe_exits_quietly(argv):
    """`python data.py info DIR | head -1`: the reader left; data.py stops without a word, with the exit status a
    shell shows for a program stopped by a closed pipe (141 = 128 + SIGPIPE), as git does."""
    r, w = os.pipe()
    os.close(r)                                             # the reader is gone before anything is written
    try:
        p = subprocess.run([sys.executable, os.path.join(ROOT, "data.py"), *argv], stdout=w, stderr=subprocess.PIPE,
                           text=True, cwd=ROOT, timeout=300)
    finally:
        os.close(w)
    assert (p.returncode, p.stderr) == (141, ""), p.stderr


def test_generate_refuses_an_episode_count_beyond_its_bound(tmp_path, capsys):
    """`data.py generate --episodes 1000000000000` ran (for ever) instead of being refused before any work."""
    out = tmp_path / "d"
    err = refused(capsys, cli, "generate", "--task", "cloth-corner-box", "--episodes", "1000000000000",
                  "--out", str(out))
    assert "above the maximum 100,000" in err and not out.exists()
