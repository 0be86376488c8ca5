"""Universal Robots arm through RTDE (the ``ur-rtde`` client), with a supervised client process.

Layout::

    parent process (your code)                     child process (spawned, supervised)
    URArm.speed_base / speed_camera --shared mem--> fixed-rate loop at the controller rate:
    URArm.state()  <--------------shared mem------    read RTDE state, check health,
    supervisor thread: restarts a dead or hung        clamp speed / acceleration / workspace,
    child (with back-off); after a restart the         speedL (or servoL) / speedStop,
    arm is DISABLED until enable()                     kick the controller watchdog

The child's loop (``_ClientLoop``) is built on two pure functions: :func:`classify_controller`
(the controller's health from the RTDE state) and :func:`decide_command` (speed, stop or nothing
this cycle); the controller's codes are :class:`RobotMode`, :class:`SafetyMode`,
:class:`RuntimeState` and :class:`SafetyStatusBit`.

Why a child process: when the connection drops, ur-rtde's RTDEControlInterface reconnects on its
own and has been seen to kill its process with SIGSEGV; its constructors also hold the GIL.
Health is judged by the freshness of the received RTDE timestamp, never by return values
(``speedL`` returns True while disconnected).

Safety behaviour (the driver is the last line of defence):
- the arm starts DISABLED; ``enable()`` (operator action) arms it when the state is fresh and the
  controller healthy; any fault (protective / emergency stop, program not running, stale state,
  lost connection, client restart) disarms it again until the next ``enable()``;
- commands are clamped to ``ArmLimits`` speeds, ramped with its accelerations, and their
  component towards a wall of the workspace box is limited to a braking curve (zero outside,
  motion back into the box is allowed); NaN / inf commands are refused;
- no fresh command for ``command_timeout_s`` -> speedStop (the arm stays READY: a new command moves it);
  a command may also carry its own expiry (``expires_ns``: when the data it was computed from becomes
  too old): past it the client process stops the arm at its own rate, whatever the caller's thread does;
  speedStop waits for the controller's answer, so it is used only when the state advanced within the
  last few cycles; otherwise (and while the arm still moves) a zero speedL, which does not wait;
- received timestamp not advancing for ``state_timeout_s`` -> that stop and status STALE; after
  ``reconnect_after_s`` the child exits and is restarted;
- the controller-side watchdog (``setWatchdog``) is armed at start and kicked every cycle, so a
  killed or stalled client lets the controller stop the program and the arm.
"""

from __future__ import annotations

import enum
import math
import multiprocessing as mp
import os
import socket
import threading
import time
from dataclasses import dataclass

import numpy as np

from servocell.drivers.interfaces import ArmLimits, ArmState, ArmStatus, clamp_twist
from servocell.servo.geometry import T_from_ur_pose, camera_twist_to_base, rotation_from_thetau, ur_pose_from_T

_STATUSES = list(ArmStatus)
_CODE = {s: i for i, s in enumerate(_STATUSES)}

# command block (parent -> child)
C_SEQ, C_TNS, C_TWIST, C_ENABLE, C_STOP, C_REUPLOAD, C_CLOSE, C_EXPIRES = 0, 1, 2, 8, 9, 10, 11, 12
C_SIZE = 13
# state block (child -> parent)
(S_GEN, S_HEARTBEAT, S_RTDE_TS, S_ADV_NS, S_POSE, S_SPEED) = (0, 1, 2, 3, 4, 10)
(S_ROBOT_MODE, S_SAFETY_MODE, S_SAFETY_BITS, S_RUNTIME, S_ROBOT_BITS, S_ARMED, S_STATUS, S_SENT,
 S_OVERRUNS, S_CONNECTED, S_FREQ, S_BUSY_UNTIL, S_CYCLES, S_ENABLE_ACK) = (
    16, 17, 18, 19, 20, 21, 22, 23, 29, 30, 31, 32, 33, 34)
S_SIZE = 35


class _SharedBlock:
    """Numbers (and a short text) in shared memory, written by one process and read by the other
    without a cross-process lock: a seqlock. The writer makes the counter (last slot) odd, writes,
    makes it even; a reader copies until the counter was even and unchanged across the copy.

    No lock, because the writer is the process that gets killed (SIGKILL, SIGSEGV, SIGSTOP): a
    lock it held would never be released and the other side would block forever. A writer that dies
    mid-write leaves the counter odd; readers then get None, and the supervisor gives every new
    client process fresh blocks."""

    def __init__(self, ctx, n: int, text_size: int = 0) -> None:
        self.n = n
        self.arr = ctx.RawArray("d", n + 1)
        self.text = ctx.RawArray("c", text_size) if text_size else None
        self._wlock = threading.Lock()  # several writer threads in one process

    def __getstate__(self):  # pickled only when spawning the child (shared memory travels as fds)
        return {"n": self.n, "arr": self.arr, "text": self.text}

    def __setstate__(self, st) -> None:
        self.__dict__.update(st)
        self._wlock = threading.Lock()

    def write(self, values: dict[int, float | list], text: str | None = None) -> None:
        a = self.arr
        with self._wlock:
            a[self.n] += 1.0
            try:
                for i, v in values.items():
                    if isinstance(v, (list, tuple, np.ndarray)):
                        a[i:i + len(v)] = [float(x) for x in v]
                    else:
                        a[i] = float(v)
                if text is not None and self.text is not None:
                    self.text.value = text.encode(errors="replace")[: len(self.text) - 1]
            finally:
                a[self.n] += 1.0

    def add(self, index: int, delta: float = 1.0) -> float:
        with self._wlock:
            a = self.arr
            a[self.n] += 1.0
            a[index] += delta
            v = a[index]
            a[self.n] += 1.0
            return v

    def read(self, tries: int = 200) -> tuple[list, str] | None:
        a = self.arr
        for k in range(tries):
            s1 = a[self.n]
            if s1 % 2 == 0:
                vals = a[: self.n]
                txt = self.text.value.decode(errors="replace") if self.text is not None else ""
                if a[self.n] == s1:
                    return vals, txt
            if k > 20:
                time.sleep(0.0002)
        return None

