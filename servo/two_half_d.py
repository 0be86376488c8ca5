"""2 1/2 D visual servoing from points (Malis & Chaumette [MC00], section 2).

Task function (2):   e = [x - x*, y - y*, log rho, theta u]
  x, y: normalised coordinates of the reference point (coarse intrinsics K_hat),
  rho = Z / Z* of that point (from the displacement estimate, eq. 34),
  theta u: rotation of F relative to F*, i.e. of R^T = R_{F* <- F} with X = R X* + t (ViSP's cdRc).
  With this choice d(theta u)/dt = L_w w with L_w of eq. (4) up to the sign of its theta/2 term
  (see :func:`L_w`; the estimate's R maps F* to F, its transpose is the rotation used here).

Interaction matrix (3):   L = [[ L_v / Z, L_vw ], [ 0, L_w ]]
Control law (9)-(10):     v = -lambda L_hat^-1 e,
  L_hat^-1 = [[ Z*_hat rho L_v^-1, -Z*_hat rho L_v^-1 L_vw ], [ 0, I_3 ]]
  (the rotational block is I because L_w^-1 theta u = theta u, eq. 6), written analytically: with
  L_v = [[-1, 0, x], [0, -1, y], [0, 0, -1]],  L_v^-1 = [[-1, 0, -x], [0, -1, -y], [0, 0, -1]].
"""

from __future__ import annotations

import numpy as np

from servocell.servo.control import Command, ConvergenceCriterion, LawStatus, saturate_twist
from servocell.servo.estimation import Displacement, EstimationError, estimate_displacement
from servocell.servo.geometry import normalise, skew, thetau_from_rotation
from servocell.servo.params import TwoHalfDParams

MIN_POINTS = 8


# --- the matrices of section 2 --------------------------------------------------------------


def L_v(x: float, y: float) -> np.ndarray:
    return np.array([[-1.0, 0.0, x], [0.0, -1.0, y], [0.0, 0.0, -1.0]])


def L_v_inv(x: float, y: float) -> np.ndarray:
    """Analytic inverse of L_v."""
    return np.array([[-1.0, 0.0, -x], [0.0, -1.0, -y], [0.0, 0.0, -1.0]])


def L_vw(x: float, y: float) -> np.ndarray:
    return np.array([[x * y, -(1.0 + x * x), y], [1.0 + y * y, -x * y, -x], [-y, x, 0.0]])


def L_w(thetau: np.ndarray) -> np.ndarray:
    """Eq. (4) for our theta u (that of R^T = R_{F* <- F}, camera twist in F):
    L_w = I + theta/2 [u]x + (1 - sinc(theta) / sinc^2(theta/2)) [u]x^2.

    The paper prints -theta/2 [u]x; that sign belongs to theta u of R_{F <- F*}, whose derivative
    is then -L_w w (ViSP's vpFeatureThetaU cRcd). Checked against finite differences in
    tests/test_two_half_d.py. Properties (5) and (6) hold either way."""
    tu = np.asarray(thetau, dtype=float)
    theta = float(np.linalg.norm(tu))
    if theta < 1e-12:
        return np.eye(3)
    U = skew(tu / theta)
    sinc = np.sinc(theta / np.pi)  # np.sinc(x) = sin(pi x)/(pi x)
    sinc_half = np.sinc(theta / (2 * np.pi))
    return np.eye(3) + theta / 2 * U + (1.0 - sinc / sinc_half ** 2) * U @ U


def interaction_matrix(x: float, y: float, Z: float, thetau: np.ndarray) -> np.ndarray:
    """Eq. (3): L with e_dot = L v for e = [x - x*, y - y*, log rho, theta u]."""
    L = np.zeros((6, 6))
    L[:3, :3] = L_v(x, y) / Z
    L[:3, 3:] = L_vw(x, y)
    L[3:, 3:] = L_w(thetau)
    return L


def interaction_inverse_hat(x: float, y: float, rho: float, z_star_hat: float) -> np.ndarray:
    """Eq. (10), analytic: no numerical inversion, no singularity in the task space."""
    Li = np.zeros((6, 6))
    Zh = z_star_hat * rho
    Lvi = L_v_inv(x, y)
    Li[:3, :3] = Zh * Lvi
    Li[:3, 3:] = -Zh * Lvi @ L_vw(x, y)
    Li[3:, 3:] = np.eye(3)
    return Li


def task_error(m: np.ndarray, m_star: np.ndarray, rho: float, R: np.ndarray) -> np.ndarray:
    """Eq. (2) for one reference point; m, m_star normalised (x, y[, 1]); R with X = R X* + t."""
    return np.concatenate([[m[0] - m_star[0], m[1] - m_star[1], np.log(rho)], thetau_from_rotation(R.T)])


def control_twist(e: np.ndarray, x: float, y: float, rho: float, z_star_hat: float, gain: float) -> np.ndarray:
    """Eq. (9): v = -lambda L_hat^-1 e (camera twist in the camera frame)."""
    return -gain * interaction_inverse_hat(x, y, rho, z_star_hat) @ e


