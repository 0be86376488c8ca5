"""``servocell doctor --config FILE``: probe every configured device and say plainly what is wrong.

Each check prints one line, ``OK`` or ``FAIL``, with what it found (versions, rates, intrinsics) or
why it failed and what to try. Exit code 0 when everything is OK, 1 otherwise, 2 for a bad config.
Nothing moves: the arm is only read (no control script is uploaded), the laser is only asked its
identity and state.
"""

from __future__ import annotations

import logging
import sys
import time

from servocell.cell.cli.args import add_config, load_cell_config
from servocell.cell.config import ConfigError
from servocell.drivers.interfaces import CameraError, LaserStatus
from servocell.drivers.laser import SerialLaser
from servocell.drivers.oak_camera import OakCamera
from servocell.drivers.ur import read_status

log = logging.getLogger(__name__)


def register(subparsers) -> None:
    p = subparsers.add_parser("doctor", description=__doc__.split("\n\n")[1] if __doc__ else None)
    add_config(p, required=True, help="the cell to check, e.g. deploy/workcell.example.toml")
    p.add_argument("--timeout", type=float, default=10.0, help="seconds allowed per device (default 10)")
    p.set_defaults(func=_doctor)


def check_arm(section, timeout_s: float) -> tuple[bool, str]:
    try:
        st = read_status(section.host, timeout_s=min(timeout_s, section.connect_timeout_s))
    except ConnectionError as exc:
        return False, f"{exc}. Is the controller on, reachable (ping {section.host}), RTDE enabled?"
    problems = []
    if not st.get("advancing"):
        problems.append("its RTDE timestamp does not advance (frozen stream)")
    if st.get("safety_mode") not in (1, None):
        problems.append(f"safety mode {st.get('safety_mode')} (1 = normal; 3 = protective stop, 7 = emergency stop)")
    if st.get("robot_mode") not in (7, None):
        problems.append(f"robot mode {st.get('robot_mode')} (7 = running: power on and release the brakes)")
    info = (f"{st.get('polyscope', '?').strip()}; robot mode {st.get('robot_mode')}, safety mode {st.get('safety_mode')}, "
            f"TCP at {[round(v, 3) for v in st.get('tcp_pose', [])[:3]]} m")
    return (not problems), info + ("" if not problems else "; " + "; ".join(problems))


def check_camera(cfg, section, timeout_s: float) -> tuple[bool, str]:
    if section.kind == "usb":
        from servocell.drivers.usb_camera import USBCamera  # OpenCV

        source = section.source if section.source is not None else 0
        if isinstance(source, str) and not source.startswith("/dev/") and "%" not in source:
            source = cfg.resolve(source)
        cam = USBCamera(source, name=section.name, width=section.width, height=section.height, fps=section.fps,
                        encoding=section.encoding, intrinsics=cfg.resolve(section.intrinsics))
    elif section.kind == "sim":
        from servocell.cell.devices import make_camera, real_camera_spec  # OpenCV, Zenoh: the drivers

        try:
            cam = make_camera(real_camera_spec(cfg))
        except (ValueError, OSError) as exc:
            return False, f"{exc}"
    else:
        cam = OakCamera(name=section.name, socket=section.socket, width=section.width, height=section.height,
                        fps=section.fps, encoding=section.encoding, device_id=section.device_id,
                        search_timeout_s=min(timeout_s, 5.0))
    try:
        cam.start()
    except (CameraError, OSError, ValueError) as exc:
        return False, f"{exc}"
    try:
        frames, t0 = [], time.monotonic()
        while len(frames) < 10 and time.monotonic() - t0 < timeout_s:
            f = cam.read(timeout_s=1.0)
            if f is not None:
                frames.append(f)
        if not frames:
            return False, f"opened, but no frame within {timeout_s} s"
        rate = ((len(frames) - 1) / ((frames[-1].timestamp_ns - frames[0].timestamp_ns) * 1e-9)
                if len(frames) > 1 and frames[-1].timestamp_ns > frames[0].timestamp_ns else float("nan"))
        f = frames[-1]
        try:
            K = cam.intrinsics
            intr = f"fx={K.fx:.1f} fy={K.fy:.1f} cx={K.cx:.1f} cy={K.cy:.1f}"
            ok_size = (K.width, K.height) == (f.width, f.height)
        except AttributeError:
            intr, ok_size = "no intrinsics (set camera.intrinsics to a calibration file)", False
        msg = f"{f.width}x{f.height} {f.encoding}, {rate:.1f} frames/s measured (asked {section.fps:g}), {intr}"
        if not ok_size:
            return False, msg + "; the intrinsics are missing or for another image size"
        return True, msg
    finally:
        cam.stop()


def check_laser(section, timeout_s: float) -> tuple[bool, str]:
    laser = SerialLaser(section.port, baudrate=section.baudrate, timeout_s=section.timeout_s, off_on_close=False)
    try:
        ident = laser.identify()
        st = laser.state()
        if ident is None or st.status in (LaserStatus.GONE, LaserStatus.UNKNOWN):
            return False, f"{section.port}: {st.status.value}: {st.reason or 'no identity reply'}"
        return True, f"{section.port}: {ident}, laser {st.status.value}"
    finally:
        laser.close()


def _doctor(args) -> int:
    try:
        cfg = load_cell_config(args.config)
    except ConfigError as exc:
        print(f"config: {exc}", file=sys.stderr)
        return 2
    checks = []
    if cfg.arm is not None:
        checks.append(("arm", lambda: check_arm(cfg.arm, args.timeout)))
    if cfg.camera is not None:
        checks.append(("camera", lambda: check_camera(cfg, cfg.camera, args.timeout)))
    if cfg.laser is not None:
        checks.append(("laser", lambda: check_laser(cfg.laser, args.timeout)))
    if not checks:
        print(f"{args.config}: no devices configured ([arm], [camera], [laser])")
        return 1
    all_ok = True
    print(f"cell {cfg.cell.name} ({args.config})")
    for name, fn in checks:
        log.info("checking the %s ...", name)
        try:
            ok, msg = fn()
        except Exception as exc:  # noqa: BLE001 - a doctor reports, it does not crash
            ok, msg = False, f"unexpected error: {type(exc).__name__}: {exc}"
        all_ok &= ok
        print(f"  {'OK  ' if ok else 'FAIL'} {name:7s} {msg}", flush=True)
    return 0 if all_ok else 1
