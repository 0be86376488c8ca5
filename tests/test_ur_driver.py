"""drivers.ur.URArm against the UR controller emulator: motion, limits, faults, supervision."""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

from servocell.drivers.interfaces import Arm, ArmLimits, ArmStatus
from servocell.drivers.ur import URArm
from servocell.sim.ur_controller import EmulatorProcess
from _util import wait_for  # noqa: E402

pytestmark = pytest.mark.timeout(60)

# generous state timeout: the 2-core CI machine has ~20 ms scheduling spikes
LIMITS = ArmLimits(max_linear_speed=0.1, max_angular_speed=0.5, max_linear_accel=1.0, max_angular_accel=4.0,
                   workspace_min=(-1.0, -1.0, 0.0), workspace_max=(0.6, 1.0, 1.0),
                   command_timeout_s=0.1, state_timeout_s=0.15)


# after a restart: DISABLED until enable(); PROGRAM_NOT_RUNNING when a loaded machine stalled the
# new client past the controller watchdog (which then stopped the program)
BLOCKED = (ArmStatus.DISABLED, ArmStatus.PROGRAM_NOT_RUNNING)


def stream(arm: URArm, twist, seconds: float, rate: float = 100.0) -> int:
    """Stream a twist; returns how many commands were accepted."""
    n = 0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        n += bool(arm.speed_base(np.asarray(twist, float)))
        time.sleep(1.0 / rate)
    return n


def true_pose(emu) -> np.ndarray:
    return np.array(emu.state()["tcp_pose"])


def true_twist(emu) -> np.ndarray:
    return np.array(emu.state()["tcp_twist"])


@pytest.fixture(scope="module")
def rig():
    """One emulator and one arm for the motion tests (each test re-enables and re-poses)."""
    emu = EmulatorProcess()
    arm = None
    try:
        arm = URArm(emu.host, LIMITS, T_tcp_camera=np.eye(4), restart_backoff_s=(0.2, 1.0))
        assert arm.wait_connected(15.0), arm.state().reason
        yield emu, arm
    finally:
        if arm is not None:
            arm.close()
        emu.close()


@pytest.fixture
def ready(rig):
    emu, arm = rig
    arm.stop()
    assert wait_for(lambda: np.all(true_twist(emu) == 0.0), 2.0)
    assert emu.control("set_pose 0.4 0.0 0.4 0.0 3.14159 0.0")["ok"]
    assert arm.enable(), arm.state().reason
    return emu, arm


def test_starts_disabled_then_enable(rig):
    emu, arm = rig
    assert isinstance(arm, Arm)
    # no enable() yet in this module's first test: motion refused
    if arm.state().status is ArmStatus.DISABLED:
        assert not arm.speed_base(np.array([0.01, 0, 0, 0, 0, 0]))
    assert arm.enable(), arm.state().reason
    st = arm.state()
    assert st.status is ArmStatus.READY and st.reason == ""
    assert np.allclose(st.T_base_tcp[:3, 3], true_pose(emu)[:3], atol=1e-6)
    assert time.monotonic_ns() - st.timestamp_ns < 0.1e9


def test_speed_base_moves_as_commanded_and_times_out(ready):
    emu, arm = ready
    p0 = true_pose(emu)
    v = np.array([0.05, -0.03, 0.02, 0.0, 0.0, 0.1])
    t0 = time.monotonic()
    n, end = 0, t0 + 10.0
    while n < 100 and time.monotonic() < end:  # 1 s of accepted commands at 100 Hz (more on a loaded machine)
        n += bool(arm.speed_base(v))
        time.sleep(0.01)
    assert n == 100, arm.state()
    assert np.allclose(true_twist(emu), v, atol=1e-9)
    assert np.allclose(arm.state().tcp_twist, v, atol=1e-6)
    # no more commands: the driver stops the arm after command_timeout_s
    assert wait_for(lambda: np.all(true_twist(emu) == 0.0), 1.0), "arm not stopped after command timeout"
    elapsed = time.monotonic() - t0
    d = true_pose(emu)[:3] - p0[:3]
    # along v (the ramps too: from rest, norm-bounded), for at least the streaming time at 100 Hz less the
    # ramps (a = 1 m/s^2: < 5 mm), and never faster than v
    u = v[:3] / np.linalg.norm(v[:3])
    assert np.linalg.norm(d - (d @ u) * u) < 1e-4, d
    assert 1.0 * np.linalg.norm(v[:3]) - 0.005 < d @ u <= np.linalg.norm(v[:3]) * elapsed + 1e-3, (d, elapsed)
    assert arm.state().status is ArmStatus.READY  # an idle arm stays ready
    assert arm.speed_base(np.zeros(6))


