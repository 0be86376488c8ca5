"""``servocell teach``: teach a real cell's goal, then its start (cell/procedures/teach.py)."""

from __future__ import annotations

import argparse
import sys
import termios
import threading
from pathlib import Path


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "teach", help="teach the desired features at the goal, then follow them to the start",
        description="With the arm at the goal: the desired features are the mean over --frames frames "
                    "(points: the marks; lines: the trihedron, found in the image or pointed at with "
                    "--junction/--ends, and the laser "
                    "spot, k measured by a +-1 cm jog along the junction's view line). Then move the arm to the "
                    "start (pendant, freedrive, servocell arm jog) while the tracker follows, and press Enter: "
                    "the file [task] desired points to is written. A [sim] cell teaches itself in servocell run.")
    p.add_argument("--config", required=True, help="the cell (TOML): camera, and for lines the arm, laser, intrinsics")
    p.add_argument("--out", type=Path, required=True, help="the taught file (JSON) for [task] desired")
    p.add_argument("--frames", type=_positive_int, default=None,
                   help="frames averaged at the goal (default [task] teach_frames)")
    p.add_argument("--junction", help="lines: the junction's pixel U,V in the current image (default: found in the image)")
    p.add_argument("--ends", nargs=3, metavar="U,V", help="lines: one pixel on each of the three edges, away from the "
                                                          "junction (with --junction)")
    p.add_argument("--no-follow", action="store_true",
                   help="points only: do not follow to the start (the runtime matches the first frame statically)")
    p.add_argument("--timeout", type=float, default=600.0, help="seconds to wait for the operator at the start")
    p.set_defaults(func=_teach)


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {v}")
    return v


def _pixel(text: str, what: str):
    try:
        u, v = (float(x) for x in text.split(","))
    except ValueError:
        raise ValueError(f"{what}: expected U,V in pixels, got {text!r}") from None
    return [u, v]


def _flush_stdin() -> None:
    """Forget keys pressed before now (an early Enter must not confirm the next step)."""
    try:
        if sys.stdin.isatty():
            termios.tcflush(sys.stdin, termios.TCIFLUSH)
    except (OSError, ValueError):
        pass


def _enter_pressed() -> threading.Event:
    _flush_stdin()
    ev = threading.Event()

    def wait() -> None:
        try:
            sys.stdin.readline()
        finally:
            ev.set()

    threading.Thread(target=wait, daemon=True, name="teach-enter").start()
    return ev


def _say(text: str) -> None:
    print(f"\r  {text:70s}", end="", file=sys.stderr, flush=True)


def _teach(args) -> int:
    # the command's dependencies are imported when it runs (cell/cli/__init__.py: a fast start-up)
    from servocell.cell.config import ConfigError, LinesSection, ServoSection, TaskSection, load_config
    from servocell.cell.devices import camera_matrix, laser_epipolar_line, open_devices, real_camera_spec
    from servocell.cell.procedures.teach import TeachError, write_taught

    try:
        cfg = load_config(args.config)
        if cfg.sim is not None:
            raise ConfigError(f"{cfg.source}: [sim]: a simulated cell teaches itself when it starts (servocell run); "
                              "teach is for a real cell, or a rehearsal on emulators ([camera] kind = 'sim')")
        task = cfg.task or TaskSection()
        lines = cfg.lines or LinesSection()
        frames = args.frames or task.teach_frames
        junction = ends = K = epi = None
        if task.kind == "lines":
            if bool(args.junction) != bool(args.ends):
                raise ValueError("give both --junction U,V and --ends U,V U,V U,V, or neither (the trihedron is then "
                                 "found in the image)")
            junction = _pixel(args.junction, "--junction") if args.junction else None
            ends = [_pixel(e, "--ends") for e in args.ends] if args.ends else None
            K = camera_matrix(cfg, cfg.servo or ServoSection())
            if lines.use_laser:
                if cfg.laser is None:
                    raise ConfigError(f"{cfg.source}: [laser]: lines.use_laser needs the laser")
                if lines.laser_line is None:
                    raise ConfigError(f"{cfg.source}: lines.laser_line: the epipolar line file is needed "
                                      "(servocell calibrate laser-line)")
                epi = laser_epipolar_line(cfg, lines)
        real_camera_spec(cfg)  # a missing [camera] is named before anything opens
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    try:
        # points: the camera only (the operator keeps the pendant); lines: the arm jogs for k, with the laser on
        with open_devices(cfg, arm=task.kind == "lines", laser=task.kind == "lines" and lines.use_laser) as dev:
            if task.kind == "points":
                out = _teach_points(dev.camera, frames, args)
            else:
                out = _teach_lines(dev, junction, ends, K, epi, frames, lines, args)
        path = write_taught(args.out, out)
        print(f"\nwritten {path}: set [task] desired = \"{path}\" in {args.config}", file=sys.stderr)
        return 0
    except (TeachError, ConfigError, ValueError, RuntimeError) as exc:
        print(f"\nerror: {exc}", file=sys.stderr)
        return 1


