"""Teaching a cell: the desired features at the goal, then where they are at the start; one
procedure for points, one for lines, written against the Camera and Arm interfaces
(drivers/interfaces.py). A real cell runs it with its drivers (``servocell teach``,
cell/cli/teach.py); the simulated ones with a World seen as a camera and the operator simulated
(cell/procedures/sim_teach.py: the single-process loops, the simulated cell).

    servocell teach --config lab.toml --out taught.json                                  (points)
    servocell teach --config lab.toml --out taught.json --junction U,V --ends U,V U,V U,V (lines)

The workcell procedure:

1. the operator puts the arm at the goal (pendant, freedrive, ``servocell arm jog``);
2. teach: the desired features are the mean over ``frames`` frames (points: the marks' centroids;
   lines: the trihedron's u_i*, h_bar_i* from the edges the operator pointed at, and the laser
   spot's s*); for the lines task k (spot pixels per metre along the junction's view line) is
   measured by jogging the camera +-``k_probe_m`` along that line;
3. the operator moves the arm to the start while the tracker follows the features on every frame
   (frame-to-frame tracking is the matching: no ambiguity whatever the displacement), and says when
   it is there (Enter); the features' positions in that last frame are the start.

The file (JSON) is what ``[task] desired`` points to; cell/runtime/plan.py reads it. Points:
``{"task": "points", "desired": [[u, v], ...], "start_points": [[u, v], ...] | null}`` (a bare
list of [u, v] is accepted too: the first frame is then matched statically). Lines: ``{"task":
"lines", "u_star", "h_bar_star", "s_star", "laser_k", "start_junction_px", "start_ends_px",
"goal_junction_px", "goal_ends_px"}``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable, Protocol

import cv2
import numpy as np
from servocell.drivers.files import write_atomic
from servocell.servo.trihedron import trihedron_orientations
from servocell.tracking.blobs import detect_blobs
from servocell.tracking.laser_spot import EpipolarLine, LaserSpotDetector
from servocell.tracking.lines import TrihedronTracker
from servocell.tracking.marks import MarkTracker, merged_blobs
from servocell.tracking.trihedron_detect import find_trihedron


class TeachError(RuntimeError):
    """Teaching cannot give trustworthy features: the text says why."""


def mean_marks(images, match_px: float = 2.0) -> np.ndarray:
    """Mean blob centroids over frames of a static scene, in the first frame's order; blobs that are
    merged marks (tracking.marks.merged_blobs) are not taught."""
    it = iter(images)
    b0 = detect_blobs(next(it))
    first = b0.centroids[~merged_blobs(b0.areas)]
    if len(first) == 0:
        raise TeachError("no marks in the first frame")
    acc, count = first.copy(), np.ones(len(first))
    for img in it:
        b = detect_blobs(img).centroids
        if len(b) == 0:
            continue
        d = np.linalg.norm(first[:, None] - b[None], axis=2)
        j = d.argmin(1)
        ok = d[np.arange(len(first)), j] < match_px
        acc[ok] += b[j[ok]]
        count[ok] += 1
    return acc / count[:, None]


def _gray(img: np.ndarray) -> np.ndarray:
    if img.ndim == 3:
        return cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    return img


def _frames(camera, n: int, progress=None):
    for i in range(n):
        f = camera.read(1.0)
        if f is None:
            raise TeachError(f"the camera gave no frame within 1 s (frame {i + 1} of {n})")
        if progress is not None:
            progress(f"teaching: frame {i + 1}/{n}")
        yield f.image


def teach_points(camera, frames: int = 30, min_marks: int = 8, progress=None) -> np.ndarray:
    """The taught marks (n, 2) px: the mean over ``frames`` frames at the goal."""
    desired = mean_marks((_gray(im) for im in _frames(camera, frames, progress)))
    if len(desired) < min_marks:
        raise TeachError(f"only {len(desired)} marks seen at the goal (the 2 1/2 D law needs {min_marks})")
    return desired


def _frames_until(camera, done: Callable[[], bool], timeout_s: float):
    """Frames while the operator moves the arm, until ``done()``."""
    end = time.monotonic() + timeout_s
    while not done():
        if time.monotonic() > end:
            raise TeachError(f"the operator did not confirm the start within {timeout_s:.0f} s")
        f = camera.read(1.0)
        if f is None:
            raise TeachError("the camera stopped giving frames while moving to the start")
        yield _gray(f.image)


def track_points(camera, tracker: MarkTracker, done: Callable[[], bool], timeout_s: float = 600.0,
                 progress=None, on_frame: Callable | None = None) -> None:
    """Update ``tracker`` frame to frame until ``done()`` (the operator moving the arm: the tracking
    is the matching). ``on_frame(n, state)``: called after each frame (tracking.marks.TrackState)."""
    for n, img in enumerate(_frames_until(camera, done, timeout_s), 1):
        b = detect_blobs(img)
        st = tracker.update(b.centroids, b.areas)
        if on_frame is not None:
            on_frame(n, st)
        if progress is not None and n % 15 == 0:
            seen = int(np.sum(np.all(np.isfinite(st.points), axis=1)))
            progress(f"following the marks: {seen}/{len(tracker.desired)} seen, frame {n}")


def follow_points(camera, desired: np.ndarray, done: Callable[[], bool], timeout_s: float = 600.0,
                  progress=None) -> np.ndarray:
    """Track the taught marks frame to frame while the operator moves the arm, until ``done()``;
    returns their positions in the last frame. Refuses when marks were lost on the way."""
    tracker = MarkTracker(np.asarray(desired, float))
    tracker.start_at(np.asarray(desired, float))
    track_points(camera, tracker, done, timeout_s, progress)
    pts = tracker.points.copy()
    seen = np.all(np.isfinite(pts), axis=1)
    if seen.sum() < len(desired):
        raise TeachError(f"{int(len(desired) - seen.sum())} marks lost on the way to the start: move more slowly, "
                         "or keep them in view (the start would be matched statically otherwise)")
    return pts


def jog_camera(arm, v_camera: np.ndarray, seconds: float, settle_s: float = 0.3, period_s: float = 0.008) -> None:
    """Stream a camera twist (m/s, rad/s) for ``seconds``, then stop and let the arm settle."""
    tw = np.asarray(v_camera, float).reshape(6)
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < seconds:
            if not arm.speed_camera(tw):
                st = arm.state()
                raise TeachError(f"the arm refused the jog: {st.status.value} {st.reason}")
            time.sleep(period_s)
    finally:
        arm.stop()
    time.sleep(settle_s)


def _camera_position(arm) -> np.ndarray:
    T = np.asarray(arm.state().T_base_tcp, float) @ np.asarray(arm.T_tcp_camera, float)
    return T[:3, 3].copy(), T[:3, :3].copy()


class CameraJog(Protocol):
    """The k probe's jog: the camera moved along a direction of the goal camera frame."""

    def offset(self, direction: np.ndarray, d: float) -> float:
        """Move the camera to ``d`` m along ``direction`` from the goal; the offset reached (measured)."""
        ...

    def back(self) -> None:
        """Back to the goal."""
        ...


