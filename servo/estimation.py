"""Camera displacement between the current and the desired image ([MC00] sections 3-4).

    estimate_displacement(p, p_star, K, method="hl", previous=None) -> Displacement

Convention: X = R X* + t (current frame F, desired F*), p ~ G p*, H = K^-1 G K = R + t n*^T / d*.

* ``"hl"``  -- the paper's algorithm: homography of the virtual plane through the three reference
  points that maximise the triangle area in both images (section 4.2), decomposed into
  (R, t/d*, n*) (section 4.3). ``t`` is t/d*.
* ``"vp"``  -- the virtual parallax algorithm of Boufama & Mohr (section 3.2.2, 4 reference points,
  6 unknowns); the homography is taken from it and decomposed the same way. ``t`` is t/d*.
* ``"el"``  -- normalised eight-point fundamental matrix (Hartley 1997), E = K^T F K (18), then
  R and the direction of t (Tsai-Huang via OpenCV's recoverPose, which also picks the solution
  with the points in front of both cameras). ``t`` is a unit vector.

Disambiguation (section 4.3): without ``previous``, the decomposition's two physical solutions are
told apart with a second reference plane (the common solution wins) and the visibility of the
points; with ``previous`` (the last Displacement of the servo loop), its reference points are kept
and the solution nearest to it is chosen, so the loop never jumps between solutions.

``"hl"`` and the refinement run in compiled kernels (servo.homography_jit, servo.refine_jit; numba);
the numpy functions of this module, servo.virtual_parallax and servo.refine are the reference they
are tested against (``set_implementation("numpy")`` runs them). Nothing is compiled at import: the
kernels compile at their first call, or load from numba's cache after the first run on a machine;
:func:`warm_up` makes those first calls, so that a servo loop calls it before its first frame
(:func:`kernels_cached` says whether it will compile).
"""

from __future__ import annotations

import functools
import importlib.util
import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.special import (
    fdtri,  # at import: scipy.stats took 0.7 s in the servo loop's first step
)
from servocell.servo import virtual_parallax as vpx
from servocell.servo.geometry import cross3, homogeneous, rotation_angle, skew
from servocell.servo.refine import LAMBDA_MIN, REASONS, W_FLOOR, refine_two_view

METHODS = ("hl", "vp", "el")
MIN_POINTS = 8
# A triple whose triangle "quality" 4 sqrt(3) area / (a^2 + b^2 + c^2) (1 = equilateral, 0 = collinear)
# is below this in either image is treated as collinear.
COLLINEAR_QUALITY = 1e-3
_I3 = np.eye(3)
# Reference triples are searched among the TOP_TRIPLES largest triangles.
TOP_TRIPLES = 512
# Disambiguation at the first call: the rotations of the two candidates are compared with those of
# EXTRA_PLANES other reference planes; when their disagreements differ by less than
# AMBIGUITY_RATIO x + AMBIGUITY_RAD (radians) the two are indistinguishable (planar object).
EXTRA_PLANES = 3
AMBIGUITY_RATIO = 1.0
AMBIGUITY_RAD = 1e-6
# The refinement keeps the rotation-only model (t = 0) unless the general one explains the points
# better at this level of the F-test (_refine_plane_solution).
ROTATION_MODEL_LEVEL = 0.99
# With previous=, the refinement starts from the previous frame's solution; it falls back to HL
# when its rms reprojection error exceeds WARM_RMS_RATIO times the previous one (or the last full solve's, if lower) plus
# WARM_RMS_MARGIN_PX (a warm fit stuck away from the minimum; the noise alone changes the rms of 8-30
# points by well under 50 % from frame to frame).
WARM_RMS_RATIO = 1.5
WARM_RMS_MARGIN_PX = 0.05
WARM_DEPTH_RANGE = 3.0
# In the servo loop the rotation-only fit is skipped while the last F was above ROTATION_SKIP_FACTOR
# times the threshold (far from the goal: the general model wins by far), refitted at least every
# ROTATION_REFIT_FRAMES frames; F falls by at most a few percent per frame at servo rates.
ROTATION_SKIP_FACTOR = 30.0
ROTATION_REFIT_FRAMES = 10
# The compiled kernels (servo.homography_jit, servo.refine_jit) when numba is there; False: the
# numpy reference implementations (tests compare the two; set_implementation).
_NUMBA = importlib.util.find_spec("numba") is not None
COMPILED = _NUMBA
IMPLEMENTATIONS = ("compiled", "numpy")
_NO_RAYS = np.zeros((0, 3))  # fit_models: start from the measured rays
_EYE, _ZERO3 = np.eye(3), np.zeros(3)
_DISAMBIGUATION = ("unique", "other_planes", "normal_prior")  # homography_jit's codes
# The refinement keeps the homography (plane) model when the general two-view model's reprojection
# rms is not PLANE_MODEL_RATIO times below the least-squares homography's transfer rms (a planar
# object, or no parallax left: t -> 0). Measured at the start poses of the shipped scenarios, 0.2 px:
# the planar object 3.7-5.4, pure rotation 1.9-2.7; with parallax 20-700 (pure translation, generic,
# large displacement, points_cloud). With free depths the general model has a one-parameter family of
# solutions on a planar object and slid to the wrong one in the servo loop (docs/servo-points.md).
PLANE_MODEL_RATIO = 10.0
# A first call whose general fit from HL's solution ends above RESTART_RMS_PX (rms reprojection, px) is
# refitted from the EL 8-point solution too, and the lower cost kept: HL's closed form on a compact
# cloud (a 13.5 cm cube at 0.7 m) can start the fit in the basin of the rotation / translation
# ambiguity (rms 2.3 px at 0.2 px noise, found in bench/servo_clouds.py), where the F-test then keeps
# the rotation-only model and the loop servos to a false equilibrium. The cell's centroids have
# 0.01-0.3 px of noise: a fit at 1 px does not explain the points.
RESTART_RMS_PX = 0.5


class EstimationError(ValueError):
    """The input cannot give a displacement; the message names the problem."""


@dataclass
class Displacement:
    """Estimated displacement from the desired camera F* to the current camera F (X = R X* + t).

    R: (3, 3). t: (3,) -- t/d* for hl and vp, a unit vector for el (zero if undetermined).
    n: (3,) normal of the virtual plane in F* (hl, vp) or None (el).
    rho: (n_points,) Z_i / Z*_i for every point (eq. 34, see :meth:`rho`).
    r: d / d* = det(H) (eq. 35) for hl / vp, None for el.
    H: the normalised homography (hl, vp), None for el.
    candidates: every (R, t, n) solution before disambiguation.
    reference: indices of the 3 reference points defining the virtual plane (hl, vp), None for el.
    """

    R: np.ndarray
    t: np.ndarray
    n: np.ndarray | None
    method: str
    candidates: list[tuple[np.ndarray, np.ndarray, np.ndarray | None]]
    reference: np.ndarray | None
    rho_all: np.ndarray
    r: float | None = None
    H: np.ndarray | None = None
    info: dict = field(default_factory=dict)

    def rho(self, i: int | None = None):
        """Z_i / Z*_i of point i (all points if i is None)."""
        return self.rho_all if i is None else float(self.rho_all[i])

    @property
    def thetau(self) -> np.ndarray:
        from servocell.servo.geometry import thetau_from_rotation

        return thetau_from_rotation(self.R)


