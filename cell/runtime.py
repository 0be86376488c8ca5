"""The cell runtime: a whole cell from one configuration, its nodes in spawned processes (or threads).

:func:`plan_cell` turns a :class:`cell.config.CellConfig` into node specs (cell/nodes.py), the Zenoh
configuration, and the resources the runtime owns (in simulation: the UR controller emulator, which
the real ur-rtde driver in the arm node connects to, and the laser firmware emulator on a pty).
:class:`Cell` starts the nodes, gives the operator commands (arm, pause, resume, stop), watches
health and liveliness, and writes the report.

The simulated cell (``[sim]``):

    sim camera node: owns a sim.World; before each frame it reads the emulator's true TCP pose
        (control channel ``state``), places the flange there (hand-eye from the scenario), renders
    tracker node -> servo core node -> arm node: drivers.ur.URArm -> ur-rtde -> the UR emulator
    laser node: drivers.laser.SerialLaser -> the pty of sim.laser_firmware

Teach / move-away (the procedure of cell/sim_points.py): the runtime puts a local copy of the world at
the goal, teaches the marks (mean of teach_frames renders), moves it to the start pose while a
tracker follows the marks (the matching), and hands the taught marks and their start positions to
the tracker and servo nodes; the emulator starts with the TCP at the start pose.
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing as mp
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from servocell.cell import messages as msg
from servocell.cell.bus import BusConfig, Keys, command_publisher, open_session
from servocell.cell.config import DEFAULT_CONFIG, CellConfig, ConfigError, LinesSection, RuntimeSection, ServoSection, TaskSection, ZenohSection



@dataclass
class CellPlan:
    bus: BusConfig
    specs: list[dict]
    owned: list = field(default_factory=list)  # objects with close(), closed last
    truth: dict = field(default_factory=dict)  # sim only: goal pose, hand-eye, emulator
    runtime: RuntimeSection = field(default_factory=RuntimeSection)
    task: str = "points"

    def close(self) -> None:
        for o in reversed(self.owned):
            with contextlib.suppress(Exception):
                o.close()
        self.owned.clear()


def _sim_teach(world, task: TaskSection):
    """Teach at the goal, move away to the start while tracking (cell/sim_points.py's procedure)."""
    from servocell.cell.sim_points import _interpolate, _teach
    from servocell.tracking.blobs import detect_blobs
    from servocell.tracking.marks import MarkTracker

    T_start = world.T_base_camera
    world.set_camera_pose(world.T_base_goal)
    desired = _teach(world, task.teach_frames)
    if len(desired) < 8:
        raise ConfigError(f"sim.scenario: only {len(desired)} marks found in the desired image (need 8)")
    tracker = MarkTracker(desired)
    tracker.start_at(desired)
    for k in range(1, task.move_away_frames + 1):
        world.set_camera_pose(_interpolate(world.T_base_goal, T_start, k / task.move_away_frames))
        tracker.update(detect_blobs(world.render().image).centroids)
    world.set_camera_pose(T_start)
    return desired, tracker.points.copy()


def _points_law(servo: ServoSection) -> dict:
    return {"z_star_hat": servo.z_star, "gain": tuple(servo.gain), "max_linear_speed": servo.max_linear_speed,
            "max_angular_speed": servo.max_angular_speed, "method": servo.method, "refine": servo.refine,
            "converged_px": servo.converged_px, "converged_frames": servo.converged_frames}


def _lines_law(lines: LinesSection, servo: ServoSection) -> dict:
    return {"mu_u": lines.mu_u, "mu_h": lines.mu_h, "mu_l": lines.mu_l, "activation": lines.activation,
            "translation_law": lines.translation_law, "ramp_s": lines.ramp_s, "use_laser": lines.use_laser,
            "max_laser_dropout_frames": lines.max_laser_dropout_frames, "max_laser_dropout_s": lines.max_laser_dropout_s,
            "max_linear_speed": servo.max_linear_speed, "max_angular_speed": servo.max_angular_speed}


def _laser_line(cfg: CellConfig, lines: LinesSection):
    from servocell.calibration.laser_line import CalibrationRefused, load_laser_line

    try:
        return list(load_laser_line(cfg.resolve(lines.laser_line)).line)
    except CalibrationRefused as exc:
        raise ConfigError(f"{cfg.source}: lines.laser_line: {exc}") from None


def _sim_points(cfg: CellConfig, world, task: TaskSection, servo: ServoSection) -> tuple[dict, dict]:
    """Teach the marks, move away; K_hat coarsened by servo.focal_error_pct (principal point at the centre)."""
    intr = world.camera.intrinsics
    f_hat = 1.0 + servo.focal_error_pct / 100.0
    K_hat = np.array([[intr.fx * f_hat, 0, intr.width / 2.0], [0, intr.fy * f_hat, intr.height / 2.0], [0, 0, 1.0]])
    desired, start_points = _sim_teach(world, task)
    return ({"desired": desired.tolist(), "start_points": np.asarray(start_points).tolist()},
            {"desired": desired.tolist(), "K_hat": K_hat.tolist(), "law": _points_law(servo)})


def _sim_lines(cfg: CellConfig, world, task: TaskSection, servo: ServoSection, lines: LinesSection) -> tuple[dict, dict]:
    """Teach the trihedron's features at the goal (operator clicks simulated), measure k, move away
    while tracking (cell/sim_lines.py's procedure). The camera is calibrated (the paper's assumption)."""
    from servocell.cell.sim_lines import move_away_tracking, teach_lines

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
    epi = _laser_line(cfg, lines) if (lines.use_laser and lines.laser_line) else None
    T_start = world.T_base_camera
    rng = np.random.default_rng(500 + (cfg.sim.seed or 0))
    try:
        taught = teach_lines(world, task.teach_frames, lines.click_noise_px, lines.k_probe_m, lines.concave,
                             lines.use_laser, rng, epi)
        move_away_tracking(world, taught.tracker, T_start, task.move_away_frames)
    except RuntimeError as exc:
        raise ConfigError(f"{cfg.source}: task: teaching the lines failed: {exc}") from None
    intr = world.camera.intrinsics
    tracker = {"task": "lines", "junction_px": taught.tracker.J.tolist(), "ends_px": taught.tracker.E.tolist(),
               "epipolar_line": None if taught.epipolar_line is None else list(taught.epipolar_line),
               "image_size": [intr.width, intr.height]}
    servo_spec = {"task": "lines", "u_star": taught.u_star.tolist(), "h_bar_star": taught.h_bar_star.tolist(),
                  "s_star": taught.s_star, "laser_k": taught.laser_k, "K": world.camera.K.tolist(),
                  "law": _lines_law(lines, servo), "concave": lines.concave}
    return tracker, servo_spec


def _read_desired(cfg: CellConfig, task: TaskSection):
    if task.desired is None:
        raise ConfigError(f"{cfg.source}: task.desired: the taught {'marks' if task.kind == 'points' else 'features'} "
                          "file is required on a real cell (docs/runtime.md)")
    p = Path(cfg.resolve(task.desired))
    try:
        return json.loads(p.read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{cfg.source}: task.desired: cannot read {p}: {exc}") from None


def _real_K(cfg: CellConfig, servo: ServoSection) -> np.ndarray:
    from servocell.drivers.camera_calibration import load_intrinsics

    from servocell.drivers.camera_calibration import CalibrationError

    if servo.intrinsics is None and cfg.camera.intrinsics is None:
        raise ConfigError(f"{cfg.source}: servo.intrinsics: K_hat is needed (or camera.intrinsics)")
    key = "servo.intrinsics" if servo.intrinsics else "camera.intrinsics"
    try:
        return load_intrinsics(cfg.resolve(servo.intrinsics or cfg.camera.intrinsics)).K
    except (CalibrationError, OSError) as exc:
        raise ConfigError(f"{cfg.source}: {key}: {exc}") from None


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
            {"desired": desired.tolist(), "K_hat": _real_K(cfg, servo).tolist(), "law": _points_law(servo)})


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
    epi = _laser_line(cfg, lines) if lines.use_laser else None
    tracker = {"task": "lines", "junction_px": J.tolist(), "ends_px": E.tolist(), "epipolar_line": epi,
               "image_size": list(size)}
    servo_spec = {"task": "lines", "u_star": u.tolist(), "h_bar_star": h.tolist(), "s_star": d["s_star"],
                  "laser_k": d["laser_k"], "K": _real_K(cfg, servo).tolist(), "law": _lines_law(lines, servo),
                  "concave": lines.concave}
    _check_lines_specs(cfg, tracker, servo_spec)
    return tracker, servo_spec


def _check_lines_specs(cfg: CellConfig, tracker: dict, servo_spec: dict) -> None:
    """Build what the lines nodes will build, here: a bad value is a config error, not a node crash."""
    from servocell.servo.line_laws import LineLawConfig, LineServo
    from servocell.tracking.laser_spot import EpipolarLine, LaserSpotDetector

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
    bus = BusConfig(cfg.cell.name, zen.mode, zen.host, base_port or zen.base_port, list(zen.listen),
                    list(zen.connect), zen.shared_memory)
    plan = CellPlan(bus, [], runtime=rt)
    plan.task = task.kind
    cam_name = cfg.camera.name if cfg.camera is not None else "cam0"
    uses_laser = task.kind == "lines" and lines.use_laser
    try:
        if cfg.sim is not None:
            from servocell.cell.devices import SimRig
            from servocell.sim.scenario import build_world

            sc = cfg.sim
            try:
                world = build_world(sc.scenario, seed=sc.seed, auto_advance=False, record_history=False)
            except ValueError as exc:
                raise ConfigError(f"{cfg.source}: sim.scenario: {exc}") from None
            T_start_tcp = world.arm.T_base_tcp.copy()
            if task.kind == "points":
                tracker_spec, servo_spec = _sim_points(cfg, world, task, servo)
            else:
                tracker_spec, servo_spec = _sim_lines(cfg, world, task, servo, lines)
            plan.truth = {"T_base_goal": world.T_base_goal.copy(), "T_flange_camera": world.T_flange_camera.copy(),
                          "scenario": sc.scenario}
            rig = SimRig(cfg, T_start_tcp)
            plan.owned.append(rig)
            plan.truth["emulator"] = rig.emulator
            plan.truth["laser_firmware"] = rig.firmware
            camera_spec = rig.camera_spec(cam_name)
            arm_spec = rig.arm_spec(world.T_flange_camera)
            camera_rate = rt.camera_rate_hz or world.camera.fps
            laser_port = rig.laser_port
        else:
            from servocell.cell.devices import real_arm_spec, real_camera_spec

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
            {"kind": "camera", "name": f"camera_{cam_name}", "camera_spec": camera_spec, "rate_hz": camera_rate},
            {"kind": "tracker", "name": "tracker", "camera": cam_name, "frame_budget_s": 1.0 / camera_rate,
             **tracker_spec},
            {"kind": "servo", "name": "servo", "camera": cam_name, "max_feature_age_s": rt.max_feature_age_s,
             "rate_hz": camera_rate, **servo_spec},
            {"kind": "arm", "name": "arm", "arm_spec": arm_spec, "rate_hz": rt.arm_rate_hz,
             "max_data_age_s": rt.max_data_age_s, "twist_timeout_s": rt.twist_timeout_s,
             "watch": [f"camera_{cam_name}", "tracker", "servo"] + (["laser"] if uses_laser else [])},
        ]
        if laser_port is not None:
            from servocell.cell.devices import laser_kwargs

            specs.append({"kind": "laser", "name": "laser", "port": laser_port, "on_while_running": uses_laser,
                          **laser_kwargs(cfg)})  # every configured key reaches the driver
        plan.specs = specs
    except BaseException:
        plan.close()
        raise
    return plan