def test_a_command_past_its_expiry_stops_the_arm_though_it_is_still_streamed(ready):
    """expires_ns (the moment the data behind the command is too old): the client process stops the
    arm by then at its own rate while the caller keeps streaming; an already expired command is
    refused."""
    emu, arm = ready
    v = np.array([0.04, 0.0, 0.0, 0.0, 0.0, 0.0])
    assert not arm.speed_base(v, expires_ns=time.monotonic_ns() - 1)
    assert not arm.speed_base(v, expires_ns=float("nan"))
    expires = time.monotonic_ns() + int(0.4e9)
    moving_seen = False
    while time.monotonic_ns() < expires + 0.3e9:  # fresh commands (command_timeout_s never hit)
        arm.speed_base(v, expires_ns=expires)
        moving_seen |= bool(np.linalg.norm(true_twist(emu)) > 0.03)
        time.sleep(0.01)
    assert moving_seen
    st = emu.state()
    assert np.all(true_twist(emu) == 0.0)
    assert st["stop_cmd_ns"] > st["last_motion_cmd_ns"] > 0
    # the stop was commanded by the expiry (one control cycle early at most), not 0.3 s later
    assert -20e6 < st["stop_cmd_ns"] - expires < 40e6, (st["stop_cmd_ns"] - expires) * 1e-6
    assert arm.state().status is ArmStatus.READY
    assert arm.speed_base(v, expires_ns=time.monotonic_ns() + int(0.2e9))  # a fresh one moves again
    assert wait_for(lambda: np.linalg.norm(true_twist(emu)) > 0.01, 1.0)
    arm.stop()


def test_limits_clamp_speed_and_acceleration(ready):
    emu, arm = ready
    assert arm.speed_base(np.array([1.0, 1.0, 0.0, 0.0, 0.0, 3.0]))  # far above the limits
    samples = []
    end = time.monotonic() + 0.6
    while time.monotonic() < end:
        arm.speed_base(np.array([1.0, 1.0, 0.0, 0.0, 0.0, 3.0]))
        samples.append((time.monotonic(), true_twist(emu)))
        time.sleep(0.005)
    arm.stop()
    speeds = np.array([np.linalg.norm(s[:3]) for _, s in samples])
    rates = np.array([np.linalg.norm(s[3:]) for _, s in samples])
    assert speeds.max() <= LIMITS.max_linear_speed + 1e-9
    assert rates.max() <= LIMITS.max_angular_speed + 1e-9
    assert speeds[-1] == pytest.approx(LIMITS.max_linear_speed, rel=1e-6)
    # direction kept: vx = vy, and the (v, w) scaling is common
    v_end = samples[-1][1]
    assert v_end[0] == pytest.approx(v_end[1]) and v_end[5] == pytest.approx(3.0 * v_end[0] / 1.0)
    # ramp: 0.1 m/s at 1 m/s^2 takes 0.1 s; the first samples must be below it
    t_first = samples[0][0]
    for t, s in samples:
        assert np.linalg.norm(s[:3]) <= LIMITS.max_linear_accel * (t - t_first + 0.05) + 1e-9


