"""The fast simulated cell (deploy/sim-fast.toml, issue 18): its [sim] image_scale option (validated,
the scenario's camera scaled in both worlds of the plan), and the whole cell converging at 200 Hz.
Its speed is measured by bench/fast_cell.py, not here."""

from __future__ import annotations

import copy
import os
import time

import numpy as np
import pytest
from _util import run_summary
from servocell.cell.config import ConfigError, config_from_dict, load_config, shipped_config
from servocell.cell.devices import make_camera
from servocell.cell.runtime.plan import plan_cell
from servocell.cell.runtime.supervisor import Cell

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

FAST = tomllib.loads(shipped_config("sim-fast").read_text())
_PORT = [23000 + (os.getpid() * 53) % 7000]


def _port() -> int:
    _PORT[0] += 10
    return _PORT[0]


def _with_scale(v) -> dict:
    data = copy.deepcopy(FAST)
    data["sim"]["image_scale"] = v
    return data


def test_the_fast_cell_is_shipped_at_200_hz_and_320x240():
    cfg = load_config("sim-fast")
    assert cfg.runtime.camera_rate_hz == 200.0 and cfg.sim.image_scale == 0.5
    # the safety ages are a few frame periods, as deploy/sim.toml's at 30 Hz
    for age in (cfg.runtime.max_feature_age_s, cfg.runtime.max_data_age_s, cfg.runtime.twist_timeout_s):
        assert 4 <= age * cfg.runtime.camera_rate_hz <= 12


@pytest.mark.parametrize(
    "value, words",
    [
        (0.3, "1/n for a whole n"),
        (0.0, "greater than 0"),
        (2.0, "less than or equal to 1"),
        (1 / 9, "1/n for a whole n"),
        ("half", "valid number"),
    ],
)
def test_a_bad_image_scale_is_refused_naming_the_key(value, words):
    with pytest.raises(ConfigError) as e:
        config_from_dict(_with_scale(value), "fast.toml")
    assert "sim.image_scale" in str(e.value) and words in str(e.value), str(e.value)


def test_an_image_scale_that_leaves_part_of_a_pixel_is_refused_by_the_plan():
    cfg = config_from_dict(_with_scale(1 / 7), "fast.toml")  # 640 / 7 px
    with pytest.raises(
        ConfigError,
        match=r"fast.toml: sim.image_scale = 0.142857: the scenario's 640x480 image is "
        "not a whole number of pixels",
    ):
        plan_cell(cfg, base_port=_port())


def test_the_plan_scales_the_camera_of_both_worlds():
    """The taught marks (the plan's world) and the camera node's frames (its own world) are 320x240
    with the intrinsics halved; the servo core's K_hat follows."""
    plan = plan_cell(load_config("sim-fast"), base_port=_port())
    try:
        specs = {s.name: s for s in plan.specs}
        cam_spec = specs["camera_cam0"].camera_spec
        assert specs["camera_cam0"].rate_hz == 200.0
        assert cam_spec["overrides"]["camera"] == {
            "timestamps": "monotonic",
            "fx": 400.0,
            "fy": 400.0,
            "cx": 160.0,
            "cy": 120.0,
            "width": 320,
            "height": 240,
        }
        K_hat = np.array(specs["servo"].K_hat)
        assert np.allclose(K_hat, [[480.0, 0, 160.0], [0, 480.0, 120.0], [0, 0, 1]])  # focal 20 % off
        plan.prepare()  # the teach, on the plan's world
        desired = np.array(plan.specs[[s.name for s in plan.specs].index("tracker")].desired)
        assert len(desired) == 12 and desired[:, 0].max() < 320 and desired[:, 1].max() < 240
        cam = make_camera(cam_spec)  # what the camera node renders
        cam.start()
        try:
            f = cam.read()
            assert f.image.shape == (240, 320) and f.encoding == "mono8"
            assert cam.world.camera.renderer == "fast"
        finally:
            cam.close()
    finally:
        plan.close()


@pytest.mark.slow
@pytest.mark.skipif(
    os.environ.get("SERVOCELL_SLOW") != "1",
    reason="38-48 s on the loaded 2-core machine (process start-up and teach included), CI is near "
    "its limit: SERVOCELL_SLOW=1 runs it; bench/fast_cell.py checks the convergence too",
)
@pytest.mark.timeout(120)
def test_the_fast_cell_converges():
    """deploy/sim-fast.toml as `servocell run --config sim-fast` runs it (every node its own process)."""
    t0 = time.monotonic()
    with Cell(plan_cell(load_config("sim-fast"), base_port=_port())) as cell:
        rep = cell.run(duration_s=40.0, exit_on_convergence=True)
    assert rep["converged"], run_summary(rep)
    f = rep["final"]
    assert f["translation_error_m"] < 0.005 and f["rotation_error_deg"] < 0.5, f
    cam = rep["loops"]["camera_cam0"]
    assert cam["iterations"] > 200  # frames were rendered and published on the cell's own clock
    assert rep["latency"]["count"] > 100
    print(
        f"fast cell: converged in {rep['elapsed_s']:.1f} s of servoing, {time.monotonic() - t0:.1f} s in all; "
        f"camera {cam['rate_hz']:.0f} Hz; capture -> arm p50 {rep['latency']['p50_ms']:.1f} ms"
    )
