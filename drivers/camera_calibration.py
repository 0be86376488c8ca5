"""Camera intrinsics files: read and write ``drivers.interfaces.CameraIntrinsics``.

Formats, chosen by the file's extension:

- ``.yaml`` / ``.yml`` / ``.xml``: OpenCV ``cv2.FileStorage`` with ``camera_matrix`` (3x3),
  ``distortion_coefficients`` (1xN or Nx1, N = 4, 5 or 8), ``image_width``, ``image_height``, as
  written by OpenCV's calibration sample. The ROS ``camera_info`` YAML layout (the same keys, with the
  matrices as ``{rows, cols, data}`` maps, plus ``camera_name``, ``distortion_model``,
  ``rectification_matrix`` 3x3 and ``projection_matrix`` 3x4) is read too, and written with
  ``fmt="ros"`` (:func:`camera_info_yaml`).
- ``distortion_model`` (either layout; optional, as in ROS's own parser, which takes a file without it
  for plumb_bob): ``plumb_bob`` needs exactly 5 coefficients (k1 k2 p1 p2 k3), ``rational_polynomial``
  exactly 8 (k1 k2 p1 p2 k3 k4 k5 k6). ``equidistant`` (the fisheye model of cv2.fisheye, k1..k4) is
  refused: ``CameraIntrinsics`` and everything that uses it (the tracker, the board calibration, the
  simulated camera) are OpenCV's radial-tangential model, and fisheye k1..k4 read as k1 k2 p1 p2
  would be a wrong lens without an error. Any other model is refused too, naming it.
- ``.toml`` / ``.json``: a plain table ``fx, fy, cx, cy, width, height, distortion = [...]``, at the
  top level or under ``[camera]``.

Every key is required (a file without its distortion is refused, not read as distortion-free), the
matrices' shapes and the values' finiteness checked; errors are ``CalibrationError`` (a
``ValueError``) naming the file and the missing or bad key, OpenCV's parse errors included. Files are
written whole or not at all (drivers.files.write_atomic): a kill mid-write leaves the old file.
"""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path
from typing import Any

import numpy as np

from servocell.drivers.files import replacing, write_atomic
from servocell.drivers.interfaces import CameraIntrinsics

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

OPENCV_SUFFIXES = (".yaml", ".yml", ".xml")
PLAIN_SUFFIXES = (".toml", ".json")
ROS_SUFFIXES = (".yaml", ".yml")

# ROS sensor_msgs/CameraInfo distortion models servocell can hold -> their number of coefficients
DISTORTION_MODELS = {"plumb_bob": 5, "rational_polynomial": 8}
_MODEL_COEFFS = {"plumb_bob": "k1, k2, p1, p2, k3", "rational_polynomial": "k1, k2, p1, p2, k3, k4, k5, k6"}
_CAMERA_NAME = re.compile(r"^[A-Za-z0-9_./-]+$")


class CalibrationError(ValueError):
    """A camera calibration file is missing, unreadable or lacks a key."""


def _fmt(path: Path, fmt: str | None) -> str:
    if fmt is not None and fmt.lower() == "ros":
        if path.suffix.lower() not in ROS_SUFFIXES:
            raise CalibrationError(f"{path}: a ROS camera_info file is YAML: name it .yaml or .yml")
        return "ros"
    if fmt is not None and fmt.lower() == "opencv":
        if path.suffix.lower() not in OPENCV_SUFFIXES:
            raise CalibrationError(f"{path}: an OpenCV calibration file is {', '.join(OPENCV_SUFFIXES)}")
        return "opencv"
    suffix = (fmt or path.suffix).lower()
    if not suffix.startswith("."):
        suffix = "." + suffix
    if suffix in OPENCV_SUFFIXES:
        return "opencv"
    if suffix in PLAIN_SUFFIXES:
        return suffix[1:]
    raise CalibrationError(f"{path}: unknown calibration format {suffix!r} "
                           f"(use one of {', '.join(OPENCV_SUFFIXES + PLAIN_SUFFIXES)})")


