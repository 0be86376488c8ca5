"""Calibration of the laser pointer's epipolar line ([AEH01] section 4.2, Remark 3).

The laser ray is rigid with the camera, so wherever it hits, the spot lies on one image line: the
image of the ray. "It is straightforward to obtain by recording the image spot position while
moving, whatever the target": the arm moves the camera along its view direction (the spot's depth
changes, so it slides along the line) with small lateral and rotational excursions, the spot is
detected in every frame, and the line is fitted by total least squares with outlier rejection.

Output (a TOML file the cell config points to)::

    [laser_line]
    line = [a, b, c]          # a u + b v + c = 0 in pixels, a^2 + b^2 = 1
    origin_px = [u0, v0]      # s = 0
    direction = [du, dv]      # unit; s grows with the depth of the spot
    s_min_px, s_max_px, rms_px, inliers, spots

A calibration is refused (CalibrationRefused, with the reasons) when the spots cover too short a
range of s, too few are inliers, or the residual is too large.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from servocell.calibration.errors import CalibrationRefused
from servocell.calibration.motion import recover
from servocell.drivers.files import write_atomic
from servocell.drivers.interfaces import Arm, Camera, Laser

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


@dataclass(frozen=True)
class LaserLine:
    line: tuple[float, float, float]  # a u + b v + c = 0, a^2 + b^2 = 1
    origin_px: tuple[float, float]
    direction: tuple[float, float]

    def s(self, p: np.ndarray) -> np.ndarray:
        """Signed position along the line of pixel points p (n, 2) (of their projections)."""
        return (np.asarray(p, float).reshape(-1, 2) - self.origin_px) @ np.asarray(self.direction)

    def distance(self, p: np.ndarray) -> np.ndarray:
        """Signed distance (px) of points p (n, 2) to the line."""
        a, b, c = self.line
        p = np.asarray(p, float).reshape(-1, 2)
        return p @ np.array([a, b]) + c


@dataclass(frozen=True)
class LineFit:
    laser_line: LaserLine
    residuals_px: np.ndarray  # signed distances of all spots
    inliers: np.ndarray  # bool mask
    rms_px: float  # over the inliers
    s_range_px: tuple[float, float]


@dataclass(frozen=True)
class FitLimits:
    min_spots: int = 10
    min_inlier_fraction: float = 0.7
    min_s_range_px: float = 30.0  # shorter ranges extrapolate badly across the image
    max_rms_px: float = 0.5


def _tls(p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Total least squares line through points: (centroid, unit direction)."""
    c = p.mean(axis=0)
    _, _, Vt = np.linalg.svd(p - c, full_matrices=False)
    return c, Vt[0]


def fit_laser_line(spots_px: np.ndarray, increasing_depth: np.ndarray | None = None,
                   limits: FitLimits | None = None, rng: np.random.Generator | None = None) -> LineFit:
    """Robust fit: RANSAC on point pairs for a first inlier set, then total least squares iterated
    with a 3.5-sigma (MAD) rejection. ``increasing_depth``: for each spot, a value that grows with
    its depth (e.g. the commanded camera retreat); orients the direction so that s grows with depth.
    Raises CalibrationRefused when the data cannot support a calibration."""
    limits = limits or FitLimits()
    p = np.asarray(spots_px, dtype=float).reshape(-1, 2)
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p) < limits.min_spots:
        raise CalibrationRefused(f"only {len(p)} spots (need {limits.min_spots}): is the laser on and the spot in view?")
    rng = rng or np.random.default_rng(0)
    # RANSAC: the pair whose line has the most points within 1.5 px
    best = None
    for _ in range(200):
        i, j = rng.choice(len(p), 2, replace=False)
        d = p[j] - p[i]
        L = math.hypot(*d)
        if L < 1e-6:
            continue
        n = np.array([-d[1], d[0]]) / L
        inl = np.abs((p - p[i]) @ n) < 1.5
        if best is None or inl.sum() > best.sum():
            best = inl
    inl = best if best is not None and best.sum() >= 2 else np.ones(len(p), bool)
    for _ in range(10):
        c, d = _tls(p[inl])
        n = np.array([-d[1], d[0]])
        r = (p - c) @ n
        sigma = max(1.4826 * float(np.median(np.abs(r[inl]))), 0.02)
        new = np.abs(r) < 3.5 * sigma
        if new.sum() < 2 or np.array_equal(new, inl):
            break
        inl = new
    c, d = _tls(p[inl])
    # final fit on the means of 1 px bins along the line: the spots bunch up where s changes slowly
    # (far away: s ~ 1 / depth), and equal weight per bin keeps that end from steering the direction
    s_in = (p[inl] - c) @ d
    bins = np.floor(s_in - s_in.min()).astype(int)
    counts = np.bincount(bins)
    keep = counts > 0
    means = np.stack([np.bincount(bins, weights=p[inl][:, k])[keep] / counts[keep] for k in range(2)], axis=1)
    if len(means) >= 3:
        c, d = _tls(means)
    if increasing_depth is not None:
        k = np.asarray(increasing_depth, float)[np.all(np.isfinite(np.asarray(spots_px, float).reshape(-1, 2)), axis=1)]
        if np.corrcoef(((p - c) @ d)[inl], k[inl])[0, 1] < 0:
            d = -d
    n = np.array([-d[1], d[0]])
    line = (float(n[0]), float(n[1]), float(-n @ c))
    r = (p - c) @ n
    s = (p - c) @ d
    rms = float(np.sqrt(np.mean(r[inl] ** 2)))
    fit = LineFit(LaserLine(line, (float(c[0]), float(c[1])), (float(d[0]), float(d[1]))), r, inl, rms,
                  (float(s[inl].min()), float(s[inl].max())))
    problems = []
    if inl.mean() < limits.min_inlier_fraction:
        problems.append(f"only {inl.sum()} of {len(p)} spots are inliers ({inl.mean():.0%}, need "
                        f"{limits.min_inlier_fraction:.0%}): reflections or a second bright spot?")
    span = fit.s_range_px[1] - fit.s_range_px[0]
    if span < limits.min_s_range_px:
        problems.append(f"the spots cover {span:.1f} px along the line (need {limits.min_s_range_px:.0f}): "
                        "move over a larger range of depths")
    if rms > limits.max_rms_px:
        problems.append(f"residual {rms:.2f} px rms (max {limits.max_rms_px}): the spot detection is unreliable")
    if problems:
        raise CalibrationRefused("; ".join(problems))
    return fit


