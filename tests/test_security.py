"""Only the cell's own nodes command its arm: mutual TLS with the cell's CA, an access-control list by
role (deny by default), and stamps that cannot be forged into power.

The full default cell (secure by default, ephemeral keys) against the UR emulator: sessions without
the cell's certificate do not open; a monitor identity reads but its twists, ARMs and laser commands
are not delivered (the arm does not move); a compromised node's identity cannot ARM (an event says
so); an operator identity can. In-process servo + arm nodes: future, extreme and cross-host stamps."""

import contextlib
import os
import stat
import threading
import time

import numpy as np
import pytest
from _util import wait_until  # noqa: E402
import zenoh

from servocell.cell.config import DEFAULT_CONFIG, ConfigError, config_from_dict, load_config
from servocell.cell.runtime import messages as msg
from servocell.cell.runtime.bus import BusConfig, Keys, command_publisher, open_session
from servocell.cell.runtime.nodes.run import InProcessNode
from servocell.cell.runtime.plan import plan_cell
from servocell.cell.runtime.security import (CellKeys, SecurityError, access_control, ephemeral_keys, init_keys,
                                             role_of)
from servocell.cell.runtime.specs import ArmNodeSpec
from servocell.cell.runtime.supervisor import Cell

pytestmark = pytest.mark.timeout(120)

_PORT = [23000 + (os.getpid() * 31) % 6000]


def _port() -> int:
    _PORT[0] += 12
    return _PORT[0]


_wait = wait_until


# --- keys ----------------------------------------------------------------------------------------


def test_keys_are_private_of_one_cell_and_name_their_roles(tmp_path):
    d = tmp_path / "keys"
    keys = init_keys(d, "lab1", ["runtime", "servo", "operator"], hosts=["192.168.1.20", "robot-pc"])
    assert stat.S_IMODE(d.stat().st_mode) == 0o700
    for name in ("ca.key", "servo.key", "operator.key"):
        assert stat.S_IMODE((d / name).stat().st_mode) == 0o600, name
    assert keys.identities() == ["operator", "runtime", "servo"]
    from cryptography import x509

    cert = x509.load_pem_x509_certificate((d / "servo.pem").read_bytes())
    assert cert.subject.rfc4514_string() == "CN=servo"
    sans = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "robot-pc" in sans.get_values_for_type(x509.DNSName)
    with pytest.raises(SecurityError, match="not of cell 'lab2'"):
        CellKeys.load(d, "lab2")
    with pytest.raises(SecurityError, match="already holds"):
        init_keys(d, "lab1", [])
    with pytest.raises(SecurityError, match="no certificate for identity 'arm'"):
        keys.identity("arm")
    os.chmod(d / "servo.key", 0o644)
    with pytest.raises(SecurityError, match="must be 0600"):
        keys.identity("servo")
    os.chmod(d, 0o755)
    with pytest.raises(SecurityError, match="chmod 700"):
        CellKeys.load(d, "lab1")
    with pytest.raises(ValueError, match="no role 'intruder'"):
        role_of("intruder")


def test_ephemeral_keys_of_a_killed_run_are_removed_at_the_next_start(tmp_path):
    dead = tmp_path / "servocell-keys-sim-999999999-abc"  # no such pid
    dead.mkdir()
    keys = ephemeral_keys("sim", ["runtime"], root=str(tmp_path))
    assert not dead.exists() and keys.directory.exists()


def test_the_acl_lets_each_role_put_only_on_its_keys():
    acl = access_control("c", ["runtime", "servo", "arm", "camera_cam0", "tracker", "laser", "operator", "monitor"])
    assert acl["default_permission"] == "deny"
    puts = {r["id"].rsplit("_put", 1)[0]: r["key_exprs"] for r in acl["rules"] if r["id"].endswith("_put")}
    assert "servocell/c/arm/cmd" in puts["servo"]
    assert all("servocell/c/arm/cmd" not in v for k, v in puts.items() if k != "servo")
    assert puts["monitor"] == ["servocell/c/health/monitor"]
    assert [k for k, v in puts.items() if "servocell/c/laser/cmd" in v] == ["operator"]
    assert sorted(k for k, v in puts.items() if any("/operator/" in e for e in v)) == ["arm", "operator", "runtime", "servo"]
    assert puts["servo"][puts["servo"].index("servocell/c/operator/servo")]  # its own operator key only
    assert not any(e.endswith("/operator/*") or e.endswith("/**") for v in puts.values() for e in v)