def test_non_finite_commands_refused(ready):
    emu, arm = ready
    assert not arm.speed_base(np.array([np.nan, 0, 0, 0, 0, 0]))
    assert not arm.speed_base(np.array([0, 0, np.inf, 0, 0, 0]))
    assert not arm.speed_camera(np.array([0, 0, 0, np.nan, 0, 0]))
    time.sleep(0.05)
    assert np.all(true_twist(emu) == 0.0)


def test_workspace_box_stops_at_the_wall_and_allows_coming_back(ready):
    emu, arm = ready
    assert emu.control("set_pose 0.58 0.0 0.4 0.0 3.14159 0.0")["ok"]  # x max is 0.6
    time.sleep(0.05)
    stream(arm, [0.1, 0.0, 0.0, 0, 0, 0], 0.8)
    x = true_pose(emu)[0]
    assert 0.585 < x <= 0.6 + 0.002, x
    assert abs(true_twist(emu)[0]) < 0.02
    # outside the box: outward motion zero, inward allowed
    assert emu.control("set_pose 0.65 0.0 0.4 0.0 3.14159 0.0")["ok"]
    time.sleep(0.05)
    stream(arm, [0.05, 0.02, 0.0, 0, 0, 0], 0.3)
    p = true_pose(emu)
    assert p[0] == pytest.approx(0.65, abs=1e-4) and p[1] > 0.002
    stream(arm, [-0.05, 0.0, 0.0, 0, 0, 0], 0.3)
    assert true_pose(emu)[0] < 0.65 - 0.005


def test_speed_camera_moves_the_camera_as_commanded(ready):
    emu, arm = ready
    arm.T_tcp_camera = np.array([[0, -1, 0, 0.03], [1, 0, 0, 0.0], [0, 0, 1, 0.08], [0, 0, 0, 1.0]])
    try:
        T0 = arm.state().T_base_tcp
        vc = np.array([0.03, 0.0, 0.0, 0.0, 0.0, 0.0])  # along the camera's x axis
        t_end = time.monotonic() + 0.6
        while time.monotonic() < t_end:
            assert arm.speed_camera(vc)
            time.sleep(0.01)
        tw = true_twist(emu)
        expected_dir = T0[:3, :3] @ arm.T_tcp_camera[:3, :3] @ np.array([1.0, 0, 0])
        assert np.allclose(tw[:3], 0.03 * expected_dir, atol=1e-6)
    finally:
        arm.T_tcp_camera = np.eye(4)
        arm.stop()


def test_speed_tool_uses_the_tool_axes(ready):
    emu, arm = ready
    R = arm.state().T_base_tcp[:3, :3]  # TCP pointing down: rotation of pi about base y
    end = time.monotonic() + 0.4
    while time.monotonic() < end:
        assert arm.speed_tool(np.array([0.02, 0.0, 0.0, 0.0, 0.0, 0.0]))
        time.sleep(0.01)
    assert np.allclose(true_twist(emu)[:3], 0.02 * R[:, 0], atol=1e-6)
    assert true_twist(emu)[0] == pytest.approx(-0.02, abs=1e-4)
    arm.stop()


def test_servol_mode_moves(rig):
    emu, _ = rig
    with EmulatorProcess() as emu2:
        arm = URArm(emu2.host, LIMITS, command="servol")
        try:
            assert arm.enable(15.0), arm.state().reason
            p0 = true_pose(emu2)
            t0, n = time.monotonic(), 0
            while n < 80 and time.monotonic() < t0 + 10.0:  # 0.8 s of accepted commands at 100 Hz
                n += bool(arm.speed_base(np.array([0.0, 0.04, 0.0, 0, 0, 0])))
                time.sleep(0.01)
            assert n == 80, (n, arm.state(), arm.controller_info())
            assert wait_for(lambda: np.all(true_twist(emu2) == 0.0), 2.0)  # stopped after the command timeout
            d = true_pose(emu2)[:3] - p0[:3]
            # the servoL target moves 0.04 m/s a client cycle while commands come: at most that over the
            # whole time, most of it unless the client's cycles stalled
            assert 0.6 * 0.04 * 0.8 < d[1] <= 0.04 * (time.monotonic() - t0) + 1e-3 and abs(d[0]) < 1e-3, d
        finally:
            arm.close()


