"""The cell supervisor: a running cell from a plan (servocell.cell.runtime.plan), its nodes in spawned
processes (or threads). :class:`Cell` starts the nodes, gives the operator commands (arm, pause,
resume, stop), watches health and liveliness, and writes the report.
"""

from __future__ import annotations

import contextlib
import dataclasses
import multiprocessing as mp
import shutil
import threading
import time

import numpy as np
import zenoh

from servocell.cell.runtime import messages as msg
from servocell.cell.runtime.bus import BusConfig, Keys, command_publisher, open_session, put
from servocell.cell.runtime.security import (CellKeys, SecurityError, access_control, ephemeral_keys, may_arm,
                                             operator_source)
from servocell.cell.runtime.nodes.base import OperatorMode
from servocell.cell.runtime.nodes.run import InProcessNode, node_main
from servocell.drivers.realtime import single_threaded_blas
from servocell.cell.runtime.plan import CellPlan
from servocell.cell.runtime.record import Recorder
from servocell.cell.runtime.specs import spec_to_dict
from servocell.servo.geometry import invert_T, rotation_angle


RUNTIME = "runtime"  # the supervisor's identity on the bus
HEALTH_STALL_S = 2.0  # a node whose health stops this long is stalled: the cell is stopped
# the run's own loop (every 0.05 s) stopped this long: the runtime itself was suspended (SIGSTOP, a
# stopped VM): the nodes ran unsupervised meanwhile, and every node's health looks stalled to it
RUNTIME_STALL_S = HEALTH_STALL_S


