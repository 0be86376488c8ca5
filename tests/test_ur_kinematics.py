"""Pure parts of drivers.ur: camera -> base twist conversion, workspace braking, ramp, rotation vectors."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from servocell.drivers.ur import _R_to_rotvec, _rotvec_to_R, camera_twist_to_base, limit_workspace, pose_to_T, ramp
from servocell.servo.geometry import invert_T, make_T, skew, thetau_from_rotation, twist_adjoint

pytestmark = pytest.mark.timeout(30)


def _expm_se3_body(T: np.ndarray, twist: np.ndarray, dt: float) -> np.ndarray:
    """T exp(dt [twist]^): the frame moved by a body twist (v, w) given in its own axes."""
    v, w = twist[:3] * dt, twist[3:] * dt
    th = np.linalg.norm(w)
    R = Rotation.from_rotvec(w).as_matrix()
    if th < 1e-12:
        V = np.eye(3)
    else:
        K = skew(w / th)
        V = np.eye(3) + (1 - np.cos(th)) / th * K + (th - np.sin(th)) / th * K @ K
    return T @ make_T(R, V @ v)


@pytest.mark.parametrize("seed", range(5))
def test_camera_twist_to_base_matches_finite_differences(seed):
    rng = np.random.default_rng(seed)
    T_base_tcp = make_T(Rotation.random(random_state=seed).as_matrix(), rng.uniform(-0.5, 0.5, 3))
    T_tcp_cam = make_T(Rotation.random(random_state=seed + 100).as_matrix(), rng.uniform(-0.1, 0.1, 3))
    twist_c = rng.normal(size=6) * np.array([0.1, 0.1, 0.1, 0.5, 0.5, 0.5])
    dt = 1e-6
    # the camera moves with the body twist; the TCP follows rigidly
    T_base_cam = T_base_tcp @ T_tcp_cam
    T_base_tcp_dt = _expm_se3_body(T_base_cam, twist_c, dt) @ invert_T(T_tcp_cam)
    v_fd = (T_base_tcp_dt[:3, 3] - T_base_tcp[:3, 3]) / dt
    w_fd = thetau_from_rotation(T_base_tcp_dt[:3, :3] @ T_base_tcp[:3, :3].T) / dt
    tw = camera_twist_to_base(twist_c, T_base_tcp, T_tcp_cam)
    assert np.allclose(tw[:3], v_fd, atol=1e-6)
    assert np.allclose(tw[3:], w_fd, atol=1e-6)
    # the same as rotating the adjoint-mapped twist to base axes
    Rb = np.kron(np.eye(2), T_base_tcp[:3, :3])
    assert np.allclose(tw, Rb @ twist_adjoint(T_tcp_cam) @ twist_c)


def test_pure_rotation_of_an_offset_camera_moves_the_tcp():
    # camera 0.1 m along the TCP z axis, spinning about its own x axis: the TCP swings around it
    T_tcp_cam = make_T(np.eye(3), [0, 0, 0.1])
    tw = camera_twist_to_base([0, 0, 0, 1.0, 0, 0], np.eye(4), T_tcp_cam)
    assert np.allclose(tw, [0, 0.1, 0, 1.0, 0, 0])  # v_tcp = t_tc x w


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


def test_rotvec_roundtrip_including_near_pi():
    for r in ([0, 0, 0], [1e-9, 0, 0], [0.3, -0.2, 0.1], [0, np.pi, 0], [0.0, 3.14159, 0.0],
              np.array([1, 1, 0]) / np.sqrt(2) * (np.pi - 1e-10)):
        R = Rotation.from_rotvec(r).as_matrix()
        assert np.allclose(_rotvec_to_R(_R_to_rotvec(R)), R, atol=1e-12)
        assert np.allclose(_rotvec_to_R(np.asarray(r, float)), R, atol=1e-12)
    T = pose_to_T([0.1, 0.2, 0.3, 0, 0, np.pi / 2])
    assert np.allclose(T[:3, 3], [0.1, 0.2, 0.3]) and np.allclose(T[:3, :3] @ [1, 0, 0], [0, 1, 0])
