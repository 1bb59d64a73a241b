"""The IK solver's fast form (machinery/fast_kinematics.py, plain floats) against the textbook form in robot.py
(fk / joint_frames / jacobian, np.linalg.solve of the damped normal equations), and warm-started IK on smooth paths:
every target reached within the same tolerances, with the same steps as a plain-numpy Levenberg-Marquardt.
No timings here: speed is bench.py's (as ratios)."""
import math

import numpy as np
import pytest

import robot
from robot import JOINT_LIMITS_RAD, REST_Q, fk, ik

LO, HI = JOINT_LIMITS_RAD.T


def random_rotations(rng, n):
    """n rotation matrices from random unit quaternions."""
    qn = rng.normal(size=(n, 4))
    w, x, y, z = (qn / np.linalg.norm(qn, axis=1, keepdims=True)).T
    return np.stack([np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
                     np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
                     np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1)], 1)


def test_fast_frames_equal_the_plain_chain_on_200_random_poses():
    """frames(q, goal(R*)) -> the end effector's position, R* R_ee^T, joint axes and origins: equal to fk(q) and
    joint_frames(q) (T_i = T_{i-1} origin_i R_z(q_i) as 4x4 products) on 200 random joint vectors within the limits,
    each against a random target rotation; a repeated q (the kept chain) gives the same as a fresh one."""
    rng = np.random.default_rng(11)
    Q, Rs = rng.uniform(LO, HI, (200, 5)), random_rotations(rng, 200)
    fast = robot._FAST
    for q, R_t in zip(Q, Rs):
        frames, T = robot.joint_frames(q)
        for _ in range(2):                                          # second call: from the kept chain
            p, X, z, o = fast.frames(q.tolist(), fast.goal(R_t.tolist()))
            np.testing.assert_allclose(p, T[:3, 3], atol=1e-12, rtol=0)
            np.testing.assert_allclose(X, R_t @ T[:3, :3].T, atol=1e-12, rtol=0)
            np.testing.assert_allclose(z, [F[:3, 2] for F in frames], atol=1e-12, rtol=0)
            np.testing.assert_allclose(o, [F[:3, 3] for F in frames], atol=1e-12, rtol=0)
    p, X, _, _ = fast.frames(Q[-1].tolist(), fast.goal(np.eye(3).tolist()))   # same q, another target rotation
    np.testing.assert_allclose(X, fk(Q[-1])[:3, :3].T, atol=1e-12, rtol=0)


@pytest.mark.parametrize("lam", [1e-6, 1e-4, 1.0])
def test_lm_step_equals_the_textbook_solve(lam):
    """lm_step = np.linalg.solve(J^T J + lam I, J^T e) with J = robot.jacobian(q, w) on 200 random poses and
    residuals; the joints frozen(g) flags (asked with g = J^T e) have their column dropped (dq_i = 0), as the plain
    form's J *= free."""
    rng = np.random.default_rng(5)
    fast, w = robot._FAST, 0.1
    for k, q in enumerate(rng.uniform(LO, HI, (200, 5))):
        e = rng.normal(scale=[0.01, 0.01, 0.01, 0.01, 0.01, 0.01])
        off = [bool(b) for b in rng.random(5) < 0.3] if k % 2 else [False] * 5
        p, _, z, o = fast.frames(q.tolist(), fast.goal(np.eye(3).tolist()))
        asked = []
        dq = fast.lm_step(z, o, p, e.tolist(), w, lam, (lambda g: asked.append(g) or off) if k % 4 != 2 else None)
        J = robot.jacobian(q, w)
        if asked:
            np.testing.assert_allclose(asked[0], J.T @ e, atol=1e-15, rtol=1e-12)
        if k % 4 == 2:
            off = [False] * 5
        Jf = J * ~np.array(off)
        ref = np.linalg.solve(Jf.T @ Jf + lam * np.eye(5), Jf.T @ e)
        np.testing.assert_allclose(dq, ref, atol=1e-12 * max(1.0, np.abs(ref).max()), rtol=1e-7)
        assert all(d == 0.0 for d, f in zip(dq, off) if f)


