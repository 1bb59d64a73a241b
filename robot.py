"""robot.py -- the SO-101 (SO-ARM101) arm: kinematics, Feetech STS3215 bus over pyserial, calibration,
EMA-filtered IK controller and an emulated servo bus (thesis Sec. 7 setup, Sec. 9 EMA / IK consistency).

Run it:
    python robot.py demo --emulated                 # controller on a short chunk over the emulated bus (CPU, ~1 s)
    python robot.py fk 0 -1.2 1.2 0.6 0             # pose of gripper_frame_link in base_link
    python robot.py ik 0.25 0 0.12 --rot6d 0 0 0 1 -1 0   # joints for a pose (rot6d optional)
    python robot.py ping --port /dev/ttyACM0        # real arm: ping ids 1..6 (model 777, firmware, voltage)
    python robot.py read --port /dev/ttyACM0 --calibration cal.json   # present joints (raw, deg, rad)
    python robot.py calibrate --port /dev/ttyACM0 --calibration cal.json   # interactive, LeRobot procedure
    python robot.py torque-off --port /dev/ttyACM0

Dimension legend:
    q      (5,)  arm joints, URDF radians, order JOINT_NAMES (shoulder_pan, shoulder_lift, elbow_flex,
                 wrist_flex, wrist_roll); zero = middle of each calibrated range
    T      (4,4) homogeneous pose of gripper_frame_link in base_link (metres)
    rot6d  (6,)  first two columns of R written row by row [r00, r01, r10, r11, r20, r21] (DESIGN.md)
    ee6d   (10,) [x, y, z, rot6d(6), gripper] per arm; gripper 1 = closed (DESIGN.md); 20 = two arms
    raw    (6,)  servo steps in the offset-corrected frame (Present_Position), order MOTOR_NAMES
    N            batch of joint vectors / IK seeds

Facts come from ../shared/spec/so101.md (cited as "spec §x"), the URDF
../shared/so101/so101_new_calib_nomesh.urdf and Feetech's STS3215 memory table V3.6 (spec "FXL").
Departures from the thesis (which used LeRobot + placo): own multi-iteration damped-least-squares IK instead of
placo's single QP step per call (spec §5); the EMA constant is not given in the thesis (ours: alpha = 0.5).
"""
import argparse
import json
import math
import os
import sys
import threading
import time
from dataclasses import asdict, dataclass, field

import numpy as np

# ==================================================================================================
# 1. Kinematics (spec §3): URDF joint table, FK, damped-least-squares IK, rot6d / ee6d helpers
# ==================================================================================================

# Joint table copied from so101_new_calib_nomesh.urdf (TheRobotStudio SO-ARM100 @ fda892c), values exactly as
# written there (3.14159 and 1.5708 literally, spec §3 "Quirks"). (name, origin xyz, origin rpy, limits).
# Chain base_link -> shoulder_link -> upper_arm_link -> lower_arm_link -> wrist_link -> gripper_link.
_URDF_JOINTS = [
    ("shoulder_pan", (0.0388353, -8.97657e-09, 0.0624), (3.14159, 4.18253e-17, -3.14159), (-1.91986, 1.91986)),
    ("shoulder_lift", (-0.0303992, -0.0182778, -0.0542), (-1.5708, -1.5708, 0.0), (-1.74533, 1.74533)),
    ("elbow_flex", (-0.11257, -0.028, 1.73763e-16), (-3.63608e-16, 8.74301e-16, 1.5708), (-1.69, 1.69)),
    ("wrist_flex", (-0.1349, 0.0052, 3.62355e-17), (4.02456e-15, 8.67362e-16, -1.5708), (-1.65806, 1.65806)),
    ("wrist_roll", (5.55112e-17, -0.0611, 0.0181), (1.5708, 0.0486795, 3.14159), (-2.74385, 2.84121)),
]
# gripper_link -> gripper_frame_link (fixed joint "gripper_frame_joint"): the EE frame LeRobot's IK targets.
_URDF_EE = ((-0.0079, -0.000218121, -0.0981274), (0.0, 3.14159, 0.0))
# The jaw joint "gripper" (gripper_link -> moving_jaw_so101_v1_link): closed at the lower limit (spec §3 table).
GRIPPER_LIMITS_RAD = (-0.174533, 1.74533)

