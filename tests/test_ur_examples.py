"""ur-rtde's own Python examples (its sdist's examples/py), run unmodified except the robot's IP against the
controller emulator, each asserting what a real robot would show (motion, read-back) or the loud refusal.

The examples are not part of servocell: point SERVOCELL_UR_RTDE_EXAMPLES at the folder (.ci/run downloads
the ur_rtde sdist with pip and exports it); without it these tests are skipped. Examples that loop forever
(``while True`` until Ctrl-C) get a SIGINT, as their user would; no loop length is patched.
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from servocell.servo.geometry import ur_pose_from_T
from servocell.sim import ur_kinematics as urk
from _util import emulator  # noqa: E402

pytestmark = pytest.mark.timeout(90)

EXAMPLES = os.environ.get("SERVOCELL_UR_RTDE_EXAMPLES", "")
if not EXAMPLES or not Path(EXAMPLES, "speedj_example.py").is_file():
    pytest.skip("ur-rtde's examples/py not found: set SERVOCELL_UR_RTDE_EXAMPLES to the folder "
                "(pip download --no-deps --no-binary :all: ur_rtde==1.6.5, extract examples/py)",
                allow_module_level=True)

JOINT_Q = [-1.54, -1.83, -2.28, -0.59, 1.60, 0.023]  # the examples' joint target
UR5E = urk.model("UR5e")


@pytest.fixture
def emu():
    yield from emulator()


def run_example(name: str, host: str, tmp_path: Path, args: tuple = (), sigint_after_s: float | None = None,
                timeout_s: float = 60.0) -> subprocess.CompletedProcess:
    """The example with only its robot address replaced, in a fresh interpreter."""
    src = Path(EXAMPLES, name).read_text()
    src = re.sub(r"""(["'])(127\.0\.0\.1|localhost)\1""", repr(host), src)
    script = tmp_path / name
    script.write_text(src)
    p = subprocess.Popen([sys.executable, str(script), *args], cwd=tmp_path, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True)
    try:
        if sigint_after_s is not None:
            time.sleep(sigint_after_s)
            p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=timeout_s)
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()
    return subprocess.CompletedProcess(p.args, p.returncode, out, err)


def start_near_joint_q(emu) -> None:
    """The arm a little away from the examples' joint target (their moveJ then moves 0.3 rad, not 4)."""
    q = np.array(JOINT_Q) + [0.3, 0.0, 0.0, 0.0, 0.0, 0.0]
    assert emu.control("set_q " + " ".join(map(str, q)))["ok"]


def check_tcp_is_fk(st: dict) -> None:
    assert np.allclose(ur_pose_from_T(urk.forward(UR5E, st["q"])), st["tcp_pose"], atol=1e-9)


def test_speedj_example(emu, tmp_path):
    start_near_joint_q(emu)
    r = run_example("speedj_example.py", emu.host, tmp_path)
    assert r.returncode == 0, r.stderr
    st = emu.state()
    q = np.array(st["q"])
    dq = q - JOINT_Q
    # joints 0 and 1 got the same ramped speeds (0.5 rad/s after 1000 cycles), the others none
    assert dq[0] == pytest.approx(dq[1], abs=1e-9) and dq[0] > 0.3
    assert np.allclose(dq[2:], 0.0, atol=1e-12) and np.allclose(st["qd"], 0.0)
    check_tcp_is_fk(st)
    assert st["counts"].get("refused", 0) == 0 and st["runtime_state"] == 1  # stopScript


def test_servoj_example(emu, tmp_path):
    start_near_joint_q(emu)
    r = run_example("servoj_example.py", emu.host, tmp_path)
    assert r.returncode == 0, r.stderr
    st = emu.state()
    dq = np.array(st["q"]) - JOINT_Q
    # the target moved 1.0 rad on joints 0 and 1; servoJ follows it with the lookahead lag
    assert dq[0] == pytest.approx(dq[1], abs=1e-9) and 0.8 < dq[0] < 1.0 + 1e-9
    assert np.allclose(dq[2:], 0.0, atol=1e-12)
    check_tcp_is_fk(st)


def test_move_async_example(emu, tmp_path):
    q_init = np.array(emu.state()["q"])
    r = run_example("move_async_example.py", emu.host, tmp_path)
    assert r.returncode == 0, r.stderr
    st = emu.state()
    assert np.allclose(st["q"], q_init, atol=1e-9)  # the last, synchronous moveJ went back
    ev = st["events"]
    # stopJ and stopL each stopped an async move on its way (0.2 s into it)
    stops = [e for e in ev if " stopJ at " in e or " stopL at " in e]
    assert len(stops) == 2
    assert float(re.search(r"stopL at ([\d.]+) m/s", stops[1]).group(1)) > 0.01
    assert max(abs(float(x)) for x in re.search(r"joints \[([^\]]*)\]", stops[0]).group(1).split(",")) > 0.1