def plain_lm(q, T, w=0.1, pos_tol=5e-4, rot_tol=1e-2, max_iters=100):
    """The same Levenberg-Marquardt in the textbook form: numpy arrays, robot.fk, robot.jacobian, np.linalg.solve."""
    def residual(q):
        Tq = fk(q)
        r, ang = robot._log_so3(T[:3, :3] @ Tq[:3, :3].T)
        e = np.concatenate([T[:3, 3] - Tq[:3, 3], w * np.array(r)])
        return e, e @ e, np.linalg.norm(e[:3]), ang

    q = np.clip(q, LO, HI)
    e, E, pe, ang = residual(q)
    lam, it = 1e-4, 0
    while (pe >= 0.1 * pos_tol or ang >= 0.1 * rot_tol) and it < max_iters:
        it += 1
        J = robot.jacobian(q, w)
        g = J.T @ e
        free = ~(((q <= LO) & (g < 0)) | ((q >= HI) & (g > 0)))
        J, g = J * free, g * free
        dq = np.linalg.solve(J.T @ J + lam * np.eye(5), g)
        q_new = np.clip(q + dq, LO, HI)
        e_n, E_n, pe_n, ang_n = residual(q_new)
        if E_n < E:
            stalled = E_n > (1.0 - 1e-10) * E or np.abs(dq).max() < 1e-7
            q, e, E, pe, ang, lam = q_new, e_n, E_n, pe_n, ang_n, max(lam * 0.3, 1e-9)
            if stalled:
                break
        else:
            lam *= 5.0
            if lam > 1e6:
                break
    return q, pe, ang, it


def smooth_paths(seed, n_paths=4, n=100, fps=30.0):
    """Smooth random joint paths inside 0.8 x the limits at 30 fps: a few mm and under a degree per joint a tick."""
    rng = np.random.default_rng(seed)
    lo, hi = 0.8 * LO, 0.8 * HI
    s = np.arange(n)[:, None, None] / fps
    out = []
    for _ in range(n_paths):
        f, ph, amp = rng.uniform(0.08, 0.25, (3, 5)), rng.uniform(0, 2 * np.pi, (3, 5)), rng.uniform(0.2, 0.5, (3, 5))
        x = (amp * np.sin(2 * np.pi * f * s + ph)).sum(1) / amp.sum(0)               # (n, 5) in [-1, 1]
        out.append((lo + hi) / 2 + (hi - lo) / 2 * np.clip(rng.uniform(-0.3, 0.3, 5) + 0.7 * x, -1, 1))
    return out


def test_warm_started_ik_converges_on_every_smooth_path_target():
    """The controller's case: each target a few mm from the last, IK seeded with the last solution. Every target
    of 4 seeded paths (400) is reached within ik's tolerances (checked with fk, independently of ik's own report),
    and the fast solver takes the textbook solver's steps: the same iterations and the same joints to 1e-9 rad."""
    for path in smooth_paths(seed=2):
        steps = np.linalg.norm(np.diff(fk(path)[:, :3, 3], axis=0), axis=1)
        assert 1e-3 < np.median(steps) < 1e-2                      # a few mm a tick
        q = q_ref = path[0]
        for q_true in path[1:]:
            T = fk(q_true)
            q, info = ik(T, q)
            Tq = fk(q)
            assert info["success"] and not info["restarted"]
            assert np.linalg.norm(Tq[:3, 3] - T[:3, 3]) < 5e-4
            assert 0.1 * math.acos(min(1.0, (np.trace(Tq[:3, :3].T @ T[:3, :3]) - 1) / 2)) < 1e-3
            q_ref, _, _, it_ref = plain_lm(q_ref, T)
            assert info["iters"] == it_ref
            np.testing.assert_allclose(q, q_ref, atol=1e-9, rtol=0)


def test_ik_at_a_limit_and_from_cold_seeds_matches_the_textbook_solver():
    """Targets whose solution rests on a joint limit (frozen columns), cold seeds (REST_Q) and an unreachable
    target: the fast solver's local solve gives the textbook solver's joints, errors and iteration count."""
    rng = np.random.default_rng(4)
    Q = rng.uniform(LO, HI, (30, 5))
    Q[::3, 1] = HI[1]                                                # shoulder_lift at its upper limit
    Q[1::3, 3] = LO[3]                                               # wrist_flex at its lower limit
    cases = [(fk(q), REST_Q) for q in Q] + [(fk(q), np.clip(q + 0.2, LO, HI)) for q in Q]
    cases.append((robot.make_pose([0.6, 0.0, 0.3]), REST_Q))        # out of reach: a least-squares fit
    for T, seed in cases:
        q, pe, ang, it = robot._lm(seed, T.tolist(), 0.1, 5e-4, 1e-2, 100, LO.tolist(), HI.tolist())
        q_ref, pe_ref, ang_ref, it_ref = plain_lm(seed, T)
        assert it == it_ref
        np.testing.assert_allclose(q, q_ref, atol=1e-8, rtol=0)
        assert pe == pytest.approx(pe_ref, abs=1e-10) and ang == pytest.approx(ang_ref, abs=1e-8)
