"""The simulated cell's camera (SimCellCamera)."""

from __future__ import annotations

import contextlib
import json
import socket
import time

import numpy as np

from servocell.drivers.interfaces import Frame
from servocell.sim.byte_link import ByteLink
from servocell.sim.laser import LaserBeamLink
from servocell.sim.scenario import build_world


CAMERA_FAULTS = ("ok", "unplugged", "frozen")


class CameraFaultLink(ByteLink):
    """One byte, memory-mapped, through which a fault campaign (bench/faults.py, tests/test_faults.py)
    breaks the simulated camera of a running cell at its device interface (the camera node runs in
    its own process): 0 ok, 1 unplugged (reads time out and ``last_error`` says the device is gone,
    as drivers.usb_camera.USBCamera does when its device disappears), 2 frozen (the last image again,
    with fresh stamps and frame numbers: a stuck sensor or driver). ``CameraFaultLink()`` creates the
    file (removed on ``close()``); ``CameraFaultLink(path)`` attaches to it."""

    def __init__(self, path: str | None = None) -> None:
        super().__init__(path, prefix="servocell-camfault-", missing="no camera fault link {path}")

    def set(self, fault: str) -> None:
        if fault not in CAMERA_FAULTS:
            raise ValueError(f"CameraFaultLink: the fault must be one of {', '.join(CAMERA_FAULTS)}, "
                             f"got {fault!r}")
        self.value = CAMERA_FAULTS.index(fault)

    @property
    def fault(self) -> str:
        i = self.value
        return CAMERA_FAULTS[i] if i < len(CAMERA_FAULTS) else "ok"


class SimCellCamera:
    """The synthetic camera of the simulated cell, on the real arm's motion: before each frame it
    reads the UR controller emulator's true TCP pose through its control channel (``state``), puts
    the simulated world's flange there (the emulator has no tool offset: TCP = flange) and renders.
    The frame is stamped with the monotonic time of that pose reading. The laser spot is drawn while
    the laser firmware emulator's beam is on (``laser_link``: sim.laser.LaserBeamLink's file; without
    one the scenario's laser stays as the scenario sets it). It renders a frame at once on every read:
    whoever reads it paces it (at ``fps``, the scenario's). ``fault_link``: a CameraFaultLink's file
    (fault injection: unplugged, frozen). Implements drivers.interfaces.Camera."""

    def __init__(self, scenario: str, emulator_host: str, control_port: int = 30100, name: str = "cam0",
                 overrides: dict | None = None, seed: int | None = None, laser_link: str | None = None,
                 fault_link: str | None = None) -> None:
        ov = {"camera": {"timestamps": "monotonic"}}
        if overrides:
            ov.update(overrides)
        self.world = build_world(scenario, ov, seed=seed, auto_advance=False, record_history=False)
        self.name = name
        self.fps = self.world.camera.fps
        self._addr = (emulator_host, control_port)
        self._sock = None
        self._file = None
        self._beam = None
        if laser_link is not None:
            self._beam = LaserBeamLink(laser_link)
        self._fault = CameraFaultLink(fault_link) if fault_link is not None else None
        self._last: Frame | None = None
        self._frozen_id = 0
        self.last_error: str | None = None  # as USBCamera's: why reads fail

    @property
    def intrinsics(self):
        return self.world.camera.intrinsics

    def start(self) -> None:
        self._sock = socket.create_connection(self._addr, timeout=2.0)
        self._file = self._sock.makefile("rwb")

    def stop(self) -> None:
        with contextlib.suppress(OSError):
            if self._sock is not None:
                self._sock.close()
        self._sock = None
        if self._beam is not None:
            self._beam.close()
            self._beam = None
        if self._fault is not None:
            self._fault.close()
            self._fault = None

    def close(self) -> None:
        self.stop()

    def true_T_base_tcp(self) -> np.ndarray:
        self._file.write(b"state\n")
        self._file.flush()
        line = self._file.readline()
        if not line:
            raise ConnectionError("emulator control channel closed")
        return np.array(json.loads(line)["T_base_tcp"], float)

    def read(self, timeout_s: float = 1.0) -> Frame | None:
        fault = self._fault.fault if self._fault is not None else "ok"
        if fault == "unplugged":  # USBCamera's unplug: reads time out, last_error says why
            self.last_error = f"camera device 'sim:{self.name}': no such device: read failed"
            time.sleep(max(0.0, timeout_s))
            return None
        if fault == "frozen" and self._last is not None:
            self._frozen_id += 1
            f = self._last
            return Frame(f.image, time.monotonic_ns(), f.frame_id + self._frozen_id, self.name, f.encoding)
        T = self.true_T_base_tcp()
        stamp = time.monotonic_ns()
        self.world.arm.set_pose(T)
        if self._beam is not None and self.world.laser is not None:
            (self.world.laser.on if self._beam.is_on else self.world.laser.off)()
        f = self.world.render()
        self._last = Frame(f.image, stamp, f.frame_id + self._frozen_id, self.name, f.encoding)
        return self._last
