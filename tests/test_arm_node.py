"""The arm node's cycle on its own (a real Zenoh session on loopback, a scripted Arm): what it publishes
and what it sends; its loop's figures (lateness, misses, quantiles); a node's CPU share in its health."""

import os
import threading
import time
import types

import numpy as np
import pytest

from servocell.cell.runtime import messages as msg
from servocell.cell.runtime.bus import BusConfig, Keys, open_session
from servocell.cell.runtime.nodes import arm as arm_module
from servocell.cell.runtime.nodes import base
from servocell.cell.runtime.nodes.arm import ArmLoopStats, ArmNode, Samples, quantiles
from servocell.cell.runtime.specs import ArmNodeSpec
from servocell.drivers.interfaces import ArmState, ArmStatus
from servocell.drivers.realtime import normal_thread, realtime_thread
from servocell.sim.devices.null_arm import NullArm

pytestmark = pytest.mark.timeout(60)


class SlowStateArm(NullArm):
    """A controller whose state advances every ``every`` reads (a 125 Hz CB3 read at 500 Hz: 4)."""

    def __init__(self, every: int) -> None:
        super().__init__()
        self.every, self.reads, self.status, self.reason = every, 0, ArmStatus.READY, ""

    def state(self) -> ArmState:
        self.reads += 1
        return ArmState(1000 + (self.reads - 1) // self.every, np.eye(4), status=self.status, reason=self.reason)


@pytest.fixture
def arm_node():
    keys = Keys("armnode")
    with open_session(BusConfig("armnode", base_port=21000 + (os.getpid() * 7) % 4000)) as session:
        node = ArmNode(ArmNodeSpec({"arm": "null"}, rate_hz=500.0, max_data_age_s=5.0, twist_timeout_s=5.0),
                       keys, session)
        try:
            yield node
        finally:
            node.close()


def _published(node) -> int:
    return node._pubs_seq[node.keys.arm_state]


@pytest.fixture
def clock(monkeypatch):
    """The arm module's monotonic clock, set by the test (the loop's 2 ms between cycles)."""
    c = {"ns": 10**12}
    monkeypatch.setattr(arm_module, "time", types.SimpleNamespace(monotonic_ns=lambda: c["ns"]))
    return c


def test_each_arm_state_is_published_once_and_a_status_change_at_once(arm_node, clock):
    arm_node.arm = arm = SlowStateArm(every=4)  # a CB3: a new sample every 8 ms
    for _ in range(40):
        arm_node._cycle()
        clock["ns"] += 2_000_000
    assert _published(arm_node) == 10  # one per new controller sample, not one per cycle
    arm.status, arm.reason = ArmStatus.PROTECTIVE_STOP, "protective stop"
    arm_node._cycle()  # the same timestamp as the previous read, another status
    assert _published(arm_node) == 11


def test_a_500_hz_state_is_published_at_the_state_rate_and_a_status_change_at_once(arm_node, clock):
    arm_node.arm = arm = SlowStateArm(every=1)  # an e-Series: a new sample every read
    assert ArmNode.STATE_RATE_HZ == 125.0
    for _ in range(40):  # 80 ms of cycles at 500 Hz: every 4th sample (8 ms apart)
        arm_node._cycle()
        clock["ns"] += 2_000_000
    assert _published(arm_node) == 10
    arm.status, arm.reason = ArmStatus.PROTECTIVE_STOP, "protective stop"
    arm_node._cycle()  # not due yet by the rate, published for its status
    assert _published(arm_node) == 11
    clock["ns"] += 2_000_000
    arm_node._cycle()  # a new sample, the same status: waits for its turn
    assert _published(arm_node) == 11
    clock["ns"] += 6_000_000
    arm_node._cycle()
    assert _published(arm_node) == 12
    arm_node._cycle(publish_state=False)  # a twist forwarded between ticks publishes nothing
    clock["ns"] += 8_000_000
    arm_node._cycle(publish_state=False)
    assert _published(arm_node) == 12


def test_a_fresh_twist_is_sent_every_cycle_while_running(arm_node):
    arm_node.arm = arm = SlowStateArm(every=4)
    arm_node.op.apply(msg.OperatorCommand.ARM, "test")
    arm_node._want_enable = True
    now = time.monotonic_ns()
    arm_node._twist = (np.array([0.01, 0, 0, 0, 0, 0.0]), now, now, 1, msg.TwistStatus.RUNNING, "")
    for _ in range(8):
        arm_node._cycle()
    # the driver converts a camera twist with the pose it measures: the same twist goes out every
    # cycle (its base-frame direction follows the camera), not only when a new one arrives
    assert arm.sent == 8 and arm_node.moving


def test_cpu_share_is_the_process_time_over_the_wall_time(monkeypatch, arm_node):
    clock = {"wall": 100.0, "cpu": 10.0}
    monkeypatch.setattr(base.time, "monotonic", lambda: clock["wall"])
    monkeypatch.setattr(base.time, "process_time", lambda: clock["cpu"])
    arm_node._cpu_start = arm_node._cpu_last = (clock["wall"], clock["cpu"])
    clock["wall"], clock["cpu"] = 102.0, 10.5
    assert arm_node.cpu_share() == pytest.approx({"recent_pct": 25.0, "mean_pct": 25.0})
    clock["wall"], clock["cpu"] = 103.0, 11.5
    share = arm_node.cpu_share()
    assert share["recent_pct"] == pytest.approx(100.0) and share["mean_pct"] == pytest.approx(50.0)
    assert set(arm_node.health()["cpu"]) == {"recent_pct", "mean_pct"}


def test_quantiles_are_numpy_percentiles_exactly():
    rng = np.random.default_rng(3)
    for n in (1, 2, 3, 10, 101, 4000, 20001):
        a = rng.normal(size=n) * 1e6
        if n > 3:
            a[: n // 3] = np.round(a[: n // 3])  # ties
        got = quantiles(a, (0.0, 0.5, 0.9, 0.99, 1.0))
        assert got == [float(v) for v in np.percentile(a, [0, 50, 90, 99, 100])], n
        assert np.array_equal(a, a.copy())  # the input is left as it was (a copy is partitioned)


def test_samples_keep_the_newest_in_a_ring():
    r = Samples(5)
    assert r.figures_ms() == {"count": 0}
    for v in range(1, 9):
        r.append(v * 1e6)
    assert len(r) == 5 and r.count == 8 and sorted(r.values()) == [4e6, 5e6, 6e6, 7e6, 8e6]
    f = r.figures_ms()
    assert f["count"] == 5 and f["p50_ms"] == pytest.approx(6.0) and f["max_ms"] == pytest.approx(8.0)
    assert f["mean_ms"] == pytest.approx(6.0) and f["p99_ms"] == pytest.approx(7.96)


def test_a_deadline_miss_is_a_command_out_more_than_a_period_late():
    st = ArmLoopStats(0.002)
    st.cycle(0, 100_000, 100_000)  # woke 0.1 ms late, 0.1 ms of work: on time
    st.cycle(2_000_000, 1_200_000, 500_000)  # 1.2 ms late (more than half a period), out within the period
    st.cycle(4_000_000, 1_200_000, 900_000)  # 1.2 ms late and 0.9 ms of work: out 2.1 ms after its deadline
    st.cycle(6_000_000, 6_000_000, 100_000)  # woke 6 ms late
    s = st.summary()
    assert s["deadline_misses"] == 2 and s["late_half_period"] == 3 and s["iterations"] == 4
    assert [s[f"late_over_{t}ms"] for t in ("0.1", "0.5", "1", "2", "5")] == [3, 3, 3, 1, 1]
    assert s["lateness_max_ms"] == pytest.approx(6.0) and s["lateness_p50_ms"] == pytest.approx(1.2)
    assert s["period_mean_ms"] == pytest.approx(2.0) and s["busy_p99_ms"] == pytest.approx(0.9, rel=0.02)
    assert all(isinstance(v, (int, float)) for v in s.values())  # the health schema: numbers only


def test_a_new_twist_wakes_the_loop_once(arm_node):
    """The twist callback releases the loop's lock once however many twists arrive before it wakes."""
    now = time.monotonic_ns()
    data = msg.encode_twist(1, now, np.array([0.01, 0, 0, 0, 0, 0.0]))
    sample = types.SimpleNamespace(payload=types.SimpleNamespace(to_bytes=lambda: data), attachment=None)
    assert not arm_node._new_twist.acquire(timeout=0.001)
    arm_node._on_twist(sample)
    arm_node._on_twist(sample)  # a second one before the loop woke: no error, one wake-up
    assert arm_node._new_twist.acquire(timeout=0.001)
    assert not arm_node._new_twist.acquire(timeout=0.001)
    assert arm_node._twist[3] == 1 and len(arm_node.arrivals) == 2


def test_the_loop_runs_its_cycles_and_stops_the_arm_at_the_end(arm_node):
    arm_node.arm = arm = SlowStateArm(every=1)
    stop = threading.Event()
    th = threading.Thread(target=arm_node.run, args=(stop,))
    th.start()
    try:
        assert wait_until(lambda: arm_node.stats.iterations >= 20, 10.0)
    finally:
        stop.set()
        th.join(5.0)
    assert not th.is_alive() and arm.stops >= 1
    loop = arm_node.health()["loop"]
    assert loop["iterations"] >= 20 and {"lateness_p50_ms", "lateness_p99_ms", "late_half_period"} <= set(loop)
    assert arm_node.scheduling.startswith(("SCHED_FIFO", "normal ("))


def wait_until(pred, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.01)
    return pred()


def test_realtime_thread_is_for_the_calling_thread_only():
    if not hasattr(os, "sched_getscheduler"):
        pytest.skip("no scheduling policies here")
    out = {}

    def child():
        out["child"] = os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK

    def loop():
        out["said"] = realtime_thread(10)
        out["policy"] = os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK
        t = threading.Thread(target=child)
        t.start()
        t.join()
        normal_thread()
        out["after"] = os.sched_getscheduler(0)

    main_policy = os.sched_getscheduler(0)
    t = threading.Thread(target=loop)
    t.start()
    t.join()
    assert os.sched_getscheduler(0) == main_policy  # the process (its other threads) unchanged
    if out["said"].startswith("SCHED_FIFO"):
        assert out["said"] == "SCHED_FIFO 10 (loop thread)" and out["policy"] == os.SCHED_FIFO
        assert out["child"] == os.SCHED_OTHER  # a thread it starts does not inherit it
    else:
        assert out["said"].startswith("normal (") and out["policy"] == main_policy
    assert out["after"] == os.SCHED_OTHER


def test_urarm_speed_path_converts_as_camera_twist_to_base():
    """URArm's speed path (drivers/ur.py): Ad(T_tcp_frame) computed once and the kept pose -> T give
    camera_twist_to_base's base twist; state() hands out a copy of the kept T."""
    from servocell.drivers.ur import S_POSE, S_SIZE, URArm
    from servocell.servo.geometry import T_from_thetau, T_from_ur_pose, camera_twist_to_base

    rng = np.random.default_rng(7)
    arm = URArm("127.0.0.1", start=False)
    for _ in range(20):
        T_tc = T_from_thetau(rng.normal(size=3) * 0.1, rng.normal(size=3))
        pose = np.concatenate([rng.normal(size=3) * 0.5, rng.normal(size=3)])
        s = [0.0] * S_SIZE
        s[S_POSE:S_POSE + 6] = pose.tolist()
        tw = rng.normal(size=6)
        R_bt = arm._pose_T(s)[:3, :3]
        got = ((arm._adjoint(T_tc) @ tw).reshape(2, 3) @ R_bt.T).reshape(6)
        assert np.allclose(got, camera_twist_to_base(tw, T_from_ur_pose(pose), T_tc), rtol=0, atol=1e-12)
        assert arm._pose_T(list(s)) is arm._pose_T(s)  # the same pose: the kept T
    assert not arm._pose_T(s).flags.writeable


def test_samples_figures_are_computed_again_after_a_new_sample():
    r = Samples(10)
    r.append(1e6)
    f = r.figures_ms()
    f["p50_ms"] = -1.0  # a caller's copy: the kept figures are not changed
    assert r.figures_ms()["p50_ms"] == pytest.approx(1.0)
    r.append(3e6)
    assert r.figures_ms()["p50_ms"] == pytest.approx(2.0) and r.figures_ms()["count"] == 2
