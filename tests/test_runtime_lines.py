"""The lines task ([AEH01]) in the whole simulated cell over Zenoh: the lines tracker and the line
law as node processes, the laser switched on by the laser node through the real serial driver when
the cell is armed (the synthetic camera draws the spot only while the firmware's beam is on), off at
the stop; plan errors for a lines task that cannot run."""

import json
import os
import time

import numpy as np
import pytest

from servocell.cell.runtime import messages as msg
from servocell.cell.config import ConfigError, config_from_dict, load_config
from servocell.cell.runtime.supervisor import Cell
from servocell.cell.runtime.plan import plan_cell
from servocell.cell.runtime.specs import LaserNodeSpec, ServoNodeSpec
from _util import run_summary  # noqa: E402

pytestmark = pytest.mark.timeout(150)

LINES_CONFIG = os.path.join(os.path.dirname(__file__), "..", "deploy", "sim-lines.toml")
_PORT = [29000 + (os.getpid() * 53) % 6000]


def _port() -> int:
    _PORT[0] += 10
    return _PORT[0]


def _cfg(**sections):
    base = load_config(LINES_CONFIG).model_dump(exclude_none=True, exclude={"source"})
    for k, v in sections.items():
        base.setdefault(k, {}).update(v)
    return config_from_dict(base, os.path.abspath(LINES_CONFIG))


def test_lines_cell_converges_with_the_laser_switched_by_the_cell(tmp_path):
    # unauthenticated (security = "none"), so that the runtime's session may put malformed lines: what
    # the servo core does with them (in a secure cell only the tracker may put on that key)
    cell = Cell(plan_cell(_cfg(zenoh={"security": "none"}), base_port=_port()), record=str(tmp_path / "lines.mcap"))
    fw = cell.plan.truth["laser_firmware"]
    try:
        cell.start()
        assert cell.wait(lambda: cell.node_health("tracker").get("counters", {}).get("received", 0) > 15, 20.0)
        # not armed yet: the beam is off, so no frame shows the spot
        assert not fw.is_on
        assert cell.node_health("tracker")["counters"].get("spots", 0) == 0
        k = cell.keys
        good = msg.encode_lines(1, time.monotonic_ns(), np.zeros(2), np.zeros((3, 2)), np.zeros((3, 3)))
        for b in (b"", good[:-5], good[:2] + b"\x07" + good[3:], msg.encode_features(1, 2, np.zeros((3, 2)))):
            cell.session.put(k.lines("cam0"), b)
            time.sleep(0.1)  # newest-wins: one at a time, or the next overwrites it before it is read
        rep = cell.run(duration_s=60.0, exit_on_convergence=True)
        assert rep["converged"], run_summary(rep)
        f = rep["final"]
        assert rep["task"] == "lines" and f["phase"] == "depth", f
        assert f["translation_error_m"] < 0.005 and f["rotation_error_deg"] < 0.3, f
        assert abs(f["laser_error_px"]) < 0.5, f
        assert fw.switch_count >= 1 and "ON" in " ".join(fw.received).upper()
        assert cell.node_health("tracker")["counters"]["spots"] > 30
        assert rep["malformed"]["servo"] >= 3, rep["malformed"]
        # stopped: the laser node switches the beam off
        assert cell.wait(lambda: not fw.is_on, 3.0), "the beam stayed on after the stop"
    finally:
        cell.close()
    for name, p in cell.procs.items():
        assert not p.is_alive(), f"node {name} still running"
    # the recording replays into a fresh lines tracker and servo core: the same twists, frame by frame
    from servocell.cell.runtime.record import replay

    out = replay(str(tmp_path / "lines.mcap"), base_port=_port())  # frame by frame
    # every frame the cell servoed on is servoed on again (a few at the edges of the run excepted)
    assert out["running_twists"]["same_frame"] >= out["running_twists"]["recorded"] - 5, out
    assert out["frames_without_twist"] <= 5, out
    assert max(out["mean_abs_difference"]) < 1e-9, out


def test_a_lines_task_on_a_scene_without_a_trihedron_is_refused():
    cfg = _cfg(sim={"scenario": "pure_rotation"})
    with pytest.raises(ConfigError, match="sim.scenario.*no trihedron"):
        plan_cell(cfg)


