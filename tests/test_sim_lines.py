"""Closed loop from lines on rendered images (cell/loops/lines.py) and the `servocell sim lines` CLI:
short runs (small displacements), not timed."""

from __future__ import annotations

import json

import numpy as np
import pytest

from servocell.cell.loops.lines import LinesRunConfig, run_lines


@pytest.mark.parametrize("activation", ["simultaneous", "sequential"])
def test_short_rendered_run_converges_with_depth(activation):
    res = run_lines(LinesRunConfig(scenario="lines_laser_generic", start_translation=(-0.01, 0.01, -0.04),
                                   start_rotation_deg=(2.0, 1.0, 5.0), activation=activation, max_iterations=700,
                                   move_away_frames=30, teach_frames=3))
    s = res.summary
    assert s["converged"], s
    assert s["all_visible"]
    assert abs(s["final_laser_error_px"]) < 0.5
    assert s["final_orientation_error_deg"] < 0.3 and s["final_image_line_error"] < 3e-3
    assert s["final_translation_error_m"] < 6e-3 and s["final_rotation_error_deg"] < 0.2
    ph = list(res.history["phase"])
    assert "depth" in ph  # depth control came after the partial pose
    if activation == "sequential":
        i_t = ph.index("translation")
        assert i_t > 0 and np.all(res.history["twist"][: i_t, :3] == 0)  # rotation alone first
    # Theorem 1 on the measured features: L_u decreases (up to tracking noise)
    Lu = res.history["lyapunov_u"]
    assert Lu[-1] < 0.01 * Lu[0] and np.all(np.diff(Lu[:90:15]) < 0)


def test_cli_writes_the_summary_without_laser(tmp_path):
    from servocell.cell.cli import main

    out = tmp_path / "l.json"
    png = tmp_path / "l.png"
    rc = main(["sim", "lines", "--scenario", "lines_pure_translation", "--start-translation", "0.01,0,0",
               "--no-laser", "--max-iterations", "20", "--quiet", "--json", str(out), "--plot", str(png)])
    assert rc in (0, 1)
    def no_nan(c):
        raise AssertionError(f"non-JSON constant {c} in the summary")

    s = json.loads(out.read_text(), parse_constant=no_nan)
    for key in ("converged", "iterations", "final_orientation_error_deg", "final_image_line_error",
                "final_laser_error_px", "final_translation_error_m", "final_rotation_error_deg", "all_visible"):
        assert key in s
    assert s["final_laser_error_px"] is None and s["iterations"] == 20 and png.stat().st_size > 10000


def test_cli_rejects_bad_arguments(tmp_path, capsys):
    from servocell.cell.cli import main

    with pytest.raises(SystemExit):
        main(["sim", "lines", "--start-translation", "1,2", "--json", str(tmp_path / "x.json")])
    rc = main(["sim", "lines", "--scenario", "no_such_scenario", "--json", str(tmp_path / "x.json")])
    assert rc == 2 and "servocell sim lines" in capsys.readouterr().err


def test_spot_lost_during_depth_control_stops_the_arm(monkeypatch):
    """At the goal the depth phase starts at once; the spot then disappears: the law stops (zero
    twist, a reason), the loop calls the arm's stop, nothing is NaN."""
    import servocell.cell.loops.lines as sl
    from servocell.tracking.laser_spot import LaserSpotDetector, SpotResult

    calls = {"n": 0}

    class Flaky(LaserSpotDetector):  # the loop's detector (teaching had its own: the spot was there)
        def detect(self, image):
            calls["n"] += 1
            return SpotResult(False, None, None, 0.0, 0.0, "no spot in the band")

    monkeypatch.setattr(sl, "LaserSpotDetector", Flaky)
    res = sl.run_lines(sl.LinesRunConfig(scenario="lines_laser_generic", start_translation=(0.0, 0.0, 0.0),
                                         start_rotation_deg=(0.0, 0.0, 0.0), teach_frames=3, move_away_frames=2,
                                         max_iterations=5))
    s = res.summary
    assert not s["converged"] and s["status"] == "stopped" and "laser spot" in s["reason"]
    assert np.all(res.history["twist"] == 0) and np.all(np.isfinite(res.history["twist"]))
    assert calls["n"] >= 1 and s["laser_k_px_per_m"] is not None  # k was measured, the spot lost in the loop


def test_a_scenario_carries_its_law_and_the_run_overrides_it():
    """lines_complex_motion's [lines_law] (the gains that keep it in view, docs/servo-lines.md) is
    what a run without flags uses; a run's own value wins; the other keys keep LineLawParams'."""
    from servocell.servo.params import LineLawParams

    kw = dict(scenario="lines_complex_motion", start_translation=(0.0, 0.0, 0.0), start_rotation_deg=(0.0, 0.0, 0.0),
              teach_frames=3, move_away_frames=2, max_iterations=3, use_laser=False)
    s = run_lines(LinesRunConfig(**kw)).summary
    assert (s["activation"], s["gains"]["mu_u"], s["gains"]["mu_h"], s["max_linear_speed"], s["ramp_s"]) == (
        "simultaneous", 0.25, 0.5, 0.25, 2.0)
    assert s["gains"]["mu_l"] == LineLawParams().mu_l
    s = run_lines(LinesRunConfig(**kw, mu_u=0.4, activation="sequential")).summary
    assert (s["activation"], s["gains"]["mu_u"], s["max_linear_speed"]) == ("sequential", 0.4, 0.25)
    s = run_lines(LinesRunConfig(**{**kw, "scenario": "lines_pure_rotation"})).summary  # no [lines_law]
    assert (s["activation"], s["gains"]["mu_u"], s["max_linear_speed"]) == (
        LineLawParams().activation, LineLawParams().mu_u, LineLawParams().max_linear_speed)


@pytest.mark.parametrize("table, words", [({"mu_u": -1.0}, "lines_law mu_u must be a finite number > 0"),
                                          ({"mu_x": 1.0}, "unknown key(s) mu_x"),
                                          ({"activation": "both"}, "activation must be one of"),
                                          ({"laser_k": 100.0}, "unknown key(s) laser_k")])
def test_a_bad_scenario_law_is_refused_by_name(table, words):
    from servocell.sim.scenario import ScenarioError, load_scenario

    with pytest.raises(ScenarioError) as exc:
        load_scenario("lines_complex_motion", {"lines_law": table})
    assert "lines_complex_motion.toml" in str(exc.value) and words in str(exc.value)


def test_cli_flags_override_the_scenario_law(tmp_path):
    from servocell.cell.cli import main

    out = tmp_path / "l.json"
    rc = main(["sim", "lines", "--scenario", "lines_complex_motion", "--start-translation", "0,0,0",
               "--start-rotation-deg", "0,0,0", "--no-laser", "--mu-u", "0.3", "--max-iterations", "2", "--quiet",
               "--json", str(out)])
    assert rc in (0, 1)
    s = json.loads(out.read_text())
    assert (s["gains"]["mu_u"], s["gains"]["mu_h"], s["activation"], s["laser"]) == (0.3, 0.5, "simultaneous", False)
