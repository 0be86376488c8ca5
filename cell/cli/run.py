"""``servocell run [--config FILE]``: start a whole cell from one TOML file (deploy/sim.toml by default),
show its progress, stop on convergence or after ``--duration``, write a JSON report.
``servocell record`` / ``servocell replay``: the cell's traffic to / from an MCAP file (cell/runtime/record.py).
"""

from __future__ import annotations

import json
import logging
import sys
import time

from servocell.cell.cli.args import (JoinError, add_cell_identity, add_config, add_output, add_quiet, client_bus,
                                     load_cell_config)
from servocell.cell.cli.signals import Interrupted, StopSignals, exit_code, signal_name
from servocell.cell.config import DEFAULT_CONFIG, ConfigError
from servocell.cell.runtime import messages as msg
from servocell.drivers.files import write_atomic

log = logging.getLogger(__name__)

STOP_GRACE_S = 5.0  # after a signal, the longest the run's loop may take to end before the cell is closed at once


def register(subparsers) -> None:
    p = subparsers.add_parser("run", description="Start every node of a cell from one configuration (default: "
                              "deploy/sim.toml, everything simulated) and servo until convergence. SIGINT (Ctrl-C) "
                              "or SIGTERM stops the cell as the end of --duration does (the arm stopped, the report "
                              "and a complete recording written) and exits 130 / 143; a second one stops at once. "
                              "Exit codes: 0 converged (or not asked to), 1 not converged, 2 configuration error, "
                              "130 / 143 stopped by SIGINT / SIGTERM.")
    add_config(p, help="the cell to run (default sim: deploy/sim.toml)")
    p.add_argument("--duration", type=float, default=None, help="stop after this many seconds of servoing")
    p.add_argument("--no-exit-on-convergence", action="store_true", help="keep running after convergence")
    add_output(p, "--report", "write a JSON report here at the end")
    p.add_argument("--threads", action="store_true", help="run the nodes as threads of one process")
    p.add_argument("--base-port", type=int, default=None, help="first Zenoh port of the loopback mesh")
    add_quiet(p)
    add_output(p, "--record", "record the cell's traffic to this MCAP file (a SIGKILLed run loses under a second "
               "of it: `servocell recording repair` completes the file)", metavar="OUT.mcap")
    p.add_argument("--foxglove", type=int, nargs="?", const=8765, default=None, metavar="PORT",
                   help="serve the cell live to Foxglove on ws://127.0.0.1:PORT (default 8765; 0: any free port): "
                        "the channels of a recording, read-only")
    p.set_defaults(func=_run)
    o = subparsers.add_parser("operator")
    o.add_argument("command", choices=["arm", "pause", "resume", "stop"])
    o.add_argument("--cell", default="sim", help="cell name (key prefix servocell/<cell>)")
    o.add_argument("--connect", default="tcp/127.0.0.1:17447",
                   help="a node's or router's endpoint (servocell run prints the runtime's)")
    add_cell_identity(o, "operator")
    o.add_argument("--reason", default="operator command line")
    o.set_defaults(func=_operator)


def _run(args) -> int:
    from servocell.cell.runtime.plan import plan_cell  # Zenoh
    from servocell.cell.runtime.supervisor import Cell  # Zenoh

    try:
        cfg = load_cell_config(args.config or DEFAULT_CONFIG)
        plan = plan_cell(cfg, base_port=args.base_port)
    except ConfigError as exc:
        print(f"config error: {exc}", file=sys.stderr)
        return 2
    rt = plan.runtime
    duration = args.duration if args.duration is not None else rt.duration_s
    exit_conv = rt.exit_on_convergence and not args.no_exit_on_convergence
    progress = None if args.quiet else log.info
    # twice a second on a terminal; every 5 s into a file or a pipe (CI logs, systemd's journal)
    progress_period = 0.5 if sys.stderr.isatty() else 5.0
    log.info(f"servocell run: cell '{cfg.cell.name}' from {cfg.source}: {len(plan.specs)} nodes "
             f"({'threads' if args.threads else 'processes'}), Zenoh {plan.bus.mode} on {plan.bus.endpoint(0)}...")
    record = str(args.record) if args.record else None
    with StopSignals() as stop:  # SIGINT / SIGTERM: the stop of the end of --duration (cli/signals.py)
        try:
            with Cell(plan, processes=False if args.threads else None, record=record,
                      live_view_port=args.foxglove) as cell:
                if cell.live_view is not None:
                    log.info(f"Foxglove live view: {cell.live_view.url} (Open connection -> Foxglove WebSocket; "
                             f"layout deploy/foxglove-layout.json)")
                keys = f" --keys {cell.cell_keys.directory}" if cell.cell_keys is not None else ""
                log.info(f"nodes up ({cell.security_summary()['transport']}); operator endpoint "
                         f"{cell.plan.bus.endpoint(0)} (servocell operator stop --cell {cfg.cell.name} "
                         f"--connect {cell.plan.bus.endpoint(0)}{keys})")
                bus = cell.plan.bus
                if cell.processes and bus.mode == "peer" and not bus.listen and not bus.connect:
                    # a STOP reaches a node directly too, when this runtime cannot relay it (hung, stopped)
                    log.info("node endpoints (an operator STOP to the arm node's stops the arm without the "
                             "runtime): " + ", ".join(f"{sp.name} {bus.endpoint(i + 1)}"
                                                      for i, sp in enumerate(cell.plan.specs)))
                stop.request_mode(lambda signum: _stop_on_signal(cell, signum), grace_s=STOP_GRACE_S)
                rep = cell.run(duration, exit_conv, progress, progress_period)
                stop.finishing()  # closing the cell and the recording, the report: a signal waits for them
        except Interrupted as exc:  # the cell and its recording are closed (Cell.close on the way out)
            print(f"servocell run: {exc}; the cell is stopped and closed{_recording_state(record)}; no report",
                  file=sys.stderr)
            return exc.exit_code
        except ImportError as exc:  # --record needs the mcap package
            print(f"servocell run: {exc} (pip install mcap for --record)", file=sys.stderr)
            return 2
        except RuntimeError as exc:
            print(f"servocell run: {exc}", file=sys.stderr)
            return 1
        return _finish(args, rep, exit_conv, stop.signum)


