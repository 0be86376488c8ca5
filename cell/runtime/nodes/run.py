"""Building and running a node from its spec: in a spawned process (node_main) or a thread (InProcessNode)."""

from __future__ import annotations

import contextlib
import gc
import logging
import os
import signal
import threading
import time

from servocell.cell.runtime.bus import BusConfig, Keys, open_session
from servocell.cell.runtime.nodes import base
from servocell.cell.runtime.nodes.arm import ArmNode
from servocell.cell.runtime.nodes.base import Node
from servocell.cell.runtime.nodes.camera import CameraNode
from servocell.cell.runtime.nodes.laser import LaserNode
from servocell.cell.runtime.nodes.servo import LinesServoNode, ServoNode
from servocell.cell.runtime.nodes.tracker import LinesTrackerNode, TrackerNode
from servocell.cell.runtime.specs import ArmNodeSpec, CameraNodeSpec, LaserNodeSpec, NodeSpec, ServoNodeSpec, TrackerNodeSpec
from servocell.drivers.realtime import ARM_NICE, PIPELINE_NICE, raise_priority

log = logging.getLogger("servocell.nodes")

NODE_CLASSES = {CameraNodeSpec: CameraNode, ArmNodeSpec: ArmNode, LaserNodeSpec: LaserNode}
TASK_NODE_CLASSES = {(TrackerNodeSpec, "points"): TrackerNode, (TrackerNodeSpec, "lines"): LinesTrackerNode,
                     (ServoNodeSpec, "points"): ServoNode, (ServoNodeSpec, "lines"): LinesServoNode}


def node_class(spec: NodeSpec) -> type[Node]:
    if isinstance(spec, (TrackerNodeSpec, ServoNodeSpec)):
        return TASK_NODE_CLASSES[type(spec), spec.task]
    try:
        return NODE_CLASSES[type(spec)]
    except KeyError:
        raise TypeError(f"not a node spec: {spec!r}") from None


def build_node(spec: NodeSpec, keys: Keys, session) -> Node:
    return node_class(spec)(spec, keys, session)


def run_node(spec: NodeSpec, bus: BusConfig, stop: threading.Event, ready=None) -> None:
    """Open a session, build the node, run it until ``stop``; always close the node and the session."""
    with open_session(bus) as session:
        node = build_node(spec, Keys(bus.cell), session)

        gc.collect()
        gc.freeze()  # the set-up's objects are never scanned again: shorter collector pauses in the loops
        try:
            node.maybe_health(force=True)
            if ready is not None:
                ready.set()
            node.run(stop)
        except Exception as exc:  # noqa: BLE001 - reported on health before the session closes
            node.state, node.reason = "failed", f"{type(exc).__name__}: {exc}"
            log.exception("node %s failed", spec.name)
            node.maybe_health(force=True)
            raise
        finally:
            node.close()


def node_main(spec: NodeSpec, bus: BusConfig, stop, ready=None, errors=None) -> None:
    """Entry point of a spawned node process. ``errors``: a multiprocessing queue that gets
    (node name, reason) when the node fails, at start-up included (before it could say so on health)."""
    # Ctrl-C reaches the whole process group: the runtime stops the cell in order (arm first);
    # a node must not die on it halfway (the arm node would leave its driver without a stop)
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s: %(message)s")
    # the cell's pipeline gets the CPU before other work on the host, the arm node (the last line of
    # defence) before the pipeline (drivers/realtime.py); said in every node's health
    base.PROCESS_PRIORITY = raise_priority(ARM_NICE if spec.kind == "arm" else PIPELINE_NICE)
    parent = os.getppid()
    local_stop = threading.Event()

    def orphan_watch() -> None:  # the runtime died (killed): stop, close the session and the driver
        while not local_stop.is_set():
            if stop.is_set() or os.getppid() != parent:
                if not stop.is_set():  # said where the runtime's own output went (its stderr): the cause
                    log.warning("node %s: the runtime (pid %d) is gone: stopping", spec.name, parent)
                local_stop.set()
                return
            time.sleep(0.1)

    threading.Thread(target=orphan_watch, daemon=True, name="orphan-watch").start()
    try:
        run_node(spec, bus, local_stop, ready)
    except Exception as exc:  # noqa: BLE001 - logged here (a failure to build the node is not logged by run_node)
        log.exception("node %s ended with an error", spec.name)
        if errors is not None:
            with contextlib.suppress(Exception):
                errors.put((spec.name, f"{type(exc).__name__}: {exc}"))
        raise SystemExit(1)


class InProcessNode:
    """A node in a thread of this process (tests): same code, same session handling."""

    def __init__(self, spec: NodeSpec, bus: BusConfig) -> None:
        self.spec = spec
        self.stop_event = threading.Event()
        self.ready = threading.Event()
        self.thread = threading.Thread(target=self._main, args=(bus,), name=f"node-{spec.name}", daemon=True)
        self.error = None

    def _main(self, bus) -> None:
        try:
            run_node(self.spec, bus, self.stop_event, self.ready)
        except Exception as exc:  # noqa: BLE001
            self.error = exc

    def start(self) -> None:
        self.thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        self.stop_event.set()
        self.thread.join(timeout_s)
