"""The arm node's cycle on its own (a real Zenoh session on loopback, a scripted Arm): what it publishes
and what it sends; a node's CPU share in its health."""

import os
import time

import numpy as np
import pytest

from servocell.cell.runtime import messages as msg
from servocell.cell.runtime.bus import BusConfig, Keys, open_session
from servocell.cell.runtime.nodes import base
from servocell.cell.runtime.nodes.arm import ArmNode
from servocell.cell.runtime.specs import ArmNodeSpec
from servocell.drivers.interfaces import ArmState, ArmStatus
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


def test_each_arm_state_is_published_once_and_a_status_change_at_once(arm_node):
    arm_node.arm = arm = SlowStateArm(every=4)
    for _ in range(40):
        arm_node._cycle()
    assert _published(arm_node) == 10  # one per new controller sample, not one per cycle
    arm.status, arm.reason = ArmStatus.PROTECTIVE_STOP, "protective stop"
    arm_node._cycle()  # the same timestamp as the previous read, another status
    assert _published(arm_node) == 11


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
