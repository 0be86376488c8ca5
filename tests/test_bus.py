"""The bus (cell/runtime/bus.py) and the servo core / arm nodes in one process (threads), no hardware:
QoS and newest-wins, liveliness, a router relaying clients (deploy/zenoh-router.json5), the servo
core's zero twist on stale features, the arm node's staleness and operator rules."""

import os
import time

import numpy as np
import pytest
from _util import wait_until  # noqa: E402
import zenoh

from servocell.cell.runtime import messages as msg
from servocell.cell.runtime.bus import BusConfig, Keys, Latest, command_publisher, frame_publisher, open_session, put
from servocell.cell.runtime.nodes.run import InProcessNode
from servocell.cell.runtime.specs import ArmNodeSpec, ServoNodeSpec

pytestmark = pytest.mark.timeout(60)

_PORT = [12000 + (os.getpid() * 53) % 5000]


def _port():
    _PORT[0] += 10
    return _PORT[0]


_wait = wait_until


def test_latest_keeps_only_the_newest_and_liveliness_reports_a_closed_session():
    port = _port()
    a, b = BusConfig(base_port=port).for_node(0, 2), BusConfig(base_port=port).for_node(1, 2)
    with open_session(a) as sa:
        slot = Latest()
        sa.declare_subscriber("t/x", slot)
        events = []
        sa.liveliness().declare_subscriber("t/alive/*", lambda s: events.append(s.kind), history=True)
        with open_session(b) as sb:
            token = sb.liveliness().declare_token("t/alive/b")  # noqa: F841 - kept alive
            pub = command_publisher(sb, "t/x")
            assert _wait(lambda: events == [zenoh.SampleKind.PUT])
            time.sleep(0.2)
            for i in range(5):
                put(pub, bytes([i]))
            assert _wait(lambda: slot.received == 5)
            data, _ = slot.take(0.1)
            assert data == bytes([4]) and slot.overwritten == 4
            assert slot.take(0.01) is None
            assert len(slot.hops) == 5 and all(0 < h < 1e9 for h in slot.hops)
        assert _wait(lambda: zenoh.SampleKind.DELETE in events)


def test_a_frame_crosses_in_shared_memory_and_is_read_with_one_copy():
    """Zenoh copies a large payload into shared memory between sessions of one host (its transport
    optimisation: no SHM buffer needed on the publishing side); the subscriber then makes the one
    copy zenoh-python allows: a ZShm has no buffer protocol, so it cannot be read in place."""
    port = _port()
    a, b = BusConfig(base_port=port).for_node(0, 2), BusConfig(base_port=port).for_node(1, 2)
    frame = np.random.default_rng(0).integers(0, 256, 640 * 480, dtype=np.uint8).tobytes()
    shm = []
    with open_session(a) as sa, open_session(b) as sb:
        slot = Latest()
        sa.declare_subscriber("t/frame", slot)
        sa.declare_subscriber("t/frame", lambda smp: shm.append(smp.payload.as_shm()))
        pub = frame_publisher(sb, "t/frame")
        assert _wait(lambda: (put(pub, frame), time.sleep(0.02), slot.received)[2] >= 10, 10.0)
        data, _ = slot.take(0.1)
        # the first payload goes before the shared-memory pool is set up (measured: 599 of 600 in it)
        assert data == frame and slot.shared_memory >= slot.received - 2, (slot.shared_memory, slot.received)
        with pytest.raises(TypeError):
            memoryview(next(z for z in shm if z is not None))
        small = Latest()
        sa.declare_subscriber("t/small", small)
        spub = frame_publisher(sb, "t/small")
        assert _wait(lambda: (put(spub, b"x" * 100), small.received)[1] > 0, 5.0)
        assert small.shared_memory == 0  # under the 3 kB threshold: in the message itself


def test_router_config_relays_between_clients():
    port = _port()
    conf = zenoh.Config.from_file(os.path.join(os.path.dirname(__file__), "..", "deploy", "zenoh-router.json5"))
    conf.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{port}"]')
    router = zenoh.open(conf)
    try:
        cl = BusConfig(mode="client", connect=[f"tcp/127.0.0.1:{port}"])
        with open_session(cl) as s1, open_session(cl) as s2:
            got = []
            s1.declare_subscriber("r/x", lambda s: got.append(s.payload.to_bytes()))
            time.sleep(0.3)
            s2.put("r/x", b"hello")
            assert _wait(lambda: got == [b"hello"])
    finally:
        router.close()


