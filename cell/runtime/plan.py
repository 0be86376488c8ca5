"""Planning a cell: a :class:`servocell.cell.config.CellConfig` -> node specs
(cell/runtime/specs.py, for cell/runtime/nodes/: one module per node), the Zenoh configuration, and the resources the runtime owns (in
simulation: the UR controller emulator, which the real ur-rtde driver in the arm node connects to,
and the laser firmware emulator on a pty). :class:`servocell.cell.runtime.supervisor.Cell` runs a plan.

The simulated cell (``[sim]``):

    sim camera node: owns a sim.World; before each frame it reads the emulator's true TCP pose
        (control channel ``state``), places the flange there (hand-eye from the scenario), renders
    tracker node -> servo core node -> arm node: drivers.ur.URArm -> ur-rtde -> the UR emulator
    laser node: drivers.laser.SerialLaser -> the pty of sim.laser_firmware

Planning only builds: the specs, the bus, the emulators (the TCP at the scenario's start pose).
A simulated cell teaches itself when it starts (:meth:`CellPlan.prepare`, called by the supervisor:
cell/procedures/sim_teach.py on a local copy of the world: put at the goal, the features taught,
moved to the start pose while a tracker follows them, the matching); the taught data goes to the
tracker and servo specs then. A real cell reads what ``servocell teach`` wrote (``[task] desired``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from servocell.cell.config import CellConfig, ConfigError, LinesSection, RuntimeSection, ServoSection, TaskSection, ZenohSection
from servocell.cell.devices import (SimRig, camera_is_paced, camera_matrix, laser_epipolar_line, laser_kwargs,
                                    real_arm_spec, real_camera_spec)
from servocell.cell.procedures.sim_teach import move_away_lines, teach_lines_in_world, teach_points_in_world
from servocell.cell.procedures.teach import TeachError
from servocell.cell.runtime.bus import BusConfig
from servocell.cell.runtime.specs import ArmNodeSpec, CameraNodeSpec, LaserNodeSpec, NodeSpec, ServoNodeSpec, TrackerNodeSpec
from servocell.servo.line_laws import LineLawConfig, LineServo
from servocell.sim.scenario import build_world, load_scenario
from servocell.tracking.laser_spot import EpipolarLine, LaserSpotDetector




@dataclass
class CellPlan:
    bus: BusConfig
    specs: list[NodeSpec]
    owned: list = field(default_factory=list)  # objects with close(), closed last
    truth: dict = field(default_factory=dict)  # sim only: goal pose, hand-eye, emulator
    runtime: RuntimeSection = field(default_factory=RuntimeSection)
    task: str = "points"
    # a simulated cell teaches itself when it starts: the procedure -> the taught fields of the
    # nodes it concerns, by node name (run once by prepare)
    teach: Callable[[], dict[str, dict]] | None = None

    def prepare(self) -> None:
        """Run the teach procedure, if any, and hand the taught data to the tracker and servo specs
        (the supervisor calls it when the cell starts; raises teach.TeachError)."""
        if self.teach is None:
            return
        taught = self.teach()
        self.specs = [dataclasses.replace(sp, **taught[sp.name]) if sp.name in taught else sp for sp in self.specs]
        self.teach = None

    def close(self) -> None:
        for o in reversed(self.owned):
            with contextlib.suppress(Exception):
                o.close()
        self.owned.clear()


def _points_law(servo: ServoSection) -> dict:
    return servo.params().spec()


def _lines_law(lines: LinesSection, servo: ServoSection) -> dict:
    return lines.params(servo).spec()


def _sim_points(cfg: CellConfig, world, task: TaskSection, servo: ServoSection) -> tuple[dict, dict, Callable]:
    """The points nodes' fields; K_hat coarsened by servo.focal_error_pct (principal point at the
    centre). The teach (the marks at the goal, followed to the start) runs when the cell starts."""
    intr = world.camera.intrinsics
    f_hat = 1.0 + servo.focal_error_pct / 100.0
    K_hat = np.array([[intr.fx * f_hat, 0, intr.width / 2.0], [0, intr.fy * f_hat, intr.height / 2.0], [0, 0, 1.0]])

    def teach() -> dict[str, dict]:
        try:
            desired, start_points = teach_points_in_world(world, task.teach_frames, task.move_away_frames)
        except TeachError as exc:
            raise TeachError(f"{cfg.source}: sim.scenario '{cfg.sim.scenario}': teaching the marks failed: {exc}") from None
        return {"tracker": {"desired": desired.tolist(), "start_points": start_points.tolist()},
                "servo": {"desired": desired.tolist()}}

    return {}, {"K_hat": K_hat.tolist(), "law": _points_law(servo)}, teach


def _sim_lines(cfg: CellConfig, world, task: TaskSection, servo: ServoSection,
               lines: LinesSection) -> tuple[dict, dict, Callable]:
    """The lines nodes' fields (the camera is calibrated: the paper's assumption). The teach (the
    trihedron's features at the goal, the operator's clicks simulated, k measured, followed to the
    start) runs when the cell starts."""
    if world.scene.lines is None or len(world.scene.lines) != 3:
        raise ConfigError(f"{cfg.source}: sim.scenario: '{cfg.sim.scenario}' has no trihedron (the lines task needs "
                          "3 edges: e.g. lines_laser_generic)")
    if lines.use_laser and world.laser is None:
        raise ConfigError(f"{cfg.source}: lines.use_laser: scenario '{cfg.sim.scenario}' has no laser")
    if lines.use_laser and not cfg.sim.emulate_laser:
        raise ConfigError(f"{cfg.source}: lines.use_laser: needs sim.emulate_laser = true (the beam is switched "
                          "through the laser driver)")
    if world.laser is not None:
        (world.laser.on if lines.use_laser else world.laser.off)()
    epi = laser_epipolar_line(cfg, lines) if (lines.use_laser and lines.laser_line) else None
    T_start = world.T_base_camera

    def teach() -> dict[str, dict]:
        rng = np.random.default_rng(500 + (cfg.sim.seed or 0))
        try:
            taught = teach_lines_in_world(world, task.teach_frames, lines.click_noise_px, lines.k_probe_m,
                                          lines.concave, lines.use_laser, rng, epi)
            move_away_lines(world, taught.tracker, T_start, task.move_away_frames)
        except TeachError as exc:
            raise TeachError(f"{cfg.source}: task: teaching the lines failed: {exc}") from None
        return {"tracker": {"junction_px": taught.tracker.J.tolist(), "ends_px": taught.tracker.E.tolist(),
                            "epipolar_line": None if taught.epipolar_line is None else list(taught.epipolar_line)},
                "servo": {"u_star": taught.u_star.tolist(), "h_bar_star": taught.h_bar_star.tolist(),
                          "s_star": taught.s_star, "laser_k": taught.laser_k}}

    intr = world.camera.intrinsics
    tracker = {"task": "lines", "image_size": (intr.width, intr.height)}
    servo_spec = {"task": "lines", "K": world.camera.K.tolist(), "law": _lines_law(lines, servo),
                  "concave": lines.concave}
    return tracker, servo_spec, teach


def _read_desired(cfg: CellConfig, task: TaskSection):
    if task.desired is None:
        raise ConfigError(f"{cfg.source}: task.desired: the taught {'marks' if task.kind == 'points' else 'features'} "
                          "file is required on a real cell (docs/runtime.md)")
    p = Path(cfg.resolve(task.desired))
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{cfg.source}: task.desired: cannot read {p}: {exc}") from None


def _real_points(cfg: CellConfig, task: TaskSection, servo: ServoSection) -> tuple[dict, dict]:
    d = _read_desired(cfg, task)
    start = None  # None: the first frame is matched statically (tracking.marks.match_marks)
    if isinstance(d, dict):  # `servocell teach`'s file
        if d.get("task", "points") != "points":
            raise ConfigError(f"{cfg.source}: task.desired: this file was taught for a {d.get('task')} task")
        d, start = d.get("desired"), d.get("start_points")
    try:
        desired = np.asarray(d, float)
        start = None if start is None else np.asarray(start, float)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{cfg.source}: task.desired: not pixel coordinates: {exc}") from None
    if desired.ndim != 2 or desired.shape[1] != 2 or len(desired) < 4 or not np.all(np.isfinite(desired)):
        raise ConfigError(f"{cfg.source}: task.desired: expected a list of at least 4 finite [x, y] pixels")
    if start is not None and (start.shape != desired.shape or not np.all(np.isfinite(start))):
        raise ConfigError(f"{cfg.source}: task.desired: start_points must match desired ({len(desired)} finite pixels)")
    return ({"desired": desired.tolist(), "start_points": None if start is None else start.tolist()},
            {"desired": desired.tolist(), "K_hat": camera_matrix(cfg, servo).tolist(), "law": _points_law(servo)})


LINES_DESIRED_KEYS = ("u_star", "h_bar_star", "s_star", "laser_k", "start_junction_px", "start_ends_px")


def _real_lines(cfg: CellConfig, task: TaskSection, servo: ServoSection, lines: LinesSection) -> tuple[dict, dict]:
    d = _read_desired(cfg, task)
    if isinstance(d, dict) and d.get("task", "lines") != "lines":
        raise ConfigError(f"{cfg.source}: task.desired: this file was taught for a {d.get('task')} task")
    missing = [k for k in LINES_DESIRED_KEYS if not isinstance(d, dict) or k not in d]
    if missing:
        raise ConfigError(f"{cfg.source}: task.desired: a lines task needs the keys {', '.join(missing)}")
    try:
        u, h = np.asarray(d["u_star"], float).reshape(3, 3), np.asarray(d["h_bar_star"], float).reshape(3, 3)
        J, E = np.asarray(d["start_junction_px"], float).reshape(2), np.asarray(d["start_ends_px"], float).reshape(3, 2)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{cfg.source}: task.desired: bad shapes (u_star, h_bar_star 3x3; start_junction_px 2; "
                          f"start_ends_px 3x2): {exc}") from None
    bad = ", ".join(k for k, a in (("u_star", u), ("h_bar_star", h), ("start_junction_px", J), ("start_ends_px", E))
                    if not np.all(np.isfinite(a)))
    if bad:
        raise ConfigError(f"{cfg.source}: task.desired: non-finite values in {bad}")
    if not (np.allclose(np.linalg.norm(u, axis=1), 1, atol=1e-3) and np.allclose(np.linalg.norm(h, axis=1), 1, atol=1e-3)):
        raise ConfigError(f"{cfg.source}: task.desired: u_star and h_bar_star rows must be unit vectors")
    size = (cfg.camera.width, cfg.camera.height)
    pts = np.vstack([J[None], E])
    if np.any(pts < 0) or np.any(pts[:, 0] > size[0] - 1) or np.any(pts[:, 1] > size[1] - 1):
        raise ConfigError(f"{cfg.source}: task.desired: start_junction_px / start_ends_px outside the "
                          f"{size[0]}x{size[1]} image ([camera] width, height)")
    if lines.use_laser and lines.laser_line is None:
        raise ConfigError(f"{cfg.source}: lines.laser_line: the laser's epipolar line file is needed with use_laser "
                          "(servocell calibrate laser-line --out laser_line.toml)")
    epi = laser_epipolar_line(cfg, lines) if lines.use_laser else None
    tracker = {"task": "lines", "junction_px": J.tolist(), "ends_px": E.tolist(), "epipolar_line": epi,
               "image_size": tuple(size)}
    servo_spec = {"task": "lines", "u_star": u.tolist(), "h_bar_star": h.tolist(), "s_star": d["s_star"],
                  "laser_k": d["laser_k"], "K": camera_matrix(cfg, servo).tolist(), "law": _lines_law(lines, servo),
                  "concave": lines.concave}
    _check_lines_specs(cfg, tracker, servo_spec)
    return tracker, servo_spec


def _check_lines_specs(cfg: CellConfig, tracker: dict, servo_spec: dict) -> None:
    """Build what the lines nodes will build, here: a bad value is a config error, not a node crash."""
    try:
        if tracker["epipolar_line"] is not None:
            LaserSpotDetector(EpipolarLine(tracker["epipolar_line"]), tuple(tracker["image_size"]))
    except ValueError as exc:
        raise ConfigError(f"{cfg.source}: lines.laser_line: {exc}") from None
    try:
        for k in ("s_star", "laser_k"):
            v = servo_spec[k]
            if v is not None and not isinstance(v, (int, float)):
                raise ValueError(f"{k} must be a number, got {v!r}")
        LineServo(np.asarray(servo_spec["u_star"]), np.asarray(servo_spec["h_bar_star"]), servo_spec["s_star"],
                  LineLawConfig(laser_k=servo_spec["laser_k"], **servo_spec["law"]))
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{cfg.source}: task.desired / [lines]: {exc}") from None


def plan_cell(cfg: CellConfig, *, base_port: int | None = None) -> CellPlan:
    zen = cfg.zenoh or ZenohSection()
    rt = cfg.runtime or RuntimeSection()
    task = cfg.task or TaskSection()
    servo = cfg.servo or ServoSection()
    lines = cfg.lines or LinesSection()
    keys_dir = cfg.resolve(str(Path(zen.keys).expanduser())) if zen.keys is not None else None
    bus = BusConfig(cfg.cell.name, zen.mode, zen.host, base_port or zen.base_port, list(zen.listen),
                    list(zen.connect), zen.shared_memory, secure=zen.security == "mtls",
                    keys_dir=keys_dir)
    plan = CellPlan(bus, [], runtime=rt)
    plan.task = task.kind
    cam_name = cfg.camera.name if cfg.camera is not None else "cam0"
    uses_laser = task.kind == "lines" and lines.use_laser
    try:
        if cfg.sim is not None:
            sc = cfg.sim
            try:
                scenario = load_scenario(sc.scenario)
            except ValueError as exc:
                raise ConfigError(f"{cfg.source}: sim.scenario: {exc}") from None
            try:
                camera_ov = sc.camera_overrides(scenario.camera)  # sim.image_scale
            except ValueError as exc:
                raise ConfigError(f"{cfg.source}: {exc}") from None
            world = build_world(scenario, camera_ov, seed=sc.seed, auto_advance=False, record_history=False)
            T_start_tcp = world.arm.T_base_tcp.copy()
            if task.kind == "points":
                tracker_spec, servo_spec, plan.teach = _sim_points(cfg, world, task, servo)
            else:
                tracker_spec, servo_spec, plan.teach = _sim_lines(cfg, world, task, servo, lines)
            plan.truth = {"T_base_goal": world.T_base_goal.copy(), "T_flange_camera": world.T_flange_camera.copy(),
                          "scenario": sc.scenario}
            rig = SimRig(cfg, T_start_tcp)
            plan.owned.append(rig)
            plan.truth["emulator"] = rig.emulator
            plan.truth["laser_firmware"] = rig.firmware
            # the camera node's world: the same scenario (SimCellCamera stamps it on the host's clock)
            node_ov = {"camera": {"timestamps": "monotonic", **camera_ov["camera"]}} if camera_ov else None
            camera_spec = rig.camera_spec(cam_name, node_ov)
            arm_spec = rig.arm_spec(world.T_flange_camera)
            camera_rate = rt.camera_rate_hz or world.camera.fps
            laser_port = rig.laser_port
        else:
            if cfg.camera is None or cfg.arm is None:
                raise ConfigError(f"{cfg.source}: a real cell needs [camera] and [arm] (or a [sim] section)")
            if task.kind == "points":
                tracker_spec, servo_spec = _real_points(cfg, task, servo)
            else:
                tracker_spec, servo_spec = _real_lines(cfg, task, servo, lines)
            camera_spec = real_camera_spec(cfg)
            arm_spec = real_arm_spec(cfg)
            camera_rate = rt.camera_rate_hz or cfg.camera.fps
            laser_port = cfg.laser.port if cfg.laser is not None else None
            if uses_laser and laser_port is None:
                raise ConfigError(f"{cfg.source}: [laser]: lines.use_laser needs the laser (port = ...)")
        specs = [
            CameraNodeSpec(camera_spec, camera_rate, paced=camera_is_paced(camera_spec), name=f"camera_{cam_name}"),
            TrackerNodeSpec(camera=cam_name, frame_budget_s=1.0 / camera_rate, **tracker_spec),
            ServoNodeSpec(camera=cam_name, max_feature_age_s=rt.max_feature_age_s, rate_hz=camera_rate, **servo_spec),
            ArmNodeSpec(arm_spec, rate_hz=rt.arm_rate_hz, max_data_age_s=rt.max_data_age_s,
                        twist_timeout_s=rt.twist_timeout_s,
                        watch=(f"camera_{cam_name}", "tracker", "servo") + (("laser",) if uses_laser else ())),
        ]
        if laser_port is not None:
            specs.append(LaserNodeSpec(laser_port, on_while_running=uses_laser,
                                       **laser_kwargs(cfg)))  # every configured key reaches the driver
        plan.specs = specs
    except BaseException:
        plan.close()
        raise
    return plan
