"""Visual servoing from lines ([AEH01]), closed loop on rendered images of the simulated workcell:

    render -> moving-edges tracker (3 edges, junction) -> u_i from one image (section 4.4)
           -> laser spot on its epipolar band -> line law (43, 49 / 47, 53) -> speedL -> arm moves

The procedure is the workcell's (cell/procedures/teach.py, the operator simulated:
cell/procedures/sim_teach.py): the camera is put at the goal; the operator points at the junction and the three edge ends roughly (simulated: the true pixels plus
``click_noise_px`` of Gaussian noise), the tracker refines them; the desired features (u_i*,
h_bar_i*, s*) are the mean of ``teach_frames`` frames; k (spot pixels per metre along the junction's
view line) is measured by jogging the camera +-``k_probe_m`` along that line (section 4.2: "k
estimated"). The arm is then moved to the start while the tracker follows the edges (frame-to-frame
tracking is the matching), and the loop runs at the camera's rate in simulated time. The camera is
calibrated (the paper's assumption). Ground truth is used only for the summary.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from servocell.cell.procedures.sim_teach import move_away_lines, teach_lines_in_world
from servocell.cell.procedures.teach import TeachError
from servocell.servo.control import LawStatus
from servocell.servo.geometry import rotation_angle
from servocell.servo.line_laws import LineFeatures, LineServo, image_line_error, orientation_error_deg
from servocell.servo.params import LineLawParams
from servocell.servo.trihedron import trihedron_orientations
from servocell.sim.scenario import build_world, start_overrides
from servocell.tracking.laser_spot import EpipolarLine, LaserSpotDetector, SpotTracker


VIEW_CHECK_M = 0.10  # strict view check: the junction and the points this far along every edge in the image
MIN_EDGE_FRACTION = 0.5  # all_visible: the junction and at least this fraction of every edge in the image


# the law's parameters a run may set; None: the scenario's [lines_law] value, else LineLawParams' default
LAW_FIELDS = ("activation", "use_laser", "mu_u", "mu_h", "mu_l", "translation_law", "max_linear_speed",
              "max_angular_speed", "ramp_s")


@dataclass
class LinesRunConfig:
    scenario: str = "lines_laser_generic"
    start_translation: tuple[float, float, float] | None = None
    start_rotation_deg: tuple[float, float, float] | None = None
    # the law (servo.params.LineLawParams): None takes the scenario's [lines_law] value, else the default
    activation: str | None = None
    use_laser: bool | None = None
    mu_u: float | None = None
    mu_h: float | None = None
    mu_l: float | None = None
    translation_law: str | None = None
    max_iterations: int = 1500
    teach_frames: int = 10
    move_away_frames: int = 120
    click_noise_px: float = 2.0
    k_probe_m: float = 0.01
    seed: int | None = None
    max_linear_speed: float | None = None
    max_angular_speed: float | None = None
    ramp_s: float | None = None
    concave: bool = True

    def law_params(self, scenario_law: dict | None = None, laser_k: float | None = None) -> LineLawParams:
        """The law's parameters: this run's values, over the scenario's [lines_law] (a dict of
        LineLawParams fields), over LineLawParams' defaults; ValueError for a bad value."""
        mine = {k: getattr(self, k) for k in LAW_FIELDS if getattr(self, k) is not None}
        return LineLawParams(**{**(scenario_law or {}), **mine, "laser_k": laser_k})


@dataclass
class LinesRunResult:
    summary: dict
    history: dict = field(repr=False)


def _truth_features(gt):
    U = gt.lines.directions_cam
    hb = np.cross(gt.lines.points_cam, U)
    hb /= np.linalg.norm(hb, axis=1, keepdims=True)
    return U, hb


def _features(track, K, concave, spot) -> LineFeatures:
    if not track.ok:
        return LineFeatures(np.zeros((3, 3)), np.zeros((3, 3)), None, False, f"tracking: {track.reason}")
    o = trihedron_orientations(track.lines, track.junction, track.ends, K, concave)
    if not o.ok:
        return LineFeatures(np.zeros((3, 3)), np.zeros((3, 3)), None, False, f"orientation: {o.reason}")
    f = LineFeatures(o.u, o.h_bar, o.u_l)
    if spot is not None and spot.found:
        f.laser_s, f.laser_confidence = spot.s, spot.confidence
    return f