def _board():
    rng = np.random.default_rng(0)
    X = np.c_[rng.uniform(-0.1, 0.1, (12, 2)), np.full(12, 0.6) + rng.uniform(0, 0.05, 12)]
    K = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])
    p = (X / X[:, 2:]) @ K.T
    return p[:, :2], K


def test_servo_and_arm_nodes_in_process_staleness_and_stop_wins():
    port = _port()
    desired, K = _board()
    cfg = BusConfig(cell="t", base_port=port)
    specs = [
        ServoNodeSpec(camera="cam0", desired=desired.tolist(), K_hat=K.tolist(), law={"z_star_hat": 0.6},
                      max_feature_age_s=0.05, rate_hz=60.0),
        ArmNodeSpec({"arm": "null"}, rate_hz=125.0, max_data_age_s=0.06, twist_timeout_s=0.05, watch=("servo",)),
    ]
    nodes = [InProcessNode(s, cfg.for_node(i + 1, 3)) for i, s in enumerate(specs)]
    keys = Keys("t")
    with open_session(cfg.for_node(0, 3)) as s:
        twists, health = [], {}
        s.declare_subscriber(keys.arm_cmd, lambda smp: twists.append(msg.decode(smp.payload.to_bytes()).body))
        s.declare_subscriber(keys.health("*"), lambda smp: health.__setitem__(
            *(lambda h: (h["node"], h))(msg.decode(smp.payload.to_bytes()).body.info)))
        feat = s.declare_publisher(keys.features("cam0"))
        op = command_publisher(s, keys.operator_of("operator"), realtime=True)
        try:
            for n in nodes:
                n.start()
            assert all(n.ready.wait(10) for n in nodes)
            time.sleep(0.5)
            pts = desired + np.array([5.0, -3.0])

            def send(stamp):
                feat.put(msg.encode_features(1, stamp, pts))

            # not armed: zero twist, saying why
            send(time.monotonic_ns())
            assert _wait(lambda: twists and "idle" in twists[-1].reason)
            op.put(msg.encode_operator(1, time.monotonic_ns(), msg.OperatorCommand.ARM))
            assert _wait(lambda: health.get("arm", {}).get("operator") == "running")
            # fresh features: a running twist reaches the arm
            for _ in range(10):
                send(time.monotonic_ns())
                time.sleep(0.016)
            assert any(t.status is msg.TwistStatus.RUNNING and np.linalg.norm(t.twist) > 0 for t in twists), (twists[-3:], health.get("servo"))
            assert _wait(lambda: health["arm"].get("counters", {}).get("sent", 0) > 0)
            # stale features (captured 200 ms ago): zero twist and the reason
            twists.clear()
            send(time.monotonic_ns() - 200_000_000)
            assert _wait(lambda: twists and twists[-1].status is msg.TwistStatus.STOPPED
                         and "stale features" in twists[-1].reason)
            # nothing more: the arm node stops on its own
            assert _wait(lambda: not health["arm"].get("moving") and health["arm"]["stop_events"])
            # malformed features and commands: counted, survived
            for key in (keys.features("cam0"), keys.arm_cmd, keys.operator_of("operator")):
                s.put(key, b"garbage")
            assert _wait(lambda: health["servo"]["counters"].get("malformed", 0) >= 2
                         and health["arm"]["counters"].get("malformed", 0) >= 2)
            # stop wins over a later resume
            op.put(msg.encode_operator(2, time.monotonic_ns(), msg.OperatorCommand.STOP, "test"))
            op.put(msg.encode_operator(3, time.monotonic_ns(), msg.OperatorCommand.RESUME))
            time.sleep(0.3)
            assert health["arm"]["operator"] == "stopped" and health["servo"]["operator"] == "stopped"
            assert all(n.error is None and n.thread.is_alive() for n in nodes)
        finally:
            for n in nodes:
                n.stop()
    assert not any(n.thread.is_alive() for n in nodes)
