"""Faults injected into the whole simulated cell while it moves (issue 14; tests/test_runtime.py covers
killing the tracker, the camera and the arm node, the operator stop and stop_program): a stopped
(SIGSTOP) or killed servo core, a killed URArm client (the arm node's child), a protective stop, a
stopped arm node. Each asserts at the UR emulator that the arm comes to rest within a generous bound,
that the cell names the cause (its events or the arm node's stop events), and that a new ARM moves it
again where that makes sense. Measured figures: docs/faults.md (bench/faults.py)."""

import contextlib
import json
import os
import re
import signal
import socket
import time
from pathlib import Path

import numpy as np
import pytest
from servocell.cell.config import DEFAULT_CONFIG, load_config
from servocell.cell.runtime.nodes.servo import FrozenImageWatch
from servocell.cell.runtime.plan import plan_cell
from servocell.cell.runtime.supervisor import RUNTIME_STALL_S, Cell, wait_until
from servocell.drivers.files import remove_stale_run_directories
from servocell.sim.devices.cell_camera import CameraFaultLink
from servocell.sim.devices.network import TcpLink, router_layout
from servocell.sim.processes import RuntimeProcess, alive, children, cmdline

pytestmark = pytest.mark.timeout(120)

REST_BOUND_S = 1.0  # generous: the cell's own bounds are 80 ms data age + the 0.3 s deceleration
_PORT = [29000 + (os.getpid() * 41) % 6000]


def _port() -> int:
    _PORT[0] += 10
    return _PORT[0]


def _speed(cell) -> float:
    tw = np.array(cell.plan.truth["emulator"].state()["tcp_twist"])
    return float(np.linalg.norm(tw[:3]) + np.linalg.norm(tw[3:]))


def _moving(cell, timeout_s=10.0) -> bool:
    return cell.wait(lambda: _speed(cell) > 0.01, timeout_s, poll_s=0.002)


def _start_moving(cell):
    cell.arm()
    assert cell.wait_running(30.0), cell.node_health("arm")
    assert _moving(cell), cell.node_health("arm")


def _mark(cell) -> tuple[int, int]:
    """Where the cell's events stand now: (number of events, monotonic ns)."""
    return len(cell.events), time.monotonic_ns()


def _texts(cell, since=(0, 0)) -> list[str]:
    """The cell's events and the arm node's stop events since a _mark (monotonic ns: one clock for
    every process on the host)."""
    h = cell.node_health("arm")
    return list(cell.events)[since[0]:] + [e.get("reason", "") for e in h.get("stop_events", [])
                                           if e.get("t_ns", 0) >= since[1]]


def _new_cause(cell, since, pattern, timeout_s) -> str | None:
    pat = re.compile(pattern)
    found = []

    def hit():
        found[:] = [t for t in _texts(cell, since) if pat.search(t)]
        return bool(found)

    cell.wait(hit, timeout_s)
    return found[0] if found else None


def _urarm_child(cell) -> int:
    kids = [c for c in children(cell.procs["arm"].pid) if "resource_tracker" not in cmdline(c)]
    assert len(kids) == 1, kids
    return kids[0]


def _at_rest_within(cell, bound_s) -> float:
    """Seconds from now until the emulated arm is at rest; fails past the bound."""
    t0 = time.monotonic()
    assert cell.wait(lambda: _speed(cell) < 1e-4, bound_s, poll_s=0.004), \
        f"the arm still moves {bound_s} s after the fault: {cell.node_health('arm').get('reason')}"
    return time.monotonic() - t0


def _settled_within(cell, bound_s, hold_s=0.3) -> float:
    """Seconds from now until the arm is at rest for good: at rest for hold_s without a break (a
    loaded host's stale-twist stops are momentary rests), that rest begun within bound_s."""
    t0 = time.monotonic()
    since = None
    while True:
        now = time.monotonic()
        if _speed(cell) < 1e-4:
            since = now if since is None else since
            if now - since >= hold_s:
                return since - t0
        else:
            since = None
        assert now - t0 < bound_s or since is not None, \
            f"the arm still moves {bound_s} s after the fault: {cell.node_health('arm').get('reason')}"
        time.sleep(0.004)


