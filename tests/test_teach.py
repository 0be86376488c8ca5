"""The real-cell path rehearsed on emulators: `servocell teach`'s procedure at the goal and on the way
to the start, then the cell run from a real-cell config (taught file, hand-eye file, intrinsics file,
URArm at the emulator's address) with the synthetic camera as its camera ([camera] kind = "sim")."""

import json
import os
import threading
import time

import numpy as np
import pytest

from servocell.cell.config import config_from_dict
from servocell.cell.devices import real_arm_spec, real_camera_spec
from servocell.cell.devices import make_arm, make_camera
from servocell.cell.procedures.teach import TeachError, follow_points, teach_points, write_taught
from servocell.drivers.camera_calibration import save_intrinsics
from servocell.drivers.interfaces import CameraIntrinsics
from servocell.drivers.ur import URArm
from servocell.servo.geometry import invert_T, rotation_angle, thetau_from_rotation
from servocell.sim.scenario import build_world
from servocell.sim.ur_controller import EmulatorProcess
from _util import run_summary  # noqa: E402

pytestmark = pytest.mark.timeout(150)


def _pose(T) -> str:
    return ",".join(f"{v:.9f}" for v in list(T[:3, 3]) + list(thetau_from_rotation(T[:3, :3])))


def _drive_to(arm: URArm, T_target: np.ndarray, done: threading.Event, timeout_s: float = 30.0) -> None:
    """The operator, jogging the TCP to a pose (P control on speedL, base frame).

    Like an operator, it gives up where the arm no longer gets closer (the workspace box holds it
    back), after 1 s without 0.5 mm or 0.005 rad of progress.
    """
    end = time.monotonic() + timeout_s
    best, best_t = np.inf, time.monotonic()
    try:
        while time.monotonic() < end:
            T = arm.state().T_base_tcp
            dp = T_target[:3, 3] - T[:3, 3]
            w = thetau_from_rotation(T_target[:3, :3] @ T[:3, :3].T)
            if np.linalg.norm(dp) < 5e-4 and np.linalg.norm(w) < 2e-3:
                break
            err = np.linalg.norm(dp) + 0.1 * np.linalg.norm(w)
            if err < best - 5e-4:
                best, best_t = err, time.monotonic()
            elif time.monotonic() - best_t > 1.0:
                break
            v, om = 2.0 * dp, 2.0 * w  # slowly (<= 3 cm/s, 0.25 rad/s): the tracker must follow on a busy machine
            v *= min(1.0, 0.03 / max(np.linalg.norm(v), 1e-9))
            om *= min(1.0, 0.25 / max(np.linalg.norm(om), 1e-9))
            arm.speed_base(np.r_[v, om])
            time.sleep(0.008)
    finally:
        arm.stop()
        time.sleep(0.3)
        done.set()


def _write_hand_eye(path, T_flange_camera) -> None:
    """The true hand-eye, in the file `servocell calibrate hand-eye` writes."""
    tu = np.degrees(thetau_from_rotation(T_flange_camera[:3, :3]))
    path.write_text(f"[hand_eye]\ntranslation = {list(map(float, T_flange_camera[:3, 3]))}\n"
                    f"rotation_deg = {list(map(float, tu))}\n")


def _marks_px(world, T_base_tcp) -> np.ndarray:
    world.arm.set_pose(T_base_tcp)
    m = world.truth().marks
    return np.asarray(m.centroid_px)[np.asarray(m.visible)]


