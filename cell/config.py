"""The cell's TOML configuration: which devices, where, with which parameters.

    [cell]            name = "lab"
    [arm]             kind = "ur", host = "192.168.1.10", command = "speedl", frequency_hz = 500
    [camera]          kind = "usb" | "oak", source = "/dev/video0", width, height, fps, intrinsics = "cam.yaml",
                      settings: fourcc, buffer_size, gain (usb); exposure_s, auto_exposure, autofocus, focus
                      (usb, oak); iso (oak): a key on a kind it does not apply to is an error
    [laser]           port = "/dev/ttyUSB0", baudrate = 115200

Optional sections read by ``servocell run`` (cell/runtime/plan.py, docs/runtime.md):

    [zenoh]           mode = "peer", host = "127.0.0.1", base_port = 17447, connect / listen, shared_memory
    [task]            kind = "points", desired = "taught.json" (real cell), teach_frames, move_away_frames
    [servo]           z_star, gain, max_linear_speed, max_angular_speed, method, refine, estimator_impl,
                      converged_px, ...
    [lines]           the lines task: mu_u, mu_h, mu_l, activation, use_laser, laser_line = "laser_line.toml"
    [runtime]         arm_rate_hz, max_feature_age_s, max_data_age_s, camera_rate_hz, processes, ...
    [sim]             scenario, emulated arm (the UR controller emulator) and laser (pty firmware),
                      image_scale (the synthetic camera shrunk by a whole factor: deploy/sim-fast.toml)

Every section is optional except [cell]; unknown keys are errors (a typo must not be silently
ignored next to a robot). Every value a node would crash on is refused here, before anything starts
(no infinity or NaN anywhere, gains and rates > 0, the laws' parameters through servo/params.py,
an emulator version the emulator knows, the workspace box in order), and a real arm (an [arm]
without an emulating [sim]) must arm a controller watchdog of at least MIN_REAL_WATCHDOG_HZ. Errors name the file, the key and the problem.

The law sections' defaults are those of servo/params.py (TwoHalfDParams, LineLawParams) and the
[arm] limits' those of drivers.interfaces.ArmLimits; the sections produce these dataclasses
(``ServoSection.params()``, ``LinesSection.params(servo)``, ``ArmSection.limits()``).
"""

from __future__ import annotations

import sys
from importlib import resources
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, StrictBool, ValidationError, field_validator, model_validator

from servocell.drivers.interfaces import ArmLimits
from servocell.servo.control import AdaptiveGain
from servocell.servo.params import LineLawParams, TwoHalfDParams

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


SHIPPED_CONFIG_DIR = Path(str(resources.files("servocell").joinpath("deploy")))  # package data
DEFAULT_CONFIG = SHIPPED_CONFIG_DIR / "sim.toml"  # the whole cell in simulation


class ConfigError(ValueError):
    """A bad cell configuration; the message names the file and the key."""


# a real controller stops the program after 1/watchdog_hz s without input: at the speed limit the
# arm travels max_linear_speed * (1/watchdog_hz + its stop time) after the client dies (docs/ur.md)
MIN_REAL_WATCHDOG_HZ = 10.0
EMULATED_CONTROLLERS = {3: "CB3, 125 Hz", 5: "e-Series, 500 Hz"}  # major version -> what sim.ur_controller emulates


ARM_LIMITS = ArmLimits()  # the defaults of [arm]'s limits
POINTS_LAW = TwoHalfDParams()  # the defaults of [servo]
LINES_LAW = LineLawParams()  # the defaults of [lines]' law keys


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)  # inf and nan are never a setting


class CellSection(_Strict):
    name: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_\-]+$")