class Cell:
    """A running cell: nodes (spawned processes by default), the operator, the monitor.

    Always close it (``with Cell(plan) as cell:``): stop, join or kill every node, close the session,
    close the emulators."""

    def __init__(self, plan: CellPlan, processes: bool | None = None, record: str | None = None) -> None:
        self.plan = plan
        self.record_path = record
        self.recorder = None
        self.processes = plan.runtime.processes if processes is None else processes
        self.keys = Keys(plan.bus.cell)
        self.n = len(plan.specs)
        self.health: dict[str, dict] = {}
        self.alive: set[str] = set()
        self.events: list[str] = []
        self.twists = 0
        self.last_twist: msg.TwistMsg | None = None
        self.converged_at: float | None = None
        self._lock = threading.Lock()
        self._session_cm = None
        self.session = None
        self.procs: dict[str, object] = {}
        self._stops: dict[str, object] = {}
        self._op_seq = 0
        self.t0 = time.monotonic()

    # lifecycle
    def start(self, timeout_s: float = 60.0) -> "Cell":
        try:
            return self._start(timeout_s)
        except BaseException:
            self.close()
            raise

    def _start(self, timeout_s: float) -> "Cell":
        self.plan.bus = self.plan.bus.with_free_ports(self.n + 1)
        bus0 = self.plan.bus.for_node(0, self.n + 1)
        self._session_cm = open_session(bus0)
        self.session = self._session_cm.__enter__()
        s = self.session
        self._subs = [
            s.declare_subscriber(self.keys.health("*"), self._on_health),
            s.declare_subscriber(self.keys.arm_cmd, self._on_twist),
            s.liveliness().declare_subscriber(self.keys.alive("*"), self._on_alive, history=True),
        ]
        self.op_pub = command_publisher(s, self.keys.operator, realtime=True)
        # the operator state is repeated (the newest command seen on the bus, from anyone: a STOP from
        # another terminal or from the arm node is what gets repeated), so a node whose subscription
        # was not yet known when a command was sent still gets it
        self._last_op: tuple | None = None
        self._subs.append(s.declare_subscriber(self.keys.operator, self._on_operator))
        self._op_stop = threading.Event()
        self._op_thread = threading.Thread(target=self._repeat_operator, daemon=True, name="operator-repeat")
        self._op_thread.start()
        if self.record_path:
            from servocell.cell.record import Recorder

            meta = {"cell": self.plan.bus.cell,
                    "specs": [sp for sp in self.plan.specs if sp["kind"] in ("tracker", "servo")]}
            self.recorder = Recorder(s, self.plan.bus.cell, self.record_path, meta)
        ctx = mp.get_context("spawn")
        from servocell.cell.nodes import InProcessNode, node_main

        for i, spec in enumerate(self.plan.specs):
            bus = self.plan.bus.for_node(i + 1, self.n + 1)
            if self.processes:
                stop = ctx.Event()
                p = ctx.Process(target=node_main, args=(spec, bus, stop), name=f"servocell-{spec['name']}", daemon=False)  # the arm node has a child (URArm)
                p.start()
                self.procs[spec["name"]], self._stops[spec["name"]] = p, stop
            else:
                n = InProcessNode(spec, bus)
                n.start()
                self.procs[spec["name"]] = n
        end = time.monotonic() + timeout_s
        names = {sp["name"] for sp in self.plan.specs}
        while time.monotonic() < end:
            with self._lock:
                if names <= self.alive:
                    break
            dead = [k for k, p in self.procs.items() if self.processes and not p.is_alive()]
            if dead:
                raise RuntimeError(f"node(s) {dead} exited during start-up: {self._reasons(dead)}")
            time.sleep(0.05)
        else:
            raise RuntimeError(f"nodes not up within {timeout_s} s: missing {sorted(names - self.alive)}")
        return self

    def _reasons(self, names) -> str:
        return "; ".join(f"{n}: {self.health.get(n, {}).get('reason', '?')}" for n in names)

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.operator(msg.OperatorCommand.STOP, "cell closing")
            time.sleep(0.05)
        if getattr(self, "_op_stop", None) is not None:
            self._op_stop.set()
            self._op_thread.join(2.0)
        for name, p in self.procs.items():
            if self.processes:
                self._stops[name].set()
            else:
                p.stop_event.set()
        for name, p in self.procs.items():
            if self.processes:
                p.join(5.0)
                if p.is_alive():
                    p.kill()
                    p.join(2.0)
            else:
                p.stop(5.0)
        if self.recorder is not None:
            with contextlib.suppress(Exception):
                self.recorder.close()
            self.recorder = None
        if self._session_cm is not None:
            with contextlib.suppress(Exception):
                self._session_cm.__exit__(None, None, None)
            self._session_cm = None
        self.plan.close()

    def __enter__(self) -> "Cell":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def kill(self, name: str) -> None:
        """Kill a node's process (fault injection)."""
        self.procs[name].kill()
        self.events.append(f"{time.monotonic() - self.t0:.3f} s: killed {name}")

    # callbacks
    def _on_health(self, sample) -> None:
        try:
            m = msg.decode(sample.payload.to_bytes(), msg.MsgType.HEALTH)
        except msg.MessageError:
            return
        with self._lock:
            self.health[m.body.info.get("node", "?")] = m.body.info

    def _on_twist(self, sample) -> None:
        try:
            m = msg.decode(sample.payload.to_bytes(), msg.MsgType.TWIST)
        except msg.MessageError:
            return
        with self._lock:
            self.twists += 1
            self.last_twist = m.body
            if m.body.status is msg.TwistStatus.CONVERGED and self.converged_at is None:
                self.converged_at = time.monotonic()

    def _on_alive(self, sample) -> None:
        import zenoh

        node = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                self.alive.discard(node)
                self.events.append(f"{time.monotonic() - self.t0:.3f} s: node {node} went away")
            else:
                self.alive.add(node)

    # operator
    def _on_operator(self, sample) -> None:
        try:
            m = msg.decode(sample.payload.to_bytes(), msg.MsgType.OPERATOR)
        except msg.MessageError:
            return
        with self._lock:
            new = (m.body.command, m.body.reason, m.header.stamp_ns)
            if m.body.command is msg.OperatorCommand.STOP and (self._last_op is None or self._last_op[:2] != new[:2]) \
                    and not m.body.reason.startswith("cell closing"):
                self.events.append(f"{time.monotonic() - self.t0:.3f} s: stop: {m.body.reason}")
            if self._last_op is None or self._last_op[0] is not msg.OperatorCommand.STOP \
                    or m.body.command is msg.OperatorCommand.ARM:
                if self._last_op is None or m.body.command is not msg.OperatorCommand.ARM \
                        or new[2] > self._last_op[2]:
                    self._last_op = new  # after a STOP only a newer ARM replaces it

    def _repeat_operator(self, period_s: float = 0.5) -> None:
        while not self._op_stop.wait(period_s):
            with self._lock:
                last = self._last_op
            if last is not None:
                with contextlib.suppress(Exception):
                    self._op_seq += 1
                    # the original stamp: nodes order commands by it, so a repeat is never "newer"
                    self.op_pub.put(msg.encode_operator(self._op_seq, last[2], last[0], last[1]))

    def operator(self, command: msg.OperatorCommand, reason: str = "") -> None:
        self._op_seq += 1
        self.op_pub.put(msg.encode_operator(self._op_seq, time.monotonic_ns(), command, reason))

    def arm(self) -> None:
        self.converged_at = None
        self.operator(msg.OperatorCommand.ARM, "operator")

    def stop(self, reason: str = "operator") -> None:
        self.operator(msg.OperatorCommand.STOP, reason)

    # truth (sim)
    def true_errors(self) -> dict:
        emu = self.plan.truth.get("emulator")
        if emu is None:
            return {}
        from servocell.servo.geometry import invert_T, rotation_angle

        T_bt = np.array(emu.state()["T_base_tcp"])
        T_bc = T_bt @ self.plan.truth["T_flange_camera"]
        D = invert_T(T_bc) @ self.plan.truth["T_base_goal"]
        return {"translation_error_m": float(np.linalg.norm(D[:3, 3])),
                "rotation_error_deg": float(np.degrees(rotation_angle(D[:3, :3])))}

    def node_health(self, name: str) -> dict:
        with self._lock:
            return dict(self.health.get(name, {}))

    def wait(self, pred, timeout_s: float, poll_s: float = 0.02) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if pred():
                return True
            time.sleep(poll_s)
        return False

    def wait_running(self, timeout_s: float = 30.0) -> bool:
        """Wait until the arm node reports the arm enabled and the cell running."""
        return self.wait(lambda: self.node_health("arm").get("enabled") and
                         self.node_health("arm").get("operator") == "running", timeout_s)

    # the main job
    def run(self, duration_s: float | None = None, exit_on_convergence: bool = True, progress=None,
            enable_timeout_s: float = 30.0) -> dict:
        self.arm()
        t_start = time.monotonic()
        ok = self.wait_running(enable_timeout_s)
        if not ok:
            self.events.append(f"arm not enabled within {enable_timeout_s} s: {self.node_health('arm').get('reason')}")
        next_print = 0.0
        while ok:
            now = time.monotonic()
            if progress is not None and now >= next_print:
                next_print = now + 0.5
                progress(self.progress_line())
            if exit_on_convergence and self.converged_at is not None:
                break
            if duration_s is not None and now - t_start > duration_s:
                break
            if self.node_health("arm").get("operator") == "stopped":
                self.events.append(f"cell stopped: {self.node_health('arm').get('reason')}")
                break
            time.sleep(0.05)
        self.stop("run finished")
        time.sleep(0.3)  # the last health reports
        return self.report(time.monotonic() - t_start)

    def progress_line(self) -> str:
        sv, arm = self.node_health("servo"), self.node_health("arm")
        cam = next((self.node_health(s["name"]) for s in self.plan.specs if s["kind"] == "camera"), {})
        lat = arm.get("latency", {})
        return (f"[{time.monotonic() - self.t0:6.1f} s] cell {arm.get('operator', '?'):8s} law {sv.get('law_status', '?'):9s} "
                f"{sv.get('error_text', 'error ?')}  camera {cam.get('loop', {}).get('rate_hz', 0):5.1f} Hz  "
                f"servo {sv.get('loop', {}).get('rate_hz', 0):5.1f} Hz  arm {arm.get('loop', {}).get('rate_hz', 0):5.1f} Hz  "
                f"latency p50 {lat.get('p50_ms', float('nan')):.1f} ms  {arm.get('reason', '')}")

    def _final_errors(self, sv: dict) -> dict:
        if self.plan.task == "lines":
            return {k: sv.get(k) for k in ("orientation_error_deg", "image_line_error", "laser_error_px", "phase")}
        return {"image_error_px": sv.get("error_px"), "averaged_image_error_px": sv.get("averaged_error_px")}

    def report(self, elapsed_s: float) -> dict:
        with self._lock:
            health = {k: dict(v) for k, v in self.health.items()}
        sv, arm = health.get("servo", {}), health.get("arm", {})
        rep = {
            "converged": self.converged_at is not None,
            "elapsed_s": elapsed_s,
            "task": self.plan.task,
            "final": {**self._final_errors(sv), "law_status": sv.get("law_status"), **self.true_errors()},
            "loops": {k: v.get("loop", {}) for k, v in health.items()},
            "deadline_misses": {k: v.get("loop", {}).get("deadline_misses", 0) for k, v in health.items()},
            "latency": arm.get("latency", {}),
            "malformed": {k: v.get("counters", {}).get("malformed", 0) for k, v in health.items()},
            "stop_events": arm.get("stop_events", []),
            "events": list(self.events),
            "nodes": health,
        }
        emu = self.plan.truth.get("emulator")
        if emu is not None:  # a simulated cell: what the emulated controller saw (program starts, faults)
            with contextlib.suppress(Exception):
                st = emu.state()
                rep["controller"] = {"events": st["events"], "watchdog_trips": st["watchdog_trips"]}
        return rep
