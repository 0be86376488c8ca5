"""servo.geometry: rotations, SE(3), projection."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from servocell.servo import geometry as g

vec3 = st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3).map(np.array)


@given(vec3)
@settings(max_examples=100, deadline=None)
def test_thetau_round_trip(tu):
    # theta in [0, pi): the representation is unique
    theta = np.linalg.norm(tu)
    R = g.rotation_from_thetau(tu)
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(R), 1.0)
    back = g.thetau_from_rotation(R)
    if theta < np.pi - 1e-6:
        assert np.allclose(back, tu, atol=1e-9)
    assert np.isclose(g.rotation_angle(R), min(theta, 2 * np.pi - theta) if theta <= np.pi else np.linalg.norm(back), atol=1e-9)


@given(vec3, vec3)
@settings(max_examples=50, deadline=None)
def test_skew_is_cross_product(a, b):
    assert np.allclose(g.skew(a) @ b, np.cross(a, b))
    assert np.allclose(g.unskew(g.skew(a)), a)


def test_invert_T_and_relative_pose():
    rng = np.random.default_rng(0)
    for _ in range(20):
        T = g.T_from_thetau(rng.normal(size=3), rng.normal(size=3))
        assert np.allclose(g.invert_T(T) @ T, np.eye(4), atol=1e-12)
        T_w_c, T_w_d = g.T_from_thetau(rng.normal(size=3), rng.normal(size=3)), g.T_from_thetau(rng.normal(size=3), rng.normal(size=3))
        R, t = g.relative_pose(T_w_c, T_w_d)
        X_d = rng.normal(size=(5, 3))
        X_w = g.transform_points(T_w_d, X_d)
        X_c = g.transform_points(g.invert_T(T_w_c), X_w)
        assert np.allclose(X_c, X_d @ R.T + t)  # X = R X* + t


def _moved_by_body_twist(T: np.ndarray, twist: np.ndarray, dt: float) -> np.ndarray:
    """T exp(dt [twist]^): the frame moved by a twist (v, w) given in its own axes (exact SE(3)
    exponential, with scipy for the rotation: independent of the code under test)."""
    v, w = twist[:3] * dt, twist[3:] * dt
    th = np.linalg.norm(w)
    K = g.skew(w / th)
    V = np.eye(3) + (1 - np.cos(th)) / th * K + (th - np.sin(th)) / th * K @ K
    return T @ g.make_T(Rotation.from_rotvec(w).as_matrix(), V @ v)


@pytest.mark.parametrize("seed", range(6))
def test_camera_twist_to_base_matches_finite_differences(seed):
    """The camera moves with its twist; the TCP follows rigidly: its finite-difference velocity and
    angular velocity in base axes are what speedL must be given."""
    rng = np.random.default_rng(seed)
    T_base_tcp = g.make_T(Rotation.random(random_state=seed).as_matrix(), rng.uniform(-0.5, 0.5, 3))
    T_tcp_cam = g.make_T(Rotation.random(random_state=seed + 100).as_matrix(), rng.uniform(-0.2, 0.2, 3))
    twist_c = rng.normal(size=6) * np.array([0.1, 0.1, 0.1, 0.5, 0.5, 0.5])
    dt = 1e-6
    T_base_tcp_dt = _moved_by_body_twist(T_base_tcp @ T_tcp_cam, twist_c, dt) @ g.invert_T(T_tcp_cam)
    v_fd = (T_base_tcp_dt[:3, 3] - T_base_tcp[:3, 3]) / dt
    w_fd = Rotation.from_matrix(T_base_tcp_dt[:3, :3] @ T_base_tcp[:3, :3].T).as_rotvec() / dt
    tw = g.camera_twist_to_base(twist_c, T_base_tcp, T_tcp_cam)
    assert np.allclose(tw[:3], v_fd, atol=1e-6)
    assert np.allclose(tw[3:], w_fd, atol=1e-6)


def test_camera_twist_to_base_of_an_offset_camera_spinning():
    # camera 0.1 m along the TCP z axis, spinning about its own x axis: the TCP swings around it
    tw = g.camera_twist_to_base([0, 0, 0, 1.0, 0, 0], np.eye(4), g.make_T(np.eye(3), [0, 0, 0.1]))
    assert np.allclose(tw, [0, 0.1, 0, 1.0, 0, 0])  # v_tcp = t_tc x w
    # identity mounting: the TCP twist in TCP axes rotated to base axes
    T_base_tcp = g.T_from_thetau([0.3, 0.0, 0.2], [0.0, 0.0, np.pi / 2])
    assert np.allclose(g.camera_twist_to_base([1.0, 0, 0, 0, 0, 2.0], T_base_tcp, np.eye(4)), [0, 1.0, 0, 0, 0, 2.0])


NEAR_PI = [[0, np.pi, 0], [0.0, 3.14159, 0.0], np.array([1, 1, 0]) / np.sqrt(2) * (np.pi - 1e-10),
           np.array([1, -2, 3]) / np.sqrt(14) * (np.pi - 1e-4), [np.pi - 1e-7, 0, 0], [0, 0, 2.0], [0, 0, 2.0 + 1e-9]]
NEAR_ZERO = [[0, 0, 0], [1e-9, 0, 0], [1e-7, -2e-7, 3e-8], [0, 0, 1e-6], [0.3, -0.2, 0.1]]


@pytest.mark.parametrize("r", NEAR_ZERO + NEAR_PI)
def test_rotation_vector_conversions_match_scipy(r):
    r = np.asarray(r, float)
    R_ref = Rotation.from_rotvec(r).as_matrix()
    assert np.allclose(g.rotation_from_thetau(r), R_ref, atol=1e-14)
    back = g.thetau_from_rotation(R_ref)
    assert np.allclose(g.rotation_from_thetau(back), R_ref, atol=1e-12)
    assert np.linalg.norm(back) <= np.pi + 1e-12
    ref = Rotation.from_matrix(R_ref).as_rotvec()
    # at exactly pi, u and -u are the same rotation; else the vector is unique
    assert np.allclose(back, ref, atol=1e-9) or (np.isclose(np.linalg.norm(ref), np.pi) and np.allclose(back, -ref, atol=1e-9))


@given(st.lists(st.floats(-1.0, 1.0), min_size=4, max_size=4))
@settings(max_examples=200, deadline=None)
def test_thetau_from_rotation_matches_scipy_for_any_rotation(q):
    q = np.asarray(q)
    if np.linalg.norm(q) < 1e-3:
        return
    R = Rotation.from_quat(q).as_matrix()
    back = g.thetau_from_rotation(R)
    assert np.allclose(g.rotation_from_thetau(back), R, atol=1e-9)
    ref = Rotation.from_matrix(R).as_rotvec()
    if np.linalg.norm(ref) < np.pi - 1e-6:
        assert np.allclose(back, ref, atol=1e-8)


def test_ur_pose_round_trip_and_bad_input():
    T = g.T_from_ur_pose([0.1, 0.2, 0.3, 0, 0, np.pi / 2])
    assert np.allclose(T[:3, 3], [0.1, 0.2, 0.3]) and np.allclose(T[:3, :3] @ [1, 0, 0], [0, 1, 0])
    pose = np.array([0.4, 0.0, 0.4, 0.0, 3.14159, 0.0])  # the emulator's start pose, near pi
    assert np.allclose(g.ur_pose_from_T(g.T_from_ur_pose(pose)), pose, atol=1e-12)
    assert np.allclose(g.T_from_ur_pose(pose)[:3, :3], Rotation.from_rotvec(pose[3:]).as_matrix(), atol=1e-14)
    with pytest.raises(ValueError, match="6 numbers"):
        g.T_from_ur_pose([0.1, 0.2, 0.3])
    with pytest.raises(ValueError, match="4x4"):
        g.ur_pose_from_T(np.eye(3))


def test_project_and_normalise_are_inverse():
    K = g.intrinsics_matrix(800, 780, 320, 240)
    X = np.array([[0.1, -0.05, 1.0], [-0.2, 0.3, 2.0]])
    p = g.project(X, K)
    m = g.normalise(p, K)
    assert np.allclose(m, X / X[:, 2:3])


def test_project_to_so3_and_errors():
    rng = np.random.default_rng(2)
    R = g.rotation_from_thetau(rng.normal(size=3))
    assert np.allclose(g.project_to_so3(R + 1e-4 * rng.normal(size=(3, 3))), R, atol=1e-3)
    assert g.rotation_error_deg(R, R) == pytest.approx(0.0, abs=1e-6)
    assert g.angle_between_deg([1, 0, 0], [0, 2, 0]) == pytest.approx(90.0)
    with pytest.raises(ValueError, match="zero-length"):
        g.angle_between_deg([0, 0, 0], [1, 0, 0])
