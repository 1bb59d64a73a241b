"""Tests for robot.py and its machinery (machinery/feetech.py, calibration.py, so101_arm.py, so101_emulator.py,
so101_cli.py) against independent references: the protocol test vectors of facts S1.4 (several are Feetech's own
examples), the URDF assets/so101/so101_new_calib_nomesh.urdf, Feetech's STS3215 memory table V3.6
(tests/fixtures/so101/sts3215_memory_table_feetech_v3.6.csv), the FK fixture tests/fixtures/so101_fk_public.json
(numpy URDF FK cross-checked with ikpy/placo, facts S4.1), the LeRobot calibration file format of facts S2.4, and
hand computations (sign-magnitude, LeRobot normalisation, speed limits). "facts Sn.n" means a section of
docs/facts.md; "protocol manual" is Feetech's Serial Bus Smart Control Servo Communication Protocol Manual V1.01.
Run: python -m pytest -q tests/test_robot.py"""
import csv
import json
import math
import os
import xml.etree.ElementTree as ET

import numpy as np
import pytest

import robot
from machinery import calibration, feetech, so101_emulator
from machinery.calibration import CalibrationError, DEFAULT_CALIBRATION, MOTOR_IDS, MOTOR_NAMES, MotorCalibration
from machinery.feetech import BusError
from machinery.so101_arm import SO101, SafetyStop
from machinery.so101_emulator import EmulatedSO101
from robot import Controller, ControlConfig, FeetechBus, JOINT_LIMITS_RAD, JOINT_NAMES, REST_Q, fk, ik, pose_to_ee6d

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
from conftest import ASSETS, FIXTURES  # noqa: E402
H = bytes.fromhex


# ---------------------------------------------------------------------------------------------------
# protocol: facts S1.4 vectors, sign-magnitude, status parsing
# ---------------------------------------------------------------------------------------------------

def test_packet_vectors_of_the_protocol_manual():
    enc = feetech.encode_value
    assert feetech.ping_packet(1) == H("FFFF010201FB")
    assert feetech.read_packet(1, 56, 2) == H("FFFF0104023802BE")
    assert feetech.read_packet(1, 56, 15) == H("FFFF0104023 80FB1".replace(" ", ""))
    assert feetech.write_packet(1, 40, enc("Torque_Enable", 1)) == H("FFFF0104032801CE")
    assert feetech.write_packet(1, 55, enc("Lock", 0)) == H("FFFF0104033700C0")
    assert feetech.write_packet(0xFE, 55, enc("Lock", 0)) == H("FFFFFE04033700C3")
    assert feetech.write_packet(1, 42, enc("Goal_Position", 2048)) == H("FFFF010503 2A0008C4".replace(" ", ""))
    assert feetech.write_packet(1, 31, enc("Homing_Offset", -100)) == H("FFFF0105031F64086B")
    blk = enc("Goal_Position", 2048) + enc("Goal_Time", 0) + enc("Goal_Velocity", 1000)
    assert feetech.write_packet(1, 0x2A, blk) == H("FFFF0109032A00080000E803D5")           # manual ex. 4
    blk = enc("Acceleration", 50) + enc("Goal_Position", 1000) + enc("Goal_Time", 0) + enc("Goal_Velocity", 1000)
    assert feetech.write_packet(1, 0x29, blk) == H("FFFF010A032932E8030000E803C0")         # memory table sheet 2
    assert feetech.sync_read_packet(56, 2, [1, 2, 3, 4, 5, 6]) == H("FFFFFE0A823802010203040506 26".replace(" ", ""))
    goals = dict(zip(range(1, 7), (2048, 2100, 1900, 2048, 3000, 1500)))
    pkt = feetech.sync_write_packet(42, 2, {i: enc("Goal_Position", v) for i, v in goals.items()})
    assert pkt == H("FFFFFE16832A02010008023408036C07040008" "05B80B06DC05C4")
    blk = H("00080000E803")
    pkt = feetech.sync_write_packet(0x2A, 6, {i: blk for i in (1, 2, 3, 4)})            # manual ex. 7 (ends given)
    assert pkt[:14] == H("FFFFFE20832A06010008 0000E803".replace(" ", "")) and pkt[-8:] == H("04000800 00E80358".replace(" ", ""))
    assert len(pkt) == 0x20 + 4
    assert feetech.action_packet() == H("FFFFFE0205FA")                                   # manual ex. 6


def test_status_replies_and_sign_magnitude():
    (kind, sid, err, params), = feetech.scan_status(H("FFFF01040018 05DD".replace(" ", "")))
    assert (kind, sid, err) == ("ok", 1, 0) and feetech.decode_value("Present_Position", params) == 1304
    assert feetech.scan_status(H("FFFF01020 0FC".replace(" ", ""))) == [("ok", 1, 0, b"")]
    # sign-magnitude registers (facts S1.5 examples)
    assert feetech.decode_value("Present_Position", (0x8064).to_bytes(2, "little")) == -100
    assert feetech.decode_value("Present_Load", (0x0432).to_bytes(2, "little")) == -50
    assert feetech.encode_value("Homing_Offset", -2047) == (0x0FFF).to_bytes(2, "little")
    assert feetech.encode_value("Goal_Position", -5) == (0x8005).to_bytes(2, "little")
    for reg, bad in (("Homing_Offset", 2048), ("Homing_Offset", -2048), ("Goal_Position", 40000), ("Lock", 2)):
        with pytest.raises(ValueError, match=reg):
            feetech.encode_value(reg, bad)
    assert feetech.decode_error(0x21) == ["input voltage error", "overload"]


def test_scan_status_resync_garbage_checksum_truncated():
    good1, good2 = H("FFFF0104001805DD"), feetech.instruction_packet(2, 0, b"\x10\x00")  # status of id 2
    bad = bytearray(feetech.instruction_packet(3, 0, b"\x20\x00"))
    bad[-1] ^= 0x55
    stream = H("00FF13FFFFFF") + good1 + bytes(bad) + H("FFFFFF") + good2 + good1[:5]
    out = feetech.scan_status(stream)
    kinds = [(k, i) for k, i, _, _ in out]
    assert ("ok", 1) in kinds and ("checksum", 3) in kinds and ("ok", 2) in kinds
    assert kinds[-1] == ("truncated", 1)
    assert [p for k, i, _, p in out if k == "ok" and i == 2] == [b"\x10\x00"]
    # ERR > 0x7F and LEN > 250 are not status packets: skipped, then resync finds the real one
    assert feetech.scan_status(H("FFFF0104FF") + good1)[0][:2] == ("ok", 1)
    assert feetech.scan_status(H("FFFF01FB00") + good1)[0][:2] == ("ok", 1)


def test_control_table_matches_feetech_csv():
    rows = {}
    with open(os.path.join(FIXTURES, "so101", "sts3215_memory_table_feetech_v3.6.csv")) as f:
        f.readline()                                                   # provenance line
        for r in csv.DictReader(f):
            rows[int(r["addr_dec"])] = r
    checked = 0
    for name, (addr, n, sign, access, lo, hi, default) in feetech.CONTROL_TABLE.items():
        if name == "Model_Number":                                     # two 1-byte rows in Feetech's table
            assert int(rows[3]["initial"]) + 256 * int(rows[4]["initial"]) == default == 777
            continue
        if addr not in rows:
            continue
        r = rows[addr]
        assert int(r["bytes"]) == n, name
        assert ("write" in r["access"]) == (access == "RW"), name
        if r["initial"].strip().lstrip("-").isdigit() and name not in ("ID",):
            assert int(r["initial"]) == default, name
        checked += 1
    assert checked >= 40


# ---------------------------------------------------------------------------------------------------
# a scripted port: replays canned replies, records what the driver sends
# ---------------------------------------------------------------------------------------------------

