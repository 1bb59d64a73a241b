"""robot.py -- the SO-101 (SO-ARM101) arm of the thesis (§7 setup, §9 EMA / IK consistency), in the order data
flows: the arm at a glance (URDF joints, limits, ready pose) -> forward kinematics of the URDF chain and the
rot6d / ee6d helpers -> numeric IK (Levenberg-Marquardt, damped least squares) -> the EMA-filtered controller with
its safety limits (step limit, calibrated clamp); then the command line.

The plumbing is machinery, called through a few names: the Feetech STS3215 protocol and FeetechBus
(machinery/feetech.py), LeRobot's calibration file and the raw <-> rad conversions (machinery/calibration.py),
the bus-level arm SO101 (machinery/so101_arm.py), the emulated servo bus EmulatedSO101 on a simulated clock
(machinery/so101_emulator.py: tests, sim.py) and the real-arm subcommands (machinery/so101_cli.py).

Run it:
    python robot.py demo --emulated                 # controller over the emulated bus, ~1 s (= bare `python robot.py`)
    python robot.py fk 0 -1.2 1.2 0.6 0             # pose of gripper_frame_link in base_link
    python robot.py ik 0.25 0 0.05 --rot6d -1 0 0 1 0 0   # joints for a pose, jaw pointing down (rot6d optional)
    python robot.py ping --port /dev/ttyACM0        # real arm: ping ids 1..6 (model 777, firmware, voltage)
    python robot.py read --port /dev/ttyACM0 --calibration cal.json   # present joints (raw, deg, rad)
    python robot.py calibrate --port /dev/ttyACM0 --calibration cal.json   # interactive, LeRobot procedure
    python robot.py torque-off --port /dev/ttyACM0  # (--port emulated: the same on the emulated servos)

Dimensions and units (metres and radians; degrees only at the LeRobot calibration boundary):
    q      (5,)  arm joints, URDF rad, order JOINT_NAMES; zero = middle of each calibrated range
    T      (4,4) homogeneous pose of gripper_frame_link in base_link; T_i the frame of joint i
    rot6d  (6,)  first two columns of R row by row [r00, r01, r10, r11, r20, r21] (docs/conventions.md "Actions")
    ee6d   (10,) [x, y, z, rot6d, gripper] per arm, gripper 1 = closed; (20,) = two arms, the first is driven
    raw    (6,)  servo steps (4096 per turn) after the homing offset (Present_Position), order MOTOR_NAMES;
                 gripper opening 0 = closed .. 1 = open
    J      (6,5) IK Jacobian: position rows, then rot_weight x orientation rows (m/rad)
    N            a batch (joint vectors, poses)

On a real arm: a dry run (SO101(..., dry_run=True)) sends no write at all; torque goes on with the held goals
inside the calibrated range and every goal written is clamped into it; a non-finite or malformed action is refused
before anything is sent; disconnect switches torque off on every servo even if interrupted once.

Sources: "facts Sn.n" is a section of docs/facts.md (part S). The URDF is assets/so101/so101_new_calib_nomesh.urdf
(TheRobotStudio SO-ARM100 @ fda892c, meshes removed); "LeRobot <file>" is a file of LeRobot 0.6.1 (PyPI lerobot/).
Departures from the thesis (LeRobot + placo): our own Levenberg-Marquardt IK iterated to convergence instead of
placo's single QP step per call (facts S5.1); the EMA constant is not given in the thesis (ours: alpha = 0.5).
"""
import math
import sys
import time
from dataclasses import dataclass

import numpy as np

from machinery.calibration import (DEFAULT_CALIBRATION, MOTOR_IDS, CalibrationError, joints_to_raw, raw_to_deg,
                                   raw_to_joints, stack_calibration)
from machinery.cli import OneLineParser
from machinery.fast_kinematics import FastChain
from machinery.feetech import BusError, FeetechBus          # FeetechBus: also robot.FeetechBus, the documented name
from machinery.so101_arm import SO101, SafetyStop
from machinery.so101_cli import MAX_DEMO_TICKS, arm_command, check_command
from machinery.so101_emulator import EmulatedSO101

# === 0. The arm at a glance: URDF joints (facts S3.1) ================================================================