# --- faults (each with its own emulator and arm) ------------------------------------------


@pytest.fixture
def fresh():
    emu = EmulatorProcess()
    arm = None
    try:
        arm = URArm(emu.host, LIMITS, restart_backoff_s=(0.2, 1.0), reconnect_after_s=0.5)
        assert arm.enable(15.0), arm.state().reason
        yield emu, arm
    finally:
        if arm is not None:
            arm.close()
        emu.close()


def _moving(emu, arm, v=0.05) -> None:
    end = time.monotonic() + 3.0
    while time.monotonic() < end and abs(true_twist(emu)[0] - v) > 1e-9:
        arm.speed_base(np.array([v, 0, 0, 0, 0, 0]))
        time.sleep(0.01)
    assert abs(true_twist(emu)[0] - v) < 1e-9, "arm never reached the commanded speed"


def test_protective_stop_reported_and_blocks_until_enable(fresh):
    emu, arm = fresh
    _moving(emu, arm)
    assert emu.control("protective_stop")["ok"]
    assert arm.wait_status(ArmStatus.PROTECTIVE_STOP, 1.0), arm.state()
    assert not arm.speed_base(np.array([0.05, 0, 0, 0, 0, 0]))
    assert np.all(true_twist(emu) == 0.0)
    assert arm.enable(5.0), arm.state().reason  # unlocks through the dashboard, re-uploads the script
    st = emu.state()
    # the emulator's events say which script start / setWatchdog came in what order if this fails
    assert st["safety_mode"] == 1 and st["runtime_state"] == 2 and st["watchdog_period"] > 0, st["events"]
    _moving(emu, arm)


def test_program_stopped_and_emergency_stop_reported(fresh):
    emu, arm = fresh
    _moving(emu, arm)
    emu.control("stop_program")
    assert arm.wait_status(ArmStatus.PROGRAM_NOT_RUNNING, 1.0), arm.state()
    assert not arm.speed_base(np.array([0.05, 0, 0, 0, 0, 0]))
    # the fault latched: even with the program running again motion needs enable()
    assert arm.enable(5.0), arm.state().reason
    emu.control("emergency_stop")
    assert arm.wait_status(ArmStatus.EMERGENCY_STOP, 1.0), arm.state()
    assert not arm.enable(1.0)
    emu.control("release_emergency_stop")
    assert arm.wait_status(ArmStatus.PROGRAM_NOT_RUNNING, 1.0) or arm.state().status is ArmStatus.DISABLED
    assert arm.enable(5.0, power_on=True), arm.state().reason


def test_frozen_stream_stops_and_reports(fresh):
    emu, arm = fresh
    _moving(emu, arm)
    emu.control("freeze_stream 0.8 stale")  # packages keep coming, the timestamp does not advance
    t0 = time.monotonic()
    seen, accepted_late = set(), 0
    while time.monotonic() - t0 < 0.5:
        ok = arm.speed_base(np.array([0.05, 0, 0, 0, 0, 0]))
        if time.monotonic() - t0 > LIMITS.state_timeout_s + 0.1:
            accepted_late += ok
            seen.add(arm.state().status)
        time.sleep(0.01)
    assert accepted_late == 0 and ArmStatus.STALE in seen and ArmStatus.READY not in seen, seen
    assert np.all(true_twist(emu) == 0.0), "driver did not stop the arm on a frozen stream"
    assert wait_for(lambda: arm.state().status not in (ArmStatus.STALE, ArmStatus.DISCONNECTED), 15.0)
    st = arm.state()
    # latched until re-enabled ("restart" if the loaded machine made the supervisor restart the client)
    assert st.status is ArmStatus.DISABLED and ("stale" in st.reason or "restart" in st.reason), st
    assert not arm.speed_base(np.array([0.05, 0, 0, 0, 0, 0]))
    assert arm.enable(5.0), arm.state().reason
    _moving(emu, arm)


