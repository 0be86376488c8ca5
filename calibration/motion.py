"""Moving the arm to a pose with speed commands only (URArm streams twists; it has no moveL).

    move_to(arm, T_base_target)      # P control on the pose error, in the TCP frame

The arm must move its TCP with ``speed_camera`` (``T_tcp_camera`` = identity: the twist is the
TCP's, in the TCP frame), as the calibration procedures open it (cell.devices.open_devices). The
error is split as translation in the base frame (a straight line) and theta-u in the TCP frame;
each is driven to zero at ``gain`` (1/s), within ``max_linear_speed`` / ``max_angular_speed`` and
the arm's own limits (the driver clamps again and keeps the TCP in its workspace box). A target
outside that box, an arm that refuses motion or a pose not reached in time raises PoseNotReached.
"""

from __future__ import annotations

import time

import numpy as np

from servocell.calibration.errors import CalibrationRefused
from servocell.drivers.interfaces import Arm
from servocell.servo.geometry import rotation_angle, thetau_from_rotation


class PoseNotReached(CalibrationRefused):
    """The arm could not reach a target pose; the message says why."""


SAFETY_STOPS = ("protective_stop", "emergency_stop")


def recover(arm: Arm, log=None, timeout_s: float = 10.0) -> bool:
    """After the arm refused motion: re-enable the driver when the cause was a communication fault
    (a stale state, the control script stopped by the controller's watchdog, a client restart: a
    loaded machine), never after a protective or emergency stop. Returns True when READY again."""
    st = arm.state()
    if st.status.value in SAFETY_STOPS or any(s in st.reason for s in SAFETY_STOPS + ("safety",)):
        return False
    if log is not None:
        log(f"the arm refused motion ({st.status.value}: {st.reason}): a communication fault, re-enabling it")
    return bool(arm.enable(timeout_s))


def pose_error(T_base_tcp: np.ndarray, T_base_target: np.ndarray) -> tuple[float, float]:
    """(distance m, rotation deg) between the TCP and the target."""
    d = float(np.linalg.norm(T_base_target[:3, 3] - T_base_tcp[:3, 3]))
    return d, float(np.degrees(rotation_angle(T_base_tcp[:3, :3].T @ T_base_target[:3, :3])))


def in_workspace(arm: Arm, T_base_target: np.ndarray, margin_m: float = 0.0) -> bool:
    lo = np.asarray(arm.limits.workspace_min, float) + margin_m
    hi = np.asarray(arm.limits.workspace_max, float) - margin_m
    p = np.asarray(T_base_target, float)[:3, 3]
    return bool(np.all(p >= lo) and np.all(p <= hi))


def _toward(error: np.ndarray, gain: float, v_max: float, accel: float) -> np.ndarray:
    """A velocity along the error: P control, at most v_max and the speed that can still brake
    to rest over the remaining error at ``accel``."""
    e = float(np.linalg.norm(error))
    if e == 0.0:
        return np.zeros(3)
    return error / e * min(gain * e, v_max, np.sqrt(2.0 * accel * e))


def move_to(arm: Arm, T_base_target: np.ndarray, *, gain: float = 4.0, max_linear_speed: float | None = None,
            max_angular_speed: float | None = None, tol_m: float = 2e-3, tol_deg: float = 0.3,
            timeout_s: float = 20.0, settle_s: float = 0.15, period_s: float = 0.01, recoveries: int = 1, log=None):
    """Drive the TCP to ``T_base_target`` (4x4, base frame) and stop there; returns the arm state
    once it has been within (tol_m, tol_deg) and at rest for ``settle_s``. Raises PoseNotReached
    (the arm stopped) when the target is outside the workspace, the arm refuses motion, or the
    pose is not reached within ``timeout_s``. A communication fault is recovered ``recoveries``
    times (see :func:`recover`; ``log``: where to say so)."""
    T_goal = np.asarray(T_base_target, float)
    if not in_workspace(arm, T_goal):
        lim = arm.limits
        raise PoseNotReached(f"target TCP position {np.round(T_goal[:3, 3], 3).tolist()} m is outside the arm's "
                             f"workspace {list(lim.workspace_min)} .. {list(lim.workspace_max)}")
    v_max = min(max_linear_speed or np.inf, arm.limits.max_linear_speed)  # default: the arm's limits
    w_max = min(max_angular_speed or np.inf, arm.limits.max_angular_speed)
    # UR's speedL applies one acceleration (m/s^2, and rad/s^2 for the rotation): brake in time with
    # 70 % of it (the speed along a braking curve sqrt(2 a e), P control near the target)
    acc_v = 0.7 * arm.limits.max_linear_accel
    acc_w = 0.7 * min(arm.limits.max_linear_accel, arm.limits.max_angular_accel)
    end = time.monotonic() + timeout_s
    reached_since = None
    try:
        while True:
            st = arm.state()
            T = st.T_base_tcp
            d, a = pose_error(T, T_goal)
            now = time.monotonic()
            if d <= tol_m and a <= tol_deg:
                if reached_since is None:
                    reached_since = now
                    arm.stop()
                still = float(np.linalg.norm(st.tcp_twist[:3])) < 1e-3 and float(np.linalg.norm(st.tcp_twist[3:])) < 5e-3
                if still and now - reached_since >= settle_s:
                    return st
            else:
                reached_since = None
                R = T[:3, :3]
                e_t = R.T @ (T_goal[:3, 3] - T[:3, 3])  # TCP axes: a straight line in the base frame
                e_r = thetau_from_rotation(R.T @ T_goal[:3, :3])
                v, w = _toward(e_t, gain, v_max, acc_v), _toward(e_r, gain, w_max, acc_w)
                if not arm.speed_camera(np.concatenate([v, w])):
                    st = arm.state()
                    if recoveries > 0 and recover(arm, log):
                        recoveries -= 1
                        continue
                    raise PoseNotReached(f"the arm refused motion: {st.status.value} {st.reason}".strip())
            if now > end:
                raise PoseNotReached(f"pose not reached within {timeout_s:.0f} s: still {d * 1000:.1f} mm, "
                                     f"{a:.2f} deg away (an obstacle, a limit, or the workspace box?)")
            time.sleep(period_s)
    except BaseException:
        arm.stop()
        raise


def nearest_first(T_start: np.ndarray, targets: list[np.ndarray], metre_per_rad: float = 0.2) -> list[int]:
    """An order of the targets that keeps each move short (greedy nearest neighbour, a rotation
    of 1 rad counting as ``metre_per_rad`` of travel)."""
    left = list(range(len(targets)))
    order, T = [], T_start
    while left:
        cost = [pose_error(T, targets[i])[0] + np.radians(pose_error(T, targets[i])[1]) * metre_per_rad for i in left]
        k = left.pop(int(np.argmin(cost)))
        order.append(k)
        T = targets[k]
    return order
