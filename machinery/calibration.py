"""Machinery, not the thesis: LeRobot's calibration of the SO-101 -- its JSON file (read, checked, written), raw
servo steps <-> LeRobot degrees / URDF radians / gripper opening, and the homing offsets and range sweep of the
calibration procedure. robot.py's controller converts through raw_to_joints / joints_to_raw.

"facts Sn.n" is a section of docs/facts.md (part S); "LeRobot <file>" is a file of LeRobot 0.6.1 (PyPI lerobot/).
Dimensions: raw (6,) servo steps (4096 per turn) after the homing offset, order MOTOR_NAMES; q (5,) URDF rad;
gripper opening 0 = closed .. 1 = open.
"""
import json
import os
from dataclasses import asdict, dataclass, fields

import numpy as np

# The six motors, ids 1..6 as LeRobot so_follower.py; the first five are robot.JOINT_NAMES, the URDF's arm joints.
MOTOR_NAMES = ["shoulder_pan", "shoulder_lift", "elbow_flex", "wrist_flex", "wrist_roll", "gripper"]
MOTOR_IDS = {name: i + 1 for i, name in enumerate(MOTOR_NAMES)}
STEPS = 4096                                                     # resolution, 0.087890625 deg/step (facts S1.7)
LEROBOT_DIVISOR = 4095                                           # LeRobot divides by resolution - 1 (facts S2.5)


@dataclass
class MotorCalibration:
    """One motor of a LeRobot calibration JSON (facts S2.4): raw steps in the offset-corrected frame."""
    id: int
    drive_mode: int
    homing_offset: int
    range_min: int
    range_max: int


_FIELDS = [f.name for f in fields(MotorCalibration)]              # id, drive_mode, homing_offset, range_min, range_max


class CalibrationError(ValueError):
    pass


# The emulator's and the tests' calibration: homing offsets of the real LeRobot file in facts S2.4; the first four
# ranges are the widest symmetric ones around 2047 inside the URDF limits (tests/test_robot.py derives them from
# the URDF); wrist_roll 0..4095 as LeRobot forces it; gripper 1400..2650 (~110 deg, the URDF jaw -10..100 deg).
DEFAULT_CALIBRATION = {
    "shoulder_pan": MotorCalibration(1, 0, -2005, 796, 3298),       # +-110 deg
    "shoulder_lift": MotorCalibration(2, 0, -2018, 910, 3184),      # +-100 deg
    "elbow_flex": MotorCalibration(3, 0, -898, 946, 3148),          # +-96.8 deg
    "wrist_flex": MotorCalibration(4, 0, -1176, 967, 3127),         # +-95 deg
    "wrist_roll": MotorCalibration(5, 0, -221, 0, 4095),
    "gripper": MotorCalibration(6, 0, 1324, 1400, 2650),
}


# === LeRobot's JSON file (facts S2.3-S2.5) ============================================================================

def check_calibration(cal):
    """Validate a {name: MotorCalibration} dict; raises CalibrationError naming the bad value."""
    if set(cal) != set(MOTOR_NAMES):
        raise CalibrationError(f"calibration motors {sorted(cal)} must be exactly {MOTOR_NAMES}")
    for name, c in cal.items():
        for f, v in asdict(c).items():                              # JSON integers only: no null, NaN, 1.5, "12"
            if type(v) is not int:
                raise CalibrationError(f"calibration {name}.{f} = {v!r} ({type(v).__name__}); expected an integer "
                                       f"(LeRobot calibration format): fix the file or recalibrate")
        for bad, what in ((c.id != MOTOR_IDS[name], f".id = {c.id}, the SO-101 uses id {MOTOR_IDS[name]}"),
                          (abs(c.homing_offset) > 2047, f".homing_offset = {c.homing_offset} is outside -2047..2047"),
                          (not 0 <= c.range_min < c.range_max <= 4095, f" range {c.range_min}..{c.range_max} must "
                           f"satisfy 0 <= range_min < range_max <= 4095; recalibrate the joint"),
                          (c.drive_mode not in (0, 1), f".drive_mode = {c.drive_mode}, expected 0 or 1")):
            if bad:
                raise CalibrationError(f"calibration {name}{what}")
    return cal


def load_calibration(path):
    """Read a LeRobot calibration JSON ({name: {id, drive_mode, homing_offset, range_min, range_max}})."""
    try:
        with open(path, encoding="utf-8") as f:
            d = json.load(f)
    except (OSError, ValueError) as e:                              # also bad UTF-8 / JSON
        raise CalibrationError(f"cannot read calibration file {path!r}: {e}") from e
    except RecursionError:                                          # nested deeper than any calibration file is
        raise CalibrationError(f"cannot read calibration file {path!r}: JSON nested too deeply (a LeRobot "
                               f"calibration is one object of six motors); the file is damaged") from None
    need = sorted(f.name for f in fields(MotorCalibration))
    for name, v in (d.items() if isinstance(d, dict) else [("the top level", d)]):
        if not isinstance(v, dict) or sorted(v) != need:
            raise CalibrationError(f"{path}: {name} is {json.dumps(v)[:60]}, expected an object with fields {need} "
                                   f"(LeRobot calibration format)")
    try:
        return check_calibration({name: MotorCalibration(**v) for name, v in d.items()})
    except CalibrationError as e:
        raise CalibrationError(f"{path}: {e}") from None


