"""``servocell doctor --config FILE``: probe every configured device and say plainly what is wrong.

Each check prints one line, ``OK``, ``WARN`` or ``FAIL``, with what it found (versions, rates,
intrinsics) or why it failed and what to try; the camera's adds what the device accepted of the
[camera] settings (read back from the device: cv2 get, the OAK's frames), where its intrinsics and
timestamps come from, and a warning for each setting that differs from what was asked (``WARN``).
Exit code 0 when every check is OK or WARN, 1 otherwise, 2 for a bad config.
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


def check_camera(cfg, section, timeout_s: float):
    """(ok, summary, detail lines, warnings): frames, rate and intrinsics; the settings the device
    accepted (read back) and the timestamps' source; a warning per setting that differs from the asked."""
    from servocell.cell.devices import make_camera, real_camera_spec  # OpenCV, Zenoh: the drivers

    try:
        spec = real_camera_spec(cfg)
        if spec["camera"] == "oak":
            spec["search_timeout_s"] = min(timeout_s, 5.0)
        cam = make_camera(spec)
    except (ValueError, OSError) as exc:  # CalibrationError (a ValueError) names the file
        return False, f"{exc}"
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
        details, warnings = camera_report(cam)
        if not ok_size:
            return False, msg + "; the intrinsics are missing or for another image size", details, warnings
        return True, msg, details, warnings
    finally:
        cam.stop()


def _show(key: str, v) -> str:
    if key == "exposure_s":
        return f"{float(v) * 1e3:.3g} ms"
    if isinstance(v, bool):
        return "on" if v else "off"
    if key == "fourcc":
        return repr(v) if v else "none"
    return f"{v:g}" if isinstance(v, float) else str(v)


def camera_report(cam) -> tuple[list[str], list[str]]:
    """What a camera driver says about itself: detail lines (the settings the device accepted, where
    the intrinsics and the timestamps come from) and warnings (asked settings the device differs on)."""
    info = getattr(cam, "info", None)
    if not isinstance(info, dict):
        return [], []
    details = []
    accepted = info.get("accepted") or {}
    if "backend" in info:  # USB: what the backend reports, then the settings asked
        fps = float(info.get("fps") or 0.0)
        head = (f"{info.get('backend')} backend, {info.get('fourcc') or 'no fourcc'}, {info.get('width')}x{info.get('height')}"
                + (f" @ {fps:g} fps" if fps > 0 else ""))
        if info.get("is_device"):
            details.append("device: " + head + ("; accepted: " + ", ".join(f"{k} {_show(k, v)}" for k, v in accepted.items())
                                               if accepted else ""))
        else:
            details.append(f"source: {info.get('source')} ({head})")
    else:  # OAK: what went in the initialControl, what the frames report
        if info.get("device"):
            details.append(f"device: {info['device']}" + (f"; set: {', '.join(info['applied'])}" if info.get("applied") else ""))
        if accepted:
            details.append("the frames report: " + ", ".join(f"{k} {_show(k, v)}" for k, v in accepted.items()))
    if info.get("intrinsics"):
        details.append(f"intrinsics: {info['intrinsics']}")
    if info.get("timestamps"):
        details.append(f"timestamps: {info['timestamps']}")
    return details, list(info.get("differences") or [])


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
            ok, msg, *more = fn()  # (ok, summary[, detail lines, warnings])
        except Exception as exc:  # noqa: BLE001 - a doctor reports, it does not crash
            ok, msg, more = False, f"unexpected error: {type(exc).__name__}: {exc}", []
        details, warnings = (list(more) + [[], []])[:2]
        all_ok &= ok
        status = "FAIL" if not ok else "WARN" if warnings else "OK  "
        print(f"  {status} {name:7s} {msg}", flush=True)
        for line in details:
            print(f"  {'':4s} {'':7s} {line}")
        for line in warnings:
            print(f"  {'':4s} {'':7s} warning: {line}")
    return 0 if all_ok else 1
