"""servo.estimation and servo.virtual_parallax: exactness, the rebuilt eqs. (26)-(27), decomposition,
disambiguation, rho (34) and r (35), and the degenerate inputs."""

import dataclasses

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from servocell.servo import virtual_parallax as vpx
from servocell.servo.estimation import EstimationError, decompose_homography, estimate_displacement, rho_eq34_off_plane
from servocell.servo.geometry import (angle_between_deg, homogeneous, intrinsics_matrix, project, rotation_error_deg,
                            rotation_from_thetau)
from servocell.sim.two_view import K_DEFAULT, random_sample

K = intrinsics_matrix(800.0, 790.0, 330.0, 235.0)


def _scene(rng, planar=False, n=16, max_rot_deg=30.0, max_t=0.15):
    """Random object in front of the desired camera and a random displacement keeping it in front."""
    while True:
        Xs = rng.uniform(-0.15, 0.15, (n, 3))
        if planar:
            Xs[:, 2] = 0.0
        Xs += [0.0, 0.0, 0.6]
        R = rotation_from_thetau(np.radians(rng.uniform(-max_rot_deg, max_rot_deg, 3)))
        t = rng.uniform(-max_t, max_t, 3)
        X = Xs @ R.T + t
        if X[:, 2].min() > 0.15:
            return Xs, X, R, t


def _check_exact(d, R, t, X, Xs, method, t_is_direction=False):
    # the 7x7 normal matrix squares the conditioning of (26): in nearly degenerate draws its two
    # smallest eigenvalues are ~1e-9 apart, hence tolerances of ~1e-6 rather than 1e-12
    assert rotation_error_deg(R, d.R) < 1e-4, method
    assert angle_between_deg(d.t, t) < 1e-3, method
    assert np.allclose(d.rho(), X[:, 2] / Xs[:, 2], rtol=1e-5, atol=1e-9), method
    if t_is_direction:
        assert np.linalg.norm(d.t) == pytest.approx(1.0)


# --- exactness on noise-free data -------------------------------------------------------------


@given(seed=st.integers(0, 2**32 - 1), planar=st.booleans(), method=st.sampled_from(["hl", "vp"]))
@settings(max_examples=150, deadline=None)
def test_plane_methods_exact_without_noise(seed, planar, method):
    rng = np.random.default_rng(seed)
    Xs, X, R, t = _scene(rng, planar)
    d = estimate_displacement(project(X, K), project(Xs, K), K, method)
    _check_exact(d, R, t, X, Xs, method)
    # t is t/d*: d* is the distance from C* to the plane of the 3 reference points
    P = Xs[d.reference]
    d_star = float(d.n @ P[0])
    assert np.allclose(P @ d.n, d_star, atol=1e-9)  # the 3 reference points are on the plane n*
    assert np.allclose(d.t * d_star, t, atol=1e-6)
    assert d.r == pytest.approx(1.0 + float(d.n @ R.T @ d.t), rel=1e-7)  # eq. (35), with R^T (nearly degenerate draws: see _check_exact)


@given(seed=st.integers(0, 2**32 - 1))
@settings(max_examples=80, deadline=None)
def test_el_exact_without_noise(seed):
    rng = np.random.default_rng(seed)
    Xs, X, R, t = _scene(rng)
    d = estimate_displacement(project(X, K), project(Xs, K), K, "el")
    _check_exact(d, R, t, X, Xs, "el", t_is_direction=True)
    assert d.n is None and d.reference is None and d.r is None


@pytest.mark.parametrize("kind", ["planar", "final_position", "pure_rotation", "generic"])
@pytest.mark.parametrize("method", ["hl", "vp"])
def test_paper_scenarios_exact_without_noise(kind, method):
    rng = np.random.default_rng(7)
    for _ in range(20):
        s = random_sample(kind, 16, rng)
        d = estimate_displacement(s.p, s.p_star, s.K, method)
        assert rotation_error_deg(s.R, d.R) < 1e-5
        if np.linalg.norm(s.t) > 0:
            assert angle_between_deg(d.t, s.t) < 1e-4
        else:
            assert np.linalg.norm(d.t) < 1e-8
        assert np.allclose(d.rho(), s.X[:, 2] / s.X_star[:, 2], rtol=1e-7)
        assert d.rho(0) == pytest.approx(s.X[0, 2] / s.X_star[0, 2], rel=1e-7)


# --- the rebuilt measurement matrix (26) and system (27) -----------------------------------------


def _basis_points(rng, planar=False, n=12):
    Xs, X, R, t = _scene(rng, planar, n)
    p, ps = homogeneous(project(X, K)), homogeneous(project(Xs, K))
    ref = np.array([0, 1, 2])
    others = np.arange(3, n)
    pt = vpx.to_projective_basis(p, ref)[others]
    pst = vpx.to_projective_basis(ps, ref)[others]
    # true diagonal collineation: G~ = M^-1 G M* with G = K H K^-1 of the plane through points 0, 1, 2
    P = Xs[:3]
    nrm = np.cross(P[1] - P[0], P[2] - P[0])
    nrm /= np.linalg.norm(nrm)
    if nrm @ P[0] < 0:
        nrm = -nrm
    H = R + np.outer(t, nrm) / (nrm @ P[0])
    G = K @ H @ np.linalg.inv(K)
    Gt = np.linalg.inv(p[:3].T) @ G @ ps[:3].T
    return pt, pst, np.diag(Gt), Gt


def test_collineation_is_diagonal_in_the_reference_basis():
    pt, pst, g, Gt = _basis_points(np.random.default_rng(3))
    assert np.allclose(Gt - np.diag(g), 0.0, atol=1e-9 * np.abs(g).max())  # (15)


