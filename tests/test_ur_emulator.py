"""The UR controller emulator against the real ur-rtde client (run in subprocesses, time-bounded)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from servocell.sim.ur_controller import EmulatorProcess
from _util import emulator, wait_for  # noqa: E402

pytestmark = pytest.mark.timeout(60)

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_client(code: str, host: str, timeout: float = 20.0) -> dict:
    """Run ur-rtde client code in a fresh interpreter (`host` is defined); it prints one JSON line."""
    src = f"import json, time, rtde_control, rtde_receive\nhost = {host!r}\n" + textwrap.dedent(code)
    res = subprocess.run([sys.executable, "-c", src], capture_output=True, text=True, timeout=timeout, cwd=REPO)
    lines = [ln for ln in res.stdout.splitlines() if ln.startswith("{")]
    assert lines, f"client printed no result (rc {res.returncode}): {res.stdout[-2000:]} {res.stderr[-2000:]}"
    return json.loads(lines[-1])


@pytest.fixture
def emu():
    yield from emulator()


def test_receive_interface_default_outputs_and_rate(emu):
    r = run_client("""
        r = rtde_receive.RTDEReceiveInterface(host)
        ts = [r.getTimestamp()]
        t_end = time.monotonic() + 10.0
        while ts[-1] - ts[0] < 0.5 and time.monotonic() < t_end:  # 0.5 s of the controller's time
            ts.append(r.getTimestamp()); time.sleep(0.001)
        print(json.dumps({"pose": r.getActualTCPPose(), "mode": r.getRobotMode(), "safety": r.getSafetyMode(),
                          "runtime": r.getRuntimeState(), "q": r.getActualQ(), "n": len(set(ts)),
                          "span": max(ts) - min(ts), "pstop": r.isProtectiveStopped(),
                          "reg12": r.getOutputIntRegister(12)}))
        """, emu.host)
    assert np.allclose(r["pose"], [0.4, 0.0, 0.4, 0.0, 3.14159, 0.0])
    assert (r["mode"], r["safety"], r["runtime"], r["pstop"], r["reg12"]) == (7, 1, 1, False, 0)
    assert len(r["q"]) == 6
    # 500 Hz for a 5.x controller: about 250 distinct timestamps in 0.5 s (sampled every ms: most are seen)
    assert r["span"] >= 0.5
    assert 0.6 * 500 * r["span"] < r["n"] <= 500 * r["span"] + 2


def test_unknown_output_is_not_found(emu):
    r = run_client("""
        try:
            rtde_receive.RTDEReceiveInterface(host, -1.0, ["timestamp", "no_such_variable"])
            print(json.dumps({"raised": False}))
        except RuntimeError as e:
            print(json.dumps({"raised": True, "msg": str(e)}))
        """, emu.host)
    assert r["raised"] and "no_such_variable" in r["msg"]


def test_cb3_version_gives_125_hz():
    with EmulatorProcess(version="3.15.0") as e:
        r = run_client("""
            r = rtde_receive.RTDEReceiveInterface(host)
            t0 = r.getTimestamp(); seen = {t0}
            t_end = time.monotonic() + 0.4
            while time.monotonic() < t_end:
                seen.add(r.getTimestamp()); time.sleep(0.001)
            print(json.dumps({"n": len(seen), "span": max(seen) - min(seen)}))
            """, e.host)
        assert e.state()["rate_hz"] == 125
        assert r["n"] <= 125 * r["span"] + 3
        assert r["n"] > 0.6 * 125 * r["span"]


def test_speedl_moves_the_arm_and_speedstop_stops_it(emu):
    r = run_client("""
        r = rtde_receive.RTDEReceiveInterface(host)
        c = rtde_control.RTDEControlInterface(host)
        p0 = r.getActualTCPPose()
        ok = True
        for i in range(250):                      # 0.5 s at 500 Hz
            t0 = c.initPeriod()
            ok &= c.speedL([0.04, -0.02, 0.0, 0.0, 0.0, 0.2], 2.0, 0.0)
            c.waitPeriod(t0)
        moving = r.getActualTCPSpeed()
        stopped = c.speedStop(5.0)
        time.sleep(0.1)
        print(json.dumps({"ok": ok, "stopped": stopped, "moving": moving, "after": r.getActualTCPSpeed(),
                          "p0": p0, "p1": r.getActualTCPPose(), "running": c.isProgramRunning()}))
        c.stopScript()
        """, emu.host)
    assert r["ok"] and r["stopped"] and r["running"]
    assert np.allclose(r["moving"], [0.04, -0.02, 0, 0, 0, 0.2], atol=1e-6)
    assert np.allclose(r["after"], 0.0, atol=1e-9)
    d = np.array(r["p1"][:3]) - np.array(r["p0"][:3])
    # at the commanded speed from the first speedL to the speedStop, as the emulator saw them (the client's
    # own clock would count its stalls under load), less the time a stalled emulator did not integrate
    arrivals, st = emu.control("cmd_stats"), emu.state()
    assert arrivals["count"] >= 200, arrivals
    window = st["stop_cmd_ns"] * 1e-9 - arrivals["first"]  # 250 client periods of 2 ms at least
    lost = st["clock_lost_s"]  # stalls of the emulator longer than a step while the arm moved
    assert 0.45 < window < 10.0 and lost < 0.5 * window, (arrivals, st["stop_cmd_ns"], lost)
    T = window - lost
    assert d[0] == pytest.approx(0.04 * T, rel=0.03, abs=1e-3)
    assert d[1] == pytest.approx(-0.02 * T, rel=0.03, abs=1e-3)
    assert st["counts"].get("cmd_10", 0) >= 200 and st["counts"].get("cmd_15", 0) == 1


def test_movel_servol_stopl(emu):
    r = run_client("""
        r = rtde_receive.RTDEReceiveInterface(host)
        c = rtde_control.RTDEControlInterface(host)
        ok_move = c.moveL([0.45, 0.05, 0.35, 0.0, 3.14159, 0.0], 0.5, 2.0)
        after_move = r.getActualTCPPose()
        target = [0.45, 0.05, 0.30, 0.0, 3.14159, 0.0]
        for i in range(400):
            t0 = c.initPeriod()
            c.servoL(target, 0.5, 0.5, 0.002, 0.05, 300)
            c.waitPeriod(t0)
        after_servo = r.getActualTCPPose()
        c.servoStop(5.0)
        for i in range(100):
            t0 = c.initPeriod(); c.speedL([0.0, 0.0, 0.05, 0, 0, 0], 1.0, 0.0); c.waitPeriod(t0)
        c.stopL(5.0)
        time.sleep(0.05)
        print(json.dumps({"ok_move": ok_move, "after_move": after_move, "after_servo": after_servo,
                          "speed": r.getActualTCPSpeed()}))
        c.stopScript()
        """, emu.host)
    assert r["ok_move"]
    assert np.allclose(r["after_move"][:3], [0.45, 0.05, 0.35], atol=1e-3)
    assert np.allclose(r["after_servo"][:3], [0.45, 0.05, 0.30], atol=2e-3)
    assert np.allclose(r["speed"], 0.0, atol=1e-9)


CLIENT_STREAMING = """
    c = rtde_control.RTDEControlInterface(host)
    c.setWatchdog(20.0)
    print(json.dumps({"streaming": True}), flush=True)
    while True:
        t0 = c.initPeriod(); c.speedL([0.05, 0.0, 0.0, 0, 0, 0], 1.0, 0.0); c.waitPeriod(t0)
