"""The operator state every node keeps: stop always wins, commands apply in arrival order (a sender's
stamp is no authority), a repeat is never applied twice, and only arming identities arm."""

from servocell.cell.runtime import messages as msg
from servocell.cell.runtime.nodes.base import OperatorMode, OperatorState

ARM, STOP, PAUSE, RESUME = (msg.OperatorCommand.ARM, msg.OperatorCommand.STOP, msg.OperatorCommand.PAUSE,
                            msg.OperatorCommand.RESUME)
RUNNING, PAUSED, STOPPED = OperatorMode.RUNNING, OperatorMode.PAUSED, OperatorMode.STOPPED


def test_commands_apply_in_arrival_order_and_a_repeat_never_twice():
    op = OperatorState()
    assert op.apply(ARM, "", "runtime", 1, 100) is RUNNING
    assert op.apply(STOP, "node lost", "arm", 1, 200) is STOPPED
    assert op.apply(ARM, "", "runtime", 1, 100) is STOPPED  # the runtime repeating its ARM: seen already
    assert op.duplicates == 1
    assert op.apply(RESUME, "", "runtime", 2, 300) is STOPPED  # resume never undoes a stop
    assert op.apply(ARM, "", "operator", 7, 50) is RUNNING  # a new ARM re-arms, whatever its stamp
    assert op.source == "operator"


def test_a_stamp_is_no_authority_a_stop_stamped_at_the_end_of_time_does_not_outlive_the_next_arm():
    op = OperatorState()
    assert op.apply(STOP, "forged", "operator", 1, 2**63 - 1) is STOPPED
    assert op.apply(ARM, "", "operator", 2, 10) is RUNNING


def test_only_an_arming_identity_arms_or_resumes_every_identity_may_stop():
    op = OperatorState()
    for source in ("servo", "arm", "camera_cam0", "monitor", "anonymous", "someone"):
        assert op.apply(ARM, "forged", source, 1, 10) is OperatorMode.IDLE
    assert [r[0] for r in op.refused] == ["servo", "arm", "camera_cam0", "monitor", "anonymous", "someone"]
    assert op.apply(ARM, "", "runtime", 1, 10) is RUNNING
    assert op.apply(PAUSE, "", "operator_2", 1, 10) is PAUSED
    assert op.apply(RESUME, "", "servo", 2, 10) is PAUSED  # refused
    assert op.apply(RESUME, "", "operator_2", 2, 11) is RUNNING
    assert op.apply(STOP, "edges lost", "servo", 3, 12) is STOPPED


def test_the_mode_reads_as_its_value_in_health_and_text():
    import json

    op = OperatorState()
    assert op.mode is OperatorMode.IDLE
    op.apply(ARM, "", "runtime", 1, 10)
    assert json.loads(json.dumps({"operator": op.mode})) == {"operator": "running"} and f"cell {op.mode}" == "cell running"


def test_pause_resume_and_stop_wins_whatever_the_order():
    op = OperatorState()
    op.apply(ARM, "", "runtime", 1, 10)
    assert op.apply(PAUSE, "", "runtime", 2, 20) is PAUSED
    assert op.apply(RESUME, "", "runtime", 3, 30) is RUNNING
    assert op.apply(STOP, "", "runtime", 4, 5) is STOPPED  # even an old STOP stops
    assert op.apply(PAUSE, "", "runtime", 5, 40) is STOPPED
