"""``servocell arm ...``: jog and status of a UR arm (a real controller or ``sim.ur_controller``).

    servocell arm status --host H
    servocell arm jog --host H --twist vx,vy,vz,wx,wy,wz --seconds S [--max-linear-speed ...]
    servocell arm jog --config CELL.toml --twist ... --seconds S     # the cell's [arm] host and workspace box

The jog twist is the TCP twist in the base frame (m/s, rad/s), clamped by the driver's limits and
kept in a workspace box: the cell's ([arm] workspace_min / workspace_max) with --config, else
--workspace-min / --workspace-max (default -1,-1,0 .. 1,1,1.2 m: never below the base); the jog
prints which box it applies. With --config the speeds and accelerations are also at most the cell's.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time

import numpy as np

from servocell.cell.cli.args import add_config, load_cell_config, vector
from servocell.cell.config import ConfigError
from servocell.drivers.interfaces import ArmLimits, ArmStatus
from servocell.drivers.ur import URArm, read_status

log = logging.getLogger(__name__)

DEFAULT_BOX = ("-1,-1,0", "1,1,1.2")  # m, base frame: z >= 0, the jog never goes below the robot's base


def register(subparsers) -> None:
    arm = subparsers.add_parser("arm", description="Talk to a UR controller through RTDE.")
    sub = arm.add_subparsers(dest="arm_command", metavar="ARM_COMMAND")

    st = sub.add_parser("status", help="print pose, robot mode, safety and program state")
    st.add_argument("--host", required=True, help="controller address")
    st.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the controller")
    st.set_defaults(func=_status)

    jog = sub.add_parser("jog", help="stream a base-frame TCP twist for some seconds, then stop")
    jog.add_argument("--host", help="controller address (default: the --config's [arm] host)")
    add_config(jog, help="the cell whose [arm] workspace box (and host, speed and acceleration limits) the jog keeps to")
    jog.add_argument("--twist", type=vector("VX,VY,VZ,WX,WY,WZ"), required=True, metavar="VX,VY,VZ,WX,WY,WZ",
                     help="the TCP twist in the base frame (m/s, rad/s)")
    jog.add_argument("--seconds", type=float, required=True, help="how long to move")
    jog.add_argument("--max-linear-speed", type=float, default=0.05, help="m/s (default 0.05)")
    jog.add_argument("--max-angular-speed", type=float, default=0.2, help="rad/s (default 0.2)")
    jog.add_argument("--max-linear-accel", type=float, default=0.5, help="m/s^2 (default 0.5)")
    jog.add_argument("--max-angular-accel", type=float, default=1.0, help="rad/s^2 (default 1.0)")
    jog.add_argument("--workspace-min", type=vector("X,Y,Z"), default=DEFAULT_BOX[0], metavar="X,Y,Z",
                     help=f"without --config: the workspace box's lower corner, m, base frame (default {DEFAULT_BOX[0]})")
    jog.add_argument("--workspace-max", type=vector("X,Y,Z"), default=DEFAULT_BOX[1], metavar="X,Y,Z",
                     help=f"without --config: the workspace box's upper corner, m (default {DEFAULT_BOX[1]})")
    jog.add_argument("--command", choices=("speedl", "servol"), default="speedl")
    jog.add_argument("--connect-timeout", type=float, default=15.0)
    jog.set_defaults(func=_jog)
    arm.set_defaults(func=lambda a: (arm.print_help(), 2)[1])


def _fmt(v) -> str:
    return "[" + ", ".join(f"{x:+.4f}" for x in v) + "]"


def _status(args: argparse.Namespace) -> int:
    log.info("reading the status of %s", args.host)
    try:
        s = read_status(args.host, args.timeout)
    except ConnectionError as e:
        print(f"servocell arm status: {e}", file=sys.stderr)
        return 1
    print(f"controller   {args.host}  {s.get('polyscope', '')}")
    print(f"tcp pose     {_fmt(s['tcp_pose'])}  (x, y, z [m], rotation vector [rad], base frame)")
    print(f"tcp speed    {_fmt(s['tcp_speed'])}")
    print(f"robot mode   {s['robot_mode']}  ({s.get('robotmode', '')})")
    print(f"safety       mode {s['safety_mode']}, status bits 0x{int(s['safety_status_bits']):x}  "
          f"({s.get('safetystatus', '')})")
    print(f"program      runtime_state {s['runtime_state']}  ({s.get('programstate', '')})")
    print(f"rtde         timestamp {s['timestamp']:.3f} s, {'advancing' if s['advancing'] else 'NOT advancing'}")
    return 0 if s["advancing"] else 1


def jog_limits(args: argparse.Namespace) -> tuple[str, ArmLimits, str]:
    """(host, limits, where the workspace box comes from) of a jog: with --config the cell's [arm]
    box, host (a real arm's) and limits (the jog's options capped by them), else the options'."""
    lin, ang = args.max_linear_speed, args.max_angular_speed
    lin_acc, ang_acc = args.max_linear_accel, args.max_angular_accel
    box = (tuple(args.workspace_min), tuple(args.workspace_max))
    default_box = tuple(vector("X,Y,Z")(b) for b in DEFAULT_BOX)
    host = args.host
    if args.config is None:
        where = "the jog's default box" if box == default_box else "--workspace-min / --workspace-max"
    else:
        cfg = load_cell_config(args.config)
        if cfg.arm is None:
            raise ConfigError(f"{cfg.source}: no [arm]: nothing to jog (give --host without --config)")
        if box != default_box:
            raise ConfigError(f"{cfg.source}: --workspace-min / --workspace-max with --config: the jog keeps to "
                              "the cell's [arm] workspace_min / workspace_max; give one or the other")
        a = cfg.arm
        box = (tuple(a.workspace_min), tuple(a.workspace_max))
        lin, ang = min(lin, a.max_linear_speed), min(ang, a.max_angular_speed)
        lin_acc, ang_acc = min(lin_acc, a.max_linear_accel), min(ang_acc, a.max_angular_accel)
        where = f"{cfg.source} [arm]"
        if host is None:
            if not cfg.real_arm:
                raise ConfigError(f"{cfg.source}: [arm] host {a.host!r} is emulated: give --host (the emulator's address)")
            host = a.host
    if host is None:
        raise ConfigError("servocell arm jog: give --host (the controller's address) or --config (the cell's [arm] host)")
    limits = ArmLimits(max_linear_speed=lin, max_angular_speed=ang, max_linear_accel=lin_acc,
                       max_angular_accel=ang_acc, workspace_min=box[0], workspace_max=box[1],
                       command_timeout_s=0.1, state_timeout_s=0.1)
    return host, limits, where