# --- configuration -----------------------------------------------------------------------------


def _cfg(**zenoh_keys):
    base = load_config(DEFAULT_CONFIG).model_dump(exclude_none=True, exclude={"source"})
    base["zenoh"].update(zenoh_keys)
    return config_from_dict(base, str(DEFAULT_CONFIG))


def test_an_endpoint_off_loopback_needs_mtls_and_keys():
    with pytest.raises(ConfigError, match="anyone on that network"):
        _cfg(security="none", host="0.0.0.0")
    with pytest.raises(ConfigError, match="anyone on that network"):
        _cfg(security="none", mode="client", connect=["tcp/192.168.1.20:7447"])
    with pytest.raises(ConfigError, match="needs its keys"):
        _cfg(host="192.168.1.20")
    with pytest.raises(ConfigError, match="every endpoint is tls/"):
        _cfg(mode="client", connect=["tcp/192.168.1.20:7447"], keys="keys")
    assert _cfg().zenoh.security == "mtls"  # the default cell: secure, ephemeral keys
    assert _cfg(mode="client", connect=["tls/192.168.1.20:7447"], keys="keys").zenoh.keys == "keys"


# --- the secure default cell, at the UR emulator -------------------------------------------------


def _emu_speed(cell) -> float:
    tw = np.array(cell.plan.truth["emulator"].state()["tcp_twist"])
    return float(np.linalg.norm(tw[:3]) + np.linalg.norm(tw[3:]))


def _moved_mm(cell, action, settle_s=1.0) -> float:
    p0 = np.array(cell.plan.truth["emulator"].state()["T_base_tcp"])[:3, 3]
    action()
    time.sleep(settle_s)
    p1 = np.array(cell.plan.truth["emulator"].state()["T_base_tcp"])[:3, 3]
    return float(np.linalg.norm(p1 - p0) * 1e3)


def test_only_the_cells_identities_command_it():
    cell = Cell(plan_cell(_cfg(), base_port=_port()))
    try:
        cell.start()
        assert cell.plan.bus.tls is not None and cell.plan.bus.endpoint(0).startswith("tls/")
        keys = Keys("sim")
        ep = cell.plan.bus.endpoint(0)
        # 1. no certificate, or a certificate of another cell's CA: no session
        with pytest.raises(zenoh.ZError):
            zenoh.open(BusConfig(cell="sim", mode="client", connect=[ep]).zenoh_config())
        other = ephemeral_keys("sim", ["operator"])
        try:
            with pytest.raises(zenoh.ZError):
                zenoh.open(BusConfig(cell="sim", mode="client", connect=[ep],
                                     tls=other.identity("operator")).zenoh_config())
        finally:
            import shutil

            shutil.rmtree(other.directory, ignore_errors=True)
        # plain TCP to a TLS endpoint: no session either
        with pytest.raises(zenoh.ZError):
            zenoh.open(BusConfig(cell="sim", mode="client", connect=["tcp/" + ep.split("/", 1)[1]]).zenoh_config())

        # 2. a monitor reads the cell, and nothing it puts is delivered
        with open_session(cell.join_config("monitor")) as mon:
            states, wire = [], {}
            mon.declare_subscriber(keys.arm_state, lambda s: states.append(s))
            # what a plain Zenoh client sees of every key: the encoding and the publish-time attachment
            mon.declare_subscriber(keys.all(), lambda s: wire.setdefault(str(s.key_expr), (
                str(s.encoding), None if s.attachment is None else len(s.attachment.to_bytes()))))
            twist = command_publisher(mon, keys.arm_cmd)
            op = command_publisher(mon, keys.operator_of("monitor"), realtime=True)
            laser = command_publisher(mon, keys.laser_cmd)
            time.sleep(0.5)
            assert _wait(lambda: len(states) > 5), "the monitor reads nothing"
            cell.operator(msg.OperatorCommand.PAUSE, "a command on the wire")
            assert _wait(lambda: {f"servocell/sim/{k}" for k in ("camera/cam0/frame", "camera/cam0/features", "arm/state",
                                  "arm/cmd", "health/arm", "health/servo", "operator/runtime")} <= set(wire)), sorted(wire)
            assert set(wire.values()) == {("application/octet-stream;servocell.v1", 8)}, wire

            def forge():
                op.put(msg.encode_operator(1, time.monotonic_ns(), msg.OperatorCommand.ARM, "forged"))
                laser.put(msg.encode_laser_cmd(1, time.monotonic_ns(), True))
                for i in range(50):
                    twist.put(msg.encode_twist(i + 1, time.monotonic_ns(), np.array([0.1, 0, 0, 0, 0, 0.0])))
                    time.sleep(0.01)
            assert _moved_mm(cell, forge) < 0.01
            arm = cell.node_health("arm")
            assert arm["operator"] == "idle" and arm["counters"].get("sent", 0) == 0, arm
            assert cell.node_health("laser").get("laser_status") != "on"
            assert not [o for o in cell.operator_log if o["source"] == "monitor"]  # never delivered

        # 3. a node's identity (say a compromised servo) may stop the cell but never arm it
        with open_session(cell.join_config("servo")) as sv:
            op = command_publisher(sv, keys.operator_of("servo"), realtime=True)
            time.sleep(0.5)
            assert _moved_mm(cell, lambda: op.put(msg.encode_operator(
                99, time.monotonic_ns(), msg.OperatorCommand.ARM, "forged by a node"))) < 0.01
        assert any("refused ARM from servo" in e for e in cell.events), cell.events
        assert cell.node_health("arm")["operator_refused"][-1][:2] == ["servo", "ARM"]

        # 4. the operator's identity: the arm moves (the path above was open, the ACL closed it)
        with open_session(cell.join_config("operator")) as o:
            op = command_publisher(o, keys.operator_of("operator"), realtime=True)
            time.sleep(0.5)
            op.put(msg.encode_operator(1, time.monotonic_ns(), msg.OperatorCommand.ARM, "the operator"))
            assert cell.wait(lambda: _emu_speed(cell) > 0.005, 15.0), cell.node_health("arm")
            # straight from the operator's session, or relayed by the runtime (an operator connected to
            # the runtime's endpoint only)
            assert cell.wait(lambda: cell.node_health("arm")["operator_source"] in ("operator", "runtime"), 2.0), \
                cell.node_health("arm")
        rep = cell.report(1.0)
        assert rep["security"]["transport"].startswith("mTLS")
        assert {"source": "operator", "command": "ARM"}.items() <= rep["operator_commands"][-1].items()
    finally:
        cell.close()
    assert not cell.cell_keys.directory.exists()  # the ephemeral keys are gone with the cell


