"""Scenarios: a scene, a camera, a start pose relative to the goal, image effects, a seed.

``sim/scenarios/<name>.toml`` files are validated with pydantic (unknown or missing keys and wrong
shapes are errors naming the file and the key). :func:`load_scenario` accepts a bare name or a
path; :func:`build_world` makes a :class:`sim.world.World` with the camera placed at the goal pose,
records it as the goal, then moves the camera to the start pose.

Start pose convention: ``start.translation`` (m) is the position of the start camera's optical
centre in the desired (goal) camera frame, ``start.rotation_deg`` the theta-u vector (degrees) of
the start camera's orientation in that frame, i.e. ``T_goal_start = (R(rotation), translation)``.
The papers' displacement (X = R X* + t, current from desired) is its inverse: T_start_goal.
"""

from __future__ import annotations

import copy
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BeforeValidator, Field, ValidationError, field_validator

from servocell.drivers.interfaces import ArmLimits, CameraIntrinsics
from servocell.servo.params import LineLawParams
from servocell.servo.geometry import T_from_thetau, invert_T
from servocell.sim.arm import SimArm
from servocell.sim.camera import ImageEffects, SyntheticCamera
from servocell.sim.laser import SimLaser
from servocell.sim.scene import (SCENES_DIR, PoseSpec, Scene, SceneError, StrictModel, Vec3, format_validation_error, read_toml,
                       resolve, scene_from_dict)
from servocell.sim.world import World

SCENARIOS_DIR = Path(str(resources.files("servocell.sim").joinpath("scenarios")))  # package data

ScenarioError = SceneError  # same exception type for scene and scenario files

PosFloat = Annotated[float, Field(gt=0.0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Field(ge=0.0, allow_inf_nan=False)]


def _dist(v: Any) -> list[float]:
    if not isinstance(v, (list, tuple)) or len(v) not in (4, 5, 8):
        n = len(v) if isinstance(v, (list, tuple)) else v
        raise ValueError(f"must be 4, 5 or 8 numbers (k1, k2, p1, p2[, k3[, k4, k5, k6]]), got {n}")
    if not all(isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x) for x in v):
        raise ValueError(f"must be finite numbers, got {v!r}")
    return [float(x) for x in v]


class CameraSpec(StrictModel):
    fx: PosFloat
    fy: PosFloat
    cx: Annotated[float, Field(allow_inf_nan=False)]
    cy: Annotated[float, Field(allow_inf_nan=False)]
    width: Annotated[int, Field(gt=0, le=8192)]
    height: Annotated[int, Field(gt=0, le=8192)]
    distortion: Annotated[list[float], BeforeValidator(_dist)] = [0.0, 0.0, 0.0, 0.0, 0.0]
    fps: PosFloat = 60.0
    encoding: Literal["mono8", "bgr8"] = "mono8"
    supersample: Annotated[int, Field(ge=1, le=16)] = 4
    name: str = "sim_camera"
    timestamps: Literal["sim", "monotonic"] = "sim"  # frame stamps: simulated clock or host monotonic

    def intrinsics(self) -> CameraIntrinsics:
        return CameraIntrinsics(self.fx, self.fy, self.cx, self.cy, self.width, self.height, tuple(self.distortion))


class RelPoseSpec(StrictModel):
    """A pose as translation (m) + theta-u rotation (degrees)."""

    translation: Vec3 = [0.0, 0.0, 0.0]
    rotation_deg: Vec3 = [0.0, 0.0, 0.0]

    def matrix(self) -> np.ndarray:
        return T_from_thetau(np.array(self.translation), np.radians(self.rotation_deg))


class EffectsSpec(StrictModel):
    noise_sigma: NonNegFloat = 0.0
    blur_sigma: NonNegFloat = 0.0
    gain: NonNegFloat = 1.0

    def effects(self) -> ImageEffects:
        return ImageEffects(self.noise_sigma, self.blur_sigma, self.gain)