def test_dropped_connection_stops_reports_and_restarts_disabled(fresh):
    emu, arm = fresh
    _moving(emu, arm)
    emu.control("drop_connection 0.5")
    assert wait_for(lambda: arm.state().status in (ArmStatus.STALE, ArmStatus.DISCONNECTED), 1.0), arm.state()
    # the controller-side watchdog stops the program and the arm
    assert wait_for(lambda: np.all(true_twist(emu) == 0.0), 1.0)
    assert not arm.speed_base(np.array([0.05, 0, 0, 0, 0, 0]))
    # the supervisor restarts the client; the arm comes back DISABLED (no motion until enable)
    assert wait_for(lambda: arm.restarts >= 1 and arm.state().status in BLOCKED, 15.0), (arm.restarts, arm.state())
    st = arm.state()
    assert st.status in BLOCKED, st
    assert st.status is not ArmStatus.DISABLED or "restart" in st.reason, st
    assert not arm.speed_base(np.array([0.05, 0, 0, 0, 0, 0]))
    time.sleep(0.2)
    assert np.all(true_twist(emu) == 0.0)
    assert arm.enable(5.0), arm.state().reason
    _moving(emu, arm)


def test_killed_client_process_watchdog_stops_arm_and_supervisor_restarts(fresh):
    emu, arm = fresh
    _moving(emu, arm)
    os.kill(arm._proc.pid, signal.SIGKILL)  # what a SIGSEGV in ur-rtde does to the client process
    t0 = time.monotonic()
    assert wait_for(lambda: np.all(true_twist(emu) == 0.0), 1.0), "watchdog did not stop the arm"
    assert time.monotonic() - t0 < 0.6  # watchdog 10 Hz = 0.1 s
    assert emu.state()["watchdog_trips"] == 1
    assert arm.state().status is not ArmStatus.READY
    # DISABLED; PROGRAM_NOT_RUNNING if a loaded machine stalled the new client past the watchdog
    assert wait_for(lambda: arm.restarts >= 1 and arm.state().status in
                    (ArmStatus.DISABLED, ArmStatus.PROGRAM_NOT_RUNNING), 15.0), arm.state()
    assert "-9" in arm.last_exit
    assert arm.enable(5.0), arm.state().reason
    _moving(emu, arm)


def test_stalled_client_process_is_killed_and_restarted(fresh):
    emu, arm = fresh
    _moving(emu, arm)
    pid = arm._proc.pid
    os.kill(pid, signal.SIGSTOP)
    try:
        assert wait_for(lambda: np.all(true_twist(emu) == 0.0), 1.0), "watchdog did not stop the arm"
        assert wait_for(lambda: arm.state().status is not ArmStatus.READY, 0.5)
        assert wait_for(lambda: arm.restarts >= 1 and arm.state().status in BLOCKED, 15.0), arm.state()
        assert arm._proc.pid != pid
    finally:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


def test_silent_stream_stops_reports_and_restarts(fresh):
    emu, arm = fresh
    _moving(emu, arm)
    emu.control("freeze_stream 1.5 silent")  # no packages at all
    assert wait_for(lambda: arm.state().status is ArmStatus.STALE, 0.5), arm.state()
    assert not arm.speed_base(np.array([0.05, 0, 0, 0, 0, 0]))
    # the inputs still arrive: the driver's stop reaches the controller at once
    assert wait_for(lambda: np.all(true_twist(emu) == 0.0), 0.5)
    assert wait_for(lambda: arm.restarts >= 1 and arm.state().status in BLOCKED, 15.0), arm.state()
    assert arm.enable(5.0), arm.state().reason
    _moving(emu, arm)


PARENT = """
import sys, time, numpy as np
from servocell.drivers.interfaces import ArmLimits
from servocell.drivers.ur import URArm
if __name__ == "__main__":
    arm = URArm(sys.argv[1], ArmLimits(state_timeout_s=0.15))
    assert arm.enable(15.0), arm.state().reason
    print(arm._proc.pid, flush=True)
    while True:
        arm.speed_base(np.array([0.05, 0, 0, 0, 0, 0]))
        time.sleep(0.01)
"""