def detect_spot(image: np.ndarray, min_contrast: float = 40.0, window: int = 7) -> tuple[np.ndarray, float] | None:
    """The brightest small spot, sub-pixel: a Gaussian on a tilted-plane background fitted by
    Gauss-Newton to the window around the brightest pixel (saturated pixels left out), started from
    the intensity-weighted centroid. The plane absorbs a face edge under the spot, which biases a
    plain centroid. Returns (pixel, contrast) or None when there is no spot of that contrast."""
    import cv2

    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    blur = cv2.GaussianBlur(gray, (3, 3), 0)
    _, _, _, (x, y) = cv2.minMaxLoc(blur)
    h, w = gray.shape
    x0, x1, y0, y1 = max(x - window, 0), min(x + window + 1, w), max(y - window, 0), min(y + window + 1, h)
    win = gray[y0:y1, x0:x1].astype(float)
    bg = float(np.median(np.concatenate([win[0], win[-1], win[:, 0], win[:, -1]])))
    contrast = float(win.max()) - bg
    if contrast < min_contrast:
        return None
    ys, xs = np.mgrid[y0:y1, x0:x1].astype(float)
    wgt = np.clip(win - bg - 0.5 * contrast, 0.0, None)
    cx, cy = (wgt * xs).sum() / wgt.sum(), (wgt * ys).sum() / wgt.sum()
    use = win < 254.5  # saturated pixels carry no position information
    X, Y, I = xs[use] - cx, ys[use] - cy, win[use]
    if I.size < 12:
        return np.array([cx, cy]), contrast
    # params: amplitude, dx, dy, sigma, b0, bx, by
    prm = np.array([contrast, 0.0, 0.0, 1.5, bg, 0.0, 0.0])
    for _ in range(8):
        A, dx, dy, sg, b0, bx, by = prm
        r2 = (X - dx) ** 2 + (Y - dy) ** 2
        g = np.exp(-r2 / (2 * sg * sg))
        model = A * g + b0 + bx * X + by * Y
        J = np.stack([g, A * g * (X - dx) / sg ** 2, A * g * (Y - dy) / sg ** 2, A * g * r2 / sg ** 3,
                      np.ones_like(X), X, Y], axis=1)
        step, *_ = np.linalg.lstsq(J, I - model, rcond=None)
        prm = prm + step
        if not np.all(np.isfinite(prm)) or prm[3] <= 0.3 or abs(prm[1]) > window or abs(prm[2]) > window:
            return np.array([cx, cy]), contrast  # the fit wandered off: keep the centroid
        if np.abs(step[1:3]).max() < 1e-4:
            break
    return np.array([cx + prm[1], cy + prm[2]]), contrast