# --- what the controller reports: UR's published codes ------------------------------------------


class RobotMode(enum.IntEnum):
    """RTDE ``robot_mode``."""

    NO_CONTROLLER = -1
    DISCONNECTED = 0
    CONFIRM_SAFETY = 1
    BOOTING = 2
    POWER_OFF = 3
    POWER_ON = 4
    IDLE = 5
    BACKDRIVE = 6
    RUNNING = 7
    UPDATING_FIRMWARE = 8


class SafetyMode(enum.IntEnum):
    """RTDE ``safety_mode`` (1..11); ``safety_status`` also reports 12 and 13 on e-Series 5.x."""

    NORMAL = 1
    REDUCED = 2
    PROTECTIVE_STOP = 3
    RECOVERY = 4
    SAFEGUARD_STOP = 5
    SYSTEM_EMERGENCY_STOP = 6
    ROBOT_EMERGENCY_STOP = 7
    VIOLATION = 8
    FAULT = 9
    VALIDATE_JOINT_ID = 10
    UNDEFINED_SAFETY_MODE = 11
    AUTOMATIC_MODE_SAFEGUARD_STOP = 12
    SYSTEM_THREE_POSITION_ENABLING_STOP = 13


class RuntimeState(enum.IntEnum):
    """RTDE ``runtime_state``: the state of the program (ur-rtde's control script)."""

    STOPPING = 0
    STOPPED = 1
    PLAYING = 2
    PAUSING = 3
    PAUSED = 4
    RESUMING = 5


class SafetyStatusBit(enum.IntFlag):
    """RTDE ``safety_status_bits``."""

    NORMAL_MODE = 1 << 0
    REDUCED_MODE = 1 << 1
    PROTECTIVE_STOPPED = 1 << 2
    RECOVERY_MODE = 1 << 3
    SAFEGUARD_STOPPED = 1 << 4
    SYSTEM_EMERGENCY_STOPPED = 1 << 5
    ROBOT_EMERGENCY_STOPPED = 1 << 6
    EMERGENCY_STOPPED = 1 << 7
    VIOLATION = 1 << 8
    FAULT = 1 << 9
    STOPPED_DUE_TO_SAFETY = 1 << 10


SAFETY_BITS_ESTOP = (SafetyStatusBit.SYSTEM_EMERGENCY_STOPPED | SafetyStatusBit.ROBOT_EMERGENCY_STOPPED
                     | SafetyStatusBit.EMERGENCY_STOPPED)
SAFETY_BITS_OTHER_STOP = (SafetyStatusBit.RECOVERY_MODE | SafetyStatusBit.SAFEGUARD_STOPPED | SafetyStatusBit.VIOLATION
                          | SafetyStatusBit.FAULT | SafetyStatusBit.STOPPED_DUE_TO_SAFETY)
SAFETY_MODES_OK = (SafetyMode.NORMAL, SafetyMode.REDUCED)  # any other safety mode disarms the driver
SAFETY_MODES_ESTOP = (SafetyMode.SYSTEM_EMERGENCY_STOP, SafetyMode.ROBOT_EMERGENCY_STOP)

STATE_VARIABLES = ["timestamp", "actual_TCP_pose", "actual_TCP_speed", "robot_mode", "safety_mode",
                   "safety_status_bits", "runtime_state", "robot_status_bits"]


def _safety_mode_name(mode: int) -> str:
    try:
        return SafetyMode(mode).name.lower().replace("_", " ")
    except ValueError:
        return f"safety mode {mode}"


# --- the client loop's decisions (pure) --------------------------------------------------------


@dataclass(frozen=True)
class ControllerVerdict:
    """The controller's health this cycle. READY: healthy (the driver moves it once enabled); any
    other status disarms the driver until the next enable()."""

    status: ArmStatus
    reason: str = ""

    @property
    def healthy(self) -> bool:
        return self.status is ArmStatus.READY


def classify_controller(robot_mode: int, safety_mode: int, safety_status_bits: int, runtime_state: int,
                        state_age_s: float, state_timeout_s: float) -> ControllerVerdict:
    """Health from what the RTDE receive interface reports, the worst cause first: emergency stop,
    protective stop, any other safety stop, stale state (the RTDE timestamp has not advanced for
    ``state_age_s`` > ``state_timeout_s``), control program not running, robot mode not RUNNING.
    Safety mode 0 (not reported yet) is not a fault."""
    bits = int(safety_status_bits)
    if bits & SAFETY_BITS_ESTOP or safety_mode in SAFETY_MODES_ESTOP:
        return ControllerVerdict(ArmStatus.EMERGENCY_STOP, "emergency stop")
    if bits & SafetyStatusBit.PROTECTIVE_STOPPED or safety_mode == SafetyMode.PROTECTIVE_STOP:
        return ControllerVerdict(ArmStatus.PROTECTIVE_STOP, "protective stop")
    if bits & SAFETY_BITS_OTHER_STOP or (safety_mode not in SAFETY_MODES_OK and safety_mode != 0):
        # safeguard stop, recovery, violation, fault: the robot may resume by itself when the cause
        # clears (a light curtain); the driver must not: it waits for enable()
        return ControllerVerdict(ArmStatus.PROTECTIVE_STOP, f"safety: {_safety_mode_name(int(safety_mode))}"
                                                            f" (safety status bits {bits:#x})")
    if not state_age_s <= state_timeout_s:
        return ControllerVerdict(ArmStatus.STALE, f"RTDE timestamp has not advanced for {state_age_s:.3f} s")
    if runtime_state != RuntimeState.PLAYING:
        return ControllerVerdict(ArmStatus.PROGRAM_NOT_RUNNING,
                                 f"control program not running (runtime_state {runtime_state})")
    if robot_mode != RobotMode.RUNNING:
        return ControllerVerdict(ArmStatus.DISABLED, f"robot mode {robot_mode} (not RUNNING)")
    return ControllerVerdict(ArmStatus.READY)