def test_measurement_rows_match_the_trilinear_expansion_and_vanish_at_the_true_g():
    rng = np.random.default_rng(4)
    pt, pst, g, _ = _basis_points(rng)
    C = vpx.hl_measurement_matrix(pt, pst)
    idx = vpx.triples(pt.shape[0])
    assert C.shape == (idx.shape[0], 7)
    for r in rng.choice(idx.shape[0], 10, replace=False):
        i, k, l = idx[r]
        row = vpx.hl_row_trilinear(pt[i], pt[k], pt[l], pst[i], pst[k], pst[l])
        assert np.allclose(C[r], row, atol=1e-12 * np.abs(row).max())
        # the row is the cubic |l_i l_k l_l| (25): evaluate at a random g directly
        h = rng.normal(size=3)
        lines = [np.cross(pt[j], h * pst[j]) for j in (i, k, l)]
        assert np.dot(C[r], vpx.monomials(h)) == pytest.approx(np.linalg.det(np.stack(lines, 1)), abs=1e-12)
    x = vpx.monomials(g)
    assert np.abs(C @ x).max() < 1e-9 * np.abs(C).max() * np.abs(x).max()  # (26) at the true g


def test_pure_cubes_vanish():
    pt, pst, _, _ = _basis_points(np.random.default_rng(5))
    for a in range(3):
        h = np.zeros(3)
        h[a] = 1.0
        lines = [np.cross(pt[j], h * pst[j]) for j in range(3)]
        assert abs(np.linalg.det(np.stack(lines, 1))) < 1e-14


def test_normal_matrix_by_cauchy_binet_equals_CtC():
    pt, pst, _, _ = _basis_points(np.random.default_rng(6), n=20)
    C = vpx.hl_measurement_matrix(pt, pst)
    N = vpx.hl_normal_matrix(pt, pst)
    assert np.allclose(N, C.T @ C, rtol=1e-9, atol=1e-12 * np.abs(C.T @ C).max())


@given(st.lists(st.floats(-5, 5).filter(lambda v: abs(v) > 1e-2), min_size=3, max_size=3))
@settings(max_examples=60, deadline=None)
def test_system_27_rows_vanish_and_give_back_g(gl):
    g = np.array(gl)
    x = vpx.monomials(g)
    assert np.allclose(vpx.g_from_monomials_matrix(x) @ g, 0.0, atol=1e-9 * np.abs(x).max())
    gh = vpx.g_from_monomials(x)
    assert np.allclose(np.cross(gh, g / np.linalg.norm(g)), 0.0, atol=1e-7)  # same direction


def test_degenerate_rows_have_the_appendix_pattern():
    """Planar object: every row is alpha [1/(gu^2 gv), -1/(gv^2 gu), -1/(gu^2 gw), 1/(gv^2 gw),
    1/(gw^2 gu), -1/(gw^2 gv), 0] (eqs. 28-30 / appendix) and C has rank 1."""
    pt, pst, g, _ = _basis_points(np.random.default_rng(8), planar=True)
    C = vpx.hl_measurement_matrix(pt, pst)
    gu, gv, gw = g
    pattern = np.array([1 / (gu**2 * gv), -1 / (gv**2 * gu), -1 / (gu**2 * gw), 1 / (gv**2 * gw),
                        1 / (gw**2 * gu), -1 / (gw**2 * gv), 0.0])
    for row in C[:20]:
        alpha = row[0] / pattern[0]
        assert np.allclose(row, alpha * pattern, atol=1e-9 * np.abs(row).max())
    s = np.linalg.svd(C, compute_uv=False)
    assert s[1] < 1e-9 * s[0]


# --- decomposition and disambiguation ---------------------------------------------------------


def test_decomposition_round_trip():
    rng = np.random.default_rng(9)
    for _ in range(50):
        R = rotation_from_thetau(rng.normal(size=3) * 0.5)
        n = np.array([0.0, 0.0, 1.0]) + 0.3 * rng.normal(size=3)
        n /= np.linalg.norm(n)
        td = rng.normal(size=3) * 0.2
        H = R + np.outer(td, n)
        # reference points on the plane n^T X = 1, in front of both cameras
        Xs = rng.uniform(-0.2, 0.2, (3, 3))
        Xs[:, 2] = (1.0 - Xs[:, :2] @ n[:2]) / n[2]
        X = Xs @ R.T + td
        if X[:, 2].min() < 0.1:
            continue
        sols = decompose_homography(H, X / X[:, 2:3], Xs / Xs[:, 2:3])
        assert 1 <= len(sols) <= 2
        assert min(rotation_error_deg(R, s[0]) + np.linalg.norm(s[1] - td) + np.linalg.norm(s[2] - n)
                   for s in sols) < 1e-6
        for Rs, ts, ns in sols:
            assert np.allclose(Rs + np.outer(ts, ns), H, atol=1e-9)


def test_first_call_uses_the_second_plane_on_non_planar_objects():
    rng = np.random.default_rng(10)
    for _ in range(30):
        Xs, X, R, t = _scene(rng)
        d = estimate_displacement(project(X, K), project(Xs, K), K, "hl")
        assert len(d.candidates) in (1, 2)
        if len(d.candidates) == 2:
            assert d.info["disambiguation"] == "other_planes"
            assert not set(d.info["other_references"][0]) & set(d.reference)  # a disjoint triple
        assert rotation_error_deg(R, d.R) < 1e-5


def test_previous_keeps_the_reference_and_the_branch_even_against_the_prior():
    """Planar object: the two decompositions are both physical. With previous= the loop keeps its
    branch; a misleading normal prior alone would pick the other one."""
    rng = np.random.default_rng(11)
    Xs, X, R, t = _scene(rng, planar=True)
    p, ps = project(X, K), project(Xs, K)
    d0 = estimate_displacement(p, ps, K, "hl")
    assert len(d0.candidates) == 2 and d0.info["disambiguation"] == "normal_prior"
    other = next(c for c in d0.candidates if rotation_error_deg(c[0], d0.R) > 1e-3)
    wrong = estimate_displacement(p, ps, K, "hl", normal_prior=other[2])
    assert rotation_error_deg(wrong.R, other[0]) < 1e-6
    # small motion further along, with the previous solution: stays on the true branch
    R2 = rotation_from_thetau(np.radians([1.0, -0.5, 0.7])) @ R
    t2 = t + np.array([0.003, -0.002, 0.004])
    X2 = Xs @ R2.T + t2
    d1 = estimate_displacement(project(X2, K), ps, K, "hl", previous=d0, normal_prior=other[2])
    assert d1.info["disambiguation"] == "previous"
    assert np.array_equal(d1.reference, d0.reference)
    assert rotation_error_deg(R2, d1.R) < 1e-5


