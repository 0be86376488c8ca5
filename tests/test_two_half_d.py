"""The 2 1/2 D law (servo.two_half_d): matrices of section 2, stability under the documented
calibration errors, kinematic closed loops, and the safe stops."""

import numpy as np
import pytest

from servocell.servo.control import AdaptiveGain, ConstantGain, LawStatus, saturate_twist
from servocell.servo.geometry import (intrinsics_matrix, invert_T, make_T, project, rotation_error_deg, rotation_from_thetau,
                            T_from_thetau, transform_points)
from servocell.servo.two_half_d import (L_v, L_v_inv, L_w, TwoHalfDConfig, TwoHalfDServo, interaction_inverse_hat,
                              interaction_matrix, task_error)

K_TRUE = intrinsics_matrix(800.0, 800.0, 331.0, 247.0)
# coarse calibration of the paper's experiments: focal 20 % off, principal point at the image centre
K_HAT = intrinsics_matrix(640.0, 640.0, 320.0, 240.0)


def test_analytic_inverses():
    rng = np.random.default_rng(0)
    for _ in range(20):
        x, y = rng.uniform(-0.5, 0.5, 2)
        assert np.allclose(L_v(x, y) @ L_v_inv(x, y), np.eye(3))
        tu = rng.normal(size=3)
        tu *= rng.uniform(0.01, 3.0) / np.linalg.norm(tu)
        Lw = L_w(tu)
        assert np.allclose(np.linalg.solve(Lw, tu), tu)  # eq. (6)
        theta = np.linalg.norm(tu)
        assert np.linalg.det(Lw) == pytest.approx(1.0 / np.sinc(theta / (2 * np.pi)) ** 2, rel=1e-9)  # eq. (5)


def test_L_times_L_hat_inverse_on_perfect_data():
    rng = np.random.default_rng(1)
    for _ in range(50):
        x, y = rng.uniform(-0.4, 0.4, 2)
        Z, Zs = rng.uniform(0.3, 1.5, 2)
        tu = rng.normal(size=3) * 0.6
        L = interaction_matrix(x, y, Z, tu)
        Li = interaction_inverse_hat(x, y, Z / Zs, Zs)
        P = L @ Li
        assert np.allclose(P[:3, :3], np.eye(3)) and np.allclose(P[:3, 3:], 0.0)
        e = np.concatenate([rng.normal(size=3), tu])
        assert np.allclose(P @ e, e)  # L L_hat^-1 e = e: each component decreases exponentially
        assert np.all(np.linalg.eigvals(P).real > 0)


def test_interaction_matrix_matches_finite_differences_of_the_features():
    """e(camera pose) for a fixed point and desired pose; d e / d v numerically = L."""
    rng = np.random.default_rng(2)
    T_w_d = np.eye(4)
    X_w = np.array([0.05, -0.03, 0.7])
    T_w_c = T_from_thetau([0.02, 0.04, -0.05], [0.2, -0.1, 0.3])
    m_star = X_w / X_w[2]

    def e_of(T_w_c):
        X = transform_points(invert_T(T_w_c), X_w[None])[0]
        R = (invert_T(T_w_c) @ T_w_d)[:3, :3]  # X = R X* + t
        return task_error(X / X[2], m_star, X[2] / X_w[2], R)

    e0 = e_of(T_w_c)
    X = transform_points(invert_T(T_w_c), X_w[None])[0]
    L = interaction_matrix(X[0] / X[2], X[1] / X[2], X[2], e0[3:])
    h = 1e-6
    J = np.zeros((6, 6))
    for k in range(6):
        tw = np.zeros(6)
        tw[k] = h
        T1 = T_w_c @ make_T(rotation_from_thetau(tw[3:]), tw[:3])  # camera moves by a body twist
        J[:, k] = (e_of(T1) - e0) / h
    assert np.allclose(J, L, atol=1e-4)


def _loop_matrix(servo, X_w, T_w_c, K_true, h=1e-6):
    """d e_hat / d v (numerically, through the real estimator) times L_hat^-1: the closed loop
    e_hat' = -lambda M e_hat. M must have eigenvalues with positive real parts."""
    def measure(T):
        p = project(transform_points(invert_T(T), X_w), K_true)
        cmd = servo.step(p)
        return cmd

    c0 = measure(T_w_c)
    e0 = c0.error
    J = np.zeros((6, 6))
    for k in range(6):
        tw = np.zeros(6)
        tw[k] = h
        J[:, k] = (measure(T_w_c @ make_T(rotation_from_thetau(tw[3:]), tw[:3])).error - e0) / h
    ref = c0.info["reference"]
    m = np.linalg.inv(servo.K_hat) @ np.append(project(transform_points(invert_T(T_w_c), X_w[ref:ref + 1]), K_true)[0], 1)
    Li = interaction_inverse_hat(m[0], m[1], c0.info["rho"][ref], servo.config.z_star_hat)
    return J @ Li