@dataclass(frozen=True)
class Command:
    """The newest command from the parent: ``seq`` counts commands (0: none yet), ``t_ns`` when it
    was given, ``twist`` the TCP twist (base frame), ``expires_ns`` when its data becomes too old
    (0: no expiry); times in monotonic ns."""

    seq: float
    t_ns: float
    twist: np.ndarray
    expires_ns: float = 0.0


@dataclass(frozen=True)
class SentSoFar:
    """What the loop sent before: the last speed, whether a stop followed it, and how many zero
    speeds have been repeated since."""

    twist: np.ndarray
    stopped: bool
    stop_cycles: int


class Send(enum.Enum):
    SPEED = "speed"  # speedL / servoL the decision's twist
    STOP = "stop"  # the first stop after motion, or a repeated zero speed while the arm settles
    NOTHING = "nothing"  # at rest: only kick the controller's watchdog


@dataclass(frozen=True)
class Decision:
    send: Send
    twist: np.ndarray  # zero unless SPEED
    why: str = ""  # why not SPEED


STOP_REPEATS = 10  # zero speeds repeated after a stop: the controller samples its inputs once a cycle


def _refusal(verdict: ControllerVerdict, armed: bool, command: Command, now_ns: int, limits: ArmLimits,
             period_s: float, client_start_ns: int) -> str:
    """Why the command must not move the arm this cycle ("" when it may)."""
    if not verdict.healthy:
        return verdict.reason
    if not armed:
        return "not enabled"
    if not command.seq > 0:
        return "no command"
    if not command.t_ns >= client_start_ns:
        return "command from before this client process"
    if not (now_ns - command.t_ns) * 1e-9 <= limits.command_timeout_s:
        return "no fresh command (command_timeout_s)"
    # a command runs for a whole cycle: not one that would end after its data is too old
    if command.expires_ns != 0 and not now_ns + period_s * 1e9 <= command.expires_ns:
        return "command expired"
    if not np.all(np.isfinite(command.twist)):
        return "non-finite twist"
    return ""


def decide_command(verdict: ControllerVerdict, armed: bool, command: Command, now_ns: int, limits: ArmLimits, *,
                   period_s: float, client_start_ns: int, tcp_pose: np.ndarray, tcp_speed: np.ndarray,
                   sent: SentSoFar) -> Decision:
    """What to send this cycle. SPEED only when the controller is healthy, the driver armed and the
    command fresh (given after this client started, within ``command_timeout_s``, valid for the whole
    cycle before ``expires_ns``) and finite; its twist is clamped to the speed limits, limited towards
    the walls of the workspace box and ramped from the last one with the accelerations. Otherwise
    STOP while the arm has not been stopped, in the first STOP_REPEATS cycles after a stop, or while
    it still moves; else NOTHING."""
    why = _refusal(verdict, armed, command, now_ns, limits, period_s, client_start_ns)
    if not why:
        want = clamp_twist(command.twist, limits.max_linear_speed, limits.max_angular_speed)
        want = limit_workspace(want, np.asarray(tcp_pose, float)[:3], np.asarray(limits.workspace_min, float),
                               np.asarray(limits.workspace_max, float), 0.5 * limits.max_linear_accel)
        out = ramp(np.asarray(sent.twist, float), want, limits.max_linear_accel * period_s,
                   limits.max_angular_accel * period_s)
        # within the limits whatever the previous twist was (a ramp from a twist within them stays within)
        return Decision(Send.SPEED, clamp_twist(out, limits.max_linear_speed, limits.max_angular_speed))
    moving = not float(np.abs(np.asarray(tcp_speed, float)).max()) <= 1e-4
    if not sent.stopped or sent.stop_cycles < STOP_REPEATS or moving:
        return Decision(Send.STOP, np.zeros(6), why)
    return Decision(Send.NOTHING, np.zeros(6), why)


# --- motion limits ----------------------------------------------------------------------------


def limit_workspace(twist: np.ndarray, position: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                    brake_accel: float) -> np.ndarray:
    """Limit each linear component moving towards a wall of the box [lo, hi] to the braking curve
    sqrt(2 a d) (d = distance to that wall; 0 on or beyond it). Motion back into the box is kept.
    A position that is not finite (a corrupt pose: nowhere to measure the walls from) gives zero."""
    out = np.array(twist, dtype=float)
    if not np.all(np.isfinite(np.asarray(position, dtype=float))):
        return np.zeros_like(out)
    for i in range(3):
        if out[i] > 0:
            out[i] = min(out[i], math.sqrt(2 * brake_accel * max(hi[i] - position[i], 0.0)))
        elif out[i] < 0:
            out[i] = max(out[i], -math.sqrt(2 * brake_accel * max(position[i] - lo[i], 0.0)))
    return out


def ramp(previous: np.ndarray, target: np.ndarray, max_lin_step: float, max_ang_step: float) -> np.ndarray:
    """Move from previous toward target with norm-limited steps for v and for w."""
    out = np.array(target, dtype=float)
    for sl, step in ((slice(0, 3), max_lin_step), (slice(3, 6), max_ang_step)):
        d = target[sl] - previous[sl]
        n = float(np.linalg.norm(d))
        if n > step:
            out[sl] = previous[sl] + d * (step / n)
    return out


# --- dashboard (port 29999), plain sockets ----------------------------------------------------