@dataclass
class Excursion:
    """One leg of the calibration motion: a camera twist held for a duration."""

    twist: np.ndarray
    seconds: float
    retreat_rate: float  # d(depth)/dt sign indicator for orienting s (+1 moving away from the target)


def default_plan(approach_m: float = 0.35, retreat_m: float = 0.3, speed: float = 0.05, lateral_m: float = 0.02,
                 tilt_deg: float = 3.0) -> list[Excursion]:
    """Towards the target by ``approach_m``, back past the start by ``retreat_m``, and back to the
    start, along the camera's view direction, each leg with a small lateral / rotational excursion
    (the spot stays on the line whatever the motion; the excursions spread the data). The range of
    s grows with the baseline of the laser and the range of 1 / depth covered: go near."""
    legs = []
    for k, (dist, direction) in enumerate(((approach_m, +1.0), (approach_m + retreat_m, -1.0), (retreat_m, +1.0))):
        if dist <= 0:
            continue
        t_leg = dist / speed
        side = 1.0 if k % 2 == 0 else -1.0
        legs.append(Excursion(np.array([side * lateral_m / t_leg, 0.0, direction * speed,
                                        0.0, side * math.radians(tilt_deg) / t_leg, 0.0]), t_leg, -direction))
    return legs


def _refused_motion(mover: Arm, log, recoveries: list) -> None:
    """The arm refused a command: recover a communication fault (calibration.motion.recover) while
    ``recoveries[0]`` > 0, else refuse."""
    if recoveries[0] > 0 and recover(mover, log):
        recoveries[0] -= 1
    else:
        st = mover.state()
        raise CalibrationRefused(f"the arm refused motion: {st.status.value} {st.reason}".rstrip())


def collect_spots(mover: Arm, camera: Camera, laser: Laser, plan: list[Excursion], spot_noise_px: float = 0.0,
                  rng: np.random.Generator | None = None, progress=None, log=None) -> tuple[np.ndarray, np.ndarray]:
    """Run the plan: laser on, stream each leg's camera twist with ``mover.speed_camera`` (an Arm; in
    simulation the world's arm, whose camera is the world's) while reading
    frames, detect the spot in each (an arm refusing motion: see calibration.motion.recover; ``log``
    says so). Returns (spots (n, 2) with NaN rows where no spot, retreat (n,):
    the accumulated retreat, which grows with the depth). The laser is switched off and the motion
    stopped at the end, whatever happens."""
    rng = rng or np.random.default_rng(0)
    recoveries = [2]
    spots, retreat = [], []
    acc = 0.0
    total = sum(leg.seconds for leg in plan)
    done = 0.0
    if not laser.on():
        raise CalibrationRefused("the laser did not switch on (check its serial line)")
    try:
        for leg in plan:
            t_end = None
            while True:
                if mover.speed_camera(leg.twist) is False:
                    _refused_motion(mover, log, recoveries)
                f = camera.read(timeout_s=1.0)
                if f is None:
                    raise CalibrationRefused("no frame from the camera within 1 s")
                t = f.timestamp_ns * 1e-9
                if t_end is None:
                    t_end, t_prev = t + leg.seconds, t
                acc += leg.retreat_rate * (t - t_prev)
                t_prev = t
                det = detect_spot(f.image)
                if det is None:
                    spots.append((np.nan, np.nan))
                else:
                    spots.append(det[0] + (rng.normal(0.0, spot_noise_px, 2) if spot_noise_px > 0 else 0.0))
                retreat.append(acc)
                if progress is not None:
                    progress(min(1.0, (done + leg.seconds - max(t_end - t, 0.0)) / total))
                if t >= t_end:
                    break
            done += leg.seconds
    finally:
        mover.stop()
        laser.off()
    return np.array(spots, dtype=float).reshape(-1, 2), np.array(retreat)


def save_laser_line(path: str | Path, fit: LineFit, spots: int, source: str = "") -> Path:
    ll = fit.laser_line
    text = (f"# laser epipolar line, calibrated by servocell calibrate laser-line{(' (' + source + ')') if source else ''}\n"
            f"[laser_line]\n"
            f"line = [{ll.line[0]:.9f}, {ll.line[1]:.9f}, {ll.line[2]:.6f}]   # a u + b v + c = 0 (px), a^2 + b^2 = 1\n"
            f"origin_px = [{ll.origin_px[0]:.4f}, {ll.origin_px[1]:.4f}]\n"
            f"direction = [{ll.direction[0]:.9f}, {ll.direction[1]:.9f}]   # s grows with the spot's depth\n"
            f"s_min_px = {fit.s_range_px[0]:.3f}\ns_max_px = {fit.s_range_px[1]:.3f}\n"
            f"rms_px = {fit.rms_px:.4f}\ninliers = {int(fit.inliers.sum())}\nspots = {spots}\n")
    return write_atomic(path, text)


