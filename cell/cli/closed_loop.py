"""What ``servocell sim points`` and ``servocell sim lines`` share: run a closed loop, write its summary."""

from __future__ import annotations

import json
import sys
from pathlib import Path

from servocell.drivers.files import write_atomic


def run_and_write(what: str, run, cfg, progress, json_path: Path):
    """Run a closed loop, write its JSON summary to ``json_path`` (its folder made by args.output_file);
    (result, None) or (None, exit code 2) with the error said."""
    from servocell.sim.scenario import ScenarioError  # OpenCV

    try:
        res = run(cfg, progress=progress)
    except (ScenarioError, FileNotFoundError, RuntimeError, ValueError) as exc:
        print(f"servocell sim {what}: {exc}", file=sys.stderr)
        return None, 2
    write_atomic(json_path, json.dumps(res.summary, indent=1, default=float))
    return res, None


def finish(res, outcome: str, plot, plot_path: Path | None) -> int:
    """Print the run's one-line ``outcome``, draw its plots with ``plot(res, path)`` when asked; the
    exit code: 0 when it converged, 1 when not."""
    print(outcome)
    if plot_path:
        plot(res, plot_path)
        print(f"plots -> {plot_path}")
    return 0 if res.summary["converged"] else 1