class Dashboard:
    """Minimal dashboard-server client: one command line, one reply line."""

    def __init__(self, host: str, timeout_s: float = 2.0, port: int = 29999) -> None:
        self.sock = socket.create_connection((host, port), timeout=timeout_s)
        self.file = self.sock.makefile("rb")
        self.banner = self.file.readline().decode(errors="replace").strip()

    def send(self, command: str) -> str:
        self.sock.sendall(command.strip().encode() + b"\n")
        line = self.file.readline()
        if not line:
            raise ConnectionError("dashboard closed the connection")
        return line.decode(errors="replace").strip()

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:
            pass

    def __enter__(self) -> "Dashboard":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def controller_major_version(host: str, timeout_s: float = 2.0) -> int:
    import re

    with Dashboard(host, timeout_s) as db:
        m = re.search(r"(\d+)\.(\d+)\.(\d+)", db.send("PolyscopeVersion"))
    if not m:
        raise RuntimeError("dashboard did not report a PolyScope version")
    return int(m.group(1))


# --- the child process ------------------------------------------------------------------------


@dataclass(frozen=True)
class _ChildConfig:
    host: str
    limits: ArmLimits
    command: str  # "speedl" | "servol"
    frequency: float | None
    watchdog_hz: float
    servo_lookahead_s: float
    servo_gain: float
    reconnect_after_s: float
    connect_timeout_s: float
    ur_flags: int | None
    verbose: bool


def _child_main(cfg: _ChildConfig, cmd: _SharedBlock, state: _SharedBlock, generation: int, parent_pid: int) -> None:
    """The client process: connect, then run the fixed-rate loop. Exit codes: 0 closed, 2 parent
    gone, 3 connection lost / state stale, 4 could not connect."""
    import signal

    # Ctrl-C in the terminal reaches every process of the group: this one must not die on it with
    # the arm moving; the parent's close() stops the arm and ends this loop in order
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    from servocell.drivers.realtime import raise_priority

    raise_priority()  # before ur-rtde starts its threads: they inherit it
    start_ns = time.monotonic_ns()
    state.write({S_GEN: generation, S_CONNECTED: 0, S_ARMED: 0, S_STATUS: _CODE[ArmStatus.DISCONNECTED],
                 S_HEARTBEAT: start_ns, S_BUSY_UNTIL: start_ns + cfg.connect_timeout_s * 1e9}, "connecting")
    first = None
    while first is None:
        first = cmd.read()
    try:
        rcv, ctl, freq = _connect(cfg)
    except Exception as e:  # noqa: BLE001 - reported through shared memory, then exit
        state.write({S_BUSY_UNTIL: 0}, f"cannot connect to {cfg.host}: {e}")
        os._exit(4)
    state.write({S_FREQ: freq, S_CONNECTED: 1, S_BUSY_UNTIL: 0, S_HEARTBEAT: time.monotonic_ns()})
    _ClientLoop(cfg, rcv, ctl, freq, cmd, state, first[0], start_ns, parent_pid).run()


def _connect(cfg: _ChildConfig):
    """(RTDE receive interface, control interface, loop frequency), the controller watchdog armed."""
    freq = cfg.frequency or (125.0 if controller_major_version(cfg.host) <= 3 else 500.0)
    import rtde_control
    import rtde_receive

    rcv = rtde_receive.RTDEReceiveInterface(cfg.host, freq, STATE_VARIABLES)
    flags = cfg.ur_flags
    if flags is None and cfg.verbose:
        flags = int(rtde_control.RTDEControlInterface.FLAG_UPLOAD_SCRIPT) | int(
            rtde_control.RTDEControlInterface.FLAG_VERBOSE)
    if flags is None:
        ctl = rtde_control.RTDEControlInterface(cfg.host, freq)
    else:
        ctl = rtde_control.RTDEControlInterface(cfg.host, freq, flags)
    ctl.setWatchdog(cfg.watchdog_hz)
    return rcv, ctl, freq


@dataclass(frozen=True)
class _Reading:
    """One cycle's RTDE state, with the monotonic time it was read and when its timestamp last advanced."""

    now_ns: int
    timestamp: float
    advanced_ns: int
    pose: np.ndarray
    speed: np.ndarray
    robot_mode: int
    safety_mode: int
    safety_bits: int
    runtime: int
    robot_bits: int

    @property
    def age_s(self) -> float:
        return (self.now_ns - self.advanced_ns) * 1e-9