def _rearm_moves(cell):
    cell.arm()
    assert cell.wait_running(15.0), cell.node_health("arm")
    assert cell.wait(lambda: _speed(cell) > 0.005, 10.0), f"ARM did not move the arm: {cell.node_health('arm')}"


@pytest.fixture
def cell():
    c = Cell(plan_cell(load_config(DEFAULT_CONFIG), base_port=_port()))
    stopped: list[int] = []
    c.stopped_pids = stopped
    try:
        c.start()
        yield c
    finally:
        for pid in stopped:  # never leave a stopped process behind
            try:
                os.kill(pid, signal.SIGCONT)
            except OSError:
                pass
        c.close()
    for name, p in c.procs.items():
        assert not p.is_alive(), f"node {name} still running"


def _stop_process(cell, pid):
    cell.stopped_pids.append(pid)
    os.kill(pid, signal.SIGSTOP)


def test_a_stopped_servo_core_stops_the_arm_by_the_twist_age_and_arm_resumes_after_sigcont(cell):
    _start_moving(cell)
    assert _moving(cell)
    before = _mark(cell)
    pid = cell.procs["servo"].pid
    _stop_process(cell, pid)  # alive to Zenoh (its sockets stay open), silent
    _at_rest_within(cell, REST_BOUND_S)
    cause = _new_cause(cell, before, r"no twist|stale twist", 3.0)
    assert cause, _texts(cell)[-6:]  # the arm node's own stop: the twist's age
    assert "servo" not in cell.lost_nodes
    time.sleep(0.5)
    assert _speed(cell) < 1e-4, "the arm moved again while the servo core was stopped"
    os.kill(pid, signal.SIGCONT)
    # the arm node did not latch this stop (a twist timeout is not a fault): fresh twists move it at once
    assert cell.wait(lambda: _speed(cell) > 0.005, 10.0), cell.node_health("arm")


def test_killing_the_servo_core_stops_the_arm_and_the_cell_says_so(cell):
    _start_moving(cell)
    assert _moving(cell)
    before = _mark(cell)
    cell.kill("servo")
    _at_rest_within(cell, REST_BOUND_S)
    assert _new_cause(cell, before, r"node servo went away", 3.0), _texts(cell)[-6:]
    assert cell.wait(lambda: "servo" in cell.node_health("arm").get("lost_nodes", []), 2.0)
    assert cell.wait(lambda: cell.node_health("arm").get("operator") == "stopped", 2.0)
    cell.arm()  # nothing restarts the servo core: an ARM must not move the arm (no twist comes)
    time.sleep(1.0)
    assert _speed(cell) < 1e-4


def test_killing_the_urarm_client_stops_the_arm_and_arm_reconnects(cell):
    _start_moving(cell)
    assert _moving(cell)
    before = _mark(cell)
    pid = _urarm_child(cell)
    os.kill(pid, signal.SIGKILL)
    _at_rest_within(cell, REST_BOUND_S)  # the controller watchdog (4 Hz) if nothing else
    cause = _new_cause(cell, before, r"\barm [a-z_]+: ", 5.0)
    assert cause, _texts(cell)[-6:]
    assert cell.wait(lambda: cell.node_health("arm").get("operator") == "stopped", 3.0), cell.node_health("arm")
    _rearm_moves(cell)
    assert _urarm_child(cell) != pid  # a new client process


def test_a_protective_stop_mid_run_stops_the_cell_with_the_reason_and_arm_recovers(cell):
    _start_moving(cell)
    assert _moving(cell)
    before = _mark(cell)
    assert cell.plan.truth["emulator"].control("protective_stop")["ok"]
    _at_rest_within(cell, REST_BOUND_S)
    assert _new_cause(cell, before, r"protective", 3.0), _texts(cell)[-6:]
    assert cell.wait(lambda: cell.node_health("arm").get("operator") == "stopped", 2.0), cell.node_health("arm")
    time.sleep(0.3)  # the emulator's protective-stop cool-down (0.2 s)
    _rearm_moves(cell)