JOINT_NAMES = [j[0] for j in _URDF_JOINTS]                       # the 5 arm joints, FK order
JOINT_LIMITS_RAD = np.array([j[3] for j in _URDF_JOINTS])       # (5, 2) [lower, upper]
# Ready pose used as IK fallback seed and as the emulator's power-on pose: jaw pointing down and forward,
# EE about 0.21 m in front of the base, 0.11 m up, every joint well inside its limits (chosen with fk()).
REST_Q = np.array([0.0, -0.5, 0.5, 1.2, 0.0])


def _origin(xyz, rpy):
    """URDF <origin>: Trans(xyz) . Rz(yaw) . Ry(pitch) . Rx(roll) (URDF spec, spec §3)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    T = np.eye(4)
    T[:3, :3] = [[cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
                 [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
                 [-sp, cp * sr, cp * cr]]
    T[:3, 3] = xyz
    return T


_O = np.stack([_origin(xyz, rpy) for _, xyz, rpy, _ in _URDF_JOINTS])  # (5, 4, 4) fixed joint origins
_O_EE = _origin(*_URDF_EE)                                                 # (4, 4)


def _fk_batch(q):
    """q (N, 5) -> T_ee (N, 4, 4), joint axes z (N, 5, 3) and joint origins o (N, 5, 3), all in base_link.
    Every joint rotates about its own z (URDF axis 0 0 1): T_child = T_parent . O_i . Rz(q_i)."""
    N = q.shape[0]
    T = np.broadcast_to(np.eye(4), (N, 4, 4))
    z = np.empty((N, 5, 3))
    o = np.empty((N, 5, 3))
    c, s = np.cos(q), np.sin(q)                                     # (N, 5)
    for i in range(5):
        T = T @ _O[i]                                               # (N, 4, 4) joint frame before rotation
        z[:, i] = T[:, :3, 2]
        o[:, i] = T[:, :3, 3]
        col0, col1 = T[:, :, 0], T[:, :, 1]                         # T . Rz(q) only mixes columns 0 and 1
        T = T.copy()
        T[:, :, 0] = c[:, i, None] * col0 + s[:, i, None] * col1
        T[:, :, 1] = -s[:, i, None] * col0 + c[:, i, None] * col1
    return T @ _O_EE, z, o


def fk(q):
    """Forward kinematics base_link -> gripper_frame_link. q (5,) rad -> (4, 4); q (N, 5) -> (N, 4, 4)."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape[-1] != 5:
        raise ValueError(f"fk expects 5 arm joint angles in radians ({', '.join(JOINT_NAMES)}), got shape {q.shape}")
    T, _, _ = _fk_batch(q.reshape(-1, 5))
    return T.reshape(q.shape[:-1] + (4, 4))


def _rotvec(R):
    """Rotation matrices (N, 3, 3) -> rotation vectors (N, 3) (log map), robust near 0 and near pi."""
    tr = R[:, 0, 0] + R[:, 1, 1] + R[:, 2, 2]
    ang = np.arccos(np.clip((tr - 1.0) / 2.0, -1.0, 1.0))              # (N,)
    v = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], -1)  # 2 sin(a) axis
    s = np.sin(ang)
    small = s < 1e-7
    fac = np.where(small, 0.5 + ang ** 2 / 12.0, ang / (2.0 * np.where(small, 1.0, s)))
    out = v * fac[:, None]
    near_pi = small & (ang > 3.0)
    if near_pi.any():                                               # axis from the symmetric part R = 2aa^T - I
        for k in np.nonzero(near_pi)[0]:
            B = (R[k] + np.eye(3)) / 2.0
            i = int(np.argmax(np.diag(B)))
            a = B[:, i] / math.sqrt(max(B[i, i], 1e-300))
            out[k] = ang[k] * a
    return out


