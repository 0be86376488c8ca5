"""servocell calibrate ... --config: the three procedures end to end through the cell's real drivers
against the emulators (deploy/calibration-sim.toml), judged against the scenario's ground truth; the
refusals; calibration.motion.move_to and the laser-off reference on fakes."""

import contextlib
import io
import time
from pathlib import Path

import numpy as np
import pytest

from servocell.calibration.errors import CalibrationRefused

from servocell.calibration.laser_line import load_laser_line, max_distance_over_image
from servocell.calibration.board import BoardView
from servocell.calibration.live import is_new_view, laser_off_check
from servocell.calibration.motion import PoseNotReached, move_to
from servocell.cell.cli import main
from servocell.cell.config import load_hand_eye
from servocell.drivers.camera_calibration import load_intrinsics
from servocell.drivers.interfaces import ArmLimits, ArmState, ArmStatus, Frame
from servocell.servo.geometry import T_from_thetau, rotation_error_deg
from servocell.sim.scenario import build_world

CONFIG = str(Path(__file__).resolve().parents[1] / "deploy" / "calibration-sim.toml")


# --- end to end in simulation ------------------------------------------------------------------


@pytest.fixture(scope="module")
def camera_run(tmp_path_factory):
    """22 views (seed 1): 11 planned with the guessed camera pose, 11 with the first estimate from them."""
    out = tmp_path_factory.mktemp("cal") / "cam.yaml"
    buf_out, buf_err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(buf_out), contextlib.redirect_stderr(buf_err):
        code = main(["calibrate", "camera", "--config", CONFIG, "--views", "22", "--seed", "1", "--out", str(out),
                     "--plot", str(out.with_suffix(".png"))])
    assert code == 0, buf_err.getvalue()
    return out, buf_out.getvalue(), buf_err.getvalue()


@pytest.fixture(scope="module")
def camera_yaml(camera_run):
    return camera_run[0]


def test_camera_two_stage_plan_covers_the_image(camera_run):
    # the same 22 views planned with the guessed camera pose only (--plan guess) covered 71 % of the
    # cells (the board drifts to one side: the camera is 6 cm off the TCP's axis), these 88 % (from
    # the command line, once each)
    _, out, err = camera_run
    assert "first estimate from" in err and "the last 11 views pivot about the board's centre" in err
    cov = float(out.split("coverage: ")[1].split(" %")[0])
    assert cov >= 80, out


def test_camera_focal_within_half_a_percent(camera_yaml, capsys):
    truth = build_world("calibration_board").camera.intrinsics
    intr = load_intrinsics(camera_yaml)
    assert abs(intr.fx / truth.fx - 1) < 0.005 and abs(intr.fy / truth.fy - 1) < 0.005
    assert abs(intr.cx - truth.cx) < 3 and abs(intr.cy - truth.cy) < 3
    assert abs(intr.distortion[0] - truth.distortion[0]) < 0.03  # k1
    assert camera_yaml.with_suffix(".png").stat().st_size > 5000


def test_hand_eye_within_1_mm_and_0_2_deg(camera_yaml, tmp_path, capsys):
    out = tmp_path / "he.toml"
    assert main(["calibrate", "hand-eye", "--config", CONFIG, "--views", "12", "--seed", "2", "--intrinsics",
                 str(camera_yaml), "--out", str(out), "--plot", str(tmp_path / "he.png")]) == 0
    X = load_hand_eye(out)  # the file the cell's config points to ([arm] hand_eye)
    w = build_world("calibration_board")
    T = w.T_flange_camera
    assert np.linalg.norm(X[:3, 3] - T[:3, 3]) < 0.001
    assert rotation_error_deg(X[:3, :3], T[:3, :3]) < 0.2
    assert "daniilidis" in capsys.readouterr().out  # every method compared
    assert (tmp_path / "he.png").stat().st_size > 5000