"""


@pytest.mark.parametrize("how", ["kill", "stall"])
def test_watchdog_stops_the_arm_when_the_client_dies_or_stalls(emu, how):
    src = f"import json, time, rtde_control\nhost = {emu.host!r}\n" + textwrap.dedent(CLIENT_STREAMING)
    p = subprocess.Popen([sys.executable, "-c", src], stdout=subprocess.PIPE, text=True, cwd=REPO)
    try:
        assert wait_for(lambda: abs(emu.state()["tcp_twist"][0] - 0.05) < 1e-9, 15.0), "arm never moved"
        os.kill(p.pid, signal.SIGKILL if how == "kill" else signal.SIGSTOP)
        t0 = time.monotonic()
        assert wait_for(lambda: emu.state()["tcp_twist"][0] == 0.0, 2.0), "arm still moving"
        # watchdog at 20 Hz = 50 ms, plus deceleration (10 m/s^2: 5 ms) and polling
        assert time.monotonic() - t0 < 0.5
        st = emu.state()
        assert st["watchdog_trips"] == 1 and st["runtime_state"] == 1
    finally:
        p.kill()
        p.wait(5)
        p.stdout.close()


def test_without_watchdog_a_dead_client_leaves_the_arm_moving(emu):
    """The reason the driver always arms the watchdog (facts file)."""
    src = f"import json, time, rtde_control\nhost = {emu.host!r}\n" + textwrap.dedent(
        CLIENT_STREAMING.replace("c.setWatchdog(20.0)", "pass"))
    p = subprocess.Popen([sys.executable, "-c", src], stdout=subprocess.PIPE, text=True, cwd=REPO)
    try:
        assert wait_for(lambda: abs(emu.state()["tcp_twist"][0] - 0.05) < 1e-9, 15.0)
        p.kill()
        p.wait(5)
        time.sleep(0.3)
        assert emu.state()["tcp_twist"][0] == pytest.approx(0.05)
    finally:
        p.kill()
        p.wait(5)
        p.stdout.close()


def test_dashboard_and_protective_stop(emu):
    from servocell.drivers.ur import Dashboard

    with Dashboard(emu.host) as db:
        assert "Dashboard" in db.banner
        assert "5.11.1" in db.send("PolyscopeVersion")
        assert db.send("get serial number").isdigit()
        assert db.send("robotmode") == "Robotmode: RUNNING"
        assert db.send("is in remote control") == "true"
        assert emu.control("protective_stop")["ok"]
        assert db.send("safetystatus") == "Safetystatus: PROTECTIVE_STOP"
        assert db.send("unlock protective stop").startswith("Cannot unlock")  # 0.2 s cool-down
        time.sleep(0.25)
        assert db.send("unlock protective stop") == "Protective stop releasing"
        assert db.send("safetystatus") == "Safetystatus: NORMAL"
        assert db.send("close safety popup") == "closing safety popup"
        assert db.send("stop") == "Stopped"
        assert db.send("programState").startswith("STOPPED")
        assert "Could not understand" in db.send("frobnicate")


def test_second_client_takes_over_a_playing_script(emu):
    # the first client leaves its script playing; the next one stops it (stopScript, dashboard stop)
    # and uploads its own, as ur-rtde does
    r1 = run_client("""
        c = rtde_control.RTDEControlInterface(host)
        print(json.dumps({"running": c.isProgramRunning()}))
        """, emu.host)
    assert r1["running"] and emu.state()["runtime_state"] == 2
    r2 = run_client("""
        r = rtde_receive.RTDEReceiveInterface(host)
        c = rtde_control.RTDEControlInterface(host)
        ok = c.moveL([0.42, 0.0, 0.4, 0.0, 3.14159, 0.0], 0.5, 2.0)
        print(json.dumps({"ok": ok, "pose": r.getActualTCPPose()}))
        c.stopScript()
        """, emu.host)
    assert r2["ok"] and r2["pose"][0] == pytest.approx(0.42, abs=1e-3)
    assert emu.state()["counts"]["scripts"] == 2


def test_the_emulator_exits_when_its_parent_dies():
    """A test process killed mid-run must not leave an emulator serving behind it."""
    import os
    import signal
    import subprocess
    import sys
    import time

    code = ("import time; from servocell.sim.ur_controller import EmulatorProcess; e = EmulatorProcess(); "
            "print(e.proc.pid, flush=True); time.sleep(60)")
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                              cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    try:
        emu_pid = int(parent.stdout.readline())
        os.kill(parent.pid, signal.SIGKILL)
        parent.wait(5)
        end = time.monotonic() + 5.0
        alive = True
        while alive and time.monotonic() < end:
            try:
                os.kill(emu_pid, 0)
                time.sleep(0.1)
            except ProcessLookupError:
                alive = False
        assert not alive, "the emulator outlived its parent"
    finally:
        if parent.poll() is None:
            parent.kill()


# --- the ur-rtde surface beyond servocell's driver: joints, kinematics, IO, async, refusals ----------


def _fk(model: str, q, tcp=None):
    from servocell.sim import ur_kinematics as urk

    return urk.forward(urk.model(model), np.asarray(q), tcp)


def test_joint_space_truth_and_kinematics_calls(emu):
    from servocell.servo.geometry import T_from_ur_pose, ur_pose_from_T

    r = run_client("""
        r = rtde_receive.RTDEReceiveInterface(host)
        c = rtde_control.RTDEControlInterface(host)
        q = r.getActualQ(); tcp = r.getActualTCPPose()
        out = {"q": q, "tcp": tcp, "fk": c.getForwardKinematics(),
               "fk_args": c.getForwardKinematics(q, [0, 0, 0.1, 0, 0, 0]),
               "ik": c.getInverseKinematics(tcp), "ik_near": c.getInverseKinematics(tcp, [x + 0.05 for x in q]),
               "has": c.getInverseKinematicsHasSolution(tcp),
               "has_far": c.getInverseKinematicsHasSolution([3.0, 0, 0.4, 0, 3.14159, 0]),
               "pose_ok": c.isPoseWithinSafetyLimits(tcp), "pose_far": c.isPoseWithinSafetyLimits([3.0, 0, 0.4, 0, 3.14, 0]),
               "joints_ok": c.isJointsWithinSafetyLimits(q), "joints_bad": c.isJointsWithinSafetyLimits([7.0, 0, 0, 0, 0, 0]),
               "trans": c.poseTrans([0.1, 0.2, 0.3, 0, 0, 1.5707963], [0.1, 0, 0, 0, 0, 0]),
               "steady": c.isSteady()}
        def until(read, ok, timeout=5.0):  # the value once ok(value), or the last one after timeout (a loaded
            end = time.monotonic() + timeout  # machine delays the next package; a fixed sleep would flake)
            v = read()
            while not ok(v) and time.monotonic() < end:
                time.sleep(0.01); v = read()
            return v
        c.getActualToolFlangePose()  # a real-time query: ur-rtde reads the registers at once;
        # the answer comes with a later cycle (until then: the registers' last answer, poseTrans')
        out["flange"] = until(c.getActualToolFlangePose, lambda v: v != out["trans"])
        out["set_tcp"] = c.setTcp([0.0, 0.0, 0.1, 0.0, 0.0, 0.0])
        out["tcp_after"] = until(r.getActualTCPPose, lambda v: abs(v[2] - 0.3) < 1e-3)
        out["tcp_offset"] = c.getTCPOffset(); out["q_after"] = r.getActualQ()
        out["payload_ok"] = c.setPayload(1.5, [0.0, 0.01, 0.05])
        out["payload"] = until(r.getPayload, lambda v: v != 0.0); out["cog"] = r.getPayloadCog()
        print(json.dumps(out))
        c.stopScript()
        """, emu.host)
    q = np.array(r["q"])
    T = _fk("UR5e", q)
    assert np.allclose(ur_pose_from_T(T), r["tcp"], atol=1e-9)  # the TCP is FK(q)
    assert np.allclose(r["tcp"], [0.4, 0.0, 0.4, 0.0, 3.14159, 0.0], atol=1e-9)  # the start pose is kept
    assert np.allclose(r["fk"], r["tcp"], atol=1e-9)
    assert np.allclose(T_from_ur_pose(r["fk_args"]), T @ T_from_ur_pose([0, 0, 0.1, 0, 0, 0]), atol=1e-9)
    assert np.allclose(r["ik"], q, atol=1e-6) and np.allclose(r["ik_near"], q, atol=1e-6)
    assert r["has"] and not r["has_far"] and r["pose_ok"] and not r["pose_far"]
    assert r["joints_ok"] and not r["joints_bad"] and r["steady"]
    assert np.allclose(r["trans"][:3], [0.1, 0.3, 0.3], atol=1e-6)  # 0.1 along the rotated x axis (= base y)
    assert np.allclose(r["flange"], r["tcp"], atol=1e-9)  # no TCP offset yet
    # setTcp: the flange stays, the TCP moves 0.1 m along the tool z (pointing down)
    assert r["set_tcp"] and np.allclose(r["tcp_offset"], [0, 0, 0.1, 0, 0, 0])
    assert np.allclose(r["q_after"], q) and r["tcp_after"][2] == pytest.approx(0.3, abs=1e-5)
    assert r["payload_ok"] and r["payload"] == pytest.approx(1.5) and np.allclose(r["cog"], [0, 0.01, 0.05])


def test_movej_sync_async_progress_and_stopj(emu):
    r = run_client("""
        r = rtde_receive.RTDEReceiveInterface(host)
        c = rtde_control.RTDEControlInterface(host)
        q0 = r.getActualQ()
        q1 = list(q0); q1[0] += 0.3; q1[5] -= 0.2
        ok_sync = c.moveJ(q1, 1.0, 2.0)
        time.sleep(0.05)  # the receive interface's own stream: a few packages behind the control's "done"
        after_sync = r.getActualQ()
        idle = c.getAsyncOperationProgress()
        q2 = list(q1); q2[0] -= 0.6
        ok_async = c.moveJ(q2, 0.5, 1.0, True)
        time.sleep(0.3)
        running, progress = c.getAsyncOperationProgressEx().isAsyncOperationRunning(), c.getAsyncOperationProgress()
        moving_qd = r.getActualQd()
        c.stopJ(2.0)  # returns nothing
        time.sleep(0.05)
        print(json.dumps({"q0": q0, "q1": q1, "ok_sync": ok_sync, "after_sync": after_sync, "idle": idle,
                          "ok_async": ok_async, "running": running, "progress": progress, "qd": moving_qd,
                          "after_stop": r.getActualQ(), "running_after": c.getAsyncOperationProgressEx().isAsyncOperationRunning(),
                          "qd_after": r.getActualQd(), "tcp": r.getActualTCPPose()}))
        c.stopScript()
        """, emu.host)
    assert r["ok_sync"] and np.allclose(r["after_sync"], r["q1"], atol=1e-9)
    assert r["idle"] < 0  # no async operation running: -1 / -2
    assert r["ok_async"] and r["running"] and r["progress"] == 0
    assert r["qd"][0] < -0.1 and abs(r["qd"][0]) <= 0.5 + 1e-9 and r["qd"][1] == 0.0  # the speed limit holds
    assert not r["running_after"] and np.allclose(r["qd_after"], 0.0)
    moved = r["after_stop"][0] - r["q1"][0]
    assert -0.6 < moved < -0.05  # stopped on the way
    from servocell.servo.geometry import ur_pose_from_T

    assert np.allclose(ur_pose_from_T(_fk("UR5e", r["after_stop"])), r["tcp"], atol=1e-9)


def test_io_speed_slider_and_upper_range_registers(emu):
    assert emu.control("set_digital_input 3 1")["ok"]
    r = run_client("""
        import rtde_io
        r = rtde_receive.RTDEReceiveInterface(host)
        io = rtde_io.RTDEIOInterface(host)
        io.setStandardDigitalOut(2, True); io.setConfigurableDigitalOut(1, True); io.setToolDigitalOut(1, True)
        io.setAnalogOutputVoltage(0, 0.4)
        io.setSpeedSlider(0.3)
        time.sleep(0.05)
        out = {"do2": r.getDigitalOutState(2), "do7": r.getDigitalOutState(7), "conf1": r.getDigitalOutState(9),
               "tool1": r.getDigitalOutState(17), "ao0": r.getStandardAnalogOutput0(), "di3": r.getDigitalInState(3),
               "di4": r.getDigitalInState(4), "scaling": r.getSpeedScaling()}
        F = rtde_control.RTDEControlInterface
        c = F(host, 500.0, F.FLAG_UPLOAD_SCRIPT | F.FLAG_UPPER_RANGE_REGISTERS)  # ur_flags replace the default
        p0 = r.getActualTCPPose()
        for i in range(150):
            t0 = c.initPeriod(); c.speedL([0.05, 0, 0, 0, 0, 0], 5.0, 0.0); c.waitPeriod(t0)
        out["speed"] = r.getActualTCPSpeed()
        out["stop"] = c.speedStop(10.0)
        out["movel"] = c.moveL([p0[0], p0[1] + 0.02, p0[2], p0[3], p0[4], p0[5]], 0.25, 1.2)
        out["y"] = r.getActualTCPPose()[1] - p0[1]
        print(json.dumps(out))
        io.setSpeedSlider(1.0)
        c.stopScript()
        """, emu.host)
    assert r["do2"] and not r["do7"] and r["conf1"] and r["tool1"] and r["ao0"] == pytest.approx(0.4)
    assert r["di3"] and not r["di4"] and r["scaling"] == pytest.approx(0.3)
    assert r["speed"][0] == pytest.approx(0.3 * 0.05, abs=1e-6)  # the slider scales speedL
    assert r["stop"] and r["movel"], emu.state()["events"]
    assert r["y"] == pytest.approx(0.02, abs=1e-3)  # commands on registers 24..
    assert emu.state()["counts"].get("refused", 0) == 0


@pytest.mark.parametrize("call", ["c.teachMode()", "c.jogStart([0, 0, 0.01, 0, 0, 0])",
                                  "c.moveUntilContact([0, 0, -0.01, 0, 0, 0])", "c.freedriveMode()"])
def test_commands_not_emulated_are_refused_loudly(emu, call):
    r = run_client(f"""
        c = rtde_control.RTDEControlInterface(host)
        try:
            ok = {call}
        except RuntimeError as e:
            ok = repr(e)
        print(json.dumps({{"ok": ok, "running": c.isProgramRunning()}}))
        """, emu.host)
    assert r["ok"] is not True and not r["running"]
    name = call[2:call.index("(")]
    assert any(f"refused: {name} is not emulated" in e for e in emu.state()["events"])
    assert f"refused: {name} is not emulated" in emu.output()


def test_dashboard_answers_and_emergency_stop_status(emu):
    from servocell.drivers.ur import Dashboard, SafetyMode, SafetyStatusBit

    with Dashboard(emu.host) as db:
        assert db.send("get robot model") == "UR5"  # a UR5e
        assert db.send("get loaded program") == "No program loaded"
        assert db.send("load /programs/x.urp") == "File not found: /programs/x.urp"
        assert emu.control("emergency_stop")["ok"]
        assert db.send("safetystatus") == "Safetystatus: ROBOT_EMERGENCY_STOP"
        assert db.send("power on") == "Failed to execute: power on"
        assert db.send("restart safety") == "Failed to execute: restart safety"
        r = run_client("""
            r = rtde_receive.RTDEReceiveInterface(host)
            print(json.dumps({"mode": r.getSafetyMode(), "bits": r.getSafetyStatusBits(), "robot": r.getRobotMode()}))
            """, emu.host)
        assert r["mode"] == SafetyMode.ROBOT_EMERGENCY_STOP and r["robot"] == 3
        assert r["bits"] == SafetyStatusBit.ROBOT_EMERGENCY_STOPPED | SafetyStatusBit.EMERGENCY_STOPPED
        assert emu.control("release_emergency_stop")["ok"]
        assert db.send("power on") == "Powering on" and db.send("brake release") == "Brake releasing"
        assert db.send("robotmode") == "Robotmode: RUNNING"
        assert emu.control("protective_stop")["ok"]
        assert db.send("restart safety") == "Restarting safety"
        assert db.send("safetystatus") == "Safetystatus: NORMAL" and db.send("robotmode") == "Robotmode: POWER_OFF"


def test_custom_script_is_refused_and_the_call_raises(emu):
    r = run_client("""
        c = rtde_control.RTDEControlInterface(host)
        t0 = time.monotonic()
        try:
            ok = c.sendCustomScriptFunction("f", "textmsg(1)")
        except RuntimeError as e:
            ok = repr(e)
        print(json.dumps({"ok": ok}))
        """, emu.host, timeout=40.0)
    assert r["ok"] is not True and "control script" in r["ok"]
    assert "refused: custom URScript program is not emulated" in emu.output()


def test_primary_and_secondary_ports_take_programs_and_refuse_other_lines(emu):
    import socket

    from servocell.sim.ur_controller import PRIMARY_PORT, SECONDARY_PORT

    with socket.create_connection((emu.host, SECONDARY_PORT), timeout=5) as s:
        s.sendall(b"def prog():\n  rtde_cmd()\nend\n")  # ur-rtde's control script stands for any program
        assert wait_for(lambda: emu.state()["runtime_state"] == 2, 5.0)
        s.sendall(b"halt\n")
        assert wait_for(lambda: emu.state()["runtime_state"] == 1, 5.0)
    with socket.create_connection((emu.host, PRIMARY_PORT), timeout=5) as s:
        s.sendall(b"set_standard_digital_out(1, True)\n")
        assert wait_for(lambda: any("is not emulated" in e for e in emu.state()["events"]), 5.0)
    assert "refused: script line 'set_standard_digital_out(1, True)'" in emu.output()
    assert emu.state()["digital_out"] == 0


# --- the controller model in-process (no sockets): singularities, limits, never a NaN ----------------


def _playing_controller(q=None):
    from servocell.drivers.ur import RuntimeState
    from servocell.sim.ur_controller import ControllerState

    c = ControllerState((5, 11, 1, 0), np.array([0.4, 0.0, 0.4, 0.0, 3.14159, 0.0]), 0.2, 500.0)
    if q is not None:
        c.set_q(np.array(q))
    c.runtime_state = RuntimeState.PLAYING
    return c


def _command(c, cmd: int, doubles, ints=()):
    c.in_int[0] = 0  # as ur-rtde: the "clear" command between two commands
    c.script_cycle()
    c.in_int[0], c.in_int[1:1 + len(ints)] = cmd, list(ints)
    c.in_double[:len(doubles)] = list(doubles)


def _run(c, seconds: float) -> None:
    for _ in range(int(seconds / c.dt)):
        c.script_cycle()
        c.motion_cycle(c.dt)
        assert np.all(np.isfinite(c.q)) and np.all(np.isfinite(c.qd))


def test_cartesian_motion_into_a_singularity_stops_the_program():
    c = _playing_controller([np.pi, -1.2, 0.5, -1.2, -1.57, 0.0])
    p = np.array(c.tcp_pose()[:3])
    out = np.r_[p[:2] / np.linalg.norm(p[:2]), 0.0]
    _command(c, 10, list(0.2 * out) + [0, 0, 0, 1.0])  # speedL radially outward: the elbow stretches
    _run(c, 3.0)
    assert c.runtime_state == 1  # stopped before the arm is straight, with the reason
    assert any("close to a singularity" in e for e in c.events), list(c.events)  # slowed first, then stopped
    assert c.counts["joint_speed_scaled"] > 0
    assert not np.any(c.qd) and abs(c.q[2]) > 1e-3


def test_joint_limit_is_a_protective_stop_naming_the_joint():
    from servocell.drivers.ur import SafetyMode

    c = _playing_controller([6.2, -1.6, 1.6, -1.6, -1.57, 0.0])
    _command(c, 9, [0.5, 0, 0, 0, 0, 0, 2.0])  # speedJ on the base, towards +2 pi
    _run(c, 0.5)
    assert c.safety_mode == SafetyMode.PROTECTIVE_STOP and c.q[0] <= 2 * np.pi
    assert any("joint 0 position limit" in e for e in c.events)


def test_speedj_respects_the_joint_speed_limit_and_movej_lands_exactly():
    c = _playing_controller()
    _command(c, 9, [10.0, 0, 0, 0, 0, 0, 40.0])  # more than the UR5e's 180 deg/s
    _run(c, 0.5)
    assert c.qd[0] == pytest.approx(np.pi)
    _command(c, 15, [20.0])  # speedStop
    _run(c, 0.3)
    target = c.q + [0.4, -0.3, 0.2, 0.1, 0.0, -0.5]
    _command(c, 1, list(target) + [1.0, 1.4], ints=[1])  # async moveJ
    _run(c, 3.0)
    assert np.allclose(c.q, target, atol=1e-12) and not np.any(c.qd)
    assert c.out_int[2] & 32768 == 0  # the async operation ended


# --- the per-cycle fast paths (compiled packers, float kinematics, inputs read once a cycle) ---------
# They must give what the plain computations give, and never a stale state.

# what ur-rtde 1.6.5's RTDEReceiveInterface and RTDEControlInterface ask for (e-Series)
UR_RTDE_RECEIVE = (
    "timestamp,target_q,target_qd,target_qdd,target_current,target_moment,actual_q,actual_qd,actual_current,"
    "joint_control_output,actual_TCP_pose,actual_TCP_speed,actual_TCP_force,target_TCP_pose,target_TCP_speed,"
    "actual_digital_input_bits,joint_temperatures,actual_execution_time,robot_mode,joint_mode,safety_mode,"
    "actual_tool_accelerometer,speed_scaling,target_speed_fraction,actual_momentum,actual_main_voltage,"
    "actual_robot_voltage,actual_robot_current,actual_joint_voltage,actual_digital_output_bits,runtime_state,"
    "standard_analog_input0,standard_analog_input1,standard_analog_output0,standard_analog_output1,"
    "robot_status_bits,safety_status_bits,ft_raw_wrench,payload,payload_cog,payload_inertia,output_int_register_2,"
    + ",".join(f"output_int_register_{i}" for i in range(12, 20)) + ","
    + ",".join(f"output_double_register_{i}" for i in range(12, 20))).split(",")
UR_RTDE_CONTROL = ("timestamp,robot_status_bits,safety_status_bits,runtime_state,output_int_register_0,"
                   "output_int_register_1,output_int_register_2," + ",".join(f"output_double_register_{i}" for i in range(6))
                   ).split(",")


def _output_recipes():
    from servocell.sim import rtde_protocol as rp

    return [rp.Recipe(1, names, rp.OUTPUTS) for names in (UR_RTDE_RECEIVE, UR_RTDE_CONTROL, list(rp.OUTPUTS))]


def _unpack(recipe, package: bytes) -> dict:
    from servocell.sim import rtde_protocol as rp

    size, ptype = rp.HEADER.unpack_from(package)
    assert size == len(package) and ptype == rp.DATA_PACKAGE
    flat = recipe.struct.unpack_from(package, rp.HEADER.size)
    assert flat[0] == recipe.id
    out, k = {}, 1
    for name, n in zip(recipe.names, recipe.sizes):
        out[name] = flat[k] if n == 1 else list(flat[k:k + n])
        k += n
    return out


def test_output_packers_give_the_bytes_of_the_output_table_in_every_state():
    from servocell.drivers.ur import RobotMode
    from servocell.sim.ur_controller import output_packer

    c = _playing_controller()
    recipes = _output_recipes()
    packers = [output_packer(r) for r in recipes]  # kept, as a connection keeps its own
    seen = [set() for _ in recipes]

    def check(what):
        for k, (r, pack) in enumerate(zip(recipes, packers)):
            for _ in range(3):  # a fresh package, then the kept one with a new timestamp
                fast, ref = pack(c), r.pack_outputs(c.output_values())
                assert fast == ref, (what, r.names[:3])
                c.timestamp += 0.002
            seen[k].add(fast[11:])  # after the header, the id and the timestamp

    check("playing, at rest")
    _command(c, 10, [0.03, -0.01, 0.02, 0.0, 0.1, -0.05, 1.0])  # speedL: Cartesian twist, q moving
    _run(c, 0.2)
    check("speedL")
    _command(c, 9, [0.1, -0.2, 0.1, 0.3, 0.0, 0.2, 2.0])  # speedJ: the TCP twist from J qd
    _run(c, 0.1)
    check("speedJ")
    c.apply_inputs({"speed_slider_mask": 1, "speed_slider_fraction": 0.5, "standard_digital_output_mask": 0x0F,
                    "standard_digital_output": 0x05, "tool_digital_output_mask": 3, "tool_digital_output": 2,
                    "standard_analog_output_mask": 2, "standard_analog_output_1": 0.7,
                    "input_bit_registers0_to_31": 0xA5, "input_bit_registers32_to_63": 3})
    c.digital_in, c.analog_in = 0x30005, [1.5, 2.5]
    c.out_int[12], c.out_int[19], c.out_double[13], c.in_int[30], c.in_double[47] = 7, -3, 0.25, 11, -2.5
    _run(c, 0.05)
    check("slider, IO, registers")
    _command(c, 15, [10.0])  # speedStop
    _run(c, 0.3)
    _command(c, 29, [0.0, 0.02, 0.1, 0.0, 0.0, 0.5])  # setTcp
    c.script_cycle()
    _command(c, 65, [1.5, 0.0, 0.01, 0.05, 0.1, 0.2, 0.3, 0.0, 0.0, 0.0])  # setTargetPayload
    c.script_cycle()
    check("TCP offset, payload")
    c.protective_stop("test")
    check("protective stop")
    c.emergency_stop()
    assert c.robot_mode == RobotMode.POWER_OFF
    check("emergency stop, powered off")
    assert all(len(s) == 7 for s in seen[::2]), [len(s) for s in seen]  # every state packed differently


def test_a_change_of_state_is_in_the_next_package():
    """The kinematics are cached per q and TCP offset: a teleport, a new TCP offset, a command must show in
    the package of the very next cycle, with the pose the forward kinematics give."""
    from servocell.drivers.ur import RobotMode
    from servocell.servo.geometry import T_from_ur_pose, ur_pose_from_T
    from servocell.sim.ur_controller import output_packer

    c = _playing_controller()
    r = _output_recipes()[0]
    pack = output_packer(r)

    def package():
        c.script_cycle()
        c.motion_cycle(c.dt)
        return _unpack(r, pack(c))

    before = package()
    q2 = np.array([np.pi - 0.2, -1.4, 1.7, -1.9, -1.5, 0.3])
    c.set_q(q2)
    after = package()
    assert np.array_equal(after["actual_q"], q2) and not np.allclose(after["actual_q"], before["actual_q"])
    assert np.allclose(after["actual_TCP_pose"], ur_pose_from_T(_fk("UR5e", q2)), atol=1e-12)
    _command(c, 29, [0.0, 0.0, 0.1, 0.0, 0.0, 0.0])  # setTcp: the TCP moves, q stays
    tcp = package()
    assert np.array_equal(tcp["actual_q"], q2)
    assert np.allclose(tcp["actual_TCP_pose"], ur_pose_from_T(_fk("UR5e", q2, T_from_ur_pose([0, 0, 0.1, 0, 0, 0]))),
                       atol=1e-12)
    _command(c, 10, [0.05, 0.0, 0.0, 0.0, 0.0, 0.0, 100.0])  # speedL, reached in one cycle (100 m/s^2 > 0.05 / dt)
    moving = package()
    assert moving["actual_TCP_speed"][0] == pytest.approx(0.05) and not np.array_equal(moving["actual_q"], q2)
    offset = T_from_ur_pose([0, 0, 0.1, 0, 0, 0])
    assert np.allclose(moving["actual_TCP_pose"], ur_pose_from_T(_fk("UR5e", c.q, offset)), atol=1e-12)
    c.robot_mode = RobotMode.POWER_OFF  # as the dashboard's "power off": the joint voltages drop at once
    off = package()
    assert off["actual_joint_voltage"] == [0.0] * 6 and off["robot_mode"] == RobotMode.POWER_OFF


def test_the_float_reference_moves_as_sim_arm():
    """CartesianReference (the emulator's per-cycle Cartesian reference) against sim.arm.SimArm with the
    same commands, limits and steps."""
    import dataclasses

    from servocell.drivers.interfaces import ArmLimits
    from servocell.servo.geometry import T_from_ur_pose
    from servocell.sim.arm import SimArm
    from servocell.sim.ur_controller import CartesianReference

    rng = np.random.default_rng(21)
    T0 = T_from_ur_pose([0.4, 0.1, 0.3, 0.2, 3.0, -0.1])
    base = ArmLimits(max_linear_speed=0.3, max_angular_speed=0.8, max_linear_accel=2.0, max_angular_accel=3.0)
    a, b = CartesianReference(T0, base), SimArm(T0, limits=base)
    for k in range(600):
        if k % 50 == 0:
            lim = dataclasses.replace(base, max_linear_accel=float(rng.uniform(0.2, 5)),
                                      max_angular_accel=float(rng.uniform(0.2, 5)))
            a.limits = b.limits = lim
        if k % 7 == 0:
            tw = rng.normal(size=6) * 0.3  # often beyond the speed limits: clamped, direction kept
            assert a.speed_base(list(tw)) == b.speed_base(tw)
        if k == 300:
            a.stop()
            b.stop()
        if k == 450:
            a.set_pose(T0)
            b.set_pose(T0)
        dt = float(rng.uniform(0.001, 0.01))
        a.step(dt)
        b.step(dt)
        assert np.allclose(a.T_base_tcp, b.T_base_tcp, rtol=0, atol=1e-12), k
        assert np.allclose(a.twist, b.twist, rtol=0, atol=1e-12), k
    assert not a.speed_base([np.nan, 0, 0, 0, 0, 0])


def test_the_singularity_check_skips_only_svds_that_could_not_stop_the_arm():
    """Between two SVDs the check bounds the smallest singular value (Weyl): the arm must stop at the
    same cycle, in the same place, as with an SVD at every check."""
    from servocell.sim import ur_kinematics as urk

    runs = []
    for always in (False, True):
        c = _playing_controller([np.pi, -1.2, 0.5, -1.2, -1.57, 0.0])
        svds = []
        plain = c._smallest_singular_value_if_low

        def counted(plain=plain, c=c, always=always):
            if always:
                c._last_svd = None
            s = plain()
            svds.append(s is not None)
            return s

        c._smallest_singular_value_if_low = counted
        p = np.array(c.tcp_pose()[:3])
        out = np.r_[p[:2] / np.linalg.norm(p[:2]), 0.0]
        _command(c, 10, list(0.2 * out) + [0, 0, 0, 1.0])  # radially outward: the elbow stretches
        cycles = 0
        while c.runtime_state == 2 and cycles < 2000:
            c.script_cycle()
            c.motion_cycle(c.dt)
            cycles += 1
        runs.append((cycles, c.q.copy(), [e.split(" ", 1)[1] for e in c.events], svds))
        assert urk.singularity_measure(c.jacobian()) < 0.006  # stopped where it is close to singular
    (n1, q1, ev1, svd1), (n2, q2, ev2, svd2) = runs
    assert n1 == n2 < 2000 and np.array_equal(q1, q2) and ev1 == ev2
    assert any("close to a singularity" in e for e in ev1)
    assert all(svd2) and sum(svd1) < len(svd1) / 2  # most SVDs were skipped, none that mattered


def _rtde_pair(ctrl, input_names=None, output_names=None):
    """An RTDEConnection of ``ctrl`` on a loopback TCP connection (the kernel stamps its packages), set up
    as ur-rtde would set it up; returns it and the client's socket."""
    import socket

    from servocell.sim import rtde_protocol as rp
    from servocell.sim.ur_controller import RTDEConnection, output_packer

    with socket.create_server(("127.0.0.1", 0)) as srv:
        b = socket.create_connection(srv.getsockname())
        a, _ = srv.accept()
    conn = RTDEConnection(ctrl, a)
    if input_names:
        conn.inputs[1] = rp.Recipe(1, input_names, rp.INPUTS)
        conn.setup_done = True
    if output_names:
        conn.output = rp.Recipe(1, output_names, rp.OUTPUTS)
        conn.packer = output_packer(conn.output)
        conn.started = conn.setup_done = True
    ctrl.rtde_conns.append(conn)
    return conn, b


def _input_package(recipe, values) -> bytes:
    import struct

    from servocell.sim import rtde_protocol as rp

    fmt = ">B" + "".join(rp.TYPE_FORMATS[t] for t in recipe.types)
    return rp.pack(rp.DATA_PACKAGE, struct.pack(fmt, recipe.id, *values))


def test_inputs_are_read_once_a_cycle_with_their_arrival_time_and_a_repeat_is_never_stale():
    from servocell.sim.ur_controller import Controller

    ctrl = Controller("127.0.0.1", "5.11.1", 0, np.array([0.4, 0.0, 0.4, 0.0, 3.14159, 0.0]), 0.2)
    w = ctrl.state
    w.start_program()
    speed_names = ["input_int_register_0"] + [f"input_double_register_{i}" for i in range(7)]
    a, peer_a = _rtde_pair(ctrl, speed_names)
    b, peer_b = _rtde_pair(ctrl, ["input_int_register_0"])  # another client writing the same register
    speedl = _input_package(a.inputs[1], [10, 0.02, 0, 0, 0, 0, 0, 0.5])
    try:
        assert a._stamps  # the kernel's receive times
        t_sent = time.monotonic()
        peer_a.sendall(speedl)
        time.sleep(0.01)
        t_tick = time.monotonic()
        assert w.in_int[0] == 0 and w.counts["input_packages"] == 0  # nothing read before the cycle
        ctrl._tick()
        assert w.in_int[0] == 10 and w.in_double[6] == 0.5 and w.mode == "speed"
        assert t_sent <= w.last_input_time < t_tick  # when it arrived, not when the cycle read it
        assert w.speedl_arrivals[-1] == w.last_input_time
        peer_b.sendall(_input_package(b.inputs[1], [0]))  # the other client clears the command register
        ctrl._tick()
        assert w.in_int[0] == 0
        for k in range(2):  # the same package as before: applied again (the other client wrote in between)
            peer_a.sendall(speedl)
            ctrl._tick()
            assert w.in_int[0] == 10 and w.counts["input_packages"] == 3 + k
        assert len(w.speedl_arrivals) == 3 and w.last_input_time == w.speedl_arrivals[-1]
    finally:
        for s in (peer_a, peer_b):
            s.close()
        for c in list(ctrl.rtde_conns):
            c.close()


def test_a_repeated_io_package_is_applied_again():
    from servocell.sim.ur_controller import Controller

    ctrl = Controller("127.0.0.1", "5.11.1", 0, np.array([0.4, 0.0, 0.4, 0.0, 3.14159, 0.0]), 0.2)
    w = ctrl.state
    io, peer = _rtde_pair(ctrl, ["input_int_register_23", "speed_slider_mask", "speed_slider_fraction"])
    pkg = _input_package(io.inputs[1], [0, 1, 0.5])
    try:
        peer.sendall(pkg)
        ctrl._tick()
        assert w.slider == 0.5
        w.slider = 1.0
        peer.sendall(pkg)
        ctrl._tick()
        assert w.slider == 0.5 and sum("speed slider" in e for e in w.events) == 2
    finally:
        peer.close()
        io.close()


def test_a_client_that_stops_reading_then_dies_does_not_stop_the_controller():
    """A stalled client: its socket fills up, the tick goes on (only the newest packages wait); then it
    dies with data still queued for it. The controller keeps serving the others."""
    import socket
    import struct
    import threading

    from servocell.sim import rtde_protocol as rp
    from servocell.sim.ur_controller import RTDE_PORT, Controller, free_loopback_address

    host = free_loopback_address()
    ctrl = Controller(host, "5.11.1", 30100, np.array([0.4, 0.0, 0.4, 0.0, 3.14159, 0.0]), 0.2)
    loop = threading.Thread(target=ctrl.run, daemon=True)
    loop.start()

    def client(rcvbuf=None):
        s = socket.socket()
        if rcvbuf:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        s.settimeout(5.0)
        end = time.monotonic() + 5
        while True:
            try:
                s.connect((host, RTDE_PORT))
                break
            except OSError:
                if time.monotonic() > end:
                    raise
                time.sleep(0.02)

        def request(ptype, payload=b""):
            s.sendall(rp.pack(ptype, payload))
            size, got = rp.HEADER.unpack(s.recv(3, socket.MSG_WAITALL))
            body = s.recv(size - 3, socket.MSG_WAITALL)
            assert got == ptype, (got, ptype)
            return body

        assert request(rp.REQUEST_PROTOCOL_VERSION, struct.pack(">H", 2)) == b"\x01"
        assert request(rp.SETUP_OUTPUTS, struct.pack(">d", 500.0) + ",".join(rp.OUTPUTS).encode())[0] == 1
        assert request(rp.START) == b"\x01"
        return s

    try:
        stalled = client(rcvbuf=4096)
        assert wait_for(lambda: any(c.wants_write() for c in ctrl.rtde_conns), 10.0), "the socket never filled"
        queued = [c for c in ctrl.rtde_conns if c.wants_write()][0]
        ticks = ctrl.ticks
        assert wait_for(lambda: ctrl.ticks > ticks + 20, 5.0)  # the tick goes on
        assert len(queued.queue) <= queued.QUEUE and queued.alive
        stalled.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        stalled.close()  # a reset, with packages still queued
        assert wait_for(lambda: not queued.alive and queued not in ctrl.rtde_conns, 5.0)
        fresh = client()
        size, ptype = rp.HEADER.unpack(fresh.recv(3, socket.MSG_WAITALL))
        assert ptype == rp.DATA_PACKAGE and loop.is_alive()
        fresh.close()
    finally:
        ctrl.running = False
        loop.join(5.0)
    assert not loop.is_alive()


def test_a_kept_package_is_never_sent_after_a_change():
    """The packer keeps its last package while the state stands still: every single thing the outputs
    depend on must make the next package a fresh one (the timestamp alone is written into the kept one)."""
    from servocell.drivers.ur import RobotMode, RuntimeState, SafetyMode
    from servocell.servo.geometry import T_from_ur_pose
    from servocell.sim.ur_controller import output_packer

    c = _playing_controller()
    recipes = _output_recipes()
    packers = [output_packer(r) for r in recipes]
    assert [p.keeps for p in packers] == [True, False, True]

    def setq(c):
        c.set_q(c.q + 0.01)

    def step_ref(c):  # the Cartesian reference moving (its twist), the joints not yet
        c.arm.speed_base([0.01, 0, 0, 0, 0, 0.02])
        c.arm.step(c.dt)

    def setitem(attr, i, v):
        return lambda c: getattr(c, attr).__setitem__(i, v)

    changes = {
        "q": setq, "qd": lambda c: setattr(c, "qd", [0.1, 0, 0, 0, 0, 0]), "reference twist": step_ref,
        "TCP offset": lambda c: setattr(c, "T_flange_tcp", T_from_ur_pose([0, 0, 0.05, 0, 0, 0])),
        "mode": lambda c: setattr(c, "mode", "speedj"), "slider": lambda c: setattr(c, "slider", 0.3),
        "robot mode": lambda c: setattr(c, "robot_mode", RobotMode.IDLE),
        "safety mode": lambda c: setattr(c, "safety_mode", SafetyMode.REDUCED),
        "runtime state": lambda c: setattr(c, "runtime_state", RuntimeState.STOPPED),
        "e-stop": lambda c: setattr(c, "estop", True),
        "std_do": lambda c: setattr(c, "std_do", 3), "conf_do": lambda c: setattr(c, "conf_do", 5),
        "tool_do": lambda c: setattr(c, "tool_do", 1), "digital_in": lambda c: setattr(c, "digital_in", 9),
        "payload": lambda c: setattr(c, "payload", (2.0, (0.0, 0.0, 0.1), (0.0,) * 6)),
        "input bits": lambda c: setattr(c, "in_bits", 1 << 40),
        "out_int[2]": setitem("out_int", 2, 123), "out_int[12]": setitem("out_int", 12, -4),
        "out_double[0]": setitem("out_double", 0, 0.5), "out_double[19]": setitem("out_double", 19, 1.5),
        "in_int[5]": setitem("in_int", 5, 77), "in_double[40]": setitem("in_double", 40, -0.25),
        "analog_out[1]": setitem("analog_out", 1, 0.9), "analog_in[0]": setitem("analog_in", 0, 3.3),
    }
    for what, change in changes.items():
        for _ in range(3):  # standing still: the third package comes from the kept one
            c.timestamp += 0.002
            for r, pack in zip(recipes, packers):
                assert pack(c) == r.pack_outputs(c.output_values()), (what, "before")
        kept = [p._lists is not None for p in packers if p.keeps]  # not the control recipe: always packed
        assert all(kept), what
        change(c)
        for r, pack in zip(recipes, packers):
            assert pack(c) == r.pack_outputs(c.output_values()), what
    everything = packers[2]
    assert everything(c) != recipes[2].pack_outputs(_playing_controller().output_values())