class _ClientLoop:
    """Each cycle: read the controller, classify its health, handle the parent's requests (close,
    re-upload, enable, stop), decide what to send, send it, publish the state, then wait for the
    next period. Its attributes are the loop's memory."""

    def __init__(self, cfg: _ChildConfig, rcv, ctl, freq: float, cmd: _SharedBlock, state: _SharedBlock,
                 first_cmd: list, start_ns: int, parent_pid: int) -> None:
        self.cfg, self.lim, self.rcv, self.ctl = cfg, cfg.limits, rcv, ctl
        self.cmd, self.state, self.start_ns, self.parent_pid = cmd, state, start_ns, parent_pid
        self.period = 1.0 / freq
        self.last_cmd = first_cmd
        # request counters already handled
        self.enable_seen, self.stop_seen = first_cmd[C_ENABLE], first_cmd[C_STOP]
        self.reupload_seen = first_cmd[C_REUPLOAD]
        self.sent = SentSoFar(np.zeros(6), stopped=True, stop_cycles=0)
        self.armed = False
        self.why = "disabled: call enable()"  # the reason published while the controller is healthy
        self.last_ts, self.last_adv = -1.0, time.monotonic_ns()
        self.servo_T: np.ndarray | None = None
        self.watchdog_pending = False
        self.overruns = self.cycles = 0

    def run(self) -> None:
        deadline = time.monotonic()
        while True:
            if not self.cycle():
                continue  # re-read the state at once after a blocking call
            deadline += self.period
            delay = deadline - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            else:
                self.overruns += 1
                if delay < -5 * self.period:
                    deadline = time.monotonic()

    def cycle(self) -> bool:
        """One cycle; False when it ended early after a blocking call (no wait before the next)."""
        self.cycles += 1
        r = self.read()
        verdict = classify_controller(r.robot_mode, r.safety_mode, r.safety_bits, r.runtime, r.age_s,
                                      self.lim.state_timeout_s)
        # speedStop / servoStop wait for the controller's "done" (up to 300 s in ur-rtde): use them only
        # when the state advanced within the last few cycles, else stop with a zero speedL (no wait)
        fresh = r.age_s <= min(self.lim.state_timeout_s, 3.5 * self.period)
        if not verdict.healthy and self.armed:
            self.armed = False
            self.why = f"disabled after {verdict.status.value}: {verdict.reason}"
        got = self.cmd.read(tries=50)
        if got is not None:  # else the parent is mid-write: keep the previous command (it ages out)
            self.last_cmd = got[0]
        if not self.handle_requests(self.last_cmd, r, verdict, fresh):
            return False
        c = self.last_cmd
        command = Command(c[C_SEQ], c[C_TNS], np.array(c[C_TWIST:C_TWIST + 6]), c[C_EXPIRES])
        d = decide_command(verdict, self.armed, command, r.now_ns, self.lim, period_s=self.period,
                           client_start_ns=self.start_ns, tcp_pose=r.pose, tcp_speed=r.speed, sent=self.sent)
        self.act(d, r, fresh)
        self.publish(r, verdict)
        self.check_links(r, fresh)
        return True

    def read(self) -> _Reading:
        rcv = self.rcv
        now = time.monotonic_ns()
        ts = rcv.getTimestamp()
        if ts != self.last_ts:
            self.last_ts, self.last_adv = ts, now
        return _Reading(now, ts, self.last_adv, np.asarray(rcv.getActualTCPPose(), float),
                        np.asarray(rcv.getActualTCPSpeed(), float), rcv.getRobotMode(), rcv.getSafetyMode(),
                        rcv.getSafetyStatusBits(), rcv.getRuntimeState(), rcv.getRobotStatus())

    def handle_requests(self, c: list, r: _Reading, verdict: ControllerVerdict, fresh: bool) -> bool:
        """Close (exits), re-upload the script, re-arm the watchdog, enable, stop. False after the
        blocking setWatchdog: the cycle ends there."""
        if c[C_CLOSE]:
            try:
                if not self.sent.stopped:
                    self.stop(fresh)
                self.ctl.stopScript()
                self.ctl.disconnect()
                self.rcv.disconnect()
            finally:
                os._exit(0)
        if c[C_REUPLOAD] != self.reupload_seen:
            self.reupload_seen = c[C_REUPLOAD]
            if r.runtime != RuntimeState.PLAYING and r.age_s <= self.lim.state_timeout_s \
                    and verdict.status in (ArmStatus.PROGRAM_NOT_RUNNING, ArmStatus.READY):
                self.state.write({S_BUSY_UNTIL: time.monotonic_ns() + 3e9})
                self.ctl.reuploadScript()
                self.watchdog_pending = True
                self.state.write({S_BUSY_UNTIL: 0})
        if self.watchdog_pending and r.runtime == RuntimeState.PLAYING and fresh:  # setWatchdog waits for "done"
            self.ctl.setWatchdog(self.cfg.watchdog_hz)
            self.watchdog_pending = False
            return False
        if c[C_ENABLE] != self.enable_seen:
            self.enable_seen = c[C_ENABLE]
            if verdict.healthy and not self.watchdog_pending:
                self.armed, self.why = True, ""
            else:
                self.why = f"enable refused: {verdict.reason}"
        if c[C_STOP] != self.stop_seen:
            self.stop_seen = c[C_STOP]
            if not self.sent.stopped:
                self.stop(fresh)
        return True

    def act(self, d: Decision, r: _Reading, fresh: bool) -> None:
        ctl, lim = self.ctl, self.lim
        if d.send is Send.SPEED:
            if self.cfg.command == "servol":
                T_meas = T_from_ur_pose(r.pose)
                if self.servo_T is None or np.linalg.norm(self.servo_T[:3, 3] - T_meas[:3, 3]) > 0.05:
                    self.servo_T = T_meas
                self.servo_T[:3, 3] += d.twist[:3] * self.period
                self.servo_T[:3, :3] = rotation_from_thetau(d.twist[3:] * self.period) @ self.servo_T[:3, :3]
                ctl.servoL(list(ur_pose_from_T(self.servo_T)), 0.5, 0.5, self.period, self.cfg.servo_lookahead_s,
                           self.cfg.servo_gain)
            else:
                ctl.speedL(list(d.twist), lim.max_linear_accel, 0.0)
            self.sent = SentSoFar(d.twist, stopped=False, stop_cycles=0)
        elif d.send is Send.STOP:
            if not self.sent.stopped:
                self.stop(fresh)
            else:
                # The controller samples its input registers once a cycle: a zero speedL followed at once
                # by another package can be lost. Repeat it while the arm still moves (also kicks the
                # watchdog).
                self.sent = SentSoFar(self.sent.twist, stopped=True, stop_cycles=self.sent.stop_cycles + 1)
                ctl.speedL([0.0] * 6, lim.max_linear_accel, 0.0)
        else:
            ctl.kickWatchdog()

    def stop(self, fresh: bool) -> None:
        """speedStop / servoStop when the state is fresh, else a zero speedL (it does not wait)."""
        ctl, a = self.ctl, self.lim.max_linear_accel
        if fresh:
            (ctl.servoStop if self.cfg.command == "servol" else ctl.speedStop)(a)
        else:
            ctl.speedL([0.0] * 6, a, 0.0)
        self.sent = SentSoFar(np.zeros(6), stopped=True, stop_cycles=0)
        self.servo_T = None

    def publish(self, r: _Reading, verdict: ControllerVerdict) -> None:
        if verdict.healthy:
            status, text = (ArmStatus.READY if self.armed else ArmStatus.DISABLED), self.why
        else:
            status, text = verdict.status, verdict.reason
        self.state.write({S_HEARTBEAT: time.monotonic_ns(), S_RTDE_TS: r.timestamp, S_ADV_NS: r.advanced_ns,
                          S_POSE: r.pose, S_SPEED: r.speed, S_ROBOT_MODE: r.robot_mode, S_SAFETY_MODE: r.safety_mode,
                          S_SAFETY_BITS: r.safety_bits, S_RUNTIME: r.runtime, S_ROBOT_BITS: r.robot_bits,
                          S_ARMED: 1 if self.armed else 0, S_STATUS: _CODE[status], S_SENT: self.sent.twist,
                          S_OVERRUNS: self.overruns, S_CYCLES: self.cycles, S_ENABLE_ACK: self.enable_seen}, text)

    def check_links(self, r: _Reading, fresh: bool) -> None:
        """Exit when the connection is lost (3) or the parent is gone (2, after stopping the arm)."""
        if r.age_s > self.cfg.reconnect_after_s or not self.rcv.isConnected():
            self.state.write({S_CONNECTED: 0}, f"connection lost (state not advancing for {r.age_s:.2f} s); "
                             "restarting client")
            os._exit(3)
        if os.getppid() != self.parent_pid:
            if not self.sent.stopped:
                self.stop(fresh)
            os._exit(2)


