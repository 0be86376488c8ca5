"""From a cell configuration to its devices: one place that knows which driver a config means.

Used by the runtime (cell/runtime/plan.py: picklable *specs* the node processes build their drivers from
with :func:`make_camera` / :func:`make_arm`) and by the procedures that drive the devices directly (calibration: :func:`open_devices` gives live
``Arm``, ``Camera`` and ``Laser`` objects, drivers/interfaces.py).

A real cell: drivers.ur.URArm at ``[arm] host``, a USB or OAK camera (``[camera]``), a
drivers.laser.SerialLaser on ``[laser] port``.

A simulated cell (``[sim]``, :class:`SimRig`): the same real drivers against emulators at their real
interfaces: the UR controller emulator (sim/ur_controller.py: RTDE, dashboard and script ports on
loopback) in its own process, the laser firmware emulator (sim/laser_firmware.py) on a pty, and the
synthetic camera (sim/devices/cell_camera.py SimCellCamera) rendering the scenario's world where the emulated arm
really is, with the laser spot drawn only while the firmware's beam is on (sim.laser.LaserBeamLink).
"""

from __future__ import annotations

import contextlib
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from servocell.calibration.errors import CalibrationRefused
from servocell.calibration.laser_line import load_laser_line
from servocell.cell.config import DEFAULT_CONFIG, CellConfig, ConfigError, LinesSection, ServoSection, load_config, load_hand_eye
from servocell.drivers.camera_calibration import CalibrationError, load_intrinsics
from servocell.drivers.interfaces import ArmLimits
from servocell.drivers.laser import SerialLaser
from servocell.drivers.oak_camera import OakCamera  # depthai is imported when an OAK camera starts
from servocell.drivers.ur import URArm
from servocell.drivers.usb_camera import USBCamera
from servocell.servo.geometry import T_from_ur_pose, invert_T, ur_pose_from_T
from servocell.sim.devices.cell_camera import SimCellCamera
from servocell.sim.devices.null_arm import NullArm
from servocell.sim.devices.replay_camera import ReplayCamera
from servocell.sim.laser import LaserBeamLink
from servocell.sim.laser_firmware import LaserFirmwareEmulator
from servocell.sim.scenario import build_world
from servocell.sim.ur_controller import EmulatorProcess


def arm_limits(cfg: CellConfig) -> dict:
    """drivers.interfaces.ArmLimits keyword arguments from ``[arm]`` (defaults without one)."""
    return {} if cfg.arm is None else asdict(cfg.arm.limits())


def real_camera_spec(cfg: CellConfig) -> dict:
    if cfg.camera is None:
        raise ConfigError(f"{cfg.source}: [camera]: a real cell needs a camera section (or a [sim] section)")
    c = cfg.camera
    if c.kind == "sim":
        host, _, port = c.emulator.partition(":")
        return {"camera": "sim", "scenario": c.scenario, "emulator_host": host, "control_port": int(port or 30100),
                "name": c.name, "laser_link": cfg.resolve(c.laser_link)}
    source = c.source if c.source is not None else 0
    if isinstance(source, str) and not source.isdigit() and not source.startswith("/dev/"):
        source = cfg.resolve(source)  # a video file or an image pattern, relative to the config file
    return {"camera": c.kind, "name": c.name, "width": c.width, "height": c.height, "fps": c.fps,
            "encoding": c.encoding, "intrinsics": cfg.resolve(c.intrinsics),
            "source": source, "socket": c.socket, "device_id": c.device_id, "settings": c.settings()}


def real_T_tcp_camera(cfg: CellConfig, required: bool = True) -> np.ndarray | None:
    """The camera in the TCP frame: T_flange_tcp^-1 T_flange_camera, from ``[arm] hand_eye`` (the file
    ``servocell calibrate hand-eye`` writes) and ``[arm] tcp_offset`` (the pendant's TCP)."""
    if cfg.arm is None:
        raise ConfigError(f"{cfg.source}: [arm]: a real cell needs an arm section (or a [sim] section)")
    if cfg.arm.hand_eye is None:
        if not required:
            return None
        raise ConfigError(f"{cfg.source}: arm.hand_eye: the hand-eye file is needed on a real cell "
                          "(servocell calibrate hand-eye --out hand_eye.toml)")
    T_flange_camera = load_hand_eye(cfg.resolve(cfg.arm.hand_eye))
    return invert_T(T_from_ur_pose(cfg.arm.tcp_offset)) @ T_flange_camera


def real_arm_spec(cfg: CellConfig, T_tcp_camera: np.ndarray | None = None) -> dict:
    """URArm parameters; ``T_tcp_camera`` defaults to the configured hand-eye (required then)."""
    T = real_T_tcp_camera(cfg) if T_tcp_camera is None else np.asarray(T_tcp_camera, float)
    a = cfg.arm
    return {"arm": "ur", "host": a.host, "T_tcp_camera": T.tolist(), "limits": arm_limits(cfg),
            "command": a.command, "frequency_hz": a.frequency_hz, "connect_timeout_s": a.connect_timeout_s,
            "watchdog_hz": a.watchdog_hz, "reconnect_after_s": a.reconnect_after_s}


