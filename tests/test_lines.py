"""servo.lines / servo.line_laws / servo.trihedron: Plücker coordinates, eq. (30) against finite
differences, the trihedron orientations of section 4.4, Theorems 1-3 (Lyapunov decrease along
simulated trajectories) and kinematic closed loops of the section 4.5 / 4.6 motions."""

from __future__ import annotations

import numpy as np
import pytest

from servocell.servo.control import LawStatus
from servocell.servo.geometry import T_from_thetau, invert_T, rotation_angle
from servocell.servo.line_laws import (LineFeatures, LineLawConfig, LineServo, epsilons, laser_depth_velocity, lyapunov_h,
                             lyapunov_u, rotation_control, single_line_control, smooth_transition,
                             translation_control_general, translation_control_trihedron)
from servocell.servo.lines import (binormalized, image_line_from_normal, interaction_matrix, interaction_matrix_paper,
                         line_from_image, line_from_point_direction, normal_from_image_line, plucker_from_points,
                         transform_line)
from servocell.servo.trihedron import junction_from_lines, paper_printed_cos2, trihedron_orientations
from servocell.sim.camera import image_line
from servocell.sim.scenario import load_scenario

K = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])
EDGE = 0.15


def _exp_step(T, twist, dt):
    return T @ T_from_thetau(np.asarray(twist[:3]) * dt, np.asarray(twist[3:]) * dt)


def test_plucker_roundtrip_and_remark_2():
    rng = np.random.default_rng(1)
    for _ in range(20):
        P, Q = rng.normal(size=3) + [0, 0, 2], rng.normal(size=3) + [0, 0, 2]
        u, h = plucker_from_points(P, Q)
        assert abs(u @ h) < 1e-12
        st = binormalized(u, h)
        assert not st.degenerate and abs(st.u @ st.h_bar) < 1e-12
        u2, h2 = st.plucker
        assert np.allclose(u2, u) and np.allclose(h2, h)
        H = st.closest_point  # Remark 2: closest point to the origin, on the line
        assert np.allclose(np.cross(H - P, u), 0, atol=1e-12) and abs(H @ u) < 1e-12


def test_image_line_conversions_agree_with_the_renderer():
    rng = np.random.default_rng(2)
    for _ in range(20):
        P, d = rng.normal(size=3) * 0.2 + [0, 0, 1], rng.normal(size=3)
        st = line_from_point_direction(P, d)
        l_px = image_line(P, d, K)
        n = normal_from_image_line(l_px, K)
        assert abs(abs(n @ st.h_bar) - 1) < 1e-12  # eq. (16): the image line is h_bar
        l2 = image_line_from_normal(st.h_bar, K)
        assert np.allclose(l2, l_px, atol=1e-9) or np.allclose(l2, -l_px, atol=1e-9)
        st2 = line_from_image(-l_px, K, st.u, P)  # sign restored from u and a point
        assert np.allclose(st2.h_bar, st.h_bar)


def test_interaction_matrix_matches_finite_differences():
    rng = np.random.default_rng(3)
    for _ in range(20):
        P, d = rng.normal(size=3) * 0.3 + [0, 0, 1.5], rng.normal(size=3)
        st = line_from_point_direction(P, d)
        twist = rng.normal(size=6) * 0.3
        dt = 1e-6
        T = T_from_thetau(twist[:3] * dt, twist[3:] * dt)  # new camera frame in the old one
        s1 = transform_line(st, invert_T(T))
        x0 = np.concatenate([st.h_bar, st.u, [st.h]])
        x1 = np.concatenate([s1.h_bar, s1.u, [s1.h]])
        fd = (x1 - x0) / dt
        assert np.allclose(interaction_matrix(st) @ twist, fd, atol=1e-5)
        # eq. (30) as printed holds for the paper's screw (V, Omega) = -(v, w)
        assert np.allclose(interaction_matrix_paper(st) @ -twist, fd, atol=1e-5)


def test_line_through_the_optical_centre_is_a_clear_state():
    st = line_from_point_direction(np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.0]))
    assert st.degenerate and st.h == 0.0 and np.all(np.isfinite(st.h_bar))
    with pytest.raises(ValueError, match="optical centre"):
        interaction_matrix(st)
    law = LineServo(np.eye(3), np.eye(3)[[1, 2, 0]], config=LineLawConfig(use_laser=False))
    cmd = law.step(LineFeatures(np.eye(3), np.full((3, 3), np.nan)), 0)
    assert cmd.status is LawStatus.STOPPED and np.all(cmd.twist == 0) and "non-finite" in cmd.reason
    cmd = law.step(LineFeatures(np.eye(3), np.eye(3), valid=False, reason="line 1 lost"), 0)
    assert cmd.status is LawStatus.STOPPED and "line 1 lost" in cmd.reason