def _stop_on_signal(cell, signum: int) -> bool:
    """A signal while the cell runs: the operator STOP the end of --duration sends (the run's loop ends
    on it, as on any operator stop), True; False while the arm is still being enabled (cell.run then
    waits for it to run: the cell is closed at once instead)."""
    from servocell.cell.runtime.nodes.base import OperatorMode

    arm = cell.node_health("arm")
    mode = arm.get("operator")
    if mode == OperatorMode.STOPPED or (arm.get("enabled") and mode in (OperatorMode.RUNNING, OperatorMode.PAUSED)):
        cell.stop(f"{signal_name(signum)} received")
        return True
    return False


def _finish(args, rep: dict, exit_conv: bool, signum: int | None) -> int:
    f = rep["final"]
    lat = rep.get("latency", {})
    print(f"{'converged' if rep['converged'] else 'NOT converged'} after {rep['elapsed_s']:.1f} s: {_measured(rep)}"
          + (f", translation {f['translation_error_m'] * 1e3:.2f} mm, rotation "
                                              f"{f['rotation_error_deg']:.3f} deg" if "translation_error_m" in f else "")
          + f"; latency capture->arm p50 {lat.get('p50_ms', float('nan')):.1f} ms p99 {lat.get('p99_ms', float('nan')):.1f} ms;"
          f" deadline misses {rep['deadline_misses']}", flush=True)
    for e in rep["events"]:
        print(f"  event: {e}")
    if args.report:
        write_atomic(args.report, json.dumps(rep, indent=1, default=str))
        print(f"report -> {args.report}")
    if signum is not None:
        print(f"servocell run: stopped by {signal_name(signum)}{_recording_state(args.record)}: exit code "
              f"{exit_code(signum)}", file=sys.stderr)
        return exit_code(signum)
    return 0 if rep["converged"] or not exit_conv else 1


def _recording_state(record) -> str:
    """", the recording F is complete" (summary and footer written) or what to do about it."""
    from servocell.cell.runtime.recording_file import has_footer

    if not record:
        return ""
    if has_footer(record):
        return f", the recording {record} is complete"
    return f", the recording {record} has no footer (servocell recording repair {record})"


def _num(v, fmt: str) -> str:
    return "?" if v is None else format(v, fmt)


def _measured(rep: dict) -> str:
    """The servo core's own last errors, in the task's terms."""
    f = rep["final"]
    if rep.get("task") == "lines":
        return (f"orientation {_num(f.get('orientation_error_deg'), '.3f')} deg, image lines "
                f"{_num(f.get('image_line_error'), '.4f')}, spot {_num(f.get('laser_error_px'), '.2f')} px")
    return f"image error {_num(f.get('image_error_px'), '.3f')} px"


def _operator(args) -> int:
    from servocell.cell.runtime.bus import Keys, command_publisher, open_session  # Zenoh

    cmd = {"arm": msg.OperatorCommand.ARM, "pause": msg.OperatorCommand.PAUSE, "resume": msg.OperatorCommand.RESUME,
           "stop": msg.OperatorCommand.STOP}[args.command]
    try:
        bus = client_bus(args, [args.connect])
    except JoinError as exc:
        print(f"servocell operator: {exc}", file=sys.stderr)
        return 2
    try:
        with open_session(bus) as s:
            pub = command_publisher(s, Keys(args.cell).operator_of(args.identity), realtime=True)
            time.sleep(0.3)  # let the client's subscriptions be known
            # one command, sent 3 times (the same sequence number and stamp: a node applies it once)
            data = msg.encode_operator(time.monotonic_ns(), time.monotonic_ns(), cmd, args.reason)
            for _ in range(3):
                pub.put(data)
                time.sleep(0.05)
    except Exception as exc:  # noqa: BLE001 - zenoh.ZError: refused (credentials) or nobody there
        print(f"servocell operator: no session with {args.connect}: {exc}", file=sys.stderr)
        return 1
    print(f"sent {args.command} to servocell/{args.cell} via {args.connect} as {args.identity}")
    return 0