def test_servo_like_sequence_never_jumps_with_noise():
    """A trajectory converging to the goal, 0.3 px noise: with previous= the estimate follows the
    truth continuously (no jump to the other decomposition)."""
    rng = np.random.default_rng(12)
    Xs, _, R0, t0 = _scene(rng, max_rot_deg=25)
    ps = project(Xs, K)
    prev = None
    from servocell.servo.geometry import thetau_from_rotation
    tu0 = thetau_from_rotation(R0)
    for s in np.linspace(1.0, 0.0, 30):
        R, t = rotation_from_thetau(s * tu0), s * t0
        X = Xs @ R.T + t
        p = project(X, K) + rng.normal(0, 0.3, (16, 2))
        d = estimate_displacement(p, ps + rng.normal(0, 0.3, (16, 2)), K, "hl", previous=prev)
        assert rotation_error_deg(R, d.R) < 6.0
        if prev is not None:  # the true motion per step is ~1 deg: no jump to the other branch
            assert rotation_error_deg(prev.R, d.R) < 8.0
            assert np.array_equal(d.reference, prev.reference)
        prev = d


# --- rho (34) and r (35) -------------------------------------------------------------------------


def test_rho_is_stable_at_convergence_where_eq34_is_not():
    rng = np.random.default_rng(13)
    Xs, _, _, _ = _scene(rng)
    ps = project(Xs, K)
    p = ps + rng.normal(0, 0.1, ps.shape)
    d = estimate_displacement(p, ps, K, "hl")
    assert np.allclose(d.rho(), 1.0, atol=0.02)  # R = I, t = 0: rho = 1 for every point
    m, ms = homogeneous(p) @ np.linalg.inv(K).T, homogeneous(ps) @ np.linalg.inv(K).T
    with np.errstate(invalid="ignore"):
        printed = rho_eq34_off_plane(d.R, np.zeros(3), m, ms)  # |[t]x R m*| / |[t]x m|: 0/0 at t = 0
    assert not np.any(np.isfinite(printed))
    assert np.all(np.isfinite(d.rho()))


def test_printed_eq34_first_case_is_inverted():
    """Eq. (34) as printed gives rho = (n^T m / n*^T m*) r on the plane; Z = d / n^T m gives the
    inverse ratio: rho = r n*^T m* / n^T m. Checked on exact data."""
    rng = np.random.default_rng(14)
    Xs, X, R, t = _scene(rng)
    d = estimate_displacement(project(X, K), project(Xs, K), K, "hl")
    i = d.reference[0]
    m, ms = X[i] / X[i, 2], Xs[i] / Xs[i, 2]
    n_cur = R @ d.n
    true_rho = X[i, 2] / Xs[i, 2]
    assert d.r * (ms @ d.n) / (m @ n_cur) == pytest.approx(true_rho, rel=1e-9)
    assert abs((m @ n_cur) / (ms @ d.n) * d.r - true_rho) > 1e-3


# --- accuracy with noise (the paper's claim, a fixed seed) -----------------------------------------


def test_hl_beats_el_at_the_final_position_with_noise():
    rng = np.random.default_rng(15)
    err = {"hl": [], "el": []}
    for _ in range(40):
        s = random_sample("final_position", 16, rng)
        p = s.p + rng.normal(0, 1.0, s.p.shape)
        ps = s.p_star + rng.normal(0, 1.0, s.p.shape)
        for method in err:
            err[method].append(rotation_error_deg(s.R, estimate_displacement(p, ps, s.K, method).R))
    assert np.mean(err["hl"]) * 5 < np.mean(err["el"])


# --- bad input ---------------------------------------------------------------------------------


def _good():
    rng = np.random.default_rng(16)
    Xs, X, R, t = _scene(rng)
    return project(X, K), project(Xs, K)


@pytest.mark.parametrize("method", ["hl", "vp", "el"])
def test_bad_inputs_raise_clear_errors(method):
    p, ps = _good()
    with pytest.raises(EstimationError, match="at least 8"):
        estimate_displacement(p[:7], ps[:7], K, method)
    with pytest.raises(EstimationError, match="same shape"):
        estimate_displacement(p, ps[:-1], K, method)
    with pytest.raises(EstimationError, match=r"\(n, 2\)"):
        estimate_displacement(p.ravel(), ps.ravel(), K, method)
    bad = p.copy()
    bad[3, 1] = np.nan
    with pytest.raises(EstimationError, match=r"non-finite.*\[3\]"):
        estimate_displacement(bad, ps, K, method)
    bad[3, 1] = np.inf
    with pytest.raises(EstimationError, match="non-finite"):
        estimate_displacement(bad, ps, K, method)
    Ks = K.copy()
    Ks[1, 1] = 0.0
    with pytest.raises(EstimationError, match="singular"):
        estimate_displacement(p, ps, Ks, method)
    with pytest.raises(EstimationError, match=r"\(3, 3\)"):
        estimate_displacement(p, ps, K[:2], method)


@pytest.mark.parametrize("method", ["hl", "vp"])
def test_collinear_points_raise(method):
    x = np.linspace(50, 600, 12)
    p = np.stack([x, 0.5 * x + 10], 1)
    ps = np.stack([x, 0.4 * x + 30], 1)
    with pytest.raises(EstimationError, match="collinear"):
        estimate_displacement(p, ps, K, method)


def test_unknown_method_and_degenerate_el():
    p, ps = _good()
    with pytest.raises(EstimationError, match="unknown method"):
        estimate_displacement(p, ps, K, "nl")
    rng = np.random.default_rng(17)
    Xs, X, R, t = _scene(rng, planar=True)
    with pytest.raises(EstimationError, match="degenerate"):
        estimate_displacement(project(X, K), project(Xs, K), K, "el")
    # pure rotation: degenerate for el, exact for hl
    Xs, X, R, _ = _scene(rng)
    Xr = Xs @ R.T
    with pytest.raises(EstimationError, match="degenerate"):
        estimate_displacement(project(Xr, K), project(Xs, K), K, "el")
    d = estimate_displacement(project(Xr, K), project(Xs, K), K, "hl")
    assert rotation_error_deg(R, d.R) < 1e-6 and np.linalg.norm(d.t) < 1e-8