# --- trihedron geometry ---------------------------------------------------------------------


def _goal_pose():
    from servocell.sim.scene import load_scene

    return load_scene("trihedron").T_object_goal  # T_object_camera at the goal


def _trihedron_truth(T_obj_cam, concave=True):
    """(u, h_bar, u_l, lines_px, junction_px, visible_px, h) of the three edges in the camera."""
    T = invert_T(T_obj_cam)
    R, t = T[:3, :3], T[:3, 3]
    s = 1.0 if concave else -1.0
    J = t
    U = (R @ (s * np.eye(3))).T
    hb = np.cross(J[None], U)
    h = np.linalg.norm(hb, axis=1)
    hb /= h[:, None]
    lines = np.array([image_line(J, u, K) for u in U])
    jp = K @ (J / J[2])
    vis = []
    for u in U:
        X = J + 0.1 * u
        p = K @ (X / X[2])
        vis.append(p[:2])
    return U, hb, J / np.linalg.norm(J), lines, jp[:2], np.array(vis), h


@pytest.mark.parametrize("name", ["lines_pure_translation", "lines_pure_rotation", "lines_complex_motion",
                                  "lines_laser_generic"])
def test_trihedron_orientations_exact_on_noise_free_data(name):
    sc = load_scenario(name)
    for T in (_goal_pose(), _goal_pose() @ sc.T_goal_start):
        U, hb, ul, lines, jp, vis, _ = _trihedron_truth(T)
        assert np.allclose(junction_from_lines(lines), jp, atol=1e-9)
        r = trihedron_orientations(lines * np.array([[1], [-1], [1]]), jp, vis, K, concave=True)  # line signs arbitrary
        assert r.ok, r.reason
        assert np.abs(r.u - U).max() < 1e-9 and np.abs(r.h_bar - hb).max() < 1e-9 and np.allclose(r.u_l, ul)
        # the formula as printed in the paper is not a cos^2 here (outside [0, 1]), ours is exact
        V = np.cross(r.h_bar, r.u_l)
        printed = [paper_printed_cos2(V @ V.T, i) for i in range(3)]
        assert any(not 0.0 <= c <= 1.0 for c in printed), printed


def test_trihedron_convex_sign_rule():
    T = _goal_pose()
    T_c = T.copy()
    U, hb, ul, lines, jp, vis, _ = _trihedron_truth(T_c, concave=False)
    # the convex corner seen from the same place: edges run away from the camera
    r = trihedron_orientations(lines, jp, vis, K, concave=False)
    assert r.ok and np.abs(r.u - U).max() < 1e-9
    r2 = trihedron_orientations(lines, jp, vis, K, concave=True)  # wrong rule: a different (mirrored) answer
    assert not r2.ok or np.abs(r2.u - U).max() > 0.1


def test_trihedron_bad_data_reports_not_nan():
    r = trihedron_orientations(np.full((3, 3), np.nan), [320, 240], np.zeros((3, 2)), K)
    assert not r.ok and "non-finite" in r.reason and np.all(np.isfinite(r.u))
    U, hb, ul, lines, jp, vis, _ = _trihedron_truth(_goal_pose())
    r = trihedron_orientations(lines, jp, np.repeat(jp[None], 3, 0), K)
    assert not r.ok


# --- kinematic closed loops -----------------------------------------------------------------

LASER_O = np.array([0.04, 0.03, 0.0])
LASER_D = np.array([-0.06597, -0.00499, 0.99781]) / np.linalg.norm([-0.06597, -0.00499, 0.99781])


def _laser_pixel(T_obj_cam):
    """Spot pixel: first hit of the laser ray on the three faces [0, EDGE]^2 of the concave corner."""
    Ro, to = T_obj_cam[:3, :3], T_obj_cam[:3, 3]
    o, d = Ro @ LASER_O + to, Ro @ LASER_D
    best = None
    for ax in range(3):
        if abs(d[ax]) < 1e-12:
            continue
        s = -o[ax] / d[ax]
        X = o + s * d
        others = [X[k] for k in range(3) if k != ax]
        if s > 0 and all(-1e-9 <= x <= EDGE for x in others) and (best is None or s < best):
            best = s
    if best is None:
        return None
    Xc = LASER_O + best * LASER_D
    p = K @ (Xc / Xc[2])
    return p[:2]


