"""The cell's TOML configuration: which devices, where, with which parameters.

    [cell]            name = "lab"
    [arm]             kind = "ur", host = "192.168.1.10", command = "speedl", frequency_hz = 500
    [camera]          kind = "usb" | "oak", source = "/dev/video0", width, height, fps, intrinsics = "cam.yaml"
    [laser]           port = "/dev/ttyUSB0", baudrate = 115200

Every section is optional except [cell]; unknown keys are errors (a typo must not be silently
ignored next to a robot). Errors name the file, the key and the problem.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


class ConfigError(ValueError):
    """A bad cell configuration; the message names the file and the key."""


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class CellSection(_Strict):
    name: str = Field(min_length=1, pattern=r"^[A-Za-z0-9_\-]+$")


class ArmSection(_Strict):
    kind: Literal["ur"] = "ur"
    host: str = Field(min_length=1)
    command: Literal["speedl", "servol"] = "speedl"
    frequency_hz: float | None = Field(default=None, gt=0, le=500)
    max_linear_speed: float = Field(default=0.25, gt=0, le=1.0)
    max_angular_speed: float = Field(default=1.0, gt=0, le=3.2)
    workspace_min: tuple[float, float, float] = (-1.0, -1.0, -0.2)
    workspace_max: tuple[float, float, float] = (1.0, 1.0, 1.2)
    command_timeout_s: float = Field(default=0.1, gt=0, le=1.0)
    connect_timeout_s: float = Field(default=10.0, gt=0)


class CameraSection(_Strict):
    kind: Literal["usb", "oak"]
    name: str = "camera"
    source: str | int | None = None  # usb: index, /dev/videoN, a video file or an image pattern
    device_id: str | None = None  # oak: MX id / IP; None = the first device
    socket: str = "CAM_A"  # oak
    width: int = Field(default=640, gt=0)
    height: int = Field(default=480, gt=0)
    fps: float = Field(default=60.0, gt=0)
    encoding: Literal["mono8", "bgr8"] = "mono8"
    intrinsics: str | None = None  # calibration file (usb); oak reads the device's calibration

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


class CellConfig(_Strict):
    cell: CellSection
    arm: ArmSection | None = None
    camera: CameraSection | None = None
    laser: LaserSection | None = None
    source: str = "<dict>"

    def resolve(self, path: str | None) -> str | None:
        """A path from the file, relative to the file's folder."""
        if path is None:
            return None
        p = Path(path)
        return str(p if p.is_absolute() or self.source.startswith("<") else Path(self.source).parent / p)


def config_from_dict(data: dict, source: str = "<dict>") -> CellConfig:
    try:
        return CellConfig.model_validate({**data, "source": source})
    except ValidationError as exc:
        problems = "; ".join(f"{'.'.join(str(p) for p in e['loc'])}: {e['msg']}" for e in exc.errors())
        raise ConfigError(f"{source}: {problems}") from None


def load_config(path: str | Path) -> CellConfig:
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: no such configuration file")
    try:
        data = tomllib.loads(p.read_text())
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML: {exc}") from None
    return config_from_dict(data, str(p))
