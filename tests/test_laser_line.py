"""calibration.laser_line: the laser's epipolar line, end to end in simulation against the ray's
projection, and the fitter's refusals on degenerate data."""

import numpy as np
import pytest

from servocell.calibration.errors import CalibrationRefused

from servocell.calibration.laser_line import (LaserLine, check_laser_line, collect_spots, default_plan, fit_laser_line, load_laser_line, save_laser_line)
from servocell.cell.cli import main
from servocell.sim.scenario import build_world


def _max_gap_over_image(fitted: LaserLine, true_line, width=640, height=480) -> float:
    """Largest distance from the fitted line of the true line's points inside the image."""
    a, b, c = np.asarray(true_line, float) / np.hypot(true_line[0], true_line[1])
    # points of the true line across the image
    if abs(b) > abs(a):
        u = np.linspace(0, width - 1, 200)
        v = -(a * u + c) / b
    else:
        v = np.linspace(0, height - 1, 200)
        u = -(b * v + c) / a
    inside = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    return float(np.abs(fitted.distance(np.stack([u[inside], v[inside]], 1))).max())


def test_calibration_in_simulation_is_within_0_3_px_of_the_ray_image(tmp_path):
    w = build_world("lines_laser_generic")
    true = w.truth().laser.epipolar_line
    spots, retreat = collect_spots(w.arm, w.camera, w.laser, default_plan(), spot_noise_px=0.2,
                                   rng=np.random.default_rng(3))
    assert not w.laser.is_on  # switched off at the end
    fit = fit_laser_line(spots, retreat)
    assert _max_gap_over_image(fit.laser_line, true) < 0.3
    assert fit.rms_px == pytest.approx(0.2, abs=0.05)
    # s grows with the depth of the spot: retreating -> s increases
    s = fit.laser_line.s(spots)
    ok = np.isfinite(s)
    assert np.corrcoef(s[ok], retreat[ok])[0, 1] > 0.9
    path = save_laser_line(tmp_path / "laser.toml", fit, int(ok.sum()))
    back = load_laser_line(path)
    assert np.allclose(back.line, fit.laser_line.line, atol=1e-6)
    res = check_laser_line(back, spots)
    assert res["ok"] and res["rms_px"] < 0.3


def test_fitter_refuses_degenerate_data():
    rng = np.random.default_rng(0)
    with pytest.raises(CalibrationRefused, match="only 3 spots"):
        fit_laser_line(rng.normal(size=(3, 2)))
    with pytest.raises(CalibrationRefused, match="cover"):
        fit_laser_line(np.stack([np.linspace(100, 110, 50), np.full(50, 200.0)], 1))  # 10 px only
    t = np.linspace(0, 100, 60)
    line_pts = np.stack([100 + t, 200 + 0.5 * t], 1) + rng.normal(0, 0.1, (60, 2))
    scatter = rng.uniform(0, 400, (60, 2))
    with pytest.raises(CalibrationRefused, match="inliers"):
        fit_laser_line(np.vstack([line_pts, scatter]))
    with pytest.raises(CalibrationRefused, match="residual"):
        fit_laser_line(np.stack([100 + t, 200 + 0.5 * t], 1) + rng.normal(0, 2.0, (60, 2)))
    # outliers are rejected, not fitted
    spots = np.vstack([line_pts, [[300.0, 100.0], [50.0, 50.0]]])
    fit = fit_laser_line(spots)
    assert fit.inliers.sum() == 60 and not fit.inliers[-2:].any()


def test_load_refuses_bad_files(tmp_path):
    with pytest.raises(CalibrationRefused, match="no such"):
        load_laser_line(tmp_path / "x.toml")
    p = tmp_path / "bad.toml"
    p.write_text("[laser_line]\nline = [1, 1, 0]\norigin_px = [0, 0]\ndirection = [1, 0]\n")
    with pytest.raises(CalibrationRefused, match="a\\^2 \\+ b\\^2 = 1"):
        load_laser_line(p)


def test_cli_calibrates_and_checks(tmp_path, capsys):
    out = tmp_path / "ll.toml"
    assert main(["calibrate", "laser-line", "--scenario", "lines_laser_generic", "--out", str(out),
                 "--speed", "0.15", "--spot-noise", "0.2", "--plot", str(tmp_path / "ll.png")]) == 0
    assert out.exists() and (tmp_path / "ll.png").stat().st_size > 5000
    assert main(["calibrate", "laser-line", "--scenario", "lines_laser_generic", "--check", str(out),
                 "--speed", "0.15"]) == 0
    assert "OK" in capsys.readouterr().out
    assert main(["calibrate", "laser-line", "--scenario", "pure_rotation", "--out", str(out)]) == 2  # no laser