def test_results_never_contain_nan_on_random_noisy_input():
    rng = np.random.default_rng(18)
    for _ in range(100):
        p = rng.uniform(0, 640, (10, 2))
        ps = rng.uniform(0, 640, (10, 2))
        for method in ("hl", "vp", "el"):
            try:
                d = estimate_displacement(p, ps, K_DEFAULT, method)
            except EstimationError:
                continue
            assert np.all(np.isfinite(d.R)) and np.all(np.isfinite(d.t)) and np.all(np.isfinite(d.rho()))


# --- maximum-likelihood refinement (servo.refine) ----------------------------------------------------


@pytest.mark.parametrize("planar", [False, True])
def test_refinement_keeps_exact_solutions_exact(planar):
    rng = np.random.default_rng(19)
    for _ in range(10):
        Xs, X, R, t = _scene(rng, planar)
        d = estimate_displacement(project(X, K), project(Xs, K), K, "hl", refine=True)
        _check_exact(d, R, t, X, Xs, "hl+ml")
        assert d.info["refined"] and d.info["refine_rms_px"] < 1e-6
        assert np.allclose(d.H, d.R + np.outer(d.t, d.n), atol=1e-9)


def test_refinement_beats_linear_hl_on_generic_displacements():
    rng = np.random.default_rng(20)
    err = {False: [], True: []}
    for _ in range(40):
        s = random_sample("generic", 16, rng)
        p = s.p + rng.normal(0, 1.0, s.p.shape)
        ps = s.p_star + rng.normal(0, 1.0, s.p.shape)
        for refine in err:
            d = estimate_displacement(p, ps, s.K, "hl", refine=refine)
            assert np.all(np.isfinite(d.rho())) and np.all(np.isfinite(d.t))
            err[refine].append(rotation_error_deg(s.R, d.R))
    assert np.mean(err[True]) < 0.6 * np.mean(err[False])


@pytest.mark.parametrize("kind", ["final_position", "pure_rotation", "planar"])
def test_hl_stays_right_when_nearly_degenerate_at_low_noise(kind, monkeypatch):
    """Near t = 0 (the goal of a servo task) or a planar object, with the centroid noise of the
    simulated cell (0.02 px), C^T C is nearly but not exactly rank one: the generic branch's g is
    fitted to the noise (mean rotation error 8-10 deg over 200 samples, up to 100 deg), while the
    closed form of the degenerate case is right; the estimator keeps whichever explains the points."""
    def run():
        rng = np.random.default_rng(7)
        errs = []
        for _ in range(40):
            s = random_sample(kind, 12, rng)
            p, ps = s.p + rng.normal(0, 0.02, s.p.shape), s.p_star + rng.normal(0, 0.02, s.p.shape)
            errs.append(rotation_error_deg(estimate_displacement(p, ps, s.K, "hl").R, s.R))
        return np.array(errs)

    errs = run()
    assert errs.max() < 1.0, errs
    # the same samples with the generic branch only: this test would catch the old behaviour (on the
    # numpy reference path, whose steps can be patched; the compiled one matches it, see below)
    from servocell.servo import estimation

    monkeypatch.setattr(estimation, "COMPILED", False)
    assert run().max() < 1.0
    solve = vpx.solve_diagonal_collineation
    monkeypatch.setattr(vpx, "solve_diagonal_collineation", lambda N: solve(N, near_degenerate_ratio=0.0))
    assert run().mean() > 2.0


# --- cross-check against OpenCV ------------------------------------------------------------------


@pytest.mark.parametrize("planar_tilted", [False, True])
def test_decomposition_matches_opencv_on_exact_poses(planar_tilted):
    """homography_solutions gives the same four (R, t/d*, n*) as cv2.decomposeHomographyMat for exact
    homographies of physical poses (random poses, and planar objects seen from a tilted camera), and
    OpenCV's rotations are orthonormal there (an earlier claim of docs/estimation.md that they were
    not did not reproduce)."""
    import cv2

    from servocell.servo.estimation import homography_solutions, normalise_homography

    rng = np.random.default_rng(31 + planar_tilted)
    checked = 0
    while checked < 60:
        Xs, X, R, t = _scene(rng, planar=True, n=4, max_rot_deg=50.0 if planar_tilted else 30.0)
        if planar_tilted:  # tilt the object's plane: n* away from the optical axis
            Rt = rotation_from_thetau(np.radians(rng.uniform(-50, 50, 3)))
            c = np.array([0.0, 0.0, 0.6])
            Xs = (Xs - c) @ Rt.T + c
            X = Xs @ R.T + t
            if X[:, 2].min() < 0.15 or Xs[:, 2].min() < 0.15:
                continue
        n_star = np.cross(Xs[1] - Xs[0], Xs[2] - Xs[0])
        n_star /= np.linalg.norm(n_star)
        if n_star @ Xs[0] < 0:
            n_star = -n_star
        d_star = float(n_star @ Xs[0])
        m, ms = X / X[:, 2:3], Xs / Xs[:, 2:3]
        H = normalise_homography(R + np.outer(t, n_star) / d_star, m, ms)
        ours = homography_solutions(H)
        G = K @ H @ np.linalg.inv(K)
        _, Rs, ts, ns = cv2.decomposeHomographyMat(G, K)
        assert len(Rs) == len(ours) == 4
        for Rc in Rs:
            assert np.abs(Rc @ Rc.T - np.eye(3)).max() < 1e-6
        for Ro, to, no in ours:
            # OpenCV's normal can come with the opposite sign convention for (t, n): compare t n^T too
            dist = [rotation_error_deg(Ro, Rc) + np.abs(np.outer(to, no) - np.outer(tc.ravel(), nc.ravel())).max()
                    for Rc, tc, nc in zip(Rs, ts, ns)]
            assert min(dist) < 1e-5, dist
        # the true pose is among them
        assert min(rotation_error_deg(R, Ro) + np.linalg.norm(to - t / d_star) for Ro, to, _ in ours) < 1e-5
        # the physical ones (points in front of both cameras): the same as OpenCV's visibility filter,
        # the true pose among them, in the numpy and the compiled decomposition
        from servocell.servo import homography_jit
        from servocell.servo.estimation import decompose_homography

        phys = decompose_homography(H, m, ms)
        keep = cv2.filterHomographyDecompByVisibleRefpoints(Rs, ns, ms[:, None, :2].astype(np.float32),
                                                            m[:, None, :2].astype(np.float32))
        kept = [] if keep is None else [int(k) for k in np.asarray(keep).ravel()]
        assert len(kept) == len(phys)
        for k in kept:
            tn = np.outer(ts[k].ravel(), ns[k].ravel())
            assert min(rotation_error_deg(Rs[k], Ro) + np.abs(np.outer(to, no) - tn).max()
                       for Ro, to, no in phys) < 1e-5
        assert min(rotation_error_deg(R, Ro) for Ro, _, _ in phys) < 1e-5
        Rj, _, _, count = homography_jit.decompose(np.ascontiguousarray(H), np.ascontiguousarray(m[:3]),
                                                   np.ascontiguousarray(ms[:3]))
        assert min(rotation_error_deg(R, Rj[i]) for i in range(count)) < 1e-5
        checked += 1


