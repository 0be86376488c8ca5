"""A fault campaign in the full simulated cell: for each fault, a fresh default cell (`servocell run`'s
plan: deploy/sim.toml, every node in its own process, the real ur-rtde against the UR emulator, mTLS),
armed and moving; the fault injected; measured at the UR emulator (its control channel, polled as fast
as it answers, >= 200 Hz): the time from the injection to rest (speed < 1e-4, linear m/s + angular
rad/s as in tests/test_runtime.py), the path travelled from the injection to rest, when the emulator
got its first stop command after the last motion command (its own ``stop_cmd_ns``), whether the cause
appears in the cell's events or the arm node's stop events, and whether a new ARM moves the arm again.

    .venv/bin/python bench/faults.py [--repeats 3] [--fault NAME] [--config deploy/sim.toml] [--json OUT]

Measured figures and each fault's mechanism: docs/faults.md.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import signal
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from servocell.cell.config import DEFAULT_CONFIG, load_config
from servocell.cell.runtime.plan import plan_cell
from servocell.cell.runtime.supervisor import Cell
from servocell.servo.geometry import rotation_angle
from servocell.sim.devices.cell_camera import CameraFaultLink
from servocell.sim.devices.network import router_layout

REST = 1e-4  # m/s + rad/s
NODE_CAUSE = r"node {node} went away"
ARM_FAULT = r"\barm [a-z_]+: "  # the arm node's latched stop on a driver fault: "arm program_not_running: ..."


@dataclass
class Fault:
    name: str
    kind: str  # kill | stop | child_kill | child_stop | control | camera (CameraFaultLink) | firmware (laser)
    #   | router (the router killed) | link (the arm node's link to the router: "cut" or "stall")
    target: str = ""  # node name, or control command
    cause: str = ""  # a regex the cause must match in the events / stop events
    rearm: str = ""  # before ARM: "" (no re-arm: n/a), "arm", "cont", "control:<cmd>", "camera:ok", "firmware"
    configs: tuple = ("sim",)
    note: str = ""
    extra: dict = field(default_factory=dict)


def _faults() -> list[Fault]:
    out = []
    for node in ("camera_cam0", "tracker", "servo", "arm"):
        out.append(Fault(f"sigkill_{node}", "kill", node, NODE_CAUSE.format(node=node), ""))
    # a stopped process keeps its sockets: its liveliness stays until Zenoh's lease expires; the
    # cause the cell can give before that is its data's age
    out.append(Fault("sigstop_camera_cam0", "stop", "camera_cam0",
                     r"features|node camera_cam0 went away|stale twist|no twist", "cont"))
    out.append(Fault("sigstop_tracker", "stop", "tracker", r"features|node tracker went away|stale twist|no twist", "cont"))
    out.append(Fault("sigstop_servo", "stop", "servo", r"no twist|stale twist|node servo went away", "cont"))
    out.append(Fault("sigstop_arm", "stop", "arm", r"node arm went away|" + ARM_FAULT, "cont"))
    out.append(Fault("sigkill_urarm_child", "child_kill", "arm", ARM_FAULT, "arm"))
    out.append(Fault("sigstop_urarm_child", "child_stop", "arm", ARM_FAULT + r"|watchdog", "cont"))
    out.append(Fault("protective_stop", "control", "protective_stop", r"protective", "arm"))
    out.append(Fault("emergency_stop", "control", "emergency_stop", r"emergency", "control:release_emergency_stop"))
    out.append(Fault("stop_program", "control", "stop_program", r"program_not_running", "arm"))
    out.append(Fault("freeze_stream_stale", "control", "freeze_stream 0 stale", ARM_FAULT, "control:unfreeze"))
    out.append(Fault("freeze_stream_silent", "control", "freeze_stream 0 silent", ARM_FAULT, "control:unfreeze"))
    out.append(Fault("drop_connection", "control", "drop_connection 1.0", ARM_FAULT, "wait:1.2"))
    # the camera broken at its device interface (sim/devices/cell_camera.py CameraFaultLink)
    out.append(Fault("camera_unplugged", "camera", "unplugged", r"node camera_cam0 fault: camera cam0 unplugged",
                     "camera:ok"))
    out.append(Fault("camera_frozen", "camera", "frozen", r"camera frozen\?", "camera:ok"))
    out.append(Fault("laser_firmware_vanished", "firmware", "vanish", r"node laser fault: laser gone", "firmware",
                     configs=("lines",)))
    # a cell over two hosts through a router (sim/devices/network.py): every node a client of the router,
    # the arm node through a link of its own; the runtime names the nodes it lost (liveliness)
    out.append(Fault("router_killed", "router", "kill", r"node arm went away", ""))
    out.append(Fault("router_link_cut", "link", "cut", r"node arm went away", "link"))
    out.append(Fault("router_link_stalled", "link", "stall", r"node arm went away", ""))
    for node in ("laser",):  # only in the lines cell
        out.append(Fault(f"sigkill_{node}", "kill", node, NODE_CAUSE.format(node=node), "", configs=("lines",)))
        out.append(Fault(f"sigstop_{node}", "stop", node, r"laser|node laser went away", "cont", configs=("lines",)))
    return out


FAULTS = {f.name: f for f in _faults()}
CONFIGS = {"sim": DEFAULT_CONFIG, "lines": Path(DEFAULT_CONFIG).with_name("sim-lines.toml")}


def emu_speed(st: dict) -> float:
    tw = np.asarray(st["tcp_twist"], float)
    return float(np.linalg.norm(tw[:3]) + np.linalg.norm(tw[3:]))


def children(pid: int) -> list[int]:
    """A process's direct children (from /proc: no psutil here)."""
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    return out


