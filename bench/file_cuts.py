"""Every calibration file format cut at every byte: how many cuts are refused with the project's
error, how many load identically to the whole file, how many load WRONG (a different value) and how
many raise a raw exception (cv2.error, KeyError, ...). A file cut by a kill mid-write must be one of
the first two.

    .venv/bin/python bench/file_cuts.py

Measured (issue 14): the loaders before the change loaded 2 cuts of the OpenCV YAML with the
distortion silently zero and raised a raw cv2.error at 48, and loaded 4 cuts of the TOML intrinsics
with a wrong height and zero distortion; now every cut of every format is refused or identical.
The ROS camera_info YAML writer (issue 17): 509 cuts, 504 refused, 5 identical (cut at the end of
the distortion, of the rectification matrix or of the whole file, with or without its newline), 0 wrong.

tests/test_files.py runs the same count and asserts no wrong load and no raw exception.
"""

from __future__ import annotations

import tempfile
from collections import Counter
from pathlib import Path

import numpy as np

from servocell.calibration.errors import CalibrationRefused
from servocell.calibration.laser_line import LaserLine, LineFit, load_laser_line, save_laser_line
from servocell.cell.config import ConfigError, load_hand_eye
from servocell.drivers.camera_calibration import CalibrationError, load_intrinsics, save_intrinsics
from servocell.drivers.interfaces import CameraIntrinsics

PROJECT_ERRORS = (CalibrationError, CalibrationRefused, ConfigError)

INTRINSICS = CameraIntrinsics(612.345678, 611.987654, 321.5, 239.25, 640, 480, (0.1234, -0.2345, 0.0012, -0.0021, 0.0567))
T_FLANGE_CAMERA = np.array([[0.0, -1.0, 0.0, 0.0321], [1.0, 0.0, 0.0, -0.0456], [0.0, 0.0, 1.0, 0.0789],
                            [0.0, 0.0, 0.0, 1.0]])


def _laser_fit() -> LineFit:
    a, b = 0.6, 0.8
    ll = LaserLine((a, b, -321.123456), (100.25, 200.5), (-b, a))
    return LineFit(ll, np.zeros(40), np.ones(40, bool), 0.1234, (-150.0, 180.0))


def _same(a, b) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(np.asarray(a), np.asarray(b))
    return a == b


def formats(folder: Path):
    """(name, the whole file written by the project's writer, its loader)."""
    from servocell.calibration.board import save_hand_eye

    out = []
    for suffix in (".yaml", ".xml", ".toml", ".json"):
        p = folder / f"camera{suffix}"
        save_intrinsics(p, INTRINSICS)
        out.append((f"intrinsics {suffix}", p, load_intrinsics))
    p = folder / "camera_info.yaml"
    save_intrinsics(p, INTRINSICS, fmt="ros", camera_name="bench")
    out.append(("intrinsics ROS .yaml", p, load_intrinsics))
    p = folder / "hand_eye.toml"
    save_hand_eye(p, T_FLANGE_CAMERA, "tsai", "bench")
    out.append(("hand-eye .toml", p, load_hand_eye))
    p = folder / "laser_line.toml"
    save_laser_line(p, _laser_fit(), 40, "bench")
    out.append(("laser line .toml", p, load_laser_line))
    return out


def cut_outcomes(path: Path, load) -> Counter:
    """Counter of 'identical', 'refused', 'wrong', 'raw <Exception>' over every prefix of ``path``."""
    whole = path.read_bytes()
    reference = load(path)
    cut = path.with_name("cut" + path.suffix)
    seen: Counter = Counter()
    for n in range(len(whole)):
        cut.write_bytes(whole[:n])
        try:
            got = load(cut)
        except PROJECT_ERRORS:
            seen["refused"] += 1
        except Exception as exc:  # noqa: BLE001  (what the study counts)
            seen[f"raw {type(exc).__name__}"] += 1
        else:
            seen["identical" if _same(got, reference) else "wrong"] += 1
    return seen


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        for name, path, load in formats(Path(tmp)):
            c = cut_outcomes(path, load)
            rest = ", ".join(f"{k} {v}" for k, v in sorted(c.items()) if k.startswith("raw"))
            print(f"{name:20s} {sum(c.values()):5d} cuts: refused {c['refused']:4d}, identical {c['identical']:3d}, "
                  f"WRONG {c['wrong']:3d}{', ' + rest if rest else ''}")


if __name__ == "__main__":
    main()