# --- input checks ---------------------------------------------------------------------------


def _det3(M) -> float:
    """det of a 3 x 3 matrix (np.linalg.det costs ~10 us per call on this size)."""
    (a, b, c), (d, e, f), (g, h, i) = M.tolist()
    return a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)


def _check_inputs(p, p_star, K, method):
    if method not in METHODS:
        raise EstimationError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
    # C-contiguous float64: the layout the compiled kernels were compiled for (warm_up)
    p = np.ascontiguousarray(p, dtype=float)
    p_star = np.ascontiguousarray(p_star, dtype=float)
    K = np.ascontiguousarray(K, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2:
        raise EstimationError(f"p must be an (n, 2) array of pixel coordinates, got shape {p.shape}")
    if p_star.shape != p.shape:
        raise EstimationError(f"p and p_star must have the same shape, got {p.shape} and {p_star.shape}")
    if p.shape[0] < MIN_POINTS:
        raise EstimationError(f"need at least {MIN_POINTS} matched points, got {p.shape[0]}")
    # one sum is finite iff every entry is (or the sum overflowed: then the entries are looked at)
    if not math.isfinite(float(p.sum()) + float(p_star.sum())):
        bad = np.flatnonzero(~(np.isfinite(p).all(1) & np.isfinite(p_star).all(1)))
        if bad.size:
            raise EstimationError(f"non-finite point coordinates at indices {bad.tolist()}")
    if K.shape != (3, 3) or not (math.isfinite(float(K.sum())) or np.isfinite(K).all()):
        raise EstimationError(f"K must be a finite (3, 3) matrix, got shape {K.shape}")
    # K is upper triangular for a camera: singular iff a diagonal entry (fx, fy, 1) vanishes
    k = K.tolist()
    scale = max(1.0, max(abs(v) for row in k for v in row))
    if abs(_det3(K)) < 1e-9 * scale ** 3 or min(abs(k[0][0]), abs(k[1][1]), abs(k[2][2])) < 1e-9 * scale:
        raise EstimationError(f"K is singular (fx={K[0, 0]}, fy={K[1, 1]}, K[2,2]={K[2, 2]})")
    return p, p_star, K


# --- reference points --------------------------------------------------------------------------


def _triangle_quality(p: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """4 sqrt(3) area / (a^2 + b^2 + c^2) of each triangle: 1 equilateral, 0 collinear."""
    a, b, c = p[idx[:, 0]], p[idx[:, 1]], p[idx[:, 2]]
    ab, ac, bc = b - a, c - a, c - b
    area = 0.5 * np.abs(ab[:, 0] * ac[:, 1] - ab[:, 1] * ac[:, 0])
    sides = (ab ** 2).sum(1) + (ac ** 2).sum(1) + (bc ** 2).sum(1)
    return 4.0 * np.sqrt(3.0) * area / np.maximum(sides, 1e-300)


def _double_areas(p: np.ndarray, i: np.ndarray, k: np.ndarray, l: np.ndarray) -> np.ndarray:
    x, y = p[:, 0], p[:, 1]
    return np.abs(x[i] * (y[k] - y[l]) + x[k] * (y[l] - y[i]) + x[l] * (y[i] - y[k]))


@functools.lru_cache(maxsize=64)
def _triple_flat_pairs(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Flat indices (i,k), (k,l), (l,i) into an n x n matrix, for every triple (cached per n)."""
    i, k, l = vpx.triples(n).T
    return i * n + k, k * n + l, l * n + i


def _all_double_areas(p: np.ndarray) -> np.ndarray:
    """Twice the area of every triangle (i, k, l) by the shoelace formula
    2A = |c_ik + c_kl + c_li| with c_ab = x_a y_b - x_b y_a (an n x n table, then 3 gathers)."""
    x, y = p[:, 0] - p[:, 0].mean(), p[:, 1] - p[:, 1].mean()  # centred: better rounding
    c = (np.outer(x, y) - np.outer(y, x)).ravel()
    ik, kl, li = _triple_flat_pairs(p.shape[0])
    return np.abs(c[ik] + c[kl] + c[li])


def reference_scores(p: np.ndarray, p_star: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every triple, and the order of those with a non-zero area, best first, by the paper's
    criterion: the area of the triangle in both images (the smaller of the two areas is
    maximised). Vectorised over all (n choose 3) triples."""
    idx = vpx.triples(p.shape[0])
    score = 0.5 * np.minimum(_all_double_areas(p), _all_double_areas(p_star))
    if score.size > TOP_TRIPLES:  # only the best few hundred are ever looked at
        top = np.argpartition(-score, TOP_TRIPLES - 1)[:TOP_TRIPLES]
        order = top[np.argsort(-score[top], kind="stable")]
    else:
        order = np.argsort(-score, kind="stable")
    return idx, order[score[order] > 0]


def _best_triple(p, p_star, idx, order, allowed=None) -> np.ndarray | None:
    """First triple in ``order`` (best score first) that is allowed and not (nearly) collinear in
    either image."""
    cand = order if allowed is None else order[allowed[order]]
    for start in range(0, cand.size, 64):
        chunk = cand[start:start + 64]
        ok = np.minimum(_triangle_quality(p, idx[chunk]), _triangle_quality(p_star, idx[chunk])) >= COLLINEAR_QUALITY
        if ok.any():
            return idx[chunk[np.argmax(ok)]]
    return None


def choose_reference(p: np.ndarray, p_star: np.ndarray, scores=None) -> np.ndarray:
    """The 3 reference points of the virtual plane (section 4.2)."""
    idx, order = scores if scores is not None else reference_scores(p, p_star)
    best = _best_triple(p, p_star, idx, order)
    if best is None:
        raise EstimationError("all candidate reference triples are (nearly) collinear in one of the images")
    return best


def other_references(p, p_star, first, scores=None, count: int = 1) -> list[np.ndarray]:
    """Up to ``count`` more reference triples for disambiguation: each disjoint from the ones before
    if possible (greedy on the same area criterion)."""
    idx, order = scores if scores is not None else reference_scores(p, p_star)
    used = np.zeros(p.shape[0], dtype=np.int8)
    used[first] = 1
    out: list[np.ndarray] = []
    for _ in range(count):
        shared = used[idx[:, 0]] + used[idx[:, 1]] + used[idx[:, 2]]
        best = None
        for max_shared in (0, 1, 2):
            best = _best_triple(p, p_star, idx, order, shared <= max_shared)
            if best is not None:
                break
        if best is None or any(np.array_equal(best, o) for o in out) or np.array_equal(best, first):
            break
        out.append(best)
        used[best] = 1
    return out


def _fourth_point(p, p_star, ref) -> int:
    """VP's 4th basis point: no three of the four collinear, the best worst-case triangle."""
    others = np.setdiff1d(np.arange(p.shape[0]), ref)
    worst_area = np.full(others.size, np.inf)
    worst_quality = np.full(others.size, np.inf)
    for a, b in ((ref[0], ref[1]), (ref[0], ref[2]), (ref[1], ref[2])):
        tri = np.stack([np.full(others.size, a), np.full(others.size, b), others], axis=1)
        area = np.minimum(_double_areas(p, *tri.T), _double_areas(p_star, *tri.T))
        quality = np.minimum(_triangle_quality(p, tri), _triangle_quality(p_star, tri))
        worst_area, worst_quality = np.minimum(worst_area, area), np.minimum(worst_quality, quality)
    score = np.where(worst_quality >= COLLINEAR_QUALITY, worst_area, -1.0)
    j = int(np.argmax(score))
    if score[j] < 0:
        raise EstimationError("VP needs 4 reference points with no three collinear; none found")
    return int(others[j])


# --- homography -> (R, t/d*, n*) ----------------------------------------------------------------


def normalise_homography(H: np.ndarray, m: np.ndarray, m_star: np.ndarray) -> np.ndarray:
    """Scale H so that its middle singular value is 1 (H = R + t n^T has sigma_2 = 1) and its sign
    so that the reference points are in front of both cameras (Z m = Z* H m*, Z, Z* > 0)."""
    s = np.linalg.svd(H, compute_uv=False)
    H = H / s[1]
    if np.sum(m * (m_star @ H.T)) < 0:
        H = -H
    return H


def homography_solutions(H: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """All four (R, t/d*, n*) with H = R + t n*^T, for H normalised to sigma_2 = 1.

    Faugeras-Lustman's SVD construction, in the form of Ma, Soatto, Kosecka & Sastry (2004, sec. 5.3):
    H^T H = V diag(s1^2, 1, s3^2) V^T; the unit vectors u1, u2 of the plane spanned by v1, v3 that H
    keeps at unit length give the two normals n = v2 x u, R = [Hv2, Hu, Hv2 x Hu][v2, u, v2 x u]^T,
    t = (H - R) n; the other two solutions are (R, -t, -n). On exact homographies it gives the same
    four solutions as OpenCV's decomposeHomographyMat (tests/test_estimation.py cross-checks them);
    it is kept for its sigma_2 normalisation and the pure-rotation case, and to avoid the K round trip.
    If s1 = s3 = 1 the motion is a pure rotation: t = 0 and n is undefined (the optical axis is
    returned for n).
    """
    _, s, Vt = np.linalg.svd(H)  # descending: s1, 1, s3 (SVD of H, not eigh of H^T H: no squaring)
    V = Vt[::-1].T  # columns v3, v2, v1
    s3sq, s1sq = float(s[2] ** 2), float(s[0] ** 2)
    if s1sq - s3sq < 1e-12:
        R = H / np.cbrt(np.linalg.det(H))
        return [(R, np.zeros(3), np.array([0.0, 0.0, 1.0]))]
    v3, v2, v1 = V[:, 0], V[:, 1], V[:, 2]
    a = np.sqrt(max(1.0 - s3sq, 0.0))
    b = np.sqrt(max(s1sq - 1.0, 0.0))
    c = np.sqrt(s1sq - s3sq)
    sols = []
    Hv2 = H @ v2
    for u in ((a * v1 + b * v3) / c, (a * v1 - b * v3) / c):
        Hu = H @ u
        n = cross3(v2, u)
        U = np.stack([v2, u, n], axis=1)
        W = np.stack([Hv2, Hu, cross3(Hv2, Hu)], axis=1)
        R = W @ U.T
        t = (H - R) @ n
        sols += [(R, t, n), (R, -t, -n)]
    return sols


def decompose_homography(H: np.ndarray, m_ref: np.ndarray, m_ref_star: np.ndarray):
    """Physical solutions (R, t/d*, n*) of H = R + t n*^T / d* (Faugeras-Lustman).

    Keeps the solutions for which the reference points (on the plane) lie in front of both cameras:
    n*^T m* > 0 (d* > 0) and (R n*)^T m > 0 (d > 0)."""
    sols = homography_solutions(H)
    if len(sols) == 1:
        return sols
    Rs = np.stack([s[0] for s in sols])
    ns = np.stack([s[2] for s in sols])
    front = (m_ref_star @ ns.T > 0).all(0) & (np.einsum("ik,skj,sj->si", m_ref, Rs, ns) > 0).all(1)
    keep = [s for s, ok in zip(sols, front) if ok]
    return keep or sols  # numerical edge (n nearly parallel to the image plane): keep them all


def rho_from_homography(H, R, t, n, m, m_star, on_plane=None) -> np.ndarray:
    return _rho_beta(H, R, t, n, m, m_star, on_plane)[0]


def _rho_beta(H, R, t, n, m, m_star, on_plane=None) -> tuple[np.ndarray, np.ndarray]:
    """Z_i / Z*_i for every point.

    Eq. (34) has two cases: points on pi, and points off pi with rho = |[t]x R m*| / |[t]x m|, which
    is 0/0 when t -> 0, i.e. at convergence. We use one relation valid for all points instead:
    X = R X* + t and H = R + t n*^T/d* give, with beta = d*/Z* - n*^T m* (zero on the plane),

        rho m = H m* + beta t                                      (virtual parallax)

    solved in least squares for (rho, beta); with t -> 0 it tends to rho = (H m*)_z / m_z, the
    correct limit. On the plane (beta = 0) it reduces to the first case of (34).
    """
    Hm = m_star @ H.T  # (n, 3)
    tt = float(t @ t)
    # normal equations of min |rho m - beta t - Hm|^2 over (rho, beta), with a tiny ridge on beta
    a11 = np.einsum("ij,ij->i", m, m)
    a12 = -(m @ t)
    a22 = tt + 1e-12
    b1 = np.einsum("ij,ij->i", m, Hm)
    b2 = -(Hm @ t)
    det = a11 * a22 - a12 * a12
    rho = (b1 * a22 - a12 * b2) / det
    beta = (a11 * b2 - a12 * b1) / det
    if on_plane is not None:
        # exact case of (34) for points of pi: Z = d / (n^T m), Z* = d* / (n*^T m*), d/d* = det(H)
        r = float(np.linalg.det(H))
        nc = R @ n
        rho[on_plane] = r * (m_star[on_plane] @ n) / (m[on_plane] @ nc)
        beta[on_plane] = 0.0
    return rho, beta


def rho_eq34_off_plane(R, t, m, m_star) -> np.ndarray:
    """Second case of eq. (34) as printed: |[t]x R m*| / |[t]x m| (undefined when t = 0)."""
    S = skew(t)
    return np.linalg.norm(m_star @ (S @ R).T, axis=1) / np.linalg.norm(m @ S.T, axis=1)


# --- disambiguation ------------------------------------------------------------------------


def _solution_distance(a, b) -> float:
    """Distance between two (R, t, n) solutions: rotation angle + |t - t'| + |n - n'|."""
    d = rotation_angle(a[0] @ b[0].T) + np.linalg.norm(a[1] - b[1])
    if a[2] is not None and b[2] is not None:
        d += np.linalg.norm(a[2] - b[2])
    return float(d)


def _visibility_violations(sol, H, m, m_star) -> int:
    R, t, n = sol
    rho = rho_from_homography(H, R, t, n, m, m_star)
    return int(np.sum(rho <= 0))


# --- the estimators --------------------------------------------------------------------------------


def _usable_diagonal(g) -> bool:
    """diag(g) finite and not singular."""
    return bool(np.all(np.isfinite(g)) and np.min(np.abs(g)) >= 1e-12 * np.max(np.abs(g)))


def _collineation(method, p_h, ps_h, ref, info):
    if method == "hl":
        g, hl_info = vpx.hl_diagonal_collineation(p_h, ps_h, ref)
        info.update(degenerate=hl_info["degenerate"], triples=hl_info["triples"])
        M, Ms = p_h[ref].T, ps_h[ref].T
        g_alt = hl_info.get("g_degenerate")
        if g_alt is not None and _usable_diagonal(g_alt):
            info["G_alternative"] = (M * g_alt) @ np.linalg.inv(Ms)  # nearly degenerate: the closed form's G
    else:
        ref4 = np.append(ref, _fourth_point(p_h[:, :2], ps_h[:, :2], ref))
        info["fourth"] = int(ref4[3])
        g, e, M, Ms = vpx.vp_diagonal_collineation(p_h, ps_h, ref4)
        info["epipole_projective"] = e
    if not _usable_diagonal(g):
        raise EstimationError(f"{method}: collineation is singular (diag g = {g}); points too degenerate")
    return (M * g) @ np.linalg.inv(Ms)  # G = M diag(g) M*^-1  (15)


def _homography_for(method, p, p_star, K, ref, info):
    p_h, ps_h = homogeneous(p), homogeneous(p_star)
    G = _collineation(method, p_h, ps_h, ref, info)
    Kinv = np.linalg.inv(K)
    m, ms = p_h @ Kinv.T, ps_h @ Kinv.T
    H = normalise_homography(Kinv @ G @ K, m[ref], ms[ref])  # (32)
    G_alt = info.pop("G_alternative", None)
    if G_alt is not None:
        info["H_alternative"] = normalise_homography(Kinv @ G_alt @ K, m[ref], ms[ref])
    return H, m, ms


def _transfer_rms_px(p, K, H, t, m_star, beta) -> float:
    """How well (H, t/d*) explains the current image: rms distance (px) between p_j and the image of
    H m*_j + beta_j t (the virtual parallax relation of _rho_beta, with its least-squares beta_j; zero
    on the plane). For t -> 0 it tends to H's transfer error, and it never needs the depths, which
    are unobservable there."""
    q = m_star @ H.T + beta[:, None] * t
    if np.any(q[:, 2] <= 0):
        return float("inf")  # a point behind the camera: impossible
    proj = (q[:, :2] / q[:, 2:3]) @ K[:2, :2].T + K[:2, 2]
    return float(np.sqrt(np.mean(np.sum((proj - p) ** 2, axis=1))))


def _estimate_plane_method(method, p, p_star, K, previous, normal_prior, refine):
    if refine and previous is not None:
        d = _warm_refinement(p, p_star, K, previous, method)
        if d is not None:
            return d
    reuse = previous is not None and previous.reference is not None and previous.method == method \
        and np.max(previous.reference) < p.shape[0]
    if COMPILED and method == "hl":
        return _estimate_hl_compiled(p, p_star, K, previous, normal_prior, refine, reuse)
    scores = None if reuse else reference_scores(p, p_star)
    ref = np.asarray(previous.reference) if reuse else choose_reference(p, p_star, scores)
    info = {}
    H, m, ms = _homography_for(method, p, p_star, K, ref, info)
    H_alt = info.pop("H_alternative", None)
    R, t, n, cands = _solution_for(H, m, ms, p, p_star, K, ref, scores, method, previous, reuse, normal_prior, info)
    on_plane = np.zeros(p.shape[0], dtype=bool)
    on_plane[ref] = True
    rho, beta = _rho_beta(H, R, t, n, m, ms, on_plane)
    if H_alt is not None:
        # nearly degenerate (t -> 0): HL's generic g and the closed form's, judged by how well each
        # solution reprojects every point; the generic one alone sent the arm off at the goal
        err = _transfer_rms_px(p, K, H, t, ms, beta)
        alt_info = dict(info)
        R2, t2, n2, cands2 = _solution_for(H_alt, m, ms, p, p_star, K, ref, scores, method, previous, reuse,
                                           normal_prior, alt_info)
        rho2, beta2 = _rho_beta(H_alt, R2, t2, n2, m, ms, on_plane)
        err2 = _transfer_rms_px(p, K, H_alt, t2, ms, beta2)
        info["near_degenerate"] = {"generic_rms_px": err, "closed_form_rms_px": err2}
        if err2 < err:
            H, R, t, n, cands, rho, beta = H_alt, R2, t2, n2, cands2, rho2, beta2
            info.update(alt_info, hl_solution="closed form (nearly degenerate)")
    if refine:
        R, t, n, H, rho = _refine_plane_solution(p, p_star, K, ref, R, t, n, ms, beta, info,
                                                 normal_prior=None if reuse else normal_prior)
    return Displacement(R=R, t=t, n=n, method=method, candidates=cands, reference=np.asarray(ref),
                        rho_all=rho, r=_det3(H), H=H, info=info)


def _estimate_hl_compiled(p, p_star, K, previous, normal_prior, refine, reuse):
    """_estimate_plane_method for "hl" by the compiled kernels (servo.homography_jit): the same steps
    and choices (reference triple, H, decomposition, disambiguation by other planes or previous, the
    closed form when nearly degenerate, rho), in one call: homography_jit.hl_first (the first call) or
    hl_previous (previous=). The numpy path (_estimate_plane_method) is the reference."""
    n_pts = p.shape[0]
    homography_jit = _hj()
    p, p_star, K = np.ascontiguousarray(p), np.ascontiguousarray(p_star), np.ascontiguousarray(K)
    if not reuse:  # the first call: everything up to the refinement in one compiled call
        (status, code, count, Rs, ts, ns, ref, ref_used, rho, beta, H, R, t, n, ms, near, err, err2,
         switched) = homography_jit.hl_first(p, p_star, K,
                                             vpx.triples(n_pts), EXTRA_PLANES, TOP_TRIPLES, COLLINEAR_QUALITY,
                                             np.ascontiguousarray(normal_prior, dtype=float), AMBIGUITY_RATIO,
                                             AMBIGUITY_RAD)
        if status == homography_jit.NO_REFERENCE:
            raise EstimationError("all candidate reference triples are (nearly) collinear in one of the "
                                  "images")
        if status == homography_jit.SINGULAR_G:
            raise EstimationError("hl: collineation is singular; points too degenerate")
        if status < 0:
            raise np.linalg.LinAlgError(homography_jit.STATUS_MESSAGES[status])
        k = n_pts - 3
        info = {"degenerate": status == homography_jit.DEGENERATE, "triples": k * (k - 1) * (k - 2) // 6,
                "disambiguation": _DISAMBIGUATION[code]}
        if ref_used.shape[0]:
            info["other_references"] = list(ref_used)
        if near:
            info["near_degenerate"] = {"generic_rms_px": err, "closed_form_rms_px": err2}
            if switched:
                info["hl_solution"] = "closed form (nearly degenerate)"
        cands = [(Rs[i], ts[i], ns[i]) for i in range(count)]
        if refine:
            R, t, n, H, rho = _refine_plane_solution(p, p_star, K, ref, R, t, n, ms, beta, info,
                                                     normal_prior=normal_prior)
        return Displacement(R=R, t=t, n=n, method="hl", candidates=cands, reference=ref, rho_all=rho,
                            r=_det3(H), H=H, info=info)
    # previous= (its reference points kept): the solution nearest to it, for H and, nearly
    # degenerate, for the closed form's H (section 4.3), in one compiled call
    ref = np.ascontiguousarray(previous.reference, dtype=np.int64)
    prev = [np.ascontiguousarray(a, dtype=float) for a in (previous.R, previous.t, previous.n)]
    (status, count, Rs, ts, ns, rho, beta, H, R, t, n, ms, near, err, err2,
     switched) = homography_jit.hl_previous(p, p_star, K, ref, *prev)
    if status == homography_jit.SINGULAR_G:
        raise EstimationError("hl: collineation is singular; points too degenerate")
    if status < 0:
        raise np.linalg.LinAlgError(homography_jit.STATUS_MESSAGES[status])
    k = n_pts - 3
    info = {"degenerate": status == homography_jit.DEGENERATE, "triples": k * (k - 1) * (k - 2) // 6,
            "disambiguation": "previous"}
    if near:
        info["near_degenerate"] = {"generic_rms_px": err, "closed_form_rms_px": err2}
        if switched:
            info["hl_solution"] = "closed form (nearly degenerate)"
    cands = [(Rs[i], ts[i], ns[i]) for i in range(count)]
    if refine:
        R, t, n, H, rho = _refine_plane_solution(p, p_star, K, ref, R, t, n, ms, beta, info)
    return Displacement(R=R, t=t, n=n, method="hl", candidates=cands, reference=ref, rho_all=rho, r=_det3(H),
                        H=H, info=info)


def _solution_for(H, m, ms, p, p_star, K, ref, scores, method, previous, reuse, normal_prior, info):
    """The physical solution (R, t/d*, n*) of H, disambiguated (section 4.3), and all candidates."""
    cands = decompose_homography(H, m[ref], ms[ref])
    if previous is not None and reuse:
        prev = (previous.R, previous.t, previous.n)
        best = min(cands, key=lambda c: _solution_distance(c, prev))
        info["disambiguation"] = "previous"
    elif len(cands) == 1:
        best = cands[0]
        info["disambiguation"] = "unique"
    else:
        # other reference planes (section 4.3): the rotation is common to every plane's decomposition
        viol = [_visibility_violations(c, H, m, ms) for c in cands]
        other_sets = []
        for ref2 in other_references(p, p_star, ref, scores, EXTRA_PLANES):
            try:
                H2, _, _ = _homography_for(method, p, p_star, K, ref2, {})
            except (EstimationError, np.linalg.LinAlgError):
                continue
            other_sets.append(decompose_homography(H2, m[ref2], ms[ref2]))
            info.setdefault("other_references", []).append(ref2)
        agree = [sum(min(rotation_angle(c[0] @ d[0].T) for d in s) for s in other_sets) for c in cands]
        # visibility first (a solution putting points behind a camera is impossible), then agreement
        order = sorted(range(len(cands)), key=lambda i: (viol[i], agree[i]))
        best = cands[order[0]]
        info["disambiguation"] = "other_planes"
        i0, i1 = order[0], order[1]
        if viol[i0] == viol[i1] and agree[i1] <= AMBIGUITY_RATIO * agree[i0] + AMBIGUITY_RAD:
            # every plane gives the same pair: a planar object (or no usable other plane). Only a
            # prior on the plane's normal in F* can tell them apart (section 4.3).
            best = max((cands[i0], cands[i1]), key=lambda c: float(c[2] @ normal_prior))
            info["disambiguation"] = "normal_prior"
    R, t, n = best
    return R, t, n, cands


@functools.lru_cache(maxsize=128)
def _rotation_model_threshold(n: int) -> float:
    """F quantile of the test between the rotation-only and the general two-view model (n points)."""
    return float(fdtri(n + 2, n - 5, ROTATION_MODEL_LEVEL))  # the F distribution's quantile


def _refine_plane_solution(p, p_star, K, ref, R, t, n, ms, beta, info, normal_prior=None):
    """Maximum-likelihood refinement (servo.refine) of an hl / vp solution, started from it (d* = 1
    units, so t = t/d* and 1/Z*_j = n*^T m*_j + beta_j, the virtual parallax), then re-expressed on the
    same virtual plane (:func:`_ml_solution`)."""
    if COMPILED:
        w0 = _rj().start_inverse_depths(ms, np.asarray(n, dtype=float), beta)
    else:
        d_inv = ms @ n  # n*^T m*_j: d*/Z*_j for a point of the plane
        w0 = np.maximum(d_inv + beta, 1e-3 * max(_median(d_inv), 1e-6))
    before = dict(info)
    best = _ml_solution(p, p_star, K, ref, n, (R, t, None, w0), None, info, near=(R, t, n),
                        normal_prior=normal_prior)
    if not info["ml_state"]["rms_px"] > RESTART_RMS_PX:
        return best
    el_start = _el_general_start(p, p_star, K)
    if el_start is None:
        return best
    info_el = dict(before)
    sol = _ml_solution(p, p_star, K, ref, n, el_start, None, info_el, near=(R, t, n), normal_prior=normal_prior)
    info["restart_from_el_rms_px"] = info_el["ml_state"]["rms_px"]
    if info_el["ml_state"]["rms_px"] < info["ml_state"]["rms_px"]:
        hl_rms = info["ml_state"]["rms_px"]
        info.clear()
        info.update(info_el, general_start="el", general_from_hl_rms_px=hl_rms)
        return sol
    return best


def _el_general_start(p, p_star, K):
    """The general model's start from the EL solution (R, t/|t|; :func:`_estimate_el`): inverse depths
    w_j triangulated in the scale of that t (m_j ~ R m*_j / w_j + t, least squares in the cross
    product with m_j), floored positive. None when the epipolar geometry is degenerate."""
    try:
        d = _estimate_el(p, p_star, K, None)
    except (EstimationError, cv2.error):
        return None
    Kinv = np.linalg.inv(K)
    m, ms = homogeneous(p) @ Kinv.T, homogeneous(p_star) @ Kinv.T
    a = np.cross(m, ms @ d.R.T)  # m x R m*
    b = np.cross(m, np.broadcast_to(d.t, m.shape))  # m x t
    w = -np.einsum("ij,ij->i", a, b) / np.maximum(np.einsum("ij,ij->i", b, b), 1e-300)
    if not np.all(np.isfinite(w)) or not np.any(w > 0):
        return None
    w = np.maximum(w, 1e-3 * float(np.median(w[w > 0])))
    return d.R, d.t, None, w


def _median(x: np.ndarray) -> float:
    """np.median of a 1-D array without its ~15 us of checks."""
    s = np.sort(x)
    return 0.5 * float(s[(s.size - 1) // 2] + s[s.size // 2])


def _homography_model(p, p_star, K, ref, near, normal_prior=None):
    """The plane model: G by least squares over every point (OpenCV, p ~ G p*; compiled: the same
    minimum by homography_jit.ls_homography, a fifth of OpenCV's call overhead), H = K^-1 G K
    normalised, decomposed (section 4.3) and the solution nearest ``near`` (R, t, n) kept -- or, at a
    first call (``normal_prior`` given), the one whose normal is nearest the prior: on a planar object
    every plane gives the same pair and only a prior tells them apart (section 4.3; HL's test of the
    other planes picks one by the noise there); rho of every point from H ([MC00] eq. 34 with the
    points on the plane). Returns (R, t, n, H, rho, transfer rms px) or None when no homography fits."""
    if COMPILED:  # the same least-squares G as OpenCV's (homography_jit.ls_homography), and the rest
        Rtn, H, rho = np.empty((5, 3)), np.empty((3, 3)), np.empty(p.shape[0])
        use_prior = normal_prior is not None
        R0, t0, n0 = (_EYE, _ZERO3, _ZERO3) if use_prior else near
        rms = _hj().plane_model(p, p_star, K, np.asarray(ref, dtype=np.int64), np.ascontiguousarray(R0),
                                         np.ascontiguousarray(t0), np.ascontiguousarray(n0),
                                         normal_prior if use_prior else _ZERO3, use_prior, Rtn, H, rho)
        return None if rms < 0 else (Rtn[:3], Rtn[3], Rtn[4], H, rho, rms)
    G, _ = cv2.findHomography(p_star, p, 0)
    if G is None or not np.all(np.isfinite(G)):
        return None
    Kinv = np.linalg.inv(K)
    m, ms = homogeneous(p) @ Kinv.T, homogeneous(p_star) @ Kinv.T
    H = normalise_homography(Kinv @ G @ K, m, ms)
    q = homogeneous(p_star) @ G.T
    if np.any(q[:, 2] <= 0):
        return None
    rms = float(np.sqrt(np.mean(np.sum((q[:, :2] / q[:, 2:3] - p) ** 2, axis=1))))
    cands = decompose_homography(H, m[ref], ms[ref])
    if normal_prior is not None:
        R, t, n = max(cands, key=lambda c: float(c[2] @ normal_prior))
    else:
        R, t, n = min(cands, key=lambda c: _solution_distance(c, near))
    rho, _ = _rho_beta(H, R, t, n, m, ms, np.ones(p.shape[0], dtype=bool))
    return R, t, n, H, rho, rms


def _ml_solution(p, p_star, K, ref, n_hint, general_start, rotation_start, info, carried_F=None, near=None,
                 normal_prior=None):
    """Fit the general and the rotation-only two-view models (servo.refine) and keep one; returns
    (R, t/d*, n*, H, rho) on the virtual plane of the reference points ``ref``.

    general_start: (R, t, m* or None, w); rotation_start: (R, m*) or None (then from the general fit).
    The refined state of both is left in info["ml_state"] (the next frame's start, with previous=).

    Model selection (not in the paper): the rotation-only model (t = 0) is kept when the general model
    does not explain the points significantly better (F-test at ROTATION_MODEL_LEVEL): the general
    model's cost drops by (n + 2) degrees of freedom (t, and one depth per point, less the scale),
    F = ((c_rot - c_gen) / (n + 2)) / (c_gen / (n - 5)). Near the goal (t below what the noise
    resolves) the general model fits the noise with t and the depths, and its R pays for it (the
    rotation / translation ambiguity); the rotation-only model estimates R from every point with 3
    unknowns."""
    R0, t0, ms0, w0 = general_start
    npts = p.shape[0]
    Rr0, msr0 = rotation_start if rotation_start is not None else (None, None)
    if COMPILED:  # both fits and the plane in one call (servo.refine_jit.fit_models)
        (R_g, t_s, ms_r, w, c_gen, it_g, code_g, n_new, t_d, rho, R_r, ms_rot, c_rot, it_r,
         _) = _rj().fit_models(
            p, p_star, K, R0, t0, _NO_RAYS if ms0 is None else ms0, w0, np.asarray(ref, dtype=np.int64),
            np.asarray(n_hint, dtype=float), carried_F is None, Rr0 is None, R0 if Rr0 is None else Rr0,
            _NO_RAYS if msr0 is None else msr0, 200, 1e-5, 1e-8, 1e-10, W_FLOOR, LAMBDA_MIN)
        rinfo = {"cost": c_gen, "rms_px": math.sqrt(c_gen / (4 * npts)), "iterations": it_g,
                 "reason": REASONS[code_g]}
        if carried_F is None:
            rot_info = {"cost": c_rot, "rms_px": math.sqrt(c_rot / (4 * npts)), "iterations": it_r}
            F = ((c_rot - c_gen) / (npts + 2)) / max(c_gen / (npts - 5), 1e-300)
        else:  # the servo loop far from the goal: the rotation fit skipped (its state carried)
            R_r, ms_rot, F = Rr0, msr0, carried_F
            rot_info = {"rms_px": float("nan"), "iterations": 0}
    else:
        R_g, t_s, ms_r, w, rinfo = refine_two_view(p, p_star, K, R0, t0, w0, m_star=ms0, compiled=False)
        X_ref = ms_r[ref] / w[ref, None]
        n_new = cross3(X_ref[1] - X_ref[0], X_ref[2] - X_ref[0])
        n_new /= np.linalg.norm(n_new)
        if n_new @ n_hint < 0:
            n_new = -n_new
        d_star = float(n_new @ X_ref[0])
        t_d = t_s / d_star
        rho = (ms_r @ R_g.T + w[:, None] * t_s)[:, 2]  # Z_j / Z*_j = (R m*_j + w_j t)_z
        if Rr0 is None:
            Rr0 = R_g
        if carried_F is not None:
            # the servo loop far from the goal: the last F was far above the threshold, the rotation fit
            # is skipped (its state carried) for at most ROTATION_REFIT_FRAMES frames
            R_r, ms_rot, F = Rr0, msr0, carried_F
            rot_info = {"rms_px": float("nan"), "iterations": 0}
        else:
            R_r, _, ms_rot, _, rot_info = refine_two_view(p, p_star, K, Rr0, np.zeros(3), w,
                                                          translation=False, m_star=msr0, compiled=False)
            c_gen, c_rot = rinfo["cost"], rot_info["cost"]
            F = ((c_rot - c_gen) / (npts + 2)) / max(c_gen / (npts - 5), 1e-300)
    info["rotation_model_carried"] = carried_F is not None
    info.update(refined=True, refine_rms_px=rinfo["rms_px"], refine_iterations=rinfo["iterations"],
                refine_reason=rinfo["reason"], rotation_model_F=float(F),
                rotation_model_rms_px=rot_info["rms_px"], rotation_model_iterations=rot_info["iterations"],
                ml_state={"general": (R_g, t_s, ms_r, w), "rotation": (R_r, ms_rot),
                          "rms_px": rinfo["rms_px"]})
    rotation_kept = F < _rotation_model_threshold(npts)
    plane = _homography_model(p, p_star, K, ref, near, normal_prior) if near is not None and not rotation_kept else None
    if plane is not None:
        ratio = plane[5] / max(rinfo["rms_px"], 1e-12)
        info["plane_model_ratio"] = float(ratio)
        if ratio < PLANE_MODEL_RATIO:
            info.update(model="homography", refine_rms_px=plane[5])
            return plane[:5]
    if rotation_kept:
        # R from the rotation-only model; t and rho stay the general model's: the servo's depth
        # error (log rho, eq. 2) must not vanish because t is below what the rotation test resolves
        info.update(model="rotation", refine_rms_px=rot_info["rms_px"])
        return R_r, t_d, n_new, R_r + t_d[:, None] * n_new, rho
    info["model"] = "general"
    return R_g, t_d, n_new, R_g + t_d[:, None] * n_new, rho


def _warm_refinement(p, p_star, K, previous, method):
    """The servo-loop path (previous= a refined estimate on the same points): the ML fit started from
    the previous frame's refined state; HL is not recomputed (the previous solution is a closer start
    than HL's, and the desired image does not change). None if the fit is much worse than the
    previous frame's (the full path then runs)."""
    state = previous.info.get("ml_state")
    if (state is None or previous.method != method or previous.reference is None
            or state["general"][2].shape[0] != p.shape[0]):
        return None
    info = {"disambiguation": "previous", "warm_start": True}
    ref = np.asarray(previous.reference)
    R0, t0, ms0, w0 = state["general"]
    # near the goal the depths are unobservable (t -> 0) and would random-walk from frame to frame to
    # the bounds (points at infinity or at the optical centre), a bad start once t grows again:
    # they restart within WARM_DEPTH_RANGE of their median
    med = _median(w0)
    w0 = np.clip(w0, med / WARM_DEPTH_RANGE, med * WARM_DEPTH_RANGE)
    carried = None
    F_prev, age = previous.info.get("rotation_model_F"), previous.info.get("rotation_model_age", 0)
    if F_prev is not None and F_prev > ROTATION_SKIP_FACTOR * _rotation_model_threshold(p.shape[0]) \
            and age < ROTATION_REFIT_FRAMES:
        carried = F_prev
    R, t, n, H, rho = _ml_solution(p, p_star, K, ref, previous.n, (R0, t0, ms0, w0), state["rotation"], info,
                                   carried_F=carried, near=(previous.R, previous.t, previous.n))
    info["rotation_model_age"] = age + 1 if carried is not None else 0
    # against the last frame's rms and the one of the last full solve (carried): a fit that leaves its
    # minimum slowly (near the goal, into the rotation / translation ambiguity: 0.15 -> 0.6 px over
    # 1500 frames in bench/servo_clouds.py) never jumps by 50 % from one frame to the next
    ref_rms = min(state["rms_px"], state.get("rms_full_px", np.inf))
    info["ml_state"]["rms_full_px"] = state.get("rms_full_px", state["rms_px"])
    if not np.isfinite(info["refine_rms_px"]) or info["ml_state"]["rms_px"] > WARM_RMS_RATIO * ref_rms + WARM_RMS_MARGIN_PX:
        return None
    return Displacement(R=R, t=t, n=n, method=method, candidates=[(R, t, n)], reference=ref,
                        rho_all=rho, r=_det3(H), H=H, info=info)


def _hartley_normaliser(p: np.ndarray) -> np.ndarray:
    """T with T p centred and at mean distance sqrt(2) (Hartley 1997)."""
    c = p.mean(0)
    s = np.sqrt(2.0) / max(np.mean(np.linalg.norm(p - c, axis=1)), 1e-12)
    return np.array([[s, 0.0, -s * c[0]], [0.0, s, -s * c[1]], [0.0, 0.0, 1.0]])


def eight_point_fundamental(p: np.ndarray, p_star: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Normalised eight-point algorithm (13-14): F with p^T F p* = 0 (12), rank 2 enforced.

    Returns (F, singular values of the normalised measurement matrix C_f): an (almost) zero 8th value
    means the epipolar geometry is degenerate (planar object or pure rotation)."""
    T, Ts = _hartley_normaliser(p), _hartley_normaliser(p_star)
    q, qs = homogeneous(p) @ T.T, homogeneous(p_star) @ Ts.T
    Cf = (q[:, :, None] * qs[:, None, :]).reshape(-1, 9)  # row: q_a q*_b for F_ab
    _, s, Vt = np.linalg.svd(Cf)
    U, d, Wt = np.linalg.svd(Vt[-1].reshape(3, 3))
    F = T.T @ (U @ np.diag([d[0], d[1], 0.0]) @ Wt) @ Ts
    return F / np.linalg.norm(F), s


def _estimate_el(p, p_star, K, previous):
    """EL: normalised 8-point F (Hartley), E = K^T F K (18), (R, t/|t|) by Tsai-Huang / recoverPose."""
    F, s = eight_point_fundamental(p, p_star)
    if s[7] <= 1e-10 * s[0]:
        raise EstimationError("el: the epipolar geometry is degenerate (planar object or pure rotation); "
                              "use method='hl'")
    E = K.T @ F @ K
    Kinv = np.linalg.inv(K)
    m, ms = homogeneous(p) @ Kinv.T, homogeneous(p_star) @ Kinv.T
    R1, R2, tt = cv2.decomposeEssentialMat(E)
    tt = tt.ravel()
    cands = [(R1, tt, None), (R1, -tt, None), (R2, tt, None), (R2, -tt, None)]
    if previous is not None and previous.method == "el":
        prev = (previous.R, previous.t, None)
        R, t, _ = min(cands, key=lambda c: _solution_distance(c, prev))
        info = {"disambiguation": "previous"}
    else:
        _, R, t, _ = cv2.recoverPose(E, ms[:, :2].copy(), m[:, :2].copy(), np.eye(3))
        t = t.ravel()
        info = {"disambiguation": "cheirality"}
    t = t / np.linalg.norm(t)
    rho = rho_eq34_off_plane(R, t, m, ms)  # (34): scale-free ratio
    return Displacement(R=R, t=t, n=None, method="el", candidates=cands, reference=None,
                        rho_all=rho, info=info)


def estimate_displacement(p, p_star, K, method: str = "hl", previous: Displacement | None = None,
                          normal_prior=(0.0, 0.0, 1.0), refine: bool = False) -> Displacement:
    """Displacement between the desired camera (points p_star) and the current one (points p).

    p, p_star: (n, 2) pixel coordinates of the same points, n >= 8. K: (3, 3) intrinsics.
    method: "hl" (default), "vp" or "el". previous: the last result, for continuity in a loop.
    Raises EstimationError for bad or degenerate input.
    """
    p, p_star, K = _check_inputs(p, p_star, K, method)
    try:
        if method == "el":
            d = _estimate_el(p, p_star, K, previous)
        else:
            prior = np.asarray(normal_prior, dtype=float).reshape(3)
            prior = prior / math.sqrt(float(prior @ prior))
            d = _estimate_plane_method(method, p, p_star, K, previous, prior, refine)
    except np.linalg.LinAlgError as exc:
        raise EstimationError(f"{method}: numerical failure ({exc}); the points are degenerate") from exc
    if not math.isfinite(float(d.R.sum()) + float(d.t.sum())):
        raise EstimationError(f"{method}: non-finite result; the points are degenerate")
    return d


# --- the implementation switch and the warm-up -----------------------------------------------------


def set_implementation(impl: str) -> None:
    """"compiled" (the numba kernels, the default) or "numpy" (the reference implementation) for every
    later estimate in this process."""
    global COMPILED
    if impl not in IMPLEMENTATIONS:
        raise ValueError(f"estimator implementation must be one of {', '.join(IMPLEMENTATIONS)}, got {impl!r}")
    if impl == "compiled" and not _NUMBA:
        raise ValueError("estimator implementation 'compiled' needs numba, which is not installed")
    COMPILED = impl == "compiled"


@functools.cache
def _hj():
    """servo.homography_jit, imported at the first compiled estimate (or warm_up): importing numba
    costs every process that imports this module (every cell node) half a second otherwise."""
    from servocell.servo import homography_jit

    return homography_jit


@functools.cache
def _rj():
    """servo.refine_jit (as _hj)."""
    from servocell.servo import refine_jit

    return refine_jit


def _kernels() -> list:
    """The compiled functions the estimator calls from Python (their callees compile with them)."""
    homography_jit, refine_jit = _hj(), _rj()
    return [homography_jit.hl_first, homography_jit.hl_previous, homography_jit.plane_model,
            refine_jit.fit_models, refine_jit.start_inverse_depths, refine_jit.lm_kernel]


def kernels_cached() -> bool:
    """Whether numba's cache holds the estimator's kernels for this code (True with the numpy
    implementation); False: warm_up will compile them (the first run on this machine, or after an
    update of this code or of numba), which takes seconds. Reads numba's cache index (a private
    API: any surprise there answers False)."""
    if not COMPILED:
        return True
    try:
        return all(len(f._cache._cache_file._load_index()) > 0 for f in _kernels())
    except Exception:  # noqa: BLE001 - a different numba: assume a compile
        return False


def _warm_up_scenes():
    """Two small synthetic scenes (a cloud and a plane, 12 points, f = 800 px, a few degrees and
    centimetres apart): (p, p_star, K) each, deterministic."""
    K = np.array([[800.0, 0.0, 320.0], [0.0, 800.0, 240.0], [0.0, 0.0, 1.0]])
    rng = np.random.default_rng(0)
    c, s = math.cos(0.05), math.sin(0.05)
    R = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]]) @ np.array([[1.0, 0.0, 0.0], [0.0, c, -s],
                                                                          [0.0, s, c]])
    t = np.array([0.03, -0.02, 0.05])
    scenes = []
    for depth in (0.15, 0.0):
        X_star = np.column_stack([rng.uniform(-0.15, 0.15, (12, 2)), 0.6 + rng.uniform(-depth, depth, 12)])
        X_star[:, 2] += 0.2 * X_star[:, 0]  # a tilted plane when depth = 0
        X = X_star @ R.T + t
        project = (lambda Y: (Y[:, :2] / Y[:, 2:]) * 800.0 + (320.0, 240.0))
        scenes.append((project(X) + rng.normal(0.0, 0.3, (12, 2)), project(X_star), K))
    return scenes


def warm_up() -> float:
    """Compile (or load from numba's cache) every kernel the estimator calls, by running it as a servo
    loop does: HL's first call and the loop's calls, with and without the refinement, on a cloud and
    a plane (the plane model). Returns the seconds taken (a cold compile: seconds; cached: well
    under one). Nothing to do with the numpy implementation."""
    t0 = time.perf_counter()
    if not COMPILED:
        return 0.0
    for p, p_star, K in _warm_up_scenes():
        for refine in (False, True):
            d = estimate_displacement(p, p_star, K, "hl", refine=refine)
            for _ in range(2):  # the second frame: the warm refinement of the previous one's state
                d = estimate_displacement(p, p_star, K, "hl", previous=d, refine=refine)
    refine_two_view(p, p_star, K, np.eye(3), np.zeros(3) + 0.01, np.ones(p.shape[0]))
    return time.perf_counter() - t0