def run_lines(cfg: LinesRunConfig, progress=None) -> LinesRunResult:
    overrides = start_overrides(cfg.start_translation, cfg.start_rotation_deg)
    world = build_world(cfg.scenario, overrides or None, seed=cfg.seed)
    params = cfg.law_params(world.scenario.lines_law)
    if not world.scene.lines or len(world.scene.lines) != 3:
        raise RuntimeError(f"scenario {cfg.scenario}: the scene has no trihedron (3 edges)")
    K = world.camera.K
    intr = world.camera.intrinsics
    use_laser = bool(params.use_laser and world.laser is not None)
    if world.laser is not None:
        (world.laser.on if use_laser else world.laser.off)()
    T_start = world.T_base_camera
    rng = np.random.default_rng(500 + (cfg.seed or 0))

    try:
        taught = teach_lines_in_world(world, cfg.teach_frames, cfg.click_noise_px, cfg.k_probe_m, cfg.concave,
                                      use_laser, rng)
    except TeachError as exc:
        raise RuntimeError(f"teach: {exc}") from None
    u_star, h_star, s_star, k = taught.u_star, taught.h_bar_star, taught.s_star, taught.laser_k
    tracker, gt_goal = taught.tracker, taught.truth
    detector = LaserSpotDetector(EpipolarLine(taught.epipolar_line), (intr.width, intr.height)) if use_laser else None
    U_goal, H_goal = _truth_features(gt_goal)
    s_goal_true = EpipolarLine(gt_goal.laser.epipolar_line).s_of(gt_goal.laser.pixel) if use_laser else None

    events: list[str] = []
    try:
        move_away_lines(world, tracker, T_start, cfg.move_away_frames)
    except TeachError as exc:
        raise RuntimeError(f"move-away: {exc}") from None
    spot_tracker = SpotTracker(detector) if detector else None
    world.clear_history()

    params = replace(params, use_laser=use_laser, laser_k=k)
    law = LineServo(u_star, h_star, s_star, params)

    keys = ("t", "twist", "phase", "orientation_error_deg", "image_error", "laser_error_px", "true_orientation_error_deg",
            "true_image_error", "true_laser_error_px", "junction_px", "lines_px", "status", "lyapunov_u", "lyapunov_h")
    hist = {k_: [] for k_ in keys}
    all_visible = True
    min_border = np.inf
    worst_view: dict = {}
    strict_visible = True
    min_fraction = 1.0
    status, reason = LawStatus.RUNNING, ""
    t0 = time.perf_counter()
    it = 0
    for it in range(1, cfg.max_iterations + 1):
        frame = world.camera.read()
        gt = world.truth()
        # strict, as tests/test_sim_scenario.py: the junction and the point 10 cm along every edge
        # (two thirds of it) inside the image
        pts = np.vstack([gt.junction_px[None],
                         world.camera.project(gt.lines.points_cam + VIEW_CHECK_M * gt.lines.directions_cam)])
        border = float(np.min(np.stack([pts[:, 0], intr.width - 1 - pts[:, 0], pts[:, 1], intr.height - 1 - pts[:, 1]])))
        if border < min_border:
            min_border = border
            d_all = np.min(np.stack([pts[:, 0], intr.width - 1 - pts[:, 0], pts[:, 1], intr.height - 1 - pts[:, 1]]), axis=0)
            worst_view = {"frame": it, "point": ["junction", "edge_x", "edge_y", "edge_z"][int(np.argmin(d_all))],
                          "pixel": pts[int(np.argmin(d_all))].tolist()}
        strict_visible &= bool(border >= 0)
        # in view: the junction inside the image and at least half of every edge's image
        sfrac = np.linspace(0.0, 1.0, 21)
        frac = []
        for ln, p0, d0 in zip(world.scene.lines, gt.lines.points_cam, gt.lines.directions_cam):
            q = world.camera.project(p0[None] + (sfrac * ln.length)[:, None] * d0[None])
            frac.append(float(np.mean((q[:, 0] >= 0) & (q[:, 0] <= intr.width - 1) & (q[:, 1] >= 0)
                                      & (q[:, 1] <= intr.height - 1))))
        min_fraction = min(min_fraction, min(frac))
        jb = gt.junction_px
        all_visible &= bool(gt.junction_cam[2] > 0 and 0 <= jb[0] <= intr.width - 1 and 0 <= jb[1] <= intr.height - 1
                            and min(frac) >= MIN_EDGE_FRACTION)
        tr = tracker.update(frame.image)
        spot = spot_tracker.update(frame.image) if detector else None
        f = _features(tr, K, cfg.concave, spot)
        cmd = law.step(f, frame.timestamp_ns)
        if cmd.status is LawStatus.STOPPED:
            world.arm.stop()
            events.append(f"frame {it}: law stopped: {cmd.reason}")
        else:
            world.speed_camera(cmd.twist)
        U, H = _truth_features(gt)
        hist["t"].append(frame.timestamp_ns * 1e-9)
        hist["twist"].append(cmd.twist)
        hist["phase"].append(cmd.info.get("phase", "stopped"))
        hist["orientation_error_deg"].append(cmd.info.get("orientation_error_deg", np.nan))
        hist["image_error"].append(cmd.info.get("image_error", np.nan))
        hist["laser_error_px"].append(cmd.info.get("laser_error_px", np.nan))
        hist["true_orientation_error_deg"].append(orientation_error_deg(U, U_goal))
        hist["true_image_error"].append(image_line_error(H, H_goal))
        e_l = np.nan
        if use_laser and gt.laser.pixel is not None:
            e_l = EpipolarLine(gt.laser.epipolar_line).s_of(gt.laser.pixel) - s_goal_true
        hist["true_laser_error_px"].append(e_l)
        hist["junction_px"].append(gt.junction_px)
        hist["lines_px"].append(gt.lines.lines_px)
        hist["status"].append(cmd.status.value)
        hist["lyapunov_u"].append(cmd.info.get("lyapunov_u", np.nan))
        hist["lyapunov_h"].append(cmd.info.get("lyapunov_h", np.nan))
        if progress is not None and it % 60 == 0:
            progress(it, hist, cmd)
        status, reason = cmd.status, cmd.reason
        if cmd.status is not LawStatus.RUNNING:
            world.arm.stop()
            break
    R, t = world.relative_to_goal()
    gt = world.truth()
    ul_true = gt.junction_cam / np.linalg.norm(gt.junction_cam)
    t_perp = t - (t @ ul_true) * ul_true
    summary = {
        "scenario": cfg.scenario, "activation": params.activation, "laser": use_laser,
        "gains": {"mu_u": params.mu_u, "mu_h": params.mu_h, "mu_l": params.mu_l},
        "translation_law": params.translation_law, "max_linear_speed": params.max_linear_speed,
        "ramp_s": params.ramp_s, "scenario_law": dict(world.scenario.lines_law),
        "converged": status is LawStatus.CONVERGED, "status": status.value, "reason": reason,
        "iterations": it, "sim_time_s": float(hist["t"][-1] - hist["t"][0]) if hist["t"] else 0.0,
        "wall_time_s": time.perf_counter() - t0,
        "final_orientation_error_deg": hist["true_orientation_error_deg"][-1],
        "final_image_line_error": hist["true_image_error"][-1],
        "final_laser_error_px": (float(hist["true_laser_error_px"][-1]) if use_laser else None),
        "final_translation_error_m": float(np.linalg.norm(t)),
        "final_translation_error_off_view_line_m": float(np.linalg.norm(t_perp)),
        "final_rotation_error_deg": float(np.degrees(rotation_angle(R))),
        "all_visible": all_visible, "min_border_distance_px": min_border, "closest_to_border": worst_view,
        "two_thirds_of_every_edge_in_view": strict_visible, "min_edge_fraction_in_view": min_fraction,
        "measured_final": {"orientation_error_deg": hist["orientation_error_deg"][-1],
                           "image_error": hist["image_error"][-1], "laser_error_px": hist["laser_error_px"][-1]},
        "laser_k_px_per_m": k, "s_star_px": s_star,
        "phase_switch_frames": {p: hist["phase"].index(p) + 1 for p in ("translation", "depth") if p in hist["phase"]},
        "events": events[-50:],
    }
    def _clean(v):  # JSON has no NaN: unknown values are null
        if isinstance(v, dict):
            return {k2: _clean(v2) for k2, v2 in v.items()}
        if isinstance(v, (float, np.floating)):
            return float(v) if np.isfinite(v) else None
        return v

    summary = _clean(summary)
    out = {k_: np.array(v) for k_, v in hist.items()}
    out["goal_lines_px"] = gt_goal.lines.lines_px[None]
    return LinesRunResult(summary, out)