def test_a_stopped_arm_node_lets_the_urarm_client_stop_the_arm_by_the_commands_expiry(cell):
    _start_moving(cell)
    assert _moving(cell)
    emu = cell.plan.truth["emulator"]
    pid = cell.procs["arm"].pid
    before = _mark(cell)
    _stop_process(cell, pid)  # its URArm child runs on: the last command's expiry stops the arm
    _at_rest_within(cell, REST_BOUND_S)
    st = emu.state()
    # the client keeps feeding the controller: its watchdog did not trip, the program still plays
    time.sleep(0.5)
    assert _speed(cell) < 1e-4
    assert emu.state()["watchdog_trips"] == st["watchdog_trips"], emu.state()["events"]
    # the runtime learns of it only when Zenoh's lease on the stopped session expires (measured ~10 s)
    assert _new_cause(cell, before, r"node arm went away", 20.0), _texts(cell)[-6:]
    assert "arm" in cell.lost_nodes


def test_an_emergency_stop_mid_run_stops_the_cell_with_the_reason(cell):
    _start_moving(cell)
    assert _moving(cell)
    before = _mark(cell)
    assert cell.plan.truth["emulator"].control("emergency_stop")["ok"]
    _at_rest_within(cell, REST_BOUND_S)
    assert _new_cause(cell, before, r"emergency", 3.0), _texts(cell)[-6:]
    assert cell.wait(lambda: cell.node_health("arm").get("operator") == "stopped", 2.0), cell.node_health("arm")


def test_a_frozen_rtde_stream_disarms_the_driver_and_stops_the_cell(cell):
    # the controller goes on sending packages with the same values (a stale stream): the driver's
    # state_timeout_s (0.25 s in sim.toml) sees no new controller timestamp and disarms
    _start_moving(cell)
    assert _moving(cell)
    before = _mark(cell)
    emu = cell.plan.truth["emulator"]
    assert emu.control("freeze_stream 0 stale")["ok"]
    _at_rest_within(cell, REST_BOUND_S)
    assert _new_cause(cell, before, r"\barm [a-z_]+: ", 3.0), _texts(cell)[-6:]
    assert emu.control("unfreeze")["ok"]
    _rearm_moves(cell)


def test_a_hung_node_stops_the_run_long_before_zenoh_notices_it(cell):
    """SIGSTOP: the node's sessions stay open, so its liveliness lasts until Zenoh's lease (~10 s); its
    health stops at once, and the runtime stops the cell after HEALTH_STALL_S of silence."""
    import threading

    from servocell.cell.runtime.supervisor import HEALTH_STALL_S

    out = {}
    t = threading.Thread(target=lambda: out.update(rep=cell.run(duration_s=60.0, exit_on_convergence=False)))
    t.start()
    assert cell.wait(lambda: _speed(cell) > 0.005, 20.0), cell.node_health("arm")
    t0 = time.monotonic()
    _stop_process(cell, cell.procs["tracker"].pid)
    t.join(HEALTH_STALL_S + 4.0)
    assert not t.is_alive(), "the run went on with a hung tracker"
    assert time.monotonic() - t0 < HEALTH_STALL_S + 4.0
    assert any("node tracker stalled" in e for e in out["rep"]["events"]), out["rep"]["events"]
    assert "tracker" not in cell.lost_nodes  # Zenoh still had it alive
    assert _speed(cell) < 1e-4


# --- device faults: a camera unplugged or frozen, the laser's firmware gone ------------------------


