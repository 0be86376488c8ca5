"""Kinematics of the Universal Robots arms: published DH parameters, forward kinematics, Jacobian and
the analytic inverse kinematics (up to 8 solutions), as the controller computes them.

Standard DH (Denavit-Hartenberg), one transform per joint i = 1..6::

    T_{i-1,i} = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i),   alpha = (pi/2, 0, 0, pi/2, -pi/2, 0)

with ``d = (d1, 0, 0, d4, d5, d6)`` and ``a = (0, a2, a3, 0, 0, 0)`` from UR's "DH parameters for
calculations of kinematics and dynamics" page. ``T_base_flange = T01 ... T56``; the TCP is
``T_base_tcp = T_base_flange @ T_flange_tcp`` (the TCP offset, ``setTcp``).

The inverse kinematics is the closed form of Hawkins ("Analytic inverse kinematics for the
Universal Robots UR-5/UR-10 arms", 2013): q1 from the wrist centre, q5 from q1, q6 from q1 and q5,
then q2, q3, q4 as a planar 3R arm; every candidate is checked by forward kinematics.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)
TWO_PI = 2 * math.pi


@dataclass(frozen=True)
class URModel:
    """One arm: DH lengths (m), joint position limits (rad, symmetric) and joint speed limits (rad/s)."""

    name: str
    d1: float
    a2: float
    a3: float
    d4: float
    d5: float
    d6: float
    max_joint_speed: tuple[float, ...]  # rad/s, base .. wrist 3
    joint_limit: tuple[float, ...] = (TWO_PI,) * 6  # |q_i| <= limit (UR: +-360 deg on every joint)

    @property
    def d(self) -> tuple[float, ...]:
        return (self.d1, 0.0, 0.0, self.d4, self.d5, self.d6)

    @property
    def a(self) -> tuple[float, ...]:
        return (0.0, self.a2, self.a3, 0.0, 0.0, 0.0)

    @property
    def reach(self) -> float:
        return abs(self.a2) + abs(self.a3) + self.d5 + self.d6


_D = math.radians
_S180, _S120 = _D(180), _D(120)
MODELS: dict[str, URModel] = {m.name: m for m in (
    URModel("UR3", 0.1519, -0.24365, -0.21325, 0.11235, 0.08535, 0.0819, (_S180,) * 3 + (_D(360),) * 3),
    URModel("UR5", 0.089159, -0.425, -0.39225, 0.10915, 0.09465, 0.0823, (_S180,) * 6),
    URModel("UR10", 0.1273, -0.612, -0.5723, 0.163941, 0.1157, 0.0922, (_S120,) * 2 + (_S180,) * 4),
    URModel("UR3e", 0.15185, -0.24355, -0.2132, 0.13105, 0.08535, 0.0921, (_S180,) * 3 + (_D(360),) * 3),
    URModel("UR5e", 0.1625, -0.425, -0.3922, 0.1333, 0.0997, 0.0996, (_S180,) * 6),
    URModel("UR10e", 0.1807, -0.6127, -0.57155, 0.17415, 0.11985, 0.11655, (_S120,) * 2 + (_S180,) * 4),
    URModel("UR16e", 0.1807, -0.4784, -0.36, 0.17415, 0.11985, 0.11655, (_S120,) * 2 + (_S180,) * 4),
    URModel("UR20", 0.2363, -0.862, -0.7287, 0.201, 0.1593, 0.1543, (_S120,) * 2 + (_D(150),) + (_D(210),) * 3),
    URModel("UR30", 0.2363, -0.637, -0.5037, 0.201, 0.1593, 0.1543, (_S120,) * 2 + (_D(150),) + (_D(210),) * 3),
)}


def model(name: str) -> URModel:
    try:
        return MODELS[name]
    except KeyError:
        raise ValueError(f"unknown UR model {name!r}; known: {', '.join(MODELS)}") from None


def _dh(theta: float, d: float, a: float, alpha: float) -> np.ndarray:
    ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    return np.array([[ct, -st * ca, st * sa, a * ct],
                     [st, ct * ca, -ct * sa, a * st],
                     [0.0, sa, ca, d],
                     [0.0, 0.0, 0.0, 1.0]])


@functools.lru_cache(maxsize=None)
def _dh_constants(m: URModel) -> tuple:
    return (np.array(m.d), np.array(m.a), np.cos(ALPHA), np.sin(ALPHA))


def joint_frames(m: URModel, q) -> np.ndarray:
    """T_base_i for i = 0..6 as one (7, 4, 4) array (T_base_0 = identity, T_base_6 = the flange)."""
    d, a, ca, sa = _dh_constants(m)
    q = np.asarray(q, dtype=float)
    ct, st = np.cos(q), np.sin(q)
    A = np.zeros((6, 4, 4))  # the six DH transforms at once
    A[:, 0, 0], A[:, 0, 1], A[:, 0, 2], A[:, 0, 3] = ct, -st * ca, st * sa, a * ct
    A[:, 1, 0], A[:, 1, 1], A[:, 1, 2], A[:, 1, 3] = st, ct * ca, -ct * sa, a * st
    A[:, 2, 1], A[:, 2, 2], A[:, 2, 3], A[:, 3, 3] = sa, ca, d, 1.0
    F = np.empty((7, 4, 4))
    F[0] = np.eye(4)
    for i in range(6):
        np.matmul(F[i], A[i], out=F[i + 1])
    return F


def chain(m: URModel, q) -> tuple[list, list, tuple, tuple]:
    """The transforms of :func:`joint_frames` in plain floats, for the emulator's every cycle (numpy's
    per-call overhead dominates on 4x4 matrices): ``(Z, O, R, o)`` with ``Z[i]``, ``O[i]`` the z axis
    and origin of frame i = 0..5 (joint i+1 turns about Z[i] through O[i]) and ``R`` (three columns),
    ``o`` the flange's rotation and origin, all in the base frame.

    The product of the DH transforms written out for the UR's alphas (pi/2, 0, 0, pi/2, -pi/2, 0), with
    cos and sin of the alphas exactly 0 and +-1 (joint_frames' are 6e-17 beside them): joints 2, 3, 4
    turn about one horizontal axis (s1, -c1, 0), so frames 2-4 need only the sums q2 + q3 (+ q4)."""
    q1, q2, q3, q4, q5, q6 = q
    d1, a2, a3, d4, d5, d6 = m.d1, m.a2, m.a3, m.d4, m.d5, m.d6
    cos, sin = math.cos, math.sin
    c1, s1 = cos(q1), sin(q1)
    c2, s2 = cos(q2), sin(q2)
    q23 = q2 + q3
    c23, s23 = cos(q23), sin(q23)
    c234, s234 = cos(q23 + q4), sin(q23 + q4)
    c5, s5 = cos(q5), sin(q5)
    c6, s6 = cos(q6), sin(q6)
    h = (s1, -c1, 0.0)  # the axis of joints 2, 3, 4
    r2 = a2 * c2  # frame 2's origin: (r2 c1, r2 s1, d1 + a2 s2)
    o2 = (r2 * c1, r2 * s1, d1 + a2 * s2)
    r3 = r2 + a3 * c23
    o3x, o3y, o3z = r3 * c1, r3 * s1, o2[2] + a3 * s23
    x4x, x4y, x4z = c1 * c234, s1 * c234, s234  # frame 4: columns x4, h, z4
    z4x, z4y, z4z = c1 * s234, s1 * s234, -c234
    o4x, o4y = o3x + d4 * s1, o3y - d4 * c1
    x5x, x5y, x5z = c5 * x4x + s5 * s1, c5 * x4y - s5 * c1, c5 * x4z  # frame 5: columns x5, -z4, z5
    z5 = (c5 * s1 - s5 * x4x, -c5 * c1 - s5 * x4y, -s5 * x4z)
    o5x, o5y, o5z = o4x + d5 * z4x, o4y + d5 * z4y, o3z + d5 * z4z
    x6 = (c6 * x5x - s6 * z4x, c6 * x5y - s6 * z4y, c6 * x5z - s6 * z4z)
    y6 = (-s6 * x5x - c6 * z4x, -s6 * x5y - c6 * z4y, -s6 * x5z - c6 * z4z)
    o6 = (o5x + d6 * z5[0], o5y + d6 * z5[1], o5z + d6 * z5[2])
    return ([(0.0, 0.0, 1.0), h, h, h, (z4x, z4y, z4z), z5],
            [(0.0, 0.0, 0.0), (0.0, 0.0, d1), o2, (o3x, o3y, o3z), (o4x, o4y, o3z), (o5x, o5y, o5z)],
            (x6, y6, z5), o6)


def jacobian_rows(Z: list, O: list, p) -> list[list[float]]:
    """The geometric Jacobian of :func:`chain`'s frames at the point p, as six rows of floats
    (column i = (z_i x (p - o_i), z_i), as :func:`jacobian_from_frames`)."""
    px, py, pz = p
    vx, vy, vz = [], [], []
    for (zx, zy, zz), (ox, oy, oz) in zip(Z, O):
        rx, ry, rz = px - ox, py - oy, pz - oz
        vx.append(zy * rz - zz * ry)
        vy.append(zz * rx - zx * rz)
        vz.append(zx * ry - zy * rx)
    wx, wy, wz = zip(*Z)
    return [vx, vy, vz, list(wx), list(wy), list(wz)]


def solve_jacobian(Z: list, O: list, p, b) -> list[float] | None:
    """x with J x = b, J the geometric Jacobian of :func:`chain`'s frames at the point p (the six rows of
    :func:`jacobian_rows`) and b = (v, w); None when J is singular. Two 3 x 3 systems instead of a 6 x 6
    elimination, from the UR's structure: in the basis (e_r, e_t, e_z) that turns with the base (e_t the
    horizontal axis of joints 2-4, e_r = e_t x e_z), joints 2-4 give no w_r, w_z or v_t (they turn about
    e_t and move in the arm's plane), so (w_r, w_z, v_t) fix joints 1, 5, 6; w_t then gives the sum of
    joints 2-4 and (v_r, v_z) the rest (a planar 3R arm). J is block triangular in that order:
    det J = +-det(first) det(second). Each 3 x 3 system has a row of constants (0, 1 or 1, 1, 1): one
    elimination step leaves a 2 x 2 system (Cramer's rule)."""
    s1, c1 = Z[1][0], -Z[1][1]  # e_t = (s1, -c1, 0) = Z[1] = Z[2] = Z[3], e_r = (c1, s1, 0)
    px, py, pz = p
    (ux, uy, uz), (wx, wy, wz) = Z[4], Z[5]
    (ox, oy, oz), (qx, qy, qz) = O[4], O[5]
    rx, ry, rz = px - ox, py - oy, pz - oz  # joints 5 and 6: v = z x (p - o)
    v4x, v4y, v4z = uy * rz - uz * ry, uz * rx - ux * rz, ux * ry - uy * rx
    rx, ry, rz = px - qx, py - qy, pz - qz
    v5x, v5y, v5z = wy * rz - wz * ry, wz * rx - wx * rz, wx * ry - wy * rx
    bvx, bvy, bvz, bwx, bwy, bwz = b
    pr, pt = c1 * px + s1 * py, s1 * px - c1 * py  # joint 1: w = e_z, v = e_z x p = pt e_r - pr e_t
    # first: [[0, B, C], [1, E, F], [G, H, I]] (x1, x5, x6) = (w_r, w_z, v_t); row 2 minus G row 1 leaves
    # a 2 x 2 system in (x5, x6) with row 0 (det first = -det of it)
    B, C, E, F, G = c1 * ux + s1 * uy, c1 * wx + s1 * wy, uz, wz, -pr
    r0, r1 = c1 * bwx + s1 * bwy, bwz
    H2, I2, r2 = (s1 * v4x - c1 * v4y) - G * E, (s1 * v5x - c1 * v5y) - G * F, (s1 * bvx - c1 * bvy) - G * r1
    det = B * I2 - C * H2
    if det == 0.0:
        return None
    x5, x6 = (r0 * I2 - C * r2) / det, (B * r2 - H2 * r0) / det
    x1 = r1 - E * x5 - F * x6
    # second, joints 2-4: w = e_t, v = e_t x (p - o) = (p - o).e_r e_z - (p - o).e_z e_r:
    # [[1, 1, 1], [D, E, F], [G, H, I]] (x2, x3, x4) = (w_t, v_r, v_z); rows 1 and 2 minus D, G row 0
    (ax, ay, az), (bx, by, bz), (cx, cy, cz) = O[1], O[2], O[3]
    D, E, F = az - pz, bz - pz, cz - pz
    G = c1 * (px - ax) + s1 * (py - ay)
    H, I = c1 * (px - bx) + s1 * (py - by), c1 * (px - cx) + s1 * (py - cy)
    s0 = (s1 * bwx - c1 * bwy) - (s1 * ux - c1 * uy) * x5 - (s1 * wx - c1 * wy) * x6
    s1_ = (c1 * bvx + s1 * bvy) - pt * x1 - (c1 * v4x + s1 * v4y) * x5 - (c1 * v5x + s1 * v5y) * x6 - D * s0
    s2 = bvz - v4z * x5 - v5z * x6 - G * s0
    a11, a12, a21, a22 = E - D, F - D, H - G, I - G
    det = a11 * a22 - a12 * a21
    if det == 0.0:
        return None
    x3, x4 = (s1_ * a22 - a12 * s2) / det, (a11 * s2 - a21 * s1_) / det
    return [x1, s0 - x3 - x4, x3, x4, x5, x6]


def jacobian_from_frames(F: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Column i = (z_i x (p - o_i), z_i), z_i and o_i the axis and origin of joint i+1 (frame i)."""
    Z, R = F[:6, :3, 2], p - F[:6, :3, 3]
    V = np.stack([Z[:, 1] * R[:, 2] - Z[:, 2] * R[:, 1], Z[:, 2] * R[:, 0] - Z[:, 0] * R[:, 2],
                  Z[:, 0] * R[:, 1] - Z[:, 1] * R[:, 0]])
    return np.vstack([V, Z.T])


def rotation_vector(R) -> list[float]:
    """theta u (theta in [0, pi]) of a proper rotation matrix (forward kinematics output; a 3x3 array
    or three rows of floats): as servo.geometry.thetau_from_rotation without its projection to SO(3),
    in plain floats."""
    r = R.tolist() if isinstance(R, np.ndarray) else R
    c = (r[0][0] + r[1][1] + r[2][2] - 1.0) / 2.0
    sx, sy, sz = (r[2][1] - r[1][2]) / 2.0, (r[0][2] - r[2][0]) / 2.0, (r[1][0] - r[0][1]) / 2.0
    s = math.sqrt(sx * sx + sy * sy + sz * sz)
    th = math.atan2(s, c)
    if th < 1e-6:
        return [sx, sy, sz]
    if th < 2.0:
        k = th / s
        return [sx * k, sy * k, sz * k]
    # near pi: the axis from the symmetric part (1 - c) u u^T (its largest diagonal entry's column), its
    # sign from s u
    d = 1.0 - c
    diag0, diag1, diag2 = (r[0][0] - c) / d, (r[1][1] - c) / d, (r[2][2] - c) / d
    k = 0
    if diag1 > diag0:
        k = 1
    if diag2 > (diag1 if k else diag0):
        k = 2
    u0 = ((r[0][k] + r[k][0]) / 2.0 - (c if k == 0 else 0.0)) / d
    u1 = ((r[1][k] + r[k][1]) / 2.0 - (c if k == 1 else 0.0)) / d
    u2 = ((r[2][k] + r[k][2]) / 2.0 - (c if k == 2 else 0.0)) / d
    n = math.sqrt((u0, u1, u2)[k])
    u0, u1, u2 = u0 / n, u1 / n, u2 / n
    if u0 * sx + u1 * sy + u2 * sz < 0:
        u0, u1, u2 = -u0, -u1, -u2
    return [u0 * th, u1 * th, u2 * th]


def forward(m: URModel, q, T_flange_tcp: np.ndarray | None = None) -> np.ndarray:
    """T_base_tcp (T_base_flange when no TCP offset is given)."""
    T = joint_frames(m, q)[-1]
    return T if T_flange_tcp is None else T @ T_flange_tcp


def jacobian(m: URModel, q, T_flange_tcp: np.ndarray | None = None) -> np.ndarray:
    """Geometric Jacobian at the TCP in the base frame: (v, w) = J qd; column i = (z_i x (p - p_i), z_i)."""
    F = joint_frames(m, q)
    p = (F[6] if T_flange_tcp is None else F[6] @ T_flange_tcp)[:3, 3]
    return jacobian_from_frames(F, p)


def _wrap(x: float) -> float:
    return (x + math.pi) % TWO_PI - math.pi


def inverse_all(m: URModel, T_base_flange: np.ndarray, q6_default: float = 0.0) -> list[np.ndarray]:
    """Every joint solution in [-pi, pi) reaching ``T_base_flange`` (up to 8, checked by forward kinematics).

    At a wrist singularity (sin q5 = 0) q6 is free: ``q6_default`` is used."""
    T = np.asarray(T_base_flange, dtype=float)
    d1, a2, a3, d4, d5, d6 = m.d1, m.a2, m.a3, m.d4, m.d5, m.d6
    p05 = T[:3, 3] - d6 * T[:3, 2]  # the wrist centre (origin of frame 5)
    r = math.hypot(p05[0], p05[1])
    if r < abs(d4) or r < 1e-12:
        return []
    phi1 = math.atan2(p05[1], p05[0])
    phi2 = math.acos(max(-1.0, min(1.0, d4 / r)))
    out: list[np.ndarray] = []
    for q1 in (phi1 + phi2 + math.pi / 2, phi1 - phi2 + math.pi / 2):
        s1, c1 = math.sin(q1), math.cos(q1)
        c5 = (T[0, 3] * s1 - T[1, 3] * c1 - d4) / d6
        if abs(c5) > 1.0 + 1e-9:
            continue
        for q5 in (math.acos(max(-1.0, min(1.0, c5))), -math.acos(max(-1.0, min(1.0, c5)))):
            s5 = math.sin(q5)
            if abs(s5) < 1e-9:
                q6 = q6_default
            else:
                sg = 1.0 if s5 > 0 else -1.0
                q6 = math.atan2(-sg * (T[0, 1] * s1 - T[1, 1] * c1), sg * (T[0, 0] * s1 - T[1, 0] * c1))
            T01 = _dh(q1, d1, 0.0, ALPHA[0])
            T45 = _dh(q5, d5, 0.0, ALPHA[4])
            T56 = _dh(q6, d6, 0.0, ALPHA[5])
            T14 = np.linalg.inv(T01) @ T @ np.linalg.inv(T45 @ T56)
            # planar 3R: frame 3's origin, seen from frame 1
            p13 = T14 @ np.array([0.0, -d4, 0.0, 1.0]) - np.array([0.0, 0.0, 0.0, 1.0])
            n13 = float(np.linalg.norm(p13[:3]))
            c3 = (n13 ** 2 - a2 ** 2 - a3 ** 2) / (2 * a2 * a3)
            if abs(c3) > 1.0 + 1e-9 or n13 < 1e-12:
                continue
            for q3 in (math.acos(max(-1.0, min(1.0, c3))), -math.acos(max(-1.0, min(1.0, c3)))):
                q2 = -math.atan2(p13[1], -p13[0]) + math.asin(max(-1.0, min(1.0, a3 * math.sin(q3) / n13)))
                T12 = _dh(q2, 0.0, a2, ALPHA[1])
                T23 = _dh(q3, 0.0, a3, ALPHA[2])
                T34 = np.linalg.inv(T12 @ T23) @ T14
                q4 = math.atan2(T34[1, 0], T34[0, 0])
                q = np.array([_wrap(x) for x in (q1, q2, q3, q4, q5, q6)])
                Tq = forward(m, q)
                if np.abs(Tq[:3, 3] - T[:3, 3]).max() < 1e-6 and np.abs(Tq[:3, :3] - T[:3, :3]).max() < 1e-6:
                    out.append(q)
    return out


def inverse_nearest(m: URModel, T_base_flange: np.ndarray, q_near) -> np.ndarray | None:
    """The solution nearest ``q_near`` (each joint shifted by whole turns towards it, within the joint
    limits), or None when the pose is out of reach."""
    q_near = np.asarray(q_near, dtype=float)
    best, best_d = None, math.inf
    lim = np.array(m.joint_limit)
    for q in inverse_all(m, T_base_flange, q6_default=float(q_near[5])):
        q = q + TWO_PI * np.round((q_near - q) / TWO_PI)  # nearest whole-turn copy of each joint
        q = np.where(q > lim, q - TWO_PI, np.where(q < -lim, q + TWO_PI, q))
        if np.any(np.abs(q) > lim):
            continue
        dist = float(np.sum((q - q_near) ** 2))
        if dist < best_d:
            best, best_d = q, dist
    return best


def within_joint_limits(m: URModel, q) -> bool:
    q = np.asarray(q, dtype=float)
    return q.shape == (6,) and bool(np.all(np.isfinite(q))) and bool(np.all(np.abs(q) <= np.array(m.joint_limit)))


def singularity_measure(J: np.ndarray) -> float:
    """The smallest singular value of the Jacobian's (m/rad, rad/rad) blocks: 0 at a singularity."""
    return float(np.linalg.svd(J, compute_uv=False)[-1])
