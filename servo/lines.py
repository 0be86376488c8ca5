"""3D lines in binormalized Plücker coordinates (Andreff, Espiau & Horaud [AEH01], section 2).

A 3D line L through a point P with unit direction u (camera frame):

- normalised Plücker coordinates (u, h), h = P x u (eq. 9), u.h = 0 (eq. 7);
- binormalized Plücker coordinates (u, h_bar, h): h_bar = h / |h| the unit normal of the
  interpretation plane (= the image line in normalised coordinates, eq. 16), h = |h| the distance of
  the line to the optical centre (its "depth", Prop. 1).

Velocity convention (README): the camera twist (v, w), the camera frame's own velocity expressed in
the camera frame. A fixed line then moves in the camera frame as

    u_dot     = u x w                       (paper eq. 20: u_dot = Omega x u)
    h_vec_dot = -w x h_vec + u x v          (paper eq. 21: h_dot = Omega x h + V x u)

so the paper's screw (V, Omega) is **minus** our camera twist: (V, Omega) = -(v, w). The
interaction matrix of eq. (30) in our convention is therefore minus the printed one
(:func:`interaction_matrix`, checked against finite differences of projected lines in
tests/test_lines.py).

A line through the optical centre (h = 0) has no image line: :func:`binormalized` returns a
:class:`LineState` with ``degenerate=True`` and finite placeholder values, never NaN.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from servocell.servo.geometry import skew

DEGENERATE_H = 1e-9  # |h| (m) under which a line is taken to pass through the optical centre


@dataclass(frozen=True)
class LineState:
    """Binormalized Plücker coordinates (u, h_bar) and depth h of one line (camera frame)."""

    u: np.ndarray  # unit direction
    h_bar: np.ndarray  # unit normal of the interpretation plane, u . h_bar = 0
    h: float  # distance from the optical centre (m), >= 0
    degenerate: bool = False  # the line passes (numerically) through the optical centre

    @property
    def plucker(self) -> tuple[np.ndarray, np.ndarray]:
        """Normalised Plücker coordinates (u, h_vec = h h_bar)."""
        return self.u.copy(), self.h * self.h_bar

    @property
    def closest_point(self) -> np.ndarray:
        """Remark 2: the point of the line nearest the optical centre, H = h u x h_bar."""
        return self.h * np.cross(self.u, self.h_bar)


def plucker_from_point_direction(P: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalised Plücker coordinates (u, h) of the line P + s d: u = d/|d|, h = P x u (eq. 9)."""
    d = np.asarray(d, float).reshape(3)
    nd = float(np.linalg.norm(d))
    if not np.isfinite(nd) or nd == 0.0:
        raise ValueError(f"plucker_from_point_direction: bad direction {d}")
    u = d / nd
    return u, np.cross(np.asarray(P, float).reshape(3), u)


