"""Control laws from lines in binormalized Plücker coordinates ([AEH01] sections 3 and 4.2).

Our twist (v, w) is the camera frame's velocity in the camera frame; the paper's screw is
(V, Omega) = -(v, w) (servo/lines.py). With that sign flip the paper's laws read:

    rotation, n lines (43):        w = -mu_u sum_i u_i x u_i*
    translation, general (47):     v = +mu_h sum_i eps_i h_bar_i / h_i      eps_i = (u_i x h_bar_i) . h_bar_i*
    translation, trihedron (49):   v = +mu_h sum_i eps_i h_bar_i            (depth independent)
    single line (39):              w = -mu_u u x u*,  v = +mu_h eps h_bar
    laser depth (53):              v_l = -(mu_l / k) (s - s*) u_l,  k = ds / d(displacement along u_l)

(v_l keeps the paper's form because k is measured with our sign: moving the camera by +d along u_l
moves the spot by k d pixels.) v_l lies along the junction's view line u_l, which is in every
interpretation plane: h_bar_i . u_l = 0, so it does not disturb the line alignment (null space of
V_h, section 4.2).

Activation (section 3.2's remarks): rotation is always on. ``sequential``: translation switched on
(Heaviside, eq. 40) once the orientation error is below ``rotation_done_deg``, depth once the image
line error is also below ``partial_pose_done``. ``simultaneous``: translation ramps in from the
first frame with the smooth transition function sigma (smoothstep over ``ramp_s`` seconds); depth
ramps in the same way once the partial pose is obtained (in both modes "depth control is always
activated after the desired partial pose is obtained", section 4.5).

Every command is finite and saturated (servo.control.saturate_twist); the law stops (zero twist,
STOPPED, a reason) on untrusted lines (invalid orientation, non-finite values, a line through the
optical centre) or when depth control needs the laser spot and it is absent or not trusted.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from servocell.servo.control import Command, LawStatus, saturate_twist
from servocell.servo.params import LineLawParams


# --- the laws as pure functions ----------------------------------------------------------------


def epsilons(u: np.ndarray, h_bar: np.ndarray, h_bar_star: np.ndarray) -> np.ndarray:
    """eps_i = (u_i x h_bar_i) . h_bar_i* (eq. 39)."""
    return np.einsum("ij,ij->i", np.cross(np.atleast_2d(u), np.atleast_2d(h_bar)), np.atleast_2d(h_bar_star))


def rotation_control(u: np.ndarray, u_star: np.ndarray, mu_u: float) -> np.ndarray:
    """Eq. (43): w = -mu_u sum u_i x u_i* (our sign)."""
    return -mu_u * np.cross(np.atleast_2d(u), np.atleast_2d(u_star)).sum(axis=0)


def translation_control_general(u, h_bar, h_bar_star, mu_h: float, h_hat) -> np.ndarray:
    """Eq. (47): v = mu_h sum eps_i h_bar_i / h_i, with h_i estimates (> 0)."""
    e = epsilons(u, h_bar, h_bar_star)
    h_hat = np.broadcast_to(np.asarray(h_hat, float), e.shape)
    return mu_h * ((e / h_hat)[:, None] * np.atleast_2d(h_bar)).sum(axis=0)


def translation_control_trihedron(u, h_bar, h_bar_star, mu_h: float) -> np.ndarray:
    """Eq. (49): v = mu_h sum eps_i h_bar_i (orthogonal trihedron, no depth)."""
    e = epsilons(u, h_bar, h_bar_star)
    return mu_h * (e[:, None] * np.atleast_2d(h_bar)).sum(axis=0)


def single_line_control(u, h_bar, u_star, h_bar_star, mu_u: float, mu_h: float,
                        translation_weight: float = 1.0) -> np.ndarray:
    """Eq. (39)/(40) for one line: (v, w) with the translation weighted by s(t - T_Omega)."""
    w = rotation_control(u, u_star, mu_u)
    v = translation_weight * translation_control_trihedron(u, h_bar, h_bar_star, mu_h)
    return np.concatenate([v, w])


def laser_depth_velocity(s: float, s_star: float, k: float, u_l: np.ndarray, mu_l: float) -> np.ndarray:
    """Eq. (53): v_l = -(mu_l / k) (s - s*) u_l."""
    return -(mu_l / k) * (s - s_star) * np.asarray(u_l, float)


def lyapunov_u(u, u_star) -> float:
    """Theorem 1: L = 1/2 sum |u_i - u_i*|^2."""
    return 0.5 * float(np.sum((np.atleast_2d(u) - np.atleast_2d(u_star)) ** 2))


def lyapunov_h(h_bar, h_bar_star) -> float:
    """Theorems 2-3: L = 1/2 sum |h_bar_i - h_bar_i*|^2."""
    return 0.5 * float(np.sum((np.atleast_2d(h_bar) - np.atleast_2d(h_bar_star)) ** 2))


def orientation_error_deg(u, u_star) -> float:
    """Sum over lines of the angle between u_i and u_i*."""
    c = np.clip(np.einsum("ij,ij->i", np.atleast_2d(u), np.atleast_2d(u_star)), -1.0, 1.0)
    return float(np.degrees(np.arccos(c)).sum())


def image_line_error(h_bar, h_bar_star) -> float:
    """Sum over lines of |h_bar_i - h_bar_i*|."""
    return float(np.linalg.norm(np.atleast_2d(h_bar) - np.atleast_2d(h_bar_star), axis=1).sum())


def smooth_transition(x: float) -> float:
    """sigma(x): 0 for x <= 0, 1 for x >= 1, smoothstep 3x^2 - 2x^3 in between (C1)."""
    if not np.isfinite(x) or x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    return float(x * x * (3.0 - 2.0 * x))


# --- the stateful law -------------------------------------------------------------------------


@dataclass
class LineFeatures:
    """What the tracker and servo.trihedron give each frame (camera frame, normalised geometry)."""

    u: np.ndarray  # (n, 3) unit directions
    h_bar: np.ndarray  # (n, 3) unit interpretation-plane normals consistent with u
    u_l: np.ndarray | None = None  # (3,) view line of the junction (needed for depth control)
    valid: bool = True
    reason: str = ""
    laser_s: float | None = None  # spot position along the epipolar line (px); None: absent
    laser_confidence: float = 0.0


# the law's parameters are servo.params.LineLawParams (one definition, with the defaults); the
# older name stays for its callers
LineLawConfig = LineLawParams


@dataclass
class LineServo:
    """The line law of [AEH01] with its activation logic. ``step(features, t_ns)`` -> Command.
    ``config``: servo.params.LineLawParams (with the measured laser_k when use_laser)."""

    u_star: np.ndarray
    h_bar_star: np.ndarray
    s_star: float | None = None
    config: LineLawParams = field(default_factory=LineLawParams)
    # "fast": the per-line 3-vectors in plain floats; "reference": numpy, the code path before issue 18
    impl: str = "fast"

    def __post_init__(self) -> None:
        if self.impl not in ("fast", "reference"):
            raise ValueError(f"LineServo: impl must be 'fast' or 'reference', got {self.impl!r}")
        self.u_star = np.asarray(self.u_star, float).reshape(-1, 3)
        self.h_bar_star = np.asarray(self.h_bar_star, float).reshape(-1, 3)
        if self.config.use_laser and (self.s_star is None or not np.isfinite(self.s_star)):
            raise ValueError("LineServo: use_laser needs the desired spot position s_star")
        if self.config.use_laser and self.config.laser_k is None:
            raise ValueError("LineServo: use_laser needs laser_k, the measured px per m along the view line "
                             "(LineLawParams.laser_k)")
        self._us, self._hs = self.u_star.tolist(), self.h_bar_star.tolist()
        self.reset()

    def reset(self) -> None:
        self._t0: int | None = None
        self._t_translation: int | None = None
        self._t_depth: int | None = None
        self._window: list[np.ndarray] = []
        self.phase = "rotation"
        self._dropout = 0  # consecutive depth-phase frames without a trusted spot
        self._depth_v = np.zeros(3)  # the last depth term (held through a dropout)
        self._depth_seen = False  # a trusted spot seen under depth control (only then is a dropout held)
        self._t_spot = 0  # time of the last trusted spot under depth control (ns)

    def _weights(self, t_ns: int, e_u: float, e_h: float) -> tuple[float, float]:
        c = self.config
        if self._t0 is None:
            self._t0 = t_ns
        if c.activation == "simultaneous" and self._t_translation is None:
            self._t_translation = self._t0
        if c.activation == "sequential" and self._t_translation is None and e_u < c.rotation_done_deg:
            self._t_translation = t_ns
        if (c.use_laser and self._t_depth is None and self._t_translation is not None
                and e_u < c.rotation_done_deg and e_h < c.partial_pose_done):
            self._t_depth = t_ns

        def w(t_on):
            if t_on is None:
                return 0.0
            if c.activation == "sequential":
                return 1.0  # Heaviside (eq. 40)
            return smooth_transition((t_ns - t_on) * 1e-9 / c.ramp_s)

        wt, wd = w(self._t_translation), w(self._t_depth)
        self.phase = "depth" if self._t_depth is not None else ("translation" if self._t_translation is not None else "rotation")
        return wt, wd

    def _laser_dropout(self, f: LineFeatures, t_ns: int, e_u: float, e_h: float) -> Command | None:
        """A depth-phase frame without a trusted spot. A short dropout (an occluded or rejected spot)
        holds the last depth term (the spot moves slowly); a longer one, or one before any trusted
        spot, stops the law (depth uncontrolled): the stop Command, else None."""
        c = self.config
        self._dropout += 1
        gap_s = (int(t_ns) - self._t_spot) * 1e-9 if self._depth_seen else float("inf")
        if not self._depth_seen or self._dropout > c.max_laser_dropout_frames or gap_s > c.max_laser_dropout_s:
            why = "absent" if f.laser_s is None else f"confidence {f.laser_confidence:.2f}"
            return Command.stop(f"laser spot not trusted ({why}) for {self._dropout} frames while depth control "
                                "is active", orientation_error_deg=e_u, image_error=e_h)
        return None

    def step(self, f: LineFeatures, t_ns: int) -> Command:
        c = self.config
        if self.impl == "fast":
            return self._step_floats(f, t_ns)
        if not f.valid:
            return Command.stop(f"lines not trusted: {f.reason}")
        u = np.asarray(f.u, float).reshape(-1, 3)
        hb = np.asarray(f.h_bar, float).reshape(-1, 3)
        if u.shape != self.u_star.shape or hb.shape != self.h_bar_star.shape:
            return Command.stop(f"expected {len(self.u_star)} lines, got {len(u)}")
        if not (np.all(np.isfinite(u)) and np.all(np.isfinite(hb))):
            return Command.stop("non-finite line coordinates")
        e_u = orientation_error_deg(u, self.u_star)
        e_h = image_line_error(hb, self.h_bar_star)
        wt, wd = self._weights(int(t_ns), e_u, e_h)
        w = rotation_control(u, self.u_star, c.mu_u)
        if c.translation_law == "trihedron":
            v = translation_control_trihedron(u, hb, self.h_bar_star, c.mu_h)
        else:
            v = translation_control_general(u, hb, self.h_bar_star, c.mu_h, c.h_hat)
        v = wt * v
        e_s = float("nan")
        laser_ok = f.laser_s is not None and np.isfinite(f.laser_s) and f.laser_confidence >= c.min_laser_confidence
        if c.use_laser:
            if laser_ok:
                e_s = float(f.laser_s - self.s_star)
            if self._t_depth is not None:
                if not laser_ok:
                    stop = self._laser_dropout(f, t_ns, e_u, e_h)
                    if stop is not None:
                        return stop
                    v = v + self._depth_v
                else:
                    self._dropout = 0
                    if f.u_l is None or not np.all(np.isfinite(f.u_l)):
                        return Command.stop("no junction view line for depth control")
                    self._depth_seen = True
                    self._t_spot = int(t_ns)
                    self._depth_v = wd * laser_depth_velocity(f.laser_s, self.s_star, c.laser_k, f.u_l, c.mu_l)
                    v = v + self._depth_v
        twist = np.concatenate([v, w])
        if not np.all(np.isfinite(twist)):
            return Command.stop("non-finite command")
        twist = saturate_twist(twist, c.max_linear_speed, c.max_angular_speed)
        # convergence: errors averaged over the last frames (h_bar differences as vectors)
        err = np.concatenate([(hb - self.h_bar_star).ravel(), [e_u, e_s if c.use_laser else 0.0]])
        self._window.append(err)
        if len(self._window) > c.converged_frames:
            self._window.pop(0)
        converged = False
        if len(self._window) == c.converged_frames and np.all(np.isfinite(np.array(self._window))):
            m = np.mean(self._window, axis=0)
            n = len(self.h_bar_star)
            img = float(np.linalg.norm(m[:3 * n].reshape(n, 3), axis=1).sum())
            converged = (m[-2] < c.converged_orientation_deg and img < c.converged_image
                         and (not c.use_laser or (self._t_depth is not None and abs(m[-1]) < c.converged_laser_px)))
        info = dict(orientation_error_deg=e_u, image_error=e_h, laser_error_px=e_s, phase=self.phase,
                    laser_dropout_frames=self._dropout,
                    translation_weight=wt, depth_weight=wd, lyapunov_u=lyapunov_u(u, self.u_star),
                    lyapunov_h=lyapunov_h(hb, self.h_bar_star))
        status = LawStatus.CONVERGED if converged else LawStatus.RUNNING
        return Command(twist, status, error=err, info=info)

    def _step_floats(self, f: LineFeatures, t_ns: int) -> Command:
        """:meth:`step` with the per-line 3-vectors in plain floats (eqs. (43), (49) / (47), (53)):
        the same checks, activation, saturation, convergence and reasons."""
        c = self.config
        if not f.valid:
            return Command.stop(f"lines not trusted: {f.reason}")
        u = np.asarray(f.u, float).reshape(-1, 3)
        hb = np.asarray(f.h_bar, float).reshape(-1, 3)
        if u.shape != self.u_star.shape or hb.shape != self.h_bar_star.shape:
            return Command.stop(f"expected {len(self.u_star)} lines, got {len(u)}")
        if not (np.isfinite(u).all() and np.isfinite(hb).all()):
            return Command.stop("non-finite line coordinates")
        U, H, Us, Hs = u.tolist(), hb.tolist(), self._us, self._hs
        n = len(U)
        sqrt = math.sqrt
        e_u = e_h = lu = lh = 0.0
        w = [0.0, 0.0, 0.0]
        v = [0.0, 0.0, 0.0]
        general = c.translation_law != "trihedron"
        h_hat = np.broadcast_to(np.asarray(c.h_hat, float), (n,)).tolist() if general else None
        dh = []
        for i in range(n):
            (ux, uy, uz), (hx, hy, hz), (sx, sy, sz), (tx, ty, tz) = U[i], H[i], Us[i], Hs[i]
            e_u += math.degrees(math.acos(min(1.0, max(-1.0, ux * sx + uy * sy + uz * sz))))
            d = (hx - tx, hy - ty, hz - tz)
            dh.extend(d)
            e_h += sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
            lu += (ux - sx) ** 2 + (uy - sy) ** 2 + (uz - sz) ** 2
            lh += d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
            # eq. (43): u_i x u_i*
            w[0] += uy * sz - uz * sy
            w[1] += uz * sx - ux * sz
            w[2] += ux * sy - uy * sx
            # eq. (39): eps_i = (u_i x h_bar_i) . h_bar_i*; eq. (49) / (47): eps_i h_bar_i (/ h_i)
            e = (uy * hz - uz * hy) * tx + (uz * hx - ux * hz) * ty + (ux * hy - uy * hx) * tz
            if general:
                e = e / h_hat[i]
            v[0] += e * hx
            v[1] += e * hy
            v[2] += e * hz
        wt, wd = self._weights(int(t_ns), e_u, e_h)
        w = [-c.mu_u * w[0], -c.mu_u * w[1], -c.mu_u * w[2]]
        v = [wt * (c.mu_h * v[0]), wt * (c.mu_h * v[1]), wt * (c.mu_h * v[2])]
        e_s = float("nan")
        laser_ok = (f.laser_s is not None and math.isfinite(f.laser_s)
                    and f.laser_confidence >= c.min_laser_confidence)
        if c.use_laser:
            if laser_ok:
                e_s = float(f.laser_s - self.s_star)
            if self._t_depth is not None:
                if not laser_ok:
                    stop = self._laser_dropout(f, t_ns, e_u, e_h)
                    if stop is not None:
                        return stop
                else:
                    self._dropout = 0
                    if f.u_l is None or not np.isfinite(f.u_l).all():
                        return Command.stop("no junction view line for depth control")
                    self._depth_seen = True
                    self._t_spot = int(t_ns)
                    g = -(c.mu_l / c.laser_k) * (f.laser_s - self.s_star)  # eq. (53)
                    ul = np.asarray(f.u_l, float).reshape(3).tolist()
                    self._depth_v = np.array([wd * (g * ul[0]), wd * (g * ul[1]), wd * (g * ul[2])])
                dv = self._depth_v.tolist()
                v = [v[0] + dv[0], v[1] + dv[1], v[2] + dv[2]]
        tw = v + w
        if not all(math.isfinite(x) for x in tw):
            return Command.stop("non-finite command")
        # servo.control.saturate_twist
        nv, nw = sqrt(tw[0] ** 2 + tw[1] ** 2 + tw[2] ** 2), sqrt(tw[3] ** 2 + tw[4] ** 2 + tw[5] ** 2)
        scale = min(1.0, c.max_linear_speed / nv if nv > 0 else 1.0,
                    c.max_angular_speed / nw if nw > 0 else 1.0)
        twist = np.array(tw) * scale
        err = np.array(dh + [e_u, e_s if c.use_laser else 0.0])
        self._window.append(err)
        if len(self._window) > c.converged_frames:
            self._window.pop(0)
        converged = False
        if len(self._window) == c.converged_frames:
            m = np.mean(self._window, axis=0)
            if np.isfinite(m).all():  # (the mean of the rows is finite iff they all are)
                img = float(np.linalg.norm(m[:3 * n].reshape(n, 3), axis=1).sum())
                converged = (m[-2] < c.converged_orientation_deg and img < c.converged_image
                             and (not c.use_laser or (self._t_depth is not None
                                                      and abs(m[-1]) < c.converged_laser_px)))
        info = dict(orientation_error_deg=e_u, image_error=e_h, laser_error_px=e_s, phase=self.phase,
                    laser_dropout_frames=self._dropout,
                    translation_weight=wt, depth_weight=wd, lyapunov_u=0.5 * lu, lyapunov_h=0.5 * lh)
        status = LawStatus.CONVERGED if converged else LawStatus.RUNNING
        return Command(twist, status, error=err, info=info)
