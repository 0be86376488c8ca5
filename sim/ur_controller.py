"""A Universal Robots controller emulator that the real ur-rtde client talks to.

Run as its own process (the ur-rtde constructors hold the GIL, so a client in the same process
would deadlock)::

    python -m servocell.sim.ur_controller --host 127.0.0.2 [--version 5.11.1] [--control-port 30100]

Serves on ``--host``:
- RTDE (TCP 30004): protocol version, controller version, output / input recipes (``NOT_FOUND`` for
  unknown names), start / pause, data packages at the controller rate (500 Hz for 5.x, 125 Hz for
  3.x) or the lower frequency a client asks for;
- dashboard (TCP 29999): the commands ur-rtde and an operator use (see ``_dashboard_reply``);
- script port (TCP 30003; also 30001 / 30002): plays ur-rtde's uploaded control script by implementing
  its command handshake on the registers at the script's offset (0, or 24 with
  FLAG_UPPER_RANGE_REGISTERS): input_int_register_0 = command id, output_int_register_0 = 1 ready /
  2 done, answers in output_int_register_1 / output_double_register_0.., the async progress word in
  output_int_register_2. Joint and Cartesian motion, movePath, the kinematics calls, setTcp / payload,
  the watchdog, protective stop and stopScript are emulated; force, contact, jog, teach / freedrive and
  dynamics commands are refused (the program stops, so the ur-rtde call returns False); any other
  program (URScript) is refused (docs/ur.md has the table);
- a control channel for tests (TCP ``--control-port``, one text line per command, one JSON line
  back): ``state``, ``drop_connection [s]``, ``freeze_stream [s] [silent|stale]``, ``unfreeze``,
  ``protective_stop``, ``emergency_stop``, ``release_emergency_stop``, ``stop_program``,
  ``set_pose x y z rx ry rz``, ``set_q q1..q6``, ``set_digital_input i 0|1``, ``set_analog_input i v``,
  ``cmd_stats``, ``cycle_stats``, ``reset_stats``, ``quit``.

The arm is joint-space truth: q of a UR model (``--model``, sim/ur_kinematics.py), the TCP its forward
kinematics times the TCP offset; Cartesian commands drive a Cartesian reference (a
:class:`CartesianReference`: sim.arm.SimArm's model in plain floats) which the joints follow through the
Jacobian, stepped in real time by the controller tick. When the controller-side watchdog (``setWatchdog``)
sees no input package for longer than its period, the program is stopped and the arm brought to rest, as
on the real controller.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import math
import operator
import os
import re
import select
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
from servocell.sim import ur_kinematics as urk

_QUICKACK = getattr(socket, "TCP_QUICKACK", None)
# the kernel's receive time of each read (Linux SO_TIMESTAMPNS: struct timespec, CLOCK_REALTIME)
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35 if sys.platform.startswith("linux") else None)
_TIMESPEC = struct.Struct("@qq")
_ANC_SIZE = socket.CMSG_SPACE(_TIMESPEC.size)
_TIMESPEC_SIZE, _SOL_SOCKET = _TIMESPEC.size, socket.SOL_SOCKET
RTDE_PORT, DASHBOARD_PORT, SCRIPT_PORT, CONTROL_PORT = 30004, 29999, 30003, 30100
PRIMARY_PORT, SECONDARY_PORT = 30001, 30002  # accept programs as the script port (no state stream)

# the controller's codes: drivers.ur's RobotMode, SafetyMode, RuntimeState, SafetyStatusBit (UR's published values)
ESTOP_MODE = SafetyMode.ROBOT_EMERGENCY_STOP  # an injected emergency stop: the pendant's button


# command ids of the ur-rtde control script (ur_rtde/rtde.h RobotCommand::Type)
CMD_MOVEJ, CMD_MOVEJ_IK, CMD_MOVEL, CMD_MOVEL_FK, CMD_ZERO_FT, CMD_SPEEDJ, CMD_SPEEDL, CMD_SERVOJ = 1, 2, 3, 4, 8, 9, 10, 11
CMD_SPEEDSTOP, CMD_SERVOSTOP, CMD_SERVOL, CMD_MOVE_PATH = 15, 16, 24, 45
CMD_PSTOP, CMD_STOPL, CMD_STOPJ, CMD_SETWATCHDOG, CMD_STOPSCRIPT = 31, 33, 34, 35, 255
RT_COMMANDS = {24, 11, 9, 10, 6, 25, 26, 27, 38, 58, 66, 67, 68, 69, 70, 71}  # processed every cycle, answered "ready"
# answered from the kinematic model: FK, IK, safety limits, poseTrans, TCP, payload, isSteady, flange pose,
# step time, joint history, target waypoint, Jacobian
KINEMATICS_COMMANDS = {43, 44, 30, 46, 60, 61, 36, 37, 39, 29, 40, 17, 65, 47, 58, 26, 27, 28, 70}
# refused: the program stops with this reason, the ur-rtde call returns False
REFUSED = {6: "forceMode", 7: "forceModeStop", 12: "servoC", 18: "teachMode", 19: "endTeachMode",
           20: "forceModeSetDamping", 21: "forceModeSetGainScaling", 25: "toolContact", 38: "getJointTorques",
           41: "jogStart", 42: "jogStop", 51: "moveUntilContact", 52: "freedriveMode", 53: "endFreedriveMode",
           54: "getFreedriveStatus", 55: "setExternalForceTorque", 56: "ftRtdeInputEnable",
           57: "enableExternalFtSensor", 59: "setGravity", 62: "startContactDetection",
           63: "stopContactDetection", 64: "readContactDetection", 66: "directTorque", 67: "getMassMatrix",
           68: "getCoriolisAndCentrifugalTorques", 69: "getTargetJointAccelerations",
           71: "getJacobianTimeDerivative"}
QUIET_STOPS = ("stopScript", "dashboard stop", "new program uploaded", "injected", "power off")
CUSTOM_SCRIPT_HOLD_S = 6.0  # > ur-rtde's 5 s wait for its control script after a custom one
JOINT_MODES = ("speedj", "servoj", "movej", "stopj")
SINGULARITY_SIGMA = 0.005  # smallest singular value of the Jacobian below which Cartesian motion stops
SIGMA_EVERY = 5  # cycles between two singular value checks (10 ms at 500 Hz)
COMFORT_SIGMA = 0.2  # EmulatorProcess picks a larger arm when the start pose is closer than this to a singularity
MAX_STEP_S = 0.05  # the longest time step of the motion (a cycle later than this after the last: a stall)
HOME_Q = (np.pi, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0)  # the start q: the IK solution nearest this

def _default_value(rtde_type: str):
    f = rp.TYPE_FORMATS[rtde_type]
    zero = 0.0 if f[-1] == "d" else False if f[-1] == "?" else 0
    return (zero,) * int(f[:-1]) if len(f) > 1 else zero


_DEFAULT_OUTPUTS = {name: _default_value(t) for name, t in rp.OUTPUTS.items()}
_BIT_NORMAL, _BIT_PROTECTIVE = int(SafetyStatusBit.NORMAL_MODE), int(SafetyStatusBit.PROTECTIVE_STOPPED)
_BITS_ESTOP = int(SafetyStatusBit.ROBOT_EMERGENCY_STOPPED | SafetyStatusBit.EMERGENCY_STOPPED)
_CMD_COUNT_KEYS = [f"cmd_{i}" for i in range(256)]
_OUT_INT_NAMES = [f"output_int_register_{i}" for i in range(48)]
_OUT_DOUBLE_NAMES = [f"output_double_register_{i}" for i in range(48)]
_IN_INT_NAMES = [f"input_int_register_{i}" for i in range(48)]
_IN_DOUBLE_NAMES = [f"input_double_register_{i}" for i in range(48)]


_input_plans: dict[tuple, tuple] = {}


def _input_plan(names: tuple) -> tuple:
    """How ControllerState.apply_inputs applies a package with these variables: (int registers as
    (name, index)), (double registers as (name, index)), whether any other variable is present."""
    ints, doubles, other = [], [], False
    for name in names:
        if name.startswith("input_int_register_"):
            ints.append((name, int(name.rsplit("_", 1)[1])))
        elif name.startswith("input_double_register_"):
            doubles.append((name, int(name.rsplit("_", 1)[1])))
        else:
            other = True
    if len(_input_plans) > 1024:
        _input_plans.clear()
    plan = _input_plans[names] = (tuple(ints), tuple(doubles), other)
    return plan


def _limit_change(cur: tuple, target: tuple, max_step: float) -> tuple:
    """cur moved towards target by at most max_step (norm), as sim.arm's ramp, for 3 floats."""
    d0, d1, d2 = target[0] - cur[0], target[1] - cur[1], target[2] - cur[2]
    n = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    if n <= max_step:
        return target
    k = max_step / n
    return (cur[0] + d0 * k, cur[1] + d1 * k, cur[2] + d2 * k)


_TINY = 1e-12  # a tracking error below this (m, rad) in every component is none
_ZERO3 = (0.0, 0.0, 0.0)
_ZERO6 = (0.0,) * 6


