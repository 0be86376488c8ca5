"""``servocell record --connect ENDPOINT --out FILE.mcap`` (a running cell's traffic) and ``servocell
replay FILE.mcap`` (a recording played into a tracker and servo core); the work is in
servocell.cell.runtime.record."""

from __future__ import annotations

import json
import time

from servocell.drivers.files import write_atomic


def register(subparsers) -> None:
    p = subparsers.add_parser("record", help="record a running cell's traffic to an MCAP file")
    p.add_argument("--cell", default="sim", help="cell name (key prefix servocell/<cell>)")
    p.add_argument("--out", required=True, help="MCAP file to write")
    p.add_argument("--duration", type=float, default=10.0)
    p.add_argument("--connect", action="append", default=[], help="endpoint of a cell node or router (repeat)")
    p.set_defaults(func=_record_cmd)
    q = subparsers.add_parser("replay", help="play a recording into a tracker and servo core")
    q.add_argument("file")
    q.add_argument("--speed", type=float, default=0.0,
                   help="0 (default): frame by frame, every frame waits for its twist; S > 0: S x the recorded "
                        "pace, newest-wins as in the cell")
    q.add_argument("--base-port", type=int, default=19400)
    q.add_argument("--json", default=None)
    q.set_defaults(func=_replay_cmd)


def _record_cmd(args) -> int:
    from servocell.cell.runtime.bus import BusConfig, open_session  # Zenoh
    from servocell.cell.runtime.record import Recorder

    if not args.connect:
        print("servocell record: --connect the endpoint of a cell node or router, e.g. tcp/127.0.0.1:17447")
        return 2
    with open_session(BusConfig(cell=args.cell, mode="client", connect=list(args.connect))) as s:
        rec = Recorder(s, args.cell, args.out)
        time.sleep(args.duration)
        rec.close()
    print(f"recorded {rec.count} messages to {args.out} ({rec.dropped} dropped)")
    return 0


def _replay_cmd(args) -> int:
    from servocell.cell.runtime.record import replay  # Zenoh, OpenCV

    out = replay(args.file, args.speed, args.base_port, progress=print)
    print(json.dumps(out, indent=1))
    if args.json:
        write_atomic(args.json, json.dumps(out, indent=1))
    return 0