def _teach_points(camera, frames: int, args) -> dict:
    from servocell.cell.procedures.teach import follow_points, teach_points

    print(f"teaching the marks at the goal ({frames} frames) ...", file=sys.stderr)
    desired = teach_points(camera, frames, progress=_say)
    print(f"\n{len(desired)} marks taught", file=sys.stderr)
    out = {"task": "points", "desired": desired.tolist(), "start_points": None}
    if not args.no_follow:
        print("now move the arm to the start (the marks are followed); press Enter there", file=sys.stderr)
        out["start_points"] = follow_points(camera, desired, _enter_pressed().is_set, args.timeout,
                                            progress=_say).tolist()
    return out


def _teach_lines(dev, junction, ends, K, epi, frames: int, lines, args) -> dict:
    from servocell.cell.procedures.teach import TeachError

    if dev.laser is None:
        return _teach_lines_with_beam(dev, junction, ends, K, epi, frames, lines, args)
    try:
        if not dev.laser.on():
            raise TeachError(f"the laser did not switch on: {dev.laser.state().reason}")
        return _teach_lines_with_beam(dev, junction, ends, K, epi, frames, lines, args)
    finally:
        dev.laser.off()  # whatever happened


def _teach_lines_with_beam(dev, junction, ends, K, epi, frames: int, lines, args) -> dict:
    from servocell.cell.procedures.teach import ArmJog, follow_lines, save_detection_image, teach_lines

    print(f"teaching the trihedron at the goal ({frames} frames) ...", file=sys.stderr)
    png = args.out.with_suffix(".png")

    def confirm(image, J, E, segments) -> None:  # the edges found by the finder, before the k jog
        save_detection_image(image, J, E, png, segments)
        print(f"\nfound the trihedron at ({J[0]:.0f}, {J[1]:.0f}): its edges are drawn in {png}. "
              "Enter if they are right (the arm then jogs +-1 cm to measure k), Ctrl-C if not", file=sys.stderr)
        _flush_stdin()
        sys.stdin.readline()

    out, tracker = teach_lines(dev.camera, ArmJog(dev.arm, dev.camera), junction, ends, K, epi, frames,
                               lines.k_probe_m, concave=lines.concave, progress=_say, image_path=png, confirm=confirm)
    print(f"\nthe taught edges are drawn in {png}", file=sys.stderr)
    # let the operator have the arm (pendant jog / freedrive need the control script released)
    dev.arm.close()
    if dev.laser is not None:
        dev.laser.off()
    print(f"\ntaught; k = {out['laser_k']} px/m" if out["laser_k"] else "\ntaught (no laser)", file=sys.stderr)
    print("now move the arm to the start (the edges are followed); press Enter there", file=sys.stderr)
    J, E = follow_lines(dev.camera, tracker, _enter_pressed().is_set, args.timeout, progress=_say)
    out.update(start_junction_px=J.tolist(), start_ends_px=E.tolist())
    return out
