"""The operator state every node keeps: stop always wins, and a repeated or delayed ARM issued
before a STOP can never undo it."""

from servocell.cell.runtime import messages as msg
from servocell.cell.runtime.nodes.base import OperatorMode, OperatorState

ARM, STOP, PAUSE, RESUME = (msg.OperatorCommand.ARM, msg.OperatorCommand.STOP, msg.OperatorCommand.PAUSE,
                            msg.OperatorCommand.RESUME)
RUNNING, PAUSED, STOPPED = OperatorMode.RUNNING, OperatorMode.PAUSED, OperatorMode.STOPPED


def test_an_arm_older_than_the_stop_is_ignored():
    op = OperatorState()
    assert op.apply(ARM, "", 100) is RUNNING
    assert op.apply(STOP, "node lost", 200) is STOPPED
    assert op.apply(ARM, "", 100) is STOPPED  # the runtime repeating its ARM (original stamp)
    assert op.apply(ARM, "", 150) is STOPPED  # an ARM delayed on the wire
    assert op.apply(RESUME, "", 300) is STOPPED  # resume never undoes a stop
    assert op.apply(ARM, "", 300) is RUNNING  # only a newer ARM re-arms


def test_the_mode_reads_as_its_value_in_health_and_text():
    import json

    op = OperatorState()
    assert op.mode is OperatorMode.IDLE
    op.apply(ARM, "", 10)
    assert json.loads(json.dumps({"operator": op.mode})) == {"operator": "running"} and f"cell {op.mode}" == "cell running"


def test_pause_resume_and_stop_wins_whatever_the_order():
    op = OperatorState()
    op.apply(ARM, "", 10)
    assert op.apply(PAUSE, "", 20) is PAUSED
    assert op.apply(RESUME, "", 30) is RUNNING
    assert op.apply(STOP, "", 5) is STOPPED  # even an old STOP stops
    assert op.apply(PAUSE, "", 40) is STOPPED
