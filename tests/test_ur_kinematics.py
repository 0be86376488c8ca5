"""Pure parts of drivers.ur: workspace braking, ramp (the frame maths is servo.geometry's: test_geometry.py)."""

from __future__ import annotations

import numpy as np
import pytest

from servocell.drivers.ur import limit_workspace, ramp

pytestmark = pytest.mark.timeout(30)


def test_limit_workspace_brakes_towards_walls_and_allows_inward():
    lo, hi = np.array([-1.0, -1.0, 0.0]), np.array([1.0, 1.0, 1.0])
    tw = np.array([0.5, -0.5, 0.2, 0.1, 0.2, 0.3])
    out = limit_workspace(tw, np.array([0.999, -0.5, 0.5]), lo, hi, 1.0)
    assert out[0] == pytest.approx(np.sqrt(2 * 1.0 * 0.001))
    assert out[1] == -0.5 and out[2] == 0.2 and np.all(out[3:] == tw[3:])
    out = limit_workspace(tw, np.array([1.2, -1.1, -0.1]), lo, hi, 1.0)  # outside on three faces
    assert out[0] == 0.0 and out[1] == 0.0 and out[2] == 0.2  # z is moving back in
    out = limit_workspace(-tw, np.array([1.2, -1.1, -0.1]), lo, hi, 1.0)
    assert out[0] == -0.5 and out[1] == 0.5 and out[2] == 0.0


def test_ramp_limits_each_step():
    prev = np.zeros(6)
    out = ramp(prev, np.array([1.0, 0, 0, 0, 0, 2.0]), 0.01, 0.05)
    assert np.allclose(out, [0.01, 0, 0, 0, 0, 0.05])
    assert np.allclose(ramp(out, out, 0.01, 0.05), out)