# --- the refinement's convergence, against scipy ------------------------------------------------


def _hl_start(p, ps, K):
    """HL's solution and the refinement's start of servo.estimation (d* = 1 units)."""
    from servocell.servo.estimation import _rho_beta

    d = estimate_displacement(p, ps, K, "hl")
    Kinv = np.linalg.inv(K)
    m, ms = homogeneous(p) @ Kinv.T, homogeneous(ps) @ Kinv.T
    _, beta = _rho_beta(d.H, d.R, d.t, d.n, m, ms)
    w0 = np.maximum(ms @ d.n + beta, 1e-3 * max(float(np.median(ms @ d.n)), 1e-6))
    return d, w0


def test_refinement_jacobian_blocks_match_finite_differences():
    from servocell.servo.refine import _blocks, _residuals

    rng = np.random.default_rng(40)
    s = random_sample("generic", 10, rng)
    Kinv = np.linalg.inv(s.K)
    ms = homogeneous(s.p_star + rng.normal(0, 2, s.p.shape)) @ Kinv.T
    w = 1.0 / s.X_star[:, 2] * rng.uniform(0.8, 1.2, 10)
    K2, c = s.K[:2, :2], s.K[:2, 2]
    q, rc, _ = _residuals(s.R, s.t, ms, w, s.p, s.p_star, K2, c)
    A, B = _blocks(s.R, s.t, ms, w, q, K2, True)
    eps = 1e-7
    for k in range(6):
        d = np.zeros(6)
        d[k] = eps
        R2, t2 = rotation_from_thetau(d[:3]) @ s.R, s.t + d[3:]
        num = (_residuals(R2, t2, ms, w, s.p, s.p_star, K2, c)[1] - rc) / eps
        assert np.allclose(num, A[:, :, k], rtol=1e-4, atol=1e-3), k
    for k in range(3):
        ms2, w2 = ms.copy(), w.copy()
        if k < 2:
            ms2[:, k] += eps
        else:
            w2 += eps
        num = (_residuals(s.R, s.t, ms2, w2, s.p, s.p_star, K2, c)[1] - rc) / eps
        assert np.allclose(num, B[:, :, k], rtol=1e-4, atol=1e-2), k


def test_refinement_converges_to_scipys_cost():
    """From HL's start on generic scenes at 1 px: the cost within 1 % of scipy's least_squares (trf,
    analytic Jacobian, positive depths) in at least 95 % of the runs (here 19 of 20), every run
    stopped by a convergence test, not the iteration cap (bench/estimation.py: the full figure)."""
    from servocell.servo.refine import refine_two_view, refine_two_view_scipy

    rng = np.random.default_rng(41)
    ratios = []
    for _ in range(20):
        s = random_sample("generic", 16, rng)
        p, ps = s.p + rng.normal(0, 1, s.p.shape), s.p_star + rng.normal(0, 1, s.p.shape)
        d, w0 = _hl_start(p, ps, s.K)
        *_, info = refine_two_view(p, ps, s.K, d.R, d.t, w0)
        *_, ref = refine_two_view_scipy(p, ps, s.K, d.R, d.t, w0)
        assert info["converged"] and info["reason"] != "max_iterations", info
        ratios.append(info["cost"] / ref["cost"])
    assert np.sum(np.array(ratios) <= 1.01) >= 19, ratios


def test_refinement_rejects_bad_depths_and_keeps_them_positive():
    from servocell.servo.refine import refine_two_view

    rng = np.random.default_rng(42)
    s = random_sample("generic", 12, rng)
    with pytest.raises(ValueError, match="inv_depth must be positive"):
        refine_two_view(s.p, s.p_star, s.K, s.R, s.t, np.r_[-1.0, np.ones(11)])
    p, ps = s.p + rng.normal(0, 3, s.p.shape), s.p_star + rng.normal(0, 3, s.p.shape)
    R, t, ms, w, info = refine_two_view(p, ps, s.K, np.eye(3), s.t * 0.1, np.full(12, 0.2))
    assert np.all(w > 0) and np.all((ms @ R.T + w[:, None] * t)[:, 2] > 0) and info["converged"]


@pytest.mark.parametrize("kind", ["final_position", "pure_rotation"])
def test_default_estimator_beats_the_dlt_homography_near_the_goal(kind):
    """At t = 0 the refinement keeps the rotation-only model (F-test) and its R is at least as good as
    the nearest rotation of OpenCV's DLT homography (bench/estimation.py: the full tables)."""
    import cv2

    rng = np.random.default_rng(43)
    ours, dlt, models = [], [], []
    for _ in range(25):
        s = random_sample(kind, 16, rng)
        p, ps = s.p + rng.normal(0, 1, s.p.shape), s.p_star + rng.normal(0, 1, s.p.shape)
        d = estimate_displacement(p, ps, s.K, "hl", refine=True)
        models.append(d.info["model"])
        ours.append(rotation_error_deg(s.R, d.R))
        G, _ = cv2.findHomography(ps, p, 0)
        U, _, Vt = np.linalg.svd(np.linalg.inv(s.K) @ G @ s.K)
        dlt.append(rotation_error_deg(s.R, U @ np.diag([1, 1, np.linalg.det(U @ Vt)]) @ Vt))
    assert models.count("rotation") >= 20, models
    assert np.mean(ours) <= np.mean(dlt), (np.mean(ours), np.mean(dlt))