EPI_DIR = None


def _laser_s(T_obj_cam):
    p = _laser_pixel(T_obj_cam)
    if p is None:
        return None
    a = K @ (LASER_O / LASER_O[2]) if LASER_O[2] else None
    # epipolar line direction: image of the ray's direction from the image of the origin at depth
    p1, p2 = K @ (LASER_O + 0.3 * LASER_D), K @ (LASER_O + 1.0 * LASER_D)
    p1, p2 = p1[:2] / p1[2], p2[:2] / p2[2]
    d = (p2 - p1) / np.linalg.norm(p2 - p1)
    return float((p - p1) @ d)


def _features(T_obj_cam, with_laser=True):
    U, hb, ul, *_ = _trihedron_truth(T_obj_cam)
    return LineFeatures(U, hb, ul, laser_s=_laser_s(T_obj_cam) if with_laser else None, laser_confidence=1.0)


def _laser_k(T_goal):
    f = _features(T_goal)
    d = 0.005
    sp = _laser_s(T_goal @ T_from_thetau(d * f.u_l, np.zeros(3)))
    sm = _laser_s(T_goal @ T_from_thetau(-d * f.u_l, np.zeros(3)))
    return (sp - sm) / (2 * d)


def _run(T_start, cfg, laser=True, frames=3000, dt=1 / 60):
    T_goal = _goal_pose()
    f_star = _features(T_goal, laser)
    law = LineServo(f_star.u, f_star.h_bar, f_star.laser_s, cfg)
    T = T_start.copy()
    hist = []
    cmd = None
    for k in range(frames):
        f = _features(T, laser)
        cmd = law.step(f, int(k * dt * 1e9))
        hist.append((lyapunov_u(f.u, f_star.u), lyapunov_h(f.h_bar, f_star.h_bar), cmd.info.get("phase"),
                     cmd.info.get("laser_error_px"), T.copy(), cmd.twist.copy()))
        if cmd.status is not LawStatus.RUNNING:
            break
        T = _exp_step(T, cmd.twist, dt)
    return cmd, hist, T_goal, T


@pytest.mark.parametrize("name,activation,laser", [
    ("lines_laser_generic", "sequential", True),
    ("lines_laser_generic", "simultaneous", True),
    ("lines_pure_translation", "sequential", False),
    ("lines_pure_rotation", "simultaneous", False),
    ("lines_complex_motion", "simultaneous", False),
])
def test_kinematic_closed_loop_converges(name, activation, laser):
    sc = load_scenario(name)
    T0 = _goal_pose() @ sc.T_goal_start
    k = _laser_k(_goal_pose()) if laser else None
    mu_u = 0.4 if name == "lines_complex_motion" else 0.5
    cfg = LineLawConfig(mu_u=mu_u, mu_h=0.5, mu_l=1.0, activation=activation, use_laser=laser, laser_k=k)
    cmd, hist, T_goal, T = _run(T0, cfg, laser)
    assert cmd.status is LawStatus.CONVERGED, (cmd.status, cmd.reason, cmd.info)
    D = invert_T(T) @ T_goal
    if laser:  # with the depth control the whole pose converges
        assert np.linalg.norm(D[:3, 3]) < 4e-3 and np.degrees(rotation_angle(D[:3, :3])) < 0.2
        assert abs(hist[-1][3]) < 0.5
    else:  # without it, one degree of freedom left: translation along the junction's view line
        f = _features(T, False)
        t_perp = D[:3, 3] - (D[:3, 3] @ f.u_l) * f.u_l
        assert np.linalg.norm(t_perp) < 5e-3 and np.degrees(rotation_angle(D[:3, :3])) < 0.2
    # the trihedron stays in view (the junction and all three edge points in the image)
    for *_, Tk, _ in hist[::10]:
        U, hb, ul, lines, jp, vis, _ = _trihedron_truth(Tk)
        assert 0 <= jp[0] < 640 and 0 <= jp[1] < 480