def load_intrinsics(path: str | os.PathLike, fmt: str | None = None) -> CameraIntrinsics:
    """Read intrinsics from ``path`` (format from the extension, or ``fmt``: yaml, xml, toml, json,
    ros; a ``.yaml`` file may be in either the OpenCV or the ROS camera_info layout)."""
    path = Path(path)
    kind = _fmt(path, fmt)
    if not path.is_file():
        raise CalibrationError(f"{path}: calibration file not found")
    if kind in ("opencv", "ros"):
        return _load_opencv(path)
    try:
        text = path.read_text(encoding="utf-8")
        data = tomllib.loads(text) if kind == "toml" else json.loads(text)
    except (tomllib.TOMLDecodeError, json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{path}: not valid {kind.upper()}: {exc}") from exc
    if not isinstance(data, dict):
        raise CalibrationError(f"{path}: expected a table of fx, fy, cx, cy, width, height")
    return _from_plain(path, data)


def save_intrinsics(path: str | os.PathLike, intrinsics: CameraIntrinsics, fmt: str | None = None,
                    camera_name: str = "camera") -> Path:
    """Write ``intrinsics`` to ``path`` in the format given by its extension (or ``fmt``; ``"ros"``: a
    ROS camera_info YAML naming the camera ``camera_name``), atomically."""
    path = Path(path)
    kind = _fmt(path, fmt)
    if kind == "ros":
        return write_atomic(path, camera_info_yaml(intrinsics, camera_name))
    if kind == "opencv":
        import cv2

        with replacing(path) as tmp:
            fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE | (
                cv2.FILE_STORAGE_FORMAT_XML if path.suffix.lower() == ".xml" or fmt == "xml"
                else cv2.FILE_STORAGE_FORMAT_YAML))
            if not fs.isOpened():
                raise CalibrationError(f"{path}: cannot open for writing")
            fs.write("image_width", int(intrinsics.width))
            fs.write("image_height", int(intrinsics.height))
            fs.write("camera_matrix", intrinsics.K)
            fs.write("distortion_coefficients", np.asarray(intrinsics.distortion, float).reshape(1, -1))
            fs.release()
        return path
    table = {"fx": intrinsics.fx, "fy": intrinsics.fy, "cx": intrinsics.cx, "cy": intrinsics.cy,
             "width": intrinsics.width, "height": intrinsics.height,
             "distortion": list(intrinsics.distortion)}
    if kind == "json":
        return write_atomic(path, json.dumps({"camera": table}, indent=2) + "\n")
    lines = ["# camera intrinsics (pixels); distortion = OpenCV k1, k2, p1, p2[, k3[, k4, k5, k6]]",
             "[camera]"]
    for k in ("fx", "fy", "cx", "cy"):
        lines.append(f"{k} = {float(table[k])!r}")
    lines += [f"width = {int(table['width'])}", f"height = {int(table['height'])}",
              "distortion = [" + ", ".join(repr(float(c)) for c in table["distortion"]) + "]"]
    return write_atomic(path, "\n".join(lines) + "\n")


def ros_distortion(intrinsics: CameraIntrinsics) -> tuple[str, list[float]]:
    """(distortion_model, coefficients) of ``intrinsics`` as ROS writes them: 4 or 5 coefficients are
    plumb_bob (k3 = 0 added to 4), 8 are rational_polynomial."""
    d = [float(c) for c in intrinsics.distortion]
    if len(d) == 8:
        return "rational_polynomial", d
    return "plumb_bob", (d + [0.0])[:5]


def camera_info_yaml(intrinsics: CameraIntrinsics, camera_name: str = "camera") -> str:
    """The ROS camera_info YAML of a monocular camera (the layout of camera_calibration_parsers):
    K, D and its distortion_model, R = I, and P = [K | 0] (the rectified image keeps K: a consumer
    that rectifies with P sees the pixels this K describes)."""
    if not _CAMERA_NAME.match(camera_name or ""):
        raise CalibrationError(f"camera_name {camera_name!r}: use letters, digits and _ . / - only")
    model, d = ros_distortion(intrinsics)
    K = intrinsics.K
    P = np.hstack([K, np.zeros((3, 1))])
    values = [*K.ravel().tolist(), *d, *P.ravel().tolist()]
    if not all(math.isfinite(v) for v in values):
        raise CalibrationError(f"camera {camera_name}: non-finite intrinsics or distortion: {values}")

    def matrix(name: str, m: np.ndarray) -> str:
        m = np.atleast_2d(np.asarray(m, float))
        data = ", ".join(repr(float(v)) for v in m.ravel())
        return f"{name}:\n  rows: {m.shape[0]}\n  cols: {m.shape[1]}\n  data: [{data}]\n"

    return (f"image_width: {int(intrinsics.width)}\nimage_height: {int(intrinsics.height)}\n"
            f"camera_name: {camera_name}\n" + matrix("camera_matrix", K)
            + f"distortion_model: {model}\n" + matrix("distortion_coefficients", np.asarray(d).reshape(1, -1))
            + matrix("rectification_matrix", np.eye(3)) + matrix("projection_matrix", P))