def test_real_lines_cell_names_what_is_missing(tmp_path):
    cam = tmp_path / "cam.yaml"
    from servocell.drivers.camera_calibration import save_intrinsics
    from servocell.drivers.interfaces import CameraIntrinsics

    save_intrinsics(cam, CameraIntrinsics(800.0, 800.0, 320.0, 240.0, 640, 480))
    (tmp_path / "he.toml").write_text("[hand_eye]\ntranslation = [0, 0, 0.1]\nrotation_deg = [0, 0, 0]\n")
    (tmp_path / "taught.json").write_text(json.dumps({"u_star": np.eye(3).tolist(), "s_star": 3.0}))
    data = {"cell": {"name": "lab"}, "arm": {"host": "192.0.2.1", "hand_eye": "he.toml"},
            "camera": {"kind": "usb", "source": "/dev/video0", "intrinsics": "cam.yaml"},
            "laser": {"port": "/dev/ttyUSB0"}, "task": {"kind": "lines", "desired": "taught.json"}}
    with pytest.raises(ConfigError, match="h_bar_star, laser_k, start_junction_px, start_ends_px"):
        plan_cell(config_from_dict(data, str(tmp_path / "lab.toml")))
    (tmp_path / "taught.json").write_text(json.dumps({
        "u_star": np.eye(3).tolist(), "h_bar_star": np.eye(3).tolist(), "s_star": 3.0, "laser_k": -400.0,
        "start_junction_px": [320, 240], "start_ends_px": [[400, 240], [320, 100], [250, 300]]}))
    with pytest.raises(ConfigError, match="lines.laser_line"):
        plan_cell(config_from_dict(data, str(tmp_path / "lab.toml")))
    data["lines"] = {"laser_line": "missing.toml"}
    with pytest.raises(ConfigError, match="lines.laser_line.*no such calibration file"):
        plan_cell(config_from_dict(data, str(tmp_path / "lab.toml")))
    (tmp_path / "ll.toml").write_text("[laser_line]\nline = [0.6, -0.8, 28.5]\norigin_px = [0, 0]\ndirection = [0.8, 0.6]\n")
    data["lines"] = {"laser_line": "ll.toml"}
    good = json.loads((tmp_path / "taught.json").read_text())
    # every bad taught value is named at plan time, not a crash of a node later
    for change, match in (({"laser_k": None}, "laser_k"), ({"laser_k": "abc"}, "laser_k must be a number"),
                          ({"u_star": [[float("nan"), 0, 0], [0, 1, 0], [0, 0, 1]]}, "non-finite values in u_star"),
                          ({"h_bar_star": [[2, 0, 0], [0, 1, 0], [0, 0, 1]]}, "unit vectors"),
                          ({"start_junction_px": [900, 240]}, "outside the 640x480 image")):
        (tmp_path / "taught.json").write_text(json.dumps({**good, **change}))
        with pytest.raises(ConfigError, match=match):
            plan_cell(config_from_dict(data, str(tmp_path / "lab.toml")))
    (tmp_path / "taught.json").write_text(json.dumps(good))
    (tmp_path / "ll.toml").write_text("[laser_line]\nline = [1.0, 0.0, 5000.0]\norigin_px = [0, 0]\ndirection = [0, 1]\n")
    with pytest.raises(ConfigError, match="lines.laser_line.*does not cross the image"):
        plan_cell(config_from_dict(data, str(tmp_path / "lab.toml")))
    data["camera"]["intrinsics"] = "nope.yaml"
    with pytest.raises(ConfigError, match="camera.intrinsics"):
        plan_cell(config_from_dict(data, str(tmp_path / "lab.toml")))
    bad_emu = {**data, "camera": {"kind": "sim", "scenario": "pure_rotation", "emulator": "127.0.0.2:abc"}}
    with pytest.raises(ConfigError, match="control port must be a number"):
        config_from_dict(bad_emu, str(tmp_path / "lab.toml"))