class LaserSpec(StrictModel):
    """The laser ray in the camera frame (origin in m, direction any non-zero vector)."""

    origin: Vec3
    direction: Vec3
    on: bool = True
    spot_sigma_px: PosFloat = 1.5
    spot_peak: Annotated[float, Field(ge=0.0, le=1e4)] = 255.0

    @field_validator("direction")
    @classmethod
    def _nonzero(cls, v):
        if np.linalg.norm(v) < 1e-9:
            raise ValueError("must be a non-zero vector")
        return v


class ArmSpec(StrictModel):
    latency_s: NonNegFloat = 0.0
    max_linear_speed: PosFloat = ArmLimits.max_linear_speed
    max_angular_speed: PosFloat = ArmLimits.max_angular_speed
    max_linear_accel: PosFloat = ArmLimits.max_linear_accel
    max_angular_accel: PosFloat = ArmLimits.max_angular_accel
    physics_dt: PosFloat = 0.002

    def limits(self) -> ArmLimits:
        return ArmLimits(self.max_linear_speed, self.max_angular_speed, self.max_linear_accel, self.max_angular_accel)


# the [lines_law] keys a scenario may set: LineLawParams' fields, but laser_k (measured at teach time)
LINES_LAW_KEYS = tuple(k for k in LineLawParams.__dataclass_fields__ if k != "laser_k")


def _lines_law(v: Any) -> dict:
    """[lines_law]: some of LineLawParams' fields, checked by LineLawParams itself."""
    if not isinstance(v, dict):
        raise ValueError(f"must be a table of the lines law's parameters, got {v!r}")
    unknown = sorted(set(v) - set(LINES_LAW_KEYS))
    if unknown:
        raise ValueError(f"unknown key(s) {', '.join(unknown)}; allowed: {', '.join(LINES_LAW_KEYS)}")
    try:
        LineLawParams(**v)
    except ValueError as exc:  # named by the [lines_law] key
        raise ValueError(str(exc).replace("LineLawParams.", "")) from None
    return dict(v)


class Scenario(StrictModel):
    name: str
    description: str = ""
    paper: str = ""  # the seed experiment it reproduces
    scene: str  # a name in sim/scenes or a path (relative to the scenario file)
    seed: int = 0
    camera: CameraSpec
    start: RelPoseSpec
    goal: PoseSpec | None = None  # overrides the scene's goal (desired camera pose, object frame)
    effects: EffectsSpec = EffectsSpec()
    laser: LaserSpec | None = None
    arm: ArmSpec = ArmSpec()
    hand_eye: RelPoseSpec = RelPoseSpec(translation=[0.0, 0.0, 0.1])  # T_flange_camera
    object: RelPoseSpec = RelPoseSpec(translation=[0.5, 0.0, 0.0])  # T_base_object
    # the lines law's parameters for this scenario (servo.params.LineLawParams' keys, laser_k
    # excepted); `servocell sim lines` flags override them, the rest keep LineLawParams' defaults
    lines_law: Annotated[dict, BeforeValidator(_lines_law)] = {}
    source: str = Field(default="<dict>", exclude=True)

    @property
    def T_goal_start(self) -> np.ndarray:
        return self.start.matrix()

    def load_scene(self) -> Scene:
        """The scene (a bare name in sim/scenes, or a .toml path, relative to this file if not
        absolute), with this scenario's goal if it gives one."""
        p = Path(self.scene)
        if p.suffix == ".toml" and not p.is_absolute() and self.source != "<dict>":
            cand = Path(self.source).parent / p
            if cand.is_file():
                p = cand
        path = resolve(p, SCENES_DIR, "scene")
        data = read_toml(path)
        if self.goal is not None:
            data = dict(data)
            data["goal"] = self.goal.model_dump(exclude_none=True)
        return scene_from_dict(data, path.name)

    def with_overrides(self, overrides: dict | None = None) -> "Scenario":
        """A new, re-validated scenario with nested keys replaced, e.g. {"effects": {"noise_sigma": 2}}."""
        data = self.model_dump(exclude_none=True)
        _deep_merge(data, overrides or {})
        return scenario_from_dict(data, self.source)


