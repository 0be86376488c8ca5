"""``servocell laser on|off|status --port PORT``: switch or query the laser pointer by hand."""

from __future__ import annotations

import argparse
import sys

from servocell.drivers.interfaces import LaserStatus
from servocell.drivers.laser import SerialLaser


def register(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "laser", description="Switch or query the laser pointer (protocol: docs/laser-protocol.md). "
        "Exit status 0 if the device acknowledged, 1 otherwise.")
    p.add_argument("action", choices=("on", "off", "status"))
    p.add_argument("--port", required=True,
                   help="serial device (e.g. /dev/serial/by-id/usb-...) or pyserial URL")
    p.add_argument("--baud", type=int, default=115200, help="baud rate (default %(default)s)")
    p.add_argument("--timeout", type=float, default=0.5, help="reply timeout, s (default %(default)s)")
    p.add_argument("--settle", type=float, default=0.0,
                   help="wait after opening, s (boards that reset on open need ~2)")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    laser = SerialLaser(args.port, baudrate=args.baud, timeout_s=args.timeout, settle_s=args.settle,
                        off_on_close=False)
    try:
        if args.action == "status":
            st = laser.state()
            ident = laser.identify() if st.status in (LaserStatus.ON, LaserStatus.OFF) else None
            line = st.status.value + (f" ({ident})" if ident else "")
            ok = st.status in (LaserStatus.ON, LaserStatus.OFF)
        else:
            ok = laser.on() if args.action == "on" else laser.off()
            st = laser.last_state
            line = st.status.value
        if ok:
            print(line)
            return 0
        print(f"{line}: {st.reason}", file=sys.stderr)
        return 1
    finally:
        laser.close()
