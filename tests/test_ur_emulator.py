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
        ts = []
        t_end = time.monotonic() + 0.5
        while time.monotonic() < t_end:
            ts.append(r.getTimestamp()); time.sleep(0.001)
        print(json.dumps({"pose": r.getActualTCPPose(), "mode": r.getRobotMode(), "safety": r.getSafetyMode(),
                          "runtime": r.getRuntimeState(), "q": r.getActualQ(), "n": len(set(ts)),
                          "span": max(ts) - min(ts), "pstop": r.isProtectiveStopped(),
                          "reg12": r.getOutputIntRegister(12)}))
        """, emu.host)
    assert np.allclose(r["pose"], [0.4, 0.0, 0.4, 0.0, 3.14159, 0.0])
    assert (r["mode"], r["safety"], r["runtime"], r["pstop"], r["reg12"]) == (7, 1, 1, False, 0)
    assert len(r["q"]) == 6
    # 500 Hz for a 5.x controller: about 250 distinct timestamps in 0.5 s
    assert r["span"] == pytest.approx(0.5, abs=0.1)
    assert r["n"] > 0.6 * 500 * r["span"]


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
        t_start = time.monotonic()
        for i in range(250):                      # 0.5 s at 500 Hz
            t0 = c.initPeriod()
            ok &= c.speedL([0.04, -0.02, 0.0, 0.0, 0.0, 0.2], 2.0, 0.0)
            c.waitPeriod(t0)
        moving = r.getActualTCPSpeed()
        elapsed = time.monotonic() - t_start
        stopped = c.speedStop(5.0)
        time.sleep(0.1)
        print(json.dumps({"ok": ok, "stopped": stopped, "moving": moving, "after": r.getActualTCPSpeed(),
                          "p0": p0, "p1": r.getActualTCPPose(), "running": c.isProgramRunning(),
                          "elapsed": elapsed}))
        c.stopScript()
        """, emu.host)
    assert r["ok"] and r["stopped"] and r["running"]
    assert np.allclose(r["moving"], [0.04, -0.02, 0, 0, 0, 0.2], atol=1e-6)
    assert np.allclose(r["after"], 0.0, atol=1e-9)
    d = np.array(r["p1"][:3]) - np.array(r["p0"][:3])
    # the streaming time (+ the deceleration and the last read) at the commanded speed
    T = r["elapsed"]
    assert d[0] == pytest.approx(0.04 * T, rel=0.1, abs=1e-3) and d[1] == pytest.approx(-0.02 * T, rel=0.1, abs=1e-3)
    st = emu.state()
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