@pytest.fixture
def camcell():
    """A default cell whose simulated camera a test breaks at the device interface (a CameraFaultLink).
    Not shared between tests: the task converges after ~5 s of motion, and then nothing moves."""
    link = CameraFaultLink()
    plan = plan_cell(load_config(DEFAULT_CONFIG), base_port=_port())
    next(sp for sp in plan.specs if sp.kind == "camera").camera_spec["fault_link"] = link.path
    c = Cell(plan)
    c.fault_link = link
    try:
        c.start()
        yield c
    finally:
        c.close()
        link.close()


def _operator(cell) -> str:
    return cell.node_health("arm").get("operator", "")


def _rearmed(cell):
    cell.fault_link.set("ok")
    cell.arm()
    assert cell.wait_running(15.0), cell.node_health("arm")
    assert _moving(cell), cell.node_health("arm")


def test_a_frozen_camera_is_caught_by_the_servo_core_and_stops_the_cell(camcell):
    # the same image again and again with fresh stamps: every age check passes; the servo core sees
    # the features not moving while the arm (arm/state) moves
    cell = camcell
    _rearmed(cell)
    before = _mark(cell)
    cell.fault_link.set("frozen")
    _settled_within(cell, REST_BOUND_S)
    assert _new_cause(cell, before, r"camera frozen\? the features have not moved", 3.0), _texts(cell, before)
    assert cell.wait(lambda: _operator(cell) == "stopped", 2.0), cell.node_health("arm")
    assert cell.node_health("servo").get("counters", {}).get("frozen_images", 0) >= 1
    time.sleep(0.5)
    assert _speed(cell) < 1e-4
    _rearmed(cell)  # unfrozen: ARM moves it again


def test_an_unplugged_camera_stops_the_cell_naming_it_and_arm_after_replugging_moves_again(camcell):
    cell = camcell
    _rearmed(cell)
    before = _mark(cell)
    cell.fault_link.set("unplugged")  # reads time out, the driver says the device is gone (as USBCamera)
    _settled_within(cell, REST_BOUND_S)  # the features' age: the servo core and the arm node stop
    cause = _new_cause(cell, before, r"node camera_cam0 fault: camera cam0 unplugged", 3.0)
    assert cause and "no such device" in cause, (_texts(cell, before), cell.node_health("camera_cam0"))
    # the runtime latched it: the whole cell is stopped, with the camera named in the arm node's stop
    assert cell.wait(lambda: _operator(cell) == "stopped", 2.0), cell.node_health("arm")
    assert _new_cause(cell, before, r"operator stop \(runtime\): camera_cam0: camera cam0 unplugged", 1.0)
    cell.fault_link.set("ok")  # plugged back: frames again, the fault clears, the cell stays stopped
    assert cell.wait(lambda: cell.node_health("camera_cam0").get("fault") == "", 3.0)
    time.sleep(0.3)
    assert _speed(cell) < 1e-4, "the arm moved again without an ARM"
    assert cell.node_health("arm").get("operator") == "stopped"
    _rearm_moves(cell)


