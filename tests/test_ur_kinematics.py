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


# --- sim.ur_kinematics: the emulator's arm models ----------------------------------------------

from servocell.servo.geometry import rotation_from_thetau, thetau_from_rotation  # noqa: E402
from servocell.sim import ur_kinematics as urk  # noqa: E402


@pytest.mark.parametrize("name", sorted(urk.MODELS))
def test_inverse_kinematics_recovers_every_configuration(name):
    m = urk.model(name)
    rng = np.random.default_rng(7)
    for _ in range(60):
        q = rng.uniform(-np.pi, np.pi, 6)
        T = urk.forward(m, q)
        sols = urk.inverse_all(m, T)
        assert 1 <= len(sols) <= 8
        assert any(np.allclose(s, q, atol=1e-6) for s in sols)
        for s in sols:  # every solution reaches the pose
            assert np.allclose(urk.forward(m, s), T, atol=1e-6)
        # the nearest solution to a q near the true one is the true one (whole turns allowed)
        near = urk.inverse_nearest(m, T, q + 0.01)
        assert np.allclose(near, q, atol=1e-6)


def test_inverse_nearest_picks_whole_turns_and_respects_the_joint_limits():
    m = urk.model("UR5e")
    q = np.array([0.3, -1.2, 1.4, -1.7, -1.57, 0.2])
    T = urk.forward(m, q)
    q_near = q + np.array([-2 * np.pi, 0, 0, 0, 0, -2 * np.pi])  # the same pose, other turns (within +-2 pi)
    assert np.allclose(urk.inverse_nearest(m, T, q_near), q_near, atol=1e-6)
    far = T.copy()
    far[:3, 3] = [2.0, 0.0, 0.3]  # beyond a UR5e's reach
    assert urk.inverse_nearest(m, far, q) is None and urk.inverse_all(m, far) == []
    assert urk.within_joint_limits(m, q) and not urk.within_joint_limits(m, q + [7.0, 0, 0, 0, 0, 0])


def test_published_geometry_of_the_ur5e():
    m = urk.model("UR5e")
    T = urk.forward(m, np.zeros(6))  # all joints at zero: the arm stretched along -x of the base
    assert np.allclose(T[:3, 3], [m.a2 + m.a3, -(m.d4 + m.d6), m.d1 - m.d5], atol=1e-12)
    with pytest.raises(ValueError, match="UR7"):
        urk.model("UR7")


def test_jacobian_is_the_derivative_of_forward_kinematics():
    m = urk.model("UR10e")
    rng = np.random.default_rng(3)
    tcp = np.eye(4)
    tcp[:3, 3] = [0.01, -0.02, 0.15]
    for _ in range(10):
        q = rng.uniform(-np.pi, np.pi, 6)
        J = urk.jacobian(m, q, tcp)
        T0 = urk.forward(m, q, tcp)
        h = 1e-7
        for i in range(6):
            dq = np.zeros(6)
            dq[i] = h
            T1 = urk.forward(m, q + dq, tcp)
            assert np.allclose(J[:3, i], (T1[:3, 3] - T0[:3, 3]) / h, atol=1e-5)
            assert np.allclose(J[3:, i], thetau_from_rotation(T1[:3, :3] @ T0[:3, :3].T) / h, atol=1e-5)
    # a wrist singularity (q5 = 0): the Jacobian loses rank
    assert urk.singularity_measure(urk.jacobian(m, [0.1, -1.0, 1.0, -1.0, 0.0, 0.3])) < 1e-9


def test_rotation_vector_matches_servo_geometry_up_to_pi():
    rng = np.random.default_rng(5)
    for k in range(500):
        u = rng.normal(size=3)
        th = np.pi - 1e-6 * rng.uniform() if k % 3 == 0 else rng.uniform(0, np.pi)
        R = rotation_from_thetau(u / np.linalg.norm(u) * th)
        assert np.allclose(urk.rotation_vector(R), thetau_from_rotation(R), atol=1e-9)


def test_the_float_chain_is_joint_frames_for_every_model():
    """sim.ur_kinematics.chain (the emulator's per-cycle forward kinematics, plain floats) against the
    product of the DH transforms, and its Jacobian rows against jacobian_from_frames."""
    rng = np.random.default_rng(11)
    for name in sorted(urk.MODELS):
        m = urk.model(name)
        for _ in range(40):
            q = rng.uniform(-2 * np.pi, 2 * np.pi, 6)
            F = urk.joint_frames(m, q)
            Z, O, R, o = urk.chain(m, q.tolist())
            assert np.allclose(np.array(Z), F[:6, :3, 2], rtol=0, atol=1e-13)
            assert np.allclose(np.array(O), F[:6, :3, 3], rtol=0, atol=1e-13)
            assert np.allclose(np.array(R).T, F[6, :3, :3], rtol=0, atol=1e-13)  # R: three columns
            assert np.allclose(o, F[6, :3, 3], rtol=0, atol=1e-13)
            p = F[6, :3, 3] + rng.normal(size=3) * 0.1  # a TCP away from the flange
            assert np.allclose(np.array(urk.jacobian_rows(Z, O, p)), urk.jacobian_from_frames(F, p), rtol=0, atol=1e-13)


def test_solve_jacobian_is_the_inverse_of_the_jacobian():
    rng = np.random.default_rng(12)
    for name in sorted(urk.MODELS):
        m = urk.model(name)
        for _ in range(60):
            q = rng.uniform(-2 * np.pi, 2 * np.pi, 6)
            Z, O, _R, o = urk.chain(m, q.tolist())
            p = np.array(o) + rng.normal(size=3) * 0.1
            J = np.array(urk.jacobian_rows(Z, O, p))
            b = rng.normal(size=6) * 1e-3
            x = np.array(urk.solve_jacobian(Z, O, p.tolist(), b.tolist()))
            # to the accuracy any solver has on this matrix (its condition number)
            assert np.abs(J @ x - b).max() <= 1e-14 * np.linalg.cond(J) * np.abs(b).max() + 1e-18
            assert np.allclose(x, np.linalg.solve(J, b), rtol=1e-12 * np.linalg.cond(J), atol=1e-15)
    m = urk.model("UR5e")
    Z, O, _R, o = urk.chain(m, [0.1, -1.0, 1.0, -1.0, 0.0, 0.3])  # q5 = 0: a wrist singularity
    assert urk.solve_jacobian(Z, O, o, [1e-3, 0, 0, 0, 0, 0]) is None
