"""Scene model of the simulated workcell and its TOML loader.

A scene is what the camera can see, with exact ground truth, all in the *object frame* (metres):

- ``faces``: opaque planar convex polygons (a board, the blocks that raise marks, the three faces of
  a trihedron, a background plane), each with a grey level and an optional procedural texture;
- ``marks``: flat discs (centre, unit normal, radius, grey), the white marks of [MC00];
- ``lines``: 3D line segments whose images are ground truth (the trihedron edges of [AEH01]);
- ``junction``: optional 3D point where the lines meet (the trihedron corner);
- ``goal``: the desired camera pose in the object frame (``T_object_camera``).

Scenes are data: ``sim/scenes/<name>.toml``. The keys are documented in ``docs/sim.md``; a file may
combine explicit primitives (``[[face]]``, ``[[box]]``, ``[[mark]]``) with parametric ones
(``[[mark_cloud]]``, ``[trihedron]``, ``[background]``). Load with :func:`load_scene`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, BeforeValidator, ConfigDict, Field, ValidationError, model_validator

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

from servocell.servo.geometry import make_T, rotation_from_thetau

SCENES_DIR = Path(str(resources.files("servocell.sim").joinpath("scenes")))  # package data


class SceneError(ValueError):
    """A scene or scenario file is invalid; the message names the file, the key and the problem."""


# --- validation helpers (shared with sim.scenario) -------------------------------------------


def _vec(n: int):
    def check(v: Any) -> list[float]:
        if isinstance(v, (str, bytes)) or not hasattr(v, "__len__"):
            raise ValueError(f"must be {n} numbers, got {v!r}")
        if len(v) != n:
            raise ValueError(f"must be {n} numbers, got {len(v)}")
        out = []
        for x in v:
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not np.isfinite(x):
                raise ValueError(f"must be {n} finite numbers, got {list(v)!r}")
            out.append(float(x))
        return out

    return BeforeValidator(check)


Vec2 = Annotated[list[float], _vec(2)]
Vec3 = Annotated[list[float], _vec(3)]
Grey = Annotated[float, Field(ge=0.0, le=255.0)]


class StrictModel(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


def format_validation_error(err: ValidationError, source: str) -> str:
    """One line per problem: ``<source>: <dotted.key> <message>``."""
    lines = []
    for e in err.errors():
        loc = ".".join(str(p) for p in e["loc"])
        msg = e["msg"]
        if msg.startswith("Value error, "):
            msg = msg[len("Value error, "):]
        if e["type"] == "extra_forbidden":
            msg = "is not a known key (misspelt?)"
        elif e["type"] == "missing":
            msg = "is required but missing"
        lines.append(f"{source}: {loc} {msg}" if loc else f"{source}: {msg}")
    return "\n".join(lines)


def read_toml(path: Path) -> dict:
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except tomllib.TOMLDecodeError as e:
        raise SceneError(f"{path.name}: not valid TOML: {e}") from None


# --- pose specification --------------------------------------------------------------------


def look_at_rotation(position: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """R_object_camera for a camera at ``position`` whose optical axis (z) points at ``target`` and
    whose image 'up' (-y) is as close as possible to ``up``."""
    z = np.asarray(target, float) - np.asarray(position, float)
    if np.linalg.norm(z) < 1e-9:
        raise ValueError("look_at equals position")
    z /= np.linalg.norm(z)
    up = np.asarray(up, float)
    y = -(up - (up @ z) * z)
    if np.linalg.norm(y) < 1e-9:
        raise ValueError("up is parallel to the viewing direction")
    y /= np.linalg.norm(y)
    x = np.cross(y, z)
    return np.column_stack([x, y, z])


class PoseSpec(StrictModel):
    """A camera pose in the object frame: ``position`` plus either ``look_at`` (+ ``up``) or
    ``rotation_deg`` (theta-u of R_object_camera, degrees)."""

    position: Vec3
    look_at: Vec3 | None = None
    up: Vec3 = [0.0, 0.0, 1.0]
    rotation_deg: Vec3 | None = None

    @model_validator(mode="after")
    def _one_orientation(self):
        if (self.look_at is None) == (self.rotation_deg is None):
            raise ValueError("must give exactly one of look_at or rotation_deg")
        if self.look_at is not None:
            look_at_rotation(np.array(self.position), np.array(self.look_at), np.array(self.up))
        return self

    def matrix(self) -> np.ndarray:
        if self.look_at is not None:
            R = look_at_rotation(np.array(self.position), np.array(self.look_at), np.array(self.up))
        else:
            R = rotation_from_thetau(np.radians(self.rotation_deg))
        return make_T(R, self.position)


# --- file schema -----------------------------------------------------------------------------


class TextureSpec(StrictModel):
    """Procedural texture on a face: ``checker`` squares, smooth ``noise`` (value noise), or a
    ``charuco`` calibration board (OpenCV's ChArUco: ``squares`` (x, y), square side ``cell``, markers
    ``marker_ratio`` of a square, from ``dictionary``) covering the face, which must be a rectangle of
    squares x cell, seen unmirrored from the side its normal points to."""

    kind: Literal["checker", "noise", "charuco"] = "noise"
    cell: Annotated[float, Field(gt=0.0)] = 0.01  # m, checker square / noise correlation length
    amplitude: Annotated[float, Field(ge=0.0, le=255.0)] = 40.0  # grey levels around the face grey
    seed: int = 0
    squares: tuple[int, int] = (7, 5)
    marker_ratio: Annotated[float, Field(gt=0.0, lt=1.0)] = 0.7
    dictionary: str = "DICT_4X4_50"


class FaceSpec(StrictModel):
    name: str
    vertices: list[Vec3] = Field(min_length=3)
    grey: Grey
    two_sided: bool = True
    texture: TextureSpec | None = None


class BoxSpec(StrictModel):
    """Axis-aligned box standing on a face: top and 4 side faces (one-sided, outward normals)."""

    name: str
    min: Vec3
    max: Vec3
    grey: Grey
    side_grey: Grey | None = None

    @model_validator(mode="after")
    def _ordered(self):
        if not all(a < b for a, b in zip(self.min, self.max)):
            raise ValueError(f"min {self.min} must be < max {self.max} on every axis")
        return self


class MarkSpec(StrictModel):
    name: str | None = None
    centre: Vec3
    radius: Annotated[float, Field(gt=0.0)]
    normal: Vec3 = [0.0, 0.0, 1.0]
    grey: Grey = 240.0
    face: str | None = None  # the face the mark is printed on (never occludes it)


class MarkCloudSpec(StrictModel):
    """``cube``: n marks uniformly in a cube of side ``size`` around ``centre``;
    ``plane``: n marks uniformly in a square of side ``size`` in the plane z = centre.z.
    Disc normals point at the goal camera (``normal = "toward_goal"``) or are given."""

    kind: Literal["cube", "plane"]
    n: Annotated[int, Field(ge=1, le=500)]
    size: Annotated[float, Field(gt=0.0)]
    centre: Vec3 = [0.0, 0.0, 0.0]
    radius: Annotated[float, Field(gt=0.0)] = 0.005
    grey: Grey = 240.0
    seed: int = 0
    min_spacing: Annotated[float, Field(ge=0.0)] | None = None  # default 3 radii
    normal: Literal["toward_goal"] | Vec3 = "toward_goal"
    face: str | None = None


class TrihedronSpec(StrictModel):
    """Three orthogonal square faces meeting at ``corner`` along the object axes.

    concave = true: the faces are x=0, y=0, z=0 over [0, edge]^2 (the camera looks into the corner,
    as at the inner corner of a ship part to be welded, [AEH01] section 4.1); concave = false: the
    faces of the cube [-edge, 0]^3 that meet at the corner (a convex corner seen from outside).
    Edges: the x, y, z axes from the corner. ``greys`` are those of the faces normal to x, y, z."""

    edge: Annotated[float, Field(gt=0.0)] = 0.18
    corner: Vec3 = [0.0, 0.0, 0.0]
    concave: bool = True
    greys: Vec3 = [60.0, 130.0, 200.0]
    texture: TextureSpec | None = None


class BackgroundSpec(StrictModel):
    """A large plane (square of side ``size``) behind the object."""

    point: Vec3
    normal: Vec3
    size: Annotated[float, Field(gt=0.0)] = 4.0
    grey: Grey = 100.0
    texture: TextureSpec | None = None


class SceneSpec(StrictModel):
    name: str
    description: str = ""
    clear_grey: Grey = 0.0  # image where no surface is hit
    goal: PoseSpec
    face: list[FaceSpec] = []
    box: list[BoxSpec] = []
    mark: list[MarkSpec] = []
    mark_cloud: list[MarkCloudSpec] = []
    trihedron: TrihedronSpec | None = None
    background: BackgroundSpec | None = None

    @model_validator(mode="after")
    def _faces_exist(self):
        names = {f.name for f in self.face} | {b.name for b in self.box}
        if self.trihedron is not None:
            names |= {"tri_x", "tri_y", "tri_z"}
        for i, m in enumerate(self.mark):
            if m.face is not None and m.face not in names:
                raise ValueError(f"mark[{i}].face {m.face!r} names no face (known: {sorted(names)})")
        return self


# --- runtime model ---------------------------------------------------------------------------


@dataclass
class Texture:
    kind: str
    cell: float
    amplitude: float
    seed: int
    squares: tuple[int, int] = (7, 5)
    marker_ratio: float = 0.7
    dictionary: str = "DICT_4X4_50"


@dataclass
class Face:
    """Opaque planar convex polygon, vertices (n, 3) in the object frame, counter-clockwise seen
    from the side its ``normal`` points to (normal = (v1 - v0) x (v2 - v0), normalised)."""

    name: str
    vertices: np.ndarray
    grey: float
    two_sided: bool = True
    texture: Texture | None = None
    is_background: bool = False
    normal: np.ndarray = field(init=False)

    def __post_init__(self) -> None:
        V = np.asarray(self.vertices, float)
        self.vertices = V
        n = np.cross(V[1] - V[0], V[2] - V[0])
        if np.linalg.norm(n) < 1e-12:
            raise ValueError(f"face {self.name}: first three vertices are collinear")
        self.normal = n / np.linalg.norm(n)
        off = np.abs((V - V[0]) @ self.normal).max()
        if off > 1e-6:
            raise ValueError(f"face {self.name}: vertices are not coplanar (off by {off:.2g} m)")
        turn = np.cross(V - np.roll(V, 1, axis=0), np.roll(V, -1, axis=0) - V) @ self.normal
        if np.any(turn < -1e-12):
            raise ValueError(f"face {self.name}: polygon is not convex (split it into convex faces)")


@dataclass
class Mark:
    name: str
    centre: np.ndarray
    normal: np.ndarray
    radius: float
    grey: float = 240.0
    face: str | None = None


@dataclass
class Line3D:
    """Segment ``point + s * direction``, s in [0, length]; direction is a unit vector."""

    name: str
    point: np.ndarray
    direction: np.ndarray
    length: float


@dataclass
class Scene:
    name: str
    faces: list[Face]
    marks: list[Mark]
    lines: list[Line3D]
    T_object_goal: np.ndarray  # desired camera pose in the object frame
    junction: np.ndarray | None = None
    clear_grey: float = 0.0
    description: str = ""

    @property
    def mark_centres(self) -> np.ndarray:
        return np.array([m.centre for m in self.marks]).reshape(-1, 3)

    def face(self, name: str) -> Face:
        for f in self.faces:
            if f.name == name:
                return f
        raise KeyError(name)


def _unit(v, what: str) -> np.ndarray:
    v = np.asarray(v, float)
    n = np.linalg.norm(v)
    if n < 1e-12:
        raise ValueError(f"{what} must be a non-zero vector")
    return v / n


def _texture(t: TextureSpec | None) -> Texture | None:
    return None if t is None else Texture(t.kind, t.cell, t.amplitude, t.seed, tuple(t.squares), t.marker_ratio,
                                          t.dictionary)


def _box_faces(b: BoxSpec) -> list[Face]:
    (x0, y0, z0), (x1, y1, z1) = b.min, b.max
    side = b.side_grey if b.side_grey is not None else b.grey
    # outward normals, counter-clockwise seen from outside; no bottom (it stands on something)
    quads = {
        "top": [(x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)],
        "xmin": [(x0, y0, z0), (x0, y0, z1), (x0, y1, z1), (x0, y1, z0)],
        "xmax": [(x1, y0, z0), (x1, y1, z0), (x1, y1, z1), (x1, y0, z1)],
        "ymin": [(x0, y0, z0), (x1, y0, z0), (x1, y0, z1), (x0, y0, z1)],
        "ymax": [(x0, y1, z0), (x0, y1, z1), (x1, y1, z1), (x1, y1, z0)],
    }
    faces = []
    for k, q in quads.items():
        name = b.name if k == "top" else f"{b.name}.{k}"
        faces.append(Face(name, np.array(q, float), b.grey if k == "top" else side, two_sided=False))
    return faces


def _trihedron(t: TrihedronSpec) -> tuple[list[Face], list[Line3D], np.ndarray]:
    c = np.array(t.corner, float)
    L = t.edge
    s = 1.0 if t.concave else -1.0
    E = np.eye(3)
    faces, lines = [], []
    for i, axis in enumerate("xyz"):
        j, k = (i + 1) % 3, (i + 2) % 3
        # face normal to axis i spans axes j and k; normal +e_i in both cases (towards the camera
        # octant: the inside of a concave corner, the outside of the cube [-L, 0]^3 when convex)
        verts = [c, c + s * L * E[j], c + s * L * (E[j] + E[k]), c + s * L * E[k]]
        faces.append(Face(f"tri_{axis}", np.array(verts), t.greys[i], True, _texture(t.texture)))
        lines.append(Line3D(f"edge_{axis}", c.copy(), s * E[i], L))
    return faces, lines, c


def _clouds(spec: MarkCloudSpec, goal_position: np.ndarray, start_index: int) -> list[Mark]:
    rng = np.random.default_rng(spec.seed)
    c = np.array(spec.centre, float)
    spacing = spec.min_spacing if spec.min_spacing is not None else 3.0 * spec.radius
    pts: list[np.ndarray] = []
    tries = 0
    while len(pts) < spec.n:
        tries += 1
        if tries > 10000 * spec.n:
            raise ValueError(f"mark_cloud: cannot place {spec.n} marks {spacing} m apart in size {spec.size}")
        p = c + rng.uniform(-0.5, 0.5, 3) * spec.size
        if spec.kind == "plane":
            p[2] = c[2]
        if all(np.linalg.norm(p - q) >= spacing for q in pts):
            pts.append(p)
    marks = []
    for i, p in enumerate(pts):
        n = _unit(goal_position - p, "toward_goal normal") if spec.normal == "toward_goal" else _unit(spec.normal, "mark_cloud.normal")
        marks.append(Mark(f"m{start_index + i}", p, n, spec.radius, spec.grey, spec.face))
    return marks


def build_scene(spec: SceneSpec) -> Scene:
    faces: list[Face] = []
    lines: list[Line3D] = []
    junction = None
    T_goal = spec.goal.matrix()
    if spec.background is not None:
        bg = spec.background
        n = _unit(bg.normal, "background.normal")
        a = _unit(np.cross(n, [1.0, 0, 0]) if abs(n[0]) < 0.9 else np.cross(n, [0, 1.0, 0]), "background axis")
        b = np.cross(n, a)
        p = np.array(bg.point, float)
        h = bg.size / 2
        verts = [p - h * a - h * b, p + h * a - h * b, p + h * a + h * b, p - h * a + h * b]
        faces.append(Face("background", np.array(verts), bg.grey, True, _texture(bg.texture), is_background=True))
    for f in spec.face:
        faces.append(Face(f.name, np.array(f.vertices), f.grey, f.two_sided, _texture(f.texture)))
    for b in spec.box:
        faces.extend(_box_faces(b))
    if spec.trihedron is not None:
        tf, lines, junction = _trihedron(spec.trihedron)
        faces.extend(tf)
    marks = [Mark(m.name or f"m{i}", np.array(m.centre, float), _unit(m.normal, f"mark[{i}].normal"), m.radius, m.grey, m.face)
             for i, m in enumerate(spec.mark)]
    for cl in spec.mark_cloud:
        marks.extend(_clouds(cl, T_goal[:3, 3], len(marks)))
    return Scene(spec.name, faces, marks, lines, T_goal, junction, spec.clear_grey, spec.description)


def resolve(name_or_path: str | Path, directory: Path, what: str) -> Path:
    """A path to an existing file, or a bare name (with or without .toml) looked up in directory."""
    p = Path(name_or_path)
    if p.is_file():
        return p
    if len(p.parts) == 1:
        cand = directory / (p.name if p.suffix == ".toml" else f"{p.name}.toml")
        if cand.is_file():
            return cand
    known = sorted(q.stem for q in directory.glob("*.toml"))
    raise SceneError(f"{what} {str(name_or_path)!r} not found (neither a file nor one of {known})")


def scene_from_dict(data: dict, source: str = "<dict>") -> Scene:
    try:
        spec = SceneSpec.model_validate(data)
    except ValidationError as e:
        raise SceneError(format_validation_error(e, source)) from None
    try:
        return build_scene(spec)
    except ValueError as e:
        raise SceneError(f"{source}: {e}") from None


def load_scene(name_or_path: str | Path) -> Scene:
    """Load ``sim/scenes/<name>.toml`` (bare name) or a TOML file path."""
    path = resolve(name_or_path, SCENES_DIR, "scene")
    return scene_from_dict(read_toml(path), path.name)


def list_scenes() -> list[str]:
    return sorted(p.stem for p in SCENES_DIR.glob("*.toml"))