def test_client_process_ends_when_its_parent_dies(tmp_path):
    import subprocess
    import sys

    script = tmp_path / "parent.py"
    script.write_text(PARENT)
    with EmulatorProcess() as emu:
        p = subprocess.Popen([sys.executable, str(script), emu.host], stdout=subprocess.PIPE, text=True, cwd=tmp_path)
        child = None
        try:
            child = int(p.stdout.readline())
            assert wait_for(lambda: abs(true_twist(emu)[0] - 0.05) < 1e-9, 5.0)
            p.kill()
            p.wait(5)
            assert wait_for(lambda: np.all(true_twist(emu) == 0.0), 1.0)

            def gone() -> bool:
                try:
                    os.kill(child, 0)
                except ProcessLookupError:
                    return True
                with open(f"/proc/{child}/stat") as f:  # a zombie waiting for init counts as gone
                    return f.read().split(")")[1].split()[0] == "Z"

            assert wait_for(gone, 3.0), "client process outlived its parent"
        finally:
            p.kill()
            p.wait(5)
            p.stdout.close()
            if child is not None:
                try:
                    os.kill(child, signal.SIGKILL)
                except ProcessLookupError:
                    pass


def test_cb3_controller_runs_the_loop_at_125_hz():
    with EmulatorProcess(version="3.15.0") as emu:
        arm = URArm(emu.host, LIMITS)
        try:
            assert arm.enable(15.0), arm.state().reason
            info = arm.controller_info()
            assert info["frequency"] == 125.0
            emu.control("reset_stats")
            stream(arm, [0.02, 0, 0, 0, 0, 0], 0.8)
            st = emu.control("cmd_stats")
            # the client's loop at the controller's 8 ms (the median period: a loaded machine's stalls
            # stretch the mean, not the loop)
            assert st["p50_ms"] == pytest.approx(8.0, rel=0.1), st
            assert true_pose(emu)[0] > 0.4 + 0.01
        finally:
            arm.close()


def test_raise_priority_does_what_it_says():
    import json
    import subprocess
    import sys

    code = ("import json, os; from servocell.drivers.realtime import raise_priority; before = os.getpriority(os.PRIO_PROCESS, 0); "
            "r = raise_priority(-5); print(json.dumps([before, r, os.getpriority(os.PRIO_PROCESS, 0)]))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=30,
                         cwd=str(__import__("pathlib").Path(__file__).resolve().parent.parent))
    before, said, after = json.loads(out.stdout)
    if said.startswith("nice"):
        assert after <= -5 and said == f"nice {after}"
    else:
        assert said.startswith("normal (") and after == before  # refused: nothing changed, and it says why


@pytest.mark.parametrize("position", [[0.3, 0.0, np.nan], [np.inf, 0.0, 0.4], [0.3, -np.inf, 0.4]])
def test_no_workspace_motion_from_a_pose_that_is_not_finite(position):
    from servocell.drivers.ur import limit_workspace

    lo, hi = np.array(LIMITS.workspace_min), np.array(LIMITS.workspace_max)
    out = limit_workspace(np.array([0.0, 0.0, -0.25, 0.0, 0.0, 0.1]), np.array(position), lo, hi, 0.5)
    assert np.array_equal(out, np.zeros(6))  # not -0.25: a nan wall distance must not disable the limit
    inside = limit_workspace(np.array([0.0, 0.0, -0.25, 0.0, 0.0, 0.1]), np.array([0.3, 0.0, 0.4]), lo, hi, 0.5)
    assert inside[2] == -0.25  # a finite pose far from the walls: the command as asked


def test_the_default_workspace_box_stops_at_the_base_plane():
    assert ArmLimits().workspace_min[2] >= 0.0  # z >= 0 in the base frame: never below the robot's base