def test_default_estimator_keeps_the_general_model_for_generic_displacements():
    rng = np.random.default_rng(44)
    ours, el = [], []
    for _ in range(25):
        s = random_sample("generic", 16, rng)
        p, ps = s.p + rng.normal(0, 1, s.p.shape), s.p_star + rng.normal(0, 1, s.p.shape)
        d = estimate_displacement(p, ps, s.K, "hl", refine=True)
        assert d.info["model"] == "general"
        ours.append(rotation_error_deg(s.R, d.R))
        el.append(rotation_error_deg(s.R, estimate_displacement(p, ps, s.K, "el").R))
    assert np.mean(ours) <= np.mean(el) and np.median(ours) <= np.median(el)


def test_servo_loop_warm_start_agrees_with_the_full_path_and_falls_back():
    """previous= a refined estimate: the ML fit starts from it (HL not recomputed) and ends where the
    full path (HL + refinement) ends; a previous estimate of another scene is not used as a start."""
    rng = np.random.default_rng(45)
    s = random_sample("generic", 16, rng)
    ps = s.p_star + rng.normal(0, 0.2, s.p.shape)
    prev = estimate_displacement(s.p + rng.normal(0, 0.2, s.p.shape), ps, s.K, "hl", refine=True)
    for _ in range(5):
        p = s.p + rng.normal(0, 0.2, s.p.shape)
        warm = estimate_displacement(p, ps, s.K, "hl", previous=prev, refine=True)
        full = estimate_displacement(p, ps, s.K, "hl", refine=True)
        assert warm.info["warm_start"] and "warm_start" not in full.info
        assert rotation_error_deg(warm.R, full.R) < 0.05
        assert abs(warm.info["refine_rms_px"] - full.info["refine_rms_px"]) < 0.01
        assert np.array_equal(warm.reference, prev.reference)
        prev = warm
    other = random_sample("generic", 16, rng)
    d = estimate_displacement(other.p, other.p_star, other.K, "hl", previous=prev, refine=True)
    assert "warm_start" not in d.info  # the full path ran (its branch is still the one nearest previous)


def test_servo_loop_skips_the_rotation_fit_far_from_the_goal_and_refits_it():
    from servocell.servo.estimation import ROTATION_REFIT_FRAMES

    rng = np.random.default_rng(46)
    s = random_sample("generic", 16, rng)
    ps = s.p_star + rng.normal(0, 0.2, s.p.shape)
    d = estimate_displacement(s.p + rng.normal(0, 0.2, s.p.shape), ps, s.K, "hl", refine=True)
    carried = []
    for _ in range(ROTATION_REFIT_FRAMES + 2):
        d = estimate_displacement(s.p + rng.normal(0, 0.2, s.p.shape), ps, s.K, "hl", previous=d, refine=True)
        assert d.info["model"] == "general"
        carried.append(d.info["rotation_model_carried"])
    assert carried[:ROTATION_REFIT_FRAMES] == [True] * ROTATION_REFIT_FRAMES
    assert carried[ROTATION_REFIT_FRAMES] is False  # refitted after ROTATION_REFIT_FRAMES frames


@pytest.mark.parametrize("kind", ["generic", "final_position", "pure_rotation", "planar"])
def test_compiled_refinement_matches_the_numpy_reference(kind):
    """servo.refine_jit's kernel and refine.py's numpy loop: the same iterations (count and stop
    reason), the same minimum to rounding, for both models and a given m_star start."""
    from servocell.servo.refine import refine_two_view

    rng = np.random.default_rng(47)
    for _ in range(6):
        s = random_sample(kind, int(rng.integers(8, 40)), rng)
        p, ps = s.p + rng.normal(0, 1, s.p.shape), s.p_star + rng.normal(0, 1, s.p.shape)
        d, w0 = _hl_start(p, ps, s.K)
        ms0 = homogeneous(ps + rng.normal(0, 0.5, ps.shape)) @ np.linalg.inv(s.K).T
        for translation, m_star in ((True, None), (False, None), (True, ms0)):
            kw = {"translation": translation, "m_star": m_star}
            ref = refine_two_view(p, ps, s.K, d.R, d.t, w0, compiled=False, **kw)
            out = refine_two_view(p, ps, s.K, d.R, d.t, w0, compiled=True, **kw)
            a, b = ref[4], out[4]
            assert (a["iterations"], a["reason"]) == (b["iterations"], b["reason"])
            assert b["cost"] == pytest.approx(a["cost"], rel=1e-9)
            assert np.abs(out[0] - ref[0]).max() < 1e-8  # R
            for x, y in zip(out[1:4], ref[1:4]):  # t, m*, w (w and t in the same gauge)
                assert np.allclose(x, y, rtol=1e-7, atol=1e-10)


# --- the compiled HL (servo.homography_jit) against the numpy reference ---------------------------


def test_compiled_small_eigen_and_svd_match_lapack():
    from servocell.servo.homography_jit import eigh_jacobi, svd3

    rng = np.random.default_rng(48)
    for n in (3, 7):
        for scale in (1.0, 1e-6):
            B = rng.normal(size=(n, n)) * np.r_[np.ones(n - 2), scale, scale ** 2]  # PSD, small eigenvalues
            A = B @ B.T
            evals, V = eigh_jacobi(A)
            ref = np.linalg.eigvalsh(A)
            assert np.allclose(evals, ref, rtol=1e-9, atol=1e-14 * ref[-1])
            assert np.allclose(V.T @ V, np.eye(n), atol=1e-13)
            assert np.allclose(A @ V, V * evals, atol=1e-12 * ref[-1])
    for _ in range(50):
        H = rng.normal(size=(3, 3))
        U, s, Vt = svd3(H)
        assert np.allclose(s, np.linalg.svd(H, compute_uv=False), rtol=1e-12)
        assert np.allclose((U * s) @ Vt, H, atol=1e-13) and np.allclose(Vt @ Vt.T, np.eye(3), atol=1e-13)


