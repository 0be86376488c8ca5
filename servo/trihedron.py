"""Line orientations of an orthogonal trihedron from one image ([AEH01] section 4.4).

Inputs: the three image lines (pixels), the junction (their common point) and, for each line, one
pixel on its *visible* half (e.g. the far end of the tracked segment). With u_l the unit view line
of the junction and n_i the unit normal of the i-th interpretation plane (u_l lies in all three):

    v_i = n_i x u_l                     (unit, orthogonal to u_l, n_i signed so that v_i points along
                                         the visible half of edge i in the image)
    u_i = cos(theta_i) u_l + sin(theta_i) v_i,   sin(theta_i) > 0
    h_bar_i = n_i = (u_l x u_i) / |u_l x u_i|    (eq. 55)

Orthogonality u_i . u_j = 0 gives c_i c_j + s_i s_j V_ij = 0 with V_ij = v_i . v_j, i.e. with
x_i = cot(theta_i): x_i x_j = -V_ij, hence

    x_i^2 = -V_(i-1,i) V_(i,i+1) / V_(i-1,i+1)          (indices mod 3)

and cos^2 = x^2 / (1 + x^2). The sign of x_i is the paper's epsilon_i: the same for the three edges
when the faces are opaque; -1 when the edges run from the junction *towards* the camera (a concave
corner seen from inside its octant, like the ship part), +1 for a convex corner. The formula printed
in the paper (cos^2 = V_(i-1,i+1) / (V_(i-1,i) V_(i,i+1) + V_(i-1,i+1))) is the inverse ratio without
the minus sign: it is negative (no solution) for every view of the concave corner; and its
v_i = u_l x h_bar_i has the opposite sign of the one that makes eq. (55) hold
(docs/servo-lines.md, tests/test_lines.py).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from servocell.servo.lines import normal_from_image_line


@dataclass(frozen=True)
class TrihedronOrientation:
    ok: bool
    reason: str
    u: np.ndarray  # (3, 3) unit edge directions (rows), along the visible halves
    h_bar: np.ndarray  # (3, 3) unit interpretation-plane normals, consistent with u (h_bar . (J x u) > 0)
    u_l: np.ndarray  # (3,) unit view line of the junction


def _fail(reason: str) -> TrihedronOrientation:
    z = np.zeros((3, 3))
    return TrihedronOrientation(False, reason, z, z.copy(), np.array([0.0, 0.0, 1.0]))


def junction_from_lines(lines_px: np.ndarray) -> np.ndarray | None:
    """Least-squares common point (pixels) of >= 2 image lines (a, b, c) with a^2 + b^2 = 1; None if
    they are (nearly) parallel."""
    L = np.asarray(lines_px, float).reshape(-1, 3)
    if len(L) < 2 or not np.all(np.isfinite(L)):
        return None
    A, b = L[:, :2], -L[:, 2]
    AtA = A.T @ A
    if np.linalg.cond(AtA) > 1e8:
        return None
    return np.linalg.solve(AtA, A.T @ b)


def trihedron_orientations(lines_px: np.ndarray, junction_px: np.ndarray, visible_px: np.ndarray,
                           K: np.ndarray, concave: bool = True, impl: str = "fast") -> TrihedronOrientation:
    """u_i and h_bar_i of the three edges (see the module docstring). ``visible_px`` (3, 2): a pixel
    on the visible half of each edge. Never raises on bad data: ``ok`` False and a reason.
    ``impl``: "fast" (the 3-vectors in plain floats) or "reference" (numpy, the code path before
    issue 18): the same results to rounding."""
    if impl not in ("fast", "reference"):
        raise ValueError(f"trihedron_orientations: impl must be 'fast' or 'reference', got {impl!r}")
    lines_px = np.asarray(lines_px, float).reshape(3, 3)
    J = np.asarray(junction_px, float).reshape(2)
    Q = np.asarray(visible_px, float).reshape(3, 2)
    if not (np.isfinite(lines_px).all() and np.isfinite(J).all() and np.isfinite(Q).all()):
        return _fail("non-finite image lines or junction")
    if impl == "fast":
        return _orientations_floats(lines_px.tolist(), J.tolist(), Q.tolist(), np.asarray(K, float), concave)
    Ki = np.linalg.inv(K)
    mj = Ki @ np.array([J[0], J[1], 1.0])
    u_l = mj / np.linalg.norm(mj)
    V = np.zeros((3, 3))
    N = np.zeros((3, 3))
    for i in range(3):
        n = normal_from_image_line(lines_px[i], K)
        if n is None:
            return _fail(f"line {i} undefined")
        n = n - (n @ u_l) * u_l  # the junction lies on the line (up to noise)
        nn = np.linalg.norm(n)
        if nn < 1e-9:
            return _fail(f"line {i} degenerate")
        n /= nn
        v = np.cross(n, u_l)
        mq = Ki @ np.array([Q[i, 0], Q[i, 1], 1.0])
        dm = mq / mq[2] - mj / mj[2]
        if np.linalg.norm(dm) < 1e-9:
            return _fail(f"visible point of line {i} is on the junction")
        if v @ dm < 0:
            n, v = -n, -v
        N[i], V[i] = n, v
    G = V @ V.T
    x = np.zeros(3)
    eps = 1.0 if not concave else -1.0
    for i in range(3):
        a, b = (i - 1) % 3, (i + 1) % 3
        if abs(G[a, b]) < 1e-12:
            return _fail("two image edges at right angles in the view-line frame (degenerate view)")
        r = -G[a, i] * G[i, b] / G[a, b]
        if not (r > 0):
            return _fail("no orthogonal trihedron fits these image lines (negative radicand)")
        x[i] = np.sqrt(r)
    x[0] *= eps
    x[1] = -G[0, 1] / x[0]
    x[2] = -G[0, 2] / x[0]
    if not (np.sign(x[1]) == np.sign(x[0]) == np.sign(x[2])):
        return _fail("the edges do not all point the same way along the view line (not an opaque corner view)")
    s = 1.0 / np.sqrt(1.0 + x ** 2)
    c = x * s
    U = c[:, None] * u_l[None] + s[:, None] * V
    U /= np.linalg.norm(U, axis=1, keepdims=True)
    return TrihedronOrientation(True, "", U, N, u_l)


def _inv3(M: list) -> list:
    """Inverse of a 3x3 matrix (nested lists) by its adjugate (np.linalg.inv's error if singular)."""
    (a, b, c), (d, e, f), (g, h, i) = M
    A, B, C = e * i - f * h, f * g - d * i, d * h - e * g
    det = a * A + b * B + c * C
    if det == 0.0 or not math.isfinite(det):
        return np.linalg.inv(np.array(M)).tolist()
    return [[A / det, (c * h - b * i) / det, (b * f - c * e) / det],
            [B / det, (a * i - c * g) / det, (c * d - a * f) / det],
            [C / det, (b * g - a * h) / det, (a * e - b * d) / det]]


def _orientations_floats(lines: list, J: list, Q: list, K: np.ndarray, concave: bool) -> TrihedronOrientation:
    """:func:`trihedron_orientations` (finite inputs) with the 3-vectors as plain floats: the same
    steps, checks and reasons."""
    sqrt = math.sqrt
    Kt = K.T.tolist()
    Ki = _inv3(K.tolist())

    def mul(M, x, y, z):
        return (M[0][0] * x + M[0][1] * y + M[0][2] * z, M[1][0] * x + M[1][1] * y + M[1][2] * z,
                M[2][0] * x + M[2][1] * y + M[2][2] * z)

    mj = mul(Ki, J[0], J[1], 1.0)
    r = sqrt(mj[0] ** 2 + mj[1] ** 2 + mj[2] ** 2)
    ul = (mj[0] / r, mj[1] / r, mj[2] / r)
    V, N = [], []
    for i in range(3):
        n = mul(Kt, *lines[i])  # servo.lines.normal_from_image_line
        nn = sqrt(n[0] ** 2 + n[1] ** 2 + n[2] ** 2)
        if nn == 0.0 or not math.isfinite(nn):
            return _fail(f"line {i} undefined")
        n = (n[0] / nn, n[1] / nn, n[2] / nn)
        a = n[0] * ul[0] + n[1] * ul[1] + n[2] * ul[2]  # the junction lies on the line (up to noise)
        n = (n[0] - a * ul[0], n[1] - a * ul[1], n[2] - a * ul[2])
        nn = sqrt(n[0] ** 2 + n[1] ** 2 + n[2] ** 2)
        if nn < 1e-9:
            return _fail(f"line {i} degenerate")
        n = (n[0] / nn, n[1] / nn, n[2] / nn)
        v = (n[1] * ul[2] - n[2] * ul[1], n[2] * ul[0] - n[0] * ul[2], n[0] * ul[1] - n[1] * ul[0])
        mq = mul(Ki, Q[i][0], Q[i][1], 1.0)
        dm = (mq[0] / mq[2] - mj[0] / mj[2], mq[1] / mq[2] - mj[1] / mj[2], mq[2] / mq[2] - mj[2] / mj[2])
        if sqrt(dm[0] ** 2 + dm[1] ** 2 + dm[2] ** 2) < 1e-9:
            return _fail(f"visible point of line {i} is on the junction")
        if v[0] * dm[0] + v[1] * dm[1] + v[2] * dm[2] < 0:
            n, v = (-n[0], -n[1], -n[2]), (-v[0], -v[1], -v[2])
        N.append(n)
        V.append(v)
    G = [[V[i][0] * V[j][0] + V[i][1] * V[j][1] + V[i][2] * V[j][2] for j in range(3)] for i in range(3)]
    x = [0.0, 0.0, 0.0]
    for i in range(3):
        a, b = (i - 1) % 3, (i + 1) % 3
        if abs(G[a][b]) < 1e-12:
            return _fail("two image edges at right angles in the view-line frame (degenerate view)")
        rad = -G[a][i] * G[i][b] / G[a][b]
        if not (rad > 0):
            return _fail("no orthogonal trihedron fits these image lines (negative radicand)")
        x[i] = sqrt(rad)
    x[0] *= 1.0 if not concave else -1.0
    x[1] = -G[0][1] / x[0]
    x[2] = -G[0][2] / x[0]
    sg = [(xi > 0) - (xi < 0) for xi in x]  # np.sign (x is finite)
    if not (sg[1] == sg[0] == sg[2]):
        return _fail("the edges do not all point the same way along the view line "
                     "(not an opaque corner view)")
    U = []
    for i in range(3):
        s = 1.0 / sqrt(1.0 + x[i] ** 2)
        c = x[i] * s
        u = [c * ul[k] + s * V[i][k] for k in range(3)]
        un = sqrt(u[0] ** 2 + u[1] ** 2 + u[2] ** 2)
        U.append([u[0] / un, u[1] / un, u[2] / un])
    return TrihedronOrientation(True, "", np.array(U), np.array(N), np.array(ul))


def paper_printed_cos2(G: np.ndarray, i: int) -> float:
    """cos^2(theta_i) as printed in section 4.4 (for the comparison in tests and docs)."""
    a, b = (i - 1) % 3, (i + 1) % 3
    return float(G[a, b] / (G[a, i] * G[i, b] + G[a, b]))
