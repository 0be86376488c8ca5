"""The simulated cell's camera (SimCellCamera)."""

from __future__ import annotations

import contextlib
import json
import socket
import time

import numpy as np

from servocell.drivers.interfaces import Frame
from servocell.sim.laser import LaserBeamLink
from servocell.sim.scenario import build_world


class SimCellCamera:
    """The synthetic camera of the simulated cell, on the real arm's motion: before each frame it
    reads the UR controller emulator's true TCP pose through its control channel (``state``), puts
    the simulated world's flange there (the emulator has no tool offset: TCP = flange) and renders.
    The frame is stamped with the monotonic time of that pose reading. The laser spot is drawn while
    the laser firmware emulator's beam is on (``laser_link``: sim.laser.LaserBeamLink's file; without
    one the scenario's laser stays as the scenario sets it). It renders a frame at once on every read:
    whoever reads it paces it (at ``fps``, the scenario's). Implements drivers.interfaces.Camera."""

    def __init__(self, scenario: str, emulator_host: str, control_port: int = 30100, name: str = "cam0",
                 overrides: dict | None = None, seed: int | None = None, laser_link: str | None = None) -> None:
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

    def close(self) -> None:
        self.stop()

    def true_T_base_tcp(self) -> np.ndarray:
        self._file.write(b"state\n")
        self._file.flush()
        line = self._file.readline()
        if not line:
            raise ConnectionError("emulator control channel closed")
        return np.array(json.loads(line)["T_base_tcp"], float)

    def read(self, timeout_s: float = 1.0) -> Frame:
        T = self.true_T_base_tcp()
        stamp = time.monotonic_ns()
        self.world.arm.set_pose(T)
        if self._beam is not None and self.world.laser is not None:
            (self.world.laser.on if self._beam.is_on else self.world.laser.off)()
        f = self.world.render()
        return Frame(f.image, stamp, f.frame_id, self.name, f.encoding)
