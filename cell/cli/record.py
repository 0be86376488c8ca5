"""``servocell record --connect ENDPOINT --out FILE.mcap`` (a running cell's traffic), ``servocell
replay FILE.mcap`` (a recording played into a tracker and servo core) and ``servocell recording
check|repair FILE.mcap`` (a recording whose writer was killed: what it holds, and a complete copy),
``servocell recording layout`` (the Foxglove layout for recordings); the work is in
servocell.cell.runtime.record, servocell.cell.runtime.recording_file and
servocell.cell.runtime.foxglove_channels."""

from __future__ import annotations

import json
import sys
import time

from servocell.cell.cli.args import JoinError, add_cell_identity, client_bus
from servocell.cell.cli.signals import StopSignals, exit_code, signal_name
from servocell.drivers.files import write_atomic


def register(subparsers) -> None:
    p = subparsers.add_parser("record", help="record a running cell's traffic to an MCAP file")
    p.add_argument("--cell", default="sim", help="cell name (key prefix servocell/<cell>)")
    p.add_argument("--out", required=True, help="MCAP file to write")
    p.add_argument("--duration", type=float, default=10.0,
                   help="seconds to record (default 10); SIGINT / SIGTERM end it early, the file complete "
                        "(exit code 130 / 143)")
    p.add_argument("--connect", action="append", default=[], help="endpoint of a cell node or router (repeat)")
    add_cell_identity(p, "monitor")
    p.add_argument("--raw-only", action="store_true",
                   help="write the servocell.v1 channels only (what replay reads), without the Foxglove image, "
                        "annotation, transform and JSON channels")
    p.set_defaults(func=_record_cmd)
    v = subparsers.add_parser("view", description="Serve a running cell live to Foxglove (its WebSocket protocol, "
                              "the Foxglove SDK's server): the channels of a recording, read-only (on a secure cell "
                              "as the monitor identity: the ACL lets it read, never publish). Until SIGINT / SIGTERM "
                              "or --duration.")
    v.add_argument("--cell", default="sim", help="cell name (key prefix servocell/<cell>)")
    v.add_argument("--connect", action="append", default=[], help="endpoint of a cell node or router (repeat)")
    add_cell_identity(v, "monitor")
    v.add_argument("--port", type=int, default=8765, help="the WebSocket port (default 8765; 0: any free port)")
    v.add_argument("--host", default="127.0.0.1", help="the address it listens on (default loopback)")
    v.add_argument("--duration", type=float, default=None, help="stop after this many seconds")
    v.set_defaults(func=_view_cmd)
    q = subparsers.add_parser("replay", help="play a recording into a tracker and servo core")
    q.add_argument("file")
    q.add_argument("--speed", type=float, default=0.0,
                   help="0 (default): frame by frame, every frame waits for its twist; S > 0: S x the recorded "
                        "pace, newest-wins as in the cell")
    q.add_argument("--base-port", type=int, default=19400)
    q.add_argument("--json", default=None)
    q.set_defaults(func=_replay_cmd)
    r = subparsers.add_parser(
        "recording", description="An MCAP recording whose writer was killed (SIGKILL, power cut) has no summary "
        "and no footer: the standard readers refuse it, although every chunk it finished is whole. `check` says "
        "what a file holds (exit code 0: complete, 1: truncated, 2: not an MCAP file); `repair` rewrites the "
        "complete records of a truncated file into a complete MCAP file; `layout` writes the Foxglove layout "
        "that opens a recording (image and annotations, 3D frames, error and twist plots).")
    rs = r.add_subparsers(dest="recording_command", metavar="ACTION", required=True)
    c = rs.add_parser("check", help="complete or truncated: messages, channels, time span, what was lost",
                      description="Walk the file from its start and say what it holds: complete (summary and "
                      "footer) or truncated, its messages, channels and time span, and what was lost. Exit "
                      "code 0: complete; 1: truncated or with undecodable chunks (repair it); 2: not an MCAP file.")
    c.add_argument("file", help="the MCAP file")
    c.add_argument("--json", action="store_true", help="print the findings as JSON")
    c.set_defaults(func=_check_cmd)
    rp = rs.add_parser("repair", help="rewrite a truncated recording into a complete MCAP file",
                       description="Rewrite IN (a recording whose writer was killed) into a complete MCAP file: "
                       "its header, schemas, channels, metadata, attachments and the messages of every complete "
                       "chunk, with a summary and a footer, so any MCAP reader (mcap make_reader, Foxglove, "
                       "servocell replay) opens it. Written to a temporary file next to OUT, checked with the "
                       "standard reader, then renamed: OUT is whole or untouched. IN is never modified unless "
                       "--in-place.")
    rp.add_argument("file", metavar="IN", help="the recording to repair")
    rp.add_argument("-o", "--out", default=None, metavar="OUT.mcap",
                    help="where to write the repaired copy (default IN's name with .repaired.mcap)")
    rp.add_argument("--in-place", action="store_true", help="replace IN itself by the repaired file (atomically)")
    rp.set_defaults(func=_repair_cmd)
    lp = rs.add_parser("layout", help="write the Foxglove layout for recordings of a cell (JSON)",
                       description="Write the Foxglove layout (Layouts menu > Import from file) that opens a "
                       "recording on the camera image with its annotations, the 3D view of base / tcp / camera, "
                       "plots of the task error, the twist and the latency. The shipped deploy/foxglove-layout.json "
                       "is this for the camera cam0; the recordings' Foxglove topics do not name the cell.")
    lp.add_argument("--camera", default="cam0", help="the cell's camera name ([camera] name; default cam0)")
    lp.add_argument("-o", "--out", default=None, metavar="OUT.json", help="file to write (default: standard output)")
    lp.set_defaults(func=_layout_cmd)