def test_laser_node_follows_the_cell_and_retries_a_lost_off():
    from servocell.cell.runtime.bus import BusConfig, Keys, command_publisher, open_session
    from servocell.cell.runtime.nodes.run import InProcessNode
    from servocell.sim.laser_firmware import LaserFirmwareEmulator

    def wait(pred, timeout=3.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if pred():
                return True
            time.sleep(0.02)
        return False

    with LaserFirmwareEmulator() as fw:
        cfg = BusConfig(cell="lz", base_port=_port()).with_free_ports(2)
        node = InProcessNode(LaserNodeSpec(fw.link, on_while_running=True), cfg.for_node(1, 2))
        keys = Keys("lz")
        with open_session(cfg.for_node(0, 2)) as s:
            op = command_publisher(s, keys.operator_of("operator"), realtime=True)
            cmd = command_publisher(s, keys.laser_cmd)
            try:
                node.start()
                assert node.ready.wait(10)
                time.sleep(0.5)
                cmd.put(msg.encode_laser_cmd(1, time.monotonic_ns(), True))  # not running: refused
                time.sleep(0.5)
                assert not fw.is_on
                op.put(msg.encode_operator(1, time.monotonic_ns(), msg.OperatorCommand.ARM))
                assert wait(lambda: fw.is_on), "ARM did not switch the beam on"
                fw.go_silent()  # the OFF of the STOP is lost (no reply, nothing done)
                op.put(msg.encode_operator(2, time.monotonic_ns(), msg.OperatorCommand.STOP, "test"))
                time.sleep(0.8)
                assert fw.is_on  # the firmware really did not act
                fw.normal()
                assert wait(lambda: not fw.is_on), "the node did not retry the OFF"
            finally:
                node.stop()
        assert node.error is None, node.error


def test_lines_servo_latches_a_lost_track_until_the_next_arm():
    from servocell.cell.runtime.bus import BusConfig, Keys, command_publisher, data_publisher, open_session
    from servocell.cell.runtime.nodes.run import InProcessNode
    from servocell.cell.procedures.sim_teach import teach_lines_in_world
    from servocell.sim.scenario import build_world

    world = build_world("lines_laser_generic", auto_advance=False, record_history=False)
    taught = teach_lines_in_world(world, 3, use_laser=False)
    tr = taught.tracker.last
    spec = ServoNodeSpec(task="lines", camera="cam0", u_star=taught.u_star.tolist(), h_bar_star=taught.h_bar_star.tolist(),
                         s_star=None, laser_k=None, K=world.camera.K.tolist(), law={"use_laser": False},
                         max_feature_age_s=0.2, rate_hz=30.0)
    cfg = BusConfig(cell="ls", base_port=_port()).with_free_ports(2)
    node = InProcessNode(spec, cfg.for_node(1, 2))
    keys = Keys("ls")
    twists = []
    nan = np.full(9, np.nan)
    with open_session(cfg.for_node(0, 2)) as s:
        s.declare_subscriber(keys.arm_cmd, lambda smp: twists.append(msg.decode(smp.payload.to_bytes()).body))
        op = command_publisher(s, keys.operator_of("operator"), realtime=True)
        pub = data_publisher(s, keys.lines("cam0"))

        def send(status):
            n0 = len(twists)
            if status == 0:
                pub.put(msg.encode_lines(1, time.monotonic_ns(), tr.junction, tr.ends, tr.lines))
            else:
                pub.put(msg.encode_lines(1, time.monotonic_ns(), nan[:2], nan[:6], nan, status=2, reason="edge 0 lost"))
            end = time.monotonic() + 2.0
            while len(twists) == n0 and time.monotonic() < end:
                time.sleep(0.01)
            return twists[-1]

        try:
            node.start()
            assert node.ready.wait(10)
            time.sleep(0.5)
            op.put(msg.encode_operator(1, time.monotonic_ns(), msg.OperatorCommand.ARM))
            time.sleep(0.3)
            # at the goal the law runs (zero error: a RUNNING or CONVERGED status, never STOPPED)
            assert send(0).status is not msg.TwistStatus.STOPPED
            lost = send(2)
            assert lost.status is msg.TwistStatus.STOPPED and "lines lost" in lost.reason
            back = send(0)  # the edges are back, but the stop holds
            assert back.status is msg.TwistStatus.STOPPED and "re-arm" in back.reason
            op.put(msg.encode_operator(2, time.monotonic_ns(), msg.OperatorCommand.ARM))
            time.sleep(0.3)
            assert send(0).status is not msg.TwistStatus.STOPPED
        finally:
            node.stop()
    assert node.error is None, node.error