# --- the law, frame after frame ---------------------------------------------------------------


# the law's parameters are servo.params.TwoHalfDParams (one definition, with the defaults); the
# older name stays for its callers
TwoHalfDConfig = TwoHalfDParams


class FeatureSmoother:
    """Exponential average of each mark's image position (weight alpha = 1 / frames for the new
    measurement): the centroid noise is divided by sqrt(2 frames - 1) for a lag of about frames - 1
    frames. With ``frames_near``, alpha goes from 1 / frames (error >= 2 near_px) to 1 / frames_near
    (error <= near_px), linearly in between, the error being the caller's (the mean image error of
    the last frame): more averaging near the goal, where the image hardly moves. A mark not seen is
    forgotten; when seen again it starts from its measurement. frames = 1: no smoothing."""

    def __init__(self, frames: int, frames_near: int | None = None, near_px: float = 2.0):
        for name, v in (("frames", frames), ("frames_near", frames if frames_near is None else frames_near)):
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"FeatureSmoother: {name} must be an integer >= 1, got {v!r}")
        if not (np.isfinite(near_px) and near_px > 0):
            raise ValueError(f"FeatureSmoother: near_px must be a finite number > 0, got {near_px!r}")
        self.alpha_far = 1.0 / frames
        self.alpha_near = 1.0 / (frames if frames_near is None else frames_near)
        self.near_px = float(near_px)
        self.state: np.ndarray | None = None

    def reset(self) -> None:
        self.state = None

    def alpha(self, error_px: float | None) -> float:
        """The weight of the new measurement for an image error (px; None or NaN: far)."""
        if error_px is None or not np.isfinite(error_px):
            return self.alpha_far
        s = float(np.clip(error_px / self.near_px - 1.0, 0.0, 1.0))  # 0 at near_px, 1 at 2 near_px
        return self.alpha_near + s * (self.alpha_far - self.alpha_near)

    def __call__(self, p: np.ndarray, error_px: float | None = None) -> np.ndarray:
        """p: (n, 2) px with NaN rows for marks not seen -> the smoothed positions (NaN rows kept)."""
        if self.state is None or self.state.shape != p.shape:
            self.state = p.copy()
        else:
            s = self.state + self.alpha(error_px) * (p - self.state)
            fresh = ~np.all(np.isfinite(self.state), axis=1)  # just (re-)seen: start from the measurement
            s[fresh] = p[fresh]
            self.state = s
        return self.state.copy()


