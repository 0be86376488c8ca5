"""Node specs: what one node of the cell is built from (cell/runtime/nodes/run.py build_node).

plan.py builds them from the cell's config; they cross to a spawned node process (picklable: frozen
dataclasses of plain values) and into a recording's metadata (:func:`spec_to_dict` /
:func:`spec_from_dict`, the flat ``{"kind": ..., **fields}`` layout recordings have always used).
The device specs inside (``camera_spec``, ``arm_spec``) are cell/devices.py's, which makes the drivers.

The tracker and servo specs carry a ``task`` ("points" or "lines") and the fields of both tasks;
each task's node reads its own. The taught fields (points: ``desired``, ``start_points``; lines:
``u_star``, ``h_bar_star``, ``s_star``, ``laser_k``, ``junction_px``, ``ends_px``) come from a
teach procedure (cell/procedures/teach.py) and are checked by the node that uses them.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import ClassVar

TASKS = ("points", "lines")


def _check_task(spec) -> None:
    if spec.task not in TASKS:
        raise ValueError(f"{spec.kind} spec '{spec.name}': task must be one of {', '.join(TASKS)}, got {spec.task!r}")


@dataclass(frozen=True)
class CameraNodeSpec:
    """camera_spec: the device (cell/devices.make_camera); rate_hz: its frame rate; paced: the camera
    gives a frame on every read, the node reads it at rate_hz (cell/devices.camera_is_paced);
    hold_until_running: the newest frame is published again until the cell runs (a replay)."""

    kind: ClassVar[str] = "camera"
    camera_spec: dict
    rate_hz: float
    paced: bool = False
    hold_until_running: bool = False
    name: str = "camera_cam0"


@dataclass(frozen=True)
class TrackerNodeSpec:
    """Frames of ``camera`` -> features. points: ``desired`` (the taught marks, n x 2 px),
    ``start_points`` (their positions in the first frame; None: matched statically), ``gate_px``.
    lines: ``junction_px``, ``ends_px`` (the edges in the first frame), ``epipolar_line`` (the
    laser's image line; None: no laser), ``image_size``."""

    kind: ClassVar[str] = "tracker"
    task: str = "points"
    name: str = "tracker"
    camera: str = "cam0"
    frame_budget_s: float = 1 / 60
    desired: list | None = None
    start_points: list | None = None
    gate_px: float = 12.0
    junction_px: list | None = None
    ends_px: list | None = None
    epipolar_line: list | None = None
    image_size: tuple[int, int] = (640, 480)

    def __post_init__(self) -> None:
        _check_task(self)


@dataclass(frozen=True)
class ServoNodeSpec:
    """Features of ``camera`` -> a camera twist. law: the law's parameters (plan._points_law /
    _lines_law). points: ``desired`` (the taught marks), ``K_hat`` (the coarse camera matrix).
    lines: ``u_star``, ``h_bar_star``, ``s_star``, ``laser_k`` (taught), ``K`` (the calibrated
    camera matrix), ``concave``."""

    kind: ClassVar[str] = "servo"
    task: str = "points"
    name: str = "servo"
    camera: str = "cam0"
    max_feature_age_s: float = 0.05
    rate_hz: float = 60.0
    law: dict = dataclasses.field(default_factory=dict)
    desired: list | None = None
    K_hat: list | None = None
    u_star: list | None = None
    h_bar_star: list | None = None
    s_star: float | None = None
    laser_k: float | None = None
    K: list | None = None
    concave: bool = True
    # a frame-by-frame replay (cell/runtime/record.replay): the frames on which the recorded law
    # stepped. Those step the law whatever their age and the operator's state, every other frame gets
    # a zero twist: the law goes through the recorded states (its memory of the previous frame), though
    # the recorded core left frames aside as stale, late (newest-wins) or before the ARM.
    law_frames: frozenset | None = None

    def __post_init__(self) -> None:
        _check_task(self)


@dataclass(frozen=True)
class ArmNodeSpec:
    """arm_spec: the device (cell/devices.make_arm); watch: the upstream nodes whose loss stops the cell."""

    kind: ClassVar[str] = "arm"
    arm_spec: dict
    name: str = "arm"
    rate_hz: float = 125.0
    max_data_age_s: float = 0.06
    twist_timeout_s: float = 0.05
    enable_timeout_s: float = 15.0
    watch: tuple[str, ...] = ()


@dataclass(frozen=True)
class LaserNodeSpec:
    """The serial laser on ``port``; on_while_running: the task needs the beam (it follows the cell)."""

    kind: ClassVar[str] = "laser"
    port: str
    name: str = "laser"
    baudrate: int = 115200
    timeout_s: float = 0.2
    rate_hz: float = 5.0
    on_while_running: bool = False


NodeSpec = CameraNodeSpec | TrackerNodeSpec | ServoNodeSpec | ArmNodeSpec | LaserNodeSpec
SPEC_CLASSES = {c.kind: c for c in (CameraNodeSpec, TrackerNodeSpec, ServoNodeSpec, ArmNodeSpec, LaserNodeSpec)}


def spec_to_dict(spec: NodeSpec) -> dict:
    """The flat JSON layout of a recording's metadata: ``{"kind": ..., **fields}``."""
    return {"kind": spec.kind, **dataclasses.asdict(spec)}


def spec_from_dict(d: dict) -> NodeSpec:
    """A spec from :func:`spec_to_dict`'s layout (recordings, old ones too: a missing task is points)."""
    d = dict(d)
    kind = d.pop("kind", None)
    if kind not in SPEC_CLASSES:
        raise ValueError(f"node spec: unknown kind {kind!r} (one of {', '.join(SPEC_CLASSES)})")
    cls = SPEC_CLASSES[kind]
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - known)
    if unknown:
        raise ValueError(f"{kind} node spec: unknown field(s) {', '.join(unknown)}")
    for k in ("watch", "image_size"):
        if isinstance(d.get(k), list):
            d[k] = tuple(d[k])
    return cls(**d)