class ArmJog:
    """CameraJog on a real arm: speed_camera jogs at ``speed`` (m/s), the offset measured from the
    arm's poses (not assumed), back to the goal by :func:`return_to`. ``camera``: a grabbing camera's
    newest frame may predate the stop, so one frame is dropped after each jog."""

    def __init__(self, arm, camera, speed: float = 0.01) -> None:
        self.arm, self.camera, self.speed = arm, camera, speed
        self._goal = None  # camera position and rotation at the first jog
        self._at = 0.0  # the offset asked last

    def offset(self, direction: np.ndarray, d: float) -> float:
        if self._goal is None:
            self._goal = _camera_position(self.arm)
        u = np.asarray(direction, float)
        step = d - self._at
        jog_camera(self.arm, np.r_[np.sign(step) * self.speed * u, 0.0, 0.0, 0.0], abs(step) / self.speed)
        self._at = d
        self.camera.read(1.0)  # the frame that may predate the stop
        p0, R0 = self._goal
        p, _ = _camera_position(self.arm)
        return float(u @ (R0.T @ (p - p0)))  # along u, in the goal camera frame

    def back(self) -> None:
        if self._goal is not None:
            return_to(self.arm, self._goal[0], self.speed)
            self._at = 0.0


def save_detection_image(image: np.ndarray, junction, ends, path: str | Path, segments=None) -> Path:
    """A colour PNG for the operator to check what was taught: the straight edges found (grey), the
    trihedron's three edges (green) and junction (red circle)."""
    img = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR) if image.ndim == 2 else image.copy()
    for sgm in ([] if segments is None else segments):
        cv2.line(img, tuple(int(round(v)) for v in sgm[:2]), tuple(int(round(v)) for v in sgm[2:]), (160, 160, 160), 1)
    J = tuple(int(round(v)) for v in junction)
    for e in ends:
        cv2.line(img, J, tuple(int(round(v)) for v in e), (0, 200, 0), 2)
    cv2.circle(img, J, 6, (0, 0, 255), 2)
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(p), img)
    return p