def plucker_from_points(P: np.ndarray, Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalised Plücker coordinates of the line through P and Q, oriented from P to Q."""
    return plucker_from_point_direction(P, np.asarray(Q, float) - np.asarray(P, float))


def binormalized(u: np.ndarray, h_vec: np.ndarray) -> LineState:
    """(u, h_vec) normalised Plücker -> (u, h_bar, h). h_vec is first made orthogonal to u. A line
    through the optical centre gives ``degenerate=True`` with h = 0 and h_bar an arbitrary unit
    vector orthogonal to u (finite, but not to be used for control)."""
    u = np.asarray(u, float).reshape(3)
    nu = float(np.linalg.norm(u))
    if not np.isfinite(nu) or nu == 0.0:
        raise ValueError(f"binormalized: bad direction {u}")
    u = u / nu
    hv = np.asarray(h_vec, float).reshape(3) / nu
    hv = hv - (hv @ u) * u
    h = float(np.linalg.norm(hv))
    if not np.isfinite(h) or h < DEGENERATE_H:
        a = np.eye(3)[int(np.argmin(np.abs(u)))]
        hb = np.cross(u, a)
        return LineState(u, hb / np.linalg.norm(hb), 0.0, True)
    return LineState(u, hv / h, h, False)


def to_plucker(state: LineState) -> tuple[np.ndarray, np.ndarray]:
    """(u, h_bar, h) -> normalised Plücker (u, h h_bar)."""
    return state.plucker


def line_from_point_direction(P: np.ndarray, d: np.ndarray) -> LineState:
    return binormalized(*plucker_from_point_direction(P, d))


def normal_from_image_line(l_px: np.ndarray, K: np.ndarray) -> np.ndarray | None:
    """Unit normal h_bar (up to sign) of the interpretation plane of the pixel image line
    l = (a, b, c) (a x + b y + c = 0): the normalised-coordinates line is K^T l. None if not finite."""
    l_px = np.asarray(l_px, float).reshape(3)
    if not np.all(np.isfinite(l_px)):
        return None
    n = np.asarray(K, float).T @ l_px
    nn = float(np.linalg.norm(n))
    if nn == 0.0 or not np.isfinite(nn):
        return None
    return n / nn


def image_line_from_normal(h_bar: np.ndarray, K: np.ndarray) -> np.ndarray | None:
    """Pixel line (a, b, c), a^2 + b^2 = 1, of the interpretation plane of normal h_bar: K^-T h_bar."""
    lv = np.linalg.solve(np.asarray(K, float).T, np.asarray(h_bar, float).reshape(3))
    n = float(np.hypot(lv[0], lv[1]))
    if n < 1e-12:
        return None
    return lv / n


def orient_normal(h_bar: np.ndarray, u: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Sign of h_bar made consistent with (u, P on the line): h_bar . (P x u) > 0."""
    h_bar = np.asarray(h_bar, float)
    return h_bar if h_bar @ np.cross(np.asarray(P, float), np.asarray(u, float)) >= 0 else -h_bar


def line_from_image(l_px: np.ndarray, K: np.ndarray, u: np.ndarray, P_dir: np.ndarray,
                    h: float = float("nan")) -> LineState | None:
    """Binormalized coordinates from an image line and a known direction u (e.g. from
    :func:`servo.trihedron.trihedron_orientations`): h_bar is the normal of the image line, oriented
    so that h_bar . (P_dir x u) > 0 where P_dir is the view direction of any point of the line (e.g.
    the junction's). The depth h is unobservable from one image: given or NaN."""
    n = normal_from_image_line(l_px, K)
    if n is None:
        return None
    u = np.asarray(u, float) / np.linalg.norm(u)
    n = n - (n @ u) * u  # enforce u . h_bar = 0 (noise)
    nn = float(np.linalg.norm(n))
    if nn < 1e-9:
        return None
    n = orient_normal(n / nn, u, P_dir)
    return LineState(u, n, float(h), False)


def interaction_matrix(state: LineState) -> np.ndarray:
    """7x6 matrix L with d/dt (h_bar, u, h) = L (v, w) for our camera twist (eq. 30 with the sign of
    the paper's screw flipped, see the module docstring):

        h_bar_dot = (1/h) (u x h_bar) h_bar^T v + [h_bar]x w
        u_dot     =                              [u]x w
        h_dot     = -(u x h_bar)^T v

    Raises ValueError for a degenerate line (h = 0): its image line is undefined."""
    if state.degenerate or not (state.h > 0):
        raise ValueError("interaction_matrix: the line passes through the optical centre (h = 0)")
    u, hb, h = state.u, state.h_bar, state.h
    n = np.cross(u, hb)
    L = np.zeros((7, 6))
    L[0:3, 0:3] = np.outer(n, hb) / h
    L[0:3, 3:6] = skew(hb)
    L[3:6, 3:6] = skew(u)
    L[6, 0:3] = -n
    return L


def interaction_matrix_paper(state: LineState) -> np.ndarray:
    """Eq. (30) as printed, for the paper's screw (V, Omega) = -(v, w): minus :func:`interaction_matrix`."""
    return -interaction_matrix(state)


def transform_line(state: LineState, T_b_a: np.ndarray) -> LineState:
    """The same 3D line expressed in frame b, given its coordinates in frame a and T_b_a."""
    R, t = T_b_a[:3, :3], T_b_a[:3, 3]
    u = R @ state.u
    hv = R @ (state.h * state.h_bar) + np.cross(t, u)  # P_b = R P_a + t: (R P + t) x R u
    return binormalized(u, hv)