def rot6d_to_matrix(v):
    """(..., 6) [r00, r01, r10, r11, r20, r21] -> (..., 3, 3) by Gram-Schmidt on the two columns (DESIGN.md)."""
    v = np.asarray(v, dtype=np.float64)
    a1, a2 = v[..., 0::2], v[..., 1::2]                              # (..., 3) first and second column
    n1 = np.linalg.norm(a1, axis=-1, keepdims=True)
    if np.any(n1 < 1e-9):
        raise ValueError("rot6d has a zero first column; expected [r00, r01, r10, r11, r20, r21] of a rotation")
    b1 = a1 / n1
    a2 = a2 - np.sum(b1 * a2, -1, keepdims=True) * b1
    n2 = np.linalg.norm(a2, axis=-1, keepdims=True)
    if np.any(n2 < 1e-9):
        raise ValueError("rot6d columns are parallel; expected two independent columns of a rotation matrix")
    b2 = a2 / n2
    b3 = np.cross(b1, b2)
    return np.stack([b1, b2, b3], axis=-1)                          # columns b1 b2 b3


def matrix_to_rot6d(R):
    """(..., 3, 3) -> (..., 6): first two columns written row by row (DESIGN.md convention)."""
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
    if R is not None:
        T[:3, :3] = R
    return T


def _ik_solve(T_target, q0, rot_weight, pos_tol, rot_tol, max_iters, lo, hi):
    """Batched Levenberg-Marquardt from N seeds q0 (N, 5) toward one target. Returns q (N, 5), pos_err (N,),
    rot_err (N,), iters (N,). Residual e = [p* - p ; w . log(R* R^T)] (6,), geometric Jacobian
    J = [z_i x (p - o_i) ; w . z_i] (6, 5); step (J^T J + lam I) dq = J^T e, clipped to the joint limits;
    a step that does not lower 0.5|e|^2 is rejected and lam grows (classic LM, damping = DLS)."""
    N = q0.shape[0]
    p_t, R_t = T_target[:3, 3], T_target[:3, :3]
    q = np.clip(q0.astype(np.float64), lo, hi)

    def residual(q):
        T, z, o = _fk_batch(q)
        p = T[:, :3, 3]
        e = np.concatenate([p_t - p, rot_weight * _rotvec(R_t @ np.swapaxes(T[:, :3, :3], 1, 2))], 1)  # (N, 6)
        return e, p, z, o

    e, p, z, o = residual(q)
    E = 0.5 * np.sum(e * e, 1)                                      # (N,)
    lam = np.full(N, 1e-3)
    active = np.ones(N, bool)
    iters = np.zeros(N, int)
    eye = np.eye(5)
    for _ in range(max_iters):
        pe = np.linalg.norm(e[:, :3], axis=1)
        re = np.linalg.norm(e[:, 3:], axis=1) / rot_weight
        # converged well inside tolerance (so a slow last step does not stop us just at the edge)
        active &= ~((pe < 0.1 * pos_tol) & (re < 0.1 * rot_tol))
        if not active.any():
            break
        a = np.nonzero(active)[0]
        Jv = np.cross(z[a], p[a, None, :] - o[a])                  # (n, 5, 3)
        J = np.concatenate([Jv, rot_weight * z[a]], 2).transpose(0, 2, 1)  # (n, 6, 5)
        # active set: a joint resting on a limit whose descent direction points outward is frozen (its column
        # zeroed) so the other joints can still move, instead of the whole step being distorted by clipping
        g = (e[a, None, :] @ J)[:, 0]                                # (n, 5) = J^T e
        qa = q[a]
        blocked = ((qa <= lo + 1e-12) & (g < 0)) | ((qa >= hi - 1e-12) & (g > 0))
        J = J * ~blocked[:, None, :]
        JT = J.transpose(0, 2, 1)
        H = JT @ J + lam[a, None, None] * eye                       # (n, 5, 5)
        g = g * ~blocked
        dq = np.linalg.solve(H, g[..., None])[..., 0]
        q_new = np.clip(q[a] + dq, lo, hi)
        e_new, p_new, z_new, o_new = residual(q_new)
        E_new = 0.5 * np.sum(e_new * e_new, 1)
        better = E_new < E[a]
        b = a[better]
        q[b], e[b], p[b], z[b], o[b], E[b] = q_new[better], e_new[better], p_new[better], z_new[better], \
            o_new[better], E_new[better]
        lam[b] = np.maximum(lam[b] * 0.3, 1e-9)
        lam[a[~better]] *= 5.0
        iters[a] += 1
        # stuck: no decrease possible any more (stationary point on a limit, or an unreachable target)
        stuck = (~better & (lam[a] > 1e6)) | (better & (np.abs(dq).max(1) < 1e-12))
        active[a[stuck]] = False
    pe = np.linalg.norm(e[:, :3], axis=1)
    re = np.linalg.norm(e[:, 3:], axis=1) / rot_weight
    return q, pe, re, iters