class ArmSection(_Strict):
    kind: Literal["ur"] = "ur"
    host: str = Field(min_length=1)
    command: Literal["speedl", "servol"] = "speedl"
    frequency_hz: float | None = Field(default=None, gt=0, le=500)
    # the driver's limits (drivers.interfaces.ArmLimits)
    max_linear_speed: float = Field(default=ARM_LIMITS.max_linear_speed, gt=0, le=1.0)  # m/s
    max_angular_speed: float = Field(default=ARM_LIMITS.max_angular_speed, gt=0, le=3.2)  # rad/s
    workspace_min: tuple[float, float, float] = ARM_LIMITS.workspace_min  # m, base frame
    workspace_max: tuple[float, float, float] = ARM_LIMITS.workspace_max
    max_linear_accel: float = Field(default=ARM_LIMITS.max_linear_accel, gt=0, le=10.0)  # m/s^2
    max_angular_accel: float = Field(default=ARM_LIMITS.max_angular_accel, gt=0, le=40.0)  # rad/s^2
    command_timeout_s: float = Field(default=ARM_LIMITS.command_timeout_s, gt=0, le=1.0)
    state_timeout_s: float = Field(default=ARM_LIMITS.state_timeout_s, gt=0, le=1.0)
    connect_timeout_s: float = Field(default=10.0, gt=0)
    watchdog_hz: float = Field(default=10.0, ge=2.0, le=500)  # the controller stops the program without input for 1/f s
    # state not advancing for this long (or the connection dropped): the client process is restarted
    reconnect_after_s: float = Field(default=1.0, gt=0, le=30.0)
    # the camera on the flange: the file `servocell calibrate hand-eye` writes ([hand_eye] translation
    # (m), rotation_deg (theta-u) of T_flange_camera), relative to this config file
    hand_eye: str | None = None
    # the TCP configured on the pendant, as UR writes it: x, y, z (m), rx, ry, rz (rotation vector, rad)
    tcp_offset: tuple[float, float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    @model_validator(mode="after")
    def _timeouts_in_order(self):
        if self.reconnect_after_s <= self.state_timeout_s:
            raise ValueError(f"reconnect_after_s ({self.reconnect_after_s}) must be longer than state_timeout_s "
                             f"({self.state_timeout_s}): a stale stream is stopped first, then reconnected")
        self.limits()  # e.g. workspace_min < workspace_max
        return self

    def worst_case_travel_m(self) -> float:
        """How far the TCP can travel after its RTDE client dies at the speed limit (a bound):
        v (1/watchdog_hz + v / a), v = max_linear_speed, a = max_linear_accel: the controller's
        watchdog stops the program after 1/watchdog_hz s without input, then the arm decelerates
        (at a, or faster: the bound counts the stop time at full speed). docs/ur.md."""
        v = self.max_linear_speed
        return v * (1.0 / self.watchdog_hz + v / self.max_linear_accel)

    def limits(self) -> ArmLimits:
        """The limits the arm driver enforces."""
        return ArmLimits(max_linear_speed=self.max_linear_speed, max_angular_speed=self.max_angular_speed,
                         max_linear_accel=self.max_linear_accel, max_angular_accel=self.max_angular_accel,
                         workspace_min=tuple(self.workspace_min), workspace_max=tuple(self.workspace_max),
                         command_timeout_s=self.command_timeout_s, state_timeout_s=self.state_timeout_s)


def load_hand_eye(path: str | Path):
    """T_flange_camera (4x4) from a `servocell calibrate hand-eye` file."""
    import numpy as np

    from servocell.servo.geometry import T_from_thetau

    p = Path(path)
    try:
        he = tomllib.loads(p.read_text())["hand_eye"]
        t, r = he["translation"], he["rotation_deg"]
    except FileNotFoundError:
        raise ConfigError(f"{p}: no such hand-eye file (run servocell calibrate hand-eye)") from None
    except (KeyError, TypeError, ValueError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{p}: not a hand-eye file ([hand_eye] translation, rotation_deg): {exc}") from None
    if not all(isinstance(v, list) and len(v) == 3 and all(
            isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x) for x in v) for v in (t, r)):
        raise ConfigError(f"{p}: hand_eye.translation and rotation_deg must be 3 finite numbers each, "
                          f"got {t!r} and {r!r}")
    return T_from_thetau(t, np.radians(r))


# the [camera] settings and the kinds of camera each applies to (any other kind: an error naming the key)
CAMERA_SETTING_KINDS = {
    "fourcc": ("usb",), "buffer_size": ("usb",), "gain": ("usb",),
    "auto_exposure": ("usb", "oak"), "exposure_s": ("usb", "oak"), "iso": ("oak",),
    "autofocus": ("usb", "oak"), "focus": ("usb", "oak"),
}
_SETTING_HINTS = {("gain", "oak"): " (an OAK's sensitivity is iso, with exposure_s)",
                  ("iso", "usb"): " (a USB camera's sensitivity is gain)"}
MIN_EXPOSURE_S = {"usb": 1e-4, "oak": 1e-6}
KNOWN_FOURCCS = ("MJPG", "YUYV", "YUY2", "UYVY", "GREY", "Y800", "Y16 ", "NV12", "H264", "RGB3", "BGR3")


class CameraSection(_Strict):
    # usb, oak: the lab's cameras. sim: the synthetic camera rendering `scenario` where the UR
    # controller emulator at `emulator` ("HOST" or "HOST:CONTROL_PORT", python -m servocell.sim.ur_controller)
    # really is: a rehearsal of the real-cell path (taught file, hand-eye file, drivers) on emulators
    kind: Literal["usb", "oak", "sim"]
    name: str = "camera"
    source: str | int | None = None  # usb: index, /dev/videoN, a video file or an image pattern
    device_id: str | None = None  # oak: MX id / IP; None = the first device
    socket: str = "CAM_A"  # oak
    width: int = Field(default=640, gt=0)
    height: int = Field(default=480, gt=0)
    fps: float = Field(default=60.0, gt=0)
    encoding: Literal["mono8", "bgr8"] = "mono8"
    intrinsics: str | None = None  # calibration file (usb); oak: without it, from the device (frames' transformation, calibration)
    scenario: str | None = None  # sim
    emulator: str | None = None  # sim
    laser_link: str | None = None  # sim: the beam flag file of `python -m servocell.sim.laser_firmware --beam FILE`
    # the camera's settings (docs/cameras.md; which kind each applies to: CAMERA_SETTING_KINDS). Unset:
    # the device keeps its own. `servocell doctor` prints what the device accepted.
    fourcc: str | None = None  # usb: pixel format, e.g. "MJPG" (compressed: the high rates over USB 2), "YUYV"
    buffer_size: int | None = Field(default=None, ge=1, le=10)  # usb: V4L2 buffers (OpenCV's at most 10; driver's default 1)
    gain: float | None = Field(default=None, ge=0)  # usb: V4L2 gain, in the device's units (doctor shows its answer)
    auto_exposure: StrictBool | None = None  # usb, oak: true: the camera's auto exposure; false: hold the exposure it has
    exposure_s: float | None = Field(default=None, gt=0)  # usb, oak: a fixed exposure time, s (auto exposure off)
    iso: int | None = Field(default=None, ge=100, le=1600)  # oak: the sensitivity that goes with exposure_s
    autofocus: StrictBool | None = None  # usb, oak: true: continuous autofocus; false: the lens stays where it is
    focus: int | None = Field(default=None, ge=0)  # usb: V4L2 focus_absolute (device units); oak: lens position 0-255 (focus lock)

    @field_validator(*CAMERA_SETTING_KINDS)
    @classmethod
    def _setting_applies(cls, v, info):
        kind = info.data.get("kind")  # absent when kind itself was refused
        name = info.field_name
        kinds = CAMERA_SETTING_KINDS[name]
        if kind is not None and kind not in kinds:
            which = " or ".join(repr(k) for k in kinds)
            raise ValueError(f"applies to a camera of kind = {which} only, and this one is kind = {kind!r}"
                             + _SETTING_HINTS.get((name, kind), ""))
        if name == "exposure_s" and kind in MIN_EXPOSURE_S and v < MIN_EXPOSURE_S[kind]:
            raise ValueError(f"{v:g} s is shorter than {'a USB' if kind == 'usb' else 'an OAK'} camera can expose "
                             f"({MIN_EXPOSURE_S[kind]:g} s: "
                             + ("V4L2's exposure_time_absolute counts 100 us)" if kind == "usb" else "1 us)"))
        if name == "focus" and kind == "oak" and v > 255:
            raise ValueError(f"{v} is not an OAK lens position (0-255)")
        if name == "fourcc":
            if not (len(v) == 4 and v.isascii() and v.isprintable()):
                raise ValueError(f"{v!r} is not a FOURCC: 4 characters, e.g. 'MJPG', 'YUYV', 'GREY' ('Y16 ' with its space)")
            if v != v.upper() and v.upper() in KNOWN_FOURCCS:
                raise ValueError(f"{v!r}: V4L2 pixel formats are case-sensitive: did you mean {v.upper()!r}?")
        return v

    @model_validator(mode="after")
    def _sim_needs(self):
        if self.kind == "sim":
            if not self.scenario or not self.emulator:
                raise ValueError("kind = 'sim' needs scenario and emulator (the UR emulator's host[:control_port])")
            port = self.emulator.partition(":")[2]
            if port and not (port.isdigit() and 0 < int(port) < 65536):
                raise ValueError(f"emulator: {self.emulator!r}: the control port must be a number 1-65535")
        return self

    @model_validator(mode="after")
    def _settings_agree(self):
        if self.exposure_s is not None:
            if self.auto_exposure:
                raise ValueError(f"exposure_s = {self.exposure_s:g} is a fixed exposure and auto_exposure = true asks "
                                 "for the camera's own: drop one of them")
            if self.exposure_s > 1.0 / self.fps:
                raise ValueError(f"exposure_s = {self.exposure_s:g} is longer than a frame at fps = {self.fps:g} "
                                 f"({1.0 / self.fps:.4g} s): the camera would lower its frame rate")
        if self.kind == "oak" and (self.exposure_s is None) != (self.iso is None):
            given, missing = ("exposure_s", "iso") if self.iso is None else ("iso", "exposure_s")
            raise ValueError(f"{given} needs {missing} on an OAK camera: depthai's manual exposure sets the exposure "
                             "time and the ISO together (setManualExposure(us, iso)): give both")
        if self.focus is not None and self.autofocus:
            raise ValueError(f"focus = {self.focus} fixes the lens and autofocus = true moves it: drop one of them")
        return self

    def settings(self) -> dict:
        """The settings this section asks of the camera (the keys given), for cell.devices.make_camera."""
        return {k: getattr(self, k) for k in CAMERA_SETTING_KINDS if getattr(self, k) is not None}

    @field_validator("source")
    @classmethod
    def _source(cls, v):
        if isinstance(v, str) and not v:
            raise ValueError("must not be empty")
        return v


class LaserSection(_Strict):
    port: str = Field(min_length=1)
    baudrate: int = Field(default=115200, gt=0)
    timeout_s: float = Field(default=0.2, gt=0)


class ZenohSection(_Strict):
    mode: Literal["peer", "client"] = "peer"
    host: str = "127.0.0.1"  # loopback mesh: node i listens on tcp/<host>:<base_port + i>
    base_port: int = Field(default=17447, gt=0, lt=65000)
    connect: list[str] = []  # explicit endpoints (e.g. a router's); replaces the loopback mesh
    listen: list[str] = []
    shared_memory: bool = True
    # "mtls" (default): every session authenticates with the cell's certificates and enforces the
    # cell's access control (cell/runtime/security.py); "none": plain TCP, anyone who reaches an
    # endpoint may command the arm -- loopback only, for comparisons (bench/latency.py)
    security: Literal["mtls", "none"] = "mtls"
    # the cell's keys (`servocell keys init --cell NAME DIR`; relative to this file); none on a
    # one-host cell: ephemeral keys for each run
    keys: str | None = None

    @model_validator(mode="after")
    def _endpoints_are_authenticated(self):
        from servocell.cell.runtime.security import is_loopback  # no Zenoh, no cryptography

        hosts = [self.host] + [_endpoint_host(e) for e in (*self.connect, *self.listen)]
        remote = [h for h in hosts if not is_loopback(h)]
        if self.security == "none":
            if remote:
                raise ValueError(f"security = \"none\" with an endpoint that is not loopback ({remote[0]}): "
                                 "anyone on that network could command the arm; set security = \"mtls\" and "
                                 "keys = DIR (servocell keys init --cell NAME DIR)")
            return self
        if (remote or self.mode == "client") and self.keys is None:
            raise ValueError(f"a cell reached over the network ({', '.join(remote) or 'mode = client'}) needs its "
                             "keys for mTLS: add keys = \"DIR\" (create them with servocell keys init --cell NAME DIR)")
        for e in (*self.connect, *self.listen):
            if not e.startswith("tls/"):
                raise ValueError(f"endpoint {e!r}: with security = \"mtls\" every endpoint is tls/HOST:PORT")
        return self


def _endpoint_host(endpoint: str) -> str:
    """The host of a Zenoh endpoint such as tls/192.168.1.20:7447 or tcp/[::1]:7447."""
    addr = endpoint.split("/", 1)[-1].split("#", 1)[0]
    return addr.rsplit(":", 1)[0] if ":" in addr else addr


class TaskSection(_Strict):
    kind: Literal["points", "lines"] = "points"
    # real cell: points: the taught marks (JSON list of [x, y] px); lines: the taught features (JSON
    # object, docs/runtime.md). The sim teaches at the goal.
    desired: str | None = None
    teach_frames: int = Field(default=30, ge=1)
    move_away_frames: int = Field(default=120, ge=1)


class ServoSection(_Strict):
    """[servo]: the 2 1/2 D law ([MC00]; servo.params.TwoHalfDParams: units, equations, defaults) and
    the servo core's speed limits (the lines law is saturated by them too)."""

    z_star: float = Field(default=POINTS_LAW.z_star_hat, ge=0.05, le=5.0)  # m: a value in mm (500) would be refused
    gain: tuple[float, float, float] = POINTS_LAW.spec()["gain"]  # adaptive gain: at zero, at infinity, slope
    max_linear_speed: float = Field(default=POINTS_LAW.max_linear_speed, gt=0, le=1.0)
    max_angular_speed: float = Field(default=POINTS_LAW.max_angular_speed, gt=0, le=3.2)
    method: Literal["hl", "vp", "el"] = POINTS_LAW.method
    refine: bool = POINTS_LAW.refine
    estimator_impl: Literal["compiled", "numpy"] = POINTS_LAW.estimator_impl  # servo.estimation.set_implementation
    converged_px: float = Field(default=POINTS_LAW.converged_px, gt=0)
    converged_frames: int = Field(default=POINTS_LAW.converged_frames, ge=1)
    intrinsics: str | None = None  # K_hat file (real cell); the sim uses the scenario's, coarsened
    # sim: K_hat focal = (1 + pct/100) x true, principal point at the centre (-100: a zero focal length)
    focal_error_pct: float = Field(default=20.0, gt=-100.0)

    @field_validator("gain")
    @classmethod
    def _gain(cls, v):
        AdaptiveGain(*v)  # each > 0, at zero >= at infinity ([MC00] eq. 9; servo/params.py)
        return v

    @model_validator(mode="after")
    def _law(self):
        try:
            self.params()  # every check of servo.params.TwoHalfDParams
        except ValueError as exc:  # named by the [servo] key, not the dataclass field
            raise ValueError(str(exc).replace("TwoHalfDParams.z_star_hat", "z_star")
                             .replace("TwoHalfDParams.", "")) from None
        return self

    def params(self) -> TwoHalfDParams:
        """The law's parameters (the keys not in [servo] keep TwoHalfDParams' defaults)."""
        return TwoHalfDParams(z_star_hat=self.z_star, gain=AdaptiveGain(*self.gain), method=self.method,
                              refine=self.refine, max_linear_speed=self.max_linear_speed,
                              max_angular_speed=self.max_angular_speed, converged_px=self.converged_px,
                              converged_frames=self.converged_frames, estimator_impl=self.estimator_impl)


class LinesSection(_Strict):
    """The lines task ([AEH01]): the line law's gains and activation (servo.params.LineLawParams: units,
    equations, defaults), the laser depth control, and how the features are taught."""

    mu_u: float = Field(default=LINES_LAW.mu_u, gt=0, le=10)  # rotation gain, 1/s (eq. 43)
    mu_h: float = Field(default=LINES_LAW.mu_h, gt=0, le=10)  # translation gain (eq. 49 / 47)
    mu_l: float = Field(default=LINES_LAW.mu_l, gt=0, le=10)  # depth gain with the measured k (eq. 53)
    activation: Literal["sequential", "simultaneous"] = LINES_LAW.activation
    translation_law: Literal["trihedron", "general"] = LINES_LAW.translation_law
    ramp_s: float = Field(default=LINES_LAW.ramp_s, gt=0, le=30)  # simultaneous: smooth transition time
    use_laser: bool = LINES_LAW.use_laser  # depth from the laser spot (section 4.2); False: 5 of 6 dof
    laser_line: str | None = None  # `servocell calibrate laser-line` file; the sim uses the true line without one
    concave: bool = True  # the trihedron seen from inside (section 4.4 sign rule)
    click_noise_px: float = Field(default=2.0, ge=0, le=10)  # sim: the operator's clicks on the edges
    k_probe_m: float = Field(default=0.01, gt=0, le=0.05)  # the +-jog that measures k at teach time
    # depth phase: frames without the spot held, and at most this long
    max_laser_dropout_frames: int = Field(default=LINES_LAW.max_laser_dropout_frames, ge=0, le=30)
    max_laser_dropout_s: float = Field(default=LINES_LAW.max_laser_dropout_s, ge=0, le=1.0)

    def params(self, servo: ServoSection, laser_k: float | None = None) -> LineLawParams:
        """The law's parameters, saturated by [servo]'s speed limits; ``laser_k``: the k measured at
        teach time (the law needs it with use_laser)."""
        return LineLawParams(mu_u=self.mu_u, mu_h=self.mu_h, mu_l=self.mu_l, activation=self.activation,
                             translation_law=self.translation_law, ramp_s=self.ramp_s, use_laser=self.use_laser,
                             laser_k=laser_k, max_laser_dropout_frames=self.max_laser_dropout_frames,
                             max_laser_dropout_s=self.max_laser_dropout_s,
                             max_linear_speed=servo.max_linear_speed, max_angular_speed=servo.max_angular_speed)


class RuntimeSection(_Strict):
    processes: bool = True  # every node in a spawned process (False: threads of one process)
    camera_rate_hz: float | None = Field(default=None, gt=0, le=240)
    arm_rate_hz: float = Field(default=125.0, gt=0, le=500)
    max_feature_age_s: float = Field(default=0.05, gt=0, le=1.0)  # servo core: older -> zero twist
    max_data_age_s: float = Field(default=0.06, gt=0, le=1.0)  # arm node: twist data older -> stop
    twist_timeout_s: float = Field(default=0.05, gt=0, le=1.0)  # arm node: no twist for this long -> stop
    duration_s: float | None = Field(default=None, gt=0)
    exit_on_convergence: bool = True


class SimSection(_Strict):
    scenario: str = "pure_rotation"
    seed: int | None = None
    emulate_arm: bool = True  # the UR controller emulator, driven through the real ur-rtde driver
    emulate_laser: bool = True  # the laser firmware emulator on a pty
    controller_version: str = "5.11.1"
    # the synthetic camera's image shrunk by a whole factor n (image_scale = 1/n): width, height, fx,
    # fy, cx, cy of the scenario's camera times image_scale (deploy/sim-fast.toml: 0.5, 320x240)
    image_scale: float = Field(default=1.0, gt=0, le=1.0)

    @field_validator("image_scale")
    @classmethod
    def _whole_factor(cls, v: float) -> float:
        n = round(1.0 / v)
        if not (1 <= n <= 8 and abs(n * v - 1.0) < 1e-9):
            raise ValueError(f"{v!r} must be 1/n for a whole n from 1 to 8 (1, 0.5, 0.25, ...): the image "
                             "shrinks by a whole factor")
        return v

    def camera_overrides(self, camera) -> dict:
        """The scenario overrides of image_scale for the scenario's camera (sim.scenario.CameraSpec):
        {} at 1; raises ValueError naming sim.image_scale if the image is not a whole number of pixels."""
        if self.image_scale == 1.0:
            return {}
        s = self.image_scale
        w, h = camera.width * s, camera.height * s
        if abs(w - round(w)) > 1e-9 or abs(h - round(h)) > 1e-9:
            raise ValueError(f"sim.image_scale = {s:g}: the scenario's {camera.width}x{camera.height} image is "
                             "not a whole number of pixels at that scale")
        return {"camera": {"fx": camera.fx * s, "fy": camera.fy * s, "cx": camera.cx * s, "cy": camera.cy * s,
                           "width": round(w), "height": round(h)}}

    @field_validator("controller_version")
    @classmethod
    def _version(cls, v: str) -> str:
        parts = v.split(".")
        if not (2 <= len(parts) <= 4 and all(p.isdigit() for p in parts)) or int(parts[0]) not in EMULATED_CONTROLLERS:
            known = ", ".join(f"{major}.x.y ({what})" for major, what in EMULATED_CONTROLLERS.items())
            raise ValueError(f"{v!r} is not a controller version the emulator knows: {known}, e.g. \"5.11.1\"")
        return v


class CellConfig(_Strict):
    cell: CellSection
    arm: ArmSection | None = None
    camera: CameraSection | None = None
    laser: LaserSection | None = None
    zenoh: ZenohSection | None = None
    task: TaskSection | None = None
    servo: ServoSection | None = None
    lines: LinesSection | None = None
    runtime: RuntimeSection | None = None
    sim: SimSection | None = None
    source: str = "<dict>"

    @model_validator(mode="after")
    def _whole_cell(self):
        if self.lines is not None:
            try:
                self.lines.params(self.servo or ServoSection())  # every check of servo.params.LineLawParams
            except ValueError as exc:
                raise ValueError(f"lines: {str(exc).replace('LineLawParams.', '')}") from None
        if self.real_arm:
            _check_real_arm(self.arm)
        return self

    @property
    def real_arm(self) -> bool:
        """An [arm] that is a real controller (no [sim] emulating it)."""
        return self.arm is not None and (self.sim is None or not self.sim.emulate_arm)

    def resolve(self, path: str | None) -> str | None:
        """A path from the file, relative to the file's folder."""
        if path is None:
            return None
        p = Path(path)
        return str(p if p.is_absolute() or self.source.startswith("<") else Path(self.source).parent / p)


def _check_real_arm(arm: ArmSection) -> None:
    """What a real arm must have that an emulated one may do without: a controller watchdog that stops
    it quickly after its client died (the default workspace box, drivers.interfaces.ArmLimits, stops
    at the base's plane; a box reaching lower must be written in [arm])."""
    if arm.watchdog_hz < MIN_REAL_WATCHDOG_HZ:
        travel = arm.worst_case_travel_m()
        raise ValueError(f"arm.watchdog_hz = {arm.watchdog_hz:g}: a real arm needs >= {MIN_REAL_WATCHDOG_HZ:g} Hz "
                         f"(after a dead client it would move {1.0 / arm.watchdog_hz:.2f} s, up to {travel * 1000:.0f} mm "
                         f"at max_linear_speed = {arm.max_linear_speed:g} m/s; docs/ur.md)")


def _problem(error: dict) -> str:
    """One pydantic error as "section.key: what is wrong" (a whole-cell check names its key itself)."""
    msg = error["msg"].removeprefix("Value error, ")
    where = ".".join(str(p) for p in error["loc"])
    return f"{where}: {msg}" if where else msg


def config_from_dict(data: dict, source: str = "<dict>") -> CellConfig:
    try:
        return CellConfig.model_validate({**data, "source": source})
    except ValidationError as exc:
        problems = "; ".join(_problem(e) for e in exc.errors())
        raise ConfigError(f"{source}: {problems}") from None


def shipped_configs() -> list[str]:
    """The names of the configurations that ship with servocell (the repository's deploy/ folder)."""
    return sorted(p.stem for p in SHIPPED_CONFIG_DIR.glob("*.toml"))


def shipped_config(name: str) -> Path:
    """The shipped configuration ``name`` ("sim", "sim-lines", ...; ".toml" optional)."""
    p = SHIPPED_CONFIG_DIR / (name if name.endswith(".toml") else f"{name}.toml")
    if not p.is_file():
        raise ConfigError(f"{name}: no shipped configuration of that name (shipped: {', '.join(shipped_configs())})")
    return p


def load_config(path: str | Path) -> CellConfig:
    """The cell configuration in the file ``path``; a name without a directory that is no file here
    ("sim-lines", "deploy/sim-lines.toml" outside the checkout) is looked up among the shipped ones."""
    p = Path(path)
    if not p.is_file():
        name = p.name if p.name.endswith(".toml") else f"{p.name}.toml"  # "workcell.example" too
        if p.parent in (Path("."), Path("deploy")) and (SHIPPED_CONFIG_DIR / name).is_file():
            p = SHIPPED_CONFIG_DIR / name
        else:
            raise ConfigError(f"{p}: no such configuration file (shipped configurations: "
                              f"{', '.join(shipped_configs())})")
    try:
        data = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    return config_from_dict(data, str(p))
