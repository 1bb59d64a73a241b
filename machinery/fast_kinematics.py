"""Machinery, not the thesis: the IK solver's fast form of robot.py's URDF chain (fk / joint_frames / jacobian),
equal to it in value (tests/test_robot.py and tests/test_ik_speed.py hold them equal on 200 random poses).

The solver evaluates one joint vector a few times per control tick, where numpy's per-call cost (~1 us a call,
tens of calls) dwarfs the arithmetic of a 5-joint chain. Here the same products are written on plain floats:
    frames    T_i = T_{i-1} origin_i R_z(q_i) row by row; R_z(q) mixes only the first two columns of origin_i
              (column 0 -> c col0 + s col1, column 1 -> c col1 - s col0), so joint i's axis z_i and origin o_i are
              where T_{i-1} origin_i puts them. It returns the end effector's position, the rotation still to go
              R* R_ee^T toward a target R*, and the z_i, o_i the Jacobian's columns are made of.
    lm_step   the Levenberg-Marquardt step (J^T J + lam I) dq = J^T e with J = robot.jacobian(q, w): column i is
              [z_i x (p - o_i) ; w z_i]; a joint flagged frozen keeps dq_i = 0 (its column left out); solved by an
              unrolled 5x5 Cholesky (J^T J + lam I is symmetric positive definite for lam > 0).
The batched numpy form (fk_chain, jacobian) is kept for callers with many joint vectors (sim.py's drawing).
"""
import math

import numpy as np