# Fixed restart seeds (deterministic): REST_Q, zero, and a seeded uniform spread inside the limits.
_RESTART_SEEDS = np.concatenate([REST_Q[None], np.zeros((1, 5)),
                                 np.random.default_rng(0).uniform(JOINT_LIMITS_RAD[:, 0] * 0.9,
                                                                  JOINT_LIMITS_RAD[:, 1] * 0.9, (22, 5))])


def ik(T_target, q_seed=None, rot_weight=0.1, pos_tol=5e-4, rot_tol=1e-3, max_iters=100, restarts=True,
       max_jump=None, limits=None):
    """Numeric IK for gripper_frame_link: damped least squares from the warm-start seed, then (if that does not
    converge) a batched restart from fixed seeds, keeping the converged solution closest to the seed.

    T_target  (4, 4) desired pose in base_link. A 5-DOF arm cannot reach every orientation: the rotation residual
              is weighted by rot_weight (metres per radian; LeRobot uses 0.01, spec §5; 0.1 as in spec §4's check).
    q_seed    (5,) current joints (warm start); default REST_Q.
    max_jump  if set (rad), a solution whose largest joint change from q_seed exceeds it is refused as a branch flip
              (elbow-up/down or wrist-roll pi flips, spec §6); the local (seed-side) result is returned instead.
    limits    (5, 2) joint limits in rad (default JOINT_LIMITS_RAD; pass the calibrated range to be stricter).
    Returns (q (5,), info) with info: success, pos_err_m, rot_err_rad, iters, restarted, branch_flip.
    success = pos_err_m < pos_tol and rot_err_rad * rot_weight < rot_tol (position-equivalent metres).
    Never raises on an unreachable target: success=False and the residual of the best least-squares fit."""
    T_target = np.asarray(T_target, dtype=np.float64)
    if T_target.shape != (4, 4) or not np.all(np.isfinite(T_target)):
        raise ValueError(f"ik expects a finite (4, 4) pose, got shape {T_target.shape}")
    q_seed = REST_Q if q_seed is None else np.asarray(q_seed, dtype=np.float64).reshape(5)
    lim = JOINT_LIMITS_RAD if limits is None else np.asarray(limits, dtype=np.float64)
    lo, hi = lim[:, 0], lim[:, 1]
    rtol = rot_tol / rot_weight                                     # rot tolerance in radians
    q, pe, re, it = _ik_solve(T_target, q_seed[None], rot_weight, pos_tol, rtol, max_iters, lo, hi)
    best, info = q[0], dict(success=bool(pe[0] < pos_tol and re[0] < rtol), pos_err_m=float(pe[0]),
                            rot_err_rad=float(re[0]), iters=int(it[0]), restarted=False, branch_flip=False)
    if info["success"] or not restarts:
        return best, info
    seeds = np.clip(np.concatenate([_RESTART_SEEDS, q_seed[None] + 0.3 * np.sign(REST_Q - q_seed)]), lo, hi)
    qs, pes, res, its = _ik_solve(T_target, seeds, rot_weight, pos_tol, rtol, max_iters, lo, hi)
    ok = (pes < pos_tol) & (res < rtol)
    info["iters"] += int(its.max())
    info["restarted"] = True
    if ok.any():
        jump = np.abs(qs - q_seed).max(1)
        k = np.nonzero(ok)[0][np.argmin(jump[ok])]
        if max_jump is not None and jump[k] > max_jump:
            info["branch_flip"] = True                              # refuse; keep the seed-side local result
            return best, info
        return qs[k], dict(info, success=True, pos_err_m=float(pes[k]), rot_err_rad=float(res[k]))
    # nothing converged: best weighted least-squares fit (local result unless a restart did clearly better)
    w = pes ** 2 + (rot_weight * res) ** 2
    k = int(np.argmin(w))
    if w[k] < 0.5 * (pe[0] ** 2 + (rot_weight * re[0]) ** 2) and (max_jump is None or
                                                                   np.abs(qs[k] - q_seed).max() <= max_jump):
        return qs[k], dict(info, pos_err_m=float(pes[k]), rot_err_rad=float(res[k]))
    return best, info