# so101_new_calib_nomesh.urdf exactly as written (3.14159, 1.5708 literally): (name, origin xyz, origin rpy, limits),
# each about its own z: base_link -> shoulder_link -> upper_arm_link -> lower_arm_link -> wrist_link -> gripper_link.
_URDF_JOINTS = [
    ("shoulder_pan", (0.0388353, -8.97657e-09, 0.0624), (3.14159, 4.18253e-17, -3.14159), (-1.91986, 1.91986)),
    ("shoulder_lift", (-0.0303992, -0.0182778, -0.0542), (-1.5708, -1.5708, 0.0), (-1.74533, 1.74533)),
    ("elbow_flex", (-0.11257, -0.028, 1.73763e-16), (-3.63608e-16, 8.74301e-16, 1.5708), (-1.69, 1.69)),
    ("wrist_flex", (-0.1349, 0.0052, 3.62355e-17), (4.02456e-15, 8.67362e-16, -1.5708), (-1.65806, 1.65806)),
    ("wrist_roll", (5.55112e-17, -0.0611, 0.0181), (1.5708, 0.0486795, 3.14159), (-2.74385, 2.84121)),
]
_URDF_EE = ((-0.0079, -0.000218121, -0.0981274), (0.0, 3.14159, 0.0))   # gripper_link -> gripper_frame_link
GRIPPER_LIMITS_RAD = (-0.174533, 1.74533)                        # jaw joint "gripper": closed at the lower limit
JOINT_NAMES = [j[0] for j in _URDF_JOINTS]                       # the 5 arm joints, FK order = servo ids 1..5
JOINT_LIMITS_RAD = np.array([j[3] for j in _URDF_JOINTS])       # (5, 2) [lower, upper]
# Ready pose (IK fallback seed, the emulator's power-on pose): jaw down and forward, EE ~0.21 m in front of the
# base and 0.11 m up, every joint well inside its limits (chosen with fk()).
REST_Q = np.array([0.0, -0.5, 0.5, 1.2, 0.0])


def gripper_open_to_rad(open_frac):
    """Gripper opening fraction (LeRobot 0..100 / 100) -> URDF jaw angle, assuming the calibrated range spans the
    URDF jaw limits linearly (our assumption; the URDF jaw joint does not move gripper_frame_link)."""
    lo, hi = GRIPPER_LIMITS_RAD
    return lo + np.clip(open_frac, 0.0, 1.0) * (hi - lo)


# === 1. Forward kinematics (facts S3.1-S3.3): T_i = T_{i-1} origin_i R_z(q_i), plain 4x4 products ===================