def save_calibration(cal, path):
    """Write LeRobot's format (draccus dump, indent 4, motor order as given) atomically."""
    from machinery.files import write_atomic  # the project's one file writer (imported here: robot.py runs without torch)
    check_calibration(cal)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    write_atomic(path, json.dumps({name: asdict(c) for name, c in cal.items()}, indent=4))


# === Normalisation (facts S2.5, LeRobot motors/motors_bus.py _normalize/_unnormalize) ===============================
# c: one MotorCalibration, or stack_calibration()'s (6,) arrays -- then every motor converts at once.
def raw_to_deg(raw, c):
    """DEGREES mode: (raw - mid) * 360 / 4095. LeRobot quirk: the divisor is resolution - 1 = 4095, so one step
    is 0.087912 deg instead of 0.087890625 deg; kept so joint values match LeRobot-recorded datasets."""
    return (np.asarray(raw, dtype=np.float64) - (c.range_min + c.range_max) / 2.0) * 360.0 / LEROBOT_DIVISOR


def deg_to_raw(deg, c):
    """Inverse of raw_to_deg with LeRobot's int() truncation (not rounding)."""
    return np.trunc(np.asarray(deg, dtype=np.float64) * LEROBOT_DIVISOR / 360.0
                    + (c.range_min + c.range_max) / 2.0).astype(np.int64)


def raw_to_range100(raw, c):
    """RANGE_0_100 (gripper): 0 = fully closed (range_min), 100 = fully open; clamped; drive_mode inverts."""
    v = (np.clip(raw, c.range_min, c.range_max) - c.range_min) / (c.range_max - c.range_min) * 100.0
    return np.where(c.drive_mode, 100.0 - v, v)


def range100_to_raw(v, c):
    v = np.clip(np.asarray(v, dtype=np.float64), 0.0, 100.0)
    v = np.where(c.drive_mode, 100.0 - v, v)
    return np.trunc(v / 100.0 * (c.range_max - c.range_min) + c.range_min).astype(np.int64)


def stack_calibration(cal):
    """{name: MotorCalibration} -> one MotorCalibration of (6,) arrays in MOTOR_NAMES order (or cal, if stacked)."""
    if isinstance(cal, MotorCalibration):
        return cal
    # the fields read one by one: dataclasses.astuple deep-copies each value, ~50 us a motor (the emulator
    # converts on every simulated servo reading)
    rows = [[getattr(cal[n], f) for f in _FIELDS] for n in MOTOR_NAMES]
    return MotorCalibration(*np.array(rows).T)                     # (6, 5) -> five (6,) columns


def raw_to_joints(raw, cal):
    """raw (6,) Present_Position -> (q (5,) URDF rad, gripper opening in [0, 1]). q = deg2rad(LeRobot degrees)
    per joint, no sign or offset (facts S3.3, LeRobot model/kinematics.py)."""
    c = stack_calibration(cal)
    return np.radians(raw_to_deg(raw, c)[:5]), float(raw_to_range100(raw, c)[5]) / 100.0


def joints_to_raw(q, gripper_open, cal):
    """(q (5,) rad, gripper opening 0..1) -> raw goals (6,), each clamped to its calibrated range."""
    c = stack_calibration(cal)
    raw = deg_to_raw(np.degrees(np.append(q, 0.0)), c)              # (6,): the five joints, then ...
    raw[5] = range100_to_raw(100.0 * gripper_open, c)[5]            # ... the gripper in RANGE_0_100
    return np.clip(raw, c.range_min, c.range_max)


# === The calibration procedure: homing offsets, range sweep across the 0/4095 seam (facts S6.1) =====================

def half_turn_homing(raw_mid):
    """Homing offset that makes the middle pose read 2047 (LeRobot _get_half_turn_homings: raw - 2047), wrapped
    modulo 4096 into -2047..2047 so a joint parked near the 0/4095 seam cannot overflow (facts S6.1, LeRobot #1296)."""
    h = (int(raw_mid) - 2047 + 2048) % STEPS - 2048                 # -2048..2047
    return 2047 if h == -2048 else h                                 # -2048 is not representable: 1 step off


def sweep_range(samples, homing_offset):
    """Range of motion from a sweep of Present_Position readings, unwrapping crossings of the 0/4095 seam
    (LeRobot's plain min/max returns (~0, ~4095) then, facts S6.1). If the unwrapped travel leaves 0..4095 the
    homing offset is shifted so the travel is centred on 2047. Returns (homing_offset, range_min, range_max)."""
    s = np.asarray(samples, dtype=np.int64)
    if s.size < 2:
        raise CalibrationError("range sweep recorded fewer than 2 readings; move the joint through its range")
    u = s[0] + np.concatenate([[0], np.cumsum((np.diff(s) + STEPS // 2) % STEPS - STEPS // 2)])  # unwrapped
    lo, hi = int(u.min()), int(u.max())
    if hi - lo >= STEPS - 1:
        raise CalibrationError(f"joint travelled {hi - lo} steps (a full turn or more); it must stay in one turn")
    if lo < 0 or hi > STEPS - 1:
        shift = (lo + hi) // 2 - 2047                                # Present = Actual - Offset: offset += shift
        homing_offset = half_turn_homing(homing_offset + shift + 2047)
        lo, hi = lo - shift, hi - shift
    return homing_offset, lo, hi