def wait_until(pred, timeout_s: float, poll_s: float = 0.02) -> bool:
    """True as soon as pred() is, False after timeout_s (polled every poll_s)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(poll_s)
    return False


class Cell:
    """A running cell: nodes (spawned processes by default), the operator, the monitor.

    Always close it (``with Cell(plan) as cell:``): stop, join or kill every node, close the session,
    close the emulators."""

    def __init__(self, plan: CellPlan, processes: bool | None = None, record: str | None = None,
                 live_view_port: int | None = None, node_connect: dict[str, list[str]] | None = None) -> None:
        self.plan = plan
        # a node's own connect endpoints, in a cell through a router (its host's own link to the router)
        self.node_connect = dict(node_connect or {})
        self.record_path = record
        self.live_view_port = live_view_port  # serve the bus to Foxglove (cell/runtime/live_view.py); 0: any port
        self.live_view = None
        self.recorder = None
        self.processes = plan.runtime.processes if processes is None else processes
        self.keys = Keys(plan.bus.cell)
        self.n = len(plan.specs)
        self.health: dict[str, dict] = {}
        self.alive: set[str] = set()
        self.events: list[str] = []
        self.twists = 0
        self.last_twist: msg.TwistMsg | None = None
        self.converged_at: float | None = None
        self._lock = threading.Lock()
        self._session_cm = None
        self.session = None
        self.procs: dict[str, object] = {}
        self._stops: dict[str, object] = {}
        self._op_seq = 0
        self._seen_ops: set = set()
        self._node_names = {sp.name for sp in plan.specs}
        self._op_stop: threading.Event | None = None
        self._op_thread: threading.Thread | None = None
        self.t0 = time.monotonic()
        self.cell_keys: CellKeys | None = None
        self._ephemeral = False
        self.operator_log: list[dict] = []  # every operator command seen: when, from whom, what
        self.lost_nodes: list[str] = []  # nodes whose liveliness went while the cell was up
        self._health_at: dict[str, float] = {}  # when each node's newest health arrived (monotonic s)
        self._errors = None  # spawned nodes' start-up failures: (name, reason)
        self._failures: dict[str, str] = {}
        self._faults: dict[str, str] = {}  # each node's device fault in force (its health's "fault")
        self._closing = False

    # lifecycle
    # 180 s: a points servo node compiles the estimator's kernels before it is up, the first run on a
    # machine (seconds idle, a minute or more on a loaded host: docs/estimation.md)
    def start(self, timeout_s: float = 180.0) -> "Cell":
        try:
            return self._start(timeout_s)
        except BaseException:
            self.close()
            raise

    def _start(self, timeout_s: float) -> "Cell":
        self.plan.prepare()  # a simulated cell teaches itself first (the taught data goes to its nodes)
        self.plan.bus = self._secured(self.plan.bus.with_free_ports(self.n + 1))
        bus0 = self.plan.bus.for_node(0, self.n + 1)
        self._session_cm = open_session(bus0)
        self.session = self._session_cm.__enter__()
        s = self.session
        self._subs = [
            s.declare_subscriber(self.keys.health("*"), self._on_health),
            s.declare_subscriber(self.keys.arm_cmd, self._on_twist),
            s.liveliness().declare_subscriber(self.keys.alive("*"), self._on_alive, history=True),
        ]
        self.op_pub = command_publisher(s, self.keys.operator_of(RUNTIME), realtime=True)
        # the runtime repeats its own operator state (its own commands, and a STOP it saw: from a node,
        # from an operator) so that a node whose subscription was not yet known when a command went out
        # still gets it; a repeat keeps its sequence number and stamp, so a node never applies it twice.
        # An operator's command from outside the mesh (servocell operator, connected to the runtime
        # only) is relayed as the runtime's own.
        self._repeat: tuple | None = None  # (seq, stamp_ns, command, reason)
        self._subs.append(s.declare_subscriber(self.keys.operator, self._on_operator))
        self._op_stop = threading.Event()
        self._op_thread = threading.Thread(target=self._repeat_operator, daemon=True, name="operator-repeat")
        self._op_thread.start()
        meta = {"cell": self.plan.bus.cell,  # arm: the hand-eye (tcp -> camera in Foxglove)
                "specs": [spec_to_dict(sp) for sp in self.plan.specs if sp.kind in ("tracker", "servo", "arm")]}
        if self.record_path:
            self.recorder = Recorder(s, self.plan.bus.cell, self.record_path, meta)
        if self.live_view_port is not None:
            from servocell.cell.runtime.live_view import LiveView  # the Foxglove SDK

            self.live_view = LiveView(s, self.plan.bus.cell, meta, port=self.live_view_port)
        ctx = mp.get_context("spawn")
        single_threaded_blas()  # each node computes on one thread: the cell's parallelism is its processes
        for i, spec in enumerate(self.plan.specs):
            bus = self.plan.bus.for_node(i + 1, self.n + 1).as_identity(self._identity(spec.name))
            if spec.name in self.node_connect:
                bus = dataclasses.replace(bus, connect=list(self.node_connect[spec.name]))
            if self.processes:
                stop = ctx.Event()
                if self._errors is None:
                    self._errors = ctx.SimpleQueue()
                p = ctx.Process(target=node_main, args=(spec, bus, stop, None, self._errors), name=f"servocell-{spec.name}",
                                daemon=False)  # the arm node has a child (URArm)
                p.start()
                self.procs[spec.name], self._stops[spec.name] = p, stop
            else:
                n = InProcessNode(spec, bus)
                n.start()
                self.procs[spec.name] = n
        end = time.monotonic() + timeout_s
        names = {sp.name for sp in self.plan.specs}
        while time.monotonic() < end:
            with self._lock:
                if names <= self.alive:
                    break
            dead = [k for k, p in self.procs.items() if self.processes and not p.is_alive()]
            if dead:
                raise RuntimeError(f"node(s) {dead} exited during start-up: {self._reasons(dead)}")
            time.sleep(0.05)
        else:
            missing = sorted(names - self.alive)
            raise RuntimeError(f"nodes not up within {timeout_s} s: {self._reasons(missing)}")
        return self

    def _secured(self, bus: BusConfig) -> BusConfig:
        """A secure cell's bus: its keys (the configured directory, or ephemeral ones for this run),
        the ACL of its identities, and the runtime's own identity."""
        if not bus.secure:
            return bus
        names = [sp.name for sp in self.plan.specs]
        if bus.keys_dir is None:
            self.cell_keys = ephemeral_keys(bus.cell, [RUNTIME, "operator", "monitor", *names])
            self._ephemeral = True
        else:
            self.cell_keys = CellKeys.load(bus.keys_dir, bus.cell)
        idents = self.cell_keys.identities()
        missing = sorted(set([RUNTIME, *names]) - set(idents))
        if missing:
            raise SecurityError(f"{self.cell_keys.directory}: no certificate for {', '.join(missing)} "
                                f"(`servocell keys add --cell {bus.cell} {self.cell_keys.directory} NAME`)")
        # a client's only link is its router, which presents one certificate for everyone it relays:
        # the router enforces the cell's ACL (security.router_config); a client enforcing it too would
        # take every relayed message for the router's identity's and drop it
        bus = dataclasses.replace(bus, acl=access_control(bus.cell, idents) if bus.mode != "client" else None)
        return bus.as_identity(self.cell_keys.identity(RUNTIME))

    def _identity(self, name: str):
        return self.cell_keys.identity(name) if self.cell_keys is not None else None

    def join_config(self, identity: str = "operator") -> BusConfig:
        """The bus configuration of a session that joins this running cell as ``identity`` (a test's
        operator or monitor; an insecure cell: anonymous)."""
        return self.plan.bus.joining(self.n + 1, self._identity(identity))

    def _reasons(self, names) -> str:
        """Why these nodes are not up: what they said (health, or the error a spawned node sent as it
        failed), else how their process ended."""
        if self._errors is not None:
            with contextlib.suppress(Exception):
                while not self._errors.empty():
                    name, why = self._errors.get()
                    self._failures[name] = why
        out = []
        for n in names:
            why = self._failures.get(n) or self.health.get(n, {}).get("reason")
            if not why:
                p = self.procs.get(n)
                code = getattr(p, "exitcode", None)
                why = (f"process exited with code {code} before saying why (see its log above)" if code is not None
                       else "no health report yet")
            out.append(f"{n}: {why}")
        return "; ".join(out)

    def close(self) -> None:
        self._closing = True
        with contextlib.suppress(Exception):
            self.operator(msg.OperatorCommand.STOP, "cell closing")
            time.sleep(0.05)
        if self._op_stop is not None:
            self._op_stop.set()
            self._op_thread.join(2.0)
        for name, p in self.procs.items():
            if self.processes:
                self._stops[name].set()
            else:
                p.stop_event.set()
        for name, p in self.procs.items():
            if self.processes:
                p.join(5.0)
                if p.is_alive():
                    p.kill()
                    p.join(2.0)
            else:
                p.stop(5.0)
        if self.recorder is not None:
            with contextlib.suppress(Exception):
                self.recorder.close()
            self.recorder = None
        if self.live_view is not None:
            with contextlib.suppress(Exception):
                self.live_view.close()
            self.live_view = None
        if self._session_cm is not None:
            with contextlib.suppress(Exception):
                self._session_cm.__exit__(None, None, None)
            self._session_cm = None
        self.plan.close()
        if self._ephemeral and self.cell_keys is not None:
            shutil.rmtree(self.cell_keys.directory, ignore_errors=True)

    def __enter__(self) -> "Cell":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def kill(self, name: str) -> None:
        """Kill a node's process (fault injection)."""
        self.procs[name].kill()
        self.events.append(f"{time.monotonic() - self.t0:.3f} s: killed {name}")

    # callbacks
    def _on_health(self, sample) -> None:
        try:
            m = msg.decode(sample.payload.to_bytes(), msg.MsgType.HEALTH)
        except msg.MessageError:
            return
        node = str(sample.key_expr).rsplit("/", 1)[-1]  # the key, which only that node may put on (ACL)
        fault = str(m.body.info.get("fault") or "")
        with self._lock:
            self.health[node] = m.body.info
            self._health_at[node] = time.monotonic()
            new = fault and self._faults.get(node) != fault and node in self._node_names and not self._closing
            self._faults[node] = fault
            if new:
                self.events.append(f"{time.monotonic() - self.t0:.3f} s: node {node} fault: {fault}")
        if new:  # a device fault (a camera unplugged, the laser's firmware gone): the whole cell stops
            self.operator(msg.OperatorCommand.STOP, f"{node}: {fault}", event=False)

    def _on_twist(self, sample) -> None:
        try:
            m = msg.decode(sample.payload.to_bytes(), msg.MsgType.TWIST)
        except msg.MessageError:
            return
        with self._lock:
            self.twists += 1
            self.last_twist = m.body
            if m.body.status is msg.TwistStatus.CONVERGED and self.converged_at is None:
                self.converged_at = time.monotonic()

    def _on_alive(self, sample) -> None:
        node = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            if sample.kind == zenoh.SampleKind.DELETE:
                self.alive.discard(node)
                self.events.append(f"{time.monotonic() - self.t0:.3f} s: node {node} went away")
                if node in self._node_names and not self._closing:
                    self.lost_nodes.append(node)
            else:
                self.alive.add(node)
                if node in self.lost_nodes:  # back (a link restored): the next run may start
                    self.lost_nodes.remove(node)
                    self.events.append(f"{time.monotonic() - self.t0:.3f} s: node {node} is back")

    # operator
    def _on_operator(self, sample) -> None:
        try:
            m = msg.decode(sample.payload.to_bytes(), msg.MsgType.OPERATOR)
        except msg.MessageError:
            return
        source = operator_source(str(sample.key_expr))
        if source == RUNTIME:
            return  # its own (a session does not hear itself through the ACL: never trust that)
        cmd, reason = m.body.command, m.body.reason
        t = time.monotonic() - self.t0
        with self._lock:
            key = (source, m.header.seq, m.header.stamp_ns)
            if key in self._seen_ops:
                return
            self._seen_ops.add(key)
            self.operator_log.append({"t_s": round(t, 3), "source": source, "command": cmd.name, "reason": reason})
            if cmd in (msg.OperatorCommand.ARM, msg.OperatorCommand.RESUME) and not may_arm(source):
                self.events.append(f"{t:.3f} s: refused {cmd.name} from {source} (not an operator identity)")
                return
            if cmd is msg.OperatorCommand.STOP and not reason.startswith("cell closing"):
                self.events.append(f"{t:.3f} s: stop ({source}): {reason}")
        if source not in self._node_names:  # from outside the mesh: relayed as the runtime's own
            self.operator(cmd, f"{reason} (from {source})", event=False)
        elif cmd is msg.OperatorCommand.STOP:  # a node's stop reached the mesh: repeat it for late ones
            self.operator(cmd, f"{reason} (from {source})", event=False)

    def _repeat_operator(self, period_s: float = 0.5) -> None:
        while not self._op_stop.wait(period_s):
            with self._lock:
                last = self._repeat
            if last is not None:
                with contextlib.suppress(Exception):
                    put(self.op_pub, msg.encode_operator(*last))

    def operator(self, command: msg.OperatorCommand, reason: str = "", event: bool = True) -> None:
        with self._lock:
            if event and command is msg.OperatorCommand.STOP and not reason.startswith("cell closing"):
                self.events.append(f"{time.monotonic() - self.t0:.3f} s: stop: {reason}")
            self._op_seq += 1
            self._repeat = (self._op_seq, time.monotonic_ns(), command, reason)
            last = self._repeat
        try:
            put(self.op_pub, msg.encode_operator(*last))
        except Exception:  # noqa: BLE001 - zenoh.ZError once the session is closed: nothing left to stop
            if not self._closing:
                raise

    def arm(self) -> None:
        self.converged_at = None
        self.operator(msg.OperatorCommand.ARM, "operator")

    def stop(self, reason: str = "operator") -> None:
        self.operator(msg.OperatorCommand.STOP, reason)

    # truth (sim)
    def true_errors(self) -> dict:
        emu = self.plan.truth.get("emulator")
        if emu is None:
            return {}
        T_bt = np.array(emu.state()["T_base_tcp"])
        T_bc = T_bt @ self.plan.truth["T_flange_camera"]
        D = invert_T(T_bc) @ self.plan.truth["T_base_goal"]
        return {"translation_error_m": float(np.linalg.norm(D[:3, 3])),
                "rotation_error_deg": float(np.degrees(rotation_angle(D[:3, :3])))}

    def stalled_nodes(self, now: float | None = None) -> list[str]:
        """Nodes whose health (every 0.2 s from their loops) stopped coming for HEALTH_STALL_S: a hung
        process (SIGSTOP, a deadlock) that Zenoh still counts alive until its lease expires (~10 s)."""
        now = time.monotonic() if now is None else now
        with self._lock:
            return sorted(n for n, t in self._health_at.items() if n in self._node_names and now - t > HEALTH_STALL_S)

    def security_summary(self) -> dict:
        b = self.plan.bus
        out = {"transport": "mTLS, cell CA" if b.tls is not None else "tcp, unauthenticated",
               "access_control": "by certificate name, deny by default" if b.acl is not None else "none",
               "keys": None if self.cell_keys is None else
               ("ephemeral (this run)" if self._ephemeral else str(self.cell_keys.directory))}
        refused = {k: v.get("operator_refused") for k, v in self.health.items() if v.get("operator_refused")}
        future = {k: v.get("counters", {}).get("future_stamp", 0) for k, v in self.health.items()}
        out["operator_refused"] = refused
        out["future_stamps_refused"] = {k: v for k, v in future.items() if v}
        return out

    def node_health(self, name: str) -> dict:
        with self._lock:
            return dict(self.health.get(name, {}))

    wait = staticmethod(wait_until)

    def wait_running(self, timeout_s: float = 30.0) -> bool:
        """Wait until the arm node reports the arm enabled and the cell running."""
        return self.wait(lambda: self.node_health("arm").get("enabled") and
                         self.node_health("arm").get("operator") == OperatorMode.RUNNING, timeout_s)

    # the main job
    def run(self, duration_s: float | None = None, exit_on_convergence: bool = True, progress=None,
            progress_period_s: float = 0.5,
            enable_timeout_s: float = 30.0) -> dict:
        self.arm()
        t_start = time.monotonic()
        ok = self.wait_running(enable_timeout_s)
        if not ok:
            self.events.append(f"arm not enabled within {enable_timeout_s} s: {self.node_health('arm').get('reason')}")
        next_print = 0.0
        last = time.monotonic()
        while ok:
            now = time.monotonic()
            if now - last > RUNTIME_STALL_S:  # before the nodes' checks: their silence was this process's
                self.events.append(f"cell stopped: the runtime itself was suspended for {now - last:.1f} s "
                                   "(SIGSTOP?): the nodes ran unsupervised")
                self.stop(f"runtime suspended for {now - last:.1f} s")
                break
            last = now
            if progress is not None and now >= next_print:
                next_print = now + progress_period_s
                progress(self.progress_line())
            if exit_on_convergence and self.converged_at is not None:
                break
            if duration_s is not None and now - t_start > duration_s:
                break
            stalled = self.stalled_nodes(now)
            if stalled and not self.lost_nodes:  # alive for Zenoh (its lease lasts ~10 s) but not running
                self.events.append(f"cell stopped: node {', '.join(stalled)} stalled (no health for "
                                   f"{HEALTH_STALL_S:g} s)")
                self.stop(f"node {', '.join(stalled)} stalled")
                break
            if self.lost_nodes:  # the arm node's included: whatever its last health said, nothing runs
                lost = ", ".join(self.lost_nodes)
                self.events.append(f"cell stopped: node {lost} went away")
                self.stop(f"node {lost} went away")
                break
            if self.node_health("arm").get("operator") == OperatorMode.STOPPED:
                self.events.append(f"cell stopped: {self.node_health('arm').get('reason')}")
                break
            time.sleep(0.05)
        self.stop("run finished")
        time.sleep(0.3)  # the last health reports
        if "arm" not in self.lost_nodes:  # its word that it stopped (after the runtime was suspended, the
            # nodes' links to it come back after its STOP went out: the repeat, 0.5 s later, reaches them)
            self.wait(lambda: self.node_health("arm").get("operator") == OperatorMode.STOPPED, 2.0)
        return self.report(time.monotonic() - t_start)

    def progress_line(self) -> str:
        sv, arm = self.node_health("servo"), self.node_health("arm")
        cam = next((self.node_health(s.name) for s in self.plan.specs if s.kind == "camera"), {})
        lat = arm.get("latency", {})
        state = f"stopped: {', '.join(self.lost_nodes)} gone" if self.lost_nodes else arm.get('operator', '?')
        return (f"[{time.monotonic() - self.t0:6.1f} s] cell {state:8s} law {sv.get('law_status', '?'):9s} "
                f"{sv.get('error_text', 'error ?')}  camera {cam.get('loop', {}).get('rate_hz', 0):5.1f} Hz  "
                f"servo {sv.get('loop', {}).get('rate_hz', 0):5.1f} Hz  arm {arm.get('loop', {}).get('rate_hz', 0):5.1f} Hz  "
                f"latency p50 {lat.get('p50_ms', float('nan')):.1f} ms  {arm.get('reason', '')}")

    def _final_errors(self, sv: dict) -> dict:
        if self.plan.task == "lines":
            return {k: sv.get(k) for k in ("orientation_error_deg", "image_line_error", "laser_error_px", "phase")}
        return {"image_error_px": sv.get("error_px"), "averaged_image_error_px": sv.get("averaged_error_px")}

    def report(self, elapsed_s: float) -> dict:
        with self._lock:
            health = {k: dict(v) for k, v in self.health.items()}
        sv, arm = health.get("servo", {}), health.get("arm", {})
        rep = {
            "converged": self.converged_at is not None,
            "elapsed_s": elapsed_s,
            "task": self.plan.task,
            "final": {**self._final_errors(sv), "law_status": sv.get("law_status"), **self.true_errors()},
            "loops": {k: v.get("loop", {}) for k, v in health.items()},
            "deadline_misses": {k: v.get("loop", {}).get("deadline_misses", 0) for k, v in health.items()},
            "latency": arm.get("latency", {}),
            "malformed": {k: v.get("counters", {}).get("malformed", 0) for k, v in health.items()},
            "stop_events": arm.get("stop_events", []),
            "events": list(self.events),
            "lost_nodes": list(self.lost_nodes),
            # provenance: who sent each operator command (the key operator/<identity>, which the ACL
            # lets only that identity put on); twists on arm/cmd can only come from the servo core
            "operator_commands": list(self.operator_log),
            "security": self.security_summary(),
            "nodes": health,
        }
        emu = self.plan.truth.get("emulator")
        if emu is not None:  # a simulated cell: what the emulated controller saw (program starts, faults)
            with contextlib.suppress(Exception):
                st = emu.state()
                rep["controller"] = {"events": st["events"], "watchdog_trips": st["watchdog_trips"]}
        return rep
