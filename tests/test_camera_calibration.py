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


def test_plumb_bob_needs_5_coefficients_and_rational_polynomial_8(tmp_path):
    with pytest.raises(CalibrationError, match=r"pb\.yaml: distortion_model 'plumb_bob' has 5 coefficients .* has 8"):
        load_intrinsics(_ros(tmp_path, "plumb_bob", [0.1, -0.2, 0.0, 0.0, 0.3, 0.01, 0.02, 0.03], "pb.yaml"))
    with pytest.raises(CalibrationError, match=r"pb4\.yaml: distortion_model 'plumb_bob' has 5 .* has 4"):
        load_intrinsics(_ros(tmp_path, "plumb_bob", [0.1, -0.2, 0.0, 0.0], "pb4.yaml"))
    with pytest.raises(CalibrationError, match=r"rp\.yaml: distortion_model 'rational_polynomial' has 8 .* has 5"):
        load_intrinsics(_ros(tmp_path, "rational_polynomial", [0.1, -0.2, 0.0, 0.0, 0.3], "rp.yaml"))
    got = load_intrinsics(_ros(tmp_path, "rational_polynomial", [0.1, -0.2, 0.001, 0.002, 0.3, 0.01, 0.02, 0.03]))
    assert got.distortion == (0.1, -0.2, 0.001, 0.002, 0.3, 0.01, 0.02, 0.03)
    # the rational model with k4..k6 = 0 is the same lens as plumb_bob: held as 5 coefficients
    got = load_intrinsics(_ros(tmp_path, "rational_polynomial", [0.1, -0.2, 0.001, 0.002, 0.3, 0, 0, 0]))
    assert got.distortion == (0.1, -0.2, 0.001, 0.002, 0.3)


def test_an_unknown_distortion_model_is_refused_naming_it(tmp_path):
    with pytest.raises(CalibrationError, match=r"fov\.yaml: unknown distortion_model 'fov'.*plumb_bob"):
        load_intrinsics(_ros(tmp_path, "fov", [0.9], "fov.yaml"))


def test_an_opencv_file_with_a_distortion_model_is_checked_too(tmp_path):
    p = tmp_path / "cv.yaml"
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    fs.write("camera_matrix", INTR.K)
    fs.write("distortion_model", "equidistant")
    fs.write("distortion_coefficients", np.array([[0.01, 0.002, 0.0003, 0.00004]]))
    fs.release()
    with pytest.raises(CalibrationError, match=r"cv\.yaml: distortion_model 'equidistant'"):
        load_intrinsics(p)


@pytest.mark.parametrize("intr", [
    INTR,
    CameraIntrinsics(500.0, 501.0, 320.5, 240.25, 640, 480, (0.1, -0.2, 0.0, 0.0, 0.3, 0.01, 0.02, 0.03)),
    CameraIntrinsics(800.0, 800.0, 640.0, 360.0, 1280, 720, (-0.05, 0.01, 0.0, 0.0)),
], ids=["plumb_bob", "rational_polynomial", "4-coefficients"])
def test_ros_camera_info_round_trip(tmp_path, intr):
    p = save_intrinsics(tmp_path / "cam.yaml", intr, fmt="ros", camera_name="flange_cam")
    text = p.read_text()
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    model = fs.getNode("distortion_model").string()
    data = fs.getNode("projection_matrix").getNode("data")
    P = np.array([data.at(i).real() for i in range(data.size())]).reshape(3, 4)
    name = fs.getNode("camera_name").string()
    fs.release()
    assert name == "flange_cam"
    assert model == ("rational_polynomial" if len(intr.distortion) == 8 else "plumb_bob")
    assert "camera_matrix:\n  rows: 3\n  cols: 3\n  data: [" in text  # the ROS layout, not !!opencv-matrix
    assert "opencv-matrix" not in text and not text.startswith("%YAML")
    assert np.allclose(P, np.hstack([intr.K, np.zeros((3, 1))]))
    got = load_intrinsics(p)
    assert np.array_equal(got.K, intr.K) and (got.width, got.height) == (intr.width, intr.height)
    d = list(intr.distortion) + [0.0] * (5 - len(intr.distortion))  # ROS plumb_bob has k3
    assert got.distortion == tuple(d)


def test_ros_format_is_yaml_only_and_names_are_checked(tmp_path):
    with pytest.raises(CalibrationError, match=r"cam\.xml: a ROS camera_info file is YAML"):
        save_intrinsics(tmp_path / "cam.xml", INTR, fmt="ros")
    with pytest.raises(CalibrationError, match="camera_name 'my cam: 1'"):
        save_intrinsics(tmp_path / "cam.yaml", INTR, fmt="ros", camera_name="my cam: 1")
    assert not (tmp_path / "cam.yaml").exists()


# the layout camera_calibration_parsers (ROS) writes: padded, multi-line flow sequences, "0." numbers
ROS_WRITER_FILE = """image_width: 1280
image_height: 720
camera_name: narrow_stereo/left
camera_matrix:
  rows: 3
  cols: 3
  data: [ 921.3705,    0.     ,  641.2208 ,
            0.     ,  919.8842,  362.9716,
            0.     ,    0.     ,    1.     ]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.291734, 0.083119, 0.000912, -0.000344, 0.000000]
rectification_matrix:
  rows: 3
  cols: 3
  data: [ 1.,  0.,  0.,
          0.,  1.,  0.,
          0.,  0.,  1.]
projection_matrix:
  rows: 3
  cols: 4
  data: [ 850.11  ,    0.     ,  640.5   ,    0.     ,
            0.     ,  880.2   ,  360.1   ,    0.     ,
            0.     ,    0.     ,    1.     ,    0.     ]
"""


def test_a_camera_info_written_by_a_ros_style_writer_loads(tmp_path):
    p = tmp_path / "left.yaml"
    p.write_text(ROS_WRITER_FILE)
    got = load_intrinsics(p)
    assert (got.fx, got.fy, got.cx, got.cy, got.width, got.height) == (921.3705, 919.8842, 641.2208, 362.9716,
                                                                        1280, 720)
    assert got.distortion == (-0.291734, 0.083119, 0.000912, -0.000344, 0.0)
    # K, not P: the raw image's camera (P is the rectified image's)
    assert got.fx != 850.11


def test_a_broken_projection_matrix_is_refused(tmp_path):
    p = tmp_path / "badp.yaml"
    p.write_text(ROS_WRITER_FILE.replace("  rows: 3\n  cols: 4\n", "  rows: 4\n  cols: 3\n"))
    with pytest.raises(CalibrationError, match=r"badp\.yaml: key 'projection_matrix' must be 3x4"):
        load_intrinsics(p)
