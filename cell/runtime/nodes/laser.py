"""The laser node: switches the laser on laser/cmd and with the cell; publishes laser/state."""

from __future__ import annotations

import contextlib
import threading
import time

from servocell.cell.runtime import messages as msg
from servocell.cell.runtime.bus import Keys, data_publisher, put
from servocell.cell.runtime.nodes.base import LoopStats, Node, OperatorMode, OperatorState
from servocell.cell.runtime.specs import LaserNodeSpec
from servocell.drivers.interfaces import LaserStatus
from servocell.drivers.laser import SerialLaser


class LaserNode(Node):
    """Switches the laser on .../laser/cmd (reliable); publishes .../laser/state at 5 Hz.

    The node keeps a *target* state and re-sends on / off every cycle until the driver reports it
    (a command lost to a serial timeout is retried, not forgotten). on_while_running: the task needs
    the beam (lines with depth control): the target follows the cell (on while running, off when
    stopped or idle; a pause keeps it), laser/cmd ON is refused unless the cell runs, OFF always
    taken; the beam is switched off when the node closes. A laser the task needs that is gone (the
    driver's GONE: the firmware's serial port vanished) is a fault: ``fault`` in the health names it,
    the runtime stops the cell with it; it clears when the driver has the device again."""

    kind = "laser"

    def __init__(self, spec: LaserNodeSpec, keys: Keys, session) -> None:
        super().__init__(spec.name, keys, session)
        self.laser = SerialLaser(spec.port, baudrate=spec.baudrate, timeout_s=spec.timeout_s)
        self.rate_hz = spec.rate_hz
        self.on_while_running = spec.on_while_running
        self._lock = threading.Lock()
        self._target: bool | None = False if spec.on_while_running else None  # None: no wish yet
        self._changed = threading.Event()
        self.op = OperatorState()
        self.subscribe(keys.laser_cmd, self._on_cmd)
        if spec.on_while_running:
            self.subscribe(keys.operator, self._on_operator)
        self.pub = data_publisher(session, keys.laser_state)
        self.stats = LoopStats(1.0 / spec.rate_hz)
        self.laser_status = "unknown"

    def _set_target(self, on: bool) -> None:
        with self._lock:
            self._target = on
        self._changed.set()

    def _on_cmd(self, sample) -> None:
        m = self.decode(sample.payload.to_bytes(), msg.MsgType.LASER_CMD, self.keys.laser_cmd)
        if m is None:
            return
        if m.body.on and self.on_while_running and self.op.mode is not OperatorMode.RUNNING:
            self.counters["refused_on"] += 1
            self.reason = f"laser/cmd ON refused: the cell is {self.op.mode} (the task switches the beam)"
            return
        self._set_target(m.body.on)

    def _on_operator(self, sample) -> None:
        m = self.decode(sample.payload.to_bytes(), msg.MsgType.OPERATOR, self.keys.operator)
        if m is None:
            return
        v = self.op.apply_message(m, str(sample.key_expr))
        if v is not OperatorMode.PAUSED:  # every repeat re-asserts it (a lost OFF is sent again)
            with self._lock:
                changed = self._target != (v is OperatorMode.RUNNING)
            if changed:
                self._set_target(v is OperatorMode.RUNNING)

    def run(self, stop: threading.Event) -> None:
        self.state = "running"
        try:
            while not stop.is_set():
                self._changed.clear()
                with self._lock:
                    target = self._target
                st = self.laser.state()
                if target is not None and st.status is not (LaserStatus.ON if target else LaserStatus.OFF):
                    ok = (self.laser.on if target else self.laser.off)()
                    if not ok:
                        self.counters["switch_failures"] += 1
                        self.reason = f"could not switch the laser {'on' if target else 'off'}: {self.laser.state().reason}"
                    st = self.laser.state()
                self.laser_status = st.status.value
                self._check_fault(st)
                put(self.pub, msg.encode_laser_state(self.next_seq(self.keys.laser_state), st.timestamp_ns,
                                                    st.status.value, st.reason))
                self.maybe_health()
                self._changed.wait(1.0 / self.rate_hz)  # woken early by a new target
                self.stats.tick(time.monotonic_ns())
        finally:
            if self.on_while_running:
                with contextlib.suppress(Exception):
                    self.laser.off()
            with contextlib.suppress(Exception):
                self.laser.close()

    def _check_fault(self, st) -> None:
        if self.on_while_running and st.status is LaserStatus.GONE:
            if not self.fault:
                self.fault = f"laser gone: {st.reason}"
                self.reason = self.fault
                self.maybe_health(force=True)
        elif self.fault:
            self.fault = ""
            self.counters["recovered"] += 1
            self.maybe_health(force=True)

    def health(self) -> dict:
        h = super().health()
        h["laser_status"] = self.laser_status
        h["target"] = {None: "none", True: "on", False: "off"}[self._target]
        return h
