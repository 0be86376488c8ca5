"""Intrinsics files: OpenCV YAML/XML (and ROS camera_info YAML), TOML, JSON; errors name file and key."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from servocell.drivers.camera_calibration import CalibrationError, load_intrinsics, save_intrinsics
from servocell.drivers.interfaces import CameraIntrinsics

pytestmark = pytest.mark.timeout(20)

INTR = CameraIntrinsics(612.5, 611.25, 318.75, 241.5, 640, 480, (-0.12, 0.05, 0.001, -0.0005, 0.01))


@pytest.mark.parametrize("name", ["cam.yaml", "cam.yml", "cam.xml", "cam.toml", "cam.json"])
def test_round_trip(tmp_path, name):
    p = save_intrinsics(tmp_path / name, INTR)
    got = load_intrinsics(p)
    assert got == INTR


def test_round_trip_8_coefficients(tmp_path):
    intr = CameraIntrinsics(500.0, 500.0, 320.0, 240.0, 640, 480, (0.1, -0.2, 0.0, 0.0, 0.3, 0.01, 0.02, 0.03))
    assert load_intrinsics(save_intrinsics(tmp_path / "c.yaml", intr)) == intr
    assert load_intrinsics(save_intrinsics(tmp_path / "c.toml", intr)) == intr


def test_reads_file_written_by_opencv_directly(tmp_path):
    # the layout of OpenCV's calibration sample: distortion as a 5x1 column
    p = tmp_path / "opencv.yml"
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 1280)
    fs.write("image_height", 720)
    fs.write("camera_matrix", np.array([[900.0, 0, 640.5], [0, 905.0, 360.5], [0, 0, 1]]))
    fs.write("distortion_coefficients", np.array([[0.1], [0.01], [0.0], [0.0], [-0.02]]))
    fs.write("avg_reprojection_error", 0.21)
    fs.release()
    got = load_intrinsics(p)
    assert (got.fx, got.fy, got.cx, got.cy, got.width, got.height) == (900.0, 905.0, 640.5, 360.5, 1280, 720)
    assert got.distortion == (0.1, 0.01, 0.0, 0.0, -0.02)
    assert np.allclose(got.K, [[900, 0, 640.5], [0, 905, 360.5], [0, 0, 1]])


def test_reads_ros_camera_info_yaml(tmp_path):
    p = tmp_path / "ros.yaml"
    p.write_text("""image_width: 640
image_height: 480
camera_name: flange
camera_matrix:
  rows: 3
  cols: 3
  data: [610.0, 0.0, 320.0, 0.0, 612.0, 240.0, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.1, 0.02, 0.0, 0.0, 0.0]
