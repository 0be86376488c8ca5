"""Files that cannot be half-written (drivers.files) and loaders that refuse a cut file."""

import importlib.util
import os
import stat
from pathlib import Path

import numpy as np
import pytest

from servocell.calibration.errors import CalibrationRefused
from servocell.calibration.laser_line import load_laser_line
from servocell.cell.config import ConfigError, load_hand_eye
from servocell.drivers import files
from servocell.drivers.camera_calibration import CalibrationError, load_intrinsics
from servocell.drivers.files import replacing, write_atomic


def _bench():
    path = Path(__file__).parents[1] / "bench" / "file_cuts.py"
    spec = importlib.util.spec_from_file_location("file_cuts", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


FILE_CUTS = _bench()


def test_write_atomic_replaces_whole_and_fsyncs_file_then_directory(tmp_path, monkeypatch):
    target = tmp_path / "sub" / "a.toml"
    synced = []
    real_fsync = os.fsync
    monkeypatch.setattr(files.os, "fsync", lambda fd: (synced.append(stat.S_ISDIR(os.fstat(fd).st_mode)),
                                                       real_fsync(fd)))
    write_atomic(target, "x = 1\n")
    assert target.read_text() == "x = 1\n"
    assert synced == [False, True]  # the file's content, then the directory's entry
    assert stat.S_IMODE(target.stat().st_mode) == 0o644
    assert sorted(p.name for p in target.parent.iterdir()) == ["a.toml"]  # no temporary file left


def test_write_atomic_keeps_the_mode_of_the_file_it_replaces(tmp_path):
    target = tmp_path / "a.json"
    target.write_text("{}")
    os.chmod(target, 0o600)
    write_atomic(target, b"[1]")
    assert target.read_bytes() == b"[1]"
    assert stat.S_IMODE(target.stat().st_mode) == 0o600


def test_a_writer_failing_half_way_leaves_the_old_file(tmp_path):
    target = tmp_path / "camera.yaml"
    target.write_text("old\n")
    with pytest.raises(RuntimeError):
        with replacing(target) as tmp:
            assert tmp.parent == tmp_path and tmp.suffix == ".yaml"  # same file system, same format
            tmp.write_text("new, half")
            raise RuntimeError("killed")
    assert target.read_text() == "old\n"
    assert [p.name for p in tmp_path.iterdir()] == ["camera.yaml"]


def test_every_calibration_writer_goes_through_the_atomic_rename(tmp_path, monkeypatch):
    renamed = []
    real_replace = os.replace
    monkeypatch.setattr(files.os, "replace", lambda a, b: (renamed.append(Path(b).name), real_replace(a, b)))
    FILE_CUTS.formats(tmp_path)
    assert renamed == ["camera.yaml", "camera.xml", "camera.toml", "camera.json", "camera_info.yaml",
                       "hand_eye.toml", "laser_line.toml"]


@pytest.mark.parametrize("index", range(7))
def test_a_file_cut_at_any_byte_is_refused_or_loads_identically(tmp_path, index):
    name, path, load = FILE_CUTS.formats(tmp_path)[index]
    seen = FILE_CUTS.cut_outcomes(path, load)
    assert set(seen) <= {"refused", "identical"}, f"{name}: {dict(seen)}"
    assert seen["identical"] >= 1 and seen["refused"] >= 100  # the full content minus its last newline loads


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


K_YAML = ("%YAML:1.0\n---\nimage_width: 640\nimage_height: 480\ncamera_matrix: !!opencv-matrix\n"
          "   rows: 3\n   cols: 3\n   dt: d\n   data: [ 600., 0., 320., 0., 600., 240., 0., 0., 1. ]\n")


@pytest.mark.parametrize("name, text, words", [
    ("no_dist.yaml", K_YAML, "distortion_coefficients"),
    ("short_data.yaml", K_YAML + "distortion_coefficients: !!opencv-matrix\n   rows: 1\n   cols: 5\n   dt: d\n"
     "   data: [ 0.1, 0.2 ]\n", "distortion_coefficients"),
    ("nan_dist.yaml", K_YAML + "distortion_coefficients: [ .nan, 0., 0., 0., 0. ]\n", "not finite"),
    ("text_dist.yaml", K_YAML + "distortion_coefficients: [ a, 0., 0., 0., 0. ]\n", "number"),
    ("square_dist.yaml", K_YAML + "distortion_coefficients: !!opencv-matrix\n   rows: 2\n   cols: 2\n   dt: d\n"
     "   data: [ 0., 0., 0., 0. ]\n", "1xN"),
    ("ros_no_rows.yaml", "image_width: 640\nimage_height: 480\ncamera_matrix:\n  cols: 3\n"
     "  data: [600, 0, 320, 0, 600, 240, 0, 0, 1]\ndistortion_coefficients:\n  rows: 1\n  cols: 5\n"
     "  data: [0, 0, 0, 0, 0]\n", "rows"),
    ("no_dist.toml", "fx = 600.0\nfy = 600.0\ncx = 320.0\ncy = 240.0\nwidth = 640\nheight = 480\n", "distortion"),
    ("nan_dist.toml", "fx = 600.0\nfy = 600.0\ncx = 320.0\ncy = 240.0\nwidth = 640\nheight = 480\n"
     "distortion = [nan, 0.0, 0.0, 0.0]\n", "not finite"),
])
def test_intrinsics_loaders_require_every_key_finite_and_shaped(tmp_path, name, text, words):
    with pytest.raises(CalibrationError, match=words) as e:
        load_intrinsics(_write(tmp_path, name, text))
    assert name in str(e.value)


@pytest.mark.parametrize("text", [
    "[hand_eye]\ntranslation = [0.0, 0.0, 0.1]\n",
    "[hand_eye]\ntranslation = [0.0, 0.0, 0.1]\nrotation_deg = [0.0, 0.0]\n",
    '[hand_eye]\ntranslation = [0.0, "0.0", 0.1]\nrotation_deg = [0.0, 0.0, 0.0]\n',
    "[hand_eye]\ntranslation = [0.0, true, 0.1]\nrotation_deg = [0.0, 0.0, 0.0]\n",
    "[hand_eye]\ntranslation = [0.0, nan, 0.1]\nrotation_deg = [0.0, 0.0, 0.0]\n",
])
def test_hand_eye_loader_requires_three_finite_numbers_each(tmp_path, text):
    with pytest.raises(ConfigError, match="he.toml"):
        load_hand_eye(_write(tmp_path, "he.toml", text))


@pytest.mark.parametrize("text", [
    "[laser_line]\nline = [0.6, 0.8, -3.0]\norigin_px = [1.0, 2.0]\n",
    "[laser_line]\nline = [0.6, 0.8, -3.0]\norigin_px = [1.0, 2.0]\ndirection = [-0.8, inf]\n",
    '[laser_line]\nline = [0.6, 0.8, "-3.0"]\norigin_px = [1.0, 2.0]\ndirection = [-0.8, 0.6]\n',
    "[laser_line]\nline = [0.6, 0.8]\norigin_px = [1.0, 2.0]\ndirection = [-0.8, 0.6]\n",
])
def test_laser_line_loader_requires_its_keys_finite(tmp_path, text):
    with pytest.raises(CalibrationRefused, match="ll.toml"):
        load_laser_line(_write(tmp_path, "ll.toml", text))


def test_a_zero_distortion_written_out_loads(tmp_path):
    p = _write(tmp_path, "k.toml", "fx = 600.0\nfy = 600.0\ncx = 320.0\ncy = 240.0\nwidth = 640\nheight = 480\n"
               "distortion = [0, 0, 0, 0, 0]\n")
    k = load_intrinsics(p)
    assert not k.has_distortion and np.allclose(k.K[0], [600, 0, 320])


def test_a_killed_runs_private_directory_is_removed_by_the_next_run(tmp_path):
    import os
    import subprocess
    import sys

    from servocell.drivers.files import run_directory

    # a run killed before its clean-up: its directory carries its (now dead) pid
    child = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead = tmp_path / f"servocell-laser-{int(child.stdout)}-abcd"
    dead.mkdir()
    (dead / "laser").write_text("a stale pty link")
    mine = tmp_path / f"servocell-laser-{os.getpid()}-mine"  # a live process's: kept
    mine.mkdir()
    other = tmp_path / "servocell-laser-notapid"  # not ours to judge: kept
    other.mkdir()
    new = run_directory("servocell-laser-", str(tmp_path))
    assert new.is_dir() and (new.stat().st_mode & 0o777) == 0o700
    assert not dead.exists() and mine.exists() and other.exists()


def test_the_laser_firmware_emulator_leaves_nothing_in_the_temporary_folder():
    from servocell.sim.laser_firmware import LaserFirmwareEmulator

    fw = LaserFirmwareEmulator()
    d = os.path.dirname(fw.link)
    assert os.path.basename(d).startswith(f"servocell-laser-{os.getpid()}-")
    fw.stop()
    assert not os.path.exists(d)
