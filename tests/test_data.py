"""data.py: LeRobot v3.0 / v2.1 readers against independent references, errors, training view, toy datasets.

References: tests/fixtures/lerobot_so101_v30 (written by LeRobot 0.4.4's own writer; every value is a
closed-form function of (episode, frame) given in its README), v2.1 folders built here with pyarrow + PyAV
directly (not with data.py's writer), and hand computations. "facts L1.2" is that section of docs/facts.md.
"""
import json
import os
import shutil
import subprocess
import sys
from dataclasses import replace
from fractions import Fraction

import numpy as np
import pytest

from conftest import FIXTURES, ROOT

import data

FIX = os.path.join(FIXTURES, "lerobot_so101_v30")
EXPECTED = json.load(open(os.path.join(FIX, "expected.json")))
TOL_RGB = EXPECTED["notes"]["suggested_tolerance_rgb"]  # 6.0 (fixture README)
# The LeRobot tests need the optional extras; the README's test command installs them, so a missing one is an
# error here, never a silent skip.
try:
    import av
    import pyarrow as pa
    import pyarrow.parquet as pq
except ImportError as e:  # pragma: no cover
    raise ImportError(f"tests/test_data.py needs the optional extras: pip install -r requirements-extras.txt ({e})")


# ---- the fixture's generating formulas (README "Generating formulas") -------------------------------------------
def fixture_state(e, f, n):
    return [-20 + 10 * e + 1.0 * f, -90 + 5 * e + 2.0 * f, 90 - 1.5 * f, 45 - 10 * e + 0.5 * f, -5 + 1 * e + 0.25 * f,
            0.0 if f < n // 2 else 100.0]


def fixture_rgb(e, f, cam):
    return [7 * ((11 * f) % 36), 40 + 60 * e, 64 if cam.endswith("front") else 192]


@pytest.fixture(scope="module")
def fixture_ds():
    return data.open_dataset(FIX)


def test_fixture_metadata(fixture_ds):
    d = fixture_ds.describe()
    for k in ("format", "episodes", "frames", "fps", "tasks", "features", "robot_type", "episode_lengths"):
        assert d[k] == EXPECTED[k], k
    assert [(ep["start"], ep["stop"]) for ep in fixture_ds.episodes] == [(0, 24), (24, 54), (54, 90)]  # README
    assert [fixture_ds.task_of(ep["start"]) for ep in fixture_ds.episodes] == EXPECTED["episode_tasks"]
    assert {k: f["dtype"] for k, f in fixture_ds.features.items()} == EXPECTED["feature_dtypes"]
    assert fixture_ds.stats is not None and "q99" in fixture_ds.stats["observation.state"]
    # from_timestamp of each episode in the shared mp4 (README "Reading notes": 0, 0.8, 1.8)
    assert [ep["video"]["observation.images.front"][1] for ep in fixture_ds.episodes] == pytest.approx([0, 0.8, 1.8])


def test_fixture_checked_frames(fixture_ds):
    for ref in EXPECTED["frames_checked"]:
        fr = data.frame_summary(fixture_ds, ref["index"])
        for k in ("episode_index", "frame_index", "task"):
            assert fr[k] == ref[k], (ref["index"], k)
        assert fr["timestamp"] == pytest.approx(ref["timestamp"], abs=1e-7)
        assert fr["observation.state"] == ref["observation.state"]  # exact: multiples of 0.25 in float32
        assert fr["action"] == ref["action"]
        for cam, src in ref["source_rgb"].items():
            got = np.array(fr["cameras"][cam]["mean_rgb"])
            assert fr["cameras"][cam]["shape"] == [48, 64, 3]
            assert np.all(np.abs(got - src) <= TOL_RGB), (ref["index"], cam, got, src)
            assert np.all(np.abs(got - ref["mean_rgb"][cam]) <= 1.0), (ref["index"], cam, got)  # same dav1d decode


def test_fixture_every_frame_matches_formulas(fixture_ds):
    """All 90 frames x 2 cameras: state/action from the formulas, colour identifies the frame (off-by-one >= 77)."""
    for e, ep in enumerate(fixture_ds.episodes):
        n = ep["length"]
        arr = fixture_ds.episode_arrays(e)
        np.testing.assert_array_equal(arr["observation.state"], [fixture_state(e, f, n) for f in range(n)])
        act = np.array([fixture_state(e, f + 1, n) for f in range(n)])
        act[:, 5] = [0.0 if f + 1 < n // 2 else 100.0 for f in range(n)]  # gripper action steps one frame earlier
        np.testing.assert_array_equal(arr["action"], act)
        for cam in fixture_ds.cameras:
            imgs = fixture_ds.images(cam, e, np.arange(n))                    # (n, 48, 64, 3)
            mean = imgs.reshape(n, -1, 3).mean(1)
            ref = np.array([fixture_rgb(e, f, cam) for f in range(n)])
            assert np.abs(mean - ref).max() <= TOL_RGB, (e, cam, np.abs(mean - ref).max())


def test_cli_info_and_frame_json():
    run = lambda *a: subprocess.run([sys.executable, os.path.join(ROOT, "data.py"), *a], capture_output=True,
                                    text=True, cwd=ROOT)
    r = run("info", FIX, "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    for k in ("format", "episodes", "frames", "fps", "tasks", "features"):
        assert d[k] == EXPECTED[k], k
    r = run("frame", FIX, "53", "--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    assert (d["episode_index"], d["frame_index"]) == (1, 29)
    assert d["observation.state"] == [19, -27, 46.5, 49.5, 3.25, 100]   # README "last frame of episode 1"
    assert d["action"] == [20, -25, 45, 50, 3.5, 100]
    assert abs(d["cameras"]["observation.images.wrist"]["mean_rgb"][2] - 192) <= TOL_RGB
    r = run("frame", FIX, "90")
    assert r.returncode == 2 and "out of range" in r.stderr and r.stderr.count("\n") == 1


# ---- v3.0 variations, made from a copy of the fixture ----------------------------------------------------------
def _copy_fixture(tmp_path):
    dst = tmp_path / "ds"
    shutil.copytree(FIX, dst)
    for p in dst.rglob("*"):
        os.chmod(p, 0o755 if p.is_dir() else 0o644)
    return dst


def test_v30_variations_task_column_missing_stats_extra_keys(tmp_path):
    dst = _copy_fixture(tmp_path)
    os.remove(dst / "meta" / "stats.json")                                  # missing stats are tolerated
    info = json.loads((dst / "meta" / "info.json").read_text())
    info["tools"] = {"x": 1}                                                  # extra keys (LeRobot 0.6.1 adds some)
    info["features"]["observation.state"]["fps"] = 30                         # converter adds fps per feature
    (dst / "meta" / "info.json").write_text(json.dumps(info))
    t = pq.read_table(dst / "meta" / "tasks.parquet")                         # 0.6.1 names the index column 'task'
    pq.write_table(pa.table({"task_index": t["task_index"], "task": t["__index_level_0__"]}),
                   dst / "meta" / "tasks.parquet")
    # episode 2 moved to a second data file (LeRobot starts file-001 when file-000 reaches its size limit)
    d = pq.read_table(dst / "data" / "chunk-000" / "file-000.parquet")
    pq.write_table(d.slice(0, 54), dst / "data" / "chunk-000" / "file-000.parquet")
    pq.write_table(d.slice(54), dst / "data" / "chunk-000" / "file-001.parquet")
    p = dst / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    e = pq.read_table(p)
    i = e.column_names.index("data/file_index")
    pq.write_table(e.set_column(i, "data/file_index", pa.array([0, 0, 1], pa.int64())), p)
    ds = data.open_dataset(str(dst))
    assert ds.stats is None and ds.tasks == EXPECTED["tasks"] and ds.num_frames == 90
    assert data.frame_summary(ds, 89)["action"] == [36, -8, 36, 43, 6, 100]
    assert data.frame_summary(ds, 54)["observation.state"] == fixture_state(2, 0, 36)


def _poison(dst, key, row, value):
    """Set one number of a vector column of the fixture copy's data file (row = global frame index)."""
    p = dst / "data" / "chunk-000" / "file-000.parquet"
    t = pq.read_table(p)
    col = np.asarray(t[key].to_pylist(), np.float32)
    col[row, 1] = value
    arr = pa.FixedSizeListArray.from_arrays(pa.array(col.reshape(-1)), col.shape[1])
    pq.write_table(t.set_column(t.column_names.index(key), key, arr), p)


def test_non_finite_state_or_action_is_refused_before_statistics(tmp_path, capsys):
    # one NaN in observation.state gave NaN statistics and NaN training, exit code 0
    dst = _copy_fixture(tmp_path)
    _poison(dst, "observation.state", 24 + 7, np.nan)                          # episode 1 (24 frames before), frame 7
    with pytest.raises(data.DatasetError, match=r"'observation.state' .*nan.* episode 1, frame 7"):
        data.TrainView(str(dst), data.DataConfig.preset("tiny"))
    assert data.main(["batch", str(dst)]) == 2
    err = capsys.readouterr().err
    assert "episode 1, frame 7" in err and err.count("\n") == 1
    # frame --json still shows the stored frame, as valid JSON: NaN becomes null
    assert data.main(["frame", str(dst), "31", "--json"]) == 0
    d = json.loads(capsys.readouterr().out, parse_constant=lambda c: pytest.fail(f"bare {c} in frame --json"))
    assert d["observation.state"][1] is None and d["observation.state"][0] == fixture_state(1, 7, 30)[0]
    _poison(dst, "observation.state", 31, 0.0)
    _poison(dst, "action", 54 + 3, -np.inf)                                   # inf in the action: episode 2, frame 3
    with pytest.raises(data.DatasetError, match=r"'action' .*-inf.* episode 2, frame 3"):
        data.TrainView(str(dst), data.DataConfig.preset("tiny"))
    # statistics are checked too (e.g. ones read back from a corrupt config.json)
    with pytest.raises(data.DatasetError, match="not finite"), np.errstate(all="ignore"):
        data.proprio_stats(np.array([[np.inf] * 20, [0.0] * 20]))
    with pytest.raises(data.DatasetError, match="not finite"):
        data.TrainView(FIX, data.DataConfig.preset("tiny"), stats={"proprio_mean": [0.0] * 20,
                                                                 "proprio_std": [float("nan")] * 20})


def test_missing_field_and_corrupt_files_give_clear_errors(tmp_path):
    dst = _copy_fixture(tmp_path)
    info = json.loads((dst / "meta" / "info.json").read_text())
    (dst / "meta" / "info.json").write_text(json.dumps({k: v for k, v in info.items() if k != "fps"}))
    with pytest.raises(data.DatasetError, match="'fps'"):
        data.open_dataset(str(dst))
    (dst / "meta" / "info.json").write_text(json.dumps(info))
    p = dst / "data" / "chunk-000" / "file-000.parquet"
    raw = p.read_bytes()
    p.write_bytes(raw[: len(raw) // 2])                                      # truncated: no parquet footer
    with pytest.raises(data.DatasetError, match="corrupt"):
        data.open_dataset(str(dst))
    p.write_bytes(raw)
    v = dst / "videos" / "observation.images.front" / "chunk-000" / "file-000.mp4"
    v.write_bytes(b"\x00" * 64 + v.read_bytes()[64:200])
    ds = data.open_dataset(str(dst))
    with pytest.raises(data.DatasetError, match="corrupt"):
        data.frame_summary(ds, 3)


def test_video_timestamp_mismatch_beyond_tolerance(tmp_path):
    """Episode 1's window shifted by 0.4 frame (13.3 ms): no decoded frame within 1e-4 s -> TimestampError;
    a tolerance of 20 ms accepts it (the nearest frame is then still the right one)."""
    dst = _copy_fixture(tmp_path)
    p = dst / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    t = pq.read_table(p)
    col = "videos/observation.images.front/from_timestamp"
    vals = t[col].to_pylist()
    vals[1] += 0.4 / 30
    t = t.set_column(t.column_names.index(col), col, pa.array(vals, pa.float64()))
    pq.write_table(t, p)
    with pytest.raises(data.TimestampError, match="tolerance"):
        data.frame_summary(data.open_dataset(str(dst)), 30)
    fr = data.frame_summary(data.open_dataset(str(dst), tolerance_s=0.02), 30)
    assert abs(fr["cameras"]["observation.images.front"]["mean_rgb"][0] - fixture_rgb(1, 6, "front")[0]) <= TOL_RGB


# ---- a v2.1 folder built here with pyarrow + PyAV (layout of facts L1.2) ----------------------------------------
V21_TASKS = ["fold the cloth", "pick the cube"]


def v21_colour(e, f):
    return (7 * ((11 * f) % 36), 50 + 100 * e, 128)


def build_v21(root, lengths=(12, 9), fps=30, shift=None):
    """Two episodes; `observation.images.top` an h264 video, `observation.images.wrist` an image column (PNG).
    The state is SO-101 joints in degrees (pre-0.3 names `main_*`), shuffled column order is avoided."""
    from PIL import Image
    root = str(root)
    names = [f"main_{j}" for j in data.SO101_JOINTS]
    info = dict(codebase_version="v2.1", robot_type="so100", total_episodes=len(lengths), total_frames=sum(lengths),
                total_tasks=2, total_videos=len(lengths), total_chunks=1, chunks_size=1000, fps=fps,
                splits={"train": f"0:{len(lengths)}"}, some_future_key=[1, 2],
                data_path="data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
                video_path="videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
                features={"observation.state": {"dtype": "float32", "shape": [6], "names": {"motors": names}},
                          "action": {"dtype": "float32", "shape": [6], "names": {"motors": names}},
                          "observation.images.top": {"dtype": "video", "shape": [48, 64, 3],
                                                     "names": ["height", "width", "channel"]},
                          "observation.images.wrist": {"dtype": "image", "shape": [48, 64, 3],
                                                       "names": ["height", "width", "channel"]},
                          **{k: {"dtype": "int64" if k != "timestamp" else "float32", "shape": [1], "names": None}
                             for k in data.DEFAULT_FEATURES}})
    os.makedirs(f"{root}/meta")
    json.dump(info, open(f"{root}/meta/info.json", "w"))
    with open(f"{root}/meta/tasks.jsonl", "w") as fh:
        for i, t in enumerate(V21_TASKS):
            fh.write(json.dumps({"task_index": i, "task": t}) + "\n")
    g = 0
    with open(f"{root}/meta/episodes.jsonl", "w") as fh:
        for e, n in enumerate(lengths):
            fh.write(json.dumps({"episode_index": e, "tasks": [V21_TASKS[e % 2]], "length": n}) + "\n")
            state = np.array([[10 * e + f, -f, 2 * f, 0.5 * f, 0.0, 100.0 if f < n // 2 else 0.0]
                              for f in range(n)], np.float32)
            ts = np.arange(n, dtype=np.float32) / fps
            if shift is not None and e == shift[0]:
                ts[shift[1]] += shift[2]
            pngs = []
            for f in range(n):
                b = __import__("io").BytesIO()
                Image.fromarray(np.full((48, 64, 3), v21_colour(e, f), np.uint8)).save(b, format="PNG")
                pngs.append({"bytes": b.getvalue(), "path": None})
            vec = lambda a: pa.FixedSizeListArray.from_arrays(pa.array(a.reshape(-1)), 6)
            t = pa.table({"observation.state": vec(state), "action": vec(state + 1),
                          "observation.images.wrist": pa.array(pngs, pa.struct([("bytes", pa.binary()),
                                                                                ("path", pa.string())])),
                          "timestamp": pa.array(ts), "frame_index": pa.array(np.arange(n)),
                          "episode_index": pa.array(np.full(n, e)), "index": pa.array(g + np.arange(n)),
                          "task_index": pa.array(np.full(n, e % 2))})
            os.makedirs(f"{root}/data/chunk-000", exist_ok=True)
            pq.write_table(t, f"{root}/data/chunk-000/episode_{e:06d}.parquet")
            vdir = f"{root}/videos/chunk-000/observation.images.top"
            os.makedirs(vdir, exist_ok=True)
            with av.open(f"{vdir}/episode_{e:06d}.mp4", "w") as c:
                s = c.add_stream("libx264", rate=fps)
                s.width, s.height, s.pix_fmt = 64, 48, "yuv420p"
                s.options = {"g": "2", "crf": "18"}
                for f in range(n):
                    fr = av.VideoFrame.from_ndarray(np.full((48, 64, 3), v21_colour(e, f), np.uint8), format="rgb24")
                    fr.pts, fr.time_base = f, Fraction(1, fps)
                    for pkt in s.encode(fr):
                        c.mux(pkt)
                for pkt in s.encode():
                    c.mux(pkt)
            g += n
    return root


def test_v21_folder_is_read(tmp_path):
    ds = data.open_dataset(build_v21(tmp_path / "v21"))
    d = ds.describe()
    assert (d["format"], d["episodes"], d["frames"], d["fps"]) == ("lerobot-v2.1", 2, 21, 30)
    assert d["tasks"] == V21_TASKS and d["features"]["observation.images.wrist"] == [48, 64, 3]
    assert ds.stats is None
    fr = data.frame_summary(ds, 12 + 7)                                      # episode 1, frame 7
    assert (fr["episode_index"], fr["frame_index"], fr["task"]) == (1, 7, "pick the cube")
    assert fr["observation.state"] == [17, -7, 14, 3.5, 0, 0]
    assert fr["cameras"]["observation.images.wrist"]["mean_rgb"] == list(map(float, v21_colour(1, 7)))  # PNG exact
    assert np.all(np.abs(np.array(fr["cameras"]["observation.images.top"]["mean_rgb"]) - v21_colour(1, 7)) <= TOL_RGB)
    top = ds.images("observation.images.top", 0, np.arange(12)).reshape(12, -1, 3).mean(1)
    assert np.abs(top - [v21_colour(0, f) for f in range(12)]).max() <= TOL_RGB
    # joints reordered by name and converted with robot.fk: frame 0 of episode 0 is (0, 0, 0, 0, 0) deg
    from robot import fk
    s, a = data.episode_ee6d(ds, 0, data.gripper_middle(ds))
    np.testing.assert_allclose(s[0, :3], fk(np.zeros(5))[:3, 3], atol=1e-6)
    assert s[0, 9] == 0.0 and s[-1, 9] == 1.0                                 # gripper 100 = open, 0 = closed


def test_v21_table_timestamp_mismatch(tmp_path):
    with pytest.raises(data.TimestampError, match=r"episode 1, frame 4.*tolerance"):
        data.open_dataset(build_v21(tmp_path / "v21", shift=(1, 4, 0.01)))


# ---- the training view: 7.5 Hz, chunks, normalisation, batches -----------------------------------------------
def ee6d_by_hand(joints_deg, gripper_closed):
    """robot.fk + rot6d [r00, r01, r10, r11, r20, r21] (docs/conventions.md "Actions"), independently of data.py."""
    from robot import fk
    T = fk(np.deg2rad(np.asarray(joints_deg[:5], dtype=np.float64)))
    R = T[:3, :3]
    return np.array([*T[:3, 3], R[0, 0], R[0, 1], R[1, 0], R[1, 1], R[2, 0], R[2, 1], gripper_closed] + [0.0] * 10)


@pytest.fixture(scope="module")
def view(fixture_ds):
    from machinery.tokenizers import WordTokenizer
    return data.TrainView(fixture_ds, data.DataConfig.preset("tiny"), tokenizer=WordTokenizer())


def test_resampling_to_7p5hz_by_hand():
    assert data.resample_indices(24, 30, 7.5).tolist() == [0, 4, 8, 12, 16, 20]
    assert data.resample_indices(30, 30, 7.5).tolist() == [0, 4, 8, 12, 16, 20, 24, 28]
    assert data.resample_indices(7, 10, 7.5).tolist() == [0, 1, 3, 4, 5]       # 0, 4/3, 8/3, 4, 16/3 rounded
    assert data.resample_indices(5, 7.5, 7.5).tolist() == [0, 1, 2, 3, 4]


def test_chunk_at_episode_end_repeats_last_pose(view, fixture_ds):
    assert len(view) == 6 + 8 + 9                                          # 24, 30, 36 frames at 30 -> 7.5 Hz
    item = view[5]                                                          # episode 0, frame 20: the last sample
    assert (int(item["episode_index"]), int(item["frame_index"])) == (0, 20)
    act = item["action"].numpy()                                            # (30, 20)
    assert act.shape == (30, 20)
    # action(e, f) = state(e, f+1) (README); gripper 100 = open -> 0, 0 -> closed 1
    a = lambda e, f, n: ee6d_by_hand(fixture_state(e, f + 1, n), 0.0 if fixture_state(e, f + 1, n)[5] > 50 else 1.0)
    np.testing.assert_allclose(act[0], a(0, 20, 24), atol=1e-5)
    np.testing.assert_allclose(act[1:], np.repeat(a(0, 23, 24)[None], 29, 0), atol=1e-5)   # last frame repeated
    assert item["action_is_pad"].tolist() == [False] + [True] * 29
    item = view[6]                                                          # episode 1, frame 0
    act = item["action"].numpy()
    for j in range(8):                                                      # 0, 4, ..., 28 exist
        np.testing.assert_allclose(act[j], a(1, 4 * j, 30), atol=1e-5)
    np.testing.assert_allclose(act[8:], np.repeat(a(1, 29, 30)[None], 22, 0), atol=1e-5)
    assert act[0, 9] == 1.0 and act[-1, 9] == 0.0                           # gripper closed early, open at the end
    # proprio = current pose (state at frame 0 of episode 1), normalised
    raw = data.unnormalize_proprio(item["proprio"].numpy(), view.stats)
    np.testing.assert_allclose(raw, ee6d_by_hand(fixture_state(1, 0, 30), 1.0), atol=1e-5)


def test_normalisation_round_trips_through_config_json(view):
    stats = json.loads(json.dumps(view.config_dict()))                     # what config.json stores
    x = np.concatenate([view.proprio[e] for e in view.episodes])            # (N, 20) raw proprio
    z = data.normalize_proprio(x, stats)
    np.testing.assert_allclose(data.unnormalize_proprio(z, stats), x, atol=1e-6)
    spread = x.std(0) > view.cfg.std_floor
    np.testing.assert_allclose(z.mean(0), 0, atol=1e-5)
    np.testing.assert_allclose(z.std(0)[spread], 1, atol=1e-4)
    assert spread[:2].all() and not spread[10:].any()                       # x, y vary; second arm is zeros
    from machinery.tokenizers import WordTokenizer
    again = data.TrainView(view.ds, view.cfg, stats=stats, tokenizer=WordTokenizer())
    assert np.array_equal(again[9]["proprio"].numpy(), view[9]["proprio"].numpy())


def test_loaders_split_by_episode_and_batch_format():
    cfg = data.DataConfig.preset("tiny")
    cfg.batch_size, cfg.val_fraction, cfg.num_workers = 4, 0.34, 0
    tl, vl, conf = data.make_loaders(FIX, cfg)
    assert sorted(conf["train_episodes"] + conf["val_episodes"]) == [0, 1, 2] and len(conf["val_episodes"]) == 1
    b = next(iter(tl))
    S = cfg.image_size
    assert cfg.num_views == 2 and cfg.max_len == 20                         # the tiny model's slots and text length
    assert b["images"].shape == (4, 2, 3, S, S) and b["images"].dtype == torch_dtype("float32")
    assert b["image_mask"].tolist() == [[True, True]] * 4
    assert b["input_ids"].shape == (4, 20) and b["input_ids"].dtype == torch_dtype("int64")
    # the full model's three slots: the third one is empty (zeros, masked)
    full = data.TrainView(tl.dataset.ds, replace(cfg, num_views=3, max_len=50), tl.dataset.episodes)[0]
    assert full["images"].shape == (3, 3, S, S) and full["image_mask"].tolist() == [True, True, False]
    assert full["images"][2].abs().sum() == 0 and full["input_ids"].shape == (50,)
    assert b["proprio"].shape == (4, 20) and b["action"].shape == (4, 30, 20)
    assert b["domain_id"].dtype == torch_dtype("int64") and b["episode_index"].shape == (4,)
    assert set(b["episode_index"].tolist()) <= set(conf["train_episodes"])
    # proprio statistics come from the training episodes only (hand-computed FK poses at the 7.5 Hz frames)
    poses = [ee6d_by_hand(fixture_state(e, f, n), 1.0 if fixture_state(e, f, n)[5] < 50 else 0.0)
             for e, n in enumerate((24, 30, 36)) if e in conf["train_episodes"] for f in range(0, n, 4)]
    np.testing.assert_allclose(conf["proprio_mean"], np.mean(poses, 0), atol=1e-5)
    vb = next(iter(vl))
    assert set(vb["episode_index"].tolist()) == set(conf["val_episodes"])
    # ImageNet normalisation of the flat front colour of (episode, frame) within the video tolerance
    e, f = int(vb["episode_index"][0]), int(vb["frame_index"][0])
    mean, std = np.array([0.485, 0.456, 0.406]), np.array([0.229, 0.224, 0.225])
    got = vb["images"][0, 0].mean((1, 2)).numpy() * std + mean
    assert np.abs(got * 255 - fixture_rgb(e, f, "front")).max() <= TOL_RGB


def torch_dtype(name):
    import torch
    return getattr(torch, name)


# ---- toy folders and the LeRobot v3.0 export -------------------------------------------------------------------
def _toy_arrays(n, H=64, W=64, seed=0):
    rng = np.random.default_rng(seed)
    col = lambda f, b: np.full((H, W, 3), (7 * ((11 * f) % 36), 90, b), np.uint8)
    j = np.cumsum(rng.normal(0, 2, (n, 6)), 0).astype(np.float32)
    j[:, 5] = np.where(np.arange(n) < n // 2, 80.0, 5.0)
    ee = np.zeros((n, 20), np.float32)
    ee[:, :9] = rng.normal(0, 0.1, (n, 9))
    ee[:, 9] = (np.arange(n) >= n // 2)
    return {"observation.state": j, "action": np.roll(j, -1, 0), "observation.ee6d": ee,
            "action.ee6d": np.roll(ee, -1, 0),
            "observation.images.front": np.stack([col(f, 64) for f in range(n)]),
            "observation.images.wrist": np.stack([col(f, 192) for f in range(n)]),
            "annotations.target_px": rng.uniform(0, 64, (n, 2)).astype(np.float32),
            "annotations.segmentation": rng.integers(0, 5, (n, H, W)).astype(np.uint8)}


def test_toy_folder_export_to_lerobot_v30_round_trip(tmp_path):
    w = data.ToyWriter(str(tmp_path / "toy"), "pickplace-orange", 7.5, (64, 64))
    arrs = _toy_arrays(12)
    w.add(arrs, "Pick up orange cube and place inside white box", seed=3)
    toy = data.open_dataset(str(tmp_path / "toy"))
    assert toy.describe()["format"] == "toy" and toy.num_frames == 12
    out = data.write_lerobot(toy, str(tmp_path / "lr"))
    with pytest.raises(data.DatasetError, match="already exists"):
        data.write_lerobot(toy, out)
    r = subprocess.run([sys.executable, os.path.join(ROOT, "data.py"), "info", str(tmp_path / "toy"), "--json"],
                       capture_output=True, text=True, cwd=ROOT)
    d = json.loads(r.stdout)
    assert (d["format"], d["episodes"], d["frames"], d["fps"]) == ("toy", 1, 12, 7.5)
    assert d["features"]["observation.images.wrist"] == [64, 64, 3] and d["features"]["action.ee6d"] == [20]
    lr = data.open_dataset(out)
    d = lr.describe()
    assert (d["format"], d["episodes"], d["frames"], d["fps"]) == ("lerobot-v3.0", 1, 12, 7.5)
    assert d["tasks"] == ["Pick up orange cube and place inside white box"]
    assert lr.features["observation.images.front"]["dtype"] == "video"
    for k in ("observation.state", "action", "observation.ee6d", "action.ee6d"):
        np.testing.assert_array_equal(lr.episode_arrays(0)[k], arrs[k])
    for cam, b in (("observation.images.front", 64), ("observation.images.wrist", 192)):
        m = lr.images(cam, 0, np.arange(12)).reshape(12, -1, 3).mean(1)
        assert np.abs(m - [(7 * ((11 * f) % 36), 90, b) for f in range(12)]).max() <= TOL_RGB
    # the tasks table has LeRobot's pandas index metadata (facts L1.3)
    meta = json.loads(pq.read_table(os.path.join(out, "meta", "tasks.parquet")).schema.metadata[b"pandas"])
    assert meta["index_columns"] == ["task"]
    # both folders give the same training samples (annotations only from the toy one)
    from machinery.tokenizers import WordTokenizer
    cfg = data.DataConfig.preset("tiny")
    a, b = (data.TrainView(x, cfg, tokenizer=WordTokenizer()) for x in (toy, lr))
    ia, ib = a[len(a) - 1], b[len(b) - 1]
    assert np.array_equal(ia["action"].numpy(), ib["action"].numpy())
    assert ia["segmentation"].shape == (64, 64) and "segmentation" not in ib
    # a corrupt episode file gives one clear error naming it
    f = tmp_path / "toy" / toy.episodes[0]["file"]
    f.write_bytes(f.read_bytes()[:100])
    with pytest.raises(data.DatasetError, match="episode_000000.npz.*corrupt"):
        data.frame_summary(data.open_dataset(str(tmp_path / "toy")), 0)


def test_generate_reload_show_and_lerobot_round_trip(tmp_path):
    """One pickplace-orange demonstration through the CLI (generate + --write-lerobot), reloaded from disk."""
    import sim
    from robot import fk
    out, lr = str(tmp_path / "toy"), str(tmp_path / "toy_lerobot")
    r = subprocess.run([sys.executable, os.path.join(ROOT, "data.py"), "generate", "--task", "pickplace-orange",
                        "--episodes", "1", "--preset", "tiny", "--out", out, "--write-lerobot", lr, "--no-progress"],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    toy = data.open_dataset(out)
    d = toy.describe()
    assert (d["format"], d["episodes"], d["fps"]) == ("toy", 1, 7.5)
    assert d["tasks"] == [sim.INSTRUCTIONS["pickplace-orange"]]
    assert d["features"]["observation.images.front"] == [64, 64, 3]
    ep = toy.episodes[0]
    assert ep["success"] and ep["score"]["acquisition"] == 1 and ep["score"]["drop"] == 1
    arr = toy.episode_arrays(0)
    n = ep["length"]
    # joints are stored in LeRobot units and agree with the stored poses through robot.fk
    T = fk(np.deg2rad(arr["observation.state"][:, :5].astype(np.float64)))
    np.testing.assert_allclose(arr["observation.ee6d"][:, :3], T[:, :3, 3], atol=1e-5)
    np.testing.assert_allclose(arr["observation.state"][:, 5], 100 * (1 - arr["observation.ee6d"][:, 9]), atol=1e-3)
    # annotations per frame; the first frame is exactly what a fresh world with the recorded seed shows
    ann = toy.annotations(0, np.arange(n))
    assert ann["segmentation"].shape == (n, 64, 64) and ann["target_px"].shape == (n, 2)
    w = sim.World("pickplace-orange", image_size=64)
    w.reset(seed=ep["seed"])
    o = w.observe()
    assert np.array_equal(toy.images("observation.images.front", 0, [0])[0], o["primary"])
    np.testing.assert_allclose(ann["target_px"][0], o["annotations"]["target_px"], atol=1e-4)
    assert np.array_equal(ann["segmentation"][0], o["annotations"]["segmentation"])
    # the orange cube's label (by colour) sits under its annotated pixel
    x, y = ann["target_px"][0].astype(int)
    assert ann["segmentation"][0][y, x] == sim.SEG["cube_orange"]
    # LeRobot v3.0 export read back by our own reader
    back = data.open_dataset(lr)
    assert (back.format, back.num_frames, back.fps, back.tasks) == ("lerobot-v3.0", n, 7.5, d["tasks"])
    for k in ("observation.state", "action", "observation.ee6d", "action.ee6d"):
        np.testing.assert_array_equal(back.episode_arrays(0)[k], arr[k])
    for cam in toy.cameras:
        a = toy.images(cam, 0, np.arange(n)).astype(float)
        b = back.images(cam, 0, np.arange(n)).astype(float)
        assert np.abs(a - b).mean() < 6.0, cam                              # lossy AV1, right frames
    # the live observation path (eval) gives the proprio the training view gives for the same frame
    from machinery.tokenizers import WordTokenizer
    v = data.TrainView(toy, data.DataConfig.preset("tiny"), tokenizer=WordTokenizer())
    np.testing.assert_allclose(data.prepare_proprio(o["state_ee6d"], v.stats), v[0]["proprio"].numpy(), atol=1e-6)
    # a second run into the same folder resumes: episode 0 is kept byte for byte, one episode is appended
    before = open(os.path.join(out, toy.episodes[0]["file"]), "rb").read()
    data.generate("pickplace-orange", out, episodes=2, cfg=data.ToyConfig.preset("tiny"), progress=False)
    again = data.open_dataset(out)
    assert again.num_episodes == 2 and again.episodes[1]["seed"] == ep["seed"] + 1
    assert open(os.path.join(out, toy.episodes[0]["file"]), "rb").read() == before
    with pytest.raises(data.DatasetError, match="already holds"):
        data.generate("cloth-corner-box", out, episodes=3, cfg=data.ToyConfig.preset("tiny"), progress=False)
    # contact sheet
    png = data.show(out)
    from PIL import Image
    assert Image.open(png).size == (8 * 128, 2 * (2 * 128 + 14))


def test_camera_slots_from_names():
    k = lambda *names: [f"observation.images.{n}" for n in names]
    assert data.pick_cameras(k("front", "wrist")) == tuple(k("front", "wrist"))
    assert data.pick_cameras(k("wrist", "top")) == tuple(k("top", "wrist"))
    assert data.pick_cameras(k("image", "image2", "image3")) == tuple(k("image", "image2"))  # X-VLA hub names
    assert data.pick_cameras(k("up", "side")) == (k("up")[0], None)        # no wrist camera: slot 1 masked
    assert data.pick_cameras(k("up", "side"), wrist=k("side")[0]) == tuple(k("up", "side"))
    with pytest.raises(data.DatasetError, match="laptop"):
        data.pick_cameras(k("front", "wrist"), primary="observation.images.laptop")


def test_worker_forked_after_the_parent_decoded_a_video(fixture_ds):
    """Regression: swscale's cached thread pool made DataLoader workers forked after a decode in the parent
    hang forever. DataLoader(timeout=...) turns a hang into an error instead of a stuck suite."""
    import torch
    from machinery.tokenizers import WordTokenizer
    view = data.TrainView(fixture_ds, data.DataConfig.preset("tiny"), [1], tokenizer=WordTokenizer())
    first = view[0]                                                          # decode in the parent first
    loader = torch.utils.data.DataLoader(view, batch_size=8, num_workers=1, timeout=30)
    b = next(iter(loader))
    assert torch.equal(b["images"][0], first["images"])


def test_oversample_start_repeats_only_the_first_frames(fixture_ds):
    """TrainView.oversample_start: the fixture's 3 episodes (24/30/36 frames at 30 fps -> 6/8/9 at 7.5 Hz)."""
    from collections import Counter
    v = data.TrainView(fixture_ds, data.DataConfig.preset("tiny"))
    assert len(v) == 6 + 8 + 9
    assert v.oversample_start(2, 3) == 3 * 2                                 # 2 early frames in each episode
    assert len(v) == 23 + 2 * 6
    c = Counter(v.index)
    assert all(c[(e, k)] == (3 if k < 2 else 1) for (e, k) in c) and len(c) == 23
    assert v.oversample_start(0, 5) == 0 and len(v) == 35                   # nothing early: nothing added
    with pytest.raises(ValueError, match="repeat >= 1"):
        v.oversample_start(2, 0)


def test_generate_refuses_a_foreign_folder_and_bad_values(tmp_path, capsys):
    # a non-empty folder that is not a toy dataset is not ours to write into: refused, nothing in it changes
    busy = tmp_path / "notes"
    busy.mkdir()
    (busy / "notes.txt").write_text("mine")
    assert data.main(["generate", "--task", "pickplace-orange", "--out", str(busy), "--no-progress"]) == 2
    assert sorted(os.listdir(busy)) == ["notes.txt"] and (busy / "notes.txt").read_text() == "mine"
    assert "not a toy dataset" in capsys.readouterr().err
    for argv in (["--episodes", "0"], ["--scale", "-1"], ["--image-size", "8"]):   # refused before any work
        with pytest.raises(SystemExit) as e:
            data.main(["generate", "--task", "pickplace-orange", "--out", str(tmp_path / "new"), *argv])
        assert e.value.code == 2 and not (tmp_path / "new").exists()


def test_counterpart_demonstrations_share_the_scene_and_name_the_other_cube(tmp_path, capsys):
    """--counterparts (multicolour): each scene is recorded twice, naming each cube once. The pair's first frames
    are the same images under the two instructions, and each demonstration grasps on its commanded cube's side
    (image left = robot -y, sim.py). Resuming after the first episode of a pair records its counterpart."""
    out = str(tmp_path / "ppm")
    argv = ["generate", "--task", "pickplace-multicolor", "--out", out, "--no-progress", "--counterparts"]
    assert data.main(argv + ["--episodes", "1"]) == 0
    assert data.main(argv + ["--episodes", "3"]) == 0                   # resumed: episode 1 is episode 0's counterpart
    toy = data.open_dataset(out)
    e0, e1, e2 = toy.episodes
    assert e0["seed"] == e1["seed"] != e2["seed"] and e1.get("counterpart") and not e0.get("counterpart")
    assert (e1["layout"]["commanded"], e1["layout"]["distractor"]) == (e0["layout"]["distractor"],
                                                                       e0["layout"]["commanded"])
    assert {e0["layout"]["side"], e1["layout"]["side"]} == {"L", "R"}
    assert e1["instruction"] == e0["instruction"].replace(e0["layout"]["commanded"], e1["layout"]["commanded"])
    a0, a1 = toy.episode_arrays(0), toy.episode_arrays(1)
    for cam in ("observation.images.front", "observation.images.wrist"):
        np.testing.assert_array_equal(toy.images(cam, 0, [0]), toy.images(cam, 1, [0]))
    for ep, arr in ((e0, a0), (e1, a1)):                                 # first jaw closing: over the commanded cube
        close = int(np.argmax(arr["action.ee6d"][:, 9] > 0.5))
        assert close > 0 and np.sign(arr["observation.ee6d"][close, 1]) == (-1 if ep["layout"]["side"] == "L" else 1)
    # another setting cannot resume this folder; another task cannot have counterparts; nothing is written
    assert data.main(["generate", "--task", "pickplace-multicolor", "--out", out, "--no-progress",
                      "--episodes", "4", "--no-counterparts"]) == 2
    assert "counterparts" in capsys.readouterr().err and len(data.open_dataset(out).episodes) == 3
    assert data.main(["generate", "--task", "pickplace-orange", "--out", str(tmp_path / "ppo"), "--no-progress",
                      "--counterparts"]) == 2
    assert "pickplace-multicolor" in capsys.readouterr().err and not (tmp_path / "ppo").exists()
    import sim
    with pytest.raises(ValueError, match="two cubes"):
        sim.World("pickplace-orange", seed=0, image_size=32).reset(seed=1, counterpart=True)