def _board(rng, n=12):
    X = rng.uniform(-0.1, 0.1, (n, 3))
    X[:, 2] = rng.choice([0.0, 0.03, 0.06], n)  # three parallel planes, as the paper's board
    return X + [0, 0, 0.6]


@pytest.mark.parametrize("z_star_hat", [0.5, 0.6, 0.9])
def test_loop_eigenvalues_positive_under_calibration_errors(z_star_hat):
    rng = np.random.default_rng(3)
    X_w = _board(rng)
    p_star = project(X_w, K_TRUE)
    for start in ([0.03, -0.02, 0.05, 0.1, -0.15, 0.2], [0.0, 0.0, 0.0, 0.0, 0.0, -0.4], [0.05, 0.05, -0.05, 0, 0, 0]):
        servo = TwoHalfDServo(p_star, K_HAT, TwoHalfDConfig(z_star_hat=z_star_hat, reference="fixed"))
        T = T_from_thetau(start[:3], start[3:])
        servo.step(project(transform_points(invert_T(T), X_w), K_TRUE))  # first call: disambiguation
        M = _loop_matrix(servo, X_w, T, K_TRUE)
        assert np.all(np.linalg.eigvals(M).real > 0), np.linalg.eigvals(M)


# The kinematic loop feeds 0.1 px of noise straight to the law (no blob detection, no tracker): its
# final true error settles at 0.3-0.5 px (docs/servo-points.md, "Limits measured"), above the
# default converged_px made for the rendered loops, so these runs stop at 0.4 px over 10 frames (at
# 0.5 px the true error at the stop reached 0.505 px for hl from the pure rotation: no margin).
KINEMATIC_CONVERGENCE = {"converged_px": 0.4, "converged_frames": 10}


def run_kinematic_loop(X_w, start_twist_offset, config, K_true=K_TRUE, K_hat=K_HAT, noise_px=0.1, dt=0.04,
                       iterations=600, seed=0, size=(640, 480), teach_frames=30):
    """Perfect arm: the camera follows the commanded twist exactly. The desired image is taught as
    the mean of ``teach_frames`` noisy frames. Returns a summary dict (true feature error: ground
    truth marks against the true desired image)."""
    rng = np.random.default_rng(seed)
    p_true_star = project(X_w, K_true)
    p_star = p_true_star + rng.normal(0, noise_px / np.sqrt(teach_frames), (len(X_w), 2))
    servo = TwoHalfDServo(p_star, K_hat, config)
    T = T_from_thetau(start_twist_offset[:3], np.radians(start_twist_offset[3:]))
    min_border = np.inf
    twists = []
    cmd = None
    for _ in range(iterations):
        X_c = transform_points(invert_T(T), X_w)
        p = project(X_c, K_true)
        border = np.min(np.concatenate([p[:, 0], size[0] - p[:, 0], p[:, 1], size[1] - p[:, 1]]))
        min_border = min(min_border, border)
        true_error = float(np.mean(np.linalg.norm(p - p_true_star, axis=1)))
        cmd = servo.step(p + rng.normal(0, noise_px, p.shape))
        twists.append(cmd.twist)
        if cmd.status is not LawStatus.RUNNING:
            break
        T = T @ make_T(rotation_from_thetau(cmd.twist[3:] * dt), cmd.twist[:3] * dt)
    return {"status": cmd.status, "iterations": len(twists), "pose_error_m": float(np.linalg.norm(T[:3, 3])),
            "rot_error_deg": rotation_error_deg(T[:3, :3], np.eye(3)), "min_border_px": float(min_border),
            "image_error_px": cmd.info.get("image_error_px"), "true_feature_error_px": true_error,
            "twists": np.array(twists), "reason": cmd.reason}