def make_camera(spec: dict):
    """The Camera a camera spec (real_camera_spec, SimRig.camera_spec, or ``{"camera": "replay", ...}``) means."""
    kind = spec["camera"]
    if kind == "sim":
        return SimCellCamera(spec["scenario"], spec["emulator_host"], spec.get("control_port", 30100),
                             spec.get("name", "cam0"), spec.get("overrides"), spec.get("seed"),
                             spec.get("laser_link"), spec.get("fault_link"))  # faults: tests/test_faults.py
    if kind == "replay":
        images = spec.get("images")
        if images is None:
            images = np.load(spec["images_path"], mmap_mode="r")
        return ReplayCamera(images, spec.get("name", "cam0"))
    settings = dict(spec.get("settings") or {})  # [camera]'s settings (CameraSection.settings): the driver's arguments
    if kind == "usb":
        return USBCamera(spec["source"], name=spec.get("name", "cam0"), width=spec.get("width"),
                         height=spec.get("height"), fps=spec.get("fps"), encoding=spec.get("encoding", "mono8"),
                         intrinsics=spec.get("intrinsics"), pace=spec.get("pace", True), **settings)  # a file plays at fps
    if kind == "oak":
        extra = {} if spec.get("search_timeout_s") is None else {"search_timeout_s": spec["search_timeout_s"]}
        return OakCamera(name=spec.get("name", "cam0"), socket=spec.get("socket", "CAM_A"),
                         width=spec.get("width", 640), height=spec.get("height", 480), fps=spec.get("fps", 60.0),
                         encoding=spec.get("encoding", "mono8"), device_id=spec.get("device_id"),
                         intrinsics=spec.get("intrinsics"), **extra, **settings)
    raise ValueError(f"unknown camera kind {kind!r}")


PACED_CAMERAS = ("sim", "replay")  # they give a frame at once on every read: the reader sets the rate


def camera_is_paced(spec: dict) -> bool:
    """True when the camera a spec means gives a frame on every read (the camera node then reads
    it at its rate), False when it streams at its own (a USB or OAK camera: read blocks until the next)."""
    return spec["camera"] in PACED_CAMERAS


def make_arm(spec: dict):
    """The Arm an arm spec (real_arm_spec, SimRig.arm_spec, or ``{"arm": "null"}``) means."""
    if spec["arm"] == "null":
        return NullArm()
    if spec["arm"] == "ur":
        lim = ArmLimits(**spec.get("limits", {}))
        return URArm(spec["host"], lim, T_tcp_camera=np.asarray(spec["T_tcp_camera"], float),
                     command=spec.get("command", "speedl"), frequency=spec.get("frequency_hz"),
                     connect_timeout_s=spec.get("connect_timeout_s", 15.0), watchdog_hz=spec.get("watchdog_hz", 10.0),
                     reconnect_after_s=spec.get("reconnect_after_s", 1.0))
    raise ValueError(f"unknown arm kind {spec['arm']!r}")


def laser_epipolar_line(cfg: CellConfig, lines: LinesSection) -> list[float]:
    """The laser's image line (a, b, c) px from ``lines.laser_line`` (``servocell calibrate laser-line``)."""
    try:
        return list(load_laser_line(cfg.resolve(lines.laser_line)).line)
    except CalibrationRefused as exc:
        raise ConfigError(f"{cfg.source}: lines.laser_line: {exc}") from None


def camera_matrix(cfg: CellConfig, servo: ServoSection) -> np.ndarray:
    """The camera matrix the law uses on a real cell: ``servo.intrinsics``, else ``camera.intrinsics``."""
    if servo.intrinsics is None and cfg.camera.intrinsics is None:
        raise ConfigError(f"{cfg.source}: servo.intrinsics: K_hat is needed (or camera.intrinsics)")
    key = "servo.intrinsics" if servo.intrinsics else "camera.intrinsics"
    try:
        return load_intrinsics(cfg.resolve(servo.intrinsics or cfg.camera.intrinsics)).K
    except (CalibrationError, OSError) as exc:
        raise ConfigError(f"{cfg.source}: {key}: {exc}") from None


def laser_kwargs(cfg: CellConfig) -> dict:
    if cfg.laser is None:
        return {}
    return {"baudrate": cfg.laser.baudrate, "timeout_s": cfg.laser.timeout_s}