def urarm_child(cell: Cell) -> int:
    """The arm node's URArm client process (its only multiprocessing child)."""
    pid = cell.procs["arm"].pid
    kids = children(pid)
    if not kids:
        raise RuntimeError(f"the arm node ({pid}) has no child process")
    if len(kids) > 1:  # the spawn start method's resource tracker may be a child too: take the URArm one
        named = [c for c in kids if "resource_tracker" not in _cmdline(c)]
        kids = named or kids
    return kids[0]


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def cause_texts(cell: Cell, n_events: int = 0, since_ns: int = 0) -> list[str]:
    """What the cell says about why it stopped: its events from index n_events on and the arm node's
    stop events from since_ns on (monotonic ns: one clock for every process on the host)."""
    h = cell.node_health("arm")
    return [e for e in list(cell.events)[n_events:] if ": injected " not in e] + [
        e.get("reason", "") for e in h.get("stop_events", [])
                                           if e.get("t_ns", 0) >= since_ns]


def start_moving(cell: Cell, timeout_s: float = 30.0) -> None:
    cell.arm()
    if not cell.wait_running(timeout_s):
        raise RuntimeError(f"the cell did not arm: {cell.node_health('arm')}")
    emu = cell.plan.truth["emulator"]
    if not cell.wait(lambda: emu_speed(emu.state()) > 0.01, 10.0):
        raise RuntimeError(f"the arm did not move: {cell.node_health('arm')}")


def moving_state(cell: Cell, fast: float = 0.1, timeout_s: float = 5.0) -> dict:
    """The emulator's state once the arm moves at speed (> ``fast`` m/s + rad/s: the worst cases are
    at speed, and a stale-twist stop under load may have it at rest or ramping up for a moment), else
    after timeout_s once it moves at all (> 0.01): the fault is injected right after it."""
    emu = cell.plan.truth["emulator"]
    end = time.monotonic() + timeout_s
    while True:
        st = emu.state()
        sp = emu_speed(st)
        if sp > fast or (sp > 0.01 and time.monotonic() > end):
            return st
        if time.monotonic() > end + 5.0:
            raise RuntimeError(f"the arm is not moving: {cell.node_health('arm').get('reason')}")
        time.sleep(0.002)