def load_laser_line(path: str | Path) -> LaserLine:
    """The [laser_line] file save_laser_line writes: line, origin_px, direction required, finite."""
    p = Path(path)
    try:
        data = tomllib.loads(p.read_text())["laser_line"]
        line = _numbers(data["line"], 3)
        origin = _numbers(data["origin_px"], 2)
        direction = _numbers(data["direction"], 2)
    except FileNotFoundError:
        raise CalibrationRefused(f"{p}: no such calibration file") from None
    except (KeyError, TypeError, ValueError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise CalibrationRefused(f"{p}: not a laser-line calibration ([laser_line] line = [a, b, c], "
                                 f"origin_px = [u, v], direction = [du, dv], finite numbers): {exc}") from None
    if abs(math.hypot(line[0], line[1]) - 1) > 1e-6:
        raise CalibrationRefused(f"{p}: line must be [a, b, c] with a^2 + b^2 = 1, got {list(line)}")
    return LaserLine(line, origin, direction)  # type: ignore[arg-type]


def _numbers(values, n: int) -> tuple[float, ...]:
    """``n`` finite numbers (not strings, not booleans) as floats; ValueError otherwise."""
    if not isinstance(values, list) or len(values) != n:
        raise ValueError(f"expected a list of {n} numbers, got {values!r}")
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in values):
        raise ValueError(f"expected {n} finite numbers, got {values!r}")
    return tuple(float(v) for v in values)


def check_laser_line(ll: LaserLine, spots_px: np.ndarray, max_rms_px: float = 0.5) -> dict:
    """Verify a calibration against fresh spots: rms and max distance to the line."""
    p = np.asarray(spots_px, float).reshape(-1, 2)
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p) < 3:
        raise CalibrationRefused(f"only {len(p)} fresh spots: cannot check")
    d = ll.distance(p)
    rms = float(np.sqrt(np.mean(d ** 2)))
    return {"spots": int(len(p)), "rms_px": rms, "max_px": float(np.abs(d).max()), "ok": rms <= max_rms_px}


def plot_fit(fit: LineFit, spots: np.ndarray, path: str | Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    p = np.asarray(spots, float)
    ok = np.all(np.isfinite(p), axis=1)
    p = p[ok]
    fig, ax = plt.subplots(1, 2, figsize=(12, 4.5))
    inl = fit.inliers
    ax[0].plot(p[inl, 0], p[inl, 1], ".", ms=3, label="spots (inliers)")
    if (~inl).any():
        ax[0].plot(p[~inl, 0], p[~inl, 1], "x", color="r", label="rejected")
    ll = fit.laser_line
    s = np.linspace(fit.s_range_px[0], fit.s_range_px[1], 2)
    pts = np.asarray(ll.origin_px) + s[:, None] * np.asarray(ll.direction)
    ax[0].plot(pts[:, 0], pts[:, 1], "k-", lw=1, label="fitted line")
    ax[0].invert_yaxis()
    ax[0].set_aspect("equal", adjustable="datalim")
    ax[0].set_title("laser spots and the fitted epipolar line (px)")
    ax[0].legend()
    sv = ll.s(p)
    ax[1].plot(sv[inl], fit.residuals_px[inl], ".", ms=3, label="inliers")
    ax[1].axhline(0, color="k", lw=0.5)
    ax[1].set_xlabel("s along the line (px)")
    ax[1].set_ylabel("distance to the line (px)")
    ax[1].set_title(f"residuals: rms {fit.rms_px:.3f} px, {int(inl.sum())} inliers of {len(p)}")
    for a in ax:
        a.grid(alpha=0.3)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)


def max_distance_over_image(fitted: LaserLine, true_line, width: int, height: int) -> float:
    """Largest distance (px) from the fitted line of the true line's points inside the image."""
    a, b, c = np.asarray(true_line, float) / math.hypot(true_line[0], true_line[1])
    if abs(b) > abs(a):
        u = np.linspace(0, width - 1, 400)
        v = -(a * u + c) / b
    else:
        v = np.linspace(0, height - 1, 400)
        u = -(b * v + c) / a
    inside = (u >= 0) & (u <= width - 1) & (v >= 0) & (v <= height - 1)
    if not inside.any():
        raise ValueError("the true line does not cross the image")
    return float(np.abs(fitted.distance(np.stack([u[inside], v[inside]], 1))).max())
