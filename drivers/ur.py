"""Universal Robots arm through RTDE (the ``ur-rtde`` client), with a supervised client process.

Layout::

    parent process (your code)                     child process (spawned, supervised)
    URArm.speed_base / speed_camera --shared mem--> fixed-rate loop at the controller rate:
    URArm.state()  <--------------shared mem------    read RTDE state, check health,
    supervisor thread: restarts a dead or hung        clamp speed / acceleration / workspace,
    child (with back-off); after a restart the         speedL (or servoL) / speedStop,
    arm is DISABLED until enable()                     kick the controller watchdog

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

RUNTIME_PLAYING = 2
ROBOT_MODE_RUNNING = 7
SAFETY_BIT_PROTECTIVE = 1 << 2
SAFETY_BITS_ESTOP = (1 << 5) | (1 << 6) | (1 << 7)
# recovery (3), safeguard stop (4), violation (8), fault (9), stopped due to safety (10)
SAFETY_BITS_OTHER_STOP = (1 << 3) | (1 << 4) | (1 << 8) | (1 << 9) | (1 << 10)
SAFETY_MODES_OK = (1, 2)  # NORMAL, REDUCED; any other safety mode disarms the driver
SAFETY_MODE_NAMES = {3: "protective stop", 4: "recovery", 5: "safeguard stop", 6: "system emergency stop",
                     7: "robot emergency stop", 8: "violation", 9: "fault", 10: "validate joint id",
                     11: "undefined safety mode", 12: "automatic mode safeguard stop",
                     13: "system three-position enabling stop"}

STATE_VARIABLES = ["timestamp", "actual_TCP_pose", "actual_TCP_speed", "robot_mode", "safety_mode",
                   "safety_status_bits", "runtime_state", "robot_status_bits"]


# --- motion limits ----------------------------------------------------------------------------


def limit_workspace(twist: np.ndarray, position: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                    brake_accel: float) -> np.ndarray:
    """Limit each linear component moving towards a wall of the box [lo, hi] to the braking curve
    sqrt(2 a d) (d = distance to that wall; 0 on or beyond it). Motion back into the box is kept."""
    out = np.array(twist, dtype=float)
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
    """Fixed-rate loop around the ur-rtde client. Exit codes: 0 closed, 2 parent gone,
    3 connection lost / state stale, 4 could not connect."""
    import signal

    # Ctrl-C in the terminal reaches every process of the group: this one must not die on it with
    # the arm moving; the parent's close() stops the arm and ends this loop in order
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    from servocell.drivers.realtime import raise_priority

    raise_priority()  # before ur-rtde starts its threads: they inherit it
    lim = cfg.limits
    start_ns = time.monotonic_ns()

    why_now = ""
    state.write({S_GEN: generation, S_CONNECTED: 0, S_ARMED: 0, S_STATUS: _CODE[ArmStatus.DISCONNECTED],
                 S_HEARTBEAT: start_ns, S_BUSY_UNTIL: start_ns + cfg.connect_timeout_s * 1e9}, "connecting")
    c0 = None
    while c0 is None:
        c0 = cmd.read()
    c = c0[0]
    enable_seen, stop_seen, reupload_seen = c[C_ENABLE], c[C_STOP], c[C_REUPLOAD]
    last_cmd = c
    try:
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
    except Exception as e:  # noqa: BLE001 - reported through shared memory, then exit
        state.write({S_BUSY_UNTIL: 0}, f"cannot connect to {cfg.host}: {e}")
        os._exit(4)

    period = 1.0 / freq
    lo, hi = np.asarray(lim.workspace_min, float), np.asarray(lim.workspace_max, float)
    sent = np.zeros(6)
    stopped = True  # no motion commanded since the last stop
    armed = False
    last_ts, last_adv = -1.0, time.monotonic_ns()
    servo_T = None
    overruns = 0
    cycles = 0
    watchdog_pending = False
    why = "disabled: call enable()"
    deadline = time.monotonic()
    state.write({S_FREQ: freq, S_CONNECTED: 1, S_BUSY_UNTIL: 0, S_HEARTBEAT: time.monotonic_ns()})

    stop_cycles = [0]  # cycles since the last stop

    def do_stop(fresh: bool) -> None:
        nonlocal stopped, servo_T
        if fresh:
            if cfg.command == "servol":
                ctl.servoStop(lim.max_linear_accel)
            else:
                ctl.speedStop(lim.max_linear_accel)
        else:  # a zero speedL does not wait for an answer
            ctl.speedL([0.0] * 6, lim.max_linear_accel, 0.0)
        sent[:] = 0.0
        servo_T = None
        stopped = True
        stop_cycles[0] = 0

    while True:
        cycles += 1
        now = time.monotonic_ns()
        ts = rcv.getTimestamp()
        pose = np.asarray(rcv.getActualTCPPose(), float)
        speed = np.asarray(rcv.getActualTCPSpeed(), float)
        robot_mode, safety_mode = rcv.getRobotMode(), rcv.getSafetyMode()
        safety_bits, runtime = rcv.getSafetyStatusBits(), rcv.getRuntimeState()
        robot_bits = rcv.getRobotStatus()
        if ts != last_ts:
            last_ts, last_adv = ts, now
        state_age = (now - last_adv) * 1e-9
        # --- health
        status, why_now = None, ""
        if int(safety_bits) & SAFETY_BITS_ESTOP or safety_mode in (6, 7):
            status, why_now = ArmStatus.EMERGENCY_STOP, "emergency stop"
        elif int(safety_bits) & SAFETY_BIT_PROTECTIVE or safety_mode == 3:
            status, why_now = ArmStatus.PROTECTIVE_STOP, "protective stop"
        elif int(safety_bits) & SAFETY_BITS_OTHER_STOP or (safety_mode not in SAFETY_MODES_OK and safety_mode != 0):
            # safeguard stop, recovery, violation, fault: the robot may resume by itself when the
            # cause clears (a light curtain); the driver must not: it waits for enable()
            status, why_now = ArmStatus.PROTECTIVE_STOP, (
                f"safety: {SAFETY_MODE_NAMES.get(int(safety_mode), f'safety mode {safety_mode}')}"
                f" (safety status bits {int(safety_bits):#x})")
        elif state_age > lim.state_timeout_s:
            status, why_now = ArmStatus.STALE, f"RTDE timestamp has not advanced for {state_age:.3f} s"
        elif runtime != RUNTIME_PLAYING:
            status, why_now = ArmStatus.PROGRAM_NOT_RUNNING, f"control program not running (runtime_state {runtime})"
        elif robot_mode != ROBOT_MODE_RUNNING:
            status, why_now = ArmStatus.DISABLED, f"robot mode {robot_mode} (not RUNNING)"
        # speedStop / servoStop wait for the controller's "done" (up to 300 s in ur-rtde): use them only
        # when the state advanced within the last few cycles, else stop with a zero speedL (no wait)
        fresh = state_age <= min(lim.state_timeout_s, 3.5 * period)
        if status is not None and armed:
            armed = False
            why = f"disabled after {status.value}: {why_now}"
        # --- commands from the parent
        got = cmd.read(tries=50)
        if got is not None:  # else the parent is mid-write: keep the previous command (it ages out)
            last_cmd = got[0]
        c = last_cmd
        seq, t_ns, expires_ns = c[C_SEQ], c[C_TNS], c[C_EXPIRES]
        twist = np.array(c[C_TWIST:C_TWIST + 6])
        enable_req, stop_req, reupload_req, close_req = c[C_ENABLE], c[C_STOP], c[C_REUPLOAD], c[C_CLOSE]
        if close_req:
            try:
                if not stopped:
                    do_stop(fresh)
                ctl.stopScript()
                ctl.disconnect()
                rcv.disconnect()
            finally:
                os._exit(0)
        if reupload_req != reupload_seen:
            reupload_seen = reupload_req
            if runtime != RUNTIME_PLAYING and state_age <= lim.state_timeout_s \
                    and status in (ArmStatus.PROGRAM_NOT_RUNNING, None):
                state.write({S_BUSY_UNTIL: time.monotonic_ns() + 3e9})
                ctl.reuploadScript()
                watchdog_pending = True
                state.write({S_BUSY_UNTIL: 0})
        if watchdog_pending and runtime == RUNTIME_PLAYING and fresh:  # setWatchdog waits for "done"
            ctl.setWatchdog(cfg.watchdog_hz)
            watchdog_pending = False
            continue  # re-read the state after a blocking call
        if enable_req != enable_seen:
            enable_seen = enable_req
            if status is None and not watchdog_pending:
                armed, why = True, ""
            else:
                why = f"enable refused: {why_now}"
        if stop_req != stop_seen:
            stop_seen = stop_req
            if not stopped:
                do_stop(fresh)
        # --- what to send
        cmd_age = (now - t_ns) * 1e-9
        want = None
        # a command runs for a whole cycle: not one that would end after its data is too old
        expired = expires_ns > 0 and now + period * 1e9 > expires_ns
        if armed and seq > 0 and t_ns >= start_ns and cmd_age <= lim.command_timeout_s and not expired \
                and np.all(np.isfinite(twist)):
            want = clamp_twist(twist, lim.max_linear_speed, lim.max_angular_speed)
        if want is None:
            if not stopped:
                do_stop(fresh)
            elif stop_cycles[0] < 10 or float(np.abs(speed).max()) > 1e-4:
                # The controller samples its input registers once a cycle: a zero speedL followed at once
                # by another package can be lost. Repeat it while the arm still moves (also kicks the
                # watchdog).
                stop_cycles[0] += 1
                ctl.speedL([0.0] * 6, lim.max_linear_accel, 0.0)
            else:
                ctl.kickWatchdog()
        else:
            want = limit_workspace(want, pose[:3], lo, hi, 0.5 * lim.max_linear_accel)
            out = ramp(sent, want, lim.max_linear_accel * period, lim.max_angular_accel * period)
            if cfg.command == "servol":
                T_meas = T_from_ur_pose(pose)
                if servo_T is None or np.linalg.norm(servo_T[:3, 3] - T_meas[:3, 3]) > 0.05:
                    servo_T = T_meas
                servo_T[:3, 3] += out[:3] * period
                servo_T[:3, :3] = rotation_from_thetau(out[3:] * period) @ servo_T[:3, :3]
                target = list(ur_pose_from_T(servo_T))
                ctl.servoL(target, 0.5, 0.5, period, cfg.servo_lookahead_s, cfg.servo_gain)
            else:
                ctl.speedL(list(out), lim.max_linear_accel, 0.0)
            sent = out
            stopped = False
        # --- publish
        status_code = _CODE[status] if status is not None else _CODE[ArmStatus.READY if armed else ArmStatus.DISABLED]
        state.write({S_HEARTBEAT: time.monotonic_ns(), S_RTDE_TS: ts, S_ADV_NS: last_adv, S_POSE: pose,
                     S_SPEED: speed, S_ROBOT_MODE: robot_mode, S_SAFETY_MODE: safety_mode,
                     S_SAFETY_BITS: safety_bits, S_RUNTIME: runtime, S_ROBOT_BITS: robot_bits,
                     S_ARMED: 1 if armed else 0, S_STATUS: status_code, S_SENT: sent, S_OVERRUNS: overruns,
                     S_CYCLES: cycles, S_ENABLE_ACK: enable_seen}, why_now if status is not None else why)
        # --- lost connection / parent gone
        if state_age > cfg.reconnect_after_s or not rcv.isConnected():
            state.write({S_CONNECTED: 0}, f"connection lost (state not advancing for {state_age:.2f} s); "
                        "restarting client")
            os._exit(3)
        if os.getppid() != parent_pid:
            if not stopped:
                do_stop(fresh)
            os._exit(2)
        # --- wait for the next period
        deadline += period
        delay = deadline - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        else:
            overruns += 1
            if delay < -5 * period:
                deadline = time.monotonic()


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
        return self.speed_base(camera_twist_to_base(tw, st.T_base_tcp, T_tcp_frame), expires_ns)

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
            if info["safety_status_bits"] & SAFETY_BIT_PROTECTIVE or info["safety_mode"] == 3:
                with Dashboard(self.host) as db:
                    while time.monotonic() < end:
                        reply = db.send("unlock protective stop")
                        if "releasing" in reply.lower():
                            break
                        time.sleep(0.2)
                    db.send("close safety popup")
                if not self._wait(lambda i: not (i["safety_status_bits"] & SAFETY_BIT_PROTECTIVE), end):
                    return False
            if power_on and info["robot_mode"] != ROBOT_MODE_RUNNING:
                with Dashboard(self.host) as db:
                    db.send("power on")
                    time.sleep(0.5)
                    db.send("brake release")
                if not self._wait(lambda i: i["robot_mode"] == ROBOT_MODE_RUNNING, end):
                    return False
        except OSError:
            return False
        if self.controller_info()["runtime_state"] != RUNTIME_PLAYING:
            self._cmd.add(C_REUPLOAD)
            if not self._wait(lambda i: i["runtime_state"] == RUNTIME_PLAYING, end):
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