def test_laser_line_within_0_3_px_of_the_ray_image(tmp_path, capsys):
    out = tmp_path / "ll.toml"
    assert main(["calibrate", "laser-line", "--config", CONFIG, "--scenario", "lines_laser_generic", "--seed", "1",
                 "--spot-noise", "0.2", "--out", str(out), "--plot", str(tmp_path / "ll.png")]) == 0
    fitted = load_laser_line(out)
    w = build_world("lines_laser_generic")
    true = w.truth().laser.epipolar_line
    assert max_distance_over_image(fitted, true, w.camera.intrinsics.width, w.camera.intrinsics.height) < 0.3
    text = capsys.readouterr()
    assert "of the ray's image" in text.out and "laser off" in text.err
    assert (tmp_path / "ll.png").stat().st_size > 5000


def test_aimed_poses_pivot_about_the_board_centre():
    """The second stage's plan: each view sees the board's centre at the image point planned for it,
    from 0.7-1.0 x the distance, no more oblique than the tilt."""
    from servocell.calibration.live import aimed_board_poses, edge_targets
    from servocell.cell.cli.calibrate import _parse_board
    from servocell.drivers.interfaces import CameraIntrinsics

    board = _parse_board("7x5:0.03:0.7:DICT_4X4_50")
    intr = CameraIntrinsics(800.0, 800.0, 322.0, 243.0, 640, 480)
    X = T_from_thetau([0.03, -0.05, 0.08], np.radians([2.0, -3.0, 88.0]))
    T_start = T_from_thetau([0.4, 0.1, 0.5], np.radians([180.0, 0.0, 0.0]))
    cam0 = T_start @ X
    centre = cam0[:3, :3] @ [0.02, -0.03, 0.45] + cam0[:3, 3]  # not on the start camera's axis
    d = np.linalg.norm(centre - cam0[:3, 3])
    targets = aimed_board_poses(16, T_start, centre, X, intr, board, np.random.default_rng(4), max_tilt_deg=45.0)
    planned = edge_targets(16, intr, (800 * 0.075 / d, 800 * 0.045 / d), np.random.default_rng(4))
    normal = (cam0[:3, 3] - centre) / d  # the start view, turned to the centre, looks along -normal
    for T, (u, v) in zip(targets, planned):
        C = T @ X
        p = C[:3, :3].T @ (centre - C[:3, 3])
        assert np.allclose(intr.fx * p[:2] / p[2] + [intr.cx, intr.cy], [u, v], atol=1e-6)
        dist = np.linalg.norm(p)
        assert 0.7 * d - 1e-9 <= dist <= d + 1e-9
        assert np.degrees(np.arccos(np.dot(normal, (C[:3, 3] - centre) / dist))) <= 45.0 + 1e-6
    us, vs = np.array(planned).T
    assert us.min() < 0.25 * 640 and us.max() > 0.75 * 640 and vs.min() < 0.25 * 480 and vs.max() > 0.75 * 480


def _synthetic_views(X, n=10, seed=0):
    """Corners (0.1 px of noise) of the 7x5 board seen from n TCP poses with the camera at X on the TCP."""
    import cv2

    from servocell.calibration.board import BoardView, calibration_poses
    from servocell.cell.cli.calibrate import _parse_board
    from servocell.servo.geometry import invert_T, make_T

    board = _parse_board("7x5:0.03:0.7:DICT_4X4_50")
    obj = np.asarray(board.getChessboardCorners(), float)
    T_base_board = T_from_thetau([0.3, -0.1, 0.0], np.zeros(3))
    K = np.array([[800.0, 0, 322], [0, 800, 243], [0, 0, 1]])
    tcps, views = [], []
    goal = T_base_board @ make_T(np.eye(3), [*obj.mean(axis=0)[:2], -0.45])  # facing the board, 0.45 m away
    rng = np.random.default_rng(seed)
    for cam in calibration_poses(n, goal, 0.45, rng):
        T_cam_board = invert_T(cam) @ T_base_board
        img, _ = cv2.projectPoints(obj, cv2.Rodrigues(T_cam_board[:3, :3])[0], T_cam_board[:3, 3], K, np.zeros(5))
        tcps.append(cam @ invert_T(X))
        views.append(BoardView(obj.copy(), img.reshape(-1, 2) + rng.normal(0, 0.1, (len(obj), 2)), np.arange(len(obj))))
    return board, tcps, views, T_base_board


