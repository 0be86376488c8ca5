"""2 1/2 D servoing from points, closed loop on rendered images of the simulated workcell:

    render -> detect blobs -> track marks -> estimate (HL) -> 2 1/2 D law -> speedL -> arm moves

The procedure is the workcell's (cell/procedures/teach.py, on the world: sim/devices/world_camera.py):
the camera is put at the goal and the desired marks are taught (mean of ``teach_frames`` frames);
the arm is then moved to the start pose while the tracker follows the marks (as an operator jogging
the arm away would), which gives the matching; then the loop runs
until the law converges or ``max_iterations`` frames. Ground truth is only used for the summary.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from servocell.cell.procedures.teach import TeachError, teach_points, track_points
from servocell.servo import estimation
from servocell.servo.control import AdaptiveGain, LawStatus
from servocell.servo.geometry import intrinsics_matrix, rotation_angle, thetau_from_rotation
from servocell.servo.params import TwoHalfDParams
from servocell.servo.two_half_d import MIN_POINTS, TwoHalfDConfig, TwoHalfDServo
from servocell.sim.devices.world_camera import WorldCamera, straight_path
from servocell.sim.scenario import build_world, start_overrides
from servocell.tracking.blobs import detect_blobs
from servocell.tracking.marks import MarkTracker, MatchError


LAW = TwoHalfDParams()  # the law's defaults (servo/params.py; why: docs/servo-points.md)


@dataclass
class PointsRunConfig:
    scenario: str = "generic_displacement"
    start_translation: tuple[float, float, float] | None = None  # m, start camera centre in the goal frame
    start_rotation_deg: tuple[float, float, float] | None = None  # theta-u, deg
    focal_error_pct: float = 20.0  # K_hat focal = (1 + pct/100) x true focal; principal point at the image centre
    z_star: float = LAW.z_star_hat  # operator's guess of the reference point's depth at the goal (m)
    method: str = LAW.method
    refine: bool = LAW.refine
    seed: int | None = None
    max_iterations: int = 1500
    # 2 s at 60 Hz: the taught image's noise biases the estimate near the goal as much as the current
    # frame's (docs/servo-points.md, "Unknown objects")
    teach_frames: int = 120
    move_away_frames: int = 120
    matching: str = "track"  # "track": follow the marks while moving away; "static": match at the start
    gain: tuple[float, float, float] = LAW.spec()["gain"]  # adaptive gain (at zero, at infinity, slope at zero)
    max_linear_speed: float = LAW.max_linear_speed
    max_angular_speed: float = LAW.max_angular_speed
    converged_px: float = LAW.converged_px  # averaged measured error (vectors over converged_frames)
    converged_frames: int = LAW.converged_frames
    smoothing_frames: int = LAW.smoothing_frames  # exponential average of the marks fed to the law (frames)
    smoothing_frames_near: int = LAW.smoothing_frames_near  # ... near the goal (image error < smoothing_near_px)
    smoothing_near_px: float = LAW.smoothing_near_px
    crowd_margin_px: float | None = 3.0  # tracker: marks this close (px between the discs) are left out
    hold_frames: int = 30  # tracker: a mark left out stays out this many frames after the last time
    noise_sigma: float | None = None  # override of the scenario's pixel noise (grey levels)
    feature_noise_px: float = 0.0  # Gaussian noise added to the tracked centroids (the papers' "image noise")
    # benches only, ground truth: stop once the true feature error has stayed under hold_true_px for
    # hold_true_s (the loop's own criterion, converged_px on the measured error, still applies)
    hold_true_px: float | None = None
    hold_true_s: float = 2.0
    occlude_from_frame: int | None = None  # fault injection: from this frame on, the blobs of ...
    occluded_marks: tuple[int, ...] = ()  # ... these taught marks are removed before tracking


@dataclass
class PointsRunResult:
    summary: dict
    history: dict = field(repr=False)


def run_points(cfg: PointsRunConfig, progress=None) -> PointsRunResult:
    overrides = start_overrides(cfg.start_translation, cfg.start_rotation_deg)
    if cfg.noise_sigma is not None:
        overrides["effects"] = {"noise_sigma": cfg.noise_sigma}
    world = build_world(cfg.scenario, overrides or None, seed=cfg.seed)
    intr = world.camera.intrinsics
    f_hat = 1.0 + cfg.focal_error_pct / 100.0
    K_hat = intrinsics_matrix(intr.fx * f_hat, intr.fy * f_hat, intr.width / 2.0, intr.height / 2.0)
    T_start = world.T_base_camera

    # teach at the goal
    world.set_camera_pose(world.T_base_goal)
    truth_goal = world.truth()
    try:
        desired = teach_points(WorldCamera(world), cfg.teach_frames)
    except TeachError as exc:
        raise RuntimeError(f"teach: {exc}") from None
    # which scene mark each taught blob is (for the ground-truth summary only)
    gt_ids = np.linalg.norm(desired[:, None] - truth_goal.marks.centroid_px[None], axis=2).argmin(1)
    goal_px = truth_goal.marks.centroid_px[gt_ids]

    noise_rng = np.random.default_rng(1000 + (cfg.seed or 0))
    if cfg.feature_noise_px > 0:  # the taught marks are a mean over teach_frames frames
        desired = desired + noise_rng.normal(0.0, cfg.feature_noise_px / np.sqrt(cfg.teach_frames), desired.shape)
    tracker = MarkTracker(desired, crowd_margin_px=cfg.crowd_margin_px, hold_frames=cfg.hold_frames,
                          keep_at_least=MIN_POINTS)  # crowded marks are handed back rather than stop the law
    goal_blobs = detect_blobs(world.render().image)  # the taught marks' areas: those crowded at the goal
    near = np.linalg.norm(desired[:, None] - goal_blobs.centroids[None], axis=2).argmin(1)
    tracker.start_at(desired, goal_blobs.areas[near])
    events: list[str] = []
    if tracker.set_aside.any():
        events.append(f"teach: marks {np.flatnonzero(tracker.set_aside).tolist()} set aside (crowded at the goal)")
    if cfg.matching == "track":  # the operator moves the arm away, the tracker follows (teach.track_points)
        def note_lost(k: int, st) -> None:
            if st.lost:
                events.append(f"move-away frame {k}: lost {st.lost}")

        cam = WorldCamera(world, straight_path(world.T_base_goal, T_start, cfg.move_away_frames))
        track_points(cam, tracker, cam.at_end, on_frame=note_lost)
    else:
        world.set_camera_pose(T_start)
        blobs = detect_blobs(world.render().image).centroids
        try:
            tracker.initialise(blobs)
        except MatchError as exc:
            raise RuntimeError(f"static matching failed: {exc}") from exc
    world.set_camera_pose(T_start)
    world.clear_history()

    law = TwoHalfDServo(desired, K_hat, TwoHalfDConfig(
        z_star_hat=cfg.z_star, method=cfg.method, refine=cfg.refine, gain=AdaptiveGain(*cfg.gain),
        max_linear_speed=cfg.max_linear_speed, max_angular_speed=cfg.max_angular_speed,
        converged_px=cfg.converged_px, converged_frames=cfg.converged_frames, smoothing_frames=cfg.smoothing_frames,
        smoothing_frames_near=cfg.smoothing_frames_near, smoothing_near_px=cfg.smoothing_near_px))
    if not estimation.kernels_cached():
        events.append("compiling the estimator's kernels (first run on this machine)")
    estimation.warm_up()  # before the first frame: none waits on a compile (wall_time_s excludes it)

    hist = {k: [] for k in ("t", "twist", "thetau", "t_dstar", "points", "truth_px", "feature_error_px",
                            "status", "reference", "image_error_px", "true_thetau", "true_t")}
    min_border = np.inf
    all_visible = True
    status = LawStatus.RUNNING
    reason = ""
    t0 = time.perf_counter()
    it = 0
    held_since: float | None = None  # sim time (s) since which the true error is under hold_true_px
    true_error_held = False
    for it in range(1, cfg.max_iterations + 1):
        frame = world.camera.read()
        truth = world.truth()
        px = truth.marks.centroid_px[gt_ids]
        vis = truth.marks.visible[gt_ids] & truth.marks.in_image[gt_ids]
        all_visible &= bool(vis.all())
        w, h = intr.width, intr.height
        border = np.min(np.stack([px[:, 0], w - 1 - px[:, 0], px[:, 1], h - 1 - px[:, 1]]))
        min_border = min(min_border, float(border))
        detected = detect_blobs(frame.image)
        blobs, areas = detected.centroids, detected.areas
        if cfg.occlude_from_frame is not None and it >= cfg.occlude_from_frame and len(blobs):
            hide = [int(np.linalg.norm(blobs - tracker.last_known[j], axis=1).argmin()) for j in cfg.occluded_marks
                    if np.all(np.isfinite(tracker.last_known[j]))]
            blobs, areas = np.delete(blobs, hide, axis=0), np.delete(areas, hide)
        state = tracker.update(blobs, areas)
        for kind in ("lost", "refound", "ambiguous", "merged", "crowded"):
            if getattr(state, kind):
                events.append(f"frame {it}: {kind} {getattr(state, kind)}")
        points = state.points
        if cfg.feature_noise_px > 0:
            points = points + noise_rng.normal(0.0, cfg.feature_noise_px, points.shape)
        cmd = law.step(points)
        if cmd.status is LawStatus.STOPPED:
            world.stop()
            events.append(f"frame {it}: law stopped: {cmd.reason}")
        else:
            world.speed_camera(cmd.twist)
        fe = float(np.mean(np.linalg.norm(px - goal_px, axis=1)))
        hist["t"].append(frame.timestamp_ns * 1e-9)
        hist["twist"].append(cmd.twist)
        hist["thetau"].append(cmd.info.get("thetau", np.full(3, np.nan)))
        hist["t_dstar"].append(cmd.info.get("t", np.full(3, np.nan)))
        hist["points"].append(state.points)
        hist["truth_px"].append(px)
        hist["feature_error_px"].append(fe)
        hist["status"].append(cmd.status.value)
        hist["reference"].append(cmd.info.get("reference", -1))
        hist["image_error_px"].append(cmd.info.get("image_error_px", np.nan))
        R_true, t_true = world.relative_to_goal()  # ground truth, X = R X* + t (summary and diagnosis only)
        hist["true_thetau"].append(thetau_from_rotation(R_true.T))  # as cmd.info["thetau"]
        hist["true_t"].append(t_true)
        if progress is not None and it % 30 == 0:
            progress(it, fe, cmd)
        status, reason = cmd.status, cmd.reason
        if cmd.status is LawStatus.CONVERGED:
            world.stop()
            break
        if cfg.hold_true_px is not None:
            now_s = hist["t"][-1]
            held_since = (held_since if held_since is not None else now_s) if fe < cfg.hold_true_px else None
            if held_since is not None and now_s - held_since >= cfg.hold_true_s:
                true_error_held = True
                world.stop()
                break
    R, t = world.relative_to_goal()
    twists = np.array(hist["twist"])
    summary = {
        "scenario": cfg.scenario, "method": cfg.method, "refine": cfg.refine,
        "converged": status is LawStatus.CONVERGED, "status": status.value, "reason": reason,
        "true_error_held": true_error_held,
        "iterations": it, "sim_time_s": float(hist["t"][-1] - hist["t"][0]) if hist["t"] else 0.0,
        "wall_time_s": time.perf_counter() - t0,
        "final_feature_error_px": hist["feature_error_px"][-1],
        "final_translation_error_m": float(np.linalg.norm(t)),
        "final_rotation_error_deg": float(np.degrees(rotation_angle(R))),
        "min_border_distance_px": min_border, "all_visible": all_visible,
        "command_std_last20": np.std(twists[-20:], axis=0).tolist() if len(twists) >= 20 else None,
        "focal_error_pct": cfg.focal_error_pct, "z_star": cfg.z_star,
        "true_z_star_of_reference": float(truth_goal.marks.depth[gt_ids][hist["reference"][-1]])
        if hist["reference"] and hist["reference"][-1] >= 0 else None,
        "events": events[-50:],
    }
    return PointsRunResult(summary, {k: np.array(v) for k, v in hist.items()})
