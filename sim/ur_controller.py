"""A Universal Robots controller emulator that the real ur-rtde client talks to.

Run as its own process (the ur-rtde constructors hold the GIL, so a client in the same process
would deadlock)::

    python -m servocell.sim.ur_controller --host 127.0.0.2 [--version 5.11.1] [--control-port 30100]

Serves on ``--host``:
- RTDE (TCP 30004): protocol version, controller version, output / input recipes (``NOT_FOUND`` for
  unknown names), start / pause, data packages at the controller rate (500 Hz for 5.x, 125 Hz for
  3.x) or the lower frequency a client asks for;
- dashboard (TCP 29999): the commands ur-rtde and an operator use (see ``_dashboard_reply``);
- script port (TCP 30003): accepts an uploaded ``def ...(): ... end`` program and "plays" it. The
  uploaded ur-rtde control script is not interpreted: the emulator implements its command handshake
  on ``input_int_register_0`` / ``output_int_register_0`` (1 ready, 2 done) for speedL, servoL,
  moveL, stopL, speedStop, servoStop, setWatchdog, triggerProtectiveStop and stopScript;
- a control channel for tests (TCP ``--control-port``, one text line per command, one JSON line
  back): ``state``, ``drop_connection [s]``, ``freeze_stream [s] [silent|stale]``, ``unfreeze``,
  ``protective_stop``, ``emergency_stop``, ``release_emergency_stop``, ``stop_program``,
  ``set_pose x y z rx ry rz``, ``cmd_stats``, ``reset_stats``, ``quit``.

The arm is a :class:`sim.arm.SimArm` (a kinematic TCP model), stepped in real time by the
controller tick. Joint values are not modelled (``actual_q`` is a constant).
When the controller-side watchdog (``setWatchdog``) sees no input package for longer than its
period, the program is stopped and the arm brought to rest, as on the real controller.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import os
import re
import socket
import struct
import sys
import threading
import time

import numpy as np

from servocell.drivers.interfaces import ArmLimits, ArmStatus
from servocell.drivers.ur import RobotMode, RuntimeState, SafetyMode, SafetyStatusBit
from servocell.servo.geometry import T_from_ur_pose, thetau_from_rotation, ur_pose_from_T
from servocell.sim import rtde_protocol as rp
from servocell.sim.arm import SimArm

RTDE_PORT, DASHBOARD_PORT, SCRIPT_PORT, CONTROL_PORT = 30004, 29999, 30003, 30100

# the controller's codes: drivers.ur's RobotMode, SafetyMode, RuntimeState, SafetyStatusBit (UR's published values)
ESTOP_MODE = SafetyMode.ROBOT_EMERGENCY_STOP  # an injected emergency stop: the pendant's button


# command ids of the ur-rtde control script
CMD_MOVEL, CMD_SPEEDL, CMD_SPEEDSTOP, CMD_SERVOSTOP, CMD_SERVOL = 3, 10, 15, 16, 24
CMD_PSTOP, CMD_STOPL, CMD_STOPJ, CMD_SETWATCHDOG, CMD_STOPSCRIPT = 31, 33, 34, 35, 255
RT_COMMANDS = {24, 11, 9, 10, 6, 25, 26, 27, 38, 58}  # processed every cycle, answered "ready"

Q_CONST = (0.0, -1.5708, 1.5708, -1.5708, -1.5708, 0.0)


def _default_value(rtde_type: str):
    f = rp.TYPE_FORMATS[rtde_type]
    zero = 0.0 if f[-1] == "d" else False if f[-1] == "?" else 0
    return (zero,) * int(f[:-1]) if len(f) > 1 else zero


_DEFAULT_OUTPUTS = {name: _default_value(t) for name, t in rp.OUTPUTS.items()}
_OUT_INT_NAMES = [f"output_int_register_{i}" for i in range(48)]
_OUT_DOUBLE_NAMES = [f"output_double_register_{i}" for i in range(48)]


def _name(codes, value: int) -> str:
    """The name of a controller code, as the dashboard prints it (the number if unknown)."""
    try:
        return codes(value).name
    except ValueError:
        return str(value)


def _parse_version(s: str) -> tuple[int, int, int, int]:
    parts = [int(p) for p in s.split(".")]
    parts += [0] * (4 - len(parts))
    if parts[3] == 0:
        parts[3] = 108318 if parts[0] >= 5 else 106176
    return tuple(parts[:4])  # type: ignore[return-value]


class ControllerState:
    """The emulated controller: its modes, registers, program and arm. Every access holds ``lock``."""

    def __init__(self, version: tuple[int, int, int, int], pose: np.ndarray, pstop_cooldown_s: float,
                 rate_hz: float) -> None:
        self.lock = threading.RLock()
        self.version = version
        self.rate_hz = rate_hz
        self.dt = 1.0 / rate_hz
        # the controller's own limits (hardware), not the driver's
        self.base_limits = ArmLimits(max_linear_speed=3.0, max_angular_speed=3.14, max_linear_accel=10.0,
                                     max_angular_accel=10.0, workspace_min=(-10, -10, -10), workspace_max=(10, 10, 10))
        self.arm = SimArm(T_from_ur_pose(pose), limits=self.base_limits)
        self.pstop_cooldown_s = pstop_cooldown_s
        self.t0 = time.monotonic()
        self.timestamp = 0.0
        self.robot_mode = RobotMode.RUNNING
        self.safety_mode = SafetyMode.NORMAL
        self.runtime_state = RuntimeState.STOPPED
        self.pstop_time = 0.0
        self.estop = False
        self.in_int = [0] * 48
        self.in_double = [0.0] * 48
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self.script_uploaded = False
        self.executing = False
        self.mode = "idle"  # idle | speed | servo | move
        self.servo = None  # (pose T, time, lookahead, gain)
        self.move = None  # (T target, v, a)
        self.watchdog_period = 0.0  # 0 = not armed
        self.last_input_time = time.monotonic()
        self.watchdog_trips = 0
        self.events: collections.deque = collections.deque(maxlen=50)
        self.counts: collections.Counter = collections.Counter()
        self.speedl_arrivals: collections.deque = collections.deque(maxlen=200000)
        # when the program last executed a moving speedL, and the first stop (zero speedL, speedStop,
        # stopL...) after it: monotonic ns, comparable with the cell's stamps on this host
        self.last_motion_cmd_ns = 0
        self.stop_cmd_ns = 0
        self.freeze_mode = ""  # "" | silent | stale
        self.freeze_until = 0.0
        self.frozen_values: dict | None = None
        self.refuse_until = 0.0

    # --- helpers (lock held) -----------------------------------------------------------------
    def log(self, msg: str) -> None:
        self.events.append(f"{self.timestamp:.3f} {msg}")

    def halt(self, decel: float | None = None) -> None:
        """Bring the arm to rest with a deceleration (m/s^2 and rad/s^2)."""
        a = float(decel) if decel and decel > 0 else self.base_limits.max_linear_accel
        self.arm.limits = dataclasses.replace(self.base_limits, max_linear_accel=a, max_angular_accel=a)
        self.arm.stop()
        self.mode, self.servo, self.move = "idle", None, None

    def stop_program(self, why: str) -> None:
        if self.runtime_state == RuntimeState.PLAYING:
            self.log(f"program stopped: {why}")
        self.runtime_state = RuntimeState.STOPPED
        self.executing = False
        self.watchdog_period = 0.0
        self.halt()

    def start_program(self) -> bool:
        if self.safety_mode != SafetyMode.NORMAL or self.robot_mode != RobotMode.RUNNING:
            self.log("program not started: robot not ready")
            return False
        self.runtime_state = RuntimeState.PLAYING
        self.executing = False
        self.watchdog_period = 0.0
        self.out_int[:3] = [1, 0, 0]
        self.halt()
        self.log("program playing")
        return True

    def protective_stop(self, why: str) -> None:
        self.safety_mode = SafetyMode.PROTECTIVE_STOP
        self.pstop_time = time.monotonic()
        self.arm.fault(ArmStatus.PROTECTIVE_STOP, why)
        self.stop_program(f"protective stop ({why})")
        self.log(f"protective stop: {why}")

    def emergency_stop(self) -> None:
        self.estop = True
        self.safety_mode = ESTOP_MODE
        self.arm.fault(ArmStatus.EMERGENCY_STOP, "emergency stop")
        self.stop_program("emergency stop")
        self.robot_mode = RobotMode.POWER_OFF

    def safety_status_bits(self) -> int:
        bits = SafetyStatusBit(0)
        if self.safety_mode == SafetyMode.NORMAL:
            bits |= SafetyStatusBit.NORMAL_MODE
        if self.safety_mode == SafetyMode.PROTECTIVE_STOP:
            bits |= SafetyStatusBit.PROTECTIVE_STOPPED
        if self.estop:
            bits |= SafetyStatusBit.ROBOT_EMERGENCY_STOPPED | SafetyStatusBit.EMERGENCY_STOPPED
        return int(bits)

    def robot_status_bits(self) -> int:
        bits = 0
        if self.robot_mode >= RobotMode.IDLE:
            bits |= 1 << 0
        if self.runtime_state == RuntimeState.PLAYING:
            bits |= 1 << 1
        return bits

    def tcp_pose(self) -> list[float]:
        return list(ur_pose_from_T(self.arm.T_base_tcp))

    # --- inputs ------------------------------------------------------------------------------
    def apply_inputs(self, values: dict) -> None:
        now = time.monotonic()
        self.last_input_time = now
        self.counts["input_packages"] += 1
        for name, v in values.items():
            if name.startswith("input_int_register_"):
                self.in_int[int(name.rsplit("_", 1)[1])] = int(v)
            elif name.startswith("input_double_register_"):
                self.in_double[int(name.rsplit("_", 1)[1])] = float(v)
        if values.get("input_int_register_0") == CMD_SPEEDL:
            self.speedl_arrivals.append(now)

    # --- the control script's main loop, one controller cycle ----------------------------------
    def script_cycle(self) -> None:
        if self.runtime_state != RuntimeState.PLAYING:
            return
        cmd = self.in_int[0]
        if cmd in RT_COMMANDS:
            self.process(cmd)
            if self.runtime_state == RuntimeState.PLAYING:
                self.out_int[0] = 1
        elif cmd == 0:
            if self.mode == "move" and self.move is not None and self.move[3]:
                return  # a blocking moveL is still executing
            self.executing = False
            self.out_int[0] = 1
        elif not self.executing:
            self.executing = True
            done = self.process(cmd)
            if done and self.runtime_state == RuntimeState.PLAYING:
                self.out_int[0] = 2

    def process(self, cmd: int) -> bool:
        """Execute one command; returns True when it is done at once."""
        d = self.in_double
        self.counts[f"cmd_{cmd}"] += 1
        if cmd == CMD_SPEEDL:
            a = d[6] if d[6] > 0 else 0.25
            self.arm.limits = dataclasses.replace(self.base_limits, max_linear_accel=a, max_angular_accel=a)
            self.mode, self.servo, self.move = "speed", None, None
            self.arm.speed_base(np.array(d[0:6]))
            if any(d[0:6]):
                self.last_motion_cmd_ns = time.monotonic_ns()
            else:
                self._mark_stop_cmd()
        elif cmd == CMD_SERVOL:
            self.mode, self.move = "servo", None
            self.servo = (T_from_ur_pose(d[0:6]), d[8], d[9], d[10])
        elif cmd == CMD_MOVEL:
            v = d[6] if d[6] > 0 else 0.25
            a = d[7] if d[7] > 0 else 1.2
            blocking = self.in_int[1] == 0
            self.mode, self.servo = "move", None
            self.move = (T_from_ur_pose(d[0:6]), v, a, blocking)
            self.log(f"moveL to {d[0:6]}")
            return not blocking
        elif cmd in (CMD_SPEEDSTOP, CMD_SERVOSTOP, CMD_STOPL, CMD_STOPJ):
            self.halt(d[0])
            self._mark_stop_cmd()
        elif cmd == CMD_SETWATCHDOG:
            f = d[0]
            self.watchdog_period = 1.0 / f if f > 0 else 0.0
            self.last_input_time = time.monotonic()
            self.log(f"watchdog armed at {f} Hz")
        elif cmd == CMD_PSTOP:
            self.protective_stop("triggerProtectiveStop")
            return False
        elif cmd == CMD_STOPSCRIPT:
            self.stop_program("stopScript")
            return False
        else:
            self.log(f"command {cmd} not emulated (answered done)")
        return True

    def _mark_stop_cmd(self) -> None:
        if self.stop_cmd_ns < self.last_motion_cmd_ns:
            self.stop_cmd_ns = time.monotonic_ns()

    def motion_cycle(self) -> None:
        arm = self.arm
        if self.mode == "servo" and self.servo is not None:
            T_t, _t, lookahead, gain = self.servo
            T = arm.T_base_tcp
            tau = max(lookahead, 2 * self.dt)  # first-order tracking with the lookahead time constant
            v = (T_t[:3, 3] - T[:3, 3]) / tau
            w = thetau_from_rotation(T_t[:3, :3] @ T[:3, :3].T) / tau
            arm.limits = self.base_limits
            arm.speed_base(np.concatenate([v, w]))
        elif self.mode == "move" and self.move is not None:
            T_t, vmax, a, blocking = self.move
            T = arm.T_base_tcp
            dp = T_t[:3, 3] - T[:3, 3]
            dr = thetau_from_rotation(T_t[:3, :3] @ T[:3, :3].T)
            dist, ang = float(np.linalg.norm(dp)), float(np.linalg.norm(dr))
            if dist < 5e-4 and ang < 5e-3:
                arm.set_pose(T_t)
                self.mode, self.move = "idle", None
                self.out_int[0] = 2 if blocking else self.out_int[0]
                self.log("moveL done")
                return
            arm.limits = dataclasses.replace(self.base_limits, max_linear_accel=a, max_angular_accel=a)
            s = min(vmax, 0.9 * np.sqrt(2 * a * dist))
            if dist > 1e-6:
                v = dp / dist * s
                t_go = max(dist / max(s, 1e-6), self.dt)
                w = dr / t_go
            else:
                v = np.zeros(3)
                w = dr / ang * min(1.0, 0.9 * np.sqrt(2 * a * ang))
            arm.speed_base(np.concatenate([v, w]))

    def tick(self) -> None:
        now = time.monotonic()
        new_ts = now - self.t0
        dt = min(max(new_ts - self.timestamp, 1e-6), 0.05)
        self.timestamp = new_ts
        if self.freeze_mode and self.freeze_until and now >= self.freeze_until:
            self.freeze_mode, self.frozen_values = "", None
            self.log("stream unfrozen")
        if self.watchdog_period and self.runtime_state == RuntimeState.PLAYING \
                and now - self.last_input_time > self.watchdog_period:
            self.watchdog_trips += 1
            self.stop_program(f"RTDE watchdog: no input for {now - self.last_input_time:.3f} s")
        self.script_cycle()
        self.motion_cycle()
        self.arm.step(dt)

    def output_values(self) -> dict:
        pose = self.tcp_pose()
        tw = list(self.arm.twist)
        vals = dict(_DEFAULT_OUTPUTS)
        vals.update({
            "timestamp": self.timestamp,
            "actual_TCP_pose": pose, "target_TCP_pose": pose,
            "actual_TCP_speed": tw, "target_TCP_speed": tw,
            "actual_q": Q_CONST, "target_q": Q_CONST,
            "joint_mode": (255,) * 6 if self.robot_mode == RobotMode.RUNNING else (253,) * 6,
            "joint_temperatures": (30.0,) * 6,
            "robot_mode": self.robot_mode,
            "safety_mode": self.safety_mode,
            "safety_status": self.safety_mode,
            "runtime_state": self.runtime_state,
            "robot_status_bits": self.robot_status_bits(),
            "safety_status_bits": self.safety_status_bits(),
            "speed_scaling": 1.0, "target_speed_fraction": 1.0,
            "actual_main_voltage": 48.0, "actual_robot_voltage": 48.0 if self.robot_mode >= RobotMode.IDLE else 0.0,
            "actual_execution_time": 0.3,
            "payload": 0.0, "payload_cog": (0.0, 0.0, 0.0), "actual_tool_accelerometer": (0.0, 0.0, 9.81),
        })
        vals.update(zip(_OUT_INT_NAMES, self.out_int))
        vals.update(zip(_OUT_DOUBLE_NAMES, self.out_double))
        return vals

    def public_state(self) -> dict:
        return {
            "timestamp": self.timestamp,
            "tcp_pose": self.tcp_pose(),
            "tcp_twist": list(self.arm.twist),
            "T_base_tcp": self.arm.T_base_tcp.tolist(),
            "robot_mode": self.robot_mode, "safety_mode": self.safety_mode,
            "runtime_state": self.runtime_state, "mode": self.mode,
            "watchdog_period": self.watchdog_period, "watchdog_trips": self.watchdog_trips,
            "last_motion_cmd_ns": self.last_motion_cmd_ns, "stop_cmd_ns": self.stop_cmd_ns,
            "freeze": self.freeze_mode, "counts": dict(self.counts), "events": list(self.events)[-20:],
            "version": ".".join(map(str, self.version)), "rate_hz": self.rate_hz,
        }


class RTDEConnection:
    """One RTDE client: a reader thread (setup + inputs) and a sender thread (outputs, newest first)."""

    def __init__(self, ctrl: "Controller", sock: socket.socket) -> None:
        self.ctrl, self.sock = ctrl, sock
        self.output: rp.Recipe | None = None
        self.decimation = 1
        self.inputs: dict[int, rp.Recipe] = {}
        self.started = False
        self.alive = True
        self.queue: collections.deque = collections.deque(maxlen=8)
        self.cv = threading.Condition()
        threading.Thread(target=self._reader, daemon=True).start()
        threading.Thread(target=self._sender, daemon=True).start()

    def close(self) -> None:
        self.alive = False
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self.sock.close()
        with self.cv:
            self.cv.notify_all()

    def enqueue(self, data: bytes) -> None:
        with self.cv:
            self.queue.append(data)
            self.cv.notify()

    def _sender(self) -> None:
        while self.alive:
            with self.cv:
                while self.alive and not self.queue:
                    self.cv.wait(0.5)
                items = list(self.queue)
                self.queue.clear()
            try:
                for data in items:
                    self.sock.sendall(data)
            except OSError:
                self.close()

    def _recv_exact(self, n: int) -> bytes:
        buf = b""
        while len(buf) < n:
            chunk = self.sock.recv(n - len(buf))
            if not chunk:
                raise ConnectionError("closed")
            buf += chunk
        return buf

    def _reply(self, ptype: int, payload: bytes = b"") -> None:
        self.enqueue(rp.pack(ptype, payload))

    def _reader(self) -> None:
        cs = self.ctrl.state
        try:
            while self.alive:
                size, ptype = rp.HEADER.unpack(self._recv_exact(3))
                payload = self._recv_exact(size - 3) if size > 3 else b""
                if ptype == rp.DATA_PACKAGE:
                    recipe = self.inputs.get(payload[0]) if payload else None
                    if recipe is not None:
                        values = recipe.unpack_inputs(payload[1:])
                        with cs.lock:
                            cs.apply_inputs(values)
                elif ptype == rp.REQUEST_PROTOCOL_VERSION:
                    self._reply(ptype, b"\x01")
                elif ptype == rp.GET_URCONTROL_VERSION:
                    self._reply(ptype, struct.pack(">4I", *cs.version))
                elif ptype == rp.SETUP_OUTPUTS:
                    freq = struct.unpack(">d", payload[:8])[0]
                    recipe = rp.Recipe(1, rp.parse_names(payload[8:]), rp.OUTPUTS)
                    if recipe.valid:
                        self.output = recipe
                        self.decimation = max(1, int(round(cs.rate_hz / freq))) if freq > 0 else 1
                    self._reply(ptype, recipe.types_reply())
                elif ptype == rp.SETUP_INPUTS:
                    rid = len(self.inputs) + 1
                    recipe = rp.Recipe(rid, rp.parse_names(payload), rp.INPUTS)
                    if recipe.valid:
                        self.inputs[rid] = recipe
                    self._reply(ptype, recipe.types_reply())
                elif ptype == rp.START:
                    ok = self.output is not None
                    self._reply(ptype, b"\x01" if ok else b"\x00")
                    self.started = ok
                elif ptype == rp.PAUSE:
                    self.started = False
                    self._reply(ptype, b"\x01")
                elif ptype == rp.TEXT_MESSAGE:
                    pass
        except (OSError, ConnectionError, struct.error, IndexError):
            pass
        finally:
            self.close()


class Controller:
    def __init__(self, host: str, version: str, control_port: int, pose: np.ndarray,
                 pstop_cooldown_s: float) -> None:
        self.host = host
        v = _parse_version(version)
        self.rate_hz = 125.0 if v[0] <= 3 else 500.0
        self.state = ControllerState(v, pose, pstop_cooldown_s, self.rate_hz)
        self.polyscope = f"URSoftware {v[0]}.{v[1]}.{v[2]}.{v[3]} (Dec 14 2026)"
        self.rtde_conns: list[RTDEConnection] = []
        self.other_socks: list[socket.socket] = []
        self.conn_lock = threading.Lock()
        self.running = True
        self.control_port = control_port
        self.ticks = 0

    # --- listeners ---------------------------------------------------------------------------
    def _listen(self, port: int, handler) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((self.host, port))
        s.listen(8)

        def accept_loop() -> None:
            while self.running:
                try:
                    c, _ = s.accept()
                except OSError:
                    return
                if port != self.control_port and time.monotonic() < self.state.refuse_until:
                    c.close()
                    continue
                c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
                handler(c)

        threading.Thread(target=accept_loop, daemon=True).start()
        return s

    def _on_rtde(self, c: socket.socket) -> None:
        conn = RTDEConnection(self, c)
        with self.conn_lock:
            self.rtde_conns = [x for x in self.rtde_conns if x.alive] + [conn]

    def _on_dashboard(self, c: socket.socket) -> None:
        with self.conn_lock:
            self.other_socks.append(c)
        threading.Thread(target=self._dashboard, args=(c,), daemon=True).start()

    def _on_script(self, c: socket.socket) -> None:
        with self.conn_lock:
            self.other_socks.append(c)
        threading.Thread(target=self._script, args=(c,), daemon=True).start()

    def _on_control(self, c: socket.socket) -> None:
        threading.Thread(target=self._control, args=(c,), daemon=True).start()

    # --- dashboard ---------------------------------------------------------------------------
    def _dashboard_reply(self, line: str) -> str | None:
        w = self.state
        cmd = line.strip()
        low = cmd.lower()
        with w.lock:
            if low == "polyscopeversion":
                return self.polyscope
            if low == "get serial number":
                return "20265500042"
            if low == "get robot model":
                return "UR5"
            if low == "is in remote control":
                return "true"
            if low == "robotmode":
                return f"Robotmode: {_name(RobotMode, w.robot_mode)}"
            if low == "safetystatus":
                return f"Safetystatus: {_name(SafetyMode, w.safety_mode)}"
            if low == "safetymode":
                return f"Safetymode: {_name(SafetyMode, w.safety_mode)}"
            if low == "programstate":
                return f"{_name(RuntimeState, w.runtime_state)} rtde_control"
            if low == "running":
                return f"Program running: {'true' if w.runtime_state == RuntimeState.PLAYING else 'false'}"
            if low == "stop":
                # "Stopped" also when nothing plays: ur-rtde sends stopScript, then this, and throws
                # on any other reply
                w.stop_program("dashboard stop")
                return "Stopped"
            if low == "play":
                if w.script_uploaded and w.runtime_state != RuntimeState.PLAYING and w.start_program():
                    return "Starting program"
                return "Failed to execute: play"
            if low == "pause":
                return "Failed to execute: pause"
            if low == "unlock protective stop":
                if w.safety_mode != SafetyMode.PROTECTIVE_STOP:
                    return "Protective stop releasing"
                if time.monotonic() - w.pstop_time < w.pstop_cooldown_s:
                    return ("Cannot unlock protective stop until 5s after occurrence. Always inspect cause of "
                            "protective stop before unlocking")
                w.safety_mode = SafetyMode.NORMAL
                w.arm.enable()
                w.log("protective stop unlocked")
                return "Protective stop releasing"
            if low == "close safety popup":
                return "closing safety popup"
            if low == "close popup":
                return "closing popup"
            if low == "power on":
                if w.estop:
                    return "Failed to execute: power on"
                if w.robot_mode < RobotMode.IDLE:
                    w.robot_mode = RobotMode.IDLE
                return "Powering on"
            if low == "power off":
                w.stop_program("power off")
                w.robot_mode = RobotMode.POWER_OFF
                return "Powering off"
            if low == "brake release":
                if w.robot_mode == RobotMode.IDLE:
                    w.robot_mode = RobotMode.RUNNING
                    w.arm.enable()
                return "Brake releasing"
            if low.startswith("popup"):
                return "showing popup"
            if low == "quit":
                return None
        return f"Could not understand: '{cmd}'"

    def _dashboard(self, c: socket.socket) -> None:
        try:
            c.sendall(b"Connected: Universal Robots Dashboard Server\n")
            f = c.makefile("rb")
            for raw in f:
                reply = self._dashboard_reply(raw.decode("utf-8", "replace"))
                if reply is None:
                    c.sendall(b"Disconnected\n")
                    break
                c.sendall(reply.encode() + b"\n")
        except OSError:
            pass
        finally:
            c.close()

    # --- script port -------------------------------------------------------------------------
    _END = re.compile(rb"^end[ \t\r]*$", re.M)
    _DEF = re.compile(rb"^(def|sec) [A-Za-z_]\w*\(\)\s*:", re.M)

    def _script(self, c: socket.socket) -> None:
        buf = b""
        try:
            while True:
                chunk = c.recv(65536)
                if not chunk:
                    break
                buf += chunk
                m = self._DEF.search(buf)
                if m is None:
                    if b"\n" in buf and not buf.lstrip().startswith((b"def", b"sec")):
                        buf = b""  # single-line script commands: accepted, not interpreted
                    continue
                e = self._END.search(buf, m.end())
                if e is None:
                    continue
                buf = buf[e.end():]
                w = self.state
                with w.lock:
                    w.counts["scripts"] += 1
                    if w.runtime_state == RuntimeState.PLAYING:
                        w.stop_program("new program uploaded")
                    w.script_uploaded = True
                    w.start_program()
        except OSError:
            pass
        finally:
            c.close()

    # --- control channel for tests -----------------------------------------------------------
    def _control_reply(self, line: str) -> dict:
        parts = line.split()
        if not parts:
            return {"ok": False, "error": "empty"}
        cmd, args = parts[0], parts[1:]
        w = self.state
        if cmd == "state":
            with w.lock:
                return {"ok": True, **w.public_state()}
        if cmd == "drop_connection":
            secs = float(args[0]) if args else 0.0
            with w.lock:
                w.refuse_until = time.monotonic() + secs
                w.log(f"connections dropped (refusing for {secs} s)")
            self.drop_connections()
            return {"ok": True}
        if cmd == "freeze_stream":
            secs = float(args[0]) if args else 0.0
            mode = args[1] if len(args) > 1 else "stale"
            if mode not in ("stale", "silent"):
                return {"ok": False, "error": "mode must be stale or silent"}
            with w.lock:
                w.freeze_mode = mode
                w.freeze_until = time.monotonic() + secs if secs > 0 else 0.0
                w.frozen_values = None
                w.log(f"stream frozen ({mode}, {secs} s)")
            return {"ok": True}
        if cmd == "unfreeze":
            with w.lock:
                w.freeze_mode, w.frozen_values = "", None
            return {"ok": True}
        if cmd == "protective_stop":
            with w.lock:
                w.protective_stop("injected")
            return {"ok": True}
        if cmd == "emergency_stop":
            with w.lock:
                w.emergency_stop()
            return {"ok": True}
        if cmd == "release_emergency_stop":
            with w.lock:
                w.estop = False
                w.safety_mode = SafetyMode.NORMAL
                w.arm.enable()
            return {"ok": True}
        if cmd == "stop_program":
            with w.lock:
                w.stop_program("injected")
            return {"ok": True}
        if cmd == "set_pose":
            vals = np.array([float(a) for a in args])
            if vals.shape != (6,):
                return {"ok": False, "error": "set_pose x y z rx ry rz"}
            with w.lock:
                w.arm.set_pose(T_from_ur_pose(vals))
            return {"ok": True}
        if cmd == "cmd_stats":
            with w.lock:
                arr = np.array(w.speedl_arrivals)
            out = {"ok": True, "count": int(arr.size)}
            if arr.size > 2:
                p = np.diff(arr) * 1e3
                out.update(mean_ms=float(p.mean()), std_ms=float(p.std()), p99_ms=float(np.percentile(p, 99)),
                           max_ms=float(p.max()), rate_hz=float((arr.size - 1) / (arr[-1] - arr[0])))
            return out
        if cmd == "reset_stats":
            with w.lock:
                w.speedl_arrivals.clear()
                w.counts.clear()
            return {"ok": True}
        if cmd == "quit":
            self.running = False
            return {"ok": True}
        return {"ok": False, "error": f"unknown command {cmd!r}"}

    def _control(self, c: socket.socket) -> None:
        try:
            f = c.makefile("rb")
            for raw in f:
                try:
                    reply = self._control_reply(raw.decode().strip())
                except Exception as e:  # noqa: BLE001 - report to the caller
                    reply = {"ok": False, "error": repr(e)}
                c.sendall(json.dumps(reply).encode() + b"\n")
        except OSError:
            pass
        finally:
            c.close()

    def drop_connections(self) -> None:
        with self.conn_lock:
            conns, socks = self.rtde_conns, self.other_socks
            self.rtde_conns, self.other_socks = [], []
        for conn in conns:
            conn.close()
        for s in socks:
            try:
                s.shutdown(socket.SHUT_RDWR)
                s.close()
            except OSError:
                pass

    # --- the controller tick -----------------------------------------------------------------
    def run(self) -> None:
        self.listeners = [self._listen(RTDE_PORT, self._on_rtde), self._listen(DASHBOARD_PORT, self._on_dashboard),
                          self._listen(SCRIPT_PORT, self._on_script),
                          self._listen(self.control_port, self._on_control)]
        print(f"ur_controller ready on {self.host} (version {'.'.join(map(str, self.state.version))}, "
              f"{self.rate_hz:.0f} Hz, control port {self.control_port})", flush=True)
        period = 1.0 / self.rate_hz
        deadline = time.monotonic()
        w = self.state
        while self.running:
            with self.conn_lock:
                conns = [c for c in self.rtde_conns if c.alive and c.started and c.output is not None
                         and (self.ticks + 1) % c.decimation == 0]
            with w.lock:
                w.tick()
                values = None
                if not conns:
                    pass  # nobody to send to this tick
                elif w.freeze_mode == "stale":
                    if w.frozen_values is None:
                        w.frozen_values = w.output_values()
                    values = w.frozen_values
                elif not w.freeze_mode:
                    values = w.output_values()
            self.ticks += 1
            if values is not None:
                for conn in conns:
                    if conn.alive:
                        try:
                            conn.enqueue(conn.output.pack_outputs(values))
                        except (struct.error, KeyError) as e:
                            print(f"ur_controller: cannot pack outputs: {e}", file=sys.stderr, flush=True)
                            conn.close()
            deadline += period
            delay = deadline - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.1:
                deadline = time.monotonic()  # fell far behind: resynchronise
        self.drop_connections()
        for s in self.listeners:
            s.close()


# --- helpers for tests and benchmarks: run an emulator as a child process --------------------


_next_octet = [0]


def free_loopback_address(first: int = 20) -> str:
    """A 127.0.0.x address whose RTDE port is free (one emulator per address)."""
    import os

    start = first + (os.getpid() * 7) % 200
    for k in range(230):
        x = 2 + (start + _next_octet[0] + k) % 250
        host = f"127.0.0.{x}"
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            s.bind((host, RTDE_PORT))
        except OSError:
            continue
        finally:
            s.close()
        _next_octet[0] += k + 1
        return host
    raise RuntimeError("no free loopback address for an emulator")


class EmulatorProcess:
    """``python -m servocell.sim.ur_controller`` in a subprocess, with its control channel.

    Always close it (``with EmulatorProcess(...) as emu:`` or ``try/finally emu.close()``)."""

    def __init__(self, host: str | None = None, version: str = "5.11.1", pstop_cooldown_s: float = 0.2,
                 pose: str | None = None, control_port: int = CONTROL_PORT, timeout_s: float = 10.0,
                 extra_args: list[str] | None = None) -> None:
        import subprocess

        self.host = host or free_loopback_address()
        self.control_port = control_port
        args = [sys.executable, "-m", "servocell.sim.ur_controller", "--host", self.host, "--version", version,
                "--control-port", str(control_port), "--pstop-cooldown", str(pstop_cooldown_s), "--exit-with-parent"]
        if pose:
            args += ["--pose", pose]
        args += extra_args or []
        import tempfile

        self._log = tempfile.TemporaryFile("w+")
        self.proc = subprocess.Popen(args, stdout=self._log, stderr=subprocess.STDOUT, text=True)
        self._sock = None
        end = time.monotonic() + timeout_s
        try:
            while time.monotonic() < end:
                if self.proc.poll() is not None:
                    raise RuntimeError(f"emulator exited: {self.output()}")
                try:
                    self._sock = socket.create_connection((self.host, control_port), timeout=timeout_s)
                    break
                except OSError:
                    time.sleep(0.05)
            if self._sock is None:
                raise RuntimeError(f"emulator on {self.host} did not come up within {timeout_s} s")
            self._file = self._sock.makefile("rwb")
        except BaseException:
            self.close()
            raise

    def control(self, command: str) -> dict:
        """Send one control-channel command; returns the JSON reply."""
        self._file.write(command.encode() + b"\n")
        self._file.flush()
        line = self._file.readline()
        if not line:
            raise ConnectionError("emulator control channel closed")
        return json.loads(line)

    def state(self) -> dict:
        return self.control("state")

    def close(self) -> None:
        try:
            if self._sock is not None:
                self._sock.close()
        except OSError:
            pass
        if self.proc.poll() is None:
            self.proc.kill()
        try:
            self.proc.wait(5.0)
        except Exception:  # noqa: BLE001
            pass

    def output(self) -> str:
        """What the emulator printed so far."""
        self._log.flush()
        self._log.seek(0)
        return self._log.read()

    def __enter__(self) -> "EmulatorProcess":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m servocell.sim.ur_controller", description=__doc__.split("\n\n")[0])
    ap.add_argument("--host", default="127.0.0.2", help="loopback address to serve on (one per emulator)")
    ap.add_argument("--version", default="5.11.1", help="controller version; 3.x gives a CB3 at 125 Hz, "
                    "5.x an e-Series at 500 Hz (default 5.11.1)")
    ap.add_argument("--control-port", type=int, default=CONTROL_PORT, help="test control channel port")
    ap.add_argument("--pose", default="0.4,0.0,0.4,0.0,3.14159,0.0",
                    help="initial TCP pose x,y,z,rx,ry,rz (base frame, rotation vector)")
    ap.add_argument("--pstop-cooldown", type=float, default=5.0,
                    help="seconds before 'unlock protective stop' is accepted (real controller: 5)")
    ap.add_argument("--exit-with-parent", action="store_true",
                    help="exit when the process that started this one dies (EmulatorProcess sets it: no orphans)")
    args = ap.parse_args(argv)
    pose = np.array([float(x) for x in args.pose.split(",")])
    if pose.shape != (6,):
        ap.error("--pose needs 6 comma-separated numbers")
    if args.exit_with_parent:
        parent = os.getppid()

        def watch() -> None:
            while os.getppid() == parent:
                time.sleep(0.5)
            os._exit(0)

        threading.Thread(target=watch, daemon=True, name="parent-watch").start()
    from servocell.drivers.realtime import ARM_NICE, raise_priority

    raise_priority(ARM_NICE)  # it stands for a controller with its own CPU: the host's load should not slow it
    ctrl = Controller(args.host, args.version, args.control_port, pose, args.pstop_cooldown)
    try:
        ctrl.run()
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