# --- plain TOML / JSON --------------------------------------------------------------


def _from_plain(path: Path, data: dict[str, Any]) -> CameraIntrinsics:
    if "camera" in data and isinstance(data["camera"], dict):
        data = data["camera"]

    def num(key: str, integer: bool = False):
        if key not in data:
            raise CalibrationError(f"{path}: missing key {key!r}")
        v = data[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise CalibrationError(f"{path}: key {key!r} must be a number, got {v!r}")
        if integer:
            if float(v) != int(v):
                raise CalibrationError(f"{path}: key {key!r} must be an integer, got {v!r}")
            return int(v)
        if not math.isfinite(v):
            raise CalibrationError(f"{path}: key {key!r} is not finite: {v!r}")
        return float(v)

    values = [num("fx"), num("fy"), num("cx"), num("cy"), num("width", True), num("height", True)]
    if "distortion" not in data:
        raise CalibrationError(f"{path}: missing key 'distortion' (OpenCV k1, k2, p1, p2[, k3[, k4, k5, k6]]; "
                               "write [0, 0, 0, 0, 0] for a lens without distortion)")
    dist = data["distortion"]
    if not isinstance(dist, list) or not all(isinstance(c, (int, float)) and not isinstance(c, bool)
                                            for c in dist):
        raise CalibrationError(f"{path}: key 'distortion' must be a list of numbers, got {dist!r}")
    return _build(path, *values, [float(c) for c in dist])


def _build(path: Path, fx, fy, cx, cy, width, height, dist) -> CameraIntrinsics:
    if not all(math.isfinite(c) for c in dist):
        raise CalibrationError(f"{path}: distortion coefficients are not finite: {dist}")
    if len(dist) > 8 and not any(dist[8:]):
        dist = dist[:8]  # trailing zero thin-prism / tilt terms carry no information
    if len(dist) == 8 and not any(dist[5:]):
        dist = dist[:5]
    try:
        return CameraIntrinsics(fx, fy, cx, cy, int(width), int(height), tuple(float(c) for c in dist))
    except ValueError as exc:
        raise CalibrationError(f"{path}: {exc}") from exc


# --- OpenCV FileStorage ---------------------------------------------------------------


def _load_opencv(path: Path) -> CameraIntrinsics:
    import cv2

    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:  # the constructor may wrap cv2.error in a SystemError
        raise CalibrationError(f"{path}: not a valid OpenCV YAML/XML file: {_cv_message(exc.__cause__ or exc)}") from None
    if not fs.isOpened():
        raise CalibrationError(f"{path}: cannot be read by cv2.FileStorage")
    try:
        width = _integer(fs, path, "image_width")
        height = _integer(fs, path, "image_height")
        K = _matrix(fs, path, "camera_matrix")
        if K.shape != (3, 3):
            raise CalibrationError(f"{path}: key 'camera_matrix' must be 3x3, got {K.shape[0]}x{K.shape[1]}")
        if not np.all(np.isfinite(K)) or K[2, 2] == 0:
            raise CalibrationError(f"{path}: key 'camera_matrix' is not a valid camera matrix: {K.tolist()}")
        K = K / K[2, 2]
        model = _distortion_model(fs, path)
        dist = _matrix(fs, path, "distortion_coefficients")
        if min(dist.shape) != 1:
            raise CalibrationError(f"{path}: key 'distortion_coefficients' must be 1xN or Nx1, "
                                   f"got {dist.shape[0]}x{dist.shape[1]}")
        dist = dist.ravel().tolist()
        if len(dist) not in (4, 5, 8, 12, 14):
            raise CalibrationError(f"{path}: key 'distortion_coefficients' needs 4, 5 or 8 values, got {len(dist)}")
        if model is not None and len(dist) != DISTORTION_MODELS[model]:
            raise CalibrationError(f"{path}: distortion_model '{model}' has {DISTORTION_MODELS[model]} coefficients "
                                   f"({_MODEL_COEFFS[model]}), but key 'distortion_coefficients' has {len(dist)}")
        if len(dist) > 8 and any(dist[8:]):
            raise CalibrationError(f"{path}: key 'distortion_coefficients': thin-prism/tilt terms "
                                   "(values 9..14) are not supported")
        for key, shape in (("rectification_matrix", (3, 3)), ("projection_matrix", (3, 4))):
            if not fs.getNode(key).empty():  # ROS camera_info: not used (a monocular camera), but not broken
                m = _matrix(fs, path, key)
                if m.shape != shape or not np.all(np.isfinite(m)):
                    raise CalibrationError(f"{path}: key {key!r} must be {shape[0]}x{shape[1]} finite numbers, "
                                           f"got {m.shape[0]}x{m.shape[1]}")
    except cv2.error as exc:  # a node that does not parse as what it claims (a cut matrix, ...)
        raise CalibrationError(f"{path}: not a valid OpenCV calibration file: {_cv_message(exc)}") from None
    finally:
        fs.release()
    return _build(path, float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), width, height, dist)