def inject(cell: Cell, f: Fault) -> dict:
    """Inject the fault; returns what was done (pids)."""
    emu = cell.plan.truth["emulator"]
    if f.kind in ("kill", "stop"):
        pid = cell.procs[f.target].pid
        os.kill(pid, signal.SIGKILL if f.kind == "kill" else signal.SIGSTOP)
        cell.events.append(f"{time.monotonic() - cell.t0:.3f} s: injected {f.name} (pid {pid})")  # as Cell.kill
        return {"pid": pid}
    if f.kind in ("child_kill", "child_stop"):
        pid = urarm_child(cell)
        os.kill(pid, signal.SIGKILL if f.kind == "child_kill" else signal.SIGSTOP)
        return {"pid": pid}
    if f.kind == "camera":
        cell.fault_link.set(f.target)
        return {}
    if f.kind == "firmware":
        cell.plan.truth["laser_firmware"].vanish()
        return {}
    if f.kind == "router":
        cell.net.router.kill()
        return {}
    if f.kind == "link":
        (cell.net.link.cut if f.target == "cut" else cell.net.link.stall)()
        return {}
    r = emu.control(f.target)
    if not r.get("ok"):
        raise RuntimeError(f"{f.target}: {r}")
    return {}


def measure_to_rest(cell: Cell, t_inject_ns: int, n_events: int, cause: str, p0: np.ndarray, R0: np.ndarray, timeout_s: float = 5.0,
                    cause_timeout_s: float = 15.0) -> dict:
    """Poll the emulator until the arm is at rest (and the cause is reported, up to cause_timeout_s)."""
    emu = cell.plan.truth["emulator"]
    pat = re.compile(cause)
    t_rest = None
    t_cause = None
    path = 0.0
    angle = 0.0
    p_prev = p0
    R_prev = R0
    polls, t_poll0 = 0, time.monotonic_ns()
    max_speed = 0.0
    cause_text = None
    while True:
        st = emu.state()
        now = time.monotonic_ns()
        polls += 1
        sp = emu_speed(st)
        T = np.asarray(st["T_base_tcp"], float)
        p = T[:3, 3]
        if t_rest is None:
            path += float(np.linalg.norm(p - p_prev))
            angle += float(rotation_angle(R_prev.T @ T[:3, :3]))
            p_prev, R_prev = p, T[:3, :3]
            max_speed = max(max_speed, float(np.linalg.norm(st["tcp_twist"][:3])))
            if sp < REST:
                t_rest = now
                rest_poll_hz = polls / max((now - t_poll0) * 1e-9, 1e-9)
                st_rest = st
        if t_cause is None:
            hit = next((t for t in cause_texts(cell, n_events, t_inject_ns) if pat.search(t)), None)
            if hit is not None:
                t_cause, cause_text = now, hit
        elapsed = (now - t_inject_ns) * 1e-9
        if t_rest is not None and (t_cause is not None or elapsed > cause_timeout_s):
            break
        if t_rest is None and elapsed > timeout_s:
            rest_poll_hz = polls / max((now - t_poll0) * 1e-9, 1e-9)
            st_rest = st
            break
        if t_rest is not None:
            time.sleep(0.02)  # at rest: only the cause is awaited
    stop_cmd = st_rest["stop_cmd_ns"] if st_rest["stop_cmd_ns"] > st_rest["last_motion_cmd_ns"] else 0
    return {
        "rest_ms": None if t_rest is None else (t_rest - t_inject_ns) * 1e-6,
        "path_mm": path * 1e3,
        "rotation_deg": float(np.degrees(angle)),
        "max_linear_speed_m_s": max_speed,
        "controller_stop_cmd_ms": (stop_cmd - t_inject_ns) * 1e-6 if stop_cmd else None,
        "cause_reported": t_cause is not None,
        "cause_ms": None if t_cause is None else (t_cause - t_inject_ns) * 1e-6,
        "cause": cause_text,
        "poll_hz": rest_poll_hz,
        "controller_events": [e for e in st_rest.get("events", [])][-6:],
    }


