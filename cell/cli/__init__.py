"""The ``servocell`` command.

COMMANDS is the table of the command groups: each names the module whose ``register(subparsers)``
adds it, and its one-line help in ``servocell --help``. A command module imports its heavy
dependencies (OpenCV, Zenoh, ur-rtde, matplotlib; SciPy: 0.7 s to import) only when its command runs.

Results go to stdout; diagnostics (progress, what is being done, warnings) through ``logging``
(the "servocell" loggers) to stderr, at the level of ``--log-level``; errors the user must see
(a bad configuration, a refused command) to stderr with a non-zero exit code.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import re
import sys
from dataclasses import dataclass

import servocell
from servocell.cell.cli.signals import Interrupted
from servocell.drivers.realtime import single_threaded_blas


@dataclass(frozen=True)
class Command:
    name: str    # servocell NAME ...
    module: str  # the module whose register(subparsers) adds it
    help: str    # its line in `servocell --help`


# In the order of `servocell --help` (a module's commands together, in the order it adds them).
COMMANDS = (
    Command("arm", "servocell.cell.cli.arm", "UR arm: status and jog (real controller or emulator)"),
    Command("laser", "servocell.cell.cli.laser", "switch or query the laser pointer over its serial line"),
    Command("sim", "servocell.cell.cli.sim", "run a servo task closed-loop in the simulated workcell"),
    Command("doctor", "servocell.cell.cli.doctor", "check every device of a cell configuration (nothing moves)"),
    Command("teach", "servocell.cell.cli.teach",
            "teach the desired features at the goal, then follow them to the start"),
    Command("calibrate", "servocell.cell.cli.calibrate",
            "calibrate the laser's epipolar line, the camera, the hand-eye transform"),
    Command("run", "servocell.cell.cli.run", "run a whole cell (drivers, tracker, servo core) over Zenoh"),
    Command("operator", "servocell.cell.cli.run", "arm, pause, resume or stop a running cell (stop always wins)"),
    Command("keys", "servocell.cell.cli.keys", "a cell's CA and certificates: who may talk on its bus"),
    Command("record", "servocell.cell.cli.record", "record a running cell's traffic to an MCAP file"),
    Command("view", "servocell.cell.cli.record", "serve a running cell live to Foxglove (WebSocket, read-only)"),
    Command("replay", "servocell.cell.cli.record", "play a recording into a tracker and servo core"),
    Command("recording", "servocell.cell.cli.record",
            "check or repair an MCAP recording whose writer was killed (no summary, no footer)"),
)


class _ModuleSubparsers:
    """The subparsers as one module's register() sees them: it may add only its own commands of
    COMMANDS, and each gets its help line from there."""

    def __init__(self, subparsers: argparse._SubParsersAction, module: str) -> None:
        self._subparsers, self._module = subparsers, module

    def add_parser(self, name: str, **kwargs) -> argparse.ArgumentParser:
        cmd = next((c for c in COMMANDS if c.name == name), None)
        if cmd is None or cmd.module != self._module:
            raise RuntimeError(f"{self._module} adds the command {name!r}, which COMMANDS does not give it")
        return self._subparsers.add_parser(name, **{**kwargs, "help": cmd.help})


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="servocell",
        description="Visual servoing controller for a UR arm with a flange camera and a laser pointer. "
        "Runs on the workcell, or fully simulated.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {servocell.__version__}")
    parser.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"],
                        help="diagnostics on stderr through logging (results go to stdout); default info: "
                             "progress and what is being done")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in dict.fromkeys(c.module for c in COMMANDS):
        importlib.import_module(module).register(_ModuleSubparsers(sub, module))
    missing = [c.name for c in COMMANDS if c.name not in sub.choices]
    if missing:
        raise RuntimeError(f"COMMANDS: {', '.join(missing)} not added by their modules")
    return parser


# A value such as "-0.1,0.07,-0.08" (a numeric list with a negative first value), "-1e-3" or "-inf"
# that argparse would take for an option: it is glued to the option before it ("--opt=-0.1,..."),
# whose type then says what is wrong with it, if anything.
_NUMBER = r"(?:\d[\d.eE+\-]*|\.\d[\d.eE+\-]*|inf(?:inity)?|nan)"
_NEGATIVE_VALUE = re.compile(rf"^-{_NUMBER}(?:,\s*[+-]?{_NUMBER}?\s*)*$", re.IGNORECASE)


def _options_taking_a_value(parser: argparse.ArgumentParser) -> set[str]:
    names: set[str] = set()
    for action in parser._actions:  # argparse has no public walk over its actions
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                names |= _options_taking_a_value(child)
        elif action.option_strings and action.nargs != 0:
            names.update(action.option_strings)
    return names


def glue_negative_values(argv: list[str], parser: argparse.ArgumentParser) -> list[str]:
    """``["--start-translation", "-0.1,0.07,-0.08"]`` -> ``["--start-translation=-0.1,0.07,-0.08"]``
    for the options that take a value (a flag followed by a negative positional is left alone)."""
    takes_value = _options_taking_a_value(parser)
    out: list[str] = []
    for tok in argv:
        if out and _NEGATIVE_VALUE.match(tok) and out[-1] in takes_value:
            out[-1] = f"{out[-1]}={tok}"
        else:
            out.append(tok)
    return out


class _StderrHandler(logging.StreamHandler):
    """Writes to sys.stderr as it is when a record is emitted (redirected, or captured in tests)."""

    def __init__(self) -> None:
        super().__init__(sys.stderr)

    @property
    def stream(self):
        return sys.stderr

    @stream.setter
    def stream(self, _value) -> None:
        pass


class _Formatter(logging.Formatter):
    """INFO lines as they are (progress, what is being done); the other levels with their level and logger."""

    def format(self, record: logging.LogRecord) -> str:
        text = super().format(record)
        return text if record.levelno == logging.INFO else f"{record.levelname.lower()}: {record.name}: {text}"


def configure_logging(level: str) -> None:
    """The "servocell" loggers to stderr at ``level`` (a handler of a previous call is replaced)."""
    logger = logging.getLogger("servocell")
    for h in [h for h in logger.handlers if isinstance(h, _StderrHandler)]:
        logger.removeHandler(h)
    handler = _StderrHandler()
    handler.setFormatter(_Formatter("%(message)s"))
    logger.addHandler(handler)
    logger.setLevel(getattr(logging, level.upper()))


def main(argv: list[str] | None = None) -> int:
    single_threaded_blas()  # before any command loads numpy (drivers.realtime says why)
    parser = build_parser()
    args = parser.parse_args(glue_negative_values(sys.argv[1:] if argv is None else list(argv), parser))
    configure_logging(args.log_level)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    except Interrupted as exc:  # SIGINT / SIGTERM of a long command (cli/signals.py), not handled by it
        print(f"interrupted: {exc}", file=sys.stderr)
        return exc.exit_code


if __name__ == "__main__":
    sys.exit(main())
