"""World: arm motion against the analytic solution, limits, latency, camera twists, goal, history."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from servocell.drivers.interfaces import ArmLimits
from servocell.servo.geometry import T_from_thetau, invert_T, rotation_angle, thetau_from_rotation
from servocell.sim.arm import SimArm
from servocell.sim.scenario import build_world, paper_displacement


def test_constant_twist_matches_trapezoidal_profile():
    """Command v along x (and w about z) from rest: speed ramps at a_max then stays at v.
    Continuous solution: p(T) = v T - v^2 / (2 a) for T > v / a; the discrete integration (the arm
    updates the speed, then moves, each step) is within one step of it."""
    lim = ArmLimits(max_linear_speed=0.5, max_angular_speed=2.0, max_linear_accel=0.8, max_angular_accel=3.0)
    arm = SimArm(limits=lim)
    v, w, dt, T = 0.2, 0.5, 0.001, 1.0
    arm.speed_base(np.array([v, 0, 0, 0, 0, w]))
    for _ in range(int(round(T / dt))):
        arm.step(dt)
    p = arm.T_base_tcp[:3, 3]
    assert p[0] == pytest.approx(v * T - v * v / (2 * lim.max_linear_accel), abs=v * dt)
    assert abs(p[1]) < 1e-12 and abs(p[2]) < 1e-12
    theta = w * T - w * w / (2 * lim.max_angular_accel)
    R = arm.T_base_tcp[:3, :3]
    assert np.allclose(thetau_from_rotation(R), [0, 0, theta], atol=w * dt)
    assert np.allclose(arm.twist, [v, 0, 0, 0, 0, w])


def test_limits_respected_and_direction_kept():
    lim = ArmLimits(max_linear_speed=0.1, max_angular_speed=0.5, max_linear_accel=0.5, max_angular_accel=2.0)
    arm = SimArm(limits=lim)
    dt = 0.002
    rng = np.random.default_rng(1)
    prev = arm.twist
    for k in range(600):
        if k % 50 == 0:
            arm.speed_base(rng.normal(0, 2.0, 6))  # far beyond the limits
        arm.step(dt)
        tw = arm.twist
        assert np.linalg.norm(tw[:3]) <= lim.max_linear_speed + 1e-12
        assert np.linalg.norm(tw[3:]) <= lim.max_angular_speed + 1e-12
        assert np.linalg.norm(tw[:3] - prev[:3]) <= lim.max_linear_accel * dt + 1e-12
        assert np.linalg.norm(tw[3:] - prev[3:]) <= lim.max_angular_accel * dt + 1e-12
        prev = tw
    cmd = np.array([3.0, 4.0, 0, 0, 0, 0.1])  # |v| = 5 -> scaled to 0.1, direction kept
    arm.speed_base(cmd)
    for _ in range(500):
        arm.step(dt)
    assert np.allclose(arm.twist, cmd * 0.02, atol=1e-9)


def test_command_latency():
    arm = SimArm(latency_s=0.03)
    arm.speed_base(np.array([0.1, 0, 0, 0, 0, 0]))
    for _ in range(14):  # 28 ms: not yet in effect
        arm.step(0.002)
    assert np.allclose(arm.T_base_tcp[:3, 3], 0) and np.allclose(arm.twist, 0)
    for _ in range(2):
        arm.step(0.002)
    assert arm.twist[0] > 0


def test_sim_arm_is_an_arm_expiry_refusals_and_enable():
    from servocell.drivers.interfaces import Arm, ArmStatus
    arm = SimArm(limits=ArmLimits(max_linear_accel=10.0), start_time_ns=1_000_000_000)
    assert isinstance(arm, Arm)
    assert not arm.speed_base(np.array([np.nan, 0, 0, 0, 0, 0]))
    assert not arm.speed_base(np.array([0.1, 0, 0, 0, 0, 0]), expires_ns=arm.time_ns)  # already too old
    assert arm.speed_base(np.array([0.1, 0, 0, 0, 0, 0]), expires_ns=arm.time_ns + 50_000_000)
    for _ in range(20):  # 40 ms: moving at 0.1 m/s
        arm.step(0.002)
    assert arm.twist[0] == pytest.approx(0.1)
    for _ in range(30):  # past the expiry: it decelerates to rest by itself
        arm.step(0.002)
    assert np.allclose(arm.twist, 0)
    arm.fault(ArmStatus.PROTECTIVE_STOP, "test")
    assert not arm.speed_camera(np.array([0.1, 0, 0, 0, 0, 0]))
    assert arm.enable(1.0) and arm.state().status is ArmStatus.READY
    arm.close()


def test_sim_arm_speed_camera_moves_its_camera():
    """speed_camera with the camera 0.1 m along the TCP z: spinning about the camera's own axis
    leaves the camera centre in place (the same conversion as the world's)."""
    T_tcp_camera = T_from_thetau([0, 0, 0.1], [0.3, 0, 0])
    arm = SimArm(limits=ArmLimits(max_angular_accel=100.0), T_tcp_camera=T_tcp_camera)
    T0 = arm.T_base_tcp @ T_tcp_camera
    for _ in range(200):
        assert arm.speed_camera(np.array([0, 0, 0, 0, 0, 0.5]))
        arm.step(0.001)
    T_base_cam = arm.T_base_tcp @ T_tcp_camera
    assert np.allclose(T_base_cam[:3, 3], T0[:3, 3], atol=1e-4)
    # about the camera's own z axis, 0.5 rad/s for 0.2 s less the 5 ms ramp
    assert np.allclose(thetau_from_rotation(T0[:3, :3].T @ T_base_cam[:3, :3]), [0, 0, 0.1 - 0.5 * 0.005 / 2], atol=2e-3)
    w = build_world("pure_rotation")
    assert np.allclose(w.arm.T_tcp_camera, w.T_flange_camera)


def test_camera_twist_rotates_about_the_camera_centre():
    """A pure rotation about the optical axis (closed loop at 500 Hz, re-commanded every step)
    turns the camera on the spot although the camera is 10 cm off the flange."""
    w = build_world("pure_rotation")
    assert np.linalg.norm(w.T_flange_camera[:3, 3]) > 0.05
    c0, R0 = w.T_base_camera[:3, 3].copy(), w.T_base_camera[:3, :3].copy()
    wz = 0.3
    for _ in range(500):
        assert w.speed_camera(np.array([0, 0, 0, 0, 0, wz]))
        w.step(0.002)
    T = w.T_base_camera
    assert np.linalg.norm(T[:3, 3] - c0) < 2e-4
    dR = R0.T @ T[:3, :3]  # rotation in the camera frame: about its z axis
    tu = thetau_from_rotation(dR)
    assert abs(tu[0]) < 1e-6 and abs(tu[1]) < 1e-6
    ramp = wz * wz / (2 * w.arm.limits.max_angular_accel)
    assert tu[2] == pytest.approx(wz * 1.0 - ramp, abs=2e-3)


def test_camera_twist_translation_is_in_camera_axes():
    w = build_world("generic_displacement")
    Rbc = w.T_base_camera[:3, :3].copy()
    c0 = w.T_base_camera[:3, 3].copy()
    for _ in range(250):
        w.speed_camera(np.array([0, 0, 0.05, 0, 0, 0]))
        w.step(0.004)
    d = w.T_base_camera[:3, 3] - c0
    assert np.allclose(Rbc.T @ d / np.linalg.norm(d), [0, 0, 1], atol=1e-9)
    assert rotation_angle(Rbc.T @ w.T_base_camera[:3, :3]) < 1e-12


def test_history_records_every_step():
    w = build_world("pure_rotation")
    t, T = w.history()
    assert len(t) == 1 and np.allclose(T[0], w.T_base_camera)
    w.speed_camera(np.array([0.01, 0, 0, 0, 0, 0]))
    for _ in range(10):
        w.step(0.01)
    t, T = w.history()
    assert len(t) == 11 and np.all(np.diff(t) == 10_000_000)
    assert np.allclose(T[-1], w.T_base_camera) and not np.allclose(T[-1], T[0])
    w.advance_to(w.time_ns + 5_000_000)  # in physics_dt (2 ms) steps
    assert len(w.history()[0]) == 14 and w.time_ns == 105_000_000


@settings(max_examples=30, deadline=None)
@given(t=st.lists(st.floats(-0.2, 0.2), min_size=3, max_size=3),
       r=st.lists(st.floats(-60.0, 60.0), min_size=3, max_size=3))
def test_build_world_start_pose_relative_to_goal(t, r):
    w = build_world("pure_rotation", overrides={"start": {"translation": t, "rotation_deg": r}})
    T_goal_start = T_from_thetau(np.array(t), np.radians(r))
    assert np.allclose(invert_T(w.T_camera_goal), T_goal_start, atol=1e-9)
    R, tt = w.relative_to_goal()  # X = R X* + t
    R2, t2 = paper_displacement(w.scenario)
    assert np.allclose(R, R2, atol=1e-9) and np.allclose(tt, t2, atol=1e-9)
    # the goal is the scene's goal pose, and the world's history starts at the start pose
    assert np.allclose(w.T_base_goal, w.T_base_object @ w.scene.T_object_goal, atol=1e-12)
    assert np.allclose(w.history()[1][0], w.T_base_camera)


def test_at_goal_the_desired_image_and_depths():
    w = build_world("pure_rotation")
    w.set_camera_pose(w.T_base_goal)
    R, t = w.relative_to_goal()
    assert np.allclose(R, np.eye(3)) and np.allclose(t, 0)
    d = w.mark_depths()
    assert sorted(set(np.round(d, 6))) == [0.54, 0.57, 0.6]  # the three planes, Z* = 0.6 m
    px = w.mark_pixels("centre")
    assert np.allclose(px[0], [320 - 800 * 0.08 / 0.6, 240 + 800 * 0.08 / 0.6])


def test_paper_scenarios_encode_the_papers_numbers():
    # pure rotation of -30 degrees about the optical axis
    w = build_world("pure_rotation")
    R, t = w.relative_to_goal()
    assert np.allclose(t, 0) and np.allclose(thetau_from_rotation(R), np.radians([0, 0, 30]))
    # generic displacement: t = [-1.3 55.2 4.1] cm, r = [36.2 -17.2 48.4] deg (start in goal frame)
    w = build_world("generic_displacement")
    Tgs = invert_T(w.T_camera_goal)
    assert np.allclose(Tgs[:3, 3], [-0.013, 0.552, 0.041])
    assert np.allclose(np.degrees(thetau_from_rotation(Tgs[:3, :3])), [36.2, -17.2, 48.4])
    # pure translation with the epipole on reference point p1 (mark 0): the goal camera centre,
    # projected into the start image, falls on mark 0's image
    w = build_world("pure_translation")
    R, t = w.relative_to_goal()
    assert np.allclose(R, np.eye(3))
    e = w.camera.K @ t
    e = e[:2] / e[2]
    assert np.linalg.norm(e - w.mark_pixels("centre")[0]) < 0.05
    # lines paper: 100 degrees about the optical axis; complex motion ~50 cm, ~80 degrees
    w = build_world("lines_pure_rotation")
    R, t = w.relative_to_goal()
    assert np.degrees(rotation_angle(R)) == pytest.approx(100) and np.allclose(t, 0)
    w = build_world("lines_complex_motion")
    Tgs = invert_T(w.T_camera_goal)
    assert 0.4 < np.linalg.norm(Tgs[:3, 3]) < 0.6 and 70 < np.degrees(rotation_angle(Tgs[:3, :3])) < 90
    w = build_world("lines_pure_translation")
    R, t = w.relative_to_goal()
    assert np.allclose(R, np.eye(3)) and np.linalg.norm(t) == pytest.approx(0.1, abs=0.005)


def test_speed_refused_when_faulted():
    from servocell.drivers.interfaces import Arm, ArmStatus
    w = build_world("pure_rotation")
    assert isinstance(w.arm, Arm)
    w.arm.fault(ArmStatus.PROTECTIVE_STOP, "test")
    assert not w.speed_camera(np.array([0.01, 0, 0, 0, 0, 0]))
    T0 = w.T_base_camera
    w.step(0.1)
    assert np.allclose(w.T_base_camera, T0)


def test_closed_loop_through_the_driver_interfaces_reaches_the_goal():
    """Position-based loop on ground truth at the camera's 60 frames/s, 30 ms command latency:
    frames come from camera.read() (which steps the world), twists go through speed_camera()."""
    w = build_world("large_displacement", overrides={"arm": {"latency_s": 0.03}})
    cam = w.camera
    last = None
    for _ in range(4 * 60):
        f = cam.read()
        assert f is not None and (last is None or f.frame_id == last + 1)
        last = f.frame_id
        T_cg = w.T_camera_goal
        twist = np.concatenate([2.0 * T_cg[:3, 3], 2.0 * thetau_from_rotation(T_cg[:3, :3])])
        assert w.speed_camera(twist)
    T_cg = w.T_camera_goal
    assert np.linalg.norm(T_cg[:3, 3]) < 1e-3 and np.degrees(rotation_angle(T_cg[:3, :3])) < 0.1
    assert f.timestamp_ns == w.time_ns == 4 * 60 * cam.period_ns - cam.period_ns
    t, T = w.history()
    assert len(t) > 4 * 500 * 0.9  # every 2 ms physics step recorded
