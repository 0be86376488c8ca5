"""The UR client loop's pure decisions: classify_controller (health from the RTDE state) and
decide_command (what to send this cycle); the controller codes shared with the emulator."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from servocell.drivers.interfaces import ArmLimits, ArmStatus
from servocell.drivers.ur import (STOP_REPEATS, Command, ControllerVerdict, RobotMode, RuntimeState, SafetyMode,
                                  SafetyStatusBit, Send, SentSoFar, classify_controller, decide_command)
from servocell.sim import ur_controller as emu

pytestmark = pytest.mark.timeout(60)

RUNNING, PLAYING, NORMAL = RobotMode.RUNNING, RuntimeState.PLAYING, SafetyMode.NORMAL
B = SafetyStatusBit


def test_codes_are_urs_published_values():
    assert [int(m) for m in RobotMode] == list(range(-1, 9))
    assert (RobotMode.NO_CONTROLLER, RobotMode.POWER_OFF, RobotMode.IDLE, RobotMode.RUNNING,
            RobotMode.UPDATING_FIRMWARE) == (-1, 3, 5, 7, 8)
    assert [int(m) for m in SafetyMode][:11] == list(range(1, 12))
    assert (SafetyMode.PROTECTIVE_STOP, SafetyMode.SYSTEM_EMERGENCY_STOP, SafetyMode.ROBOT_EMERGENCY_STOP,
            SafetyMode.UNDEFINED_SAFETY_MODE) == (3, 6, 7, 11)
    assert (RuntimeState.STOPPED, RuntimeState.PLAYING) == (1, 2)
    assert (B.PROTECTIVE_STOPPED, B.SYSTEM_EMERGENCY_STOPPED, B.EMERGENCY_STOPPED) == (4, 32, 128)


@pytest.mark.parametrize("setup, status", [
    (lambda c: None, ArmStatus.READY),
    (lambda c: c.protective_stop("test"), ArmStatus.PROTECTIVE_STOP),
    (lambda c: c.emergency_stop(), ArmStatus.EMERGENCY_STOP),
    (lambda c: c.stop_program("test"), ArmStatus.PROGRAM_NOT_RUNNING),
])
def test_what_the_emulator_reports_is_classified_as_meant(setup, status):
    cs = emu.ControllerState((5, 11, 1, 0), np.array([0.4, 0, 0.4, 0, 3.14159, 0]), 0.2, 500.0)
    cs.start_program()
    setup(cs)
    out = cs.output_values()
    v = classify_controller(out["robot_mode"], out["safety_mode"], out["safety_status_bits"], out["runtime_state"],
                            0.0, 0.05)
    assert v.status is status, v


# robot mode, safety mode, safety status bits, runtime state, state age (s) -> status, words in the reason
CLASSIFY = [
    (RUNNING, NORMAL, B.NORMAL_MODE, PLAYING, 0.0, ArmStatus.READY, ""),
    (RUNNING, SafetyMode.REDUCED, B.REDUCED_MODE, PLAYING, 0.01, ArmStatus.READY, ""),
    (RUNNING, 0, 0, PLAYING, 0.0, ArmStatus.READY, ""),  # safety mode not reported yet
    (RUNNING, SafetyMode.SYSTEM_EMERGENCY_STOP, 0, PLAYING, 0.0, ArmStatus.EMERGENCY_STOP, "emergency"),
    (RUNNING, SafetyMode.ROBOT_EMERGENCY_STOP, 0, PLAYING, 0.0, ArmStatus.EMERGENCY_STOP, "emergency"),
    (RUNNING, NORMAL, B.EMERGENCY_STOPPED, PLAYING, 0.0, ArmStatus.EMERGENCY_STOP, "emergency"),
    (RUNNING, NORMAL, B.SYSTEM_EMERGENCY_STOPPED, PLAYING, 0.0, ArmStatus.EMERGENCY_STOP, "emergency"),
    # an emergency stop outranks everything else
    (RobotMode.POWER_OFF, SafetyMode.PROTECTIVE_STOP, B.ROBOT_EMERGENCY_STOPPED | B.PROTECTIVE_STOPPED,
     RuntimeState.STOPPED, 9.0, ArmStatus.EMERGENCY_STOP, "emergency"),
    (RUNNING, SafetyMode.PROTECTIVE_STOP, 0, PLAYING, 0.0, ArmStatus.PROTECTIVE_STOP, "protective"),
    (RUNNING, NORMAL, B.PROTECTIVE_STOPPED, RuntimeState.STOPPED, 1.0, ArmStatus.PROTECTIVE_STOP, "protective"),
    (RUNNING, SafetyMode.SAFEGUARD_STOP, 0, PLAYING, 0.0, ArmStatus.PROTECTIVE_STOP, "safeguard stop"),
    (RUNNING, NORMAL, B.SAFEGUARD_STOPPED, PLAYING, 0.0, ArmStatus.PROTECTIVE_STOP, "0x10"),
    (RUNNING, SafetyMode.FAULT, B.FAULT, PLAYING, 0.0, ArmStatus.PROTECTIVE_STOP, "fault"),
    (RUNNING, SafetyMode.VIOLATION, 0, PLAYING, 0.0, ArmStatus.PROTECTIVE_STOP, "violation"),
    (RUNNING, SafetyMode.RECOVERY, 0, PLAYING, 0.0, ArmStatus.PROTECTIVE_STOP, "recovery"),
    (RUNNING, SafetyMode.AUTOMATIC_MODE_SAFEGUARD_STOP, 0, PLAYING, 0.0, ArmStatus.PROTECTIVE_STOP, "automatic"),
    (RUNNING, 42, 0, PLAYING, 0.0, ArmStatus.PROTECTIVE_STOP, "safety mode 42"),
    (RUNNING, NORMAL, B.STOPPED_DUE_TO_SAFETY, PLAYING, 0.0, ArmStatus.PROTECTIVE_STOP, "safety"),
    (RUNNING, NORMAL, B.NORMAL_MODE, PLAYING, 0.06, ArmStatus.STALE, "0.060 s"),
    (RUNNING, NORMAL, B.NORMAL_MODE, PLAYING, float("nan"), ArmStatus.STALE, "not advanced"),
    (RUNNING, NORMAL, B.NORMAL_MODE, RuntimeState.STOPPED, 0.06, ArmStatus.STALE, "not advanced"),
    (RUNNING, NORMAL, B.NORMAL_MODE, RuntimeState.STOPPED, 0.0, ArmStatus.PROGRAM_NOT_RUNNING, "runtime_state 1"),
    (RUNNING, NORMAL, B.NORMAL_MODE, RuntimeState.PAUSED, 0.0, ArmStatus.PROGRAM_NOT_RUNNING, "runtime_state 4"),
    (RobotMode.IDLE, NORMAL, B.NORMAL_MODE, RuntimeState.STOPPED, 0.0, ArmStatus.PROGRAM_NOT_RUNNING, "not running"),
    (RobotMode.IDLE, NORMAL, B.NORMAL_MODE, PLAYING, 0.0, ArmStatus.DISABLED, "robot mode 5"),
    (RobotMode.BACKDRIVE, NORMAL, B.NORMAL_MODE, PLAYING, 0.0, ArmStatus.DISABLED, "not RUNNING"),
]


@pytest.mark.parametrize("robot_mode, safety_mode, bits, runtime, age_s, status, words", CLASSIFY)
def test_classify_controller(robot_mode, safety_mode, bits, runtime, age_s, status, words):
    v = classify_controller(int(robot_mode), int(safety_mode), int(bits), int(runtime), age_s, 0.05)
    assert v.status is status and v.healthy == (status is ArmStatus.READY)
    assert words in v.reason
    assert (v.reason == "") == v.healthy


LIM = ArmLimits(max_linear_speed=0.25, max_angular_speed=1.0, max_linear_accel=1.0, max_angular_accel=4.0,
                workspace_min=(-1.0, -1.0, -0.2), workspace_max=(1.0, 1.0, 1.2), command_timeout_s=0.1)
PERIOD = 0.002
NOW = 10_000_000_000
START = NOW - 5_000_000_000
HEALTHY = ControllerVerdict(ArmStatus.READY)
POSE = np.array([0.4, 0.0, 0.4, 0.0, 3.14159, 0.0])
AT_REST = np.zeros(6)
MOVING_SENT = SentSoFar(np.array([0.05, 0, 0, 0, 0, 0]), stopped=False, stop_cycles=0)
JUST_STOPPED = SentSoFar(np.zeros(6), stopped=True, stop_cycles=0)
SETTLED = SentSoFar(np.zeros(6), stopped=True, stop_cycles=STOP_REPEATS)
TW = np.array([0.05, 0.0, 0.0, 0.0, 0.0, 0.0])


def cmd(twist=TW, age_s=0.01, expires_in_s=None, seq=5.0):
    t_ns = NOW - int(age_s * 1e9)
    return Command(seq, t_ns, np.asarray(twist, float), 0.0 if expires_in_s is None else NOW + expires_in_s * 1e9)


def decide(verdict=HEALTHY, armed=True, command=None, sent=MOVING_SENT, speed=AT_REST, pose=POSE):
    return decide_command(verdict, armed, cmd() if command is None else command, NOW, LIM, period_s=PERIOD,
                          client_start_ns=START, tcp_pose=pose, tcp_speed=speed, sent=sent)


# (what changes from a healthy, armed, fresh command) -> what is sent, words in the reason
DECIDE = [
    ({}, Send.SPEED, ""),
    ({"command": cmd(expires_in_s=0.5)}, Send.SPEED, ""),
    ({"command": cmd(expires_in_s=PERIOD)}, Send.SPEED, ""),  # valid exactly for this whole cycle
    ({"command": cmd(expires_in_s=PERIOD * 0.99)}, Send.STOP, "expired"),  # would end after its expiry
    ({"command": cmd(expires_in_s=-1.0)}, Send.STOP, "expired"),
    ({"command": Command(5.0, NOW, TW, float("nan"))}, Send.STOP, "expired"),
    ({"command": cmd(age_s=0.1)}, Send.SPEED, ""),
    ({"command": cmd(age_s=0.1001)}, Send.STOP, "command_timeout_s"),
    ({"command": Command(5.0, float("nan"), TW)}, Send.STOP, "before this client"),
    ({"command": cmd(age_s=6.0)}, Send.STOP, "before this client"),
    ({"command": cmd(seq=0.0)}, Send.STOP, "no command"),
    ({"command": cmd(twist=[np.nan, 0, 0, 0, 0, 0])}, Send.STOP, "non-finite"),
    ({"command": cmd(twist=[0, 0, 0, 0, np.inf, 0])}, Send.STOP, "non-finite"),
    ({"armed": False}, Send.STOP, "not enabled"),
    ({"verdict": ControllerVerdict(ArmStatus.PROTECTIVE_STOP, "protective stop")}, Send.STOP, "protective stop"),
    ({"verdict": ControllerVerdict(ArmStatus.STALE, "stale")}, Send.STOP, "stale"),
    # no motion: a first stop, STOP_REPEATS zero speeds, and more while the arm still moves; then nothing
    ({"armed": False, "sent": JUST_STOPPED}, Send.STOP, "not enabled"),
    ({"armed": False, "sent": SentSoFar(np.zeros(6), True, STOP_REPEATS - 1)}, Send.STOP, ""),
    ({"armed": False, "sent": SETTLED}, Send.NOTHING, "not enabled"),
    ({"armed": False, "sent": SETTLED, "speed": np.array([0, 0, 0, 0, 2e-4, 0])}, Send.STOP, ""),
    ({"armed": False, "sent": SETTLED, "speed": np.array([0, 0, 0, 0, 0.5e-4, 0])}, Send.NOTHING, ""),
    ({"armed": False, "sent": SETTLED, "speed": np.full(6, np.nan)}, Send.STOP, ""),
]


@pytest.mark.parametrize("change, send, words", DECIDE)
def test_decide_command(change, send, words):
    d = decide(**change)
    assert d.send is send, d
    assert words in d.why
    if send is not Send.SPEED:
        assert not d.twist.any() and d.why


def test_speed_is_clamped_ramped_and_kept_in_the_workspace():
    # clamped to 0.25 m/s, direction kept; from the last twist sent, by at most accel * period
    d = decide(command=cmd(twist=[3.0, 4.0, 0, 0, 0, 0]), sent=SentSoFar(np.array([0.06, 0.08, 0, 0, 0, 0]), False, 0))
    assert np.allclose(d.twist, [0.06, 0.08, 0, 0, 0, 0] + np.array([0.6, 0.8, 0, 0, 0, 0]) * LIM.max_linear_accel * PERIOD)
    d = decide(command=cmd(twist=[3.0, 4.0, 0, 0, 0, 0]), sent=SentSoFar(np.array([0.15, 0.2, 0, 0, 0, 0]), False, 0))
    assert np.allclose(d.twist, [0.15, 0.2, 0, 0, 0, 0])  # at the limit already
    d = decide(command=cmd(twist=[3.0, 4.0, 0, 0, 0, 9.0]), sent=SentSoFar(np.array([0.15, 0.2, 0, 0, 0, 0]), False, 0))
    assert np.allclose(d.twist, [0.15, 0.2, 0, 0, 0, 4.0 * PERIOD])  # scaled by 1/20, |w| ramped from 0
    # at the +x wall: no speed outwards, inwards allowed
    at_wall = np.array([1.0, 0.0, 0.4, 0, 0, 0])
    d = decide(command=cmd(twist=[0.1, 0, 0, 0, 0, 0]), sent=SentSoFar(np.array([0.1, 0, 0, 0, 0, 0]), False, 0),
               pose=at_wall)
    assert d.send is Send.SPEED and d.twist[0] == pytest.approx(0.1 - LIM.max_linear_accel * PERIOD)  # braking
    d = decide(command=cmd(twist=[-0.1, 0, 0, 0, 0, 0]), sent=SentSoFar(np.array([-0.1, 0, 0, 0, 0, 0]), False, 0),
               pose=at_wall)
    assert np.allclose(d.twist, [-0.1, 0, 0, 0, 0, 0])


finite = st.floats(-1e6, 1e6, allow_nan=False)
anything = st.one_of(st.floats(allow_nan=True, allow_infinity=True), finite, st.floats(-1.0, 1.0))
twist6 = st.lists(anything, min_size=6, max_size=6).map(np.array)


@given(twist=twist6, sent=twist6, speed=twist6, t_off=anything, expires_off=anything, seq=anything, armed=st.booleans(),
       pose=st.lists(st.floats(-2.0, 2.0), min_size=6, max_size=6).map(np.array), stopped=st.booleans(),
       stop_cycles=st.integers(0, 20))
@settings(max_examples=400, deadline=None)
@pytest.mark.filterwarnings("ignore:overflow:RuntimeWarning")  # norms of twists near the float maximum
def test_decide_command_never_sends_an_unsafe_speed(twist, sent, speed, t_off, expires_off, seq, armed, pose, stopped,
                                                    stop_cycles):
    """Whatever it is given: a speed is finite, within the limits, and never sent for a command that
    expires before the end of this cycle, nor for a stale, future-less or unarmed one."""
    t_ns = NOW + t_off * 1e8
    expires_ns = 0.0 if expires_off == 0 else NOW + expires_off * 1e8
    c = Command(seq, t_ns, twist, expires_ns)
    d = decide_command(HEALTHY, armed, c, NOW, LIM, period_s=PERIOD, client_start_ns=START, tcp_pose=pose,
                       tcp_speed=speed, sent=SentSoFar(sent, stopped, stop_cycles))
    assert np.all(np.isfinite(d.twist))
    if d.send is not Send.SPEED:
        assert not d.twist.any()
        return
    assert np.linalg.norm(d.twist[:3]) <= LIM.max_linear_speed * (1 + 1e-12)
    assert np.linalg.norm(d.twist[3:]) <= LIM.max_angular_speed * (1 + 1e-12)
    assert armed and seq > 0 and t_ns >= START
    assert (NOW - t_ns) * 1e-9 <= LIM.command_timeout_s
    assert expires_ns == 0 or NOW + PERIOD * 1e9 <= expires_ns
    assert np.all(np.isfinite(twist))


@given(verdict=st.sampled_from([s for s in ArmStatus if s is not ArmStatus.READY]), twist=twist6)
@settings(max_examples=50, deadline=None)
def test_decide_command_never_moves_an_unhealthy_arm(verdict, twist):
    d = decide(verdict=ControllerVerdict(verdict, "fault"), command=cmd(twist=twist))
    assert d.send is not Send.SPEED and d.why == "fault"