class TwoHalfDServo:
    """Teach once with the desired image's marks, then call :meth:`step` with each frame's marks.

    ``points`` passed to step: (n, 2) pixels in the same order as the taught marks, NaN rows for
    marks that are not seen this frame. Lost marks are left out of the estimation; below 8 seen
    marks the law stops (zero twist, with the reason). ``config``: servo.params.TwoHalfDParams.
    """

    def __init__(self, desired_points_px: np.ndarray, K_hat: np.ndarray, config: TwoHalfDParams | None = None):
        self.config = config or TwoHalfDParams()
        p_star = np.asarray(desired_points_px, dtype=float)
        if p_star.ndim != 2 or p_star.shape[1] != 2 or p_star.shape[0] < MIN_POINTS:
            raise ValueError(f"teach: need an (n >= {MIN_POINTS}, 2) array of desired marks, got shape {p_star.shape}")
        if not np.all(np.isfinite(p_star)):
            raise ValueError("teach: every desired mark must be seen (finite) in the desired image")
        self.p_star = p_star
        self.K_hat = np.asarray(K_hat, dtype=float)
        self.m_star = normalise(p_star, self.K_hat)
        n = p_star.shape[0]
        if self.config.reference_index is not None:
            if not 0 <= self.config.reference_index < n:
                raise ValueError(f"reference_index {self.config.reference_index} out of range 0..{n - 1}")
            self.reference = int(self.config.reference_index)
        else:
            self.reference = int(np.argmin(np.linalg.norm(p_star - p_star.mean(0), axis=1)))
        self._previous: Displacement | None = None
        self._visible_prev: np.ndarray | None = None
        self._blend_from: np.ndarray | None = None
        self._last_twist: np.ndarray | None = None
        self._blend_left = 0
        self._converged = ConvergenceCriterion(self.config.converged_px, self.config.converged_frames)
        self._smoother = FeatureSmoother(self.config.smoothing_frames, self.config.smoothing_frames_near,
                                         self.config.smoothing_near_px)
        self._image_error: float | None = None  # the last frame's, for the smoother
        self.iteration = 0

    def _choose_reference(self, p: np.ndarray, visible: np.ndarray) -> int | None:
        if self.config.reference == "fixed":
            return self.reference if visible[self.reference] else None
        vis = np.flatnonzero(visible)
        c = p[vis].mean(0)
        return int(vis[np.argmin(np.linalg.norm(p[vis] - c, axis=1))])

    def _unit_twist(self, ref: int, m: np.ndarray, d: "_FullDisplacement") -> tuple[np.ndarray, np.ndarray]:
        """(-L_hat^-1 e, e) for reference point ref: the twist for a unit gain."""
        rho = float(d.rho(ref))
        if not (np.isfinite(rho) and rho > 0):
            raise EstimationError(f"rho of the reference point is {rho}")
        e = task_error(m[ref], self.m_star[ref], rho, d.R)
        return control_twist(e, m[ref, 0], m[ref, 1], rho, self.config.z_star_hat, 1.0), e

    def step(self, points_px: np.ndarray) -> Command:
        """One frame: marks (n, 2) in pixels, NaN rows for unseen marks -> Command."""
        cmd = self._step(points_px)
        if cmd.status is LawStatus.STOPPED:
            self._last_twist = np.zeros(6)  # the arm is told to stop: a later blend starts from rest
            self._converged.reset()
        return cmd

    def _step(self, points_px: np.ndarray) -> Command:
        cfg = self.config
        self.iteration += 1
        p = np.asarray(points_px, dtype=float)
        if p.shape != self.p_star.shape:
            return Command.stop(f"got marks of shape {p.shape}, taught {self.p_star.shape}")
        raw = p
        p = self._smoother(p, self._image_error)
        visible = np.all(np.isfinite(p), axis=1)
        n_vis = int(visible.sum())
        if n_vis < MIN_POINTS:
            return Command.stop(f"only {n_vis} marks seen, need {MIN_POINTS}", visible=visible)
        ref = self._choose_reference(p, visible)
        if ref is None:
            return Command.stop(f"reference point {self.reference} is lost (reference='fixed')", visible=visible)
        # the estimate runs on the seen marks; previous= only if the same marks are seen
        vis_idx = np.flatnonzero(visible)
        prev = self._previous if (self._visible_prev is not None and np.array_equal(self._visible_prev, visible)) else None
        try:
            d = estimate_displacement(p[vis_idx], self.p_star[vis_idx], self.K_hat, cfg.method,
                                      previous=prev, refine=cfg.refine)
        except EstimationError as exc:
            return Command.stop(f"displacement estimation failed: {exc}", visible=visible)
        self._previous, self._visible_prev = d, visible
        # map rho back to all marks
        rho_all = np.full(p.shape[0], np.nan)
        rho_all[vis_idx] = d.rho()
        full = _FullDisplacement(d, rho_all)
        m = normalise(np.where(visible[:, None], p, 0.0), self.K_hat)
        image_error = float(np.mean(np.linalg.norm(p[vis_idx] - self.p_star[vis_idx], axis=1)))
        self._image_error = image_error
        try:
            unit, e = self._unit_twist(ref, m, full)
            gain = cfg.gain(float(np.linalg.norm(e)))
            twist = gain * unit
            # reference switch (rule): the command moves from the last command sent to the new
            # reference point's command linearly over switch_blend_frames frames, so it cannot jump
            # even when the old reference point has just been lost
            if ref != self.reference:
                if self._last_twist is not None and cfg.switch_blend_frames > 0:
                    self._blend_from, self._blend_left = self._last_twist, cfg.switch_blend_frames
                self.reference = ref
            if self._blend_left > 0 and self._blend_from is not None:
                alpha = 1.0 - self._blend_left / (cfg.switch_blend_frames + 1)
                twist = (1.0 - alpha) * self._blend_from + alpha * twist
                self._blend_left -= 1
        except EstimationError as exc:
            return Command.stop(f"bad estimate: {exc}", visible=visible)
        if not np.all(np.isfinite(twist)):
            return Command.stop("non-finite twist", visible=visible)
        twist = saturate_twist(twist, cfg.max_linear_speed, cfg.max_angular_speed)
        self._last_twist = twist
        # convergence on the measured marks, not the averaged ones: the average lags the camera
        converged = self._converged.update(np.where(visible[:, None], raw - self.p_star, np.nan))
        status = LawStatus.CONVERGED if converged else LawStatus.RUNNING
        return Command(twist, status, e, info={
            "reference": ref, "image_error_px": image_error, "gain": gain, "visible": visible,
            "rho": rho_all, "averaged_image_error_px": self._converged.averaged_error, "R": d.R, "t": d.t, "n": d.n, "thetau": thetau_from_rotation(d.R.T),
            "estimator_reference": vis_idx[d.reference] if d.reference is not None else None,
            "disambiguation": d.info.get("disambiguation"),
        })


class _FullDisplacement:
    """A Displacement whose rho is indexed by the taught marks (NaN for unseen ones)."""

    def __init__(self, d: Displacement, rho_all: np.ndarray):
        self.R, self.t, self.n = d.R, d.t, d.n
        self._rho = rho_all

    def rho(self, i: int) -> float:
        return float(self._rho[i])
