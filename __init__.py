"""servocell: hardware-in-the-loop visual servoing for a UR arm with a camera on its flange.

The repository's top-level folders are this package's subpackages (pyproject.toml maps them):
``servocell.servo`` (the laws, pure maths), ``servocell.tracking`` (image -> features),
``servocell.drivers`` (hardware), ``servocell.calibration``, ``servocell.sim`` (the mock-driver layer
and the hardware emulators) and ``servocell.cell`` (the command line and the runtime). The shipped
cell configurations (the repository's deploy/ folder) are package data: see
``servocell.cell.config.shipped_config``.
"""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("servocell")
except PackageNotFoundError:  # pragma: no cover - a source tree that was never installed
    __version__ = "0+unknown"