# --- the parent-side driver -------------------------------------------------------------------


class URArm:
    """A UR arm through RTDE, implementing :class:`drivers.interfaces.Arm`.

    host: controller address. limits: enforced on every command (speed, acceleration, workspace,
    timeouts). T_tcp_camera: camera pose in the TCP frame (or give T_flange_camera and
    T_flange_tcp, the TCP offset configured on the controller). command: "speedl" or "servol".
    frequency: loop rate (default: 500 Hz for an e-Series, 125 Hz for a CB3, from PolyScope's version).
    watchdog_hz: the controller-side watchdog's minimum input frequency (it stops the program when
    no input arrives for 1/watchdog_hz s). reconnect_after_s: the child exits (and is restarted) when
    the state has not advanced for this long. hang_timeout_s: the supervisor kills a child whose loop
    has not run for this long. restart_backoff_s: (first, max) delay before a restart.
    """

    def __init__(self, host: str, limits: ArmLimits | None = None, *, T_tcp_camera: np.ndarray | None = None,
                 T_flange_camera: np.ndarray | None = None, T_flange_tcp: np.ndarray | None = None,
                 command: str = "speedl", frequency: float | None = None, watchdog_hz: float = 10.0,
                 servo_lookahead_s: float = 0.1, servo_gain: float = 300.0, reconnect_after_s: float = 1.0,
                 hang_timeout_s: float = 1.0, connect_timeout_s: float = 15.0,
                 restart_backoff_s: tuple[float, float] = (0.5, 8.0), ur_flags: int | None = None,
                 verbose: bool = False, start: bool = True) -> None:
        if command not in ("speedl", "servol"):
            raise ValueError(f"URArm: command must be 'speedl' or 'servol', got {command!r}")
        self.host = host
        self.limits = limits or ArmLimits()
        if T_tcp_camera is None and T_flange_camera is not None:
            T_ft = np.eye(4) if T_flange_tcp is None else np.asarray(T_flange_tcp, float)
            R, t = T_ft[:3, :3], T_ft[:3, 3]
            T_tf = np.eye(4)
            T_tf[:3, :3], T_tf[:3, 3] = R.T, -R.T @ t
            T_tcp_camera = T_tf @ np.asarray(T_flange_camera, float)
        self.T_tcp_camera = None if T_tcp_camera is None else np.asarray(T_tcp_camera, float).copy()
        self._cfg = _ChildConfig(host, self.limits, command, frequency, watchdog_hz, servo_lookahead_s, servo_gain,
                                 reconnect_after_s, connect_timeout_s, ur_flags, verbose)
        self.hang_timeout_s = hang_timeout_s
        self.restart_backoff_s = restart_backoff_s
        self._ctx = mp.get_context("spawn")
        self._cmd = _SharedBlock(self._ctx, C_SIZE)
        self._state = _SharedBlock(self._ctx, S_SIZE, 256)
        self._last_state: tuple[list, str] = ([0.0] * S_SIZE, "client process starting")
        self._proc = None
        self._gen = 0
        self._started_ns = 0
        self.restarts = 0
        self.last_exit = ""  # why the last client process ended
        self._closing = threading.Event()
        self._sup: threading.Thread | None = None
        self._plock = threading.Lock()
        if start:
            self.start()

    # --- lifecycle ---------------------------------------------------------------------------
    def start(self) -> None:
        if self._sup is not None:
            return
        self._spawn()
        self._sup = threading.Thread(target=self._supervise, name="URArm-supervisor", daemon=True)
        self._sup.start()

    def _spawn(self) -> None:
        self._gen += 1
        # fresh shared blocks for every client process: a killed one cannot leave them half-written
        self._cmd = _SharedBlock(self._ctx, C_SIZE)
        self._state = _SharedBlock(self._ctx, S_SIZE, 256)
        self._last_state = ([0.0] * S_SIZE, "client process starting")
        p = self._ctx.Process(target=_child_main, name=f"URArm-{self.host}-{self._gen}", daemon=True,
                              args=(self._cfg, self._cmd, self._state, self._gen, os.getpid()))
        p.start()
        self._proc, self._started_ns = p, time.monotonic_ns()

    def _supervise(self) -> None:
        backoff = self.restart_backoff_s[0]
        while not self._closing.is_set():
            p = self._proc
            if p is not None and not p.is_alive():
                code = p.exitcode
                why = self._snapshot()[1]
                self.last_exit = f"client process exited with code {code}" + (f" ({why})" if why else "")
                ran_s = (time.monotonic_ns() - self._started_ns) * 1e-9
                if ran_s > 10.0:
                    backoff = self.restart_backoff_s[0]
                if self._closing.wait(backoff):
                    return
                backoff = min(backoff * 2, self.restart_backoff_s[1])
                with self._plock:
                    if self._closing.is_set():
                        return
                    self.restarts += 1
                    self._spawn()
                continue
            if p is not None:
                s, _ = self._snapshot()
                gen, hb, busy = s[S_GEN], s[S_HEARTBEAT], s[S_BUSY_UNTIL]
                now = time.monotonic_ns()
                if gen == self._gen and now > max(hb + self.hang_timeout_s * 1e9, busy) \
                        and now - self._started_ns > self.hang_timeout_s * 1e9:
                    self.last_exit = "client process not responding: killed"
                    p.kill()
                    p.join(2.0)
            self._closing.wait(0.02)

    def close(self, timeout_s: float = 3.0) -> None:
        """Stop the arm, stop the control script, end the client process."""
        self._closing.set()
        with self._plock:
            p = self._proc
            self._cmd.write({C_CLOSE: 1})
            if p is not None:
                p.join(timeout_s)
                if p.is_alive():
                    p.kill()
                    p.join(2.0)
        if self._sup is not None:
            self._sup.join(2.0)

    def __enter__(self) -> "URArm":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- state -------------------------------------------------------------------------------
    def _snapshot(self) -> tuple[list, str]:
        got = self._state.read()
        if got is None:  # the client died or stopped mid-write: the old snapshot ages out (heartbeat)
            return self._last_state
        self._last_state = got
        return got

    def state(self) -> ArmState:
        s, why = self._snapshot()
        now = time.monotonic_ns()
        T = T_from_ur_pose(s[S_POSE:S_POSE + 6])
        twist = np.array(s[S_SPEED:S_SPEED + 6])
        ts = int(s[S_ADV_NS])

        def st(status: ArmStatus, reason: str) -> ArmState:
            return ArmState(ts, T, twist, status, reason)

        p = self._proc
        if p is None or not p.is_alive() or s[S_GEN] != self._gen:
            return st(ArmStatus.DISCONNECTED, self.last_exit or "client process starting")
        if not s[S_CONNECTED]:
            extra = f" (after: {self.last_exit})" if self.restarts and self.last_exit else ""
            return st(ArmStatus.DISCONNECTED, (why or "connecting") + extra)
        if now - s[S_HEARTBEAT] > self.hang_timeout_s * 1e9 and now > s[S_BUSY_UNTIL]:
            return st(ArmStatus.DISCONNECTED, "client process not responding")
        age = (now - s[S_ADV_NS]) * 1e-9
        if age > self.limits.state_timeout_s:
            return st(ArmStatus.STALE, f"RTDE timestamp has not advanced for {age:.3f} s")
        status = _STATUSES[int(s[S_STATUS])]
        if status is ArmStatus.DISABLED and self.restarts and not why.startswith("enable refused") \
                and why == "disabled: call enable()":
            why = f"disabled after a client restart ({self.last_exit}): call enable()"
        return st(status, why if status is not ArmStatus.READY else "")

    def controller_info(self) -> dict:
        """Raw controller fields of the newest state (modes, bits, loop figures)."""
        s, why = self._snapshot()
        return {"robot_mode": int(s[S_ROBOT_MODE]), "safety_mode": int(s[S_SAFETY_MODE]),
                "safety_status_bits": int(s[S_SAFETY_BITS]), "runtime_state": int(s[S_RUNTIME]),
                "robot_status_bits": int(s[S_ROBOT_BITS]), "rtde_timestamp": s[S_RTDE_TS],
                "frequency": s[S_FREQ], "overruns": int(s[S_OVERRUNS]), "cycles": int(s[S_CYCLES]),
                "sent_twist": s[S_SENT:S_SENT + 6], "restarts": self.restarts, "reason": why}

    def wait_connected(self, timeout_s: float = 15.0) -> bool:
        """Wait until the client is connected and the state is fresh (any status but DISCONNECTED/STALE)."""
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self.state().status not in (ArmStatus.DISCONNECTED, ArmStatus.STALE):
                return True
            time.sleep(0.02)
        return False

    def wait_status(self, status: ArmStatus, timeout_s: float) -> bool:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            if self.state().status is status:
                return True
            time.sleep(0.01)
        return False

    # --- motion ------------------------------------------------------------------------------
    def speed_base(self, twist_base: np.ndarray, expires_ns: int | None = None) -> bool:
        """Stream one TCP twist (v, w) in the base frame. Refused (False) unless READY, or if not finite.
        The client process clamps, ramps and limits it to the workspace; it stops the arm when no new
        command arrives for limits.command_timeout_s, or once time.monotonic_ns() passes expires_ns
        (the moment the data behind the command becomes too old), whichever comes first."""
        tw = np.asarray(twist_base, dtype=float).reshape(6)
        if not np.all(np.isfinite(tw)):
            return False
        if self.state().status is not ArmStatus.READY:
            return False
        return self._send_base(tw, expires_ns)

    def _send_base(self, tw: np.ndarray, expires_ns: int | None) -> bool:
        """Write a finite base twist for the client process; the caller checked READY."""
        now = time.monotonic_ns()
        if expires_ns is not None and not (math.isfinite(expires_ns) and expires_ns > now):
            return False  # already too old (or no valid expiry): never start a motion from it
        cmd = self._cmd  # written only by this process: reading its own fields needs no protocol
        cmd.write({C_TWIST: tw, C_TNS: now, C_EXPIRES: 0 if expires_ns is None else int(expires_ns),
                   C_SEQ: cmd.arr[C_SEQ] + 1})
        return True

    def speed_camera(self, twist_camera: np.ndarray, expires_ns: int | None = None) -> bool:
        """Stream a camera twist (v, w) expressed in the camera frame (needs T_tcp_camera), converted
        with the measured TCP pose; see :func:`camera_twist_to_base` and :meth:`speed_base`."""
        if self.T_tcp_camera is None:
            raise ValueError("URArm.speed_camera needs T_tcp_camera (or T_flange_camera) at construction")
        return self._speed_in_frame(twist_camera, self.T_tcp_camera, expires_ns)

    def speed_tool(self, twist_tool: np.ndarray, expires_ns: int | None = None) -> bool:
        """Stream a TCP twist (v, w) expressed in the TCP (tool) frame, rotated to the base frame with
        the measured TCP pose."""
        return self._speed_in_frame(twist_tool, np.eye(4), expires_ns)

    def _speed_in_frame(self, twist: np.ndarray, T_tcp_frame: np.ndarray, expires_ns: int | None) -> bool:
        """A twist of the frame T_tcp_frame (in that frame) -> speed_base; refused (False) when
        non-finite or when the arm is not READY."""
        tw = np.asarray(twist, dtype=float).reshape(6)
        if not np.all(np.isfinite(tw)):
            return False
        st = self.state()
        if st.status is not ArmStatus.READY:
            return False
        tw_base = camera_twist_to_base(tw, st.T_base_tcp, T_tcp_frame)
        if not np.all(np.isfinite(tw_base)):
            return False
        return self._send_base(tw_base, expires_ns)

    def stop(self) -> None:
        """Decelerate to rest (speedStop / servoStop) and forget the last command."""
        a = self._cmd.arr
        self._cmd.write({C_TWIST: [0.0] * 6, C_SEQ: a[C_SEQ] + 1, C_TNS: 0, C_EXPIRES: 0, C_STOP: a[C_STOP] + 1})

    def enable(self, timeout_s: float = 10.0, power_on: bool = False) -> bool:
        """Operator re-enable: unlock a protective stop through the dashboard if needed, restart the
        control script if it is not running, then arm the driver once the state is fresh and healthy.
        With power_on=True also powers the arm on and releases the brakes (after an emergency stop
        has been released). Returns True when READY; the reason is in state().reason otherwise."""
        end = time.monotonic() + timeout_s
        if not self.wait_connected(max(0.0, end - time.monotonic())):
            return False
        info = self.controller_info()
        try:
            if info["safety_status_bits"] & SAFETY_BITS_ESTOP:
                return False
            if (info["safety_status_bits"] & SafetyStatusBit.PROTECTIVE_STOPPED
                    or info["safety_mode"] == SafetyMode.PROTECTIVE_STOP):
                with Dashboard(self.host) as db:
                    while time.monotonic() < end:
                        reply = db.send("unlock protective stop")
                        if "releasing" in reply.lower():
                            break
                        time.sleep(0.2)
                    db.send("close safety popup")
                if not self._wait(lambda i: not (i["safety_status_bits"] & SafetyStatusBit.PROTECTIVE_STOPPED), end):
                    return False
            if power_on and info["robot_mode"] != RobotMode.RUNNING:
                with Dashboard(self.host) as db:
                    db.send("power on")
                    time.sleep(0.5)
                    db.send("brake release")
                if not self._wait(lambda i: i["robot_mode"] == RobotMode.RUNNING, end):
                    return False
        except OSError:
            return False
        if self.controller_info()["runtime_state"] != RuntimeState.PLAYING:
            self._cmd.add(C_REUPLOAD)
            if not self._wait(lambda i: i["runtime_state"] == RuntimeState.PLAYING, end):
                return False
            time.sleep(0.05)  # let the child arm the watchdog again
        while time.monotonic() < end:
            want = self._cmd.add(C_ENABLE)
            t1 = time.monotonic() + 0.5
            while time.monotonic() < min(t1, end):
                s, _ = self._snapshot()
                if s[S_ENABLE_ACK] >= want:
                    break
                time.sleep(0.005)
            if self.state().status is ArmStatus.READY:
                return True
            time.sleep(0.05)
        return False

    def _wait(self, pred, end: float) -> bool:
        while time.monotonic() < end:
            if pred(self.controller_info()) and self.state().status is not ArmStatus.STALE:
                return True
            time.sleep(0.02)
        return False