def test_real_cell_path_rehearsed_on_emulators_teach_then_run(tmp_path):
    world = build_world("pure_rotation", auto_advance=False, record_history=False)
    T_fc = world.T_flange_camera
    T_goal_tcp = world.T_base_goal @ invert_T(T_fc)
    T_start_tcp = world.arm.T_base_tcp.copy()
    intr = world.camera.intrinsics
    with EmulatorProcess(version="3.15.0", pose=_pose(T_goal_tcp)) as emu:
        _write_hand_eye(tmp_path / "hand_eye.toml", T_fc)
        # the coarse calibration of the simulated runs: focal 20 % off, principal point at the centre
        save_intrinsics(tmp_path / "cam.yaml", CameraIntrinsics(intr.fx * 1.2, intr.fy * 1.2, intr.width / 2,
                                                                intr.height / 2, intr.width, intr.height))
        data = {"cell": {"name": "rehearsal"},
                # the emulated controller shares the 2 cores with the whole cell: a generous stale-state
                # limit (a real controller has its own CPU; the default 0.05 s is for it)
                "arm": {"host": emu.host, "hand_eye": "hand_eye.toml", "max_linear_speed": 0.25,
                        "state_timeout_s": 0.15},
                "camera": {"kind": "sim", "scenario": "pure_rotation", "emulator": f"{emu.host}:{emu.control_port}",
                           "intrinsics": "cam.yaml", "fps": 30.0},
                "task": {"kind": "points", "desired": "taught.json"},
                "servo": {"converged_px": 0.3},
                "runtime": {"max_feature_age_s": 0.07, "max_data_age_s": 0.08, "twist_timeout_s": 0.06},
                "zenoh": {"base_port": 23000 + (os.getpid() * 17) % 5000}}
        cfg = config_from_dict(data, str(tmp_path / "lab.toml"))

        # teach at the goal, then the operator drives to the start while the marks are followed
        camera = make_camera(real_camera_spec(cfg))
        camera.start()
        arm = make_arm(real_arm_spec(cfg, T_fc))  # the driver as `servocell teach` makes it
        try:
            desired = teach_points(camera, frames=10)
            truth_goal = _marks_px(world, T_goal_tcp)
            assert len(desired) == len(truth_goal) == 12
            d = np.linalg.norm(desired[:, None] - truth_goal[None], axis=2).min(1)
            assert d.max() < 0.1, d
            assert arm.enable(15.0), arm.state().reason
            done = threading.Event()
            op = threading.Thread(target=_drive_to, args=(arm, T_start_tcp, done), daemon=True)
            op.start()
            start = follow_points(camera, desired, done.is_set, timeout_s=40.0)
            op.join(5.0)
            T_now = np.array(emu.state()["T_base_tcp"])
            truth_start = _marks_px(world, T_now)
            # same order as desired: mark i taught at the goal is mark i at the start
            order = np.linalg.norm(desired[:, None] - truth_goal[None], axis=2).argmin(1)
            err = np.linalg.norm(start - truth_start[order], axis=1)
            assert err.max() < 0.2, err
            assert np.degrees(rotation_angle(T_now[:3, :3].T @ T_goal_tcp[:3, :3])) > 20  # it did move away
        finally:
            camera.stop()
            arm.close()
        write_taught(tmp_path / "taught.json", {"task": "points", "desired": desired.tolist(),
                                                "start_points": start.tolist()})

        # the cell from the real-cell config
        from servocell.cell.runtime.supervisor import Cell
        from servocell.cell.runtime.plan import plan_cell

        plan = plan_cell(cfg)
        tracker = next(s for s in plan.specs if s.kind == "tracker")
        assert np.allclose(tracker.start_points, start)
        assert next(s for s in plan.specs if s.kind == "arm").arm_spec["host"] == emu.host
        with Cell(plan) as cell:
            rep = cell.run(duration_s=50.0)
        assert rep["converged"], run_summary(rep)
        T_end = np.array(emu.state()["T_base_tcp"]) @ T_fc
        D = invert_T(T_end) @ world.T_base_goal
        assert np.linalg.norm(D[:3, 3]) < 0.005 and np.degrees(rotation_angle(D[:3, :3])) < 0.5, D


