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
                           K: np.ndarray, concave: bool = True) -> TrihedronOrientation:
    """u_i and h_bar_i of the three edges (see the module docstring). ``visible_px`` (3, 2): a pixel
    on the visible half of each edge. Never raises on bad data: ``ok`` False and a reason."""
    lines_px = np.asarray(lines_px, float).reshape(3, 3)
    J = np.asarray(junction_px, float).reshape(2)
    Q = np.asarray(visible_px, float).reshape(3, 2)
    if not (np.all(np.isfinite(lines_px)) and np.all(np.isfinite(J)) and np.all(np.isfinite(Q))):
        return _fail("non-finite image lines or junction")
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


def paper_printed_cos2(G: np.ndarray, i: int) -> float:
    """cos^2(theta_i) as printed in section 4.4 (for the comparison in tests and docs)."""
    a, b = (i - 1) % 3, (i + 1) % 3
    return float(G[a, b] / (G[a, i] * G[i, b] + G[a, b]))