# --- stamps ---------------------------------------------------------------------------------------


@contextlib.contextmanager
def _lone_arm_node(cell: str, max_age_s: float):
    """An arm node (NullArm) on an unauthenticated loopback bus, and a session that feeds it by hand as
    a forger would: yields (its health, the arm/cmd publisher, an operator publisher)."""
    bus = BusConfig(cell=cell, base_port=_port())
    node = InProcessNode(ArmNodeSpec({"arm": "null"}, rate_hz=125.0, max_data_age_s=max_age_s,
                                     twist_timeout_s=max_age_s * 0.75), bus.for_node(1, 2))
    keys = Keys(cell)
    health = {}
    with open_session(bus.for_node(0, 2)) as s:
        s.declare_subscriber(keys.health("arm"), lambda smp: health.update(msg.decode(smp.payload.to_bytes()).body.info))
        cmd = command_publisher(s, keys.arm_cmd)
        op = command_publisher(s, keys.operator_of("operator"), realtime=True)
        node.start()
        try:
            assert node.ready.wait(10)
            time.sleep(0.4)
            yield health, cmd, op
        finally:
            node.stop()


def test_future_and_extreme_stamps_are_refused_and_a_stop_at_the_end_of_time_does_not_outlive_arm():
    with _lone_arm_node("st", 0.08) as (health, cmd, op):
        now = time.monotonic_ns
        op.put(msg.encode_operator(1, now(), msg.OperatorCommand.STOP, "forged end of time"))
        op.put(msg.encode_operator(2, 2**63 - 1, msg.OperatorCommand.STOP, "forged end of time"))
        assert _wait(lambda: health.get("operator") == "stopped")
        op.put(msg.encode_operator(3, now(), msg.OperatorCommand.ARM, "operator"))
        assert _wait(lambda: health.get("operator") == "running"), health  # the STOP's stamp ordered nothing
        assert health["counters"].get("future_stamp", 0) >= 1  # ... and was refused as from the future
        v = np.array([0.05, 0, 0, 0, 0, 0.0])
        for stamp in (2**62, 2**63 - 1, now() + 2_000_000_000, now() + 20_000_000):
            cmd.put(msg.encode_twist(7, stamp, v))
        assert _wait(lambda: health.get("counters", {}).get("future_stamp", 0) >= 5), health
        time.sleep(0.2)
        assert health["counters"].get("sent", 0) == 0, health  # none of them moved the arm
        for i in range(10):  # a real twist still goes through (nothing froze the newest-twist slot)
            cmd.put(msg.encode_twist(100 + i, now(), v))
            time.sleep(0.01)
        assert _wait(lambda: health.get("counters", {}).get("sent", 0) > 0), health