def _jog(args: argparse.Namespace) -> int:
    twist = np.array(args.twist)
    if not (args.seconds > 0 and np.isfinite(args.seconds)):
        raise SystemExit("servocell arm jog: --seconds must be > 0")
    try:
        host, limits, where = jog_limits(args)
    except (ConfigError, ValueError) as exc:  # ValueError: ArmLimits (an inverted box, a speed <= 0)
        print(f"servocell arm jog: {exc}", file=sys.stderr)
        return 2
    print(f"workspace box {_fmt(limits.workspace_min)} .. {_fmt(limits.workspace_max)} m (TCP, base frame), "
          f"from {where}; speed at most {limits.max_linear_speed:g} m/s, {limits.max_angular_speed:g} rad/s",
          flush=True)
    log.info("connecting to %s", host)
    arm = URArm(host, limits, command=args.command, connect_timeout_s=args.connect_timeout)
    try:
        if not arm.wait_connected(args.connect_timeout):
            print(f"servocell arm jog: cannot connect to {host}: {arm.state().reason}", file=sys.stderr)
            return 1
        if not arm.enable():
            st = arm.state()
            print(f"servocell arm jog: arm not ready ({st.status.value}: {st.reason})", file=sys.stderr)
            return 1
        p0 = arm.state().T_base_tcp[:3, 3].copy()
        print(f"jog {_fmt(twist)} for {args.seconds:.2f} s from position {_fmt(p0)}", flush=True)
        t0 = time.monotonic()
        next_print = t0
        rc = 0
        while time.monotonic() - t0 < args.seconds:
            if not arm.speed_base(twist):
                st = arm.state()
                print(f"servocell arm jog: stopped: {st.status.value}: {st.reason}", file=sys.stderr)
                rc = 1
                break
            if time.monotonic() >= next_print:
                st = arm.state()
                log.info("  t=%5.2f s  position %s  speed %s", time.monotonic() - t0, _fmt(st.T_base_tcp[:3, 3]),
                         _fmt(st.tcp_twist))
                next_print += 0.5
            time.sleep(0.01)
        arm.stop()
        time.sleep(0.3)
        st = arm.state()
        moved = st.T_base_tcp[:3, 3] - p0
        print(f"stopped at {_fmt(st.T_base_tcp[:3, 3])}; moved {_fmt(moved)} ({np.linalg.norm(moved):.4f} m); "
              f"status {st.status.value}", flush=True)
        return rc if st.status is not ArmStatus.DISCONNECTED else 1
    finally:
        arm.close()
