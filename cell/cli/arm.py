"""``servocell arm ...``: jog and status of a UR arm (a real controller or ``sim.ur_controller``).

    servocell arm status --host H
    servocell arm jog --host H --twist vx,vy,vz,wx,wy,wz --seconds S [--max-linear-speed ...]

The jog twist is the TCP twist in the base frame (m/s, rad/s), clamped by the driver's limits.
"""

from __future__ import annotations

import argparse
import logging
import sys
import time

import numpy as np

from servocell.cell.cli.args import vector
from servocell.drivers.interfaces import ArmLimits, ArmStatus
from servocell.drivers.ur import URArm, read_status

log = logging.getLogger(__name__)


def register(subparsers) -> None:
    arm = subparsers.add_parser("arm", description="Talk to a UR controller through RTDE.")
    sub = arm.add_subparsers(dest="arm_command", metavar="ARM_COMMAND")

    st = sub.add_parser("status", help="print pose, robot mode, safety and program state")
    st.add_argument("--host", required=True, help="controller address")
    st.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for the controller")
    st.set_defaults(func=_status)

    jog = sub.add_parser("jog", help="stream a base-frame TCP twist for some seconds, then stop")
    jog.add_argument("--host", required=True, help="controller address")
    jog.add_argument("--twist", type=vector("VX,VY,VZ,WX,WY,WZ"), required=True, metavar="VX,VY,VZ,WX,WY,WZ",
                     help="the TCP twist in the base frame (m/s, rad/s)")
    jog.add_argument("--seconds", type=float, required=True, help="how long to move")
    jog.add_argument("--max-linear-speed", type=float, default=0.05, help="m/s (default 0.05)")
    jog.add_argument("--max-angular-speed", type=float, default=0.2, help="rad/s (default 0.2)")
    jog.add_argument("--max-linear-accel", type=float, default=0.5, help="m/s^2 (default 0.5)")
    jog.add_argument("--max-angular-accel", type=float, default=1.0, help="rad/s^2 (default 1.0)")
    jog.add_argument("--workspace-min", type=vector("X,Y,Z"), default="-1,-1,-0.2", metavar="X,Y,Z",
                     help="the workspace box's lower corner, m (default -1,-1,-0.2)")
    jog.add_argument("--workspace-max", type=vector("X,Y,Z"), default="1,1,1.2", metavar="X,Y,Z",
                     help="the workspace box's upper corner, m (default 1,1,1.2)")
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


def _jog(args: argparse.Namespace) -> int:
    twist = np.array(args.twist)
    if not (args.seconds > 0 and np.isfinite(args.seconds)):
        raise SystemExit("servocell arm jog: --seconds must be > 0")
    limits = ArmLimits(max_linear_speed=args.max_linear_speed, max_angular_speed=args.max_angular_speed,
                       max_linear_accel=args.max_linear_accel, max_angular_accel=args.max_angular_accel,
                       workspace_min=args.workspace_min, workspace_max=args.workspace_max,
                       command_timeout_s=0.1, state_timeout_s=0.1)
    log.info("connecting to %s", args.host)
    arm = URArm(args.host, limits, command=args.command, connect_timeout_s=args.connect_timeout)
    try:
        if not arm.wait_connected(args.connect_timeout):
            print(f"servocell arm jog: cannot connect to {args.host}: {arm.state().reason}", file=sys.stderr)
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