def test_the_frozen_image_watch_needs_still_features_and_a_moving_arm():
    w = FrozenImageWatch(window_s=0.2, eps_px=0.01, min_rotation=0.005, min_translation=0.002)
    p = np.array([[100.0, 120.0], [300.0, 80.0], [np.nan, np.nan]])
    ms = 1_000_000

    def states(t0, t1, twist):  # the arm node's states every 8 ms
        for t in range(t0, t1, 8):
            w.arm_state(t * ms, twist)

    assert w.features(0, p) == ""
    states(0, 150, [0, 0, 0, 0, 0, 0.1])  # turning at 0.1 rad/s: 15 mrad in 150 ms
    assert w.features(150 * ms, p) == ""  # still under the window
    states(150, 232, [0, 0, 0, 0, 0, 0.1])
    assert "not moved for 232 ms" in w.features(232 * ms, p + 0.005)  # within eps: the same features
    # features that move are not frozen, whatever the arm does
    for t in range(300, 800, 33):
        states(t - 33, t, [0, 0, 0, 0, 0, 0.1])
        assert w.features(t * ms, p + t * 0.01) == ""
    # an arm at rest (or creeping: 0.5 mm, 2 mrad in 1 s) and still features: nothing wrong
    w.reset()
    for t in range(0, 1000, 33):
        states(t, t + 33, [0.0005, 0, 0, 0, 0, 0.002])
        assert w.features((t + 33) * ms, p) == ""
    # a jerky motion counts by what it travelled: 2.4 mm in stops and starts
    w.reset()
    w.features(0, p)
    for t in range(0, 400, 100):
        states(t, t + 50, [0.012, 0, 0, 0, 0, 0])
        states(t + 50, t + 100, np.zeros(6))
    assert "2.4 mm" in w.features(400 * ms, p), w.moved
    # a gap in the arm's states integrates nothing
    w.reset()
    w.features(0, p)
    w.arm_state(0, [0, 0, 0, 0, 0, 1.0])
    w.arm_state(500 * ms, [0, 0, 0, 0, 0, 1.0])
    assert w.features(500 * ms, p) == ""
    # no features at all (every row unseen) is not "still features"
    w.reset()
    nan = np.full((3, 2), np.nan)
    for t in range(0, 1000, 33):
        states(t, t + 33, [0, 0, 0, 0, 0, 1.0])
        assert w.features((t + 33) * ms, nan) == ""


def test_the_laser_firmware_vanishing_mid_run_stops_the_lines_cell_naming_the_laser():
    c = Cell(plan_cell(load_config(Path(DEFAULT_CONFIG).with_name("sim-lines.toml")), base_port=_port()))
    try:
        c.start()
        _start_moving(c)
        before = _mark(c)
        c.plan.truth["laser_firmware"].vanish()  # the pty closes, the laser goes off (the cable pulled)
        _settled_within(c, REST_BOUND_S)
        cause = _new_cause(c, before, r"node laser fault: laser gone: ", 3.0)
        assert cause, _texts(c, before)
        assert c.wait(lambda: c.node_health("arm").get("operator") == "stopped", 2.0), c.node_health("arm")
        assert _new_cause(c, before, r"operator stop \(runtime\): laser: laser gone", 1.0), _texts(c, before)
        c.plan.truth["laser_firmware"].come_back()  # plugged back: the driver re-opens, the fault clears
        assert c.wait(lambda: c.node_health("laser").get("fault") == "", 5.0), c.node_health("laser")
        assert _speed(c) < 1e-4 and c.node_health("arm").get("operator") == "stopped"
        _rearm_moves(c)
    finally:
        c.close()


# --- a cell over two hosts through a router: the router killed, the arm node's link cut ------------


@pytest.fixture
def routercell(tmp_path):
    """The default cell as two hosts on loopback: every session a client of a router in its own
    process (mTLS, the cell's ACL on the router); the arm node reaches it through a TcpLink."""
    plan = plan_cell(load_config(DEFAULT_CONFIG))
    net = router_layout(plan, tmp_path / "keys", _port())
    c = Cell(plan, node_connect=net.node_connect)
    c.net = net
    try:
        c.start()
        yield c
    finally:
        c.close()
        net.close()


def _arm_side_stopped_it(cell, st0):
    """The emulator's last command is a stop sent after the last motion command (the arm node or its
    URArm child stopped the arm, by the data's age), not the controller's watchdog."""
    st = cell.plan.truth["emulator"].state()
    assert st["stop_cmd_ns"] > st["last_motion_cmd_ns"], st["events"][-4:]
    assert st["watchdog_trips"] == st0["watchdog_trips"], st["events"][-4:]


def test_killing_the_router_stops_the_arm_and_the_runtime_names_every_node(routercell):
    cell = routercell
    _start_moving(cell)
    st0 = cell.plan.truth["emulator"].state()
    before = _mark(cell)
    cell.net.router.kill()  # every session loses every other: no features, no twists, no health
    _settled_within(cell, REST_BOUND_S)
    _arm_side_stopped_it(cell, st0)
    names = [sp.name for sp in cell.plan.specs]
    assert cell.wait(lambda: set(cell.lost_nodes) >= set(names), 3.0), _texts(cell, before)
    for n in names:
        assert _new_cause(cell, before, rf"node {n} went away", 0.1), _texts(cell, before)