def test_rough_hand_eye_and_its_sanity_checks():
    from servocell.calibration.live import BoardData, board_centre, rough_hand_eye
    from servocell.cell.cli.calibrate import _second_stage
    from servocell.drivers.interfaces import CameraIntrinsics
    from types import SimpleNamespace

    intr = CameraIntrinsics(800.0, 800.0, 322.0, 243.0, 640, 480)
    X = T_from_thetau([0.03, -0.05, 0.08], np.radians([2.0, -3.0, 88.0]))
    board, tcps, views, T_base_board = _synthetic_views(X)
    Xr, centre, _ = rough_hand_eye(tcps, views, intr, board)
    assert np.allclose(Xr, X, atol=2e-3)
    assert np.allclose(centre, (T_base_board @ np.append(board_centre(board), 1.0))[:3], atol=2e-3)
    far = T_from_thetau([0.6, 0.0, 0.3], np.zeros(3))  # a camera 0.67 m from the TCP: absurd
    board, tcps, views, _ = _synthetic_views(far)
    with pytest.raises(CalibrationRefused, match="0.67 m from the TCP"):
        rough_hand_eye(tcps, views, intr, board)
    # the procedure then keeps the original plan (here: too few views for a first intrinsics)
    data = BoardData(views=views[:4] + [None] * 6, T_base_tcp=tcps, size=(640, 480))
    targets, note = _second_stage(SimpleNamespace(intrinsics=None, max_tilt=45.0), None,
                                  SimpleNamespace(truth={"world": None}), board, data, np.eye(4),
                                  np.random.default_rng(0), 8)
    assert targets is None and "keeping the original plan for the last 8 views" in note


# --- refusals and bad input ----------------------------------------------------------------------


def test_refuses_a_scenario_without_laser_or_board(tmp_path, capsys):
    assert main(["calibrate", "laser-line", "--config", CONFIG, "--out", str(tmp_path / "ll.toml")]) == 2
    assert "calibration_board has no [laser]" in capsys.readouterr().err
    assert main(["calibrate", "camera", "--config", CONFIG, "--scenario", "pure_rotation",
                 "--out", str(tmp_path / "c.yaml")]) == 2
    assert "pure_rotation has no charuco board" in capsys.readouterr().err


def test_refuses_when_the_board_is_not_in_view(tmp_path, capsys):
    src = (Path(__file__).resolve().parents[1] / "sim" / "scenarios" / "calibration_board.toml").read_text()
    away = tmp_path / "away.toml"
    away.write_text(src.replace('rotation_deg = [0.0, 0.0, 0.0]', 'rotation_deg = [0.0, 70.0, 0.0]', 1))
    assert main(["calibrate", "camera", "--config", CONFIG, "--scenario", str(away), "--out", str(tmp_path / "c.yaml")]) == 1
    assert "not in view at the start pose" in capsys.readouterr().err
    assert not (tmp_path / "c.yaml").exists()


def test_refuses_poses_outside_the_workspace(tmp_path, capsys):
    cfg = Path(CONFIG).read_text().replace("max_angular_speed = 1.0\n", "max_angular_speed = 1.0\n"
                                           "workspace_min = [0.5, -0.1, 0.5]\nworkspace_max = [0.6, 0.0, 0.56]\n")
    p = tmp_path / "tight.toml"
    p.write_text(cfg)
    assert main(["calibrate", "hand-eye", "--config", str(p), "--views", "10", "--out", str(tmp_path / "he.toml")]) == 1
    err = capsys.readouterr().err
    assert "inside the arm's workspace [0.5, -0.1, 0.5] .. [0.6, 0.0, 0.56]" in err and "calibration refused" in err
    assert not (tmp_path / "he.toml").exists()