@pytest.mark.parametrize("start", [
    [0.0, 0.0, 0.0, 0.0, 0.0, -30.0],  # pure rotation about the optical axis (Fig. 11)
    [0.1, 0.05, -0.08, 0.0, 0.0, 0.0],  # pure translation
    [-0.013, 0.2, 0.041, 20.0, -10.0, 30.0],  # a generic displacement (scaled to stay in view)
])
@pytest.mark.parametrize("method", ["hl", "vp"])
def test_kinematic_loop_converges_with_coarse_calibration(start, method):
    rng = np.random.default_rng(4)
    X_w = _board(rng)
    # VP (section 3.2.2) with the ML refinement: alone its estimate is noisy enough that the generic
    # displacement stops with the true error at 0.83 px (the law's vector-averaged error, 0.4 px, is
    # met while the command jitters about the goal); HL alone is the default
    out = run_kinematic_loop(X_w, start, TwoHalfDConfig(z_star_hat=0.5, method=method, reference="centroid",
                                                         refine=method == "vp", **KINEMATIC_CONVERGENCE))
    assert out["status"] is LawStatus.CONVERGED, out["reason"]
    assert out["true_feature_error_px"] < 0.5
    assert out["pose_error_m"] < 0.01 and out["rot_error_deg"] < 1.0
    assert out["min_border_px"] > 0


def test_planar_object_converges():
    rng = np.random.default_rng(5)
    X_w = rng.uniform(-0.1, 0.1, (12, 3))
    X_w[:, 2] = 0.6
    out = run_kinematic_loop(X_w, [0.05, -0.05, 0.1, 10.0, -15.0, 25.0],
                             TwoHalfDConfig(z_star_hat=0.5, **KINEMATIC_CONVERGENCE))
    assert out["status"] is LawStatus.CONVERGED, out["reason"]


# --- safety: degenerate input gives a stop with a reason, never a wild command --------------------


def _servo(config=None):
    rng = np.random.default_rng(6)
    X_w = _board(rng)
    return TwoHalfDServo(project(X_w, K_TRUE), K_HAT, config or TwoHalfDConfig()), X_w


def test_too_few_marks_stops():
    servo, X_w = _servo()
    T = T_from_thetau([0.02, 0, 0], [0, 0, 0.2])
    p = project(transform_points(invert_T(T), X_w), K_TRUE)
    p[:5] = np.nan
    cmd = servo.step(p)
    assert cmd.status is LawStatus.STOPPED and "only 7 marks" in cmd.reason
    assert np.array_equal(cmd.twist, np.zeros(6))


def test_fixed_reference_lost_stops_and_centroid_switches_smoothly():
    servo, X_w = _servo(TwoHalfDConfig(reference="fixed", reference_index=3))
    T = T_from_thetau([0.02, 0, 0], [0, 0, 0.2])
    p = project(transform_points(invert_T(T), X_w), K_TRUE)
    assert servo.step(p).status is LawStatus.RUNNING
    p_lost = p.copy()
    p_lost[3] = np.nan
    cmd = servo.step(p_lost)
    assert cmd.status is LawStatus.STOPPED and "reference point 3 is lost" in cmd.reason

    servo, X_w = _servo(TwoHalfDConfig(reference="centroid", switch_blend_frames=10))
    c0 = servo.step(p)
    ref = c0.info["reference"]
    p_lost = p.copy()
    p_lost[ref] = np.nan
    c1 = servo.step(p_lost)
    assert c1.status is LawStatus.RUNNING and c1.info["reference"] != ref
    # the command does not jump when the reference changes (blended), compared with an unblended law
    unblended, _ = _servo(TwoHalfDConfig(reference="centroid", switch_blend_frames=0))
    unblended.step(p)
    c1u = unblended.step(p_lost)
    jump_blended = np.linalg.norm(c1.twist - c0.twist)
    jump_unblended = np.linalg.norm(c1u.twist - c0.twist)
    assert jump_blended < 0.25 * jump_unblended


def test_garbage_marks_never_give_a_wild_command():
    servo, X_w = _servo(TwoHalfDConfig(max_linear_speed=0.1, max_angular_speed=0.5))
    rng = np.random.default_rng(7)
    for _ in range(50):
        p = rng.uniform(-1000, 2000, (12, 2))
        if rng.random() < 0.3:
            p[rng.integers(0, 12, 3)] = np.inf
        cmd = servo.step(p)
        assert np.all(np.isfinite(cmd.twist))
        assert np.linalg.norm(cmd.twist[:3]) <= 0.1 + 1e-12 and np.linalg.norm(cmd.twist[3:]) <= 0.5 + 1e-12
    assert servo.step(np.zeros((5, 2))).status is LawStatus.STOPPED  # wrong shape