class FastChain:
    """A 5-joint revolute chain about each joint's own z: origins (5, 4, 4) URDF <origin> of each joint, origin_ee
    (4, 4) the fixed end-effector frame after the last joint."""

    def __init__(self, origins, origin_ee):
        origins, origin_ee = np.asarray(origins, dtype=np.float64), np.asarray(origin_ee, dtype=np.float64)
        assert origins.shape == (5, 4, 4) and origin_ee.shape == (4, 4)
        # batched numpy form: origin_i R_z(q) = cos(q) A_i + sin(q) B_i + C_i
        self._A, self._B, self._C = np.zeros((3, 5, 4, 4))
        self._A[..., :2] = origins[..., :2]
        self._B[..., 0] = origins[..., 1]
        self._B[..., 1] = -origins[..., 0]
        self._C[..., 2:] = origins[..., 2:]
        self._origin_ee = origin_ee
        # plain-float form: per joint its origin's rotation row by row (9) and translation (3)
        self._joints = tuple(tuple(O[:3, :3].ravel().tolist() + O[:3, 3].tolist()) for O in origins)
        self._ee = tuple(origin_ee[:3, :3].ravel().tolist() + origin_ee[:3, 3].tolist())
        # (q, chain) of the last frames() call: a warm-started solve starts where the previous one ended
        self._memo = None

    # ---- batched numpy form ------------------------------------------------------------------------------------
    def fk_chain(self, q):
        """q (N, 5) or (5,) -> T_ee (N, 4, 4), joint axes z (N, 5, 3), joint origins o (N, 5, 3) in base_link (no N
        for one q)."""
        q = np.asarray(q, dtype=np.float64)
        F = np.cos(q)[..., None, None] * self._A + np.sin(q)[..., None, None] * self._B + self._C  # origin_i R_z(q_i)
        Fj = F if q.ndim == 1 else F.swapaxes(0, 1)                  # (5, N, 4, 4) view: joint axis first
        for i in range(1, 5):                                         # in place, joint frames T_i
            Fj[i] = Fj[i - 1] @ Fj[i]
        return Fj[4] @ self._origin_ee, F[..., :3, 2], F[..., :3, 3]

    @staticmethod
    def jacobian(z, d, w):
        """jacobian(q, w) from fk_chain's axes z (5, 3) and d = p_ee - o (5, 3) -> (6, 5)."""
        z, d = np.asarray(z, dtype=np.float64), np.asarray(d, dtype=np.float64)
        J_v = np.stack([z[:, 1] * d[:, 2] - z[:, 2] * d[:, 1], z[:, 2] * d[:, 0] - z[:, 0] * d[:, 2],
                        z[:, 0] * d[:, 1] - z[:, 1] * d[:, 0]])          # (3, 5): column i = z_i x d_i
        return np.concatenate([J_v, w * z.T])

    # ---- plain-float form (one joint vector) --------------------------------------------------------------------
    def goal(self, R_t):
        """The target rotation R* (3 rows of 3 floats) as frames() wants it: G = R* origin_ee^T (rotation parts),
        so that R* R_ee^T = G R_5^T (R_ee = R_5 origin_ee): computed once per target, not once per evaluation."""
        a00, a01, a02, a10, a11, a12, a20, a21, a22 = self._ee[:9]
        return tuple([(t0 * a00 + t1 * a01 + t2 * a02, t0 * a10 + t1 * a11 + t2 * a12, t0 * a20 + t1 * a21 + t2 * a22)
                      for t0, t1, t2 in R_t])

    def frames(self, q, goal):
        """q: 5 floats (rad), goal = goal(R*) -> (p, X, z, o): p the end effector's position (3 floats), X = R* R_ee^T
        as 3 row tuples (the rotation still to go), z and o the 5 joint axes and origins (tuples of 3 floats), all in
        base_link. Equal to fk(q) / joint_frames(q) in value. The last q's chain is kept: a warm-started solve starts
        where the previous one ended."""
        q = tuple(q)
        memo = self._memo
        if memo is not None and memo[0] == q:
            R, p, z, o = memo[1]
        else:
            R, p, z, o = self._chain(q)
            self._memo = q, (R, p, z, o)
        e00, e01, e02, e10, e11, e12, e20, e21, e22 = R                # R_5, row by row
        (t00, t01, t02), (t10, t11, t12), (t20, t21, t22) = goal
        X = ((t00 * e00 + t01 * e01 + t02 * e02, t00 * e10 + t01 * e11 + t02 * e12, t00 * e20 + t01 * e21 + t02 * e22),
             (t10 * e00 + t11 * e01 + t12 * e02, t10 * e10 + t11 * e11 + t12 * e12, t10 * e20 + t11 * e21 + t12 * e22),
             (t20 * e00 + t21 * e01 + t22 * e02, t20 * e10 + t21 * e11 + t22 * e12, t20 * e20 + t21 * e21 + t22 * e22))
        return p, X, z, o

    def _chain(self, q):
        """q: 5 floats -> (R_5 row by row (9 floats), p_ee (3), z (5 x 3), o (5 x 3))."""
        cos, sin = math.cos, math.sin
        r00, r01, r02, r10, r11, r12, r20, r21, r22, px, py, pz = self._joints[0]   # T_0 = I: M = origin_1
        c, s = cos(q[0]), sin(q[0])
        r00, r01, r10, r11, r20, r21 = c * r00 + s * r01, c * r01 - s * r00, c * r10 + s * r11, c * r11 - s * r10, \
            c * r20 + s * r21, c * r21 - s * r20
        z, o = [(r02, r12, r22)], [(px, py, pz)]
        for qi, (a00, a01, a02, a10, a11, a12, a20, a21, a22, tx, ty, tz) in zip(q[1:], self._joints[1:]):
            px, py, pz = (px + r00 * tx + r01 * ty + r02 * tz, py + r10 * tx + r11 * ty + r12 * tz,
                          pz + r20 * tx + r21 * ty + r22 * tz)       # o_i = p + R t_i
            m00, m01 = r00 * a00 + r01 * a10 + r02 * a20, r00 * a01 + r01 * a11 + r02 * a21   # M = R origin_i
            m10, m11 = r10 * a00 + r11 * a10 + r12 * a20, r10 * a01 + r11 * a11 + r12 * a21
            m20, m21 = r20 * a00 + r21 * a10 + r22 * a20, r20 * a01 + r21 * a11 + r22 * a21
            r02, r12, r22 = r00 * a02 + r01 * a12 + r02 * a22, r10 * a02 + r11 * a12 + r12 * a22, \
                r20 * a02 + r21 * a12 + r22 * a22                     # column 2 of M = z_i
            c, s = cos(qi), sin(qi)                                   # then M R_z(q_i)
            r00, r01 = c * m00 + s * m01, c * m01 - s * m00
            r10, r11 = c * m10 + s * m11, c * m11 - s * m10
            r20, r21 = c * m20 + s * m21, c * m21 - s * m20
            z.append((r02, r12, r22))
            o.append((px, py, pz))
        tx, ty, tz = self._ee[9:]
        p = (px + r00 * tx + r01 * ty + r02 * tz, py + r10 * tx + r11 * ty + r12 * tz,
             pz + r20 * tx + r21 * ty + r22 * tz)
        return (r00, r01, r02, r10, r11, r12, r20, r21, r22), p, tuple(z), tuple(o)

    @staticmethod
    def lm_step(z, o, p, e, w, lam, frozen=None):
        """Solve (J^T J + lam I) dq = J^T e, J = [z_i x (p - o_i) ; w z_i] column by column (robot.jacobian),
        e (6 floats), lam > 0 -> dq (5 floats). frozen(g) -> 5 bools, if given, is asked with g = J^T e (5 floats),
        and the joints it flags have their columns dropped (dq_i = 0)."""
        ex, ey, ez, erx, ery, erz = e
        px, py, pz = p
        cols = []
        for (zx, zy, zz), (ox, oy, oz) in zip(z, o):
            dx, dy, dz = px - ox, py - oy, pz - oz
            cols.append((zy * dz - zz * dy, zz * dx - zx * dz, zx * dy - zy * dx, w * zx, w * zy, w * zz))
        g = [a0 * ex + a1 * ey + a2 * ez + a3 * erx + a4 * ery + a5 * erz for a0, a1, a2, a3, a4, a5 in cols]
        if frozen is not None:
            off = frozen(g)
            if any(off):
                cols = [(0.0,) * 6 if f else c for c, f in zip(cols, off)]
                g = [0.0 if f else v for v, f in zip(g, off)]
        (a0, a1, a2, a3, a4, a5), (b0, b1, b2, b3, b4, b5), (c0, c1, c2, c3, c4, c5), \
            (d0, d1, d2, d3, d4, d5), (f0, f1, f2, f3, f4, f5) = cols
        # H = J^T J + lam I (upper triangle), then H = L L^T, L y = g, L^T dq = y
        h00 = a0 * a0 + a1 * a1 + a2 * a2 + a3 * a3 + a4 * a4 + a5 * a5 + lam
        h01 = a0 * b0 + a1 * b1 + a2 * b2 + a3 * b3 + a4 * b4 + a5 * b5
        h02 = a0 * c0 + a1 * c1 + a2 * c2 + a3 * c3 + a4 * c4 + a5 * c5
        h03 = a0 * d0 + a1 * d1 + a2 * d2 + a3 * d3 + a4 * d4 + a5 * d5
        h04 = a0 * f0 + a1 * f1 + a2 * f2 + a3 * f3 + a4 * f4 + a5 * f5
        h11 = b0 * b0 + b1 * b1 + b2 * b2 + b3 * b3 + b4 * b4 + b5 * b5 + lam
        h12 = b0 * c0 + b1 * c1 + b2 * c2 + b3 * c3 + b4 * c4 + b5 * c5
        h13 = b0 * d0 + b1 * d1 + b2 * d2 + b3 * d3 + b4 * d4 + b5 * d5
        h14 = b0 * f0 + b1 * f1 + b2 * f2 + b3 * f3 + b4 * f4 + b5 * f5
        h22 = c0 * c0 + c1 * c1 + c2 * c2 + c3 * c3 + c4 * c4 + c5 * c5 + lam
        h23 = c0 * d0 + c1 * d1 + c2 * d2 + c3 * d3 + c4 * d4 + c5 * d5
        h24 = c0 * f0 + c1 * f1 + c2 * f2 + c3 * f3 + c4 * f4 + c5 * f5
        h33 = d0 * d0 + d1 * d1 + d2 * d2 + d3 * d3 + d4 * d4 + d5 * d5 + lam
        h34 = d0 * f0 + d1 * f1 + d2 * f2 + d3 * f3 + d4 * f4 + d5 * f5
        h44 = f0 * f0 + f1 * f1 + f2 * f2 + f3 * f3 + f4 * f4 + f5 * f5 + lam
        sqrt = math.sqrt
        l00 = sqrt(h00)
        l10, l20, l30, l40 = h01 / l00, h02 / l00, h03 / l00, h04 / l00
        l11 = sqrt(h11 - l10 * l10)
        l21, l31, l41 = (h12 - l20 * l10) / l11, (h13 - l30 * l10) / l11, (h14 - l40 * l10) / l11
        l22 = sqrt(h22 - l20 * l20 - l21 * l21)
        l32, l42 = (h23 - l30 * l20 - l31 * l21) / l22, (h24 - l40 * l20 - l41 * l21) / l22
        l33 = sqrt(h33 - l30 * l30 - l31 * l31 - l32 * l32)
        l43 = (h34 - l40 * l30 - l41 * l31 - l42 * l32) / l33
        l44 = sqrt(h44 - l40 * l40 - l41 * l41 - l42 * l42 - l43 * l43)
        g0, g1, g2, g3, g4 = g
        y0 = g0 / l00
        y1 = (g1 - l10 * y0) / l11
        y2 = (g2 - l20 * y0 - l21 * y1) / l22
        y3 = (g3 - l30 * y0 - l31 * y1 - l32 * y2) / l33
        y4 = (g4 - l40 * y0 - l41 * y1 - l42 * y2 - l43 * y3) / l44
        x4 = y4 / l44
        x3 = (y3 - l43 * x4) / l33
        x2 = (y2 - l32 * x3 - l42 * x4) / l22
        x1 = (y1 - l21 * x2 - l31 * x3 - l41 * x4) / l11
        x0 = (y0 - l10 * x1 - l20 * x2 - l30 * x3 - l40 * x4) / l00
        return [x0, x1, x2, x3, x4]