def read_status(host: str, timeout_s: float = 10.0) -> dict:
    """One-shot status of a controller (no control script is uploaded): pose, speed, modes, from
    RTDE in a spawned process (the client may crash its process), plus dashboard replies.
    Raises ConnectionError if the controller cannot be reached."""
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_status_child, args=(host, q), daemon=True)
    p.start()
    try:
        res = q.get(timeout=timeout_s)
    except Exception:  # noqa: BLE001 - queue.Empty
        res = {"error": f"no answer from {host} within {timeout_s} s"}
    finally:
        p.join(1.0)
        if p.is_alive():
            p.kill()
            p.join(1.0)
    if "error" in res:
        raise ConnectionError(res["error"])
    return res


def _status_child(host: str, q) -> None:
    out: dict = {}
    try:
        with Dashboard(host, 3.0) as db:
            for key, c in (("polyscope", "PolyscopeVersion"), ("robotmode", "robotmode"),
                           ("safetystatus", "safetystatus"), ("programstate", "programState")):
                out[key] = db.send(c)
        import rtde_receive

        r = rtde_receive.RTDEReceiveInterface(host, -1.0, STATE_VARIABLES)
        t0 = r.getTimestamp()
        time.sleep(0.1)
        out.update(timestamp=r.getTimestamp(), advancing=r.getTimestamp() != t0, tcp_pose=list(r.getActualTCPPose()),
                   tcp_speed=list(r.getActualTCPSpeed()), robot_mode=r.getRobotMode(),
                   safety_mode=r.getSafetyMode(), safety_status_bits=r.getSafetyStatusBits(),
                   runtime_state=r.getRuntimeState(), robot_status_bits=r.getRobotStatus())
        q.put(out)
    except Exception as e:  # noqa: BLE001 - reported to the parent
        q.put({"error": f"cannot read status from {host}: {e}"})
    q.close()
    q.join_thread()  # flush the queue's feeder thread before the hard exit
    os._exit(0)