def test_cutting_the_arm_nodes_link_to_the_router_stops_the_arm_by_the_data_age(routercell):
    cell = routercell
    _start_moving(cell)
    st0 = cell.plan.truth["emulator"].state()
    before = _mark(cell)
    cell.net.link.cut()  # the arm node's host is cut off; the rest of the cell goes on
    _settled_within(cell, REST_BOUND_S)
    _arm_side_stopped_it(cell, st0)
    assert _new_cause(cell, before, r"node arm went away", 3.0), _texts(cell, before)
    assert cell.lost_nodes == ["arm"]
    time.sleep(0.5)
    assert _speed(cell) < 1e-4
    # the link back: the arm node's session reconnects, the runtime no longer counts it lost (a
    # Cell.run, servocell run, may start again) and an operator's ARM moves the arm again
    cell.net.link.restore()
    assert cell.wait(lambda: "arm" in cell.alive, 10.0), cell.events[-3:]
    assert cell.lost_nodes == [] and any("node arm is back" in e for e in cell.events), cell.events[-3:]
    _rearm_moves(cell)


def _recv_or_reset(sock) -> bytes:
    """What a socket reads: b"" once its connection is gone (reset or closed)."""
    sock.settimeout(2.0)
    try:
        return sock.recv(16)
    except ConnectionResetError:
        return b""


def test_the_tcp_link_relays_stalls_and_cuts():
    srv = socket.create_server(("127.0.0.1", 0))
    link = TcpLink(srv.getsockname()[:2])
    try:
        c = socket.create_connection((link.host, link.port), timeout=2.0)
        s, _ = srv.accept()
        s.settimeout(2.0)
        c.sendall(b"ping")
        assert s.recv(16) == b"ping"
        link.stall()  # nothing relayed, nothing closed
        c.sendall(b"lost?")
        s.settimeout(0.4)
        with pytest.raises(socket.timeout):
            s.recv(16)
        link.restore()  # what waited in the buffers goes through
        s.settimeout(2.0)
        assert s.recv(16) == b"lost?"
        link.cut()  # both sides reset
        assert _recv_or_reset(c) == b""
        c2 = socket.create_connection((link.host, link.port), timeout=1.0)  # refused until restore()
        assert _recv_or_reset(c2) == b""
    finally:
        link.close()
        srv.close()


# --- the runtime itself killed or stopped (`servocell run` in a subprocess, its emulator outliving it) ----


def _emu_speed(emu) -> float:
    tw = np.array(emu.state()["tcp_twist"])
    return float(np.linalg.norm(tw[:3]) + np.linalg.norm(tw[3:]))


@pytest.fixture
def runtime(tmp_path):
    """`servocell run` of the default cell in a subprocess, running and its arm moving; its UR emulator
    goes with this test's process, not with the runtime (sim.processes.RuntimeProcess); its
    temporary folder is tmp_path/tmp."""
    (tmp_path / "tmp").mkdir()
    rp = RuntimeProcess(["--duration", "60", "--no-exit-on-convergence", "--base-port", str(_port()),
                         "--report", str(tmp_path / "report.json")], tmp_path / "tmp")
    try:
        rp.wait_running(60.0)
        assert wait_until(lambda: _emu_speed(rp.emulator) > 0.01, 20.0, 0.002), rp.output[-2000:]
        yield rp
    finally:
        rp.close()


