"""``servocell teach``: teach a real cell's goal, then its start (cell/procedures/teach.py)."""

from __future__ import annotations

import sys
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
    import argparse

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
        import termios

        if sys.stdin.isatty():
            termios.tcflush(sys.stdin, termios.TCIFLUSH)
    except (ImportError, OSError, ValueError):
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
    from servocell.cell.config import ConfigError, LinesSection, ServoSection, TaskSection, load_config
    from servocell.cell.devices import real_arm_spec, real_camera_spec
    from servocell.cell.devices import make_arm, make_camera
    from servocell.cell.procedures.teach import TeachError, follow_lines, follow_points, teach_lines, teach_points, write_taught

    try:
        cfg = load_config(args.config)
        if cfg.sim is not None:
            raise ConfigError(f"{cfg.source}: [sim]: a simulated cell teaches itself when it starts (servocell run); "
                              "teach is for a real cell, or a rehearsal on emulators ([camera] kind = 'sim')")
        task = cfg.task or TaskSection()
        frames = args.frames or task.teach_frames
        if task.kind == "lines":
            if bool(args.junction) != bool(args.ends):
                raise ValueError("give both --junction U,V and --ends U,V U,V U,V, or neither (the trihedron is then "
                                 "found in the image)")
            junction = _pixel(args.junction, "--junction") if args.junction else None
            ends = [_pixel(e, "--ends") for e in args.ends] if args.ends else None
        cam_spec = real_camera_spec(cfg)
    except (ConfigError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    camera = make_camera(cam_spec)
    closers = [camera.stop]
    try:
        camera.start()
        if task.kind == "points":
            print(f"teaching the marks at the goal ({frames} frames) ...", file=sys.stderr)
            desired = teach_points(camera, frames, progress=_say)
            print(f"\n{len(desired)} marks taught", file=sys.stderr)
            out = {"task": "points", "desired": desired.tolist(), "start_points": None}
            if not args.no_follow:
                print("now move the arm to the start (the marks are followed); press Enter there", file=sys.stderr)
                out["start_points"] = follow_points(camera, desired, _enter_pressed().is_set, args.timeout,
                                                    progress=_say).tolist()
        else:
            from servocell.cell.runtime.plan import _laser_line, _real_K

            lines = cfg.lines or LinesSection()
            K = _real_K(cfg, cfg.servo or ServoSection())
            epi = None
            arm = make_arm(real_arm_spec(cfg))
            closers.append(arm.close)
            if not arm.enable(15.0):
                st = arm.state()
                raise TeachError(f"the arm could not be enabled: {st.status.value} {st.reason}")
            laser = None
            if lines.use_laser:
                from servocell.drivers.laser import SerialLaser

                if cfg.laser is None:
                    raise ConfigError(f"{cfg.source}: [laser]: lines.use_laser needs the laser")
                if lines.laser_line is None:
                    raise ConfigError(f"{cfg.source}: lines.laser_line: the epipolar line file is needed "
                                      "(servocell calibrate laser-line)")
                epi = _laser_line(cfg, lines)
                laser = SerialLaser(cfg.laser.port, baudrate=cfg.laser.baudrate, timeout_s=cfg.laser.timeout_s)
                closers.append(laser.close)
                closers.append(laser.off)
                if not laser.on():
                    raise TeachError(f"the laser did not switch on: {laser.state().reason}")
            print(f"teaching the trihedron at the goal ({frames} frames) ...", file=sys.stderr)
            png = args.out.with_suffix(".png")

            def confirm(image, J, E, segments) -> None:  # the edges found by the finder, before the k jog
                from servocell.cell.procedures.teach import save_detection_image

                save_detection_image(image, J, E, png, segments)
                print(f"\nfound the trihedron at ({J[0]:.0f}, {J[1]:.0f}): its edges are drawn in {png}. "
                      "Enter if they are right (the arm then jogs +-1 cm to measure k), Ctrl-C if not", file=sys.stderr)
                _flush_stdin()
                sys.stdin.readline()

            out, tracker = teach_lines(camera, arm, junction, ends, K, epi, frames, lines.k_probe_m,
                                       concave=lines.concave, progress=_say, image_path=png, confirm=confirm)
            print(f"\nthe taught edges are drawn in {png}", file=sys.stderr)
            # let the operator have the arm (pendant jog / freedrive need the control script released)
            arm.close()
            if laser is not None:
                laser.off()
            print(f"\ntaught; k = {out['laser_k']} px/m" if out["laser_k"] else "\ntaught (no laser)", file=sys.stderr)
            print("now move the arm to the start (the edges are followed); press Enter there", file=sys.stderr)
            J, E = follow_lines(camera, tracker, _enter_pressed().is_set, args.timeout, progress=_say)
            out.update(start_junction_px=J.tolist(), start_ends_px=E.tolist())
        path = write_taught(args.out, out)
        print(f"\nwritten {path}: set [task] desired = \"{path}\" in {args.config}", file=sys.stderr)
        return 0
    except (TeachError, ConfigError, ValueError) as exc:
        print(f"\nerror: {exc}", file=sys.stderr)
        return 1
    finally:
        for c in reversed(closers):
            try:
                c()
            except Exception:  # noqa: BLE001 - closing
                pass