def rearm(cell: Cell, f: Fault, info: dict) -> bool | None:
    if not f.rearm:
        return None
    emu = cell.plan.truth["emulator"]
    if f.rearm == "cont":
        os.kill(info["pid"], signal.SIGCONT)
        time.sleep(1.0)
    elif f.rearm.startswith("control:"):
        emu.control(f.rearm.split(":", 1)[1])
        time.sleep(0.3)
    elif f.rearm.startswith("wait:"):
        time.sleep(float(f.rearm.split(":", 1)[1]))
    elif f.rearm == "camera:ok":
        cell.fault_link.set("ok")
        time.sleep(0.5)
    elif f.rearm == "link":  # the link back: the arm node's session reconnects (the runtime keeps its loss)
        cell.net.link.restore()
        cell.wait(lambda: "arm" in cell.alive, 10.0)
        cell.arm()
        return cell.wait_running(15.0) and cell.wait(lambda: emu_speed(emu.state()) > 0.005, 10.0)
    elif f.rearm == "firmware":
        cell.plan.truth["laser_firmware"].come_back()
        time.sleep(1.5)  # the driver re-opens with its back-off
    else:
        time.sleep(0.3)  # the emulator's protective stop cool-down (0.2 s)
    if cell.lost_nodes:
        return False  # a node went away: nothing restarts it
    # a new ARM, as the operator would give it; the servo core may have converged meanwhile: it moves
    # if the arm is enabled and the cell running, and the law still has an error to correct
    cell.arm()
    ok = cell.wait_running(15.0)
    if not ok:
        return False
    return cell.wait(lambda: emu_speed(emu.state()) > 0.005, 10.0)


_PORT = [23000 + (os.getpid() * 53) % 6000]


def trial(f: Fault, config: Path, settle_s: float = 0.3) -> dict:
    _PORT[0] += 20
    plan = plan_cell(load_config(config), base_port=_PORT[0])
    link = CameraFaultLink() if f.kind == "camera" else None
    if link is not None:
        next(sp for sp in plan.specs if sp.kind == "camera").camera_spec["fault_link"] = link.path
    net = tmp = None
    if f.kind in ("router", "link"):
        tmp = tempfile.mkdtemp(prefix="servocell-faults-")
        try:
            net = router_layout(plan, Path(tmp) / "keys", _PORT[0] + 10)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            plan.close()
            raise
    cell = Cell(plan, node_connect=net.node_connect if net is not None else None)
    cell.fault_link = link
    cell.net = net
    info: dict = {}
    try:
        cell.start()
        start_moving(cell)
        time.sleep(settle_s)
        st0 = moving_state(cell)
        T0 = np.asarray(st0["T_base_tcp"], float)
        speed0 = float(np.linalg.norm(st0["tcp_twist"][:3]))
        omega0 = float(np.linalg.norm(st0["tcp_twist"][3:]))
        n_events = len(cell.events)
        t_inj = time.monotonic_ns()
        info = inject(cell, f)
        out = measure_to_rest(cell, t_inj, n_events, f.cause, T0[:3, 3], T0[:3, :3])
        out["speed_at_injection_m_s"] = speed0
        out["angular_speed_at_injection_rad_s"] = omega0
        out["rearm_ok"] = rearm(cell, f, info)
        out["stop_events"] = [e["reason"] for e in cell.node_health("arm").get("stop_events", [])][-5:]
        out["events"] = list(cell.events)[-8:]
        return out
    finally:
        if f.kind in ("stop", "child_stop"):  # never leave a stopped process behind
            for pid in [p.pid for p in cell.procs.values()] + ([info["pid"]] if "pid" in info else []):
                try:
                    os.kill(pid, signal.SIGCONT)
                except (OSError, TypeError):
                    pass
        cell.close()
        if link is not None:
            link.close()
        if net is not None:
            net.close()
            shutil.rmtree(tmp, ignore_errors=True)