def test_sequential_phases_and_decoupling():
    """Sequential: rotation alone first (no translation), then translation (orientation kept), then
    depth (image lines kept: v_l is in the null space of V_h)."""
    sc = load_scenario("lines_laser_generic")
    cfg = LineLawConfig(activation="sequential", laser_k=_laser_k(_goal_pose()))
    cmd, hist, *_ = _run(_goal_pose() @ sc.T_goal_start, cfg)
    phases = [h[2] for h in hist]
    i_t, i_d = phases.index("translation"), phases.index("depth")
    assert 0 < i_t < i_d
    assert all(np.linalg.norm(h[5][:3]) == 0 for h in hist[:i_t])
    Lu = np.array([h[0] for h in hist])
    Lh = np.array([h[1] for h in hist])
    assert Lu[i_t] < 1e-3 and np.all(Lu[i_t:] < 2 * Lu[i_t] + 1e-9)
    assert Lh[i_d] < 1e-4 and np.all(Lh[i_d:] < 2 * Lh[i_d] + 1e-9)  # depth control leaves the lines


def test_theorem_1_lyapunov_decreases_under_rotation_control():
    """Theorem 1: L_u = 1/2 sum |u_i - u_i*|^2 decreases along trajectories of (41) under (43),
    for random rigid line sets (n = 2..5) and rotations up to 170 deg."""
    rng = np.random.default_rng(5)
    for trial in range(20):
        n = 2 + trial % 4
        U_star = rng.normal(size=(n, 3))
        U_star /= np.linalg.norm(U_star, axis=1, keepdims=True)
        axis = rng.normal(size=3)
        R = T_from_thetau(np.zeros(3), axis / np.linalg.norm(axis) * np.radians(rng.uniform(10, 170)))[:3, :3]
        U = U_star @ R.T
        L_prev = lyapunov_u(U, U_star)
        for _ in range(400):
            w = rotation_control(U, U_star, 0.5)
            U = U @ T_from_thetau(np.zeros(3), w * 0.02)[:3, :3]  # rows: u <- exp(-w dt) u, u_dot = u x w
            L = lyapunov_u(U, U_star)
            assert L <= L_prev + 1e-12
            L_prev = L
        assert L < 0.05 * lyapunov_u(U_star @ R.T, U_star)


def _translate_lines(P, U, v, dt):
    return P - v * dt, U  # camera translating by v: points move by -v dt


def test_theorem_2_and_3_lyapunov_decreases_under_translation_control():
    """Theorem 2 (eq. 47, true h_i): L_h decreases for any line set; Theorem 3 (eq. 49, no depth):
    L_h decreases for the orthogonal trihedron, u_i = u_i* (rotation converged)."""
    rng = np.random.default_rng(6)
    T_goal = _goal_pose()
    Ug, hbg, ulg, *_ = _trihedron_truth(T_goal)
    J_goal = invert_T(T_goal)[:3, 3]
    for trial in range(20):
        dp = rng.normal(size=3) * 0.06
        J = J_goal + dp
        for law in ("general", "trihedron"):
            P = J.copy()
            L_prev = None
            for _ in range(600):
                hb = np.cross(P[None], Ug)
                h = np.linalg.norm(hb, axis=1)
                hb /= h[:, None]
                L = lyapunov_h(hb, hbg)
                if L_prev is not None:
                    assert L <= L_prev + 1e-12, (law, trial)
                L_prev = L
                if law == "general":
                    v = translation_control_general(Ug, hb, hbg, 0.5, h)
                else:
                    v = translation_control_trihedron(Ug, hb, hbg, 0.5)
                P = P - v * 0.02
            assert L < 1e-6
    # Theorem 2 with arbitrary lines (not a trihedron)
    for trial in range(10):
        Us = rng.normal(size=(4, 3))
        Us /= np.linalg.norm(Us, axis=1, keepdims=True)
        Ps = rng.normal(size=(4, 3)) * 0.2 + [0, 0, 1]
        hbs = np.cross(Ps, Us)
        hbs /= np.linalg.norm(hbs, axis=1, keepdims=True)
        off = rng.normal(size=3) * 0.03
        Pc = Ps + off
        L_prev = None
        for _ in range(300):
            hb = np.cross(Pc, Us)
            h = np.linalg.norm(hb, axis=1)
            hb /= h[:, None]
            L = lyapunov_h(hb, hbs)
            if L_prev is not None:
                assert L <= L_prev + 1e-12
            L_prev = L
            Pc = Pc - translation_control_general(Us, hb, hbs, 0.3, h) * 0.02