def teach_lines(camera, jog: CameraJog | None, junction_px, ends_px, K: np.ndarray, epipolar_line=None,
                frames: int = 10, k_probe_m: float = 0.01, concave: bool = True, progress=None,
                image_path: str | Path | None = None, confirm: Callable | None = None):
    """u*, h_bar*, s* (mean of ``frames``) from the edges the operator pointed at (junction, one pixel
    on each edge) or, when ``junction_px`` is None, found in the first frame
    (tracking.trihedron_detect); with the laser (``epipolar_line``: its image line) k, the spot's
    pixels per metre along the junction's view line, from a +-``k_probe_m`` jog along that line
    (``jog``: :class:`ArmJog` on a real arm; the offsets are the ones it reached). Returns the taught
    dict (the file's keys, :func:`write_taught`) and the tracker, locked on the edges at the goal.
    ``image_path``: a PNG of the taught edges on the goal image, for the operator;
    ``confirm(image, junction, ends, segments)``: called after the tracker locked on edges it found
    itself, before anything moves (raise to abort).

    If anything fails during the k jog the camera is driven back to the goal."""
    f0 = camera.read(1.0)
    if f0 is None:
        raise TeachError("the camera gave no frame within 1 s")
    h, w = f0.image.shape[:2]
    found = None
    if junction_px is None:
        found = find_trihedron(_gray(f0.image))
        if not found.ok:
            raise TeachError(f"the trihedron was not found in the image ({found.reason}): point at it with "
                             "--junction U,V --ends U,V U,V U,V")
        junction_px, ends_px = found.junction, found.ends
    tracker = TrihedronTracker()
    tr = tracker.initialise(_gray(f0.image), junction_px, ends_px)
    if not tr.ok:
        raise TeachError(f"the edge tracker could not lock on the edges pointed at: {tr.reason}")
    if found is not None and confirm is not None:
        confirm(f0.image, tr.junction, tr.ends, found.segments)
    if frames < 1:
        raise TeachError(f"frames must be >= 1, got {frames}")
    if epipolar_line is not None and jog is None:
        raise TeachError("measuring k needs a jog (the arm) with the laser")
    detector = LaserSpotDetector(EpipolarLine(epipolar_line), (w, h)) if epipolar_line is not None else None
    U, H, S, ul = [], [], [], None
    for img in _frames(camera, frames, progress):
        tr = tracker.update(_gray(img))
        if not tr.ok:
            raise TeachError(f"edges lost at the goal: {tr.reason}")
        o = trihedron_orientations(tr.lines, tr.junction, tr.ends, K, concave)
        if not o.ok:
            raise TeachError(f"the edges do not give a trihedron's orientation: {o.reason}")
        U.append(o.u)
        H.append(o.h_bar)
        ul = o.u_l
        if detector is not None:
            spot = detector.detect(img)
            if not spot.found:
                raise TeachError(f"no laser spot on its epipolar line at the goal: {spot.reason} (is the laser on?)")
            S.append(spot.s)
    u_star = np.mean(U, axis=0)
    u_star /= np.linalg.norm(u_star, axis=1, keepdims=True)
    h_star = np.mean(H, axis=0)
    h_star /= np.linalg.norm(h_star, axis=1, keepdims=True)
    goal_J, goal_E = tracker.J.copy(), tracker.E.copy()
    if image_path is not None:
        save_detection_image(img, goal_J, goal_E, image_path, None if found is None else found.segments)
    out = {"task": "lines", "u_star": u_star.tolist(), "h_bar_star": h_star.tolist(),
           "s_star": float(np.mean(S)) if S else None, "laser_k": None,
           "goal_junction_px": goal_J.tolist(), "goal_ends_px": goal_E.tolist()}
    if detector is not None:
        if progress is not None:
            progress(f"measuring k: jogging +-{k_probe_m * 1e3:.0f} mm along the junction's view line")

        def spot_at(d: float) -> tuple[float, float]:
            reached = jog.offset(ul, d)
            f = camera.read(1.0)
            if f is None:
                raise TeachError("the camera gave no frame while measuring k")
            spot = detector.detect(f.image)
            if not spot.found:
                raise TeachError(f"laser spot lost while measuring k: {spot.reason}")
            return spot.s, reached

        try:
            s1, d1 = spot_at(k_probe_m)
            s2, d2 = spot_at(-k_probe_m)
        finally:
            jog.back()  # back to the taught goal, whatever happened
        if abs(d1 - d2) < 0.5 * 2 * k_probe_m:
            raise TeachError(f"the jog moved the camera only {abs(d1 - d2) * 1e3:.1f} mm along the view line "
                             f"(asked {2 * k_probe_m * 1e3:.0f} mm)")
        out["laser_k"] = float((s1 - s2) / (d1 - d2))
        f = camera.read(1.0)
        if f is None:
            raise TeachError("the camera gave no frame after measuring k")
        tracker.update(_gray(f.image))
    return out, tracker


