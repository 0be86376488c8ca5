"""The operator state every node keeps: stop always wins, and a repeated or delayed ARM issued
before a STOP can never undo it."""

from servocell.cell.runtime import messages as msg
from servocell.cell.runtime.nodes.base import OperatorState

ARM, STOP, PAUSE, RESUME = (msg.OperatorCommand.ARM, msg.OperatorCommand.STOP, msg.OperatorCommand.PAUSE,
                            msg.OperatorCommand.RESUME)


def test_an_arm_older_than_the_stop_is_ignored():
    op = OperatorState()
    assert op.apply(ARM, "", 100) == "running"
    assert op.apply(STOP, "node lost", 200) == "stopped"
    assert op.apply(ARM, "", 100) == "stopped"  # the runtime repeating its ARM (original stamp)
    assert op.apply(ARM, "", 150) == "stopped"  # an ARM delayed on the wire
    assert op.apply(RESUME, "", 300) == "stopped"  # resume never undoes a stop
    assert op.apply(ARM, "", 300) == "running"  # only a newer ARM re-arms


def test_pause_resume_and_stop_wins_whatever_the_order():
    op = OperatorState()
    op.apply(ARM, "", 10)
    assert op.apply(PAUSE, "", 20) == "paused"
    assert op.apply(RESUME, "", 30) == "running"
    assert op.apply(STOP, "", 5) == "stopped"  # even an old STOP stops
    assert op.apply(PAUSE, "", 40) == "stopped"