def test_compiled_hl_pieces_match_the_numpy_reference():
    """hl_collineation, reference_triples and decompose against virtual_parallax / estimation's numpy
    functions on generic noisy scenes (well conditioned: tight tolerances)."""
    from servocell.servo import estimation as est
    from servocell.servo import homography_jit as hj

    rng = np.random.default_rng(49)
    for _ in range(20):
        s = random_sample("generic", int(rng.integers(8, 30)), rng)
        p, ps = s.p + rng.normal(0, 1, s.p.shape), s.p_star + rng.normal(0, 1, s.p.shape)
        refs, count = hj.reference_triples(p, ps, vpx.triples(p.shape[0]), est.EXTRA_PLANES, est.TOP_TRIPLES,
                                           est.COLLINEAR_QUALITY)
        scores = est.reference_scores(p, ps)
        first = est.choose_reference(p, ps, scores)
        expected = [first] + est.other_references(p, ps, first, scores, est.EXTRA_PLANES)
        assert count == len(expected) and np.array_equal(refs[:count], np.array(expected))
        p_h, ps_h = homogeneous(p), homogeneous(ps)
        G, _, status, _ = hj.hl_collineation(p_h, ps_h, refs[0])
        g, _ = vpx.hl_diagonal_collineation(p_h, ps_h, refs[0])
        G_ref = (p_h[refs[0]].T * g) @ np.linalg.inv(ps_h[refs[0]].T)
        assert status == hj.GENERIC
        G, G_ref = G / np.linalg.norm(G), G_ref / np.linalg.norm(G_ref)
        # C^T C squares the conditioning of (26) (see _check_exact): 1e-7 rather than 1e-12
        assert min(np.abs(G - G_ref).max(), np.abs(G + G_ref).max()) < 1e-7
        Kinv = np.linalg.inv(s.K)
        m, ms = p_h @ Kinv.T, ps_h @ Kinv.T
        ref = refs[0]
        H = est.normalise_homography(Kinv @ G_ref @ s.K, m[ref], ms[ref])
        Rs, ts, ns, k = hj.decompose(H, m[ref], ms[ref])
        sols = est.decompose_homography(H, m[ref], ms[ref])
        assert k == len(sols)
        for R, t, n in sols:  # the same set (the order may differ with the SVD's signs)
            assert min(np.abs(R - Rs[i]).max() + np.abs(t - ts[i]).max() + np.abs(n - ns[i]).max()
                       for i in range(k)) < 1e-9


@pytest.mark.parametrize("kind", ["generic", "final_position", "pure_rotation", "planar"])
def test_compiled_estimator_matches_the_numpy_reference(kind, monkeypatch):
    """estimate_displacement with the compiled kernels (the default) and with the numpy reference
    (COMPILED = False): the same solution to rounding for generic scenes; in the (nearly) degenerate
    ones the 7 x 7 eigenvector is ill-conditioned (its two smallest eigenvalues close), so the two
    agree to well under the estimate's own error, and are as accurate as each other."""
    from servocell.servo import estimation as est

    rng = np.random.default_rng(50)
    tol = 1e-6 if kind == "generic" else 0.05
    errs = {True: [], False: []}
    models = set()
    for i in range(12):
        s = random_sample(kind, 16, rng)
        noise = (1.0, 0.2, 0.02)[i % 3]
        p, ps = s.p + rng.normal(0, noise, s.p.shape), s.p_star + rng.normal(0, noise, s.p.shape)
        out = {}
        for compiled in (True, False):
            monkeypatch.setattr(est, "COMPILED", compiled)
            out[compiled] = [estimate_displacement(p, ps, s.K, "hl"),
                             estimate_displacement(p, ps, s.K, "hl", refine=True)]
        for a, b in zip(out[True], out[False]):
            assert rotation_error_deg(a.R, b.R) < tol, (i, noise)
            assert a.info.get("model") == b.info.get("model")
            models.add(a.info.get("model"))
        for c in (True, False):
            errs[c].append(rotation_error_deg(out[c][0].R, s.R))
        p2 = s.p + rng.normal(0, noise, s.p.shape)
        for refine, k in ((True, 1), (False, 0)):  # the servo loop's call, with and without the refinement
            loop = {}
            for compiled in (True, False):
                monkeypatch.setattr(est, "COMPILED", compiled)
                loop[compiled] = estimate_displacement(p2, ps, s.K, "hl", previous=out[compiled][k],
                                                       refine=refine)
            assert rotation_error_deg(loop[True].R, loop[False].R) < tol
            assert loop[True].info["disambiguation"] == loop[False].info["disambiguation"]
            assert loop[True].info.get("model") == loop[False].info.get("model")
            models.add(loop[True].info.get("model"))
            if kind == "generic":
                assert np.allclose(loop[True].rho(), loop[False].rho(), rtol=1e-6)
    assert np.mean(errs[True]) <= 1.1 * np.mean(errs[False]) + 1e-9
    if kind == "planar":  # the plane model's branch ran in both paths (and agreed, above)
        assert "homography" in models, models