def _distortion_model(fs, path: Path) -> str | None:
    """The file's ``distortion_model`` (None without one); a model servocell cannot hold is refused."""
    node = fs.getNode("distortion_model")
    if node.empty():
        return None
    if not node.isString():
        raise CalibrationError(f"{path}: key 'distortion_model' must be a name (plumb_bob, rational_polynomial)")
    model = node.string().strip()
    if model in DISTORTION_MODELS:
        return model
    if model == "equidistant":
        raise CalibrationError(
            f"{path}: distortion_model 'equidistant' (the fisheye model of cv2.fisheye, k1..k4) is not supported: "
            "servocell's cameras, tracker and calibration use OpenCV's radial-tangential model (plumb_bob: 5 "
            "coefficients, rational_polynomial: 8); read as plumb_bob its k1..k4 would be a wrong lens. Recalibrate "
            "with a pinhole model (servocell calibrate camera) or use a lens that it fits")
    known = ", ".join(f"{m} ({n} coefficients)" for m, n in DISTORTION_MODELS.items())
    raise CalibrationError(f"{path}: unknown distortion_model {model!r} (servocell reads {known}; "
                           "equidistant is refused)")


def _cv_message(exc: BaseException) -> str:
    return getattr(exc, "err", None) or (str(exc).strip().splitlines() or [type(exc).__name__])[-1]


def _matrix(fs, path: Path, key: str) -> np.ndarray:
    node = fs.getNode(key)
    if node.empty():
        raise CalibrationError(f"{path}: missing key {key!r}")
    if node.isMap():  # ROS camera_info layout: {rows, cols, data: [...]}
        rows, cols, data = node.getNode("rows"), node.getNode("cols"), node.getNode("data")
        if data.empty() or not data.isSeq() or rows.empty() or cols.empty():
            raise CalibrationError(f"{path}: key {key!r} is a map without its rows, cols and 'data' list")
        vals = _numbers(data, path, key)
        r, c = int(rows.real()), int(cols.real())
        if r * c != len(vals):
            raise CalibrationError(f"{path}: key {key!r}: rows*cols = {r}x{c} but {len(vals)} values")
        return np.asarray(vals, float).reshape(r, c)
    if node.isSeq():
        arr = np.asarray(_numbers(node, path, key), float)
        return arr.reshape(3, 3) if key == "camera_matrix" and arr.size == 9 else arr.reshape(1, -1)
    m = node.mat()
    if m is None:
        raise CalibrationError(f"{path}: key {key!r} is not a matrix")
    return np.asarray(m, float).reshape(m.shape[0], -1)


def _numbers(seq, path: Path, key: str) -> list[float]:
    items = [seq.at(i) for i in range(seq.size())]
    if not all(n.isInt() or n.isReal() for n in items):  # .real() of a string is 0
        raise CalibrationError(f"{path}: key {key!r}: every value must be a number")
    return [n.real() for n in items]


def _integer(fs, path: Path, key: str) -> int:
    node = fs.getNode(key)
    if node.empty():
        raise CalibrationError(f"{path}: missing key {key!r}")
    if not (node.isInt() or node.isReal()):
        raise CalibrationError(f"{path}: key {key!r} must be an integer")
    v = node.real()
    if not math.isfinite(v) or v != int(v) or v <= 0:
        raise CalibrationError(f"{path}: key {key!r} must be a positive integer, got {v!r}")
    return int(v)