def _origin(xyz, rpy):
    """URDF <origin>: Trans(xyz) . Rz(yaw) . Ry(pitch) . Rx(roll) (ROS URDF convention, facts S3.1)."""
    (cr, cp, cy), (sr, sp, sy) = map(math.cos, rpy), map(math.sin, rpy)    # roll, pitch, yaw
    T = np.eye(4)
    T[:3, :3] = [[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                 [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                 [-sp, cp * sr, cp * cr]]
    T[:3, 3] = xyz
    return T


_ORIGINS = np.stack([_origin(xyz, rpy) for _, xyz, rpy, _ in _URDF_JOINTS])  # (5, 4, 4) origin_i of each joint
_ORIGIN_EE = _origin(*_URDF_EE)                                                  # (4, 4) gripper_frame_link


def rot_z(angle):
    """The turn of a joint about its own z axis: angle (...) rad -> (..., 4, 4) homogeneous R_z(angle)."""
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros(np.shape(angle) + (4, 4))
    R[..., 0, 0] = c                                                 # [[c, -s, 0, 0],
    R[..., 0, 1] = -s                                                #  [s,  c, 0, 0],
    R[..., 1, 0] = s                                                 #  [0,  0, 1, 0],
    R[..., 1, 1] = c                                                 #  [0,  0, 0, 1]]
    R[..., 2, 2] = 1.0
    R[..., 3, 3] = 1.0
    return R


def joint_frames(q):
    """q (..., 5) rad -> ([T_1, .., T_5] each (..., 4, 4), T_ee (..., 4, 4)) in base_link: joint i's frame is
    T_i = T_{i-1} @ origin_i @ R_z(q_i) from T_0 = I (its fixed URDF <origin>, then its turn about its own z: every
    joint's axis is 0 0 1), and gripper_frame_link is T_ee = T_5 @ origin_ee."""
    R = rot_z(q)                                                     # (..., 5, 4, 4) R_z(q_i) of every joint
    T = np.eye(4)                                                    # T_0 = base_link
    frames = []
    for i in range(5):
        T = T @ (_ORIGINS[i] @ R[..., i, :, :])                      # T_i = T_{i-1} (origin_i R_z(q_i))
        frames.append(T)
    return frames, T @ _ORIGIN_EE


def fk(q):
    """Forward kinematics base_link -> gripper_frame_link. q (5,) rad -> (4, 4); q (N, 5) -> (N, 4, 4)."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1] != 5:
        raise ValueError(f"fk expects 5 arm joint angles in radians ({', '.join(JOINT_NAMES)}), got shape {q.shape}")
    return joint_frames(q)[1]


def _cross(a, b):
    """a x b over the last axis (..., 3), written out (np.cross costs ~15 us on these small arrays)."""
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], -1)


def jacobian(q, rot_weight=1.0):
    """Geometric Jacobian J (6, 5) at q (5,): joint i turns about its axis z_i through its origin p_i (the third
    column and the translation of T_i), so it moves the end effector at J_v = z_i x (p_ee - p_i) and turns it at
    J_w = z_i. Rows: J_v (m/rad), then rot_weight x J_w."""
    frames, T_ee = joint_frames(np.asarray(q, dtype=np.float64))
    z = np.stack([T[:3, 2] for T in frames])                         # (5, 3) joint axes z_i
    p = np.stack([T[:3, 3] for T in frames])                         # (5, 3) joint origins p_i
    J_v = _cross(z, T_ee[:3, 3] - p)                                 # (5, 3): row i = z_i x (p_ee - p_i)
    return np.concatenate([J_v.T, rot_weight * z.T])                 # (6, 5), column i = [J_v ; w J_w]


# ---- the fast form, equal to the plain one (tests/test_robot.py and tests/test_ik_speed.py, 200 random poses) ------
# IK evaluates one q a few times per control tick, where numpy's per-call cost (~1 us a call) dwarfs a 5-joint
# chain: machinery/fast_kinematics.py writes the same products on plain floats (and a batched numpy form fk_chain).
_FAST = FastChain(_ORIGINS, _ORIGIN_EE)
fk_chain, _fast_jacobian = _FAST.fk_chain, _FAST.jacobian                # (N, 5) -> T_ee, axes z, origins o; J


# === 2. Poses: rot6d and ee6d (docs/conventions.md "Actions") ========================================================

def rot6d_to_matrix(v):
    """(..., 6) [r00, r01, r10, r11, r20, r21] -> (..., 3, 3) by Gram-Schmidt on the two columns (docs/conventions.md
    "Actions")."""
    v = np.asarray(v, dtype=np.float64)
    a1, a2 = v[..., 0::2], v[..., 1::2]                              # (..., 3) first and second column
    n1 = np.sqrt((a1 * a1).sum(-1, keepdims=True))
    if np.any(n1 < 1e-9):
        raise ValueError("rot6d has a zero first column; expected [r00, r01, r10, r11, r20, r21] of a rotation")
    b1 = a1 / n1
    a2 = a2 - (b1 * a2).sum(-1, keepdims=True) * b1
    n2 = np.sqrt((a2 * a2).sum(-1, keepdims=True))
    if np.any(n2 < 1e-9):
        raise ValueError("rot6d columns are parallel; expected two independent columns of a rotation matrix")
    b2 = a2 / n2
    return np.stack([b1, b2, _cross(b1, b2)], axis=-1)               # third column b1 x b2


def matrix_to_rot6d(R):
    """(..., 3, 3) -> (..., 6): first two columns written row by row (docs/conventions.md "Actions")."""
    R = np.asarray(R, dtype=np.float64)
    return R[..., :, :2].reshape(R.shape[:-2] + (6,))


def pose_to_ee6d(T, gripper=0.0):
    """(..., 4, 4) pose + gripper (1 = closed) -> (..., 10) [xyz, rot6d, gripper]."""
    T = np.asarray(T, dtype=np.float64)
    g = np.broadcast_to(np.asarray(gripper, dtype=np.float64), T.shape[:-2])[..., None]
    return np.concatenate([T[..., :3, 3], matrix_to_rot6d(T[..., :3, :3]), g], -1)


def ee6d_to_pose(v):
    """(..., 10) (or the first arm of a (..., 20) action) -> ((..., 4, 4) pose, (...) gripper)."""
    v = np.asarray(v, dtype=np.float64)
    if v.shape[-1] not in (10, 20):
        raise ValueError(f"ee6d vector must have 10 (one arm) or 20 (two arms) numbers, got shape {v.shape}")
    T = np.zeros(v.shape[:-1] + (4, 4))
    T[..., :3, :3] = rot6d_to_matrix(v[..., 3:9])
    T[..., :3, 3] = v[..., 0:3]
    T[..., 3, 3] = 1.0
    return T, v[..., 9]


def make_pose(xyz, R=None):
    """Build a (4, 4) pose from a position and an optional rotation (default identity)."""
    T = np.eye(4)
    T[:3, 3] = xyz
    T[:3, :3] = np.eye(3) if R is None else R
    return T


# === 3. Numeric IK: Levenberg-Marquardt (damped least squares) on the geometric Jacobian ===========================

def _log_so3(R):
    """Rotation matrix (3 rows of 3) -> (rotation vector (3,), angle in rad): the log map, robust near 0 and near pi."""
    (a, b, c), (d, e, f), (g, h, i) = R
    ang = math.acos(max(-1.0, min(1.0, (a + e + i - 1.0) / 2.0)))
    s = math.sin(ang)
    if s > 1e-7:
        k = ang / (2.0 * s)                                          # the skew part is 2 sin(ang) axis
    elif ang < 1.0:
        k = 0.5 + ang * ang / 12.0                                   # ang / (2 sin ang) for small angles
    else:                                                            # near pi: (R + I) / 2 = axis axis^T
        B = (np.asarray(R) + np.eye(3)) / 2.0
        j = int(np.argmax(np.diag(B)))
        return (ang * B[:, j] / math.sqrt(max(B[j, j], 1e-300))).tolist(), ang
    return [(h - f) * k, (c - g) * k, (d - b) * k], ang


def _lm(q, T, w, pos_tol, rot_tol, max_iters, lo, hi):
    """Levenberg-Marquardt from one seed q (5,) toward the pose T (4 rows; p* its translation, R* its rotation), in
    the limits lo, hi (5 floats each) -> (q, pos_err_m, rot_err_rad, iters).
    Residual e = [p* - p ; w log(R* R^T)] (6,); the geometric Jacobian (jacobian()) from the joint axes z_n and
    origins o_n: column n = [z_n x (p - o_n) ; w z_n]; step (J^T J + lam I) dq = J^T e, clipped to the joint limits
    (both in their fast form on plain floats, machinery/fast_kinematics.py); a step that does not lower |e|^2 is
    rejected and lam grows (classic LM; the damping makes it DLS). Stops well inside the tolerance (a tenth: the
    answer does not sit at its edge; quadratic convergence makes that about one step more), or when no decrease is
    possible (a limit, an infeasible orientation, an unreachable target)."""
    p_t, goal = [row[3] for row in T[:3]], _FAST.goal([row[:3] for row in T[:3]])

    def residual(q):                                                 # -> e, |e|^2, |p* - p|, angle, (z, o, p)
        p, X, z, o = _FAST.frames(q, goal)                           # p_ee, X = R* R_ee^T, axes z_n, origins o_n
        r, ang = _log_so3(X)                                         # rotation still to go
        ex, ey, ez = p_t[0] - p[0], p_t[1] - p[1], p_t[2] - p[2]
        e = (ex, ey, ez, w * r[0], w * r[1], w * r[2])               # [p* - p ; w log(R* R^T)], |w r| = w ang
        return e, ex * ex + ey * ey + ez * ez + (w * ang) ** 2, math.hypot(ex, ey, ez), ang, (z, o, p)

    def frozen(g):      # a joint resting on a limit whose descent direction (g = J^T e) points outward is frozen
        return [(v <= a and gv < 0) or (v >= b and gv > 0) for v, a, b, gv in zip(q, lo, hi, g)]

    q = [a if v < a else b if v > b else v for v, a, b in zip(q.tolist(), lo, hi)]   # clipped to the limits
    e, E, pe, ang, zop = residual(q)
    lam = 1e-4                                                       # LM damping
    it = 0
    while (pe >= 0.1 * pos_tol or ang >= 0.1 * rot_tol) and it < max_iters:
        it += 1
        # (J^T J + lam I) dq = J^T e; a frozen joint's column is dropped, so the others still move instead of the
        # whole step being distorted by clipping
        at_limit = any(v <= a or v >= b for v, a, b in zip(q, lo, hi))
        dq = _FAST.lm_step(*zop, e, w, lam, frozen if at_limit else None)
        q_new = [a if v + d < a else b if v + d > b else v + d for v, d, a, b in zip(q, dq, lo, hi)]  # clipped
        at_new = residual(q_new)                                     # e, |e|^2, |p* - p|, angle, (z, o, p)
        E_new = at_new[1]
        if E_new < E:
            # no real decrease left: 1e-7 rad is far below one servo step (1.5e-3 rad), 1e-10 relative is noise
            stalled = E_new > (1.0 - 1e-10) * E or max(map(abs, dq)) < 1e-7
            q = q_new                                                # accept the step, relax the damping
            e, E, pe, ang, zop = at_new
            lam = max(lam * 0.3, 1e-9)
            if stalled:
                break
        else:
            lam *= 5.0
            if lam > 1e6:
                break
    return np.array(q), pe, ang, it


# No pose lies farther from the shoulder_pan origin than the links' lengths added up (URDF origins, EE offset).
_REACH_M = float(sum(np.linalg.norm(xyz) for _, xyz, _, _ in _URDF_JOINTS[1:]) + np.linalg.norm(_URDF_EE[0]))
# Fixed restart seeds (deterministic): REST_Q, zero, and a seeded uniform spread inside the limits.
_RESTART_SEEDS = np.concatenate([REST_Q[None], np.zeros((1, 5)), np.random.default_rng(0).uniform(
    JOINT_LIMITS_RAD[:, 0] * 0.9, JOINT_LIMITS_RAD[:, 1] * 0.9, (22, 5))])


def ik(T_target, q_seed=None, rot_weight=0.1, pos_tol=5e-4, rot_tol=1e-3, max_iters=100, restarts=True,
       max_jump=None, limits=None, restart_above_m=0.0):
    """IK for gripper_frame_link: Levenberg-Marquardt from the seed, then (if that does not converge and the target
    is within reach) from fixed restart seeds, keeping the converged solution closest to the seed.
    T_target  (4, 4) pose in base_link. A 5-DOF arm cannot reach every orientation: the rotation residual is
              weighted by rot_weight (m per rad; LeRobot uses 0.01, facts S5.1; 0.1 as in facts S4.1; 0 = position
              only, rot_err_rad still reported).
    q_seed    (5,) current joints (warm start); default REST_Q.
    max_jump  if set (rad), restarts start only from the seeds within this of q_seed (largest joint change), and a
              restart solution farther than this is still refused as a branch flip (elbow-up/down or wrist-roll pi
              flips, facts S6.3): the seed-side result is returned. A far seed's solution is nearly always far
              itself, so trying it is wasted work: in the main job's cloth evaluations the restarts were 75% of
              rollout time, and skipping the far seeds changed none of 312 trial outcomes (README "Benchmarks").
    limits    (5, 2) joint limits in rad (default JOINT_LIMITS_RAD; pass the calibrated range to be stricter).
    restart_above_m  restart only when the local solve stalls farther than this from the target position (or runs
              out of iterations); default 0 = whenever the pose is not reached. Per-tick callers with policy poses
              (off the arm's 5-D pose manifold) pass a few mm, as Controller does: a least-squares projection near
              the seed is then not followed by 25 restarts.
    Returns (q (5,), info): success (pos_err_m < pos_tol and rot_weight * rot_err_rad < rot_tol), pos_err_m,
    rot_err_rad, iters (all solves), restarted, branch_flip. An unreachable target gives success=False and the
    best least-squares fit, never an exception."""
    T_target = np.asarray(T_target, dtype=np.float64)
    if T_target.shape != (4, 4) or not np.isfinite(T_target).all():
        got = f"shape {T_target.shape}" if T_target.shape != (4, 4) else "one that is not finite (NaN or inf)"
        raise ValueError(f"ik expects a finite (4, 4) pose, got {got}")
    if rot_weight < 0:
        raise ValueError(f"rot_weight must be >= 0 (0 = position only), got {rot_weight}")
    q_seed = REST_Q if q_seed is None else np.asarray(q_seed, dtype=np.float64).reshape(5)
    lo, hi = (JOINT_LIMITS_RAD if limits is None else np.asarray(limits, dtype=np.float64)).T.tolist()
    rtol = rot_tol / rot_weight if rot_weight > 0 else math.inf     # rotation tolerance in radians
    T_rows = T_target.tolist()

    def solve(q0, iters=max_iters):
        return _lm(q0, T_rows, rot_weight, pos_tol, rtol, iters, lo, hi)

    def cost(r):                                                     # weighted least-squares residual
        return r[1] ** 2 + (rot_weight * r[2]) ** 2

    local = best, pe, re, it = solve(q_seed)
    info = dict(success=pe < pos_tol and re < rtol, pos_err_m=pe, rot_err_rad=re, iters=it, restarted=False,
                branch_flip=False)
    if (info["success"] or not restarts or (pe < restart_above_m and it < max_iters)
            or np.linalg.norm(T_target[:3, 3] - _ORIGINS[0, :3, 3]) > _REACH_M):
        return best, info                       # reached, a least-squares projection nearby, or out of reach anyway
    seeds = np.concatenate([_RESTART_SEEDS, (q_seed + 0.3 * np.sign(REST_Q - q_seed))[None]])
    if max_jump is not None:                                         # a far seed would only find a refused flip
        seeds = seeds[np.abs(seeds - q_seed).max(axis=1) <= max_jump]
        if len(seeds) == 0:
            return best, info
    runs = [solve(s, min(max_iters, 30)) for s in seeds]            # converging restarts take ~5-20 iterations
    info.update(restarted=True, iters=it + sum(r[3] for r in runs))
    ok = [r for r in runs if r[1] < pos_tol and r[2] < rtol]
    if ok:
        q, pe_k, re_k, _ = min(ok, key=lambda r: np.abs(r[0] - q_seed).max())
        if max_jump is not None and np.abs(q - q_seed).max() > max_jump:
            return best, dict(info, branch_flip=True)                # refuse; keep the seed-side local result
        return q, dict(info, success=True, pos_err_m=pe_k, rot_err_rad=re_k)
    r = min(runs, key=cost)          # nothing converged: the local fit unless a restart fits clearly better nearby
    if cost(r) < 0.5 * cost(local) and (max_jump is None or np.abs(r[0] - q_seed).max() <= max_jump):
        return r[0], dict(info, pos_err_m=r[1], rot_err_rad=r[2])
    return best, info


# === 4. Controller: ee6d chunk -> IK -> EMA (thesis §9) -> step limit -> calibrated clamp -> one SYNC_WRITE a tick ==

@dataclass
class ControlConfig:
    fps: float = 30.0             # command rate; LeRobot loops 30-60 fps (facts S2.2)
    ema_alpha: float = 0.5        # EMA on commanded joints (thesis §9; its value is not given -> ours)
    max_speed_rad_s: float = 4.5  # cap on |goal - present| per tick = this / fps (LeRobot max_relative_target,
    #                               facts S2.6); STS3215 no-load top speed 3400 step/s = 5.2 rad/s (facts S1.7)
    max_step_rad: float = None    # explicit per-tick cap (rad), overrides max_speed_rad_s
    rot_weight: float = 0.03      # IK orientation weight (m/rad): a 5-DOF arm cannot follow every orientation, so
    #                               position dominates (LeRobot 0.01, facts S5.1); 0.1 would cost ~1 mm per 0.1 rad
    ik_pos_tol: float = 5e-4      # m
    ik_rot_tol: float = 1e-3      # weighted (m) = rot_weight * rad
    branch_jump_rad: float = 0.6  # IK solutions jumping more than this from the seed are refused (branch flip), and
    #                               a last solution this far from the measured joints is no seed
    ik_restart_above_m: float = 5e-3  # IK restarts only when the warm-started solve stalls this far away
    gripper_threshold: float = 0.5  # closed when P(closed) > threshold (ee6d gripper: 1 = closed)
    max_failures: int = 5         # consecutive failed bus cycles (or implausible readings) before SafetyStop
    top_speed_rad_s: float = 7.8  # a reading that moved faster than this (1.5 x the no-load 5.2 rad/s) is refused
    read_retries: int = 2         # SYNC_READ retries for the ids that failed (LeRobot num_retry=2)


def calibrated_limits_rad(cal):
    """(5, 2) joint limits in rad: the calibrated range intersected with the URDF limits."""
    c = stack_calibration(cal)
    lim = np.radians(np.stack([raw_to_deg(c.range_min, c), raw_to_deg(c.range_max, c)], 1)[:5])
    return np.stack([np.maximum(lim[:, 0], JOINT_LIMITS_RAD[:, 0]), np.minimum(lim[:, 1], JOINT_LIMITS_RAD[:, 1])], 1)


def _action_poses(actions):
    """ee6d actions (..., 10|20) -> (poses (..., 4, 4), gripper (...)) of the first arm. Anything non-finite or
    without a usable rot6d is refused with SafetyStop, before a single byte is sent."""
    a = np.asarray(actions, dtype=np.float64)
    bad = np.argwhere(~np.isfinite(a))
    if a.ndim == 0 or a.shape[-1] not in (10, 20) or len(bad):
        where = f", first non-finite at index {bad[0].tolist()}" if len(bad) else ""
        raise SafetyStop(f"refusing ee6d action(s) of shape {a.shape}{where}: expected finite (..., 10|20) "
                         f"[xyz, rot6d, gripper]; nothing was sent, the arm holds its last goal")
    try:
        return ee6d_to_pose(a)
    except ValueError as e:
        raise SafetyStop(f"refusing ee6d action(s): {e}; nothing was sent, the arm holds its last goal") from None


class Controller:
    """Turns ee6d poses into goals for an SO101. The caller owns time: tick() does one cycle (read present, IK,
    filter, clamp, write) without sleeping; run_chunk() and run() pace the ticks."""

    def __init__(self, arm, cfg=None):
        if arm.cal is None:
            raise CalibrationError("the controller needs a calibrated arm (SO101(bus, calibration))")
        self.arm = arm
        self.cfg = cfg or ControlConfig()
        self.limits = calibrated_limits_rad(arm.cal)                 # (5, 2) rad
        self.reset()

    def reset(self):
        self.q_ik = None                                             # last IK solution ...
        self.ik_ok = False                                           # ... and whether it reached its target
        self.q_ema = None                                            # EMA state (thesis §9)
        self.q_present = None                                        # last reading: joints ...
        self.gripper_present = None                                  # ... and gripper opening
        self.goal_raw = None                                         # last goal written ...
        self.q_cmd = None                                            # ... and its joints
        self.failures = 0                                            # failed bus cycles in a row
        self.stats = dict(ticks=0, bus_failures=0, ik_failures=0, branch_flips=0, overload_relief=0, reseeds=0)

    def _read(self):
        raw = self.arm.read_raw(self.cfg.read_retries)
        q, g = raw_to_joints(raw, self.arm.cal6)
        if self.q_present is not None:               # a well-formed reply can still be wrong: no servo moves that fast
            reach = self.cfg.top_speed_rad_s * (1 + self.failures) / self.cfg.fps
            near = [np.abs(q - ref) for ref in (self.q_present, self.q_cmd) if ref is not None]
            jump = np.min(near, axis=0)                                # from the last reading or the last goal
            if jump.max() > reach:
                k = int(np.argmax(jump))
                raise BusError(f"implausible reading: {JOINT_NAMES[k]} {jump[k]:.2f} rad from the last reading "
                               f"and goal, more than the servo moves in {1 + self.failures} tick(s)")
        self.q_present, self.gripper_present = q, g
        return raw

    def observe(self):
        """Read the present state -> dict(q (5,) rad, gripper_open 0..1, ee6d (10,), raw (6,))."""
        raw = self._read()
        q, g = self.q_present, self.gripper_present
        return dict(q=q, gripper_open=g, ee6d=pose_to_ee6d(fk(q), 1.0 - g), raw=raw)

    def tick(self, ee6d_action):
        """One control cycle for one ee6d pose (10,) (or a two-arm (20,) action; the first arm is used).
        Returns a dict: ok (bus cycle succeeded), q_target (IK), q_cmd, goal_raw, ik (info)."""
        cfg = self.cfg
        T, g = _action_poses(ee6d_action)
        self.stats["ticks"] += 1
        try:
            self._read()
        except BusError as e:                                        # hold the last goal (no write) and go on
            self.failures += 1
            self.stats["bus_failures"] += 1
            if self.failures >= cfg.max_failures:
                raise SafetyStop(f"{self.failures} consecutive failed bus cycles, arm stopped holding its last goal "
                                 f"(last error: {e})") from e
            return dict(ok=False, error=str(e), goal_raw=self.goal_raw)
        self.failures = 0
        faults = self.arm.faults()
        for name, errs in faults.items():
            if "input voltage error" in errs or (name != "gripper" and "overload" in errs):
                raise SafetyStop(f"servo {MOTOR_IDS[name]} ({name}) reports {', '.join(errs)}; arm stopped")
        # IK seed: the last solution keeps IK consistent tick to tick; the measured joints when it failed or has
        # drifted from them (facts S6.3), so that one unreachable target cannot leave IK on a wrong branch
        warm = self.ik_ok and np.abs(self.q_ik - self.q_present).max() <= cfg.branch_jump_rad
        self.stats["reseeds"] += self.q_ik is not None and not warm
        q_t, info = ik(T, self.q_ik if warm else self.q_present, rot_weight=cfg.rot_weight, pos_tol=cfg.ik_pos_tol,
                       rot_tol=cfg.ik_rot_tol, max_jump=cfg.branch_jump_rad if self.q_ik is not None else None,
                       limits=self.limits, restart_above_m=cfg.ik_restart_above_m)
        self.stats["ik_failures"] += not info["success"]
        self.stats["branch_flips"] += info["branch_flip"]
        self.q_ik, self.ik_ok = q_t, info["success"]
        a = cfg.ema_alpha                                            # thesis §9: q_ema <- a q_ik + (1 - a) q_ema
        self.q_ema = q_t.copy() if self.q_ema is None else a * q_t + (1.0 - a) * self.q_ema
        cap = cfg.max_step_rad if cfg.max_step_rad is not None else cfg.max_speed_rad_s / cfg.fps
        q_cmd = self.q_present + np.clip(self.q_ema - self.q_present, -cap, cap)   # step limit from the present
        if self.q_cmd is not None:                                                   # and from the last goal
            q_cmd = np.clip(q_cmd, self.q_cmd - cap, self.q_cmd + cap)
        q_cmd = np.clip(q_cmd, self.limits[:, 0], self.limits[:, 1])                # then the calibrated range
        self.q_cmd = q_cmd
        grip_open = float(float(g) <= cfg.gripper_threshold)         # binary: fully open or closed
        if "overload" in faults.get("gripper", []) and grip_open < self.gripper_present:
            grip_open = self.gripper_present                         # stop squeezing: hold where the jaw is
            self.stats["overload_relief"] += 1
        self.goal_raw = self.arm.write_goal_raw(joints_to_raw(q_cmd, grip_open, self.arm.cal6))
        return dict(ok=True, q_target=q_t, q_cmd=q_cmd, goal_raw=self.goal_raw, ik=info, gripper_open_cmd=grip_open)

    def run_chunk(self, chunk, advance=None):
        """Execute an action chunk (C, 10|20) at cfg.fps, all of it checked before its first tick -> tick results.
        advance(dt) (e.g. EmulatedSO101.advance) steps a simulated clock; without it ticks follow the wall clock."""
        chunk = np.asarray(chunk, dtype=np.float64)
        _action_poses(chunk)
        dt = 1.0 / self.cfg.fps
        out = []
        t_next = time.monotonic()                                    # wall-clock pacing (no advance)
        for action in chunk:
            out.append(self.tick(action))
            if advance is not None:
                advance(dt)
            else:
                t_next += dt
                time.sleep(max(0.0, t_next - time.monotonic()))
        return out

    def run(self, policy, seconds, advance=None):
        """Closed loop: policy(observe() dict) -> chunk (C, 10|20), each executed in full before the next observation
        (a policy that replans earlier returns a shorter chunk), for `seconds` of simulated (advance) or wall time."""
        t_end = time.monotonic() + seconds
        results = []
        while (time.monotonic() < t_end) if advance is None else (len(results) < int(seconds * self.cfg.fps)):
            results += self.run_chunk(policy(self.observe()), advance)
        return results


# === 5. Command line ==================================================================================================

def demo(ticks=120, drop=0.05, seed=0, realtime=False, print_fn=print):
    """Controller over the emulated bus with dropped/corrupted replies; returns the final tracking error (m)."""
    emu = EmulatedSO101(seed=seed, drop=drop / 2, corrupt=drop / 2, realtime=realtime)
    advance = None if realtime else emu.advance
    s = np.linspace(0.0, 1.0, ticks)[:, None]             # the chunk: FK of a smooth path from REST_Q, gripper closing
    chunk = pose_to_ee6d(fk(REST_Q + np.sin(np.pi * s) * [0.6, 0.3, -0.3, -0.2, 0.5]), (s[:, 0] > 0.5) * 1.0)
    with SO101(FeetechBus(emu), DEFAULT_CALIBRATION) as arm:
        arm.connect()
        ctl = Controller(arm)
        res = ctl.run_chunk(chunk, advance)
        ctl.run_chunk(np.repeat(chunk[-1:], 30, 0), advance)                  # settle there
        err = float(np.linalg.norm(fk(emu.true_joints()[0])[:3, 3] - chunk[-1][:3]))
        for k in range(0, ticks, max(1, ticks // 6)):
            r = res[k]
            print_fn(f"tick {k:4d}  ik pos err {r['ik']['pos_err_m'] * 1e3:6.3f} mm  goal raw {r['goal_raw'].tolist()}"
                     if r["ok"] else f"tick {k:4d}  bus cycle failed, holding last goal ({r['error'][:60]}...)")
        print_fn(f"bus stats {arm.bus.stats}  controller stats {ctl.stats}")
        ok = [k for k, r in enumerate(res) if r["ok"]]
        lag = np.mean([np.linalg.norm(fk(res[k]["q_cmd"])[:3, 3] - chunk[k][:3]) for k in ok])   # the EMA's price
        print_fn(f"EMA alpha {ctl.cfg.ema_alpha}: the commanded gripper trails the moving target by {lag * 1e3:.2f} mm "
                 f"on average")
        print_fn(f"final tracking error {err * 1e3:.2f} mm (EE of the emulated servos vs the last target)")
    return err


def main(argv=None):
    ap = OneLineParser(prog="robot.py", description="SO-101 driver, kinematics and emulated bus")
    sub = ap.add_subparsers(dest="cmd", required=True)
    for name in ("ping", "read", "calibrate", "torque-off"):
        p = sub.add_parser(name)
        p.add_argument("--port", required=True, help="serial device (/dev/ttyACM0: Waveshare board) or 'emulated'")
        p.add_argument("--calibration", default=None, help="LeRobot calibration JSON (read: show deg/rad; calibrate: "
                       "write it)")
    p = sub.add_parser("fk")
    p.add_argument("q", nargs=5, type=float, help="shoulder_pan shoulder_lift elbow_flex wrist_flex wrist_roll (rad)")
    p = sub.add_parser("ik")
    p.add_argument("xyz", nargs=3, type=float, help="target position in base_link (m)")
    p.add_argument("--rot6d", nargs=6, type=float, default=None, help="target orientation; omitted = position only")
    p.add_argument("--seed", nargs=5, type=float, default=None, help="warm-start joints (rad), default REST_Q")
    p.add_argument("--rot-weight", type=float, default=0.1, help="m per rad; lower = position dominates")
    p = sub.add_parser("demo")
    p.add_argument("--emulated", action="store_true", help="required: run on the emulated bus (no hardware)")
    p.add_argument("--ticks", type=int, default=120, help=f"length of the demo chunk (1 to {MAX_DEMO_TICKS:,})")
    p.add_argument("--drop", type=float, default=0.05, help="fraction of replies dropped or corrupted (0..1)")
    p.add_argument("--realtime", action="store_true", help="pace on the wall clock instead of the simulated one")
    args = ap.parse_args((sys.argv[1:] if argv is None else argv) or ["demo", "--emulated"])  # bare: the demo
    check_command(args, ap.error)                                 # demo's and ik's bounds, before any work
    np.set_printoptions(precision=6, suppress=True)
    if args.cmd == "fk":
        T = fk(args.q)
        print(T)
        print("ee6d", pose_to_ee6d(T, 0.0)[:9])
    elif args.cmd == "ik":
        seed = np.array(args.seed) if args.seed else REST_Q
        R, w = (fk(seed)[:3, :3], 0.0) if args.rot6d is None else (rot6d_to_matrix(args.rot6d), args.rot_weight)
        q, info = ik(make_pose(args.xyz, R), seed, rot_weight=w)
        print("q", q)
        print({k: (round(v, 9) if isinstance(v, float) else v) for k, v in info.items()})
    elif args.cmd == "demo":
        demo(args.ticks, args.drop, realtime=args.realtime)
    else:                                  # ping, read, calibrate, torque-off on the servos (machinery/so101_cli.py)
        joints = arm_command(args.cmd, args.port, args.calibration, ap.error)
        if joints is not None:                                       # a calibrated read: the pose as well
            q, g = joints
            print("ee6d", pose_to_ee6d(fk(q), 1.0 - g))


if __name__ == "__main__":
    from machinery.cli_guard import cli
    sys.exit(cli(main, "robot.py"))      # a bus fault, safety stop, bad value: one line, exit code 2 (Ctrl-C 130)