class SimRig:
    """The emulated hardware of a ``[sim]`` cell; always close it.

    emulator: sim.ur_controller.EmulatorProcess with the TCP at ``T_start_tcp`` (base frame);
    firmware: sim.laser_firmware.LaserFirmwareEmulator on a pty (``laser_port``), its beam linked to
    the synthetic camera (``beam``)."""

    def __init__(self, cfg: CellConfig, T_start_tcp: np.ndarray, *, laser: bool | None = None) -> None:
        sc = cfg.sim
        if sc is None:
            raise ConfigError(f"{cfg.source}: [sim]: not a simulated cell")
        if not sc.emulate_arm:
            raise ConfigError(f"{cfg.source}: sim.emulate_arm: the simulated camera needs the emulated arm")
        self.cfg = cfg
        self.scenario = sc.scenario
        self.seed = sc.seed
        self.owned: list = []
        self.beam = None
        self.firmware = None
        T = np.asarray(T_start_tcp, float)
        pose = ",".join(f"{v:.9f}" for v in ur_pose_from_T(T))
        try:
            self.emulator = EmulatorProcess(version=sc.controller_version, pose=pose)
            self.owned.append(self.emulator)
            if sc.emulate_laser if laser is None else laser:
                self.beam = LaserBeamLink()
                self.owned.append(self.beam)
                self.firmware = LaserFirmwareEmulator(self.beam).start()
                self.owned.append(self.firmware)
        except BaseException:
            self.close()
            raise

    @property
    def laser_port(self) -> str | None:
        return self.firmware.link if self.firmware is not None else None

    def camera_spec(self, name: str = "cam0", overrides: dict | None = None) -> dict:
        return {"camera": "sim", "scenario": self.scenario, "emulator_host": self.emulator.host,
                "control_port": self.emulator.control_port, "name": name, "seed": self.seed,
                "laser_link": self.beam.path if self.beam is not None else None, "overrides": overrides}

    def arm_spec(self, T_tcp_camera: np.ndarray) -> dict:
        spec = {"arm": "ur", "host": self.emulator.host, "T_tcp_camera": np.asarray(T_tcp_camera, float).tolist(),
                "limits": arm_limits(self.cfg)}
        if self.cfg.arm is not None:
            spec["watchdog_hz"] = self.cfg.arm.watchdog_hz
            spec["reconnect_after_s"] = self.cfg.arm.reconnect_after_s
        return spec

    def close(self) -> None:
        for o in reversed(self.owned):
            with contextlib.suppress(Exception):
                o.close()
        self.owned.clear()


@dataclass
class Devices:
    """Live drivers of a cell (drivers/interfaces.py): ``arm``, ``camera``, ``laser`` (None without
    one); ``truth`` in simulation only (the scenario's world at its start: goal, hand-eye, laser)."""

    arm: object
    camera: object
    laser: object | None
    truth: dict = field(default_factory=dict)
    _closers: list = field(default_factory=list, repr=False)

    def close(self) -> None:
        for c in reversed(self._closers):
            with contextlib.suppress(Exception):
                c()
        self._closers.clear()

    def __enter__(self) -> "Devices":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def open_devices(cfg: CellConfig, *, T_tcp_camera: np.ndarray | None = None, arm: bool = True, laser: bool = True,
                 enable_timeout_s: float = 15.0) -> Devices:
    """Open and start the configured arm (enabled), camera and laser; ``arm`` / ``laser`` False:
    without it (``Devices.arm`` / ``.laser`` None: an operator teaching marks keeps the pendant).

    ``T_tcp_camera``: the frame the arm's ``speed_camera`` moves (default: the configured hand-eye on
    a real cell, the scenario's true hand-eye in simulation; the identity moves the TCP itself, as the
    hand-eye calibration must before it knows the camera)."""
    dev = Devices(None, None, None)
    try:
        if cfg.sim is not None:
            try:
                world = build_world(cfg.sim.scenario, seed=cfg.sim.seed, auto_advance=False, record_history=False)
            except ValueError as exc:
                raise ConfigError(f"{cfg.source}: sim.scenario: {exc}") from None
            rig = SimRig(cfg, world.arm.T_base_tcp, laser=laser)
            dev._closers.append(rig.close)
            dev.truth = {"world": world, "T_flange_camera": world.T_flange_camera.copy(),
                         "T_base_goal": world.T_base_goal.copy(), "emulator": rig.emulator}
            cam_spec = rig.camera_spec(cfg.camera.name if cfg.camera is not None else "cam0")
            arm_spec = rig.arm_spec(world.T_flange_camera if T_tcp_camera is None else T_tcp_camera)
            laser_port = rig.laser_port
        else:
            cam_spec = real_camera_spec(cfg)
            arm_spec = real_arm_spec(cfg, T_tcp_camera) if arm else None
            laser_port = cfg.laser.port if (cfg.laser is not None and laser) else None
        if arm:
            dev.arm = make_arm(arm_spec)
            dev._closers.append(dev.arm.close)
            if not dev.arm.enable(enable_timeout_s):
                st = dev.arm.state()
                raise RuntimeError(f"the arm could not be enabled: {st.status.value} {st.reason}")
        dev.camera = make_camera(cam_spec)
        dev.camera.start()
        dev._closers.append(dev.camera.stop)
        if laser_port is not None:
            dev.laser = SerialLaser(laser_port, **laser_kwargs(cfg))
            dev._closers.append(dev.laser.close)
    except BaseException:
        dev.close()
        raise
    return dev


def resolve_config(path: str | Path | None) -> CellConfig:
    """The config at ``path`` (deploy/sim.toml when None)."""
    return load_config(path or DEFAULT_CONFIG)