def bound(config: Path) -> dict:
    cfg = load_config(config)
    v = cfg.arm.max_linear_speed
    rt = cfg.runtime
    wd = 1.0 / cfg.arm.watchdog_hz if cfg.arm.watchdog_hz else float("inf")
    stop_s = v / cfg.arm.max_linear_accel  # the driver's speedStop deceleration
    data = rt.max_data_age_s
    return {"max_linear_speed_m_s": v, "max_data_age_s": data, "twist_timeout_s": rt.twist_timeout_s,
            "command_timeout_s": cfg.arm.command_timeout_s, "watchdog_s": wd, "decel_s": stop_s,
            # worst cases: a live arm node / URArm child stops by the data's expiry; a dead client by
            # the controller watchdog; then the deceleration at the driver's max_linear_accel
            "bound_data_age_mm": v * (data + stop_s / 2) * 1e3,
            "bound_watchdog_mm": v * (wd + stop_s / 2) * 1e3,
            "doc_watchdog_mm": v * (wd + cfg.arm.max_linear_speed / 1.0) * 1e3}


def _fmt(x, spec=".0f"):
    return "-" if x is None else format(x, spec)


def table(results: dict, b: dict) -> None:
    """Print the summary table (and put each fault's summary in results)."""
    print("\n(ms from the injection; path in mm and rotation in deg from the injection to rest; stop cmd: the "
          "emulator's first stop command after the last motion command, negative = before the injection; "
          "at limit: mm at [arm] max_linear_speed for the max time to rest)")
    print(f"{'fault':22s} {'n':>2s} {'rest p50':>8s} {'rest max':>8s} {'path max':>8s} {'rot max':>7s} {'stop cmd max':>12s} "
          f"{'cause':>5s} {'cause max':>9s} {'re-arm':>6s} {'at limit':>8s}")
    for n, res in results.items():
        ok = [r for r in res["runs"] if "error" not in r]
        rest = [r["rest_ms"] for r in ok if r["rest_ms"] is not None]
        never = len(ok) - len(rest)
        stopc = [r["controller_stop_cmd_ms"] for r in ok if r["controller_stop_cmd_ms"] is not None]
        causes = [r["cause_ms"] for r in ok if r["cause_ms"] is not None]
        rearms = [r["rearm_ok"] for r in ok]
        res["summary"] = s = {
            "n": len(ok), "errors": len(res["runs"]) - len(ok), "never_at_rest": never,
            "rest_p50_ms": statistics.median(rest) if rest else None, "rest_max_ms": max(rest) if rest else None,
            "path_max_mm": max((r["path_mm"] for r in ok), default=None),
            "rotation_max_deg": max((r["rotation_deg"] for r in ok), default=None),
            "stop_cmd_max_ms": max(stopc) if stopc else None,
            "cause_reported": f"{sum(r['cause_reported'] for r in ok)}/{len(ok)}",
            "cause_max_ms": max(causes) if causes else None,
            "rearm": "n/a" if all(x is None for x in rearms) else f"{sum(bool(x) for x in rearms)}/{len(ok)}",
            # the distance at the cell's speed limit for the measured max time (no deceleration credited)
            "at_limit_mm": max(rest) * b["max_linear_speed_m_s"] if rest else None}
        print(f"{n:22s} {s['n']:2d} {_fmt(s['rest_p50_ms']):>8s} {_fmt(s['rest_max_ms']):>8s} "
              f"{_fmt(s['path_max_mm'], '.1f'):>8s} {_fmt(s['rotation_max_deg'], '.2f'):>7s} {_fmt(s['stop_cmd_max_ms']):>12s} {s['cause_reported']:>5s} "
              f"{_fmt(s['cause_max_ms']):>9s} {s['rearm']:>6s} {_fmt(s['at_limit_mm']):>8s}"
              + (f"  ({s['errors']} errors)" if s["errors"] else "") + (f"  ({never} never at rest)" if never else ""))
    print(f"\nbound at [arm] max_linear_speed {b['max_linear_speed_m_s']} m/s: live arm node / URArm child: data "
          f"age {b['max_data_age_s'] * 1e3:.0f} ms + decel {b['decel_s'] * 1e3:.0f} ms -> {b['bound_data_age_mm']:.0f} mm; "
          f"dead client: watchdog {b['watchdog_s'] * 1e3:.0f} ms + decel -> {b['bound_watchdog_mm']:.0f} mm "
          f"(deploy/sim.toml's comment: {b['doc_watchdog_mm']:.0f} mm)")


