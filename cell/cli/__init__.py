"""The ``servocell`` command.

Each command group lives in its own module exposing ``register(subparsers)``; the module is
imported here, its heavy dependencies are imported only when its command runs.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import re
import sys

import servocell

# Command-group modules, each with register(subparsers). Add new groups here.
COMMAND_MODULES = [
    "servocell.cell.cli.arm",
    "servocell.cell.cli.laser",
    "servocell.cell.cli.sim",
    "servocell.cell.cli.doctor",
    "servocell.cell.cli.teach",
    "servocell.cell.cli.calibrate",
    "servocell.cell.cli.run",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="servocell",
        description="Visual servoing controller for a UR arm with a flange camera and a laser pointer. "
        "Runs on the workcell, or fully simulated.",
    )
    parser.add_argument("--version", action="version", version=f"%(prog)s {servocell.__version__}")
    parser.add_argument("--log-level", default="warning", choices=["debug", "info", "warning", "error"],
                        help="diagnostics on stderr through logging (results go to stdout); default warning")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


# A value such as "-0.1,0.07,-0.08" (a numeric list with a negative first value) or "-1e-3" that
# argparse would take for an option: it is glued to the option before it ("--opt=-0.1,...").
_NEGATIVE_VALUE = re.compile(r"^-(\d|\.\d)[\d.eE+\-]*(,[\s\d.eE+\-]*)*$")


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


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(glue_negative_values(sys.argv[1:] if argv is None else list(argv), parser))
    logging.basicConfig(level=getattr(logging, args.log_level.upper()), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