def test_bad_input_is_named(tmp_path, capsys):
    assert main(["calibrate", "camera", "--config", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "c.yaml")]) == 2
    assert "no such configuration file" in capsys.readouterr().err
    real = Path(__file__).resolve().parents[1] / "deploy" / "workcell.example.toml"
    assert main(["calibrate", "hand-eye", "--config", str(real), "--scenario", "calibration_board",
                 "--out", str(tmp_path / "he.toml")]) == 2
    assert "real cell" in capsys.readouterr().err
    assert main(["calibrate", "camera", "--config", CONFIG, "--images", str(tmp_path), "--out", str(tmp_path / "c.yaml")]) == 2
    assert main(["calibrate", "camera", "--images", str(tmp_path), "--out", str(tmp_path / "c.yaml")]) == 2
    assert "no images" in capsys.readouterr().err


# --- move_to and the laser-off reference on fakes -------------------------------------------------


class FakeArm:
    """Integrates the commanded TCP twist (TCP frame) in a thread-free way: each state() call advances
    by the time since the last one. ``stuck``: ignores commands; ``status``: what it reports."""

    def __init__(self, T, limits=ArmLimits(), stuck=False, status=ArmStatus.READY):
        self.T, self.limits, self.stuck, self.status = np.array(T, float), limits, stuck, status
        self.twist = np.zeros(6)
        self.t = time.monotonic()
        self.stops = 0

    def state(self):
        now = time.monotonic()
        dt, self.t = now - self.t, now
        if not self.stuck:
            v, w = self.twist[:3], self.twist[3:]
            self.T = self.T @ T_from_thetau(v * dt, w * dt)  # small step in the TCP frame
        R = self.T[:3, :3]
        return ArmState(time.monotonic_ns(), self.T.copy(), np.concatenate([R @ self.twist[:3], R @ self.twist[3:]]),
                        self.status, "" if self.status is ArmStatus.READY else "fake fault")

    def speed_camera(self, twist):
        if self.status is not ArmStatus.READY:
            return False
        self.state()
        self.twist = np.asarray(twist, float)
        return True

    def stop(self):
        self.state()
        self.twist = np.zeros(6)
        self.stops += 1


def test_move_to_reaches_a_pose_within_the_limits():
    arm = FakeArm(np.eye(4), ArmLimits(max_linear_speed=0.3, max_angular_speed=1.0, max_linear_accel=2.0))
    target = T_from_thetau([0.05, -0.03, 0.04], np.radians([10.0, -5.0, 20.0]))
    speeds = []
    orig = arm.speed_camera
    arm.speed_camera = lambda tw: speeds.append(np.asarray(tw)) or orig(tw)
    st = move_to(arm, target, tol_m=1e-3, tol_deg=0.2, timeout_s=10.0)
    assert np.linalg.norm(st.T_base_tcp[:3, 3] - target[:3, 3]) < 1e-3
    assert rotation_error_deg(st.T_base_tcp[:3, :3], target[:3, :3]) < 0.2
    sp = np.array(speeds)
    assert np.linalg.norm(sp[:, :3], axis=1).max() <= 0.3 + 1e-9 and np.linalg.norm(sp[:, 3:], axis=1).max() <= 1.0 + 1e-9
    assert arm.stops >= 1 and not arm.twist.any()  # at rest at the end


def test_move_to_refuses_clearly():
    target = T_from_thetau([0.05, 0.0, 0.0], np.zeros(3))
    with pytest.raises(PoseNotReached, match="outside the arm's workspace"):
        move_to(FakeArm(np.eye(4), ArmLimits(workspace_min=(-0.1, -0.1, -0.1), workspace_max=(0.02, 0.1, 0.1))), target)
    stuck = FakeArm(np.eye(4), stuck=True)
    with pytest.raises(PoseNotReached, match="not reached within 1 s: still 50.0 mm"):
        move_to(stuck, target, timeout_s=1.0)
    assert not stuck.twist.any()  # stopped
    with pytest.raises(PoseNotReached, match="refused motion: protective_stop fake fault"):
        move_to(FakeArm(np.eye(4), status=ArmStatus.PROTECTIVE_STOP), target)


class FakeLaser:
    def __init__(self):
        self.is_on = False

    def on(self):
        self.is_on = True
        return True

    def off(self):
        self.is_on = False
        return True