def markdown(results: dict, b: dict) -> str:
    """The summary table in Markdown (docs/faults.md)."""
    table(results, b)  # fills each fault's summary
    head = ("| fault | n | to rest p50 / max (ms) | path max (mm) | rotation max (deg) | controller stop cmd max (ms) "
            "| cause reported | cause max (ms) | re-arm | at 0.25 m/s (mm) |")
    rows = [head, "|---|---|---|---|---|---|---|---|---|---|"]
    for n, res in results.items():
        s = res["summary"]
        rows.append(f"| {n} | {s['n']}{' (' + str(s['errors']) + ' failed)' if s['errors'] else ''} | "
                    f"{_fmt(s['rest_p50_ms'])} / {_fmt(s['rest_max_ms'])} | {_fmt(s['path_max_mm'], '.1f')} | "
                    f"{_fmt(s['rotation_max_deg'], '.2f')} | {_fmt(s['stop_cmd_max_ms'])} | {s['cause_reported']} | "
                    f"{_fmt(s['cause_max_ms'])} | {s['rearm']} | {_fmt(s['at_limit_mm'])} |")
    return "\n".join(rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--fault", action="append", help=f"one of {', '.join(FAULTS)} (repeatable; default all)")
    ap.add_argument("--lines", action="store_true", help="also the lines cell's faults (deploy/sim-lines.toml: the laser)")
    ap.add_argument("--json")
    ap.add_argument("--markdown", action="store_true", help="with --table: a Markdown table")
    ap.add_argument("--table", metavar="JSON", help="only print the table of an earlier run's --json file")
    a = ap.parse_args(argv)
    # a SIGTERM (kill PID) unwinds through each trial's cell.close(): the nodes must not outlive the bench
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    if a.table:
        d = json.loads(Path(a.table).read_text())
        if a.markdown:
            print(markdown(d["faults"], d["bound"]))
        else:
            table(d["faults"], d["bound"])
        return 0
    names = a.fault or [n for n, f in FAULTS.items() if "sim" in f.configs or a.lines]
    for n in names:
        if n not in FAULTS:
            ap.error(f"unknown fault {n!r}: one of {', '.join(FAULTS)}")
    results = {}
    t_start = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    for n in names:
        f = FAULTS[n]
        cfg = CONFIGS[f.configs[0]]
        runs = []
        for i in range(a.repeats):
            try:
                r = trial(f, cfg)
            except Exception as e:  # noqa: BLE001 - a trial that could not run is reported, not hidden
                r = {"error": f"{type(e).__name__}: {e}"}
            runs.append(r)
            print(f"{n} #{i + 1}: " + (r["error"] if "error" in r else
                  f"rest {_fmt(r['rest_ms'])} ms, path {r['path_mm']:.1f} mm {r['rotation_deg']:.2f} deg, from "
                  f"{r['speed_at_injection_m_s'] * 1e3:.0f} mm/s {r['angular_speed_at_injection_rad_s']:.3f} rad/s, "
                  f"controller stop {_fmt(r['controller_stop_cmd_ms'])} ms, cause {r['cause']!r} at {_fmt(r['cause_ms'])} ms, "
                  f"re-arm {r['rearm_ok']}, poll {r['poll_hz']:.0f} Hz"), file=sys.stderr, flush=True)
        results[n] = {"config": str(cfg), "runs": runs}
        if a.json:  # after each fault: a run cut short keeps what it measured
            write_json(a.json, results, t_start)
    b = bound(DEFAULT_CONFIG)
    table(results, b)
    if a.json:
        write_json(a.json, results, t_start)
    return 0


def write_json(path: str, results: dict, t_start: str) -> None:
    Path(path).write_text(json.dumps({"bound": bound(DEFAULT_CONFIG), "faults": results, "load": os.getloadavg(),
                                      "started": t_start,
                                      "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}, indent=1))


if __name__ == "__main__":
    sys.exit(main())