def test_config_and_teach_errors():
    with pytest.raises(ValueError, match="z_star_hat"):
        TwoHalfDConfig(z_star_hat=0.0)
    with pytest.raises(ValueError, match="method"):
        TwoHalfDConfig(method="nl")
    with pytest.raises(ValueError, match="n >= 8"):
        TwoHalfDServo(np.zeros((5, 2)), K_HAT)
    with pytest.raises(ValueError, match="finite"):
        TwoHalfDServo(np.full((9, 2), np.nan), K_HAT)


def test_gains_and_saturation():
    g = AdaptiveGain(at_zero=1.0, at_infinity=0.2, slope_at_zero=5.0)
    assert g(0.0) == pytest.approx(1.0) and g(1e6) == pytest.approx(0.2)
    h = 1e-7
    assert (g(h) - g(0.0)) / h == pytest.approx(-5.0, rel=1e-4)
    assert ConstantGain(0.3)(123.0) == 0.3
    with pytest.raises(ValueError):
        AdaptiveGain(at_zero=0.1, at_infinity=0.2, slope_at_zero=5.0)
    tw = np.array([0.3, 0.0, 0.4, 0.0, 2.0, 0.0])
    s = saturate_twist(tw, 0.1, 1.0)
    assert np.linalg.norm(s[:3]) == pytest.approx(0.1) and np.allclose(np.cross(s[:3], tw[:3]), 0)
    assert np.allclose(s / np.linalg.norm(s), tw / np.linalg.norm(tw))  # direction kept
    with pytest.raises(ValueError, match="non-finite"):
        saturate_twist([np.nan, 0, 0, 0, 0, 0], 1, 1)


def test_feature_smoother_divides_the_noise_and_forgets_unseen_marks():
    from servocell.servo.two_half_d import FeatureSmoother

    rng = np.random.default_rng(3)
    truth = rng.uniform(0, 640, (12, 2))
    sm = FeatureSmoother(10)
    out = np.array([sm(truth + rng.normal(0, 0.2, truth.shape)) for _ in range(4000)])[200:]
    ratio = out.std(axis=0).mean() / 0.2
    assert ratio == pytest.approx(1 / np.sqrt(19), rel=0.1)  # sqrt(alpha / (2 - alpha)), alpha = 1/10
    assert np.abs(out.mean(axis=0) - truth).max() < 0.02  # no bias on a still image
    # a mark not seen is forgotten; seen again, it starts from its measurement (no stale average)
    p = truth.copy()
    p[3] = np.nan
    assert np.isnan(sm(p)[3]).all()
    p[3] = truth[3] + 50.0
    assert np.allclose(sm(p)[3], truth[3] + 50.0)
    # a step is followed at 1 / frames per frame (lag of about frames - 1 frames)
    sm1 = FeatureSmoother(10)
    sm1(np.zeros((1, 2)))
    steps = [sm1(np.ones((1, 2)))[0, 0] for _ in range(10)]
    assert steps[0] == pytest.approx(0.1) and steps[-1] == pytest.approx(1 - 0.9 ** 10)
    assert np.array_equal(FeatureSmoother(1)(truth), truth)
    for bad in (0, -2, 2.5, True):
        with pytest.raises(ValueError, match="frames"):
            FeatureSmoother(bad)
    with pytest.raises(ValueError, match="smoothing_frames"):
        TwoHalfDConfig(smoothing_frames=0)


def test_feature_smoother_averages_more_near_the_goal():
    from servocell.servo.two_half_d import FeatureSmoother

    sm = FeatureSmoother(10, 40, near_px=2.0)
    assert sm.alpha(None) == sm.alpha(np.nan) == sm.alpha(50.0) == sm.alpha(4.0) == pytest.approx(0.1)
    assert sm.alpha(2.0) == sm.alpha(0.0) == pytest.approx(1 / 40)
    assert sm.alpha(3.0) == pytest.approx(0.5 * (0.1 + 1 / 40))  # linear in between
    rng = np.random.default_rng(4)
    truth = rng.uniform(0, 640, (12, 2))
    out = np.array([sm(truth + rng.normal(0, 0.2, truth.shape), 0.5) for _ in range(6000)])[500:]
    assert out.std(axis=0).mean() / 0.2 == pytest.approx(1 / np.sqrt(79), rel=0.15)
    with pytest.raises(ValueError, match="frames_near"):
        FeatureSmoother(10, 0)
    with pytest.raises(ValueError, match="near_px"):
        FeatureSmoother(10, 40, near_px=0.0)