def test_move_path_async_example(emu, tmp_path):
    r = run_example("move_path_async_example.py", emu.host, tmp_path)
    assert r.returncode == 0, r.stderr
    out = r.stdout
    assert out.index("Path finished!") < out.index("Async path started") < out.index("Async path finished")
    st = emu.state()
    assert out.count("Moving to path waypoint") >= 3, st["events"]  # the progress followed the waypoints
    assert np.allclose(st["tcp_pose"], [-0.14, -0.4, 0.1, 0.0, 3.14, 0.0], atol=1e-3)  # the last entry
    assert sum("blend" in e for e in st["events"]) >= 2
    check_tcp_is_fk(st)


def test_movel_path_with_blend_example(emu, tmp_path):
    r = run_example("movel_path_with_blend_example.py", emu.host, tmp_path)
    assert r.returncode == 0, r.stderr
    st = emu.state()
    assert np.allclose(st["tcp_pose"], [-0.32, -0.61, 0.31, -0.001, 3.12, 0.04], atol=1e-3), st["events"]
    assert any("blend (0.02 m)" in e for e in st["events"])  # the second entry blended into the third
    check_tcp_is_fk(st)


def test_io_example(emu, tmp_path):
    r = run_example("io_example.py", emu.host, tmp_path)
    assert r.returncode == 0, r.stderr
    assert [ln.rsplit(" ", 1)[1] for ln in r.stdout.splitlines() if " is " in ln] == ["LOW", "LOW", "HIGH", "HIGH"]
    st = emu.state()
    assert st["digital_out"] == (1 << 7) | (1 << 16) and st["analog_out"][1] == pytest.approx(0.25)


def test_realtime_control_example_follows_its_circle(emu, tmp_path):
    pytest.importorskip("psutil", reason="the example imports psutil (not a servocell dependency)")
    r = run_example("realtime_control_example.py", emu.host, tmp_path, sigint_after_s=4.0)
    assert "Control Interrupted!" in r.stdout, r.stdout[-2000:] + r.stderr[-2000:]
    st = emu.state()
    p = np.array(st["tcp_pose"])
    # servoL on a 75 mm circle at 1 Hz around the start (0.4, 0, 0.4): the lookahead (0.1 s) shrinks it
    # to 75 / sqrt(1 + (2 pi 0.1)^2) = 63 mm
    assert 0.055 < np.hypot(p[0] - 0.4, p[1]) < 0.08 and p[2] == pytest.approx(0.4, abs=1e-6)
    check_tcp_is_fk(st)


def test_record_data_example(emu, tmp_path):
    r = run_example("record_data_example.py", emu.host, tmp_path, args=("-ip", emu.host, "-f", "100"),
                    sigint_after_s=3.0)
    assert "Data recording stopped." in r.stdout, r.stdout[-2000:] + r.stderr[-2000:]
    rows = (tmp_path / "robot_data.csv").read_text().splitlines()
    header = rows[0].split(",")
    assert "timestamp" in header and "actual_q_0" in header
    t = np.array([float(x.split(",")[header.index("timestamp")]) for x in rows[1:]])
    assert t.size > 50 and np.all(np.diff(t) >= 0) and t[-1] - t[0] > 1.5  # the recorder repeats a sample
    # when no newer package arrived in its period


@pytest.mark.parametrize("name, refused", [("forcemode_example.py", "forceMode"),
                                           ("move_until_contact.py", "moveUntilContact")])
def test_examples_of_commands_not_emulated_are_refused_loudly(emu, tmp_path, name, refused):
    start_near_joint_q(emu)
    r = run_example(name, emu.host, tmp_path)
    assert r.returncode == 0, r.stderr  # no hang; the calls returned False
    st = emu.state()
    assert f"refused: {refused} is not emulated" in emu.output() and st["runtime_state"] == 1
    if name == "forcemode_example.py":
        assert np.allclose(st["q"], JOINT_Q, atol=1e-9)  # its moveJ before the force mode ran


def test_joint_pd_torque_example_is_refused(emu, tmp_path):
    q0 = emu.state()["q"]
    r = run_example("joint_pd_torque_control.py", emu.host, tmp_path, sigint_after_s=3.0)
    assert r.returncode != 0  # it loops until Ctrl-C
    st = emu.state()
    assert "refused: directTorque is not emulated" in emu.output() or "directTorque" in r.stderr
    assert np.allclose(st["q"], q0)  # nothing moved
