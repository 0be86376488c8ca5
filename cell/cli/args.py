"""The arguments the commands share, defined once: ``--config``, numeric vectors (X,Y,Z ...),
output files (``--json``, ``--plot``, ``--report``, ``--out``), ``--seed``, ``--quiet``.

    add_config(p, required=True)
    p.add_argument("--start-translation", type=vector("X,Y,Z"), metavar="X,Y,Z", help=...)
    add_output(p, "--json", help="write the JSON summary here", required=True)

A bad value is an argparse error naming the option ("argument --twist: expected 6 ..."), exit code 2.
"""

from __future__ import annotations

import argparse
import logging
import math
from pathlib import Path

from servocell.cell.config import CellConfig, load_config, shipped_configs

log = logging.getLogger(__name__)


# --- --config ----------------------------------------------------------------------------------


def add_config(p: argparse.ArgumentParser, *, required: bool = False, default: str | None = None,
               help: str = "the cell") -> None:
    """``--config FILE|NAME``: a cell TOML file, or the name of a shipped one (read by load_cell_config)."""
    p.add_argument("--config", required=required, default=default, metavar="FILE|NAME",
                   help=f"{help}: a cell configuration (TOML file), or the name of a shipped one "
                        f"({', '.join(shipped_configs())})")


def load_cell_config(config: str | Path) -> CellConfig:
    """The --config's configuration (cell.config.load_config: a file, else a shipped name);
    raises ConfigError saying what is wrong."""
    cfg = load_config(config)
    log.debug("configuration %s: %s", config, cfg.source)
    return cfg


# --- numeric vectors ---------------------------------------------------------------------------


_WORDS = {2: "two", 3: "three", 4: "four", 5: "five", 6: "six"}


def vector(names: str):
    """An argparse ``type=`` for a comma-separated list of finite numbers, one per name of
    ``names`` ("X,Y,Z": three): "0.1,-0.2,0.3" -> (0.1, -0.2, 0.3)."""
    n = len(names.split(","))
    count = _WORDS.get(n, str(n))

    def parse(text: str) -> tuple[float, ...]:
        try:
            values = tuple(float(v) for v in text.split(","))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {names}: {count} comma-separated numbers, got {text!r}") from None
        if len(values) != n:
            raise argparse.ArgumentTypeError(f"expected {names}: {count} comma-separated numbers, got {len(values)}: "
                                             f"{text!r}")
        if not all(math.isfinite(v) for v in values):
            raise argparse.ArgumentTypeError(f"expected {names}: finite numbers, got {text!r}")
        return values

    return parse


# --- output files ------------------------------------------------------------------------------


def output_file(text: str) -> Path:
    """An argparse ``type=`` for a file to write: its parent directories are created."""
    path = Path(text)
    if not text:
        raise argparse.ArgumentTypeError("expected a file name, got ''")
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text} is a directory, not a file to write")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise argparse.ArgumentTypeError(f"cannot create the folder of {text}: {exc}") from None
    return path


def add_output(p: argparse.ArgumentParser, option: str, help: str, *, required: bool = False,
               metavar: str | None = None) -> None:
    """An output file option (``--json``, ``--plot``, ``--report``, ``--out``): a Path, parents created."""
    default_metavar = {"--json": "OUT.json", "--plot": "OUT.png", "--report": "OUT.json"}.get(option, "OUT")
    p.add_argument(option, type=output_file, required=required, default=None, metavar=metavar or default_metavar,
                   help=help)


# --- --seed, --quiet ---------------------------------------------------------------------------


def add_seed(p: argparse.ArgumentParser, what: str, *, default: int | None = None) -> None:
    """``--seed N``: the seed of ``what`` (the random draws of a simulation or a plan)."""
    p.add_argument("--seed", type=int, default=default, metavar="N",
                   help=f"random seed: {what}" + ("" if default is None else f" (default {default})"))


def add_quiet(p: argparse.ArgumentParser) -> None:
    """``--quiet``: no progress lines (they are logged at INFO otherwise)."""
    p.add_argument("--quiet", action="store_true", help="no progress lines")


def add_cell_identity(p: argparse.ArgumentParser, identity: str) -> None:
    """--keys DIR and --identity NAME: who a command joins a secure cell as (cell/runtime/security.py)."""
    p.add_argument("--keys", default=None, metavar="DIR",
                   help="the cell's keys (`servocell keys init`; servocell run prints an ephemeral cell's): "
                        "needed for a tls/ endpoint")
    p.add_argument("--identity", default=identity,
                   help=f"who this session is in the cell's keys (default {identity})")


class JoinError(ValueError):
    """A command cannot join the cell as asked (no keys for a tls/ endpoint, unreadable keys)."""


def client_bus(args, connect: list[str]):
    """The BusConfig of a client session joining cell ``args.cell`` at ``connect`` as ``args.identity``
    (mutual TLS with ``args.keys`` when given or when an endpoint is tls/); raises JoinError."""
    from servocell.cell.runtime.bus import BusConfig  # Zenoh
    from servocell.cell.runtime.security import CellKeys, SecurityError

    tls = None
    if args.keys or any(e.startswith("tls/") for e in connect):
        if not args.keys:
            raise JoinError(f"{', '.join(connect)}: a tls/ endpoint: give the cell's keys with --keys DIR")
        try:
            tls = CellKeys.load(args.keys, args.cell).identity(args.identity)
        except SecurityError as exc:
            raise JoinError(str(exc)) from None
    return BusConfig(cell=args.cell, mode="client", connect=list(connect), tls=tls)