@pytest.mark.parametrize("kind", ["planar", "generic", "pure_rotation"])
def test_compiled_plane_model_matches_the_numpy_reference(kind, monkeypatch):
    """servo.estimation._homography_model (the refinement's plane model) compiled (ls_homography's G,
    plane_model) and by numpy (OpenCV's findHomography): the same least-squares minimum, so the same
    solution where the model is used (a plane, no parallax: OpenCV stops after 10 LM iterations in a
    flat valley, hence 1e-5 on the unit normal rather than rounding), chosen by the normal prior (a first call) and nearest a previous
    solution (the servo loop); on a generic scene (never the plane model there) the same rms."""
    from servocell.servo import estimation as est

    rng = np.random.default_rng(51)
    for _ in range(4):
        s = random_sample(kind, int(rng.integers(8, 30)), rng)
        p, ps = s.p + rng.normal(0, 0.5, s.p.shape), s.p_star + rng.normal(0, 0.5, s.p.shape)
        d = estimate_displacement(p, ps, s.K, "hl")
        for prior, near in ((d.n, None), (None, (d.R, d.t, d.n))):
            out = {}
            for compiled in (True, False):
                monkeypatch.setattr(est, "COMPILED", compiled)
                out[compiled] = est._homography_model(p, ps, s.K, d.reference, near, prior)
            a, b = out[True], out[False]
            assert a is not None and b is not None
            assert a[5] <= b[5] * (1 + 1e-9) + 1e-12  # converged at least as far as OpenCV
            if kind == "generic":
                assert a[5] == pytest.approx(b[5], rel=1e-3)
                continue
            assert a[5] == pytest.approx(b[5], rel=1e-6)
            for x, y in zip(a[:5], b[:5]):  # R, t, n, H, rho
                assert np.allclose(x, y, rtol=1e-4, atol=1e-5)


# --- the warm-up and the implementation switch ------------------------------------------------------


def test_no_estimate_compiles_after_the_warm_up():
    """warm_up compiles (or loads) every kernel a servo loop calls: afterwards, estimates of every kind
    (point counts, scenes, refinement on / off, first and loop calls, inputs as lists, float32,
    strided views) add no compiled specialisation, so no servo frame waits on a compile."""
    from servocell.servo import estimation as est

    if not est.COMPILED:
        pytest.skip("numba not installed")
    est.warm_up()
    assert est.kernels_cached()
    before = [len(f.signatures) for f in est._kernels()]
    assert all(n >= 1 for n in before), before
    rng = np.random.default_rng(52)
    for kind in ("generic", "planar", "pure_rotation", "final_position"):
        for n in (8, 16, 30):
            s = random_sample(kind, n, rng)
            p, ps = s.p + rng.normal(0, 0.3, s.p.shape), s.p_star + rng.normal(0, 0.3, s.p.shape)
            for refine in (True, False):
                d = estimate_displacement(p.tolist(), ps.astype(np.float32), s.K, "hl", refine=refine)
                wide = np.zeros((n, 4))
                wide[:, ::2] = p + rng.normal(0, 0.3, p.shape)
                for _ in range(3):
                    d = estimate_displacement(wide[:, ::2], ps, s.K, "hl", previous=d, refine=refine)
    assert [len(f.signatures) for f in est._kernels()] == before


def test_the_implementation_switch(monkeypatch):
    from servocell.cell.config import ServoSection
    from servocell.servo import estimation as est

    monkeypatch.setattr(est, "COMPILED", est.COMPILED)  # restored after the test
    with pytest.raises(ValueError, match="estimator implementation must be one of compiled, numpy"):
        est.set_implementation("fortran")
    est.set_implementation("numpy")
    assert not est.COMPILED and est.kernels_cached() and est.warm_up() == 0.0
    assert ServoSection(estimator_impl="numpy").params().estimator_impl == "numpy"
    with pytest.raises(ValueError, match="estimator_impl"):
        ServoSection(estimator_impl="fortran")


def test_a_first_fit_in_the_ambiguitys_basin_is_refitted_from_the_el_solution(monkeypatch):
    # the law's first call on cloud 45 of bench/servo_clouds.py (seed 0; tests/data): HL's solution starts
    # the general fit in a wrong basin (0.90 px rms, where the fit from EL's ends at 0.057 px); the F-test
    # then kept the rotation-only model and the loop servoed to a false equilibrium 8.3 px from the goal
    import json
    from pathlib import Path

    import servocell.servo.estimation as est

    data = json.loads((Path(__file__).parent / "data" / "cloud45_first_frame.json").read_text())
    p, ps, K = (np.array(data[k]) for k in ("p", "p_star", "K_hat"))
    R_true = rotation_from_thetau(np.array(data["true_thetau_rad"])).T  # the history's is F* seen from F
    for impl in ("numpy", "compiled"):
        monkeypatch.setattr(est, "RESTART_RMS_PX", 0.5)
        est.set_implementation(impl)
        try:
            d = estimate_displacement(p, ps, K, refine=True)
            monkeypatch.setattr(est, "RESTART_RMS_PX", np.inf)  # no restart: HL's basin
            d_hl = estimate_displacement(p, ps, K, refine=True)
        finally:
            est.set_implementation("compiled")
        assert d.info["general_start"] == "el" and d.info["model"] == "general", impl
        assert d.info["ml_state"]["rms_px"] < 0.1 and d.info["general_from_hl_rms_px"] > 0.5, impl
        assert d_hl.info["model"] == "rotation" and d_hl.info["ml_state"]["rms_px"] > 0.5, impl
        # closer to the truth (K_hat is coarse: focal +20 %, principal point at the centre)
        assert rotation_error_deg(d.R, R_true) < rotation_error_deg(d_hl.R, R_true) - 1.0, impl


def test_the_warm_fit_falls_back_to_the_full_solve_against_the_last_full_solves_rms():
    # a warm fit that creeps out of its minimum never grows 50 % from one frame to the next: it is also
    # compared with the rms of the last full solve, carried in ml_state
    rng = np.random.default_rng(11)
    Xs, X, R, t = _scene(rng)
    ps = project(Xs, K)
    p = project(X, K) + rng.normal(0, 0.2, (Xs.shape[0], 2))
    d0 = estimate_displacement(p, ps, K, refine=True)
    assert "warm_start" not in d0.info
    p1 = p + rng.normal(0, 0.2, p.shape)
    state = dict(d0.info["ml_state"], rms_px=50.0)  # the last frame's rms alone would accept anything
    prev = dataclasses.replace(d0, info=dict(d0.info, ml_state=state))
    d1 = estimate_displacement(p1, ps, K, previous=prev, refine=True)
    assert d1.info.get("warm_start") and d1.info["ml_state"]["rms_full_px"] == 50.0  # the full solve's, carried
    state["rms_full_px"] = 1e-3  # the full solve's, far below what the noise leaves
    d2 = estimate_displacement(p1, ps, K, previous=prev, refine=True)
    assert not d2.info.get("warm_start") and "rms_full_px" not in d2.info["ml_state"]  # a new reference