class FakeCamera:
    """A flat grey image, the laser's spot at (200, 150) while the laser is on, and an optional lamp."""

    name = "fake"

    def __init__(self, laser, lamp=None):
        self.laser, self.lamp, self.k = laser, lamp, 0

    def read(self, timeout_s=1.0):
        img = np.full((240, 320), 60.0)
        v, u = np.mgrid[0:240, 0:320]
        if self.laser.is_on:
            img += 180 * np.exp(-((u - 200.3) ** 2 + (v - 150.6) ** 2) / 8.0)
        if self.lamp is not None:
            img += self.lamp[2] * np.exp(-((u - self.lamp[0]) ** 2 + (v - self.lamp[1]) ** 2) / 8.0)
        self.k += 1
        return Frame(np.clip(img, 0, 255).astype(np.uint8), time.monotonic_ns(), self.k)


def test_laser_off_reference():
    laser = FakeLaser()
    ref = laser_off_check(FakeCamera(laser), laser)
    assert np.allclose(ref["spot_px"], [200.3, 150.6], atol=0.1) and ref["contrast_off"] == 0 and not laser.is_on
    with pytest.raises(CalibrationRefused, match="nearly as bright as the laser's"):
        laser_off_check(FakeCamera(laser, lamp=(50, 50, 170)), laser)
    with pytest.raises(CalibrationRefused, match="there with the laser off too"):
        laser_off_check(FakeCamera(laser, lamp=(50, 50, 195)), laser)  # the lamp is the brightest
    assert not laser.is_on
    dark = FakeLaser()
    dark.on = lambda: True  # the beam never lights
    with pytest.raises(CalibrationRefused, match="no spot is seen"):
        laser_off_check(FakeCamera(dark), dark)


# --- --manual: the board moved by hand in front of a still camera (a USB camera on an image sequence) ----


def test_manual_mode_on_an_image_sequence(tmp_path, capsys):
    import cv2

    from servocell.calibration.board import calibration_poses

    w = build_world("calibration_board")
    frames = tmp_path / "frames"
    frames.mkdir()
    poses = calibration_poses(24, w.T_base_goal, 0.45, np.random.default_rng(5))
    k, usable = 0, 0
    board = build_world("calibration_board")  # only for its board
    from servocell.cell.cli.calibrate import _sim_board
    from servocell.calibration.board import detect_board

    board = _sim_board(board, "calibration_board")
    for T in poses:
        w.set_camera_pose(T)
        img = w.render().image
        v = detect_board(img, board)
        usable += v is not None and len(v.ids) >= 12  # what manual mode keeps: 12 corners at least
        for _ in range(2):  # the operator holds each view for two frames: only one is kept
            cv2.imwrite(str(frames / f"{k:04d}.png"), img)
            k += 1
    cfg = tmp_path / "cell.toml"
    cfg.write_text(f'[cell]\nname = "bench"\n[camera]\nkind = "usb"\nsource = "{frames}/%04d.png"\nfps = 30\n')
    out = tmp_path / "cam.yaml"
    assert main(["calibrate", "camera", "--config", str(cfg), "--manual", "--every", "0", "--views", "30",
                 "--out", str(out)]) == 0
    err = capsys.readouterr().err
    kept = int(err.split(" views kept")[0].split()[-1])
    # each new view once (two of them may look alike), the repeated frames never
    assert usable >= 15 and usable - 2 <= kept <= usable
    truth = w.camera.intrinsics
    intr = load_intrinsics(out)
    assert abs(intr.fx / truth.fx - 1) < 0.005
    v = detect_board(img, board)
    assert not is_new_view(v, [v])
    moved = BoardView(v.object_points, v.image_points + [30.0, 0.0], v.ids)
    assert is_new_view(moved, [v]) and not is_new_view(moved, [v, moved])
    # a simulated cell's board does not move
    assert main(["calibrate", "camera", "--config", CONFIG, "--manual", "--out", str(out)]) == 2
    assert "board does not move" in capsys.readouterr().err
