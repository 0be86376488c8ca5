"""bench/servo_clouds.py (issue 16): the draws keep every mark in view and are seeded, a small cloud
start converges (true feature error under 0.5 px held 2 s), the script writes its JSON and summary."""

import importlib.util
import json
from pathlib import Path

import numpy as np


def _bench():
    path = Path(__file__).parents[1] / "bench" / "servo_clouds.py"
    spec = importlib.util.spec_from_file_location("servo_clouds", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


BENCH = _bench()


def test_draws_are_seeded_and_keep_every_mark_in_view(tmp_path):
    def draws(seed):
        rng = np.random.default_rng(seed)
        return [BENCH.draw_feasible(rng, large, tmp_path) for large in (False, True, False)]

    a, b = draws(7), draws(7)
    assert [x[0] for x in a] == [x[0] for x in b]  # same seed, same clouds and starts
    for case, infeasible, scen in a:
        assert 8 <= case["n"] <= 30 and 0.1 <= case["size"] <= 0.4
        t_max, r_max = (0.15, 30.0) if case["large"] else (0.06, 12.0)
        assert np.all(np.abs(case["t"]) <= t_max) and np.all(np.abs(case["r"]) <= r_max)
        if scen is not None:
            assert BENCH.out_of_view(scen) == []
        for d in infeasible:  # each rejected start names a mark out of view (or a cloud that did not fit)
            assert "mark" in d["why"]


def test_a_small_start_on_a_cloud_converges_and_holds(tmp_path):
    """The bench's criterion on a bench cloud (the run shortened: 10 teach frames, a short move away)."""
    from servocell.cell.loops.points import PointsRunConfig, run_points

    case = {"n": 14, "size": 0.22, "seed": 11, "t": [0.004, -0.003, 0.005], "r": [0.4, 0.5, -0.8], "large": False}
    scen = BENCH.write_case(case, tmp_path)
    assert BENCH.out_of_view(scen) == []
    s = run_points(PointsRunConfig(scenario=str(scen), feature_noise_px=0.2, max_iterations=600, seed=1,
                                   teach_frames=10, move_away_frames=20, hold_true_px=BENCH.THRESHOLD_PX,
                                   hold_true_s=BENCH.HOLD_S)).summary
    assert s["true_error_held"] or s["converged"], s
    assert s["final_feature_error_px"] < BENCH.THRESHOLD_PX and s["reason"] == ""
    assert s["final_translation_error_m"] < 0.01 and s["final_rotation_error_deg"] < 1.0


def test_the_script_prints_and_writes_every_case(tmp_path, capsys):
    out = tmp_path / "c.json"
    assert BENCH.main(["--clouds", "1", "--max-iterations", "10", "--seed", "3", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "cloud   0" in text and "feasible starts" in text and "infeasible starts" in text
    cases = json.loads(out.read_text())["cases"]
    assert len(cases) == 1 and {"n", "size", "t", "r", "feasible", "infeasible_starts"} <= set(cases[0])
    if cases[0]["feasible"] and "error" not in cases[0]:
        assert not cases[0]["converged"] and cases[0]["iterations"] == 10  # 10 frames: too few to converge