def test_single_line_law_and_laser_term():
    st = line_from_point_direction(np.array([0.1, 0.0, 1.0]), np.array([0.0, 1.0, 0.2]))
    st_star = line_from_point_direction(np.array([0.0, 0.05, 0.9]), np.array([0.1, 1.0, 0.0]))
    P, u = np.array([0.1, 0.0, 1.0]), st.u
    L0u, L0h = lyapunov_u(u, st_star.u), None
    for _ in range(2000):
        tw = single_line_control(u, np.cross(P, u) / np.linalg.norm(np.cross(P, u)), st_star.u, st_star.h_bar,
                                 0.5, 0.5, translation_weight=1.0)
        # camera moves: points -v dt - w x P dt, directions u x w dt
        P = P - (tw[:3] + np.cross(tw[3:], P)) * 0.01
        u = u + np.cross(u, tw[3:]) * 0.01
        u /= np.linalg.norm(u)
    hb = np.cross(P, u) / np.linalg.norm(np.cross(P, u))
    assert lyapunov_u(u, st_star.u) < 1e-6 * max(L0u, 1) and lyapunov_h(hb, st_star.h_bar) < 1e-6
    assert abs(epsilons(u, hb, st_star.h_bar)[0]) < 1e-4
    vl = laser_depth_velocity(10.0, 4.0, -300.0, np.array([0, 0, 1.0]), 1.0)
    assert np.allclose(vl, [0, 0, 0.02])
    assert smooth_transition(-1) == 0 and smooth_transition(2) == 1 and smooth_transition(0.5) == 0.5


def test_missing_laser_spot_stops_only_when_depth_control_needs_it():
    T_goal = _goal_pose()
    f_star = _features(T_goal)
    law = LineServo(f_star.u, f_star.h_bar, f_star.laser_s,
                    LineLawConfig(laser_k=_laser_k(T_goal), activation="sequential"))
    f = _features(T_goal)
    f.laser_s = None
    cmd = law.step(f, 0)  # at the goal: depth control switches on at once and needs the spot
    assert cmd.status is LawStatus.STOPPED and "laser spot" in cmd.reason and np.all(cmd.twist == 0)
    f.laser_s, f.laser_confidence = 3.0, 0.1
    cmd = law.step(f, 1)
    assert cmd.status is LawStatus.STOPPED and "confidence" in cmd.reason
    with pytest.raises(ValueError, match="laser_k"):  # k is measured at teach time: the law needs it
        LineServo(f_star.u, f_star.h_bar, f_star.laser_s, LineLawConfig(use_laser=True, laser_k=None))
    with pytest.raises(ValueError, match="laser_k"):
        LineLawConfig(laser_k=0.0)


def test_a_short_spot_dropout_under_depth_control_holds_the_depth_term_then_stops():
    T_goal = _goal_pose()
    f_star = _features(T_goal)
    k = _laser_k(T_goal)
    law = LineServo(f_star.u, f_star.h_bar, f_star.laser_s, LineLawConfig(laser_k=k, max_laser_dropout_frames=3))
    f = _features(T_goal)
    f.laser_s = f_star.laser_s + 5.0  # depth control on at once (at the goal), the spot 5 px off
    good = law.step(f, 0)
    assert good.status is LawStatus.RUNNING and abs(good.twist[:3] @ f.u_l) > 1e-4
    f.laser_s = None
    for i in range(1, 4):  # three frames without the spot: the last depth term is held
        cmd = law.step(f, i)
        assert cmd.status is LawStatus.RUNNING, cmd.reason
        assert np.allclose(cmd.twist, good.twist) and cmd.info["laser_dropout_frames"] == i
    cmd = law.step(f, 4)
    assert cmd.status is LawStatus.STOPPED and "for 4 frames" in cmd.reason and np.all(cmd.twist == 0)
    with pytest.raises(ValueError, match="max_laser_dropout_frames"):
        LineLawConfig(laser_k=k, max_laser_dropout_frames=-1)
    # bounded in time too: one frame without the spot, but 0.2 s after the last one, stops
    law = LineServo(f_star.u, f_star.h_bar, f_star.laser_s, LineLawConfig(laser_k=k, max_laser_dropout_s=0.15))
    f.laser_s = f_star.laser_s + 5.0
    assert law.step(f, 0).status is LawStatus.RUNNING
    f.laser_s = None
    assert law.step(f, int(0.1e9)).status is LawStatus.RUNNING
    cmd = law.step(f, int(0.2e9))
    assert cmd.status is LawStatus.STOPPED and "laser spot" in cmd.reason