def return_to(arm, p0: np.ndarray, speed: float = 0.01, tol_m: float = 2e-4,
              timeout_s: float = 10.0) -> None:
    """Drive the camera back to position p0 (base frame) by translation (closed loop on the arm's
    measured pose, at most ``speed``); raises TeachError if it does not get there."""
    end = time.monotonic() + timeout_s
    try:
        while time.monotonic() < end:
            p, R = _camera_position(arm)
            e = R.T @ (p0 - p)  # in the camera frame
            dist = float(np.linalg.norm(e))
            if dist < tol_m:
                return
            v = e * min(2.0, speed / dist)  # P control, saturated
            if not arm.speed_camera(np.r_[v, 0.0, 0.0, 0.0]):
                st = arm.state()
                raise TeachError(f"the arm refused to return to the goal: {st.status.value} {st.reason}")
            time.sleep(0.008)
        raise TeachError(f"the camera did not return to the goal within {timeout_s:.0f} s "
                         f"({dist * 1e3:.1f} mm away): re-teach from the goal")
    finally:
        arm.stop()
        time.sleep(0.2)


def follow_lines(camera, tracker, done: Callable[[], bool], timeout_s: float = 600.0, progress=None):
    """Track the edges frame to frame until ``done()``; the junction and far ends in the last frame."""
    for n, img in enumerate(_frames_until(camera, done, timeout_s), 1):
        tr = tracker.update(img)
        if not tr.ok:
            raise TeachError(f"edges lost on the way to the start: {tr.reason} (move more slowly)")
        if progress is not None and n % 15 == 0:
            progress(f"following the edges: junction at ({tr.junction[0]:.0f}, {tr.junction[1]:.0f}), frame {n}")
    return tracker.J.copy(), tracker.E.copy()


def write_taught(path: str | Path, data: dict) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(p, json.dumps(data, indent=1))
    return p