class CartesianReference:
    """The TCP reference that Cartesian commands drive: :class:`sim.arm.SimArm`'s model without its
    command latency and clock (the commanded twist takes effect at the next step, clamped to the speed
    limits; the actual twist moves towards it with norm-bounded linear / angular acceleration; the
    pose integrates p += v dt, R = exp([w dt]x) R), in plain floats: it runs every controller cycle.
    ``limits`` (an ArmLimits) may be replaced at any time, as SimArm's."""

    def __init__(self, T_base_tcp: np.ndarray, limits: ArmLimits) -> None:
        self.limits = limits
        self.status, self.reason = ArmStatus.READY, ""
        self._last_command = self._last_limits = self._last_pending = None
        self.set_pose(T_base_tcp)

    # --- commands (sim.arm.SimArm's) -----------------------------------------------------------
    def speed_base(self, twist) -> bool:
        """Command a TCP twist (base frame); False when not READY or not finite."""
        key = tuple(twist)
        if key == self._last_command and self.limits is self._last_limits and self.status is ArmStatus.READY:
            self._pending = self._last_pending  # the same command again (speedL every cycle): clamped already
            return True
        v = tuple(float(x) for x in twist[:3])
        w = tuple(float(x) for x in twist[3:6])
        if self.status is not ArmStatus.READY or not all(math.isfinite(x) for x in v + w):
            return False
        lim = self.limits
        nv = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
        nw = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
        scale = 1.0  # drivers.interfaces.clamp_twist: the speed limits, direction kept
        if nv > lim.max_linear_speed:
            scale = min(scale, lim.max_linear_speed / nv)
        if nw > lim.max_angular_speed:
            scale = min(scale, lim.max_angular_speed / nw)
        if scale != 1.0:
            v, w = tuple(x * scale for x in v), tuple(x * scale for x in w)
        self._pending = self._last_pending = (v, w)
        self._last_command, self._last_limits = key, lim
        return True

    def stop(self) -> None:
        """Decelerate to rest with the acceleration limits."""
        self._pending = None
        self._target_v = self._target_w = _ZERO3

    def set_pose(self, T_base_tcp: np.ndarray) -> None:
        """Teleport, at rest."""
        T = T_base_tcp.tolist()
        self.set_pose_floats((T[0][3], T[1][3], T[2][3]), (T[0][:3], T[1][:3], T[2][:3]))

    def set_pose_floats(self, p, R_rows) -> None:
        self.p = (float(p[0]), float(p[1]), float(p[2]))
        self.R = tuple(tuple(float(x) for x in row) for row in R_rows)  # three rows
        self.v = self.w = self._target_v = self._target_w = _ZERO3
        self._pending = None

    def fault(self, status: ArmStatus, reason: str) -> None:
        """Stop at once (a protective or emergency stop)."""
        self.status, self.reason = status, reason
        self._pending = None
        self.v = self.w = self._target_v = self._target_w = _ZERO3

    def enable(self) -> bool:
        self.status, self.reason = ArmStatus.READY, ""
        return True

    # --- state ---------------------------------------------------------------------------------
    @property
    def moving(self) -> bool:
        return any(self.v) or any(self.w)

    @property
    def at_rest(self) -> bool:
        """At rest with nothing commanded: a step changes nothing."""
        return self._pending is None and not (any(self.v) or any(self.w) or any(self._target_v) or any(self._target_w))

    @property
    def twist(self) -> np.ndarray:
        return np.array(self.v + self.w)

    @property
    def T_base_tcp(self) -> np.ndarray:
        R, p = self.R, self.p
        return np.array([[R[0][0], R[0][1], R[0][2], p[0]], [R[1][0], R[1][1], R[1][2], p[1]],
                         [R[2][0], R[2][1], R[2][2], p[2]], [0.0, 0.0, 0.0, 1.0]])

    def step(self, dt: float) -> None:
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"CartesianReference.step: dt must be finite and > 0, got {dt}")
        if self._pending is not None:
            (self._target_v, self._target_w), self._pending = self._pending, None
        v, w = self.v, self.w
        if v != self._target_v:  # at the commanded twist (speedL's steady state) there is nothing to ramp
            v = self.v = _limit_change(v, self._target_v, self.limits.max_linear_accel * dt)
        if w != self._target_w:
            w = self.w = _limit_change(w, self._target_w, self.limits.max_angular_accel * dt)
        if v is not _ZERO3:
            p = self.p
            self.p = (p[0] + v[0] * dt, p[1] + v[1] * dt, p[2] + v[2] * dt)
        x, y, z = w[0] * dt, w[1] * dt, w[2] * dt
        th = math.sqrt(x * x + y * y + z * z)
        if th == 0.0:
            return
        if th < 1e-8:  # servo.geometry.rotation_from_thetau (Rodrigues), then R = exp R
            a, b = 1.0, 0.5
        else:
            a, b = math.sin(th) / th, (1.0 - math.cos(th)) / (th * th)
        e00, e01, e02 = 1.0 - b * (y * y + z * z), b * x * y - a * z, b * x * z + a * y
        e10, e11, e12 = b * x * y + a * z, 1.0 - b * (x * x + z * z), b * y * z - a * x
        e20, e21, e22 = b * x * z - a * y, b * y * z + a * x, 1.0 - b * (x * x + y * y)
        (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = self.R
        self.R = ((e00 * r00 + e01 * r10 + e02 * r20, e00 * r01 + e01 * r11 + e02 * r21,
                   e00 * r02 + e01 * r12 + e02 * r22),
                  (e10 * r00 + e11 * r10 + e12 * r20, e10 * r01 + e11 * r11 + e12 * r21,
                   e10 * r02 + e11 * r12 + e12 * r22),
                  (e20 * r00 + e21 * r10 + e22 * r20, e20 * r01 + e21 * r11 + e22 * r21,
                   e20 * r02 + e21 * r12 + e22 * r22))


def _fmt(values) -> str:
    return "[" + ", ".join(f"{float(x):.4f}" for x in values) + "]"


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
    """The emulated controller: its modes, registers, program and arm. Every access holds ``lock``.

    The arm is joint-space truth: ``q`` (and ``qd``) of a UR model; the TCP is the forward kinematics
    of q times the TCP offset. Cartesian commands (speedL, servoL, moveL) drive a Cartesian reference
    (a :class:`CartesianReference` with the command's acceleration) which the joints follow through the
    Jacobian, one Newton step per cycle, as the controller's own inverse kinematics does."""

    def __init__(self, version: tuple[int, int, int, int], pose: np.ndarray, pstop_cooldown_s: float,
                 rate_hz: float, model_name: str = "UR5e") -> None:
        self.lock = threading.RLock()
        self.version = version
        self.rate_hz = rate_hz
        self.dt = 1.0 / rate_hz
        self.model = urk.model(model_name)
        self.T_flange_tcp = np.eye(4)
        q0 = urk.inverse_nearest(self.model, T_from_ur_pose(pose), HOME_Q)
        if q0 is None:
            raise ValueError(f"start pose {list(pose)} is out of reach of a {model_name}")
        self._q_np = self._qd_np = None  # the arrays of the q / qd properties, built when asked
        self.q = q0
        self.qd = _ZERO6
        self._kin_q = self._kin_tcp = self._tcp_src = None
        self._outputs = dict(_DEFAULT_OUTPUTS)  # updated in place every cycle (copied when frozen)
        self._sigma_countdown = 0
        self._last_svd: tuple | None = None  # (smallest singular value, Jacobian rows) of the last SVD
        self._vmax_model = np.array(self.model.max_joint_speed)
        self._vmax = self._vmax_model * 1.001  # what _advance accepts
        self._vmax_f = tuple(self._vmax.tolist())
        self._qmax = np.array(self.model.joint_limit)
        self._qmax_f = tuple(self._qmax.tolist())
        self._accel_limits: dict = {}
        self._ref_moving = self._ref_was_moving = False
        self.q_history: collections.deque = collections.deque([self._q], maxlen=1000)
        # the controller's own limits (hardware), not the driver's
        self.base_limits = ArmLimits(max_linear_speed=3.0, max_angular_speed=3.14, max_linear_accel=10.0,
                                     max_angular_accel=10.0, workspace_min=(-10, -10, -10), workspace_max=(10, 10, 10))
        self.arm = CartesianReference(self.fk(), self.base_limits)
        self.pstop_cooldown_s = pstop_cooldown_s
        self.t0 = time.monotonic()
        self.timestamp = 0.0
        self.clock_lost_s = 0.0  # motion time not integrated: a moving arm's cycles more than MAX_STEP_S apart
        self.robot_mode = RobotMode.RUNNING
        self.safety_mode = SafetyMode.NORMAL
        self.runtime_state = RuntimeState.STOPPED
        self.pstop_time = 0.0
        self.estop = False
        self.in_int = [0] * 48
        self.in_double = [0.0] * 48
        self.out_int = [0] * 48
        self.out_double = [0.0] * 48
        self.in_bits = 0  # input_bit_registers 0..63
        self.reg = 0  # the control script's register offset (24 with FLAG_UPPER_RANGE_REGISTERS)
        self.script_uploaded = False
        self.path_program: list[tuple] = []  # the uploaded script's movePath entries
        self.executing = False
        self.mode = "idle"  # idle | speed | servo | move (Cartesian) | speedj | servoj | movej | stopj
        self.servo = None  # (pose T, time, lookahead, gain)
        self.move = None  # (T target, v, a, blend radius)
        self.jtarget = None  # speedj: (qd, a); servoj: (q, lookahead); movej: (q, v, a, blend); stopj: a
        self.path: list[tuple] = []  # movePath entries still to run
        self.sync_pending = False  # a synchronous command waits for its motion to end
        self.async_running = False
        self.async_op_id = 0
        self.async_wr_count = 0
        self.payload = (0.0, (0.0, 0.0, 0.0), (0.0,) * 6)  # mass, cog, inertia
        self.slider = 1.0  # speed slider fraction: scales the time of every motion
        self.std_do = self.conf_do = self.tool_do = 0
        self.analog_out = [0.0, 0.0]
        self.digital_in = 0  # standard 0-7, configurable 8-15, tool 16-17 (set from the control port)
        self.analog_in = [0.0, 0.0]
        self.watchdog_period = 0.0  # 0 = not armed
        self.last_input_time = time.monotonic()
        self.input_seq = 0  # input packages applied (RTDEConnection skips unpacking a repeated one)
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
        self.hold_uploads_until = 0.0  # after a refused custom script (see Controller._script)

    # --- the joints: tuples of floats, numpy arrays for whoever asks ---------------------------------
    @property
    def q(self) -> np.ndarray:
        """Joint positions (rad): a read-only array of the tuple ``_q`` (replaced on every change)."""
        if self._q_np is None or self._q_np[0] is not self._q:
            a = np.array(self._q)
            a.flags.writeable = False
            self._q_np = (self._q, a)
        return self._q_np[1]

    @q.setter
    def q(self, value) -> None:
        self._q = tuple(value.tolist() if isinstance(value, np.ndarray) else map(float, value))

    @property
    def qd(self) -> np.ndarray:
        """Joint speeds (rad/s, before the speed slider): as ``q``, of the tuple ``_qd``."""
        if self._qd_np is None or self._qd_np[0] is not self._qd:
            a = np.array(self._qd)
            a.flags.writeable = False
            self._qd_np = (self._qd, a)
        return self._qd_np[1]

    @qd.setter
    def qd(self, value) -> None:
        self._qd = tuple(value.tolist() if isinstance(value, np.ndarray) else map(float, value))

    # --- kinematics --------------------------------------------------------------------------
    def _kin(self) -> None:
        """The TCP of the current q and TCP offset (``_p``, ``_R``: position, rotation rows) and the
        joint axes (``_Z``, ``_O``), in plain floats (:func:`sim.ur_kinematics.chain`), computed once
        per change of either (``_q`` and T_flange_tcp are replaced, never changed in place); the
        Jacobian, the 4x4 transform and the UR pose are derived from them when first asked for."""
        q, tcp = self._q, self.T_flange_tcp
        if self._kin_q is q and self._kin_tcp is tcp:
            return
        Z, O, (x, y, z), o = urk.chain(self.model, q)
        if self._tcp_src is not tcp:
            self._tcp_src, self._tcp_f = tcp, (None if np.array_equal(tcp, np.eye(4)) else tcp.tolist())
        F = self._tcp_f  # T_base_tcp = T_base_flange @ T_flange_tcp
        if F is None:
            R = ((x[0], y[0], z[0]), (x[1], y[1], z[1]), (x[2], y[2], z[2]))
            p = o
        else:
            R = tuple(tuple(x[i] * F[0][j] + y[i] * F[1][j] + z[i] * F[2][j] for j in range(3)) for i in range(3))
            p = tuple(o[i] + x[i] * F[0][3] + y[i] * F[1][3] + z[i] * F[2][3] for i in range(3))
        self._kin_q, self._kin_tcp = q, tcp
        self._p, self._R, self._Z, self._O = p, R, Z, O
        self._Jrows = self._J = self._T = self._pose = None

    def _jacobian_rows(self) -> list:
        self._kin()
        if self._Jrows is None:
            self._Jrows = urk.jacobian_rows(self._Z, self._O, self._p)
        return self._Jrows

    def jacobian(self) -> np.ndarray:
        """The geometric Jacobian at the TCP (base frame) of the current q (a shared array: do not change it)."""
        self._kin()
        if self._J is None:
            self._J = np.array(self._jacobian_rows())
        return self._J

    def _ref_at_tcp(self) -> None:
        """The Cartesian reference where the TCP is, at rest."""
        self._kin()
        self.arm.set_pose_floats(self._p, self._R)

    def fk(self, q=None, T_flange_tcp=None) -> np.ndarray:
        if q is None and T_flange_tcp is None:
            self._kin()
            if self._T is None:
                R, p = self._R, self._p
                self._T = np.array([[*R[0], p[0]], [*R[1], p[1]], [*R[2], p[2]], [0.0, 0.0, 0.0, 1.0]])
            return self._T.copy()
        return urk.forward(self.model, self.q if q is None else q,
                           self.T_flange_tcp if T_flange_tcp is None else T_flange_tcp)

    def ik(self, T_base_tcp: np.ndarray, q_near=None, T_flange_tcp=None) -> np.ndarray | None:
        tcp = self.T_flange_tcp if T_flange_tcp is None else T_flange_tcp
        return urk.inverse_nearest(self.model, T_base_tcp @ np.linalg.inv(tcp), self.q if q_near is None else q_near)

    def set_q(self, q: np.ndarray) -> None:
        """Teleport the joints (the Cartesian reference follows, at rest)."""
        self.q, self.qd = np.asarray(q, dtype=float), _ZERO6
        self._ref_at_tcp()

    # --- helpers (lock held) -----------------------------------------------------------------
    def log(self, msg: str) -> None:
        self.events.append(f"{self.timestamp:.3f} {msg}")
        if msg.startswith(("refused", "protective stop")) or (
                msg.startswith("program stopped") and not msg.endswith(QUIET_STOPS)):
            print(f"ur_controller: {msg}", file=sys.stderr, flush=True)  # say why, where the user looks

    def accel_limits(self, a: float) -> ArmLimits:
        """The controller's limits with this acceleration (m/s^2 and rad/s^2), built once per value."""
        lim = self._accel_limits.get(a)
        if lim is None:
            if len(self._accel_limits) > 64:
                self._accel_limits.clear()
            lim = self._accel_limits[a] = dataclasses.replace(self.base_limits, max_linear_accel=a, max_angular_accel=a)
        return lim

    def halt(self, decel: float | None = None) -> None:
        """Bring the arm to rest with a deceleration (m/s^2 and rad/s^2; rad/s^2 per joint in joint modes)."""
        a = float(decel) if decel and decel > 0 else self.base_limits.max_linear_accel
        if self.mode in JOINT_MODES and any(self._qd):
            self.mode, self.jtarget = "stopj", a
        else:
            self.arm.limits = dataclasses.replace(self.base_limits, max_linear_accel=a, max_angular_accel=a)
            self.arm.stop()
            self.mode = "idle"
        self.servo, self.move, self.path = None, None, []

    def stop_program(self, why: str) -> None:
        if self.runtime_state == RuntimeState.PLAYING:
            self.log(f"program stopped: {why}")
        self.runtime_state = RuntimeState.STOPPED
        self.executing = False
        self.sync_pending = False
        self.watchdog_period = 0.0
        self.halt()
        self.finish_async()

    def start_program(self) -> bool:
        if self.safety_mode != SafetyMode.NORMAL or self.robot_mode != RobotMode.RUNNING:
            self.log("program not started: robot not ready")
            return False
        self.runtime_state = RuntimeState.PLAYING
        self.executing = False
        self.sync_pending = False
        self.watchdog_period = 0.0
        self.out_int[self.reg:self.reg + 3] = [1, 0, 0]
        self.async_running = True
        self.finish_async()  # the script's reset_async_progress()
        self.halt()
        self.log("program playing")
        return True

    def refuse(self, what: str) -> None:
        """A command the emulator does not emulate: the program stops (as on a script error), so the
        ur-rtde call returns False (a real-time command: the next call does)."""
        self.counts["refused"] += 1
        self.log(f"refused: {what} is not emulated")
        self.stop_program(f"{what} is not emulated")

    def protective_stop(self, why: str) -> None:
        self.safety_mode = SafetyMode.PROTECTIVE_STOP
        self.pstop_time = time.monotonic()
        self.arm.fault(ArmStatus.PROTECTIVE_STOP, why)
        self.qd = np.zeros(6)
        self._ref_at_tcp()
        self.stop_program(f"protective stop ({why})")
        self.log(f"protective stop: {why}")

    def emergency_stop(self) -> None:
        self.estop = True
        self.safety_mode = ESTOP_MODE
        self.arm.fault(ArmStatus.EMERGENCY_STOP, "emergency stop")
        self.qd = np.zeros(6)
        self._ref_at_tcp()
        self.stop_program("emergency stop")
        self.robot_mode = RobotMode.POWER_OFF

    def safety_status_bits(self) -> int:
        bits = 0
        if self.safety_mode == SafetyMode.NORMAL:
            bits |= _BIT_NORMAL
        if self.safety_mode == SafetyMode.PROTECTIVE_STOP:
            bits |= _BIT_PROTECTIVE
        if self.estop:
            bits |= _BITS_ESTOP
        return bits

    def robot_status_bits(self) -> int:
        bits = 0
        if self.robot_mode >= RobotMode.IDLE:
            bits |= 1 << 0
        if self.runtime_state == RuntimeState.PLAYING:
            bits |= 1 << 1
        return bits

    def tcp_pose(self) -> list[float]:
        return list(self._tcp_pose_tuple())

    def _tcp_pose_tuple(self) -> tuple:
        """The TCP pose (x, y, z, rx, ry rz) of the current q and TCP offset, kept until either changes."""
        self._kin()
        if self._pose is None:
            # to 1e-12 (and no -0.0: round() gives an int, 0 / 1e12 is +0.0): FK of the IK of a round pose
            # gives it back, not 1e-17 beside it; x * 1e12 is exact enough below 1e3 m (round(x, 12) costs 5x)
            self._pose = tuple([round(x * 1e12) / 1e12 for x in (*self._p, *urk.rotation_vector(self._R))])
        return self._pose

    def tcp_twist(self) -> np.ndarray:
        if self.mode in JOINT_MODES:
            return self.jacobian() @ self.qd * self.slider
        return self.arm.twist * self.slider

    def tcp_twist_list(self) -> list[float]:
        """tcp_twist() as floats."""
        if self.mode in JOINT_MODES:
            return (self.jacobian() @ self.qd * self.slider).tolist()
        k = self.slider
        return [x * k for x in self.arm.v + self.arm.w]

    def motion_outputs(self) -> tuple:
        """(TCP pose, TCP twist, qd) after the speed slider, as sequences of floats: what the output
        packers read of the motion, in one call."""
        k = self.slider
        if self.mode in JOINT_MODES:
            tw = (self.jacobian() @ self.qd * k).tolist()
        else:
            tw = self.arm.v + self.arm.w
            if k != 1.0:
                tw = [x * k for x in tw]
        pose = self._pose  # _tcp_pose_tuple(), its cache checked here
        if pose is None or self._kin_q is not self._q or self._kin_tcp is not self.T_flange_tcp:
            pose = self._tcp_pose_tuple()
        return pose, tw, (self._qd if k == 1.0 else [x * k for x in self._qd])

    # --- async operations (the script's write_async_progress_register) -------------------------
    def write_async(self, value: int) -> None:
        """value >= 0: running, with that progress (0 starts a new operation); < 0: finished."""
        self.async_wr_count = self.async_wr_count + 1 if self.async_wr_count < 127 else 0
        if value == 0:
            self.async_op_id = self.async_op_id + 1 if self.async_op_id < 127 else 0
        reg = self.async_wr_count * 65536 + self.async_op_id * 16777216
        if value >= 0:
            reg += min(value, 32767) + 32768
        self.out_int[self.reg + 2] = reg

    def start_motion(self, asynchronous: bool) -> bool:
        """A move command begins: returns True when the command is done at once (async)."""
        self.finish_async()  # the script's stop_async_move()
        if asynchronous:
            self.async_running = True
            self.write_async(0)
        self.sync_pending = not asynchronous
        return asynchronous

    def finish_async(self) -> None:
        if self.async_running:
            self.async_running = False
            self.write_async(-1)

    def finish_motion(self) -> None:
        """The running move (or path, or stop) reached its end."""
        if self.path:
            self.next_path_entry()
            return
        if self.sync_pending:
            self.sync_pending = False
            self.out_int[self.reg] = 2
        self.finish_async()

    # --- inputs ------------------------------------------------------------------------------
    def apply_inputs(self, values: dict, arrived: float | None = None) -> bool:
        """An input package, received at ``arrived`` (monotonic s; now if not given). Returns True when
        it held registers only (applying it again changes nothing: see :meth:`repeat_inputs`)."""
        now = time.monotonic() if arrived is None else arrived
        self.input_seq += 1
        self.last_input_time = now
        self.counts["input_packages"] += 1
        names = tuple(values)
        plan = _input_plans.get(names)
        if plan is None:
            plan = _input_plan(names)
        ints, doubles, other = plan
        in_int, in_double = self.in_int, self.in_double
        for name, i in ints:
            in_int[i] = int(values[name])
        for name, i in doubles:
            in_double[i] = float(values[name])
        if other:
            self._apply_io_inputs(values)
        if values.get(_IN_INT_NAMES[self.reg]) == CMD_SPEEDL:
            self.speedl_arrivals.append(now)
        return not other

    def repeat_inputs(self, values: dict, arrived: float) -> None:
        """The same registers-only package again, no other input since (``input_seq`` unchanged): the
        registers hold its values; only its arrival counts (watchdog, statistics)."""
        self.last_input_time = arrived
        self.counts["input_packages"] += 1
        if values.get(_IN_INT_NAMES[self.reg]) == CMD_SPEEDL:
            self.speedl_arrivals.append(arrived)

    def _apply_io_inputs(self, values: dict) -> None:
        """The inputs that are not registers: digital / analog outputs, speed slider, bit registers."""
        masked = (("standard_digital_output", "std_do"), ("configurable_digital_output", "conf_do"),
                  ("tool_digital_output", "tool_do"))
        for name, attr in masked:
            mask = values.get(name + "_mask", 0)
            if mask:
                setattr(self, attr, (getattr(self, attr) & ~mask) | (values.get(name, 0) & mask))
        amask = values.get("standard_analog_output_mask", 0)
        for i in range(2):
            if amask & (1 << i):
                self.analog_out[i] = float(values.get(f"standard_analog_output_{i}", 0.0))
        if values.get("speed_slider_mask", 0) & 1:
            f = float(values.get("speed_slider_fraction", 1.0))
            if np.isfinite(f):
                self.slider = min(1.0, max(0.0, f))
                self.log(f"speed slider {self.slider:.2f}")
        for k, name in ((0, "input_bit_registers0_to_31"), (32, "input_bit_registers32_to_63")):
            if name in values:
                self.in_bits = (self.in_bits & ~(0xFFFFFFFF << k)) | (int(values[name]) << k)

    # --- the control script's main loop, one controller cycle ----------------------------------
    def script_cycle(self) -> None:
        if self.runtime_state != RuntimeState.PLAYING or self.sync_pending:
            return  # a synchronous move is executing: the script is inside process_cmd
        cmd = self.in_int[self.reg]
        if cmd == CMD_SPEEDL:  # every cycle while a client streams speedL: no dispatch
            self._speedl()
            if self.runtime_state == RuntimeState.PLAYING:
                self.out_int[self.reg] = 1
        elif cmd in RT_COMMANDS:
            self.process(cmd)
            if self.runtime_state == RuntimeState.PLAYING:
                self.out_int[self.reg] = 1
        elif cmd == 0:
            self.executing = False
            self.out_int[self.reg] = 1
        elif not self.executing:
            self.executing = True
            done = self.process(cmd)
            if done and self.runtime_state == RuntimeState.PLAYING:
                self.out_int[self.reg] = 2

    def _out_doubles(self, values) -> None:
        for i, v in enumerate(values):
            self.out_double[self.reg + i] = float(v)

    def process(self, cmd: int) -> bool:
        """Execute one command; returns True when it is done at once."""
        if cmd == CMD_SPEEDL:
            self._speedl()
            return True
        r = self.reg
        d = self.in_double[r:r + 24]
        async_flag = self.in_int[r + 1] == 1
        self.counts[_CMD_COUNT_KEYS[cmd] if 0 <= cmd < 256 else f"cmd_{cmd}"] += 1
        if cmd == CMD_SERVOL:
            self._enter_cartesian("servo")
            self.servo = (T_from_ur_pose(d[0:6]), d[8], d[9], d[10])
        elif cmd in (CMD_MOVEL, CMD_MOVEL_FK):
            v = d[6] if d[6] > 0 else 0.25
            a = d[7] if d[7] > 0 else 1.2
            T_t = T_from_ur_pose(d[0:6]) if cmd == CMD_MOVEL else self.fk(np.array(d[0:6]))
            if not self._reachable(T_t, "moveL"):
                return False
            self.path = []
            done = self.start_motion(async_flag)
            self._enter_cartesian("move")
            self.move = (T_t, v, a, 0.0)
            self.log(f"moveL to {_fmt(ur_pose_from_T(T_t))}")
            return done
        elif cmd in (CMD_MOVEJ, CMD_MOVEJ_IK):
            v = d[6] if d[6] > 0 else 1.05
            a = d[7] if d[7] > 0 else 1.4
            q_t = np.array(d[0:6]) if cmd == CMD_MOVEJ else self.ik(T_from_ur_pose(d[0:6]))
            if q_t is None:
                self.stop_program("moveJ_IK: inverse kinematics failed (no solution)")
                return False
            if not urk.within_joint_limits(self.model, q_t):
                self.stop_program(f"moveJ: target {_fmt(q_t)} outside the joint limits")
                return False
            self.path = []
            done = self.start_motion(async_flag)
            self.mode, self.jtarget, self.servo, self.move = "movej", (q_t, v, a, 0.0), None, None
            self.log(f"moveJ to {_fmt(q_t)}")
            return done
        elif cmd == CMD_MOVE_PATH:
            if not self.path_program:
                self.stop_program("movePath: no path in the uploaded script")
                return False
            done = self.start_motion(async_flag)
            self.path = list(self.path_program)
            self.next_path_entry()
            return done
        elif cmd == CMD_SPEEDJ:
            a = d[6] if d[6] > 0 else 0.5
            if self.mode not in ("speedj", "movej", "stopj", "servoj"):
                self.qd = np.zeros(6)  # from a Cartesian mode: the joints start from rest
            self.mode, self.jtarget, self.servo, self.move, self.path = "speedj", (np.array(d[0:6]), a), None, None, []
        elif cmd == CMD_SERVOJ:
            if self.mode not in JOINT_MODES:
                self.qd = np.zeros(6)
            self.mode, self.servo, self.move, self.path = "servoj", None, None, []
            self.jtarget = (np.array(d[0:6]), max(d[9], 2 * self.dt))
        elif cmd in (CMD_SPEEDSTOP, CMD_SERVOSTOP):
            self.halt(d[0])
            self._mark_stop_cmd()
        elif cmd in (CMD_STOPL, CMD_STOPJ):
            moving = self.mode != "idle" or self.arm.moving or any(self._qd)
            self.log(f"{'stopL' if cmd == CMD_STOPL else 'stopJ'} at {float(np.linalg.norm(self.tcp_twist()[:3])):.4f} m/s, "
                     f"joints {_fmt(self.qd * self.slider)} rad/s")
            self.halt(d[0])
            self._mark_stop_cmd()
            if moving:
                return self.start_motion(async_flag)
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
        elif cmd in KINEMATICS_COMMANDS:
            return self.kinematics_command(cmd, d)
        elif cmd == CMD_ZERO_FT:
            self.log("zeroFtSensor: the emulated F/T sensor reads zero")
        else:
            self.refuse(REFUSED.get(cmd, f"command {cmd}"))
            return False
        return True

    def _speedl(self) -> None:
        """speedL(xd, acceleration): the Cartesian reference's commanded twist (process()'s, run directly
        by script_cycle every cycle while a client streams it)."""
        r = self.reg
        twist = self.in_double[r:r + 6]
        a = self.in_double[r + 6]
        self.counts["cmd_10"] += 1
        self.arm.limits = self.accel_limits(a if a > 0 else 0.25)
        if self.mode != "speed":  # in speed mode no servo, move or path target is set
            self._enter_cartesian("speed")
        self.arm.speed_base(twist)
        if any(twist):
            self.last_motion_cmd_ns = time.monotonic_ns()
        else:
            self._mark_stop_cmd()

    def _reachable(self, T_t: np.ndarray, what: str) -> bool:
        if self.ik(T_t) is None:
            self.stop_program(f"{what}: target {_fmt(ur_pose_from_T(T_t))} is out of reach (inverse kinematics failed)")
            return False
        return True

    def kinematics_command(self, cmd: int, d: list) -> bool:
        r = self.reg
        if cmd == 43:  # getForwardKinematics()
            self._out_doubles(self.tcp_pose())
        elif cmd == 44:  # getForwardKinematics(q, tcp_offset)
            self._out_doubles(ur_pose_from_T(self.fk(np.array(d[0:6]), T_from_ur_pose(d[6:12]))))
        elif cmd in (30, 46, 60, 61):  # getInverseKinematics / ...HasSolution (pose[, q_near, errors])
            q_near = np.array(d[6:12]) if cmd in (30, 61) else self.q
            q = self.ik(T_from_ur_pose(d[0:6]), q_near)
            if cmd in (60, 61):
                self.out_int[r + 1] = int(q is not None)
            elif q is None:
                self.stop_program(f"get_inverse_kin: no solution for {_fmt(d[0:6])}")
                return False
            else:
                self._out_doubles(q)
        elif cmd == 36:  # isPoseWithinSafetyLimits: reachable with the joints within their limits
            self.out_int[r + 1] = int(self.ik(T_from_ur_pose(d[0:6])) is not None)
        elif cmd == 37:  # isJointsWithinSafetyLimits
            self.out_int[r + 1] = int(urk.within_joint_limits(self.model, d[0:6]))
        elif cmd == 39:  # poseTrans(p_from, p_from_to)
            self._out_doubles(ur_pose_from_T(T_from_ur_pose(d[0:6]) @ T_from_ur_pose(d[6:12])))
        elif cmd == 29:  # setTcp: the flange stays, the TCP moves
            self.T_flange_tcp = T_from_ur_pose(d[0:6])
            self.halt()
            self._ref_at_tcp()
            self.log(f"TCP offset {_fmt(d[0:6])}")
        elif cmd == 40:  # getTCPOffset
            self._out_doubles(ur_pose_from_T(self.T_flange_tcp))
        elif cmd == 17:  # setPayload(mass, cog)
            self.payload = (d[0], tuple(d[1:4]), self.payload[2])
        elif cmd == 65:  # setTargetPayload(mass, cog, inertia)
            self.payload = (d[0], tuple(d[1:4]), tuple(d[4:10]))
        elif cmd == 47:  # isSteady
            self.out_int[r + 1] = int(self.mode in ("idle",) and not any(self._qd) and not self.arm.moving)
        elif cmd == 58:  # getActualToolFlangePose
            self._out_doubles(ur_pose_from_T(self.fk(T_flange_tcp=np.eye(4))))
        elif cmd == 26:  # getStepTime
            self.out_double[r] = self.dt
        elif cmd == 27:  # getActualJointPositionsHistory(steps)
            steps = max(0, self.in_int[r + 1])
            h = self.q_history
            self._out_doubles(h[max(0, len(h) - 1 - steps)])
        elif cmd == 28:  # getTargetWaypoint
            if self.mode == "move" and self.move is not None:
                self._out_doubles(ur_pose_from_T(self.move[0]))
            elif self.mode == "movej" and self.jtarget is not None:
                self._out_doubles(ur_pose_from_T(self.fk(self.jtarget[0])))
            else:
                self._out_doubles(self.tcp_pose())
        elif cmd == 70:  # getJacobian: column-major, registers 0-23 and 36-47 (as the script writes them)
            flat = urk.jacobian(self.model, self.q, self.T_flange_tcp).T.reshape(-1)
            for i, v in enumerate(flat):
                self.out_double[r + (i if i < 24 else i + 12)] = float(v)
        return True

    def _enter_cartesian(self, mode: str) -> None:
        if self.mode in JOINT_MODES:  # the Cartesian reference starts where the joints are, at rest
            self.qd = np.zeros(6)
            self._ref_at_tcp()
            self.jtarget = None
        self.path = [] if mode != "move" else self.path
        self.mode, self.servo, self.move = mode, None, None

    def _mark_stop_cmd(self) -> None:
        if self.stop_cmd_ns < self.last_motion_cmd_ns:
            self.stop_cmd_ns = time.monotonic_ns()

    # --- movePath: the entries ur-rtde injected into the uploaded script -----------------------
    def next_path_entry(self) -> None:
        index, kind, is_pose, vals, a, v, blend = self.path.pop(0)
        self.write_async(index)  # the injected signal_async_progress(i)
        blend = blend if self.path else 0.0
        vals = np.array(vals)
        if kind == "movej":
            q_t = self.ik(T_from_ur_pose(vals)) if is_pose else vals
            if q_t is None:
                self.stop_program(f"movePath entry {index}: inverse kinematics failed")
                return
            self.mode, self.jtarget, self.move = "movej", (q_t, v, a, blend), None
        else:  # movel, movep: linear in Cartesian space
            T_t = T_from_ur_pose(vals) if is_pose else self.fk(vals)
            if not self._reachable(T_t, f"movePath entry {index}"):
                return
            if self.mode in JOINT_MODES:
                self._ref_at_tcp()
            self.mode, self.move, self.jtarget = "move", (T_t, v, a, blend), None

    # --- motion, one controller cycle ----------------------------------------------------------
    def motion_cycle(self, dt: float) -> None:
        if self.mode in JOINT_MODES:
            self.joint_cycle(dt)
        else:
            self.cartesian_cycle(dt)
        self.q_history.append(self._q)

    def cartesian_cycle(self, dt: float) -> None:
        arm = self.arm
        if self.mode == "idle" and not self.sync_pending and not self._ref_was_moving and arm.at_rest \
                and not any(self._qd):
            self._ref_moving = False  # as below; the step and the tracking would change nothing
            return
        if self.mode == "servo" and self.servo is not None:
            T_t, _t, lookahead, gain = self.servo
            T = arm.T_base_tcp
            tau = max(lookahead, 2 * self.dt)  # first-order tracking with the lookahead time constant
            v = (T_t[:3, 3] - T[:3, 3]) / tau
            w = thetau_from_rotation(T_t[:3, :3] @ T[:3, :3].T) / tau
            arm.limits = self.base_limits
            arm.speed_base(np.concatenate([v, w]))
        elif self.mode == "move" and self.move is not None:
            T_t, vmax, a, blend = self.move
            T = arm.T_base_tcp
            dp = T_t[:3, 3] - T[:3, 3]
            dr = thetau_from_rotation(T_t[:3, :3] @ T[:3, :3].T)
            dist, ang = float(np.linalg.norm(dp)), float(np.linalg.norm(dr))
            if blend > 0 and dist < blend:
                self.log(f"blend ({blend} m) into the next path entry")
                self.finish_motion()  # blend: on to the next entry without stopping
                return
            if dist < 5e-4 and ang < 5e-3:
                arm.set_pose(T_t)
                self.mode, self.move = "idle", None
                self._track(dt)
                self.log("moveL done")
                self.finish_motion()
                return
            arm.limits = self.accel_limits(a)
            s = min(vmax, 0.9 * np.sqrt(2 * a * dist))
            if dist > 1e-6:
                v = dp / dist * s
                t_go = max(dist / max(s, 1e-6), self.dt)
                w = dr / t_go
            else:
                v = np.zeros(3)
                w = dr / ang * min(1.0, 0.9 * np.sqrt(2 * a * ang))
            arm.speed_base(np.concatenate([v, w]))
        elif self.mode == "idle" and self.sync_pending and not arm.moving:
            self.finish_motion()  # a synchronous stopL ended
        arm.step(dt)
        moving = arm.moving
        self._ref_moving, self._ref_was_moving = moving or self._ref_was_moving, moving  # this or the last step
        self._track(dt)

    def _track(self, dt: float) -> None:
        """The joints follow the Cartesian reference: one Newton step q += J^-1 e per cycle."""
        if self.mode == "idle" and not self._ref_moving and not any(self._qd):
            return  # at rest: the joints are where the reference is
        self._kin()
        p = self._p
        pr, ((a0, a1, a2), (b0, b1, b2), (c0, c1, c2)) = self.arm.p, self.arm.R
        (u0, u1, u2), (v0, v1, v2), (w0, w1, w2) = self._R
        # the rotation error E = R_ref R^T and its theta u from E's antisymmetric part (E is far from pi)
        sx = 0.5 * ((c0 * v0 + c1 * v1 + c2 * v2) - (b0 * w0 + b1 * w1 + b2 * w2))
        sy = 0.5 * ((a0 * w0 + a1 * w1 + a2 * w2) - (c0 * u0 + c1 * u1 + c2 * u2))
        sz = 0.5 * ((b0 * u0 + b1 * u1 + b2 * u2) - (a0 * v0 + a1 * v1 + a2 * v2))
        sn = math.sqrt(sx * sx + sy * sy + sz * sz)
        if sn >= 1e-12:
            k = math.atan2(sn, 0.5 * ((a0 * u0 + a1 * u1 + a2 * u2) + (b0 * v0 + b1 * v1 + b2 * v2)
                                      + (c0 * w0 + c1 * w1 + c2 * w2) - 1.0)) / sn
            sx, sy, sz = sx * k, sy * k, sz * k
        e = (pr[0] - p[0], pr[1] - p[1], pr[2] - p[2], sx, sy, sz)
        if not any(map(_TINY.__lt__, map(abs, e))):  # every |e_i| <= 1e-12 (a NaN is not above it either)
            if any(self._qd):
                self.qd = _ZERO6
            return
        self._sigma_countdown -= 1
        if self._sigma_countdown <= 0:
            self._sigma_countdown = SIGMA_EVERY  # checked every few cycles; the joint speed limit every cycle
            sigma = self._smallest_singular_value_if_low()
            if sigma is not None and sigma < SINGULARITY_SIGMA:
                self.qd = _ZERO6
                self._ref_at_tcp()
                self.stop_program(f"close to a singularity (smallest singular value of the Jacobian {sigma:.4f})")
                return
        dq = urk.solve_jacobian(self._Z, self._O, p, e)  # the Newton step J^-1 e
        if dq is None:  # exactly singular between two checks
            self.qd = _ZERO6
            self._ref_at_tcp()
            self.stop_program("close to a singularity (singular Jacobian)")
            return
        q = self._q
        qd = tuple([x / dt for x in dq])
        if all(map(operator.le, map(abs, qd), self._vmax_f)):  # False for NaN
            q_new = tuple(map(operator.add, q, dq))
            if all(map(operator.le, map(abs, q_new), self._qmax_f)):
                self._q, self._qd = q_new, qd  # _advance's check, done
            else:
                self._advance(q_new, qd)  # a protective stop
            return
        ratio = max(map(operator.truediv, map(abs, qd), self._vmax_f))
        if not ratio < math.inf:  # NaN or inf
            self._advance(tuple(map(operator.add, q, dq)), qd)  # a protective stop
            return
        # the joints cannot follow (near a singularity): slow down as the controller does, the joints at
        # their speed limit and the Cartesian reference restarted from rest at the TCP
        k = ratio * 1.0001  # just inside the limit _advance checks
        dq = [x / k for x in dq]
        self._advance(tuple(map(operator.add, q, dq)), tuple([x / dt for x in dq]))
        self._ref_at_tcp()
        self.counts["joint_speed_scaled"] += 1

    def _smallest_singular_value_if_low(self) -> float | None:
        """The Jacobian's smallest singular value, or None when it certainly is not below
        SINGULARITY_SIGMA: by Weyl's inequality sigma_min(J) >= sigma_min(J0) - |J - J0|_F, with J0 the
        Jacobian of the last SVD (which is done again only when that bound no longer holds)."""
        rows = self._jacobian_rows()
        last = self._last_svd
        if last is not None:
            sigma0, rows0 = last
            d2 = 0.0
            for ra, rb in zip(rows, rows0):
                for a, b in zip(ra, rb):
                    d2 += (a - b) * (a - b)
            if sigma0 - math.sqrt(d2) > SINGULARITY_SIGMA * (1.0 + 1e-9) + 1e-12:
                return None
        sigma = urk.singularity_measure(self.jacobian())
        self._last_svd = (sigma, rows)
        return sigma

    def _advance(self, q_new, qd) -> None:
        """Accept the new joint values unless they break a limit (then a protective stop, as a UR)."""
        if isinstance(q_new, np.ndarray):
            q_new, qd = tuple(q_new.tolist()), tuple(np.asarray(qd, dtype=float).tolist())
        if all(map(operator.le, map(abs, qd), self._vmax_f)) and \
                all(map(operator.le, map(abs, q_new), self._qmax_f)):  # False for NaN
            self._q, self._qd = q_new, qd
            return
        m = self.model
        q_a, qd_a = np.array(q_new), np.array(qd)
        if not (np.all(np.isfinite(q_a)) and np.all(np.isfinite(qd_a))):
            self.protective_stop("joint position or speed not finite")
            return
        over = np.abs(qd_a) > self._vmax
        if np.any(over):
            i = int(np.argmax(over))
            self.protective_stop(f"joint {i} speed limit ({abs(qd[i]):.2f} > {m.max_joint_speed[i]:.2f} rad/s)")
            return
        out = np.abs(q_a) > np.array(m.joint_limit)
        if np.any(out):
            self.protective_stop(f"joint {int(np.argmax(out))} position limit")
            return
        self._q, self._qd = q_new, qd

    def joint_cycle(self, dt: float) -> None:
        vmax = self._vmax_model
        a = 40.0
        if self.mode == "speedj":
            qd_t, a = self.jtarget
            target = np.clip(qd_t, -vmax, vmax)
        elif self.mode == "servoj":
            q_t, tau = self.jtarget
            target = np.clip((q_t - self.q) / tau, -vmax, vmax)
        elif self.mode == "movej":
            q_t, v, a, blend = self.jtarget
            dq = q_t - self.q
            L = float(np.max(np.abs(dq)))
            if blend > 0 and float(np.linalg.norm(self.fk(q_t)[:3, 3] - self.fk()[:3, 3])) < blend:
                self.log(f"blend ({blend} m) into the next path entry")
                self.finish_motion()
                return
            if L < 1e-6:
                self.q, self.qd = q_t.copy(), np.zeros(6)
                self.mode, self.jtarget = "idle", None
                self._ref_at_tcp()
                self.log("moveJ done")
                self.finish_motion()
                return
            s = min(v, 0.95 * np.sqrt(2 * a * L), L / dt)  # the leading joint: braking curve
            target = np.clip(dq / L * s, -vmax, vmax)
            a = max(a, s / dt) if s == L / dt else a  # the last step lands on the target
        else:  # stopj
            a = self.jtarget
            target = np.zeros(6)
            if not any(self._qd):
                self.mode, self.jtarget = "idle", None
                self._ref_at_tcp()
                if self.sync_pending or self.async_running:
                    self.finish_motion()
                return
        qd = self.qd + np.clip(target - self.qd, -a * dt, a * dt)
        self._advance(self.q + qd * dt, qd)
        if self.runtime_state == RuntimeState.PLAYING or self.mode in JOINT_MODES:
            self._ref_at_tcp()

    def tick(self) -> None:
        now = time.monotonic()
        new_ts = now - self.t0
        dt = max(new_ts - self.timestamp, 1e-6)
        if dt > MAX_STEP_S:  # the process stalled: the motion does not jump (the time a moving arm lost counts)
            if self.arm.moving or any(self._qd):
                self.clock_lost_s += dt - MAX_STEP_S
            dt = MAX_STEP_S
        self.timestamp = new_ts
        if self.freeze_mode and self.freeze_until and now >= self.freeze_until:
            self.freeze_mode, self.frozen_values = "", None
            self.log("stream unfrozen")
        if self.watchdog_period and self.runtime_state == RuntimeState.PLAYING \
                and now - self.last_input_time > self.watchdog_period:
            self.watchdog_trips += 1
            self.stop_program(f"RTDE watchdog: no input for {now - self.last_input_time:.3f} s")
        self.script_cycle()
        if self.slider > 0:
            self.motion_cycle(dt * self.slider)  # the speed slider scales the time of every motion

    def output_key(self) -> tuple:
        """What the outputs depend on besides the timestamp, T_flange_tcp (compared by identity: it is
        replaced, never changed in place) and output_lists(): equal keys, equal outputs."""
        arm = self.arm
        return (self, self._q, self._qd, arm.v, arm.w, self.mode, self.slider, self.robot_mode,
                self.safety_mode, self.runtime_state, self.estop, self.std_do, self.conf_do, self.tool_do,
                self.digital_in, self.payload, self.in_bits)

    def output_lists(self) -> list:
        """The lists the outputs read, changed in place (registers, analog IO)."""
        return [self.out_int, self.out_double, self.in_int, self.in_double, self.analog_out, self.analog_in]

    def output_values(self) -> dict:
        pose = self.tcp_pose()
        tw = list(self.tcp_twist())
        q = tuple(self.q)
        qd = tuple((self.qd * self.slider).tolist())
        vals = self._outputs
        vals.update({
            "timestamp": self.timestamp,
            "actual_TCP_pose": pose, "target_TCP_pose": pose,
            "actual_TCP_speed": tw, "target_TCP_speed": tw,
            "actual_q": q, "target_q": q, "actual_qd": qd, "target_qd": qd,
            "joint_mode": (255,) * 6 if self.robot_mode == RobotMode.RUNNING else (253,) * 6,
            "joint_temperatures": (30.0,) * 6,
            "actual_joint_voltage": (48.0,) * 6 if self.robot_mode >= RobotMode.IDLE else (0.0,) * 6,
            "robot_mode": self.robot_mode,
            "safety_mode": self.safety_mode,
            "safety_status": self.safety_mode,
            "runtime_state": self.runtime_state,
            "robot_status_bits": self.robot_status_bits(),
            "safety_status_bits": self.safety_status_bits(),
            "speed_scaling": self.slider, "target_speed_fraction": self.slider,
            "actual_main_voltage": 48.0, "actual_robot_voltage": 48.0 if self.robot_mode >= RobotMode.IDLE else 0.0,
            "actual_execution_time": 0.3,
            "actual_digital_output_bits": self.std_do | (self.conf_do << 8) | ((self.tool_do & 3) << 16),
            "actual_digital_input_bits": self.digital_in,
            "standard_analog_output0": self.analog_out[0], "standard_analog_output1": self.analog_out[1],
            "standard_analog_input0": self.analog_in[0], "standard_analog_input1": self.analog_in[1],
            "payload": self.payload[0], "payload_cog": self.payload[1], "payload_inertia": self.payload[2],
            "actual_tool_accelerometer": (0.0, 0.0, 9.81),
            "input_bit_registers0_to_31": self.in_bits & 0xFFFFFFFF,
            "input_bit_registers32_to_63": self.in_bits >> 32,
        })
        vals.update(zip(_OUT_INT_NAMES, self.out_int))
        vals.update(zip(_OUT_DOUBLE_NAMES, self.out_double))
        vals.update(zip(_IN_INT_NAMES, self.in_int))
        vals.update(zip(_IN_DOUBLE_NAMES, self.in_double))
        return vals

    def public_state(self) -> dict:
        return {
            "timestamp": self.timestamp, "clock_lost_s": self.clock_lost_s,
            "tcp_pose": self.tcp_pose(),
            "tcp_twist": list(self.tcp_twist()),
            "T_base_tcp": self.fk().tolist(),
            "q": list(self.q), "qd": list(self.qd), "model": self.model.name,
            "T_flange_tcp": self.T_flange_tcp.tolist(), "slider": self.slider,
            "digital_out": self.std_do | (self.conf_do << 8) | (self.tool_do << 16),
            "analog_out": list(self.analog_out), "payload": self.payload[0],
            "robot_mode": self.robot_mode, "safety_mode": self.safety_mode,
            "runtime_state": self.runtime_state, "mode": self.mode,
            "watchdog_period": self.watchdog_period, "watchdog_trips": self.watchdog_trips,
            "last_motion_cmd_ns": self.last_motion_cmd_ns, "stop_cmd_ns": self.stop_cmd_ns,
            "freeze": self.freeze_mode, "counts": dict(self.counts), "events": list(self.events)[-20:],
            "version": ".".join(map(str, self.version)), "rate_hz": self.rate_hz,
        }


# --- the output packers: one compiled function per output recipe ---------------------------------
# Each output as a Python expression of the state ``s`` (and of the locals below, computed once per
# package when the recipe needs them): the same values as ControllerState.output_values() (the tests
# compare the bytes for every output), without building the whole table of ~300 outputs every cycle.
# An output not listed has no model behind it and keeps its default (zero) value.
_PACK_MOTION = ("pose", "tw", "qd")  # the locals from ControllerState.motion_outputs()
_PACK_LOCALS = {"q": "q = s._q"}
_OUTPUT_EXPRESSIONS = {
    "timestamp": "s.timestamp",
    "actual_TCP_pose": "*pose", "target_TCP_pose": "*pose", "actual_TCP_speed": "*tw", "target_TCP_speed": "*tw",
    "actual_q": "*q", "target_q": "*q", "actual_qd": "*qd", "target_qd": "*qd",
    "joint_mode": "*((255,) * 6 if s.robot_mode == RUNNING else (253,) * 6)",
    "joint_temperatures": "*(30.0,) * 6",
    "actual_joint_voltage": "*((48.0,) * 6 if s.robot_mode >= IDLE else (0.0,) * 6)",
    "robot_mode": "s.robot_mode", "safety_mode": "s.safety_mode", "safety_status": "s.safety_mode",
    "runtime_state": "s.runtime_state",
    # ControllerState.robot_status_bits() / safety_status_bits() written out (no call per package)
    "robot_status_bits": "((1 if s.robot_mode >= IDLE else 0) | (2 if s.runtime_state == PLAYING else 0))",
    "safety_status_bits": "((NORMAL_BIT if s.safety_mode == NORMAL else PSTOP_BIT if s.safety_mode == PSTOP"
                          " else 0) | (ESTOP_BITS if s.estop else 0))",
    "speed_scaling": "s.slider", "target_speed_fraction": "s.slider",
    "actual_main_voltage": "48.0", "actual_robot_voltage": "(48.0 if s.robot_mode >= IDLE else 0.0)",
    "actual_execution_time": "0.3",
    "actual_digital_output_bits": "s.std_do | (s.conf_do << 8) | ((s.tool_do & 3) << 16)",
    "actual_digital_input_bits": "s.digital_in",
    "standard_analog_output0": "s.analog_out[0]", "standard_analog_output1": "s.analog_out[1]",
    "standard_analog_input0": "s.analog_in[0]", "standard_analog_input1": "s.analog_in[1]",
    "payload": "s.payload[0]", "payload_cog": "*s.payload[1]", "payload_inertia": "*s.payload[2]",
    "actual_tool_accelerometer": "0.0, 0.0, 9.81",
    "input_bit_registers0_to_31": "s.in_bits & 0xFFFFFFFF", "input_bit_registers32_to_63": "s.in_bits >> 32",
    **{f"output_int_register_{i}": f"s.out_int[{i}]" for i in range(48)},
    **{f"output_double_register_{i}": f"s.out_double[{i}]" for i in range(48)},
    **{f"input_int_register_{i}": f"s.in_int[{i}]" for i in range(48)},
    **{f"input_double_register_{i}": f"s.in_double[{i}]" for i in range(48)},
}
_packers: dict[tuple, object] = {}


_TIMESTAMP = struct.Struct(">d")


class OutputPacker:
    """Packs a recipe's data package from the ControllerState (header included), as
    ``recipe.pack_outputs(state.output_values())`` would: a compiled function (one struct.pack), and
    the last package kept: while nothing the outputs depend on has changed since the cycle before (the
    state's ``output_key()`` and its register / analog lists), only the timestamp is written into a
    copy of it. One per connection."""

    def __init__(self, recipe: rp.Recipe) -> None:
        self.fn, self.timestamp_offsets, self.keeps = _compiled_packer(recipe)
        self._q = self._key = self._tcp = self._lists = self._data = None

    def __call__(self, s: "ControllerState") -> bytes:
        if not self.keeps:  # no motion output (ur-rtde's control interface): packing is cheaper than checking
            return self.fn(s)
        if s._q is not self._q:  # the arm moved (the common case while it does): nothing to keep
            self._q, self._key, self._lists = s._q, None, None
            return self.fn(s)
        key, lists, tcp = s.output_key(), s.output_lists(), s.T_flange_tcp
        if self._lists is not None and key == self._key and tcp is self._tcp and lists == self._lists:
            data = bytearray(self._data)
            for off in self.timestamp_offsets:
                _TIMESTAMP.pack_into(data, off, s.timestamp)
            return bytes(data)
        data = self.fn(s)
        # keep it when the state stood still since the last cycle (it may again); a moving arm changes q
        # every cycle: nothing is copied then
        self._lists = [list(x) for x in lists] if key == self._key and tcp is self._tcp else None
        self._key, self._tcp, self._data = key, tcp, data
        return data


def output_packer(recipe: rp.Recipe) -> OutputPacker:
    """The packer of a recipe (see :class:`OutputPacker`)."""
    return OutputPacker(recipe)


def _compiled_packer(recipe: rp.Recipe) -> tuple:
    """(function of the ControllerState returning the whole data package, offsets of the timestamp in
    it, whether it reads the motion (worth keeping while the state stands still)): one struct.pack of one
    expression per output (generated source), built once per list of names."""
    key = (recipe.id, tuple(recipe.names))
    fn = _packers.get(key)
    if fn is not None:
        return fn
    if not recipe.valid:
        raise ValueError(f"recipe with unknown outputs: {recipe.names}")
    args, needs, fmt, stamps = [], set(), ">HBB", []
    for name in recipe.names:
        f = rp.TYPE_FORMATS[rp.OUTPUTS[name]]
        if name == "timestamp":
            stamps.append(struct.calcsize(fmt))
        expr = _OUTPUT_EXPRESSIONS.get(name)
        if expr is None:  # a constant: the output's default
            value = _DEFAULT_OUTPUTS[name]
            if not any(value if isinstance(value, tuple) else (value,)):  # zero: zero bytes, no argument
                fmt += f"{struct.calcsize('>' + f)}x"
                continue
            expr = "*" + repr(tuple(value)) if isinstance(value, tuple) else repr(value)
        needs |= {k for k in (*_PACK_LOCALS, *_PACK_MOTION) if re.search(rf"\*{k}\b", expr)}
        args.append(expr)
        fmt += f
    packer = struct.Struct(fmt)
    assert packer.size == recipe.struct.size + 3  # the header (3 bytes) + the recipe's layout
    lines = ["def pack(s):"] + [f"    {_PACK_LOCALS[k]}" for k in sorted(needs) if k in _PACK_LOCALS]
    if needs & set(_PACK_MOTION):
        lines.append(f"    {', '.join(_PACK_MOTION)} = s.motion_outputs()")
    lines.append(f"    return _S.pack({packer.size}, {rp.DATA_PACKAGE}, {recipe.id}, {', '.join(args)})")
    ns = {"_S": packer, "RUNNING": int(RobotMode.RUNNING), "IDLE": int(RobotMode.IDLE),
          "PLAYING": int(RuntimeState.PLAYING), "NORMAL": int(SafetyMode.NORMAL),
          "PSTOP": int(SafetyMode.PROTECTIVE_STOP), "NORMAL_BIT": _BIT_NORMAL, "PSTOP_BIT": _BIT_PROTECTIVE,
          "ESTOP_BITS": _BITS_ESTOP}
    exec(compile("\n".join(lines), f"<output packer {recipe.id}>", "exec"), ns)  # noqa: S102 - our own table
    if len(_packers) > 256:
        _packers.clear()
    fn = _packers[key] = (ns["pack"], tuple(stamps), bool(needs))
    return fn


_PATH_ENTRY = re.compile(r"signal_async_progress\((\d+)\)\s*(movej|movel|movep)\((p?)\[([^\]]*)\],\s*a=([^,]+),\s*v=([^,]+),"
                         r"\s*r=([^)]+)\)")


def parse_move_path(program: bytes) -> list[tuple]:
    """The movePath entries ur-rtde injects into exec_move_path(): (index, kind, is_pose, values, a, v, r)."""
    text = program.decode("ascii", "replace")
    start = text.find("def exec_move_path():")
    if start < 0:
        return []
    body = text[start:text.find("\n    end", start)]
    return [(int(i), kind, p == "p", [float(x) for x in vals.split(",")], float(a), float(v), float(r))
            for i, kind, p, vals, a, v, r in _PATH_ENTRY.findall(body)]


class RTDEConnection:
    """One RTDE client, served by the controller's own loop (:meth:`Controller.run`): a non-blocking
    socket, no threads. Until the client starts the stream (or sends data) its requests are answered as
    they arrive; then what it sends is read at the start of each controller cycle, as a controller samples
    its inputs once a cycle (input packages keep the kernel's receive time: the watchdog and ``cmd_stats``
    see when they arrived). The tick queues the data packages, of which only the newest ``QUEUE`` wait when the
    client does not read (a stalled client cannot stall the tick)."""

    QUEUE = 8

    def __init__(self, ctrl: "Controller", sock: socket.socket) -> None:
        self.ctrl, self.sock = ctrl, sock
        sock.setblocking(False)
        self.output: rp.Recipe | None = None
        self.packer = None  # output_packer(self.output)
        self.decimation = 1
        self.inputs: dict[int, rp.Recipe] = {}
        self.started = False
        self.setup_done = False  # started, or sent data: from then on read once a cycle
        self.alive = True
        self.queue: collections.deque = collections.deque(maxlen=self.QUEUE)
        self._sending = b""  # the package being written (never dropped half-way)
        self._inbuf = bytearray()  # what was read and is not a whole package yet
        self._rbuf = bytearray(65536)  # what one read takes
        self._rview = memoryview(self._rbuf)
        self._rbufs = [self._rbuf]
        self._arrived: float | None = None  # the receive time of the bytes being handled
        self._last_input: tuple | None = None  # (payload, ControllerState.input_seq after it, its values)
        self._stamps = False
        if _SO_TIMESTAMPNS is not None:
            try:
                sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                self._stamps = True
            except OSError:
                pass

    def fileno(self) -> int:
        return self.sock.fileno()

    def close(self) -> None:
        """From the controller's loop only (other threads: :meth:`shutdown`)."""
        if not self.alive:
            return
        self.alive = False
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass
        self.sock.close()

    def shutdown(self) -> None:
        """End the connection from any thread: the client sees it closed at once, the controller's loop
        then closes the socket."""
        try:
            self.sock.shutdown(socket.SHUT_RDWR)
        except OSError:
            pass

    # --- writing -------------------------------------------------------------------------------
    def enqueue(self, data: bytes) -> None:
        if self._sending or self.queue or not self.alive:
            self.queue.append(data)
            self.flush()
            return
        try:  # nothing waiting (the common case): straight to the socket
            n = self.sock.send(data)
        except (BlockingIOError, InterruptedError):
            n = 0
        except OSError:
            self.close()
            return
        if n < len(data):
            self._sending = data[n:]  # the rest goes first (flush)

    def wants_write(self) -> bool:
        return bool(self._sending or self.queue)

    def flush(self) -> None:
        """Write what the socket takes now."""
        while self.alive:
            if not self._sending:
                if not self.queue:
                    return
                self._sending = self.queue.popleft()
            try:
                n = self.sock.send(self._sending)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self.close()
                return
            self._sending = self._sending[n:]

    # --- reading -------------------------------------------------------------------------------
    def on_readable(self) -> None:
        """Read what the client sent (into a buffer kept for it: no allocation per read) and handle its
        complete packages."""
        arrived = None
        try:
            if self._stamps:
                n, anc, _flags, _addr = self.sock.recvmsg_into(self._rbufs, _ANC_SIZE)
                for level, kind, data in anc:
                    if kind == _SO_TIMESTAMPNS and level == _SOL_SOCKET and len(data) >= _TIMESPEC_SIZE:
                        sec, nsec = _TIMESPEC.unpack_from(data)
                        arrived = sec + nsec * 1e-9 - (time.time() - time.monotonic())
            else:
                n = self.sock.recv_into(self._rbuf)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self.close()
            return
        if not n:
            self.close()
            return
        now = time.monotonic()
        self._arrived = now if arrived is None or arrived > now else arrived
        if _QUICKACK is not None and (not self.started or self.decimation > 1):
            # acknowledge at once: ur-rtde's IO interface (no output stream) holds its next small package
            # until our ACK; a client streaming at the controller rate gets it with every cycle's package
            try:
                self.sock.setsockopt(socket.IPPROTO_TCP, _QUICKACK, 1)
            except OSError:
                pass
        buf = self._inbuf
        if not buf and n >= 3:
            size, ptype = rp.HEADER.unpack_from(self._rbuf)
            if size == n:  # one whole package, nothing left over (a client's package of the cycle)
                payload = bytes(self._rview[3:n])
                last, cs = self._last_input, self.ctrl.state
                if last is not None and ptype == rp.DATA_PACKAGE and last[0] == payload:
                    with cs.lock:  # _handle's repeated package, without its dispatch
                        if last[1] == cs.input_seq:
                            cs.repeat_inputs(last[2], self._arrived)
                            return
                try:
                    self._handle(ptype, payload)
                except (struct.error, IndexError):
                    self.close()
                return
        buf += self._rview[:n]
        while len(buf) >= 3 and self.alive:
            size, ptype = rp.HEADER.unpack_from(buf)
            size = max(size, 3)
            if len(buf) < size:
                break
            payload = bytes(buf[3:size])
            del buf[:size]
            try:
                self._handle(ptype, payload)
            except (struct.error, IndexError):
                self.close()

    def _reply(self, ptype: int, payload: bytes = b"") -> None:
        self.enqueue(rp.pack(ptype, payload))

    def _handle(self, ptype: int, payload: bytes) -> None:
        cs = self.ctrl.state
        if ptype == rp.DATA_PACKAGE:
            self.setup_done = True
            recipe = self.inputs.get(payload[0]) if payload else None
            if recipe is not None:
                with cs.lock:
                    last = self._last_input
                    if last is not None and last[0] == payload and last[1] == cs.input_seq:
                        cs.repeat_inputs(last[2], self._arrived)  # the registers hold these values already
                    else:
                        values = recipe.unpack_inputs(payload[1:])
                        registers_only = cs.apply_inputs(values, self._arrived)
                        self._last_input = (payload, cs.input_seq, values) if registers_only else None
        elif ptype == rp.REQUEST_PROTOCOL_VERSION:
            self._reply(ptype, b"\x01")
        elif ptype == rp.GET_URCONTROL_VERSION:
            self._reply(ptype, struct.pack(">4I", *cs.version))
        elif ptype == rp.SETUP_OUTPUTS:
            freq = struct.unpack(">d", payload[:8])[0]
            recipe = rp.Recipe(1, rp.parse_names(payload[8:]), rp.OUTPUTS)
            if recipe.valid:
                self.output, self.packer = recipe, output_packer(recipe)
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
            self.setup_done |= ok
        elif ptype == rp.PAUSE:
            self.started = False
            self._reply(ptype, b"\x01")


class Controller:
    def __init__(self, host: str, version: str, control_port: int, pose: np.ndarray,
                 pstop_cooldown_s: float, model_name: str | None = None) -> None:
        self.host = host
        v = _parse_version(version)
        self.rate_hz = 125.0 if v[0] <= 3 else 500.0
        model_name = model_name or ("UR5" if v[0] <= 3 else "UR5e")
        self.state = ControllerState(v, pose, pstop_cooldown_s, self.rate_hz, model_name)
        self.polyscope = f"URSoftware {v[0]}.{v[1]}.{v[2]}.{v[3]} (Dec 14 2026)"
        self.rtde_conns: list[RTDEConnection] = []  # served by run()'s loop (only it changes the list)
        self._new_rtde: list[RTDEConnection] = []  # accepted, not yet taken over by the loop
        self.other_socks: list[socket.socket] = []
        self.conn_lock = threading.Lock()
        self.running = True
        self.control_port = control_port
        self.ticks = 0
        self.tick_times: collections.deque = collections.deque(maxlen=20000)  # cycle start times
        self._polled: list = []  # the streaming connections of _poll (see _poll_conns)
        self._poll, self._poll_fds = select.poll(), {}
        self.cpu_mark = (time.monotonic(), time.process_time())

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
            self._new_rtde.append(conn)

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
                return w.model.name.rstrip("e")
            if low == "get loaded program":  # an uploaded script is not a loaded program (as on a robot)
                return "No program loaded"
            if low.startswith("load "):
                return f"File not found: {cmd[5:].strip()}"  # the emulator has no programs on disk
            if low == "isprogramsaved":
                return "false"
            if low.startswith("addtolog "):
                return "Added log message"
            if low == "restart safety":
                if w.estop:
                    return "Failed to execute: restart safety"
                w.stop_program("restart safety")
                w.safety_mode = SafetyMode.NORMAL
                w.robot_mode = RobotMode.POWER_OFF  # the controller restarts safety with the arm powered off
                w.log("safety restarted: robot powered off")
                return "Restarting safety"
            if low == "shutdown":
                w.stop_program("shutdown")
                w.robot_mode = RobotMode.POWER_OFF
                return "Shutting down"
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

    _STOP_LINE = re.compile(r"^(halt|stop[lj]\(\s*([0-9.eE+-]+)?.*\))\s*$")

    def _script_line(self, line: str) -> None:
        """A one-line program: as on the controller it replaces the running program; halt / stopj(a) /
        stopl(a) stop it (the arm decelerates); any other statement is refused (not interpreted)."""
        if not line or line.startswith("#"):
            return
        w = self.state
        m = self._STOP_LINE.match(line)
        if m:
            w.stop_program(f"script line {line!r}")
            if m.group(2):
                w.halt(float(m.group(2)))
            return
        w.counts["refused"] += 1
        w.stop_program(f"script line {line!r}")
        w.log(f"refused: script line {line!r} is not emulated (URScript is not interpreted)")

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
                        lines, buf = buf.decode("ascii", "replace").splitlines(), b""
                        with self.state.lock:
                            for line in (ln.strip() for ln in lines):
                                self._script_line(line)
                    continue
                e = self._END.search(buf, m.end())
                if e is None:
                    continue
                program, buf = buf[m.start():e.end()], buf[e.end():]
                w = self.state
                with w.lock:
                    w.counts["scripts"] += 1
                    if w.runtime_state == RuntimeState.PLAYING:
                        w.stop_program("new program uploaded")
                    if b"rtde_cmd()" not in program:
                        # not ur-rtde's control script (sendCustomScript...): URScript is not interpreted.
                        # ur-rtde waits (600 s) for the custom script's "done" and nothing else, then
                        # re-uploads its control script and raises when that does not run within 5 s:
                        # answer "done" and hold the re-upload for 6 s, so the call raises instead of hanging
                        w.counts["refused"] += 1
                        w.log("refused: custom URScript program is not emulated (not played; the next control "
                              "script upload is held for 6 s so that the ur-rtde call raises)")
                        w.out_int[w.reg] = 2
                        w.hold_uploads_until = time.monotonic() + CUSTOM_SCRIPT_HOLD_S
                        continue
                    if time.monotonic() < w.hold_uploads_until:
                        w.log("program not started: a refused custom script is being reported")
                        continue
                    m_reg = re.search(rb"reg_offset_int\s*=\s*(?:#[^\n]*\n)?\s*(\d+)", program)  # ur-rtde injects the
                    # number after the comment: "reg_offset_int = # int register offset\n24"
                    w.reg = int(m_reg.group(1)) if m_reg else 0
                    w.path_program = parse_move_path(program)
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
                q = w.ik(T_from_ur_pose(vals))
                if q is None:
                    return {"ok": False, "error": f"pose {list(vals)} is out of reach of a {w.model.name}"}
                w.set_q(q)
            return {"ok": True, "q": list(q)}
        if cmd == "set_q":
            vals = np.array([float(a) for a in args])
            with w.lock:
                if not urk.within_joint_limits(w.model, vals):
                    return {"ok": False, "error": "set_q needs 6 joint values within the joint limits"}
                w.set_q(vals)
            return {"ok": True}
        if cmd == "set_digital_input":  # index 0-7 standard, 8-15 configurable, 16-17 tool
            if len(args) != 2 or not 0 <= int(args[0]) < 18:
                return {"ok": False, "error": "set_digital_input index(0-17) 0|1"}
            with w.lock:
                bit = 1 << int(args[0])
                w.digital_in = (w.digital_in | bit) if int(args[1]) else (w.digital_in & ~bit)
            return {"ok": True}
        if cmd == "set_analog_input":
            if len(args) != 2 or args[0] not in ("0", "1"):
                return {"ok": False, "error": "set_analog_input 0|1 value"}
            with w.lock:
                w.analog_in[int(args[0])] = float(args[1])
            return {"ok": True}
        if cmd == "cmd_stats":
            with w.lock:
                arr = np.array(w.speedl_arrivals)
            out = {"ok": True, "count": int(arr.size)}
            if arr.size:  # the first and last arrival (monotonic s)
                out.update(first=float(arr[0]), last=float(arr[-1]))
            if arr.size > 2:
                p = np.diff(arr) * 1e3
                out.update(mean_ms=float(p.mean()), std_ms=float(p.std()), p50_ms=float(np.percentile(p, 50)),
                           p99_ms=float(np.percentile(p, 99)), max_ms=float(p.max()),
                           rate_hz=float((arr.size - 1) / (arr[-1] - arr[0])))
            return out
        if cmd == "reset_stats":
            with w.lock:
                w.speedl_arrivals.clear()
                w.counts.clear()
            self.tick_times.clear()
            self.cpu_mark = (time.monotonic(), time.process_time())
            return {"ok": True}
        if cmd == "cycle_stats":  # the controller's own cycle: periods and CPU share since reset_stats
            t = np.array(self.tick_times)
            wall0, cpu0 = self.cpu_mark
            out = {"ok": True, "cycles": int(t.size),
                   "cpu_share": (time.process_time() - cpu0) / max(time.monotonic() - wall0, 1e-9)}
            if t.size > 2:
                p = np.diff(t) * 1e3
                out.update(mean_ms=float(p.mean()), p50_ms=float(np.percentile(p, 50)),
                           p99_ms=float(np.percentile(p, 99)), max_ms=float(p.max()))
            return out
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
        """Close every RTDE, dashboard and script connection (from any thread: the RTDE sockets are shut
        down at once, and closed by the loop)."""
        with self.conn_lock:
            conns, socks = self.rtde_conns + self._new_rtde, self.other_socks
            self.other_socks = []
        for conn in conns:
            conn.shutdown()
        for s in socks:
            try:
                s.shutdown(socket.SHUT_RDWR)
                s.close()
            except OSError:
                pass

    # --- the controller loop -----------------------------------------------------------------
    def run(self) -> None:
        """The controller: one tick every 1/rate s on an absolute deadline. The RTDE connections are
        served from the same thread: a client that has finished its setup (started its stream or sent
        data) is read at the start of each tick, so that a cycle costs one wake-up; until then, and while
        a client does not take what is written to it, the loop waits in select() for its socket or the
        deadline, whichever comes first (a connection accepted meanwhile is taken over at once after).
        Dashboard, script and control connections have their own threads (rare traffic)."""
        self.listeners = [self._listen(RTDE_PORT, self._on_rtde), self._listen(DASHBOARD_PORT, self._on_dashboard),
                          self._listen(SCRIPT_PORT, self._on_script), self._listen(PRIMARY_PORT, self._on_script),
                          self._listen(SECONDARY_PORT, self._on_script),
                          self._listen(self.control_port, self._on_control)]
        print(f"ur_controller ready on {self.host} (version {'.'.join(map(str, self.state.version))}, "
              f"{self.rate_hz:.0f} Hz, control port {self.control_port})", flush=True)
        period = 1.0 / self.rate_hz
        deadline = time.monotonic()
        try:
            while self.running:
                if self._new_rtde:
                    self._take_new_connections()
                delay = deadline - time.monotonic()
                if delay <= 0:
                    self._tick()
                    deadline += period
                    if deadline - time.monotonic() < -0.1:
                        deadline = time.monotonic()  # fell far behind: resynchronise
                    continue
                for c in self.rtde_conns:  # the common case: every client streaming, nothing left to write
                    if not c.alive or not c.setup_done or c._sending or c.queue:
                        break
                else:
                    time.sleep(min(delay, 0.01))  # cheaper than select() (its wake-up costs twice as much)
                    continue
                if not all(c.alive for c in self.rtde_conns):
                    self.rtde_conns = [c for c in self.rtde_conns if c.alive]
                conns = self.rtde_conns
                setup = [c for c in conns if not c.setup_done]
                writes = [c for c in conns if c.wants_write()]
                if not setup and not writes:
                    time.sleep(min(delay, 0.01))  # (the dead ones pruned)
                    continue
                readable, writable, _ = select.select(setup, writes, [], min(delay, 0.01))
                for c in readable:
                    if c.alive:
                        c.on_readable()
                for c in writable:
                    if c.alive:
                        c.flush()
        finally:
            self.drop_connections()
            self._take_new_connections()
            for c in self.rtde_conns:
                c.close()
            for s in self.listeners:
                s.close()

    def _take_new_connections(self) -> None:
        with self.conn_lock:
            new, self._new_rtde = self._new_rtde, []
        self.rtde_conns = [c for c in self.rtde_conns if c.alive] + new

    def _tick(self) -> None:
        """One controller cycle: the state, then a data package to each started client due this cycle
        (packed under the lock: one consistent state; written after it)."""
        self.tick_times.append(time.monotonic())
        streaming = [c for c in self.rtde_conns if c.setup_done and c.alive]
        w = self.state
        packages = []
        n = self.ticks + 1
        with w.lock:
            if streaming:  # what the clients sent since the last cycle
                if streaming != self._polled:
                    self._poll_conns(streaming)
                conn_of = self._poll_fds
                for fd, _ev in self._poll.poll(0):
                    c = conn_of[fd]
                    if c.alive:
                        c.on_readable()
            conns = [c for c in streaming if c.started and c.alive and c.packer is not None
                     and (c.decimation == 1 or n % c.decimation == 0)]
            w.tick()
            if conns and w.freeze_mode != "silent":
                frozen = None
                if w.freeze_mode == "stale":
                    if w.frozen_values is None:
                        w.frozen_values = dict(w.output_values())
                    frozen = w.frozen_values
                for c in conns:
                    try:
                        packages.append((c, c.packer(w) if frozen is None else c.output.pack_outputs(frozen)))
                    except (struct.error, KeyError) as e:
                        print(f"ur_controller: cannot pack outputs: {e}", file=sys.stderr, flush=True)
                        c.close()
        self.ticks = n
        for c, data in packages:
            c.enqueue(data)

    def _poll_conns(self, conns: list) -> None:
        """A poll object for these connections (rebuilt when the list of streaming clients changes: a
        closed one leaves it, so a reused descriptor number is never another's)."""
        self._poll = select.poll()
        self._poll_fds = {}
        for c in conns:
            fd = c.fileno()
            self._poll.register(fd, select.POLLIN)
            self._poll_fds[fd] = c
        self._polled = list(conns)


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


def model_reaching(version: str, pose: str | None) -> str:
    """The arm for an emulator started at ``pose`` (x,y,z,rx,ry,rz): the generation's default (UR5e for 5.x,
    UR5 for 3.x), or the first larger arm (UR10e / UR10, then UR20) that holds the start pose comfortably
    inside its workspace (smallest singular value of the Jacobian >= COMFORT_SIGMA); servocell's simulated
    scenes are laid out around 1 m from the base, beyond a UR5's reach. The default when none does (the
    emulator then says why it cannot start)."""
    names = ("UR5", "UR10", "UR20") if _parse_version(version)[0] <= 3 else ("UR5e", "UR10e", "UR20")
    if pose:
        T = T_from_ur_pose([float(x) for x in pose.split(",")])
        for name in names:
            m = urk.model(name)
            q = urk.inverse_nearest(m, T, HOME_Q)
            if q is not None and urk.singularity_measure(urk.jacobian(m, q)) >= COMFORT_SIGMA:
                return name
    return names[0]


# The pid of the process an EmulatorProcess's emulator goes with, when set in the environment: instead
# of its parent (``--owner PID`` for ``--exit-with-parent``). A fault campaign that kills the runtime
# (`servocell run`, which starts the emulator) sets it to its own pid, so that the arm can be watched
# at the emulator after the runtime is gone (bench/faults.py, tests/test_faults.py).
OWNER_ENV = "SERVOCELL_UR_EMULATOR_OWNER"


def control_request(file, lock, command: str, where: str) -> dict:
    """One command on an emulator's control channel (a socket file) and its JSON reply, under ``lock``:
    one request and its reply at a time (two threads interleaving took each other's replies)."""
    with lock:
        file.write(command.encode() + b"\n")
        file.flush()
        line = file.readline()
    if not line:
        raise ConnectionError(f"emulator control channel {where} closed")
    return json.loads(line)


class EmulatorProcess:
    """``python -m servocell.sim.ur_controller`` in a subprocess, with its control channel. It exits
    with this process (``--exit-with-parent``), or with the process of pid ``$SERVOCELL_UR_EMULATOR_OWNER``
    when that is set (``--owner``: :data:`OWNER_ENV`).

    Always close it (``with EmulatorProcess(...) as emu:`` or ``try/finally emu.close()``)."""

    def __init__(self, host: str | None = None, version: str = "5.11.1", pstop_cooldown_s: float = 0.2,
                 pose: str | None = None, control_port: int = CONTROL_PORT, timeout_s: float = 10.0,
                 extra_args: list[str] | None = None, model: str | None = None) -> None:
        import subprocess

        self.host = host or free_loopback_address()
        self.control_port = control_port
        self.model = model or model_reaching(version, pose)
        args = [sys.executable, "-m", "servocell.sim.ur_controller", "--host", self.host, "--version", version,
                "--control-port", str(control_port), "--pstop-cooldown", str(pstop_cooldown_s),
                "--model", self.model]
        owner = os.environ.get(OWNER_ENV, "").strip()
        args += ["--owner", owner] if owner else ["--exit-with-parent"]
        if pose:
            args += ["--pose", pose]
        args += extra_args or []
        import tempfile

        self._log = tempfile.TemporaryFile("w+")
        self.proc = subprocess.Popen(args, stdout=self._log, stderr=subprocess.STDOUT, text=True)
        self._sock = None
        # one request and its reply at a time: the runtime's run loop, its report and a test's polling
        # share the channel (two threads interleaving took each other's replies and hung a report)
        self._lock = threading.Lock()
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
        """Send one control-channel command; returns the JSON reply (thread-safe)."""
        return control_request(self._file, self._lock, command, f"{self.host}")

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
    ap.add_argument("--model", default=None, choices=sorted(urk.MODELS),
                    help="the arm (DH parameters, joint limits); default UR5e for 5.x, UR5 for 3.x")
    ap.add_argument("--pstop-cooldown", type=float, default=5.0,
                    help="seconds before 'unlock protective stop' is accepted (real controller: 5)")
    ap.add_argument("--exit-with-parent", action="store_true",
                    help="exit when the process that started this one dies (EmulatorProcess sets it: no orphans)")
    ap.add_argument("--owner", type=int, default=None, metavar="PID",
                    help="as --exit-with-parent, but exit when the process PID ends (a fault campaign that "
                         "kills the runtime which started this emulator and watches the arm here after it)")
    args = ap.parse_args(argv)
    pose = np.array([float(x) for x in args.pose.split(",")])
    if pose.shape != (6,):
        ap.error("--pose needs 6 comma-separated numbers")
    if args.owner is not None and args.owner <= 0:
        ap.error(f"--owner needs a process id > 0, got {args.owner}")
    if args.exit_with_parent or args.owner is not None:
        # a Ctrl-C reaches the whole process group: the parent (servocell run) stops the cell in order,
        # arm first, and this controller must still answer while it does (it goes with the parent)
        import signal

        signal.signal(signal.SIGINT, signal.SIG_IGN)
        parent = os.getppid()

        def alive() -> bool:
            if args.owner is None:
                return os.getppid() == parent
            try:
                os.kill(args.owner, 0)
            except ProcessLookupError:
                return False
            except PermissionError:  # there, another user's
                pass
            return True

        def watch() -> None:
            while alive():
                time.sleep(0.5)
            os._exit(0)

        threading.Thread(target=watch, daemon=True, name="parent-watch").start()
    from servocell.drivers.realtime import ARM_NICE, raise_priority

    raise_priority(ARM_NICE)  # it stands for a controller with its own CPU: the host's load should not slow it
    try:
        ctrl = Controller(args.host, args.version, args.control_port, pose, args.pstop_cooldown, args.model)
    except ValueError as e:
        ap.error(str(e))
    try:
        ctrl.run()
    except KeyboardInterrupt:
        pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