class ScriptedPort:
    def __init__(self, replies):
        self.replies, self.sent, self.buf, self.t = list(replies), [], bytearray(), 0.0

    def now(self):
        return self.t

    def write(self, data):
        self.sent.append(bytes(data))
        self.buf += self.replies.pop(0) if self.replies else b""
        return len(data)

    def read(self, n):
        out = bytes(self.buf[:n])
        del self.buf[:n]
        if len(out) < n:
            self.t += 0.001
        return out

    def reset_input_buffer(self):
        self.buf.clear()


def _status(sid, data=b"", err=0):
    body = bytes([sid, len(data) + 2, err]) + data
    return b"\xff\xff" + body + bytes([feetech.checksum(body)])


def test_bus_read_with_garbage_retry_and_error_names():
    port = ScriptedPort([H("0013FF") + _status(1, (1304).to_bytes(2, "little"))])
    bus = FeetechBus(port)
    assert bus.read(1, "Present_Position") == 1304
    assert port.sent[0] == H("FFFF0104023802BE")
    # corrupt reply, then a good one: one retry
    bad = bytearray(_status(2, (77).to_bytes(2, "little")))
    bad[5] ^= 1
    port = ScriptedPort([bytes(bad), _status(2, (77).to_bytes(2, "little"))])
    bus = FeetechBus(port)
    assert bus.read(2, "Present_Position") == 77 and bus.stats["retries"] == 1 and bus.stats["corrupt"] == 1
    # silent servo: error names the id, the register and the cause
    bus = FeetechBus(ScriptedPort([]))
    with pytest.raises(BusError, match=r"servo 4: read Present_Voltage: no status packet \(timeout\)"):
        bus.read(4, "Present_Voltage")
    # truncated reply
    bus = FeetechBus(ScriptedPort([_status(5, b"\x01\x02")[:6]] * 3))
    with pytest.raises(BusError, match="truncated"):
        bus.read(5, "Present_Position")
    # overload bit reported separately from communication
    bus = FeetechBus(ScriptedPort([_status(6, b"\x00\x08", err=0x20)]))
    assert bus.read(6, "Present_Position") == 2048 and feetech.decode_error(bus.errors[6]) == ["overload"]


def test_sync_read_parses_each_id_and_retries_only_failed():
    def pos(sid, v):
        return _status(sid, v.to_bytes(2, "little"))
    bad3 = bytearray(pos(3, 300))
    bad3[-1] ^= 0xFF
    first = pos(1, 100) + pos(2, 200) + bytes(bad3) + pos(4, 400) + pos(6, 600)   # 3 corrupt, 5 missing
    port = ScriptedPort([first, pos(3, 300) + pos(5, 500)])
    bus = FeetechBus(port)
    vals = bus.sync_read("Present_Position", [1, 2, 3, 4, 5, 6])
    assert vals == {1: 100, 2: 200, 3: 300, 4: 400, 5: 500, 6: 600}
    assert port.sent[1] == feetech.sync_read_packet(56, 2, [3, 5])                  # only the failed ids again
    port = ScriptedPort([first] + [b""] * 5)
    with pytest.raises(BusError) as ei:
        FeetechBus(port).sync_read("Present_Position", [1, 2, 3, 4, 5, 6])
    assert set(ei.value.failures) == {3, 5} and ei.value.values[4] == 400 and "ids [3, 5]" in str(ei.value)


# ---------------------------------------------------------------------------------------------------
# kinematics
# ---------------------------------------------------------------------------------------------------

def test_joint_table_matches_urdf():
    root = ET.parse(os.path.join(ASSETS, "so101", "so101_new_calib_nomesh.urdf")).getroot()
    joints = {j.get("name"): j for j in root.findall("joint")}
    for name, xyz, rpy, lim in robot._URDF_JOINTS:
        j = joints[name]
        assert [float(v) for v in j.find("origin").get("xyz").split()] == list(xyz)
        assert [float(v) for v in j.find("origin").get("rpy").split()] == list(rpy)
        assert (float(j.find("limit").get("lower")), float(j.find("limit").get("upper"))) == lim
        assert j.find("axis").get("xyz").split() == ["0", "0", "1"]
    o = joints["gripper_frame_joint"].find("origin")
    assert robot._URDF_EE == (tuple(float(v) for v in o.get("xyz").split()), tuple(float(v) for v in o.get("rpy").split()))
    # chain order parent -> child
    chain = [(joints[n].find("parent").get("link"), joints[n].find("child").get("link")) for n in JOINT_NAMES]
    assert [c[1] for c in chain[:-1]] == [c[0] for c in chain[1:]] and chain[0][0] == "base_link"


def test_fk_matches_every_fixture_sample():
    d = json.load(open(os.path.join(FIXTURES, "so101_fk_public.json")))
    assert d["joint_order"] == JOINT_NAMES
    np.testing.assert_allclose(JOINT_LIMITS_RAD, [d["joint_limits_rad"][n] for n in JOINT_NAMES])
    Q = np.array([s["joints_rad"] for s in d["samples"]])
    Tb = fk(Q)                                                          # batched path
    for s, T_b in zip(d["samples"], Tb):
        T = fk(s["joints_rad"])
        np.testing.assert_allclose(T[:3, 3], s["position_m"], atol=1e-8, rtol=0)
        np.testing.assert_allclose(T[:3, :3], s["rotation"], atol=1e-8, rtol=0)
        np.testing.assert_allclose(T_b, T, atol=1e-15)
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
    with pytest.raises(ValueError, match="5 arm joint"):
        fk([0, 0, 0])


def test_fast_form_equals_the_plain_chain_and_jacobian():
    """fk_chain and _fast_jacobian (the IK solver's fast form) against joint_frames and jacobian (the plain chain
    T_i = T_{i-1} origin_i R_z(q_i) and the cross-product columns) on 200 random joint vectors within the limits."""
    Q = np.random.default_rng(7).uniform(JOINT_LIMITS_RAD[:, 0], JOINT_LIMITS_RAD[:, 1], (200, 5))
    T_fast, z_fast, o_fast = robot.fk_chain(Q)
    frames, T_plain = robot.joint_frames(Q)
    np.testing.assert_allclose(T_fast, T_plain, atol=1e-12, rtol=0)
    np.testing.assert_allclose(z_fast, np.stack([F[:, :3, 2] for F in frames], 1), atol=1e-12, rtol=0)
    np.testing.assert_allclose(o_fast, np.stack([F[:, :3, 3] for F in frames], 1), atol=1e-12, rtol=0)
    for q in Q:
        T, z, o = robot.fk_chain(q)
        np.testing.assert_allclose(robot._fast_jacobian(z, T[:3, 3] - o, 0.1), robot.jacobian(q, 0.1),
                                   atol=1e-12, rtol=0)


def test_jacobian_is_the_derivative_of_fk():
    """Column i of J: J_v = d p_ee / d q_i and J_w = the angular velocity of R_ee, from central differences of fk."""
    q = REST_Q + np.array([0.3, -0.2, 0.1, 0.2, -0.4])
    J, R, h = robot.jacobian(q), fk(q)[:3, :3], 1e-6
    for i in range(5):
        step = h * np.eye(5)[i]
        T_plus, T_minus = fk(q + step), fk(q - step)
        np.testing.assert_allclose((T_plus[:3, 3] - T_minus[:3, 3]) / (2 * h), J[:3, i], atol=1e-8)
        W = (T_plus[:3, :3] - T_minus[:3, :3]) / (2 * h) @ R.T             # dR/dq_i R^T = skew(J_w)
        np.testing.assert_allclose([W[2, 1], W[0, 2], W[1, 0]], J[3:, i], atol=1e-8)