def _joining_bus(args, command: str):
    """The client bus of `servocell view` / `record` (--connect, --keys, --identity), or None after
    saying what is missing."""
    if not args.connect:
        print(f"servocell {command}: --connect the endpoint of a cell node or router (servocell run prints it)",
              file=sys.stderr)
        return None
    try:
        return client_bus(args, list(args.connect))
    except JoinError as exc:
        print(f"servocell {command}: {exc}", file=sys.stderr)
        return None


def _view_cmd(args) -> int:
    from servocell.cell.runtime.bus import open_session  # Zenoh
    from servocell.cell.runtime.live_view import LiveView  # the Foxglove SDK

    bus = _joining_bus(args, "view")
    if bus is None:
        return 2
    with StopSignals() as stop, open_session(bus) as s:
        stop.request_mode()
        view = LiveView(s, args.cell, None, host=args.host, port=args.port)
        print(f"servocell view: cell {args.cell!r} on {view.url} (Foxglove: Open connection -> Foxglove WebSocket)",
              flush=True)
        try:
            end = None if args.duration is None else time.monotonic() + args.duration
            while not stop.requested and (end is None or time.monotonic() < end):
                time.sleep(0.1)
        finally:
            stop.finishing()
            view.close()
    print(f"servocell view: {view.forwarded} messages served, {view.dropped} dropped")
    return exit_code(stop.signum) if stop.signum is not None else 0


def _record_cmd(args) -> int:
    from servocell.cell.runtime.bus import open_session  # Zenoh
    from servocell.cell.runtime.record import Recorder

    bus = _joining_bus(args, "record")
    if bus is None:
        return 2
    with StopSignals() as stop, open_session(bus) as s:
        stop.request_mode()  # a signal ends the recording early: the loop below sees it
        rec = Recorder(s, args.cell, args.out, foxglove=not args.raw_only)
        try:
            end = time.monotonic() + args.duration
            while not stop.requested and time.monotonic() < end:
                time.sleep(0.05)
        finally:
            stop.finishing()
            rec.close()
    extra = "" if args.raw_only else f", {rec.derived} on the Foxglove / JSON channels"
    print(f"recorded {rec.count} messages to {args.out} ({rec.dropped} dropped{extra})")
    if stop.signum is not None:
        print(f"servocell record: stopped by {signal_name(stop.signum)}, the recording is complete: exit code "
              f"{exit_code(stop.signum)}", file=sys.stderr)
        return exit_code(stop.signum)
    return 0


def _replay_cmd(args) -> int:
    from servocell.cell.runtime.record import replay  # Zenoh, OpenCV

    out = replay(args.file, args.speed, args.base_port, progress=print)
    print(json.dumps(out, indent=1))
    if args.json:
        write_atomic(args.json, json.dumps(out, indent=1))
    return 0


def _check_cmd(args) -> int:
    from servocell.cell.runtime.recording_file import RecordingError, inspect_recording

    try:
        info = inspect_recording(args.file)
    except RecordingError as exc:
        print(f"servocell recording check: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(info.as_dict(), indent=1) if args.json else info.describe())
    return 0 if info.complete and not info.skipped_chunks else 1


def _repair_cmd(args) -> int:
    from servocell.cell.runtime.recording_file import RecordingError, repair_recording, repaired_name

    out = args.out if args.out is not None else (args.file if args.in_place else repaired_name(args.file))
    try:
        info = repair_recording(args.file, out, in_place=args.in_place)
    except RecordingError as exc:
        print(f"servocell recording repair: {exc}", file=sys.stderr)
        return 2
    print(info.describe())
    print(f"repaired -> {out}: {info.messages} messages on {info.channels} channels, {info.schemas} schemas, "
          f"{info.metadata} metadata records, {info.span_s:.2f} s, with its summary and footer")
    return 0


def _layout_cmd(args) -> int:
    from servocell.cell.runtime.foxglove_channels import layout_json

    text = layout_json(args.camera)
    if args.out is None:
        sys.stdout.write(text)
    else:
        write_atomic(args.out, text)
        print(f"wrote the Foxglove layout for camera {args.camera} to {args.out}")
    return 0
