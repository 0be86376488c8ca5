"""2 1/2 D servoing closed-loop on rendered images (short runs; not timed)."""

import json

import numpy as np
import pytest

from servocell.cell.cli import main
from servocell.cell.loops.points import PointsRunConfig, run_points


def test_pure_translation_converges_on_rendered_images():
    res = run_points(PointsRunConfig(scenario="pure_translation", feature_noise_px=0.1, max_iterations=600, seed=1))
    s = res.summary
    assert s["converged"], s
    assert s["final_feature_error_px"] < 0.5
    assert s["all_visible"] and s["min_border_distance_px"] > 0
    assert s["final_translation_error_m"] < 0.005 and s["final_rotation_error_deg"] < 0.5
    tw = res.history["twist"]
    assert np.all(np.isfinite(tw))
    assert np.all(np.linalg.norm(tw[:, :3], axis=1) <= 0.1 + 1e-9)  # the saturation held
    # the reference point moves on a straight line in the image (the 2 1/2 D property), up to noise
    ref = int(res.history["reference"][0])
    traj = res.history["truth_px"][:, ref]
    d = traj[-1] - traj[0]
    normal = np.array([-d[1], d[0]]) / np.linalg.norm(d)
    assert np.abs((traj - traj[0]) @ normal).max() < 0.05 * np.linalg.norm(d) + 1.0


@pytest.mark.parametrize("scenario", ["pure_rotation", "large_displacement", "planar", "generic_displacement"])
def test_paper_scenarios_converge_on_rendered_images(scenario):
    """bench/servo_points.py's conditions (0.2 px, coarse calibration) with the law's defaults: the
    loop converges and ends near the goal. The pose bounds caught a refinement that stalled on the
    planar object 12 deg / 13 cm off at 1.7 px (docs/servo-points.md); within 0.5 px the image leaves
    the pose a few mm / tenths of a degree along the rotation / translation ambiguity (the planar
    object ends 5 mm / 0.46 deg off)."""
    s = run_points(PointsRunConfig(scenario=scenario, feature_noise_px=0.2, seed=1, max_iterations=1500)).summary
    assert s["converged"], s
    assert s["final_feature_error_px"] < 0.5 and s["all_visible"]
    assert s["final_translation_error_m"] < 0.008 and s["final_rotation_error_deg"] < 0.8, s


def test_losing_marks_stops_the_arm_with_a_reason():
    cfg = PointsRunConfig(scenario="generic_displacement", feature_noise_px=0.1, max_iterations=140,
                          occlude_from_frame=60, occluded_marks=(0, 1, 2, 3, 4))
    res = run_points(cfg)
    s, h = res.summary, res.history
    assert not s["converged"] and s["status"] == "stopped"
    assert "only 7 marks seen, need 8" in s["reason"]
    assert any("law stopped" in e for e in s["events"])
    tw = h["twist"]
    assert np.linalg.norm(tw[40:59], axis=1).min() > 0.01  # it was moving
    assert np.all(tw[61:] == 0.0)  # then the command is zero, and the arm decelerates
    assert np.all(np.array(h["status"][61:]) == "stopped")


def test_cli_writes_the_summary_and_plots(tmp_path):
    out = tmp_path / "run.json"
    png = tmp_path / "run.png"
    code = main(["sim", "points", "--scenario", "pure_translation", "--feature-noise", "0.1", "--max-iterations", "40",
                 "--json", str(out), "--plot", str(png), "--quiet"])
    s = json.loads(out.read_text())
    assert code == 1 and s["converged"] is False and s["iterations"] == 40  # not enough frames: says so
    for key in ("converged", "iterations", "final_feature_error_px", "final_translation_error_m",
                "final_rotation_error_deg", "min_border_distance_px", "all_visible"):
        assert key in s
    assert png.stat().st_size > 10_000


def test_cli_rejects_bad_arguments(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["sim", "points", "--start-translation", "1,2", "--json", str(tmp_path / "x.json")])
    assert "three comma-separated numbers" in capsys.readouterr().err
    assert main(["sim", "points", "--scenario", "no_such_scenario", "--json", str(tmp_path / "x.json")]) == 2
    assert "no_such_scenario" in capsys.readouterr().err