def test_follow_refuses_when_marks_are_lost_and_teach_when_too_few(tmp_path):
    class Frames:
        def __init__(self, images):
            self.images = list(images)

        def read(self, timeout_s=1.0):
            from servocell.drivers.interfaces import Frame

            img = self.images.pop(0) if len(self.images) > 1 else self.images[0]
            return Frame(img, time.monotonic_ns(), 0, "cam", "mono8")

    world = build_world("pure_rotation", auto_advance=False, record_history=False)
    world.set_camera_pose(world.T_base_goal)
    img = world.render().image
    desired = teach_points(Frames([img] * 3), frames=3)
    blank = np.zeros_like(img)
    with pytest.raises(TeachError, match="marks lost on the way"):
        follow_points(Frames([img, blank, blank]), desired, iter([False, False, True]).__next__)
    with pytest.raises(TeachError, match="no marks"):
        teach_points(Frames([blank]), frames=2)
    crop = img.copy()
    crop[:, : img.shape[1] // 2] = 0  # half the board: fewer than 8 marks
    with pytest.raises(TeachError, match="marks seen at the goal"):
        teach_points(Frames([crop]), frames=2)
    # the taught file is what the runtime reads
    p = write_taught(tmp_path / "t.json", {"task": "points", "desired": desired.tolist(), "start_points": None})
    assert json.loads(p.read_text())["desired"] == desired.tolist()


def test_lines_real_cell_path_rehearsed_teach_with_k_jog_then_run(tmp_path):
    from servocell.cell.loops.lines import _truth_features
    from servocell.cell.procedures.sim_teach import segments_truth, teach_lines_in_world
    from servocell.cell.procedures.teach import ArmJog, follow_lines, teach_lines
    from servocell.drivers.laser import SerialLaser
    from servocell.servo.line_laws import orientation_error_deg
    from servocell.sim.laser import LaserBeamLink
    from servocell.sim.laser_firmware import LaserFirmwareEmulator

    world = build_world("lines_laser_generic", auto_advance=False, record_history=False)
    T_fc = world.T_flange_camera
    T_goal_tcp = world.T_base_goal @ invert_T(T_fc)
    T_start_tcp = world.arm.T_base_tcp.copy()
    world.set_camera_pose(world.T_base_goal)
    gt, ends_true = segments_truth(world)
    U_goal, _ = _truth_features(gt)
    epi = gt.laser.epipolar_line
    # the k the simulated cell measures by teleporting the camera (reference for the jog's)
    ref = teach_lines_in_world(build_world("lines_laser_generic", auto_advance=False, record_history=False), 5)
    beam = LaserBeamLink(str(tmp_path / "beam"), create=True)
    with EmulatorProcess(version="3.15.0", pose=_pose(T_goal_tcp)) as emu, LaserFirmwareEmulator(beam) as fw:
        _write_hand_eye(tmp_path / "hand_eye.toml", T_fc)
        intr = world.camera.intrinsics
        save_intrinsics(tmp_path / "cam.yaml", intr)
        (tmp_path / "laser_line.toml").write_text(
            f"[laser_line]\nline = {list(map(float, epi))}\norigin_px = [0.0, 0.0]\ndirection = [{-epi[1]}, {epi[0]}]\n")
        data = {"cell": {"name": "rehearsal_lines"},
                "arm": {"host": emu.host, "hand_eye": "hand_eye.toml", "state_timeout_s": 0.15,
                        "workspace_max": [1.3, 1.0, 1.2]},  # the start lies at x = 1.12 m
                "camera": {"kind": "sim", "scenario": "lines_laser_generic", "fps": 30.0,
                           "emulator": f"{emu.host}:{emu.control_port}", "intrinsics": "cam.yaml", "laser_link": "beam"},
                "laser": {"port": fw.link},
                "task": {"kind": "lines", "desired": "taught.json"},
                "lines": {"laser_line": "laser_line.toml"},
                "runtime": {"max_feature_age_s": 0.07, "max_data_age_s": 0.08, "twist_timeout_s": 0.06},
                "zenoh": {"base_port": 24000 + (os.getpid() * 13) % 5000}}
        cfg = config_from_dict(data, str(tmp_path / "lab.toml"))
        camera = make_camera(real_camera_spec(cfg))
        camera.start()
        arm = make_arm(real_arm_spec(cfg, T_fc))  # the driver as `servocell teach` makes it
        laser = SerialLaser(fw.link)
        try:
            assert arm.enable(15.0), arm.state().reason
            assert laser.on()
            # a camera that stalls during the k jog: the teach fails, and the arm is back at the goal
            class Stalling:
                def __init__(self, cam, after):
                    self.cam, self.n, self.after = cam, 0, after

                def read(self, timeout_s=1.0):
                    self.n += 1
                    return None if self.n > self.after else self.cam.read(timeout_s)

            with pytest.raises(TeachError, match="no frame while measuring k"):
                stalling = Stalling(camera, 7)
                teach_lines(stalling, ArmJog(arm, stalling), None, None, world.camera.K, epi, frames=5)
            T_back = np.array(emu.state()["T_base_tcp"])
            assert np.linalg.norm(T_back[:3, 3] - T_goal_tcp[:3, 3]) < 0.001, "not returned to the goal"
            # no clicks: the trihedron is found in the goal image (tracking.trihedron_detect)
            taught, tracker = teach_lines(camera, ArmJog(arm, camera), None, None, world.camera.K, epi, frames=5,
                                          image_path=tmp_path / "taught.png")
            assert (tmp_path / "taught.png").stat().st_size > 1000
            assert np.linalg.norm(np.array(taught["goal_junction_px"]) - gt.junction_px) < 0.2
            u_star = np.array(taught["u_star"])
            order = np.abs(u_star @ U_goal.T).argmax(1)  # the finder's edge order is its own
            assert sorted(order) == [0, 1, 2]
            assert orientation_error_deg(u_star, U_goal[order]) < 0.3
            assert abs(taught["laser_k"] / ref.laser_k - 1) < 0.05, (taught["laser_k"], ref.laser_k)
            T_back = np.array(emu.state()["T_base_tcp"])
            assert np.linalg.norm(T_back[:3, 3] - T_goal_tcp[:3, 3]) < 0.002  # the jog came back
            done = threading.Event()
            op = threading.Thread(target=_drive_to, args=(arm, T_start_tcp, done), daemon=True)
            op.start()
            J, E = follow_lines(camera, tracker, done.is_set, timeout_s=40.0)
            op.join(5.0)
            world.arm.set_pose(np.array(emu.state()["T_base_tcp"]))
            assert np.linalg.norm(J - world.truth().junction_px) < 1.0
        finally:
            laser.off()
            laser.close()
            camera.stop()
            arm.close()
        taught.update(start_junction_px=J.tolist(), start_ends_px=E.tolist())
        write_taught(tmp_path / "taught.json", taught)

        from servocell.cell.runtime.supervisor import Cell

        from servocell.cell.runtime.plan import plan_cell

        with Cell(plan_cell(cfg)) as cell:
            rep = cell.run(duration_s=60.0)
        assert rep["converged"], run_summary(rep)
        T_end = np.array(emu.state()["T_base_tcp"]) @ T_fc
        D = invert_T(T_end) @ world.T_base_goal
        assert np.linalg.norm(D[:3, 3]) < 0.005 and np.degrees(rotation_angle(D[:3, :3])) < 0.3, D
    beam.close()