def test_stop_and_arm_clear_the_newest_twist():
    with _lone_arm_node("sc", 5.0) as (health, cmd, op):
        cmd.put(msg.encode_twist(1, time.monotonic_ns(), np.array([0.05, 0, 0, 0, 0, 0.0])))  # before the ARM
        time.sleep(0.1)
        op.put(msg.encode_operator(1, time.monotonic_ns(), msg.OperatorCommand.ARM, "operator"))
        assert _wait(lambda: health.get("operator") == "running")
        time.sleep(0.3)
        # a twist that arrived before the ARM (within its 5 s age) is not one of this run's
        assert health["counters"].get("sent", 0) == 0 and not health["moving"], health


# --- across hosts: two sessions through a router, one with an offset clock ------------------------


def test_through_a_secure_router_a_clock_of_another_host_moves_nothing(tmp_path):
    """The layout of a cell over two hosts on loopback: a router with the cell's mTLS and ACL
    (servocell keys router-config), the arm node as a client, a servo-core session whose clock is
    offset by +-1 s. Its twists are refused (future) or stale; with the arm's own clock they go."""
    from servocell.cell.cli import main as cli_main
    from servocell.cell.runtime.security import router_config

    d = tmp_path / "keys"
    assert cli_main(["keys", "init", str(d), "--cell", "two"]) == 0
    keys = CellKeys.load(d, "two")
    ep = f"tls/127.0.0.1:{_port()}"
    out = tmp_path / "router.json5"
    assert cli_main(["keys", "router-config", str(d), "--cell", "two", "--listen", ep, "--out", str(out)]) == 0
    router = zenoh.open(zenoh.Config.from_json5(out.read_text()))
    assert router_config(keys, [ep])["access_control"]["default_permission"] == "deny"
    k = Keys("two")
    health = {}
    client = lambda ident: BusConfig(cell="two", mode="client", connect=[ep], tls=keys.identity(ident))  # noqa: E731
    node = InProcessNode(ArmNodeSpec({"arm": "null"}, rate_hz=125.0, max_data_age_s=0.08, twist_timeout_s=0.06),
                         client("arm"))
    try:
        node.start()
        assert node.ready.wait(10)
        with open_session(client("operator")) as o, open_session(client("servo")) as sv, \
                open_session(client("monitor")) as mon:
            mon.declare_subscriber(k.health("arm"), lambda smp: health.update(msg.decode(smp.payload.to_bytes()).body.info))
            op = command_publisher(o, k.operator_of("operator"), realtime=True)
            cmd = command_publisher(sv, k.arm_cmd)
            forged = command_publisher(mon, k.arm_cmd)
            time.sleep(0.6)
            op.put(msg.encode_operator(1, time.monotonic_ns(), msg.OperatorCommand.ARM, "operator"))
            assert _wait(lambda: health.get("operator") == "running", 5.0), health
            v = np.array([0.05, 0, 0, 0, 0, 0.0])

            def stream(offset_ns, pub=cmd, n=25):
                for i in range(n):
                    pub.put(msg.encode_twist(i + 1, time.monotonic_ns() + offset_ns, v))
                    time.sleep(0.008)
                time.sleep(0.3)
                return dict(health.get("counters", {}))

            c = stream(+1_000_000_000)  # the other host's clock 1 s ahead: refused as from the future
            assert c.get("future_stamp", 0) >= 20 and c.get("sent", 0) == 0, c
            c = stream(-1_000_000_000)  # 1 s behind: stale at once
            assert c.get("sent", 0) == 0 and "stale twist" in health["reason"], health
            c = stream(0, pub=forged)  # the monitor's: not delivered by the router (ACL)
            assert c.get("sent", 0) == 0 and c.get("received", 0) == health["counters"].get("received", 0)
            c = stream(0)  # the arm's own clock (one host): the twists go
            assert c.get("sent", 0) > 5, c
    finally:
        node.stop()
        router.close()