""")
    got = load_intrinsics(p)
    assert (got.fx, got.fy, got.cx, got.cy) == (610.0, 612.0, 320.0, 240.0)
    assert got.distortion == (-0.1, 0.02, 0.0, 0.0, 0.0)


def test_plain_toml_top_level_and_distortion_required(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("fx = 500\nfy = 501.5\ncx = 320\ncy = 240\nwidth = 640\nheight = 480\n")
    with pytest.raises(CalibrationError, match=r"c\.toml: missing key 'distortion'"):
        load_intrinsics(p)  # a cut file must not read as a lens without distortion
    p.write_text("fx = 500\nfy = 501.5\ncx = 320\ncy = 240\nwidth = 640\nheight = 480\ndistortion = [0, 0, 0, 0]\n")
    got = load_intrinsics(p)
    assert got.fx == 500.0 and got.fy == 501.5 and not got.has_distortion


def test_missing_file_names_it(tmp_path):
    with pytest.raises(CalibrationError, match=r"nope\.yaml: calibration file not found"):
        load_intrinsics(tmp_path / "nope.yaml")


def test_unknown_extension(tmp_path):
    p = tmp_path / "c.ini"
    p.write_text("x")
    with pytest.raises(CalibrationError, match=r"c\.ini: unknown calibration format"):
        load_intrinsics(p)


@pytest.mark.parametrize("drop", ["camera_matrix", "image_width", "image_height"])
def test_missing_key_opencv(tmp_path, drop):
    p = tmp_path / "c.yaml"
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    for k, v in (("image_width", 640), ("image_height", 480), ("camera_matrix", INTR.K)):
        if k != drop:
            fs.write(k, v)
    fs.release()
    with pytest.raises(CalibrationError, match=rf"c\.yaml: missing key '{drop}'"):
        load_intrinsics(p)


def test_bad_camera_matrix_shape(tmp_path):
    p = tmp_path / "c.yaml"
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.write("camera_matrix", np.eye(2))
    fs.release()
    with pytest.raises(CalibrationError, match=r"c\.yaml: key 'camera_matrix' must be 3x3"):
        load_intrinsics(p)


def test_bad_distortion_count(tmp_path):
    p = tmp_path / "c.yaml"
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.write("camera_matrix", INTR.K)
    fs.write("distortion_coefficients", np.zeros((1, 3)))
    fs.release()
    with pytest.raises(CalibrationError, match=r"'distortion_coefficients' needs 4, 5 or 8"):
        load_intrinsics(p)


def test_garbage_yaml(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("%YAML:1.0\n---\ncamera_matrix: [1, 2\n  : : :\n")
    with pytest.raises(CalibrationError, match=r"c\.yaml"):
        load_intrinsics(p)


@pytest.mark.parametrize("table, key", [
    ({"fy": 1, "cx": 1, "cy": 1, "width": 10, "height": 10}, "fx"),
    ({"fx": "big", "fy": 1, "cx": 1, "cy": 1, "width": 10, "height": 10}, "fx"),
    ({"fx": 1, "fy": 1, "cx": 1, "cy": 1, "width": 10.5, "height": 10}, "width"),
    ({"fx": 1, "fy": 1, "cx": 1, "cy": 1, "width": 10, "height": 10, "distortion": "none"}, "distortion"),
])
def test_bad_or_missing_key_json(tmp_path, table, key):
    p = tmp_path / "c.json"
    p.write_text(json.dumps({"camera": table}))
    with pytest.raises(CalibrationError, match=rf"c\.json: .*'{key}'"):
        load_intrinsics(p)


def test_invalid_values_rejected_with_file_name(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("fx = -5\nfy = 1\ncx = 1\ncy = 1\nwidth = 10\nheight = 10\ndistortion = [0, 0, 0, 0]\n")
    with pytest.raises(CalibrationError, match=r"c\.toml: .*focal lengths must be > 0"):
        load_intrinsics(p)


def test_bad_toml(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("fx = = 1\n")
    with pytest.raises(CalibrationError, match=r"c\.toml: not valid TOML"):
        load_intrinsics(p)


# --- distortion_model (ROS camera_info) ----------------------------------------------------------

ROS_HEAD = """image_width: 640
image_height: 480
camera_name: flange
camera_matrix:
  rows: 3
  cols: 3
  data: [610.0, 0.0, 320.0, 0.0, 612.0, 240.0, 0.0, 0.0, 1.0]
"""


def _ros(tmp_path, model: str, coeffs, name="ros.yaml"):
    p = tmp_path / name
    p.write_text(ROS_HEAD + f"distortion_model: {model}\ndistortion_coefficients:\n  rows: 1\n"
                 f"  cols: {len(coeffs)}\n  data: [{', '.join(str(c) for c in coeffs)}]\n")
    return p


def test_equidistant_camera_info_is_refused_naming_the_model_and_the_file(tmp_path):
    # a fisheye (k1..k4 of cv2.fisheye) file: read as plumb_bob's k1, k2, p1, p2 it would be a wrong
    # lens model with no error at all
    p = _ros(tmp_path, "equidistant", [-0.013, 0.0021, -0.0005, 0.0001], name="fisheye.yaml")
    with pytest.raises(CalibrationError, match=r"fisheye\.yaml: .*distortion_model 'equidistant'"):
        load_intrinsics(p)
