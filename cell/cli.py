"""The ``servocell`` command.

Each command group lives in its own module exposing ``register(subparsers)``; the module is
imported here, its heavy dependencies are imported only when its command runs.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# Command-group modules, each with register(subparsers). Add new groups here.
COMMAND_MODULES = [
    "cell.cli_arm",
    "cell.cli_laser",
    "cell.cli_sim",
    "cell.cli_doctor",
    "cell.cli_teach",
    "cell.cli_calibrate",
    "cell.cli_run",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="servocell",
        description="Visual servoing controller for a UR arm with a flange camera and a laser pointer. "
        "Runs on the workcell, or fully simulated.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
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