def test_killing_the_runtime_stops_the_arm_every_node_exits_saying_why_and_the_next_start_cleans_up(runtime):
    rp, emu = runtime, runtime.emulator
    st0 = emu.state()
    t_kill = time.monotonic_ns()
    os.kill(rp.proc.pid, signal.SIGKILL)
    assert wait_until(lambda: _emu_speed(emu) < 1e-4, REST_BOUND_S, 0.004), emu.state()["events"][-4:]
    assert rp.proc.wait(5.0) == -signal.SIGKILL  # reaped, as its shell would (a zombie's pid is in use)
    # each node's orphan watch (0.1 s) stops it in order: the arm node's driver stops the arm (the
    # emulator's last command a stop after the last motion, sent after the kill), not the watchdog
    assert wait_until(lambda: not [p for p in rp.nodes() if alive(p)], 10.0), [cmdline(p) for p in rp.nodes()]
    st = emu.state()
    assert st["stop_cmd_ns"] > max(st["last_motion_cmd_ns"], t_kill), st["events"][-4:]
    assert st["watchdog_trips"] == st0["watchdog_trips"], st["events"][-4:]
    for name in rp.endpoints:
        assert re.search(rf"node {name}: the runtime \(pid {rp.proc.pid}\) is gone: stopping", rp.output), \
            rp.output[-3000:]
    assert _emu_speed(emu) < 1e-4
    # the nodes left nothing; the killed runtime its run directories (pid in the name), which the next
    # start removes (drivers.files.run_directory: what its keys, laser firmware and beam link call)
    left = sorted(p.name for p in rp.tmpdir.iterdir())
    assert left and all(re.fullmatch(rf"servocell-[a-z-]+-{rp.proc.pid}-\S+", n) for n in left), left
    for name in left:
        remove_stale_run_directories(name.split(f"{rp.proc.pid}-")[0], str(rp.tmpdir))
    assert not list(rp.tmpdir.iterdir())


def test_a_sigstopped_runtime_the_operator_stops_the_arm_node_and_sigcont_ends_the_run(runtime, tmp_path):
    rp, emu = runtime, runtime.emulator
    t_stop = time.monotonic_ns()
    os.kill(rp.proc.pid, signal.SIGSTOP)  # the runtime is not on the command path: the cell goes on
    assert wait_until(lambda: emu.state()["last_motion_cmd_ns"] > t_stop + 300_000_000, 3.0), emu.state()
    # the operator's STOP straight to the arm node (its endpoint, printed by servocell run)
    r = rp.operator("stop", rp.endpoints["arm"])
    assert r.returncode == 0, r.stderr
    assert wait_until(lambda: _emu_speed(emu) < 1e-4, REST_BOUND_S, 0.004), emu.state()["events"][-4:]
    # suspended longer than the runtime's own stall bound (a quick operator on a quiet machine took
    # under 2 s: the runtime then saw no gap of its own)
    time.sleep(max(0.5, RUNTIME_STALL_S + 0.5 - (time.monotonic_ns() - t_stop) * 1e-9))
    assert _emu_speed(emu) < 1e-4, "the arm moved again after the operator's stop"
    t_cont = time.monotonic_ns()
    os.kill(rp.proc.pid, signal.SIGCONT)  # the runtime sees its own gap: the cell stopped, the run ends
    states = []
    with contextlib.suppress(ConnectionError, OSError):  # until the runtime closes its emulator
        while rp.proc.poll() is None:
            states.append(emu.state())
            time.sleep(0.01)
    assert rp.proc.wait(30.0) == 0, rp.output[-3000:]
    assert "the runtime itself was suspended" in rp.output, rp.output[-3000:]
    assert states and all(st["last_motion_cmd_ns"] < t_cont for st in states), states[-1]["events"][-4:]
    assert max(np.linalg.norm(st["tcp_twist"]) for st in states) < 1e-4
    rep = json.loads((tmp_path / "report.json").read_text())
    assert rep["nodes"]["arm"]["operator"] == "stopped", rep["nodes"]["arm"]  # a new run (ARM) to move
    assert any("operator command line" in e["reason"] for e in rep["stop_events"]), rep["stop_events"][-4:]
    assert any("runtime itself was suspended" in e for e in rep["events"]), rep["events"]
    assert not list(rp.tmpdir.iterdir())  # a run that ends removes its keys, firmware and link
