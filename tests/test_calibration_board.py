"""Camera intrinsics and hand-eye calibration end to end in simulation (a rendered ChArUco board),
and the refusals on degenerate data."""

import numpy as np
import pytest

from servocell.calibration.board import calibrate_hand_eye, calibrate_intrinsics, coverage
from servocell.sim.calibration_views import sim_views
from servocell.calibration.errors import CalibrationRefused
from servocell.cell.cli import main
from servocell.drivers.camera_calibration import load_intrinsics
from servocell.servo.geometry import rotation_error_deg


@pytest.fixture(scope="module")
def data():
    return sim_views("calibration_board", 60, seed=0)


def test_intrinsics_within_half_a_percent(data):
    views, _, _, world = data
    truth = world.camera.intrinsics
    intr, rep = calibrate_intrinsics(views, (truth.width, truth.height))
    assert abs(intr.fx / truth.fx - 1) < 0.005 and abs(intr.fy / truth.fy - 1) < 0.005
    assert rep["rms_px"] < 0.5 and rep["views"] >= 50
    assert abs(intr.distortion[0] - truth.distortion[0]) < 0.02  # k1


def test_hand_eye_close_to_the_truth(data):
    views, flanges, _, world = data
    truth = world.camera.intrinsics
    intr, _ = calibrate_intrinsics(views, (truth.width, truth.height))
    X, rep = calibrate_hand_eye(flanges, views, intr)
    T = world.T_flange_camera
    assert np.linalg.norm(X[:3, 3] - T[:3, 3]) < 0.001  # the targets: 1 mm, 0.2 deg
    assert rotation_error_deg(X[:3, :3], T[:3, :3]) < 0.2
    X_true_intr, _ = calibrate_hand_eye(flanges, views, truth)
    assert rotation_error_deg(X_true_intr[:3, :3], T[:3, :3]) < 0.1
    assert set(rep["methods"]) == {"tsai", "park", "horaud", "andreff", "daniilidis"}


def test_refusals(data):
    views, flanges, _, world = data
    size = (640, 480)
    seen = [v for v in views if v is not None]
    with pytest.raises(CalibrationRefused, match="only 5 views"):
        calibrate_intrinsics(seen[:5] + [None, None], size)
    # views all in one corner of the image: poor coverage
    corner = [v for v in views if v is not None and v.image_points[:, 0].max() < 330 and v.image_points[:, 1].max() < 250]
    if len(corner) >= 1:
        with pytest.raises(CalibrationRefused, match="cover"):
            calibrate_intrinsics(corner * 12, size)
    assert coverage([v for v in views if v is not None], size).sum() > 500
    # no rotation diversity: the same pose again and again
    with pytest.raises(CalibrationRefused, match="rotate"):
        calibrate_hand_eye([flanges[0]] * 10, [views[0]] * 10, world.camera.intrinsics)


def test_cli_camera_and_hand_eye(tmp_path, capsys):
    cam = tmp_path / "cam.yaml"
    assert main(["calibrate", "camera", "--scenario", "calibration_board", "--views", "30", "--out", str(cam)]) == 0
    out = capsys.readouterr().out
    assert cam.exists() and "corners per image cell" in out
    # a .yaml --out: the OpenCV file there and the ROS camera_info beside it (--format both), the same camera
    ros = tmp_path / "cam.ros.yaml"
    assert f"{cam} (OpenCV), {ros} (ROS camera_info)" in out
    assert "opencv-matrix" in cam.read_text() and "distortion_model: plumb_bob" in ros.read_text()
    assert load_intrinsics(ros) == load_intrinsics(cam)
    assert "camera_name: camera\n" in ros.read_text()
    he = tmp_path / "he.toml"
    assert main(["calibrate", "hand-eye", "--scenario", "calibration_board", "--views", "30", "--intrinsics", str(cam),
                 "--out", str(he)]) == 0
    assert "[hand_eye]" in he.read_text()
    capsys.readouterr()
    assert main(["calibrate", "camera", "--scenario", "pure_rotation", "--out", str(cam)]) == 2  # bad input: no board
    assert "pure_rotation has no charuco board" in capsys.readouterr().err



@pytest.mark.parametrize("out, fmt, words", [
    ("c.toml", "ros", "--format ros is for a .yaml --out"),
    ("c.xml", "ros", "a ROS camera_info file is YAML"),
    ("c.ini", None, "use a .yaml, .yml, .xml, .toml or .json name"),
])
def test_cli_camera_output_format_is_checked_before_anything_runs(tmp_path, capsys, out, fmt, words):
    argv = ["calibrate", "camera", "--scenario", "calibration_board", "--out", str(tmp_path / out)]
    assert main(argv + (["--format", fmt] if fmt else [])) == 2
    err = capsys.readouterr().err
    assert words in err and "visiting" not in err  # refused before the views were collected
    assert list(tmp_path.iterdir()) == []


def test_intrinsics_outputs():
    from pathlib import Path

    from servocell.cell.cli.calibrate import intrinsics_outputs

    assert intrinsics_outputs(Path("d/cam.yaml"), None) == [(Path("d/cam.yaml"), "opencv"), (Path("d/cam.ros.yaml"), "ros")]
    assert intrinsics_outputs(Path("cam.yml"), "ros") == [(Path("cam.yml"), "ros")]
    assert intrinsics_outputs(Path("cam.yaml"), "opencv") == [(Path("cam.yaml"), "opencv")]
    assert intrinsics_outputs(Path("cam.xml"), None) == [(Path("cam.xml"), "opencv")]
    assert intrinsics_outputs(Path("cam.json"), None) == [(Path("cam.json"), "json")]