def _deep_merge(base: dict, upd: dict) -> None:
    for k, v in upd.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            _deep_merge(base[k], v)
        else:
            base[k] = copy.deepcopy(v)


def scenario_from_dict(data: dict, source: str = "<dict>") -> Scenario:
    name = Path(source).name if source != "<dict>" else source
    if not isinstance(data, dict):
        raise ScenarioError(f"scenario {name}: must be a table of keys")
    try:
        sc = Scenario.model_validate({**data, "source": str(source)})
    except ValidationError as e:
        raise ScenarioError(format_validation_error(e, f"scenario {name}")) from None
    return sc


def load_scenario(path_or_name: str | Path, overrides: dict | None = None) -> Scenario:
    """Load ``sim/scenarios/<name>.toml`` (bare name) or a TOML path, validated.

    Raises ScenarioError (a ValueError) with one line per problem, e.g.
    ``scenario pure_rotation.toml: start.rotation_deg must be 3 numbers, got 2``."""
    path = resolve(path_or_name, SCENARIOS_DIR, "scenario")
    data = read_toml(path)
    _deep_merge(data, overrides or {})
    sc = scenario_from_dict(data, str(path))
    try:
        sc.load_scene()
    except SceneError as e:
        raise ScenarioError(f"scenario {path.name}: {e}") from None
    return sc


def list_scenarios() -> list[str]:
    return sorted(p.stem for p in SCENARIOS_DIR.glob("*.toml"))


def build_world(scenario: Scenario | str | Path, overrides: dict | None = None, *, seed: int | None = None,
                auto_advance: bool = True, record_history: bool = True) -> World:
    """World for a scenario: camera placed at the goal pose, recorded as the goal (``T_base_goal``),
    then moved to the start pose ``T_base_goal @ T_goal_start``. The history is restarted there.

    ``overrides`` replaces nested scenario keys (re-validated); ``seed`` replaces the image-noise seed.
    """
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    if overrides:
        sc = sc.with_overrides(overrides)
    scene = sc.load_scene()
    cs = sc.camera
    camera = SyntheticCamera(cs.intrinsics(), cs.fps, sc.effects.effects(), cs.encoding, cs.name,
                             sc.seed if seed is None else seed, cs.supersample, auto_advance=auto_advance,
                             timestamps=cs.timestamps)
    laser = None
    if sc.laser is not None:
        lz = sc.laser
        laser = SimLaser(lz.origin, lz.direction, lz.spot_sigma_px, lz.spot_peak, on=lz.on)
    arm = SimArm(limits=sc.arm.limits(), latency_s=sc.arm.latency_s)
    world = World(scene, camera, arm, sc.hand_eye.matrix(), sc.object.matrix(), laser, sc.arm.physics_dt,
                  record_history)
    T_base_goal = world.T_base_object @ scene.T_object_goal
    world.set_camera_pose(T_base_goal)
    world.set_goal_here()
    world.set_camera_pose(T_base_goal @ sc.T_goal_start)
    world.clear_history()
    world.scenario = sc
    return world


def start_overrides(translation=None, rotation_deg=None) -> dict:
    """Scenario overrides for another start pose (start camera centre in the goal frame, m; theta-u, deg)."""
    start = {}
    if translation is not None:
        start["translation"] = list(translation)
    if rotation_deg is not None:
        start["rotation_deg"] = list(rotation_deg)
    return {"start": start} if start else {}


def paper_displacement(scenario: Scenario) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of the papers' convention X = R X* + t for the start pose (current = start)."""
    T = invert_T(scenario.T_goal_start)
    return T[:3, :3], T[:3, 3]
