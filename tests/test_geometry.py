"""servo.geometry: rotations, SE(3), projection."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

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


def test_twist_adjoint_matches_finite_differences():
    """A frame b moving with twist (v_b, w_b) expressed in b: the same motion seen from a fixed a."""
    rng = np.random.default_rng(1)
    T_a_b = g.T_from_thetau(rng.normal(size=3), rng.normal(size=3))
    twist_b = rng.normal(size=6)
    dt = 1e-7
    # b moves: T_a_b(t) = T_a_b @ exp(twist_b dt) (body-frame twist)
    dT = g.make_T(g.rotation_from_thetau(twist_b[3:] * dt), twist_b[:3] * dt)
    T1 = T_a_b @ dT
    v_a = (T1[:3, 3] - T_a_b[:3, 3]) / dt
    w_a = g.unskew((T1[:3, :3] - T_a_b[:3, :3]) @ T_a_b[:3, :3].T) / dt
    # the adjoint gives the spatial twist in a: the angular velocity, and the velocity of the point
    # rigidly attached to b that passes through a's origin: v(0) = v_p - w x p
    A = g.twist_adjoint(T_a_b)
    tw_a = A @ twist_b
    assert np.allclose(tw_a[3:], w_a, atol=1e-5)
    p = T_a_b[:3, 3]
    # the velocity of b's origin, expressed in a, is R v_b
    assert np.allclose(T_a_b[:3, :3] @ twist_b[:3], v_a, atol=1e-5)
    # adjoint's linear part = velocity of the point of b coinciding with a's origin
    assert np.allclose(tw_a[:3], v_a - np.cross(w_a, p), atol=1e-5)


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