def test_rot6d_convention_and_gram_schmidt():
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])          # Rz(90 deg)
    np.testing.assert_array_equal(robot.matrix_to_rot6d(R), [0, -1, 1, 0, 0, 0])  # [r00 r01 r10 r11 r20 r21]
    rng = np.random.default_rng(0)
    Rs = fk(rng.uniform(JOINT_LIMITS_RAD[:, 0], JOINT_LIMITS_RAD[:, 1], (50, 5)))[:, :3, :3]
    np.testing.assert_allclose(robot.rot6d_to_matrix(robot.matrix_to_rot6d(Rs)), Rs, atol=1e-12)
    noisy = robot.matrix_to_rot6d(Rs) * 3.0 + rng.normal(0, 0.05, (50, 6))       # scaled + perturbed
    Rn = robot.rot6d_to_matrix(noisy)
    np.testing.assert_allclose(Rn @ np.swapaxes(Rn, 1, 2), np.broadcast_to(np.eye(3), (50, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(Rn), 1.0, atol=1e-12)
    np.testing.assert_allclose(Rn[:, :, 0], noisy[:, 0::2] / np.linalg.norm(noisy[:, 0::2], axis=1, keepdims=True))
    T = fk(REST_Q)
    v = pose_to_ee6d(T, 1.0)
    assert v.shape == (10,) and v[9] == 1.0
    T2, g = robot.ee6d_to_pose(np.concatenate([v, np.zeros(10)]))
    np.testing.assert_allclose(T2, T, atol=1e-12)
    assert g == 1.0


def _check_ik(q, T, pos_tol=5e-4, w=0.1, rtol=1e-3):
    """Independent check of an IK answer from fk(), not from info."""
    Tq = fk(q)
    pe = np.linalg.norm(Tq[:3, 3] - T[:3, 3])
    c = np.clip((np.trace(T[:3, :3] @ Tq[:3, :3].T) - 1) / 2, -1, 1)
    return pe < pos_tol and w * math.acos(c) < rtol and np.all(q >= JOINT_LIMITS_RAD[:, 0] - 1e-12) \
        and np.all(q <= JOINT_LIMITS_RAD[:, 1] + 1e-12)


def test_ik_200_random_reachable_poses():
    rng = np.random.default_rng(20240601)
    Q = rng.uniform(JOINT_LIMITS_RAD[:, 0], JOINT_LIMITS_RAD[:, 1], (200, 5))
    ok = 0
    for k, q in enumerate(Q):
        seed = REST_Q if k % 2 else q + rng.normal(0, 0.1, 5)           # far seed (restart) / current-joint seed
        T = fk(q)
        qs, info = ik(T, seed)
        good = _check_ik(qs, T)
        assert info["success"] == good                                   # info agrees with an fk() check
        ok += good
        assert set(info) >= {"success", "pos_err_m", "rot_err_rad", "iters"}
    assert ok >= 198, f"{ok}/200 converged"


def test_ik_unreachable_and_orientation_conflict():
    T = robot.make_pose([0.9, 0.2, 0.3], fk(REST_Q)[:3, :3])           # 0.9 m: beyond the ~0.45 m reach
    q, info = ik(T, REST_Q)
    assert info["success"] is False
    resid = np.linalg.norm(fk(q)[:3, 3] - T[:3, 3])
    assert resid > 0.3 and abs(info["pos_err_m"] - resid) < 1e-9      # the residual of what it returns
    # reachable position, orientation the 5-DOF arm cannot take (approach axis sideways, off the arm plane)
    R = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
    R[:, 2] = [0, 1, 0]
    R[:, 0] = [0, 0, 1]
    R[:, 1] = np.cross(R[:, 2], R[:, 0])
    q, info = ik(robot.make_pose([0.25, -0.15, 0.15], R), REST_Q)
    assert info["success"] is False and info["rot_err_rad"] > 0.1 and np.isfinite(q).all()
    with pytest.raises(ValueError, match="4, 4"):
        ik(np.eye(3), REST_Q)


def test_ik_max_jump_refuses_far_solutions_and_warm_start_consistency():
    rng = np.random.default_rng(7)
    found = 0
    for _ in range(300):
        q = rng.uniform(JOINT_LIMITS_RAD[:, 0] * 0.9, JOINT_LIMITS_RAD[:, 1] * 0.9)
        T = fk(q)
        q_free, info = ik(T, REST_Q)
        if not (info["success"] and info["restarted"]):
            continue
        jump = np.abs(q_free - REST_Q).max()
        q_lim, info2 = ik(T, REST_Q, max_jump=0.5 * jump)
        assert not info2["success"] and not np.allclose(q_lim, q_free)   # the far solution was not returned ...
        q_local, info_local = ik(T, REST_Q, restarts=False)
        assert np.array_equal(q_lim, q_local)                            # ... the seed-side local fit was
        # restarts ran only from the seeds within max_jump (at most 30 iterations each), not from all of them
        seeds = np.concatenate([robot._RESTART_SEEDS, REST_Q[None]])     # the last: q_seed nudged toward REST_Q
        near = int((np.abs(seeds - REST_Q).max(axis=1) <= 0.5 * jump).sum())
        assert near < len(seeds) and info2["iters"] <= info_local["iters"] + 30 * near
        q_all, info3 = ik(T, REST_Q, max_jump=100.0)                     # every seed within reach: no change
        assert np.array_equal(q_all, q_free) and info3["iters"] == info["iters"]
        found += 1
        if found == 3:
            break
    assert found == 3
    # consecutive nearby targets from the previous solution stay on the same branch (small joint changes)
    q_prev = REST_Q.copy()
    for s in np.linspace(0, 1, 40):
        T = fk(REST_Q + s * np.array([0.5, 0.3, -0.4, 0.2, 0.8]))
        q_new, info = ik(T, q_prev, max_jump=0.3)
        assert info["success"] and np.abs(q_new - q_prev).max() < 0.1
        q_prev = q_new


# ---------------------------------------------------------------------------------------------------
# calibration and normalisation
# ---------------------------------------------------------------------------------------------------

LEROBOT_FILE = {  # facts S2.4, a real LeRobot so_follower calibration
    "shoulder_pan": {"id": 1, "drive_mode": 0, "homing_offset": -2005, "range_min": 778, "range_max": 3378},
    "shoulder_lift": {"id": 2, "drive_mode": 0, "homing_offset": -2018, "range_min": 1022, "range_max": 3204},
    "elbow_flex": {"id": 3, "drive_mode": 0, "homing_offset": -898, "range_min": 887, "range_max": 3122},
    "wrist_flex": {"id": 4, "drive_mode": 0, "homing_offset": -1176, "range_min": 822, "range_max": 2894},
    "wrist_roll": {"id": 5, "drive_mode": 0, "homing_offset": -221, "range_min": 1028, "range_max": 3050},
    "gripper": {"id": 6, "drive_mode": 0, "homing_offset": 1324, "range_min": 1868, "range_max": 2625},
}


def test_machinery_arm_facts_agree_with_the_urdf():
    """The motors are the URDF's five joints then the gripper; the default calibration's first four ranges are the
    widest symmetric ones around 2047 inside the URDF limits (LeRobot degrees: 360 / 4095 per step); the emulator
    powers on at REST_Q."""
    assert MOTOR_NAMES == JOINT_NAMES + ["gripper"] and list(DEFAULT_CALIBRATION) == MOTOR_NAMES
    for name, (lo, hi) in zip(JOINT_NAMES[:4], np.degrees(JOINT_LIMITS_RAD[:4])):
        k = math.floor(min(-lo, hi) * 4095 / 360.0)
        assert (DEFAULT_CALIBRATION[name].range_min, DEFAULT_CALIBRATION[name].range_max) == (2047 - k, 2047 + k)
    np.testing.assert_array_equal(so101_emulator.POWER_ON_Q, REST_Q)


def test_calibration_json_lerobot_file_and_round_trip(tmp_path):
    path = tmp_path / "so_follower" / "my_arm.json"
    path.parent.mkdir()
    text = json.dumps(LEROBOT_FILE, indent=4)                           # draccus dump(..., indent=4)
    path.write_text(text)
    cal = calibration.load_calibration(str(path))
    assert list(cal) == list(LEROBOT_FILE)
    for name, v in LEROBOT_FILE.items():
        assert cal[name] == MotorCalibration(**v)
    out = tmp_path / "copy.json"
    calibration.save_calibration(cal, str(out))
    assert json.loads(out.read_text()) == LEROBOT_FILE and out.read_text() == text
    assert calibration.load_calibration(str(out)) == cal
    bad = dict(LEROBOT_FILE, elbow_flex=dict(LEROBOT_FILE["elbow_flex"], range_min=3500))
    path.write_text(json.dumps(bad))
    with pytest.raises(CalibrationError, match="elbow_flex range 3500..3122"):
        calibration.load_calibration(str(path))
    path.write_text(json.dumps({"gripper": {"id": 6}}))
    with pytest.raises(CalibrationError, match="gripper"):
        calibration.load_calibration(str(path))


def test_lerobot_normalisation_hand_values():
    c = MotorCalibration(1, 0, 0, 1000, 3000)                            # mid 2000
    assert calibration.raw_to_deg(2000 + 4095 / 4, c) == pytest.approx(90.0)  # divisor 4095 (LeRobot quirk)
    assert calibration.raw_to_deg(3000, c) == pytest.approx(1000 * 360 / 4095)
    assert int(calibration.deg_to_raw(90.0, c)) == 3023                        # 1023.75 + 2000 truncated
    assert int(calibration.deg_to_raw(-90.0, c)) == 976                        # -1023.75 + 2000 = 976.25 -> 976
    g = MotorCalibration(6, 0, 0, 1868, 2625)
    assert calibration.raw_to_range100(1868, g) == 0 and calibration.raw_to_range100(2625, g) == 100
    assert calibration.raw_to_range100(5000, g) == 100                         # clamped
    assert int(calibration.range100_to_raw(50, g)) == 2246                     # 1868 + 378.5 truncated
    # URDF radians = deg2rad(LeRobot degrees)
    cal = {n: MotorCalibration(**v) for n, v in LEROBOT_FILE.items()}
    raw = np.array([2078, 2113, 2004, 1858, 2039, 2625])                 # mids (elbow mid is 2004.5), jaw open
    q, g_open = calibration.raw_to_joints(raw, cal)
    np.testing.assert_allclose(q, [0, 0, math.radians(-0.5 * 360 / 4095), 0, 0], atol=1e-12)
    assert g_open == 1.0
    assert calibration.half_turn_homing(4090) == 2043 and calibration.half_turn_homing(10) == -2037
    assert calibration.half_turn_homing(2047) == 0 and -2047 <= calibration.half_turn_homing(4095) <= 2047


def test_sweep_range_across_the_seam():
    # readings cross 4095 -> 0 during the sweep: unwrapped 4000..4196 (196 steps), not LeRobot's (10, 4090)
    h, lo, hi = calibration.sweep_range([4000, 4090, 10, 100, 4050], homing_offset=100)
    assert hi - lo == 196 and 0 <= lo and hi <= 4095 and (lo + hi) // 2 == 2047
    assert h == calibration.half_turn_homing(100 + (4000 + 4196) // 2 - 2047 + 2047)
    assert calibration.sweep_range([1500, 2047, 2600], 5) == (5, 1500, 2600)
    with pytest.raises(CalibrationError, match="full turn"):
        calibration.sweep_range(list(range(0, 4096 * 2, 1000)), 0)


def test_interactive_calibration_on_emulator():
    # factory registers, middle pose with shoulder_pan parked next to the 0/4095 seam
    mid_actual = np.array([4090.0, 1000.0, 3000.0, 2048.0, 700.0, 2500.0])
    emu = EmulatedSO101(calibration=None, actual=mid_actual.copy())
    arm = SO101(FeetechBus(emu))
    travel = np.array([900, 800, 700, 600, 0, 300])                      # +-steps swept around the middle
    path = [np.sin(t) for t in np.linspace(0, 2 * np.pi, 41)]
    it = iter(path)

    def sweep_done():
        try:
            emu.actual[:] = mid_actual + next(it) * travel
            return False
        except StopIteration:
            return True
    cal = arm.calibrate(input_fn=lambda msg: "", sweep_done=sweep_done, print_fn=lambda s: None)
    for k, name in enumerate(MOTOR_NAMES):
        c = cal[name]
        assert -2047 <= c.homing_offset <= 2047
        if name == "wrist_roll":
            assert (c.range_min, c.range_max) == (0, 4095)
        else:
            assert abs((c.range_max - c.range_min) - 2 * travel[k]) <= 2, name
            assert abs((c.range_max + c.range_min) / 2 - 2047) <= 2, name
    emu.actual[:] = mid_actual                                           # back to the middle: reads 2047
    np.testing.assert_array_equal(arm.read_raw(), [2047] * 6)
    assert arm.is_calibrated()


# ---------------------------------------------------------------------------------------------------
# emulator, arm, controller
# ---------------------------------------------------------------------------------------------------

def _connected(**kw):
    emu = EmulatedSO101(**kw)
    arm = SO101(FeetechBus(emu), DEFAULT_CALIBRATION)
    arm.connect()
    return emu, arm


def test_connect_configures_like_lerobot_and_checks_voltage():
    emu, arm = _connected()
    bus = arm.bus
    for name, sid in MOTOR_IDS.items():
        assert bus.read(sid, "Model_Number") == 777 and bus.read(sid, "Torque_Enable") == 1
        assert (bus.read(sid, "P_Coefficient"), bus.read(sid, "I_Coefficient"), bus.read(sid, "D_Coefficient")) \
            == (16, 0, 32)
        assert bus.read(sid, "Acceleration") == 254 and bus.read(sid, "Return_Delay_Time") == 0
        assert bus.read(sid, "Homing_Offset") == DEFAULT_CALIBRATION[name].homing_offset
    assert bus.read(6, "Max_Torque_Limit") == 500 and bus.read(6, "Overload_Torque") == 25
    q, g = arm.read_joints()
    np.testing.assert_allclose(q, REST_Q, atol=2e-3)                    # 1 step = 1.5 mrad
    assert abs(g - 1.0) < 1e-9
    arm.disconnect()
    assert all(bus.read(i, "Torque_Enable") == 0 for i in arm.ids)
    # 12 V on 7.4 V servos: voltage error bit set and torque is refused
    emu = EmulatedSO101(voltage=12.0)
    arm = SO101(FeetechBus(emu), DEFAULT_CALIBRATION)
    with pytest.raises(SafetyStop, match="12.0 V is outside its 4.0-8.0 V"):
        arm.connect()
    assert all(arm.bus.read(i, "Torque_Enable") == 0 for i in arm.ids)
    assert "input voltage error" in arm.faults()["shoulder_pan"]
    # an overloaded gripper at connect: ServoError naming the servo and the fault, torque stays off
    emu = EmulatedSO101(error_bits={6: 0x20})
    arm = SO101(FeetechBus(emu), DEFAULT_CALIBRATION)
    with pytest.raises(feetech.ServoError, match=r"servo 6 \(gripper\) reports overload"):
        arm.connect()
    assert all(arm.bus.read(i, "Torque_Enable") == 0 for i in arm.ids)


def test_emulator_speed_limit_acceleration_and_clamping():
    emu, arm = _connected()
    bus = arm.bus
    p0 = bus.read(1, "Present_Position")
    bus.write(1, "Goal_Position", p0 + 1000)
    emu.advance(0.1)
    moved = bus.read(1, "Present_Position") - p0
    # Acceleration 254 -> 25,400 step/s^2 (100 step/s^2 per unit, facts S1.7): 0.5 a t^2 = 127 steps in 0.1 s
    assert abs(moved - 127) <= 8
    emu.advance(0.2)                                                     # top speed 3400 step/s (facts S1.7)
    moved2 = bus.read(1, "Present_Position") - p0
    v_peak = 25400 * 0.134                                               # ramp to 3400 step/s takes 0.134 s
    assert moved2 <= 127 + 3400 * 0.2 + 5 and moved2 > 127 + v_peak * 0.15
    emu.advance(1.0)
    assert bus.read(1, "Present_Position") == p0 + 1000
    # goal beyond Max_Position_Limit is clamped by the servo
    bus.write(2, "Goal_Position", 4000)
    emu.advance(2.0)
    assert bus.read(2, "Present_Position") == DEFAULT_CALIBRATION["shoulder_lift"].range_max
    # torque off: no motion
    bus.write(3, "Torque_Enable", 0)
    p3 = bus.read(3, "Present_Position")
    bus.write(3, "Goal_Position", p3 + 500)
    emu.advance(1.0)
    assert bus.read(3, "Present_Position") == p3


def _integrate_numpy(emu, dt, h=0.005):
    """EmulatedSO101._integrate as it was written on numpy arrays (the reference for its plain-float form)."""
    enabled = emu._all("Torque_Enable") == 1
    g, lo, hi = emu._all("Goal_Position"), emu._all("Min_Position_Limit"), emu._all("Max_Position_Limit")
    target = np.where((lo == 0) & (hi == 0), g, np.clip(g, lo, hi)).astype(float)
    pres = emu._present()
    if not np.any(enabled & ((np.abs(target - pres) > 1e-9) | (emu.vel != 0))):
        emu.vel[:] = 0.0
        return
    steps = max(1, int(math.ceil(dt / h)))
    h = dt / steps
    vmax = np.abs(emu._all("Goal_Velocity")).astype(float)
    vmax[vmax == 0] = emu.MAX_SPEED
    acc = emu._all("Acceleration") * 100.0
    acc[acc == 0] = 1e18
    pos = pres.copy()
    for _ in range(steps):
        err = target - pos
        v_want = np.sign(err) * np.minimum(vmax, np.sqrt(2 * acc * np.abs(err)))
        v = np.where(enabled, emu.vel + np.clip(v_want - emu.vel, -acc * h, acc * h), 0.0)
        over = np.abs(v * h) >= np.abs(err)
        pos = np.where(enabled & over, target, pos + np.where(enabled, v * h, 0.0))
        emu.vel = np.where(enabled & over, 0.0, v)
    emu.actual += pos - pres


def test_emulator_servo_loop_equals_its_numpy_form():
    """The emulator's servo motion on plain floats is the numpy form operation for operation: bitwise equal over
    random goals, speeds, ramps, torque on/off and step lengths (sim.py's rollouts must not change with it)."""
    rng = np.random.default_rng(0)
    a, b = EmulatedSO101(seed=1), EmulatedSO101(seed=1)
    for k in range(300):
        if k % 5 == 0:                                                   # new registers, the same on both
            for i in a.ids:
                regs = dict(Goal_Position=int(rng.integers(0, 4096)), Torque_Enable=int(rng.random() < 0.85),
                            Goal_Velocity=int(rng.choice([0, 0, 500, 3000])),
                            Acceleration=int(rng.choice([0, 20, 254])))
                for reg, v in regs.items():
                    a._set(i, reg, v)
                    b._set(i, reg, v)
        dt = float(rng.choice([0.001, 1 / 15, 0.2]))
        a._integrate(dt)
        _integrate_numpy(b, dt)
        assert a.actual.tobytes() == b.actual.tobytes() and a.vel.tobytes() == b.vel.tobytes(), k


def test_emulator_register_cache_follows_every_write():
    """_get / _all serve decoded registers from a cache: after packets of every kind (writes, sync writes, reads,
    the Torque_Enable 128 trick) each cached value is what the memory bytes decode to."""
    emu, arm = _connected()
    bus = arm.bus
    bus.write(2, "Goal_Position", 1500)
    bus.sync_write("Goal_Position", {i: 2000 + 10 * i for i in range(1, 7)})
    bus.write(4, "Torque_Enable", 128)
    emu.advance(0.3)
    bus.sync_read("Present_Position", list(range(1, 7)))
    bus.read(3, "Status")
    for i in emu.ids:
        for reg, (addr, n, *_) in feetech.CONTROL_TABLE.items():
            assert emu._get(i, reg) == feetech.decode_value(reg, emu.mem[i][addr:addr + n]), (i, reg)
    for reg in ("Goal_Position", "Homing_Offset", "Present_Position", "Torque_Enable"):
        addr, n = feetech.CONTROL_TABLE[reg][:2]
        assert emu._all(reg).tolist() == [feetech.decode_value(reg, emu.mem[i][addr:addr + n]) for i in emu.ids]


def _trajectory(n):
    s = np.arange(n)[:, None] / n
    return REST_Q + np.concatenate([0.6 * np.sin(6 * np.pi * s), 0.3 * np.sin(4 * np.pi * s),
                                    -0.3 * np.sin(4 * np.pi * s), 0.3 * np.sin(2 * np.pi * s),
                                    0.5 * np.sin(10 * np.pi * s)], 1)


def test_controller_1000_ticks_with_faulty_bus():
    """README "Safety and failure behaviour": 5 % dropped + 5 % corrupted replies (seeded) for 1,000 ticks, and
    every goal the servos ever received -- from connect on -- lies inside the calibrated range."""
    emu, arm = _connected(seed=3, drop=0.05, corrupt=0.05)
    ctl = Controller(arm, ControlConfig())
    Q = _trajectory(1000)
    for k, q in enumerate(Q):
        ctl.tick(pose_to_ee6d(fk(q), float((k // 150) % 2)))
        emu.advance(1.0 / ctl.cfg.fps)
    for _ in range(40):                                                  # hold the last pose
        ctl.tick(pose_to_ee6d(fk(Q[-1]), 1.0))
        emu.advance(1.0 / ctl.cfg.fps)
    assert arm.bus.stats["missing"] > 100 and arm.bus.stats["corrupt"] > 100   # the faults really happened
    assert len(emu.goal_log) >= 1000 - ctl.stats["bus_failures"]
    for _, sid, g in emu.goal_log:                                       # never outside the calibrated range
        c = DEFAULT_CALIBRATION[MOTOR_NAMES[sid - 1]]
        assert c.range_min <= g <= c.range_max
    q_true, g_open = emu.true_joints()
    err = np.linalg.norm(fk(q_true)[:3, 3] - fk(Q[-1])[:3, 3])
    assert err < 2e-3, f"final tracking error {err * 1e3:.2f} mm"
    assert g_open < 0.01                                                 # gripper 1 = closed
    assert ctl.stats["branch_flips"] == 0 and ctl.stats["ticks"] == 1040


def test_controller_ema_step_limit_and_gripper():
    emu, arm = _connected()
    ctl = Controller(arm, ControlConfig(ema_alpha=0.5, max_step_rad=0.05))
    q_far = REST_Q + np.array([0.4, 0.0, 0.0, 0.0, 0.0])
    r = ctl.tick(pose_to_ee6d(fk(q_far), 0.2))
    assert r["ok"] and abs(r["q_cmd"][0] - (REST_Q[0] + 0.05)) < 2e-3  # capped at 0.05 rad from present
    assert r["gripper_open_cmd"] == 1.0                                 # P(closed) 0.2 -> open
    r2 = ctl.tick(pose_to_ee6d(fk(q_far), 0.9))
    # EMA: q_ema = 0.5 q_ik + 0.5 q_ema_prev, with q_ema_prev = first IK solution (= q_far)
    np.testing.assert_allclose(ctl.q_ema[0], q_far[0], atol=1e-3)
    assert r2["gripper_open_cmd"] == 0.0 and r2["goal_raw"][5] == DEFAULT_CALIBRATION["gripper"].range_min
    ctl2 = Controller(arm, ControlConfig(ema_alpha=0.25, max_step_rad=10.0))
    ctl2.tick(pose_to_ee6d(fk(REST_Q), 0.0))
    ctl2.tick(pose_to_ee6d(fk(q_far), 0.0))
    assert abs(ctl2.q_ema[0] - (0.25 * q_far[0] + 0.75 * REST_Q[0])) < 2e-3   # Eq.: EMA of commands
    # gripper overload: the jaw stops squeezing (goal = where it is), the arm goes on
    emu.error_bits[6] = 0x20
    r3 = ctl.tick(pose_to_ee6d(fk(q_far), 1.0))
    assert r3["ok"] and r3["gripper_open_cmd"] > 0.5 and ctl.stats["overload_relief"] == 1
    emu.error_bits[2] = 0x20                                            # arm joint overload: stop
    with pytest.raises(SafetyStop, match="shoulder_lift"):
        ctl.tick(pose_to_ee6d(fk(q_far), 1.0))


def test_controller_holds_then_stops_on_repeated_failures():
    emu, arm = _connected()
    ctl = Controller(arm, ControlConfig(max_failures=3))
    ctl.tick(pose_to_ee6d(fk(REST_Q), 0.0))
    n = len(emu.goal_log)
    emu.silent_ids = {3}                                                # elbow servo stops answering
    for _ in range(2):
        r = ctl.tick(pose_to_ee6d(fk(REST_Q + 0.1), 0.0))
        assert not r["ok"] and "id 3" in r["error"]
    assert len(emu.goal_log) == n                                       # held the last goal, nothing sent
    with pytest.raises(SafetyStop, match="3 consecutive failed bus cycles"):
        ctl.tick(pose_to_ee6d(fk(REST_Q + 0.1), 0.0))


def test_controller_run_closed_loop_on_simulated_clock():
    emu, arm = _connected()
    ctl = Controller(arm)
    target = pose_to_ee6d(fk(REST_Q + np.array([0.3, 0.2, -0.2, 0.1, 0.4])), 0.0)
    seen = []

    def policy(obs):
        seen.append(obs["ee6d"])
        return np.repeat(target[None], 10, 0)                            # (10, 10) chunk
    res = ctl.run(policy, seconds=2.0, advance=emu.advance)
    assert len(res) == 60 and len(seen) == 6 and emu.t >= 2.0          # 2 s at 30 fps, 6 chunks of 10
    np.testing.assert_allclose(seen[-1][:3], target[:3], atol=2e-3)     # observation = FK of present joints


def test_cli_fk_ik_demo(capsys):
    robot.main(["fk", "0", "-1.2", "1.2", "0.6", "0"])
    out = capsys.readouterr().out
    assert "0.236316" in out and "0.09226" in out                       # facts S4.1 reference value
    robot.main(["ik", "0.25", "0", "0.05", "--rot6d", "-1", "0", "0", "1", "0", "0"])
    assert "'success': True" in capsys.readouterr().out
    robot.main(["ik", "0.25", "0", "0.12"])                               # position only (rot_weight 0)
    out = capsys.readouterr().out
    q = np.array([float(v) for v in out.split("q [")[1].split("]")[0].split()])
    assert "'success': True" in out and np.linalg.norm(fk(q)[:3, 3] - [0.25, 0, 0.12]) < 5e-4
    err = robot.demo(ticks=40, drop=0.05, print_fn=lambda s: None)
    assert err < 2e-3
    robot.main(["ping", "--port", "emulated"])
    out = capsys.readouterr().out
    assert out.count("model 777") == 6 and "7.4 V" in out
    robot.main(["read", "--port", "emulated"])
    out = capsys.readouterr().out
    q = np.array([float(v) for v in out.split("rad [")[1].split("]")[0].split()])
    np.testing.assert_allclose(q, REST_Q, atol=2e-3)                    # emulator powers on at REST_Q


def test_bus_survives_garbage_and_delayed_replies():
    emu, arm = _connected(seed=5, garbage=0.3, delay=0.1)
    q_true, _ = emu.true_joints()
    ok = 0
    for _ in range(100):
        try:
            q, _ = arm.read_joints()
        except BusError:
            continue
        ok += 1
        np.testing.assert_allclose(q, q_true, atol=2e-3)                # at rest: stale == fresh values
    assert ok >= 95 and arm.bus.stats["retries"] > 0
    emu.set_joints(REST_Q + 0.2, 0.0)                                    # sim reset: teleport, at rest
    q, g = emu.true_joints()
    np.testing.assert_allclose(q, REST_Q + 0.2, atol=2e-3)
    assert g == 0.0
    emu.advance(1.0)
    np.testing.assert_allclose(emu.true_joints()[0], q, atol=1e-12)     # goal = present: nothing moves


# ---------------------------------------------------------------------------------------------------
# faults and bad input (README "Safety and failure behaviour"): dry run, outlier targets, interrupted disconnect,
# torque-on clamp, bad calibration files, echoing adapters, non-finite actions
# ---------------------------------------------------------------------------------------------------

CHANGING = {0x03: "WRITE", 0x04: "REG_WRITE", 0x05: "ACTION", 0x06: "RESET", 0x83: "SYNC_WRITE"}  # facts S1.3


def _instructions(packets):
    """Independent parse of what the host sent: [(id, instruction, params)] from FF FF ID LEN INST P.. CHK
    (facts S1.1), each packet's checksum verified."""
    out = []
    for pkt in packets:
        assert pkt[:2] == b"\xff\xff" and len(pkt) == pkt[3] + 4 and (~sum(pkt[2:-1])) & 0xFF == pkt[-1]
        out.append((pkt[2], pkt[4], bytes(pkt[5:-1])))
    return out


class RecordingPort:
    """Sits between the driver and the emulated servos and keeps every packet the driver sent."""

    def __init__(self, emu):
        self.emu, self.sent = emu, []

    def write(self, data):
        self.sent.append(bytes(data))
        return self.emu.write(data)

    def __getattr__(self, name):                                        # read, now, advance, goal_log, ...
        return getattr(self.emu, name)

    @property
    def in_waiting(self):
        return self.emu.in_waiting


def _other_calibration():
    """DEFAULT_CALIBRATION with every homing offset moved by 40 steps and narrower ranges: a wrong file."""
    import dataclasses
    return {n: dataclasses.replace(c, homing_offset=c.homing_offset + 40, range_min=c.range_min + 10,
                                   range_max=c.range_max - 10) for n, c in DEFAULT_CALIBRATION.items()}


def test_dry_run_connect_sends_nothing_that_changes_a_servo():
    port = RecordingPort(EmulatedSO101())                                 # registers = DEFAULT_CALIBRATION
    with SO101(FeetechBus(port), _other_calibration(), dry_run=True) as arm:
        writes = arm.connect()
        arm.write_goal_raw([2047] * 6)                                   # only clamped, never sent
    sent = _instructions(port.sent)
    assert sent and not [(i, CHANGING[inst]) for i, inst, _ in sent if inst in CHANGING]
    assert port.emu.goal_log == []
    regs = {(sid, reg) for sid, _, reg, _, _ in writes}                  # what a real run would write
    assert {(sid, r) for sid in range(1, 7) for r in ("Homing_Offset", "Min_Position_Limit",
                                                       "Max_Position_Limit")} <= regs
    assert (1, "P_Coefficient") in regs and (6, "Overload_Torque") in regs   # factory 32 / 80 vs LeRobot 16 / 25
    wanted = {(sid, reg): v for sid, _, reg, _, v in writes}
    assert wanted[(3, "Homing_Offset")] == DEFAULT_CALIBRATION["elbow_flex"].homing_offset + 40
    with pytest.raises(BusError, match="read-only"):                     # the bus itself refuses writes
        arm.bus.write(1, "Torque_Enable", 1)


def test_eval_robot_dry_run_reports_and_never_writes(tmp_path, monkeypatch, capsys):
    """`eval.py robot --dry-run` on an arm whose registers differ from the calibration it is given: the bytes
    the servos receive hold no write instruction at all (old code: 18 EEPROM writes via write_calibration)."""
    import eval as ev
    ports = []

    def emulated_arm_with_other_registers():
        ports.append(RecordingPort(EmulatedSO101(calibration=_other_calibration())))
        return ports[-1]
    monkeypatch.setattr(so101_emulator, "EmulatedSO101", emulated_arm_with_other_registers)
    answers = iter(["", "1", "1"])
    printed = []
    args = ev.build_parser().parse_args(["robot", "--policy", "rest", "--task", "pickplace-orange", "--port",
                                         "emulated", "--dry-run", "--trials", "1", "--time-limit", "0.2",
                                         "--home-seconds", "0.2", "--out", str(tmp_path / "r.jsonl")])
    ev.cmd_robot(args, input_fn=lambda prompt: next(answers), print_fn=printed.append)
    sent = _instructions(ports[0].sent)
    assert len(sent) > 50                                               # it did read: handshake, compare, ticks
    assert not [(i, CHANGING[inst], p[:1]) for i, inst, p in sent if inst in CHANGING]
    assert ports[0].emu.goal_log == []
    report = [s for s in printed if "would write" in s]
    assert any("Homing_Offset" in s and "servo 1" in s for s in report) and len(report) >= 18
    assert sum("dry-run goal raw" in s for s in printed) > 0


def _hold_with_outlier(q_hold, bad_xyz, n=220, k_bad=100):
    emu, arm = _connected()
    ctl = Controller(arm)
    target = pose_to_ee6d(fk(q_hold), 0.0)
    err = []
    for k in range(n):
        a = target.copy()
        if k == k_bad:
            a[[i for i, v in enumerate(bad_xyz) if v is not None]] = [v for v in bad_xyz if v is not None]
        ctl.tick(a)
        emu.advance(1.0 / ctl.cfg.fps)
        err.append(np.linalg.norm(fk(emu.true_joints()[0])[:3, 3] - target[:3]))
    return np.array(err), ctl


def test_controller_recovers_from_one_unreachable_target():
    """One target 3 m away at tick 100 of a hold: IK re-seeds from the measured joints and the arm is back within
    2 mm in a few ticks (old code: stuck on a wrong branch, 17-170 mm for every remaining tick)."""
    for q_hold, bad in ((REST_Q + np.array([0.5, 0.3, -0.3, 0.2, 0.4]), (None, 3.0, None)),
                        (REST_Q, (0.0, 3.0, 0.0))):
        err, ctl = _hold_with_outlier(q_hold, bad)
        assert err[60:100].max() < 2e-3                                 # settled before the outlier
        assert err[115:].max() < 2e-3, f"{err[115:].max() * 1e3:.1f} mm after the outlier"
        assert ctl.stats["ik_failures"] == 1 and ctl.stats["reseeds"] >= 1


class FlakyPort(RecordingPort):
    """Once armed, raises `exc` once, when the driver sends its `nth` Torque_Enable=0 write (Ctrl-C or a USB error
    in the middle of disconnect)."""

    def __init__(self, emu, exc, nth):
        super().__init__(emu)
        self.exc, self.nth, self.seen, self.armed = exc, nth, 0, False

    def write(self, data):
        if self.armed and data[4] == 0x03 and data[5] == 40 and data[6] == 0:
            self.seen += 1
            if self.seen == self.nth:
                raise self.exc
        return super().write(data)


def _torque(emu):
    return [emu._get(i, "Torque_Enable") for i in range(1, 7)]


def test_disconnect_switches_every_servo_off_despite_ctrl_c_or_usb_error(capsys):
    for exc, raised in ((KeyboardInterrupt(), KeyboardInterrupt), (OSError(5, "Input/output error"), None)):
        port = FlakyPort(EmulatedSO101(), exc, nth=2)
        arm = SO101(FeetechBus(port), DEFAULT_CALIBRATION)
        arm.connect()
        assert _torque(port.emu) == [1] * 6
        port.armed = True
        if raised:
            with pytest.raises(raised):                                   # re-raised after the job is done
                arm.disconnect()
        else:
            arm.disconnect()                                              # the retry worked: nothing to report
        assert _torque(port.emu) == [0] * 6, type(exc).__name__
    # a servo that stays silent: every other one is off, then the error naming it is raised, with a warning
    emu, arm = _connected()
    emu.silent_ids = {4}
    with pytest.raises(BusError, match="servo 4"):
        arm.disconnect()
    assert [t for i, t in enumerate(_torque(emu), 1) if i != 4] == [0] * 5
    assert "torque may still be on for servo(s) [4]" in capsys.readouterr().err


def test_torque_on_clamps_the_held_goal_into_the_calibrated_range():
    cal = {n: MotorCalibration(**v) for n, v in LEROBOT_FILE.items()}   # wrist_flex range 822..2894
    mid = np.array([(c.range_min + c.range_max) // 2 + c.homing_offset for c in cal.values()], float)
    mid[3] = 3100 + cal["wrist_flex"].homing_offset                     # the wrist rests at raw 3100
    emu = EmulatedSO101(calibration=cal, actual=mid)
    arm = SO101(FeetechBus(emu), cal)
    assert arm.read_raw()[3] == 3100
    arm.torque(True)
    assert emu._get(4, "Goal_Position") == 2894                          # not 3100
    assert [g for _, i, g in emu.goal_log if i == 4] == [2894]


@pytest.mark.parametrize("value", [None, float("nan"), 1.5, "12", True, [1]])
def test_calibration_file_with_a_bad_value_is_one_clear_error(tmp_path, value):
    bad = json.loads(json.dumps(LEROBOT_FILE))
    bad["wrist_flex"]["homing_offset"] = value
    path = tmp_path / "cal.json"
    path.write_text(json.dumps(bad))                                     # NaN is written as the token NaN
    with pytest.raises(CalibrationError) as ei:
        calibration.load_calibration(str(path))
    msg = str(ei.value)
    assert "wrist_flex.homing_offset" in msg and "integer" in msg and str(path) in msg and "\n" not in msg


def test_calibration_file_refusals_on_the_command_line(tmp_path):
    import subprocess
    import sys
    cases = {"list.json": "[1, 2]", "nested.json": json.dumps(dict(LEROBOT_FILE, gripper=[6])),
             "null.json": json.dumps(dict(LEROBOT_FILE, gripper=dict(LEROBOT_FILE["gripper"], range_max=None))),
             "extra.json": json.dumps(dict(LEROBOT_FILE, elbow=LEROBOT_FILE["elbow_flex"]))}
    for name, text in cases.items():
        (tmp_path / name).write_text(text)
        r = subprocess.run([sys.executable, os.path.join(ROOT, "robot.py"), "read", "--port", "emulated",
                            "--calibration", str(tmp_path / name)], capture_output=True, text=True, timeout=60)
        assert r.returncode == 2 and r.stdout == "", (name, r.stdout, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr, r.stderr
        assert name in r.stderr


class EchoPort:
    """A USB-TTL adapter that hears its own transmissions: every request comes back first, then the replies."""

    def __init__(self, emu):
        self.emu, self.buf = emu, bytearray()

    def write(self, data):
        self.buf += data
        return self.emu.write(data)

    def read(self, n):
        out = bytes(self.buf[:n])
        del self.buf[:n]
        return out + (self.emu.read(n - len(out)) if len(out) < n else b"")

    def reset_input_buffer(self):
        self.buf.clear()
        self.emu.reset_input_buffer()

    def now(self):
        return self.emu.now()

    @property
    def in_waiting(self):
        return len(self.buf) + self.emu.in_waiting


def test_echoing_adapter_is_not_mistaken_for_a_servo():
    # nobody on the bus: the echoed PING (FF FF 01 02 01 FB parses as "id 1, status 0x01") is not an answer
    bus = FeetechBus(EchoPort(EmulatedSO101(silent_ids=range(1, 7))))
    with pytest.raises(BusError, match="echo"):
        bus.ping(1)
    with pytest.raises(BusError):                                        # nor an echoed 2-byte READ (value 568)
        bus.read(2, "Present_Position")
    # servos behind an echoing adapter: everything reads right
    emu = EmulatedSO101()
    arm = SO101(FeetechBus(EchoPort(emu)), DEFAULT_CALIBRATION)
    arm.connect()
    assert arm.bus.echo is True and arm.bus.ping(3) == 0
    np.testing.assert_allclose(arm.read_joints()[0], REST_Q, atol=2e-3)
    assert arm.bus.read(5, "Model_Number") == 777
    # no echo, and a servo whose ping reply equals the request byte for byte (input voltage bit): still a reply
    bus = FeetechBus(EmulatedSO101(voltage=12.0))
    assert bus.ping(1) == 0x01 and bus.echo is False


def test_non_finite_or_degenerate_actions_are_refused_before_anything_is_sent():
    emu, arm = _connected()
    ctl = Controller(arm)
    chunk = np.repeat(pose_to_ee6d(fk(REST_Q + 0.1), 0.0)[None], 10, 0)
    chunk[5, 1] = np.nan
    n_goals, n_packets = len(emu.goal_log), emu.packets_in
    with pytest.raises(SafetyStop, match=r"non-finite at index \[5, 1\]"):
        ctl.run_chunk(chunk, advance=emu.advance)
    bad = pose_to_ee6d(fk(REST_Q), 0.0)
    for k, v in ((0, np.inf), (9, np.nan)):
        a = bad.copy()
        a[k] = v
        with pytest.raises(SafetyStop, match="nothing was sent"):
            ctl.tick(a)
    a = bad.copy()
    a[3:9] = 0.0                                                         # rot6d with a zero column
    with pytest.raises(SafetyStop, match="zero first column"):
        ctl.tick(a)
    assert (len(emu.goal_log), emu.packets_in) == (n_goals, n_packets)  # not even a read went out


def test_eval_robot_refusals_are_one_line(tmp_path, monkeypatch, capsys):
    """Bad flags and a bad calibration file stop `eval.py robot` before the arm is touched, with one line; an arm
    that stops mid-session (SafetyStop) ends it with one line too, torque off, records kept."""
    import eval as ev
    (tmp_path / "cal.json").write_text(json.dumps(dict(LEROBOT_FILE, gripper=dict(LEROBOT_FILE["gripper"], id=None))))
    base = ["robot", "--policy", "rest", "--task", "pickplace-orange", "--out", str(tmp_path / "r.jsonl")]
    for extra, msg in ((["--port", "emulated", "--replan", "0"], "--replan 0"),
                       (["--port", "emulated", "--control-hz", "-30"], "--control-hz -30.0"),
                       (["--port", "/dev/null", "--calibration", str(tmp_path / "cal.json")], "gripper.id = None")):
        with pytest.raises(SystemExit) as ei:
            ev.cmd_robot(ev.build_parser().parse_args(base + extra), input_fn=lambda p: "")
        err = capsys.readouterr().err
        assert ei.value.code == 2 and msg in err and len(err.strip().splitlines()) == 1, err
    assert not (tmp_path / "r.jsonl").exists() or (tmp_path / "r.jsonl").read_text() == ""
    # a policy that emits NaN: the controller refuses the chunk, the session ends with one line, torque is off
    ports = []
    monkeypatch.setattr(so101_emulator, "EmulatedSO101",
                        lambda: ports.append(RecordingPort(EmulatedSO101())) or ports[-1])
    monkeypatch.setattr(ev.RestPolicy, "act", lambda self, worlds, obs: np.full((1, 30, 20), np.nan))
    with pytest.raises(SystemExit) as ei:
        ev.cmd_robot(ev.build_parser().parse_args(base + ["--port", "emulated"]), input_fn=lambda p: "",
                     print_fn=lambda *a: None)
    err = capsys.readouterr().err
    assert ei.value.code == 2 and "the arm stopped" in err and "non-finite" in err and len(err.strip().splitlines()) == 1
    assert _torque(ports[0].emu) == [0] * 6


def test_fk_chain_one_q_matches_batched():
    """The IK inner loop calls fk_chain with one q (5,): same frame, axes and origins as the batched (N, 5) path."""
    Q = np.random.default_rng(3).uniform(JOINT_LIMITS_RAD[:, 0], JOINT_LIMITS_RAD[:, 1], (20, 5))
    batched = robot.fk_chain(Q)
    for k, q in enumerate(Q):
        for one, many in zip(robot.fk_chain(q), batched):
            np.testing.assert_allclose(one, many[k], atol=1e-15)


def test_one_wrong_well_formed_reading_cannot_move_the_arm_beyond_one_tick():
    """A SYNC_READ reply that passes its checksum but puts the elbow 1,200 counts (105 deg) off while the arm holds
    still used to become the start of the per-tick step limit: the next goal jumped ~1,100 counts in 33 ms. Now a
    reading beyond the servo's top speed from both the last reading and the last goal is a bus fault (hold, count,
    re-read), and every goal stays within one tick's step of the last goal as well as of the reading."""
    emu = EmulatedSO101(seed=0)
    hold = pose_to_ee6d(fk(REST_Q), 0.0)
    with SO101(FeetechBus(emu), DEFAULT_CALIBRATION) as arm:
        arm.connect()
        ctl = Controller(arm)
        for _ in range(10):                                           # settle on a held pose
            ctl.tick(hold)
            emu.advance(1 / 30)
        real, calls = arm.read_raw, []

        def one_bad_reading(*a, **k):
            raw = np.array(real(*a, **k))
            calls.append(1)
            if len(calls) == 1:
                raw[2] += 1200                                        # elbow_flex, well-formed but wrong
            return raw
        arm.read_raw = one_bad_reading
        last = ctl.goal_raw.copy()
        bad = ctl.tick(hold)
        assert not bad["ok"] and "implausible reading: elbow_flex" in bad["error"]
        assert ctl.stats["bus_failures"] == 1 and np.array_equal(ctl.goal_raw, last)   # nothing new was written
        emu.advance(1 / 30)
        good = ctl.tick(hold)                                         # the next reading is true again
        cap_counts = 4.5 / 30 / (2 * math.pi / 4096) + 1             # one tick's step in counts (+1 rounding)
        assert good["ok"] and np.abs(good["goal_raw"][:5].astype(int) - last[:5].astype(int)).max() <= cap_counts
        assert ctl.failures == 0


def test_every_goal_stays_within_one_step_of_the_last_goal():
    """Bounded against the last goal too: with a reading that drifts within the speed limit, the commanded joints
    still move at most max_speed / fps per tick from the previous command."""
    emu = EmulatedSO101(seed=1)
    with SO101(FeetechBus(emu), DEFAULT_CALIBRATION) as arm:
        arm.connect()
        ctl = Controller(arm)
        far = pose_to_ee6d(fk(REST_Q + [0.8, 0.4, -0.4, 0.3, 0.9]), 0.0)
        prev = None
        for _ in range(20):
            r = ctl.tick(far)
            emu.advance(1 / 30)
            if prev is not None:
                assert np.abs(r["q_cmd"] - prev).max() <= 4.5 / 30 + 1e-9
            prev = r["q_cmd"]
