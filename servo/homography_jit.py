"""Compiled (numba) HL collineation: servo.virtual_parallax's numpy path for one reference triple,
fused into one kernel ([MC00] section 4.2).

:func:`hl_collineation` does what ``servo.estimation._collineation("hl", ...)`` does with
:func:`servocell.servo.virtual_parallax.hl_diagonal_collineation`: the change of projective basis
(15), the epipolar lines at the seven sample g (22), the normal matrix C^T C of (26) by Cauchy-Binet
(O(n)), its eigen-decomposition, g from the corrected (27) and, when (nearly) degenerate, the closed
form (28)-(31); then G = M diag(g) M*^-1 (15). The numpy functions stay the reference
(tests/test_estimation.py compares the two); this one avoids their ~40 small array calls per plane,
which made the first call of the estimator (4 planes) cost milliseconds.

Compiled at import (explicit signatures, ``cache=True``).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from servocell.servo import virtual_parallax as vpx

# status codes of hl_collineation
GENERIC, DEGENERATE, NEAR_DEGENERATE = 0, 1, 2
ZERO_MATRIX, ZERO_COEFFICIENT, SINGULAR_G = -1, -2, -3
STATUS_MESSAGES = {ZERO_MATRIX: "measurement matrix is zero",
                   ZERO_COEFFICIENT: "degenerate measurement matrix with a zero coefficient"}

_SAMPLES = np.ascontiguousarray(vpx._G_SAMPLES)
_WMAT = np.ascontiguousarray(vpx._W)
_REL = np.ascontiguousarray(vpx._REL)
_SIGNS = np.ascontiguousarray(vpx._DEGENERATE_SIGNS)
_DEGENERATE_RATIO = 1e-9  # the defaults of vpx.solve_diagonal_collineation
_NEAR_DEGENERATE_RATIO = 1e-4


@njit("Tuple((f8[::1], f8[:, ::1]))(f8[:, ::1])", cache=True, error_model="numpy")
def eigh_jacobi(A):
    """Eigenvalues (ascending) and eigenvectors (columns) of the symmetric matrix A by cyclic Jacobi
    rotations, stopped when every off-diagonal entry is below 1e-16 sqrt(|a_pp a_qq|) (for a positive
    semi-definite A such as C^T C this resolves the small eigenvalues to high relative accuracy,
    Demmel & Veselic 1992). LAPACK's eigh through numba costs more than the rest of a plane for
    these 7 x 7 and 3 x 3 matrices."""
    n = A.shape[0]
    A = A.copy()
    V = np.eye(n)
    for _ in range(60):
        rotated = False
        for p in range(n - 1):
            for q in range(p + 1, n):
                apq = A[p, q]
                if apq == 0.0 or abs(apq) <= 1e-16 * math.sqrt(abs(A[p, p] * A[q, q])):
                    continue
                rotated = True
                theta = (A[q, q] - A[p, p]) / (2.0 * apq)
                if abs(theta) > 1e150:
                    t = 0.5 / theta
                else:
                    t = (1.0 if theta >= 0 else -1.0) / (abs(theta) + math.sqrt(theta * theta + 1.0))
                c = 1.0 / math.sqrt(t * t + 1.0)
                s = t * c
                for k in range(n):  # A J
                    akp, akq = A[k, p], A[k, q]
                    A[k, p], A[k, q] = c * akp - s * akq, s * akp + c * akq
                for k in range(n):  # J^T A
                    apk, aqk = A[p, k], A[q, k]
                    A[p, k], A[q, k] = c * apk - s * aqk, s * apk + c * aqk
                A[p, q] = A[q, p] = 0.0
                for k in range(n):
                    vkp, vkq = V[k, p], V[k, q]
                    V[k, p], V[k, q] = c * vkp - s * vkq, s * vkp + c * vkq
        if not rotated:
            break
    evals = np.empty(n)
    for k in range(n):
        evals[k] = A[k, k]
    order = np.argsort(evals)
    return evals[order].copy(), np.ascontiguousarray(V[:, order])


@njit("Tuple((f8[:, ::1], f8[::1], f8[:, ::1]))(f8[:, ::1])", cache=True, error_model="numpy")
def svd3(H):
    """U, s (descending), V^T of a 3 x 3 matrix by one-sided Jacobi (Hestenes) rotations of its
    columns: accurate to rounding without forming H^T H."""
    A = H.copy()
    V = np.eye(3)
    for _ in range(60):
        rotated = False
        for i in range(2):
            for j in range(i + 1, 3):
                alpha = A[0, i] * A[0, i] + A[1, i] * A[1, i] + A[2, i] * A[2, i]
                beta = A[0, j] * A[0, j] + A[1, j] * A[1, j] + A[2, j] * A[2, j]
                gamma = A[0, i] * A[0, j] + A[1, i] * A[1, j] + A[2, i] * A[2, j]
                if gamma == 0.0 or abs(gamma) <= 1e-16 * math.sqrt(alpha * beta):
                    continue
                rotated = True
                zeta = (beta - alpha) / (2.0 * gamma)
                if abs(zeta) > 1e150:
                    t = 0.5 / zeta
                else:
                    t = (1.0 if zeta >= 0 else -1.0) / (abs(zeta) + math.sqrt(1.0 + zeta * zeta))
                c = 1.0 / math.sqrt(1.0 + t * t)
                s = c * t
                for k in range(3):
                    aki, akj = A[k, i], A[k, j]
                    A[k, i], A[k, j] = c * aki - s * akj, s * aki + c * akj
                    vki, vkj = V[k, i], V[k, j]
                    V[k, i], V[k, j] = c * vki - s * vkj, s * vki + c * vkj
        if not rotated:
            break
    sv = np.empty(3)
    for k in range(3):
        sv[k] = math.sqrt(A[0, k] * A[0, k] + A[1, k] * A[1, k] + A[2, k] * A[2, k])
    order = np.argsort(-sv)
    U, Vt, s_out = np.empty((3, 3)), np.empty((3, 3)), np.empty(3)
    for r in range(3):
        k = order[r]
        s_out[r] = sv[k]
        for i in range(3):
            U[i, r] = A[i, k] / sv[k] if sv[k] > 0 else 0.0
            Vt[r, i] = V[i, k]
    return U, s_out, Vt


@njit(cache=True, inline="always", error_model="numpy")
def _det3(M):
    return (M[0, 0] * (M[1, 1] * M[2, 2] - M[1, 2] * M[2, 1])
            - M[0, 1] * (M[1, 0] * M[2, 2] - M[1, 2] * M[2, 0])
            + M[0, 2] * (M[1, 0] * M[2, 1] - M[1, 1] * M[2, 0]))


@njit(cache=True, inline="always", error_model="numpy")
def _mm3(A, B):
    """A @ B for 3 x 3 matrices (numba's @ calls BLAS: slower at this size)."""
    out = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]
    return out


@njit("f8[:, ::1](f8[:, ::1])", cache=True, error_model="numpy")
def _inv3(M):
    out = np.empty((3, 3))
    c00 = M[1, 1] * M[2, 2] - M[1, 2] * M[2, 1]
    c01 = M[1, 2] * M[2, 0] - M[1, 0] * M[2, 2]
    c02 = M[1, 0] * M[2, 1] - M[1, 1] * M[2, 0]
    det = M[0, 0] * c00 + M[0, 1] * c01 + M[0, 2] * c02
    out[0, 0], out[1, 0], out[2, 0] = c00 / det, c01 / det, c02 / det
    out[0, 1] = (M[0, 2] * M[2, 1] - M[0, 1] * M[2, 2]) / det
    out[1, 1] = (M[0, 0] * M[2, 2] - M[0, 2] * M[2, 0]) / det
    out[2, 1] = (M[0, 1] * M[2, 0] - M[0, 0] * M[2, 1]) / det
    out[0, 2] = (M[0, 1] * M[1, 2] - M[0, 2] * M[1, 1]) / det
    out[1, 2] = (M[0, 2] * M[1, 0] - M[0, 0] * M[1, 2]) / det
    out[2, 2] = (M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]) / det
    return out


@njit("f8[::1](f8[::1])", cache=True, error_model="numpy")
def _g_from_monomials(x):
    """vpx.g_from_monomials: the unit g of A(x) g = 0 (27, corrected), least squares."""
    A = np.zeros((_REL.shape[0], 3))
    for r in range(_REL.shape[0]):
        A[r, _REL[r, 1]] = x[_REL[r, 0]]
        A[r, _REL[r, 3]] = -x[_REL[r, 2]]
    AtA = np.zeros((3, 3))
    for r in range(A.shape[0]):
        for a in range(3):
            for b in range(3):
                AtA[a, b] += A[r, a] * A[r, b]
    return eigh_jacobi(AtA)[1][:, 0].copy()


@njit("b1(f8[::1], f8[::1])", cache=True, error_model="numpy")
def _degenerate_monomials(c, x):
    """vpx._degenerate_monomials into x; False if a coefficient is zero."""
    cmin, cmax = np.inf, 0.0
    for k in range(6):
        cmin, cmax = min(cmin, abs(c[k])), max(cmax, abs(c[k]))
    if cmin <= 1e-12 * cmax:
        return False
    for k in range(6):
        x[k] = _SIGNS[k] / c[k]
    x[6] = np.cbrt(x[0] * x[3] * x[4])  # gu gv gw = cbrt(gu^2 gv * gv^2 gw * gw^2 gu)
    return True


@njit("b1(f8[::1])", cache=True, error_model="numpy")
def _usable(g):
    """servo.estimation._usable_diagonal: finite and not singular."""
    gmin, gmax = np.inf, 0.0
    for k in range(3):
        if not math.isfinite(g[k]):
            return False
        gmin, gmax = min(gmin, abs(g[k])), max(gmax, abs(g[k]))
    return gmin >= 1e-12 * gmax


@njit("f8[:, ::1](f8[:, ::1], i8[::1])", cache=True, error_model="numpy")
def _projective_basis(p, ref):
    """vpx.to_projective_basis: rows of p in the basis of p[ref], normalised to unit length."""
    Minv = _inv3(np.ascontiguousarray(p[ref].T))
    n = p.shape[0]
    out = np.empty((n, 3))
    for j in range(n):
        s = 0.0
        for a in range(3):
            v = Minv[a, 0] * p[j, 0] + Minv[a, 1] * p[j, 1] + Minv[a, 2] * p[j, 2]
            out[j, a] = v
            s += v * v
        s = math.sqrt(s)
        for a in range(3):
            out[j, a] /= s
    return out


@njit("Tuple((f8[:, ::1], f8[:, ::1], i8, f8[::1]))(f8[:, ::1], f8[:, ::1], i8[::1])", cache=True,
      error_model="numpy")
def hl_collineation(p, p_star, ref):
    """G (3, 3) with p ~ G p* for the virtual plane of the reference points ``ref`` (HL), from the
    homogeneous pixels p, p_star (n, 3); returns (G, G_alternative, status, eigenvalues of C^T C).
    status: GENERIC, DEGENERATE (the closed form (28)-(31)), NEAR_DEGENERATE (G_alternative is the
    closed form's G), or a negative code (ZERO_MATRIX, ZERO_COEFFICIENT, SINGULAR_G: G is zero)."""
    n = p.shape[0]
    pt, ps = _projective_basis(p, ref), _projective_basis(p_star, ref)
    m = n - 3
    # lines l_j(g_s) = p~_j x (g_s * p~*_j) at the 7 samples, as rows of 21 (22)
    Lf = np.empty((m, 21))
    row = 0
    for j in range(n):
        if j == ref[0] or j == ref[1] or j == ref[2]:
            continue
        a0, a1, a2 = pt[j, 0], pt[j, 1], pt[j, 2]
        for s in range(7):
            b0, b1, b2 = _SAMPLES[s, 0] * ps[j, 0], _SAMPLES[s, 1] * ps[j, 1], _SAMPLES[s, 2] * ps[j, 2]
            Lf[row, 3 * s] = a1 * b2 - a2 * b1
            Lf[row, 3 * s + 1] = a2 * b0 - a0 * b2
            Lf[row, 3 * s + 2] = a0 * b1 - a1 * b0
        row += 1
    gram = np.zeros((21, 21))  # Lf^T Lf (explicit: numba's @ on a transposed operand is slow)
    for r in range(m):
        for a in range(21):
            la = Lf[r, a]
            for b in range(a, 21):
                gram[a, b] += la * Lf[r, b]
    for a in range(21):
        for b in range(a):
            gram[a, b] = gram[b, a]
    # Cauchy-Binet: D[s, r] = det((L^s)^T L^r), C^T C = W D W^T
    D = np.empty((7, 7))
    for s in range(7):
        for r in range(7):
            i, k = 3 * s, 3 * r
            g = gram[i:i + 3, k:k + 3]
            D[s, r] = (g[0, 0] * (g[1, 1] * g[2, 2] - g[1, 2] * g[2, 1])
                       - g[0, 1] * (g[1, 0] * g[2, 2] - g[1, 2] * g[2, 0])
                       + g[0, 2] * (g[1, 0] * g[2, 1] - g[1, 1] * g[2, 0]))
    WD = np.zeros((7, 7))
    for a in range(7):
        for b in range(7):
            for c in range(7):
                WD[a, b] += _WMAT[a, c] * D[c, b]
    N = np.zeros((7, 7))  # W D W^T
    for a in range(7):
        for b in range(7):
            for c in range(7):
                N[a, b] += WD[a, c] * _WMAT[b, c]
    N = 0.5 * (N + N.T)
    evals, evecs = eigh_jacobi(N)
    zero = np.zeros((3, 3))
    if evals[6] <= 0:
        return zero, zero, ZERO_MATRIX, evals
    x = np.empty(7)
    status = GENERIC
    g_alt = np.zeros(3)
    if evals[5] <= _DEGENERATE_RATIO * evals[6]:
        if not _degenerate_monomials(evecs[:, 6].copy(), x):
            return zero, zero, ZERO_COEFFICIENT, evals
        status = DEGENERATE
    else:
        x[:] = evecs[:, 0]
        if evals[5] <= _NEAR_DEGENERATE_RATIO * evals[6]:
            x_alt = np.empty(7)
            if _degenerate_monomials(evecs[:, 6].copy(), x_alt):
                g_alt = _g_from_monomials(x_alt)
                if _usable(g_alt):
                    status = NEAR_DEGENERATE
    g = _g_from_monomials(x)
    if not _usable(g):
        return zero, zero, SINGULAR_G, evals
    M = np.ascontiguousarray(p[ref].T)
    Ms_inv = _inv3(np.ascontiguousarray(p_star[ref].T))
    G = _mm3(np.ascontiguousarray(M * g), Ms_inv)  # G = M diag(g) M*^-1  (15)
    if not np.all(np.isfinite(G)):
        return zero, zero, SINGULAR_G, evals
    G_alt = _mm3(np.ascontiguousarray(M * g_alt), Ms_inv) if status == NEAR_DEGENERATE else zero
    return G, G_alt, status, evals


# --- reference triples (section 4.2) --------------------------------------------------------


@njit("f8(f8[:, ::1], i8, i8, i8)", cache=True, error_model="numpy")
def _quality(p, i, k, l):
    """servo.estimation._triangle_quality of one triangle: 4 sqrt(3) area / (a^2 + b^2 + c^2)."""
    abx, aby = p[k, 0] - p[i, 0], p[k, 1] - p[i, 1]
    acx, acy = p[l, 0] - p[i, 0], p[l, 1] - p[i, 1]
    bcx, bcy = p[l, 0] - p[k, 0], p[l, 1] - p[k, 1]
    area = 0.5 * abs(abx * acy - aby * acx)
    sides = abx * abx + aby * aby + acx * acx + acy * acy + bcx * bcx + bcy * bcy
    return 4.0 * math.sqrt(3.0) * area / max(sides, 1e-300)


@njit("f8[::1](f8[:, ::1], i8[:, ::1])", cache=True, error_model="numpy")
def _double_areas(p, idx):
    """Twice the area of each triangle, shoelace on centred coordinates (as estimation._all_double_areas)."""
    n = p.shape[0]
    cx, cy = 0.0, 0.0
    for j in range(n):
        cx += p[j, 0]
        cy += p[j, 1]
    cx, cy = cx / n, cy / n
    x, y = p[:, 0] - cx, p[:, 1] - cy
    out = np.empty(idx.shape[0])
    for r in range(idx.shape[0]):
        i, k, l = idx[r, 0], idx[r, 1], idx[r, 2]
        out[r] = abs((x[i] * y[k] - x[k] * y[i]) + (x[k] * y[l] - x[l] * y[k]) + (x[l] * y[i] - x[i] * y[l]))
    return out


@njit("Tuple((i8[:, ::1], i8))(f8[:, ::1], f8[:, ::1], i8[:, ::1], i8, i8, f8)", cache=True,
      error_model="numpy")
def reference_triples(p, p_star, idx, extra, top, min_quality):
    """servo.estimation.choose_reference and other_references in one pass: the triple of ``idx`` (all
    triples, vpx.triples) with the largest min(area in p, area in p*) that is not (nearly) collinear
    in either image, then up to ``extra`` more, each sharing as few points as possible with the ones
    before (greedy on the same criterion); only the ``top`` best-scoring triples are considered.
    Returns (refs (1 + extra, 3), count found).

    The numpy functions sort the scores and scan them in order; here each search is a pass for the
    best-scoring triple that qualifies (ties: the lower index, as the stable sort), no sort: the
    few searches cost less than sorting (n choose 3) scores."""
    m = idx.shape[0]
    score = 0.5 * np.minimum(_double_areas(p, idx), _double_areas(p_star, idx))
    thr = 0.0
    if m > top:
        thr = np.partition(score, m - top)[m - top]  # the top-th largest score
    ok = np.full(m, -1, dtype=np.int64)  # collinearity test, computed when needed
    refs = -np.ones((1 + extra, 3), dtype=np.int64)
    used = np.zeros(p.shape[0], dtype=np.int64)
    count = 0
    for slot in range(1 + extra):
        best = -1
        for max_shared in range(3 if slot > 0 else 1):
            while True:
                best, best_score = -1, 0.0
                for t in range(m):
                    sc = score[t]
                    if sc > best_score and sc >= thr and ok[t] != 0 and \
                            used[idx[t, 0]] + used[idx[t, 1]] + used[idx[t, 2]] <= max_shared:
                        best, best_score = t, sc
                if best < 0:
                    break
                if ok[best] < 0:
                    i, k, l = idx[best, 0], idx[best, 1], idx[best, 2]
                    ok[best] = 1 if min(_quality(p, i, k, l), _quality(p_star, i, k, l)) >= min_quality else 0
                if ok[best] == 1:
                    break
            if best >= 0:
                break
        if best < 0:
            break
        refs[slot] = idx[best]
        used[idx[best]] = 1
        count += 1
    return refs, count


# --- H -> (R, t/d*, n*) (section 4.3) -------------------------------------------------------


@njit(cache=True, inline="always", error_model="numpy")
def _mv(A, x):
    out = np.empty(3)
    for i in range(3):
        out[i] = A[i, 0] * x[0] + A[i, 1] * x[1] + A[i, 2] * x[2]
    return out


@njit("Tuple((f8[:, :, ::1], f8[:, ::1], f8[:, ::1], i8))(f8[:, ::1], f8[:, ::1], f8[:, ::1])", cache=True,
      error_model="numpy")
def decompose(H, m_ref, ms_ref):
    """servo.estimation.homography_solutions followed by decompose_homography's visibility test
    (same construction, same order): H normalised to sigma_2 = 1, the reference points m_ref,
    ms_ref (k, 3) in both frames. Returns (Rs, ts, ns, count): the first ``count`` solutions are the
    physical ones (all of them if none passes)."""
    Rs, ts, ns = np.zeros((4, 3, 3)), np.zeros((4, 3)), np.zeros((4, 3))
    _, s, Vt = svd3(H)
    s3sq, s1sq = s[2] ** 2, s[0] ** 2
    if s1sq - s3sq < 1e-12:
        Rs[0] = H / np.cbrt(_det3(H))
        ns[0, 2] = 1.0
        return Rs, ts, ns, 1
    v1, v2, v3 = Vt[0].copy(), Vt[1].copy(), Vt[2].copy()
    a = math.sqrt(max(1.0 - s3sq, 0.0))
    b = math.sqrt(max(s1sq - 1.0, 0.0))
    c = math.sqrt(s1sq - s3sq)
    Hv2 = _mv(H, v2)
    for k in range(2):
        u = (a * v1 + b * v3) / c if k == 0 else (a * v1 - b * v3) / c
        Hu = _mv(H, u)
        n = np.cross(v2, u)
        U = np.empty((3, 3))
        W = np.empty((3, 3))
        U[:, 0], U[:, 1], U[:, 2] = v2, u, n
        W[:, 0], W[:, 1], W[:, 2] = Hv2, Hu, np.cross(Hv2, Hu)
        R = _mm3(W, np.ascontiguousarray(U.T))
        t = _mv(H - R, n)
        Rs[2 * k], ts[2 * k], ns[2 * k] = R, t, n
        Rs[2 * k + 1], ts[2 * k + 1], ns[2 * k + 1] = R, -t, -n
    keep = np.empty(4, dtype=np.int64)
    count = 0
    for k in range(4):
        front = True
        Rn = _mv(Rs[k], ns[k])
        for r in range(m_ref.shape[0]):
            if not (np.dot(ms_ref[r], ns[k]) > 0 and np.dot(m_ref[r], Rn) > 0):
                front = False
                break
        if front:
            keep[count] = k
            count += 1
    if count == 0:  # numerical edge (n nearly parallel to the image plane): keep them all
        return Rs, ts, ns, 4
    return Rs[keep[:count]].copy(), ts[keep[:count]].copy(), ns[keep[:count]].copy(), count


@njit("Tuple((f8[::1], f8[::1]))(f8[:, ::1], f8[:, ::1], f8[::1], f8[::1], f8[:, ::1], f8[:, ::1], b1[::1])",
      cache=True, error_model="numpy")
def rho_beta(H, R, t, n, m, ms, on_plane):
    """servo.estimation._rho_beta: rho m = H m* + beta t in least squares for every point, the
    exact first case of (34) on the plane (on_plane)."""
    N = m.shape[0]
    rho, beta = np.empty(N), np.empty(N)
    tt = t[0] * t[0] + t[1] * t[1] + t[2] * t[2]
    a22 = tt + 1e-12
    r = _det3(H)
    nc = _mv(R, n)
    for j in range(N):
        Hm = _mv(H, ms[j])
        a11 = m[j, 0] * m[j, 0] + m[j, 1] * m[j, 1] + m[j, 2] * m[j, 2]
        a12 = -(m[j, 0] * t[0] + m[j, 1] * t[1] + m[j, 2] * t[2])
        b1 = m[j, 0] * Hm[0] + m[j, 1] * Hm[1] + m[j, 2] * Hm[2]
        b2 = -(Hm[0] * t[0] + Hm[1] * t[1] + Hm[2] * t[2])
        det = a11 * a22 - a12 * a12
        rho[j] = (b1 * a22 - a12 * b2) / det
        beta[j] = (a11 * b2 - a12 * b1) / det
        if on_plane[j]:
            rho[j] = r * (ms[j, 0] * n[0] + ms[j, 1] * n[1] + ms[j, 2] * n[2]) / (
                m[j, 0] * nc[0] + m[j, 1] * nc[1] + m[j, 2] * nc[2])
            beta[j] = 0.0
    return rho, beta


@njit("f8[:, ::1](f8[:, ::1], f8[:, ::1], f8[:, ::1], f8[:, ::1])", cache=True, error_model="numpy")
def _normalised_homography(G, K, Kinv, m_ref_ms_ref):
    """servo.estimation.normalise_homography(K^-1 G K, m_ref, ms_ref) ([MC00] eq. 32); m_ref_ms_ref
    stacks the reference points' m (first 3 rows) and m* (last 3)."""
    H = _mm3(_mm3(Kinv, G), K)
    s = svd3(H)[1]
    H = H / s[1]
    acc = 0.0
    for r in range(3):
        Hms = _mv(H, m_ref_ms_ref[3 + r])
        acc += m_ref_ms_ref[r, 0] * Hms[0] + m_ref_ms_ref[r, 1] * Hms[1] + m_ref_ms_ref[r, 2] * Hms[2]
    if acc < 0:
        H = -H
    return H


@njit("i8[::1](f8[:, ::1], f8[:, :, ::1], f8[:, ::1], f8[:, ::1], i8, f8[:, ::1], f8[:, ::1])", cache=True,
      error_model="numpy")
def _violations(H, Rs, ts, ns, count, m, ms):
    """servo.estimation._visibility_violations of each candidate: points with rho <= 0."""
    out = np.zeros(count, dtype=np.int64)
    none = np.zeros(m.shape[0], dtype=np.bool_)
    for k in range(count):
        R, t, nv = np.ascontiguousarray(Rs[k]), np.ascontiguousarray(ts[k]), np.ascontiguousarray(ns[k])
        rho = rho_beta(H, R, t, nv, m, ms, none)[0]
        out[k] = np.sum(rho <= 0)
    return out


@njit("Tuple((i8, f8[:, ::1], f8[:, :, ::1], f8[:, ::1], f8[:, ::1], i8, i8[::1], f8[:, ::1], f8[:, :, ::1], "
      "f8[:, ::1], f8[:, ::1], i8, i8[::1]))(f8[:, ::1], f8[:, ::1], f8[:, ::1], f8[:, ::1], f8[:, ::1], "
      "f8[:, ::1], i8[::1])", cache=True, error_model="numpy")
def plane(p_h, ps_h, m, ms, K, Kinv, ref):
    """One reference plane of HL: hl_collineation, H = K^-1 G K normalised (32), its physical
    solutions (33) and their visibility violations; the same for the closed form's H when nearly
    degenerate (else count_alt = 0). Returns (status, H, Rs, ts, ns, count, viol, H_alt, Rs_alt,
    ts_alt, ns_alt, count_alt, viol_alt)."""
    G, G_alt, status, _ = hl_collineation(p_h, ps_h, ref)
    refs = np.empty((6, 3))
    for r in range(3):
        refs[r] = m[ref[r]]
        refs[3 + r] = ms[ref[r]]
    m_ref, ms_ref = np.ascontiguousarray(refs[:3]), np.ascontiguousarray(refs[3:])
    empty_R, empty_v, empty_i = np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    if status < 0:
        z = np.zeros((3, 3))
        return status, z, empty_R, empty_v, empty_v, 0, empty_i, z, empty_R, empty_v, empty_v, 0, empty_i
    H = _normalised_homography(G, K, Kinv, refs)
    Rs, ts, ns, count = decompose(H, m_ref, ms_ref)
    viol = _violations(H, Rs, ts, ns, count, m, ms)
    if status != NEAR_DEGENERATE:
        return status, H, Rs, ts, ns, count, viol, np.zeros((3, 3)), empty_R, empty_v, empty_v, 0, empty_i
    H2 = _normalised_homography(G_alt, K, Kinv, refs)
    Rs2, ts2, ns2, count2 = decompose(H2, m_ref, ms_ref)
    viol2 = _violations(H2, Rs2, ts2, ns2, count2, m, ms)
    return status, H, Rs, ts, ns, count, viol, H2, Rs2, ts2, ns2, count2, viol2


@njit("f8(f8[:, ::1], f8[:, ::1])", cache=True, error_model="numpy")
def _angle_between(A, B):
    """servo.geometry.rotation_angle(A B^T)."""
    C = _mm3(A, np.ascontiguousarray(B.T))
    sx, sy, sz = 0.5 * (C[2, 1] - C[1, 2]), 0.5 * (C[0, 2] - C[2, 0]), 0.5 * (C[1, 0] - C[0, 1])
    return math.atan2(math.sqrt(sx * sx + sy * sy + sz * sz), (C[0, 0] + C[1, 1] + C[2, 2] - 1.0) / 2.0)


@njit("f8[::1](f8[:, :, ::1], i8, f8[:, :, :, ::1], i8[::1])", cache=True, error_model="numpy")
def agreement(Rs, count, other_Rs, other_counts):
    """For each candidate rotation: the sum over the other planes of the angle to the nearest of that
    plane's rotations (section 4.3: the rotation is common to every plane's decomposition)."""
    out = np.zeros(count)
    for k in range(count):
        for q in range(other_counts.size):
            best = np.inf
            for r in range(other_counts[q]):
                R_other = np.ascontiguousarray(other_Rs[q, r])
                best = min(best, _angle_between(np.ascontiguousarray(Rs[k]), R_other))
            out[k] += best
    return out


# --- the first call of HL, whole (servo.estimation._estimate_hl_compiled) ---------------------

# disambiguation codes of hl_first
UNIQUE, OTHER_PLANES, NORMAL_PRIOR = 0, 1, 2
NO_REFERENCE = -4  # status: every candidate triple is (nearly) collinear


@njit("f8(f8[:, ::1], f8[:, ::1], f8[:, ::1], f8[::1], f8[:, ::1], f8[::1])", cache=True, error_model="numpy")
def transfer_rms_px(p, K, H, t, ms, beta):
    """servo.estimation._transfer_rms_px: rms distance (px) between p_j and the image of
    H m*_j + beta_j t; inf if a point is behind the camera."""
    acc = 0.0
    for j in range(p.shape[0]):
        q = _mv(H, ms[j])
        q0, q1, q2 = q[0] + beta[j] * t[0], q[1] + beta[j] * t[1], q[2] + beta[j] * t[2]
        if q2 <= 0:
            return np.inf
        u, v = q0 / q2, q1 / q2
        e0 = K[0, 0] * u + K[0, 1] * v + K[0, 2] - p[j, 0]
        e1 = K[1, 0] * u + K[1, 1] * v + K[1, 2] - p[j, 1]
        acc += e0 * e0 + e1 * e1
    return math.sqrt(acc / p.shape[0])


@njit(cache=True, error_model="numpy")
def _choose(Rs, ns, count, viol, other_Rs, other_counts, normal_prior, ambiguity_ratio, ambiguity_rad):
    """servo.estimation's disambiguation without previous (section 4.3): the candidate with the fewest
    visibility violations, then the best agreement with the other planes' rotations; if the best two
    are indistinguishable, the one whose normal is nearest the prior. Returns (index, code)."""
    if count == 1:
        return 0, UNIQUE
    agree = agreement(Rs, count, other_Rs, other_counts)
    i0, i1 = -1, -1  # the first two in the stable order of (viol, agree)
    for i in range(count):
        if i0 < 0 or viol[i] < viol[i0] or (viol[i] == viol[i0] and agree[i] < agree[i0]):
            i0, i1 = i, i0
        elif i1 < 0 or viol[i] < viol[i1] or (viol[i] == viol[i1] and agree[i] < agree[i1]):
            i1 = i
    if viol[i0] == viol[i1] and agree[i1] <= ambiguity_ratio * agree[i0] + ambiguity_rad:
        d0 = ns[i0, 0] * normal_prior[0] + ns[i0, 1] * normal_prior[1] + ns[i0, 2] * normal_prior[2]
        d1 = ns[i1, 0] * normal_prior[0] + ns[i1, 1] * normal_prior[1] + ns[i1, 2] * normal_prior[2]
        return (i1 if d1 > d0 else i0), NORMAL_PRIOR
    return i0, OTHER_PLANES


@njit("Tuple((i8, i8, i8, f8[:, :, ::1], f8[:, ::1], f8[:, ::1], i8[::1], i8[:, ::1], f8[::1], f8[::1], "
      "f8[:, ::1], f8[:, ::1], f8[::1], f8[::1], f8[:, ::1], b1, f8, f8, b1))"
      "(f8[:, ::1], f8[:, ::1], f8[:, ::1], i8[:, ::1], i8, i8, f8, f8[::1], f8, f8)", cache=True,
      error_model="numpy")
def hl_first(p, p_star, K, idx, extra, top, min_quality, normal_prior, ambiguity_ratio, ambiguity_rad):
    """HL without previous, from the pixels to the disambiguated solution, in one call: the same steps
    as servo.estimation's numpy path (_estimate_plane_method): reference triples (4.2) among ``idx``
    (all triples), the plane's H (15, 32), its physical solutions (33), the disambiguation by
    ``extra`` other planes and the normal prior (4.3), rho and beta (34, virtual parallax), and near
    degeneracy the closed form's H kept if it reprojects better. Returns (status, disambiguation
    code, count, Rs, ts, ns (the candidates), ref, the other references used, rho, beta, H, R, t, n,
    m* (n, 3), nearly degenerate, its rms (generic g), its rms (closed form), closed form kept)."""
    n = p.shape[0]
    Kinv = _inv3(K)
    p_h, ps_h = np.ones((n, 3)), np.ones((n, 3))
    p_h[:, :2] = p
    ps_h[:, :2] = p_star
    m, ms = np.empty((n, 3)), np.empty((n, 3))
    for j in range(n):
        m[j] = _mv(Kinv, p_h[j])
        ms[j] = _mv(Kinv, ps_h[j])
    refs, nref = reference_triples(p, p_star, idx, extra, top, min_quality)
    ref = refs[0].copy()
    z33, z3, zRs, zv = np.zeros((3, 3)), np.zeros(3), np.zeros((0, 3, 3)), np.zeros((0, 3))
    no_refs, zn = np.zeros((0, 3), dtype=np.int64), np.zeros(n)
    if nref == 0:
        return (NO_REFERENCE, -1, 0, zRs, zv, zv, ref, no_refs, zn, zn, z33, z33, z3, z3, ms, False, 0.0, 0.0,
                False)
    status, H, Rs, ts, ns, count, viol, H2, Rs2, ts2, ns2, count2, viol2 = plane(p_h, ps_h, m, ms, K, Kinv,
                                                                                  ref)
    if status < 0:
        return (status, -1, 0, zRs, zv, zv, ref, no_refs, zn, zn, z33, z33, z3, z3, ms, False, 0.0, 0.0,
                False)
    # the other planes' rotations (needed unless the decomposition is unique)
    other_Rs = np.zeros((nref - 1, 4, 3, 3))
    other_counts = np.zeros(nref - 1, dtype=np.int64)
    other_ok = np.zeros(nref - 1, dtype=np.bool_)
    if count > 1 or count2 > 1:
        for q in range(1, nref):
            st, _, R_q, _, _, c_q, _, _, _, _, _, _, _ = plane(p_h, ps_h, m, ms, K, Kinv, refs[q].copy())
            if st >= 0:
                other_Rs[q - 1, :c_q] = R_q
                other_counts[q - 1] = c_q
                other_ok[q - 1] = True
    used = np.flatnonzero(other_ok)
    oR, oc = np.ascontiguousarray(other_Rs[used]), np.ascontiguousarray(other_counts[used])
    on_plane = np.zeros(n, dtype=np.bool_)
    on_plane[ref] = True
    i, code = _choose(Rs, ns, count, viol, oR, oc, normal_prior, ambiguity_ratio, ambiguity_rad)
    R, t, nv = np.ascontiguousarray(Rs[i]), np.ascontiguousarray(ts[i]), np.ascontiguousarray(ns[i])
    rho, beta = rho_beta(H, R, t, nv, m, ms, on_plane)
    err, err2, switched = 0.0, 0.0, False
    if count2 > 0:
        err = transfer_rms_px(p, K, H, t, ms, beta)
        i2, code2 = _choose(Rs2, ns2, count2, viol2, oR, oc, normal_prior, ambiguity_ratio, ambiguity_rad)
        R2, t2 = np.ascontiguousarray(Rs2[i2]), np.ascontiguousarray(ts2[i2])
        n2 = np.ascontiguousarray(ns2[i2])
        rho2, beta2 = rho_beta(H2, R2, t2, n2, m, ms, on_plane)
        err2 = transfer_rms_px(p, K, H2, t2, ms, beta2)
        if err2 < err:
            switched = True
            H, Rs, ts, ns, count, code = H2, Rs2, ts2, ns2, count2, code2
            R, t, nv, rho, beta = R2, t2, n2, rho2, beta2
    ref_used = np.empty((used.size if (count > 1 or count2 > 1) else 0, 3), dtype=np.int64)
    for q in range(ref_used.shape[0]):
        ref_used[q] = refs[1 + used[q]]
    return (status, code, count, Rs, ts, ns, ref, ref_used, rho, beta, H, R, t, nv, ms, count2 > 0, err, err2,
            switched)


@njit(cache=True, error_model="numpy")
def _nearest(Rs, ts, ns, count, R0, t0, n0):
    """servo.estimation._solution_distance's nearest candidate to (R0, t0, n0): rotation angle
    + |t - t0| + |n - n0| (the first of equals)."""
    best, best_d = 0, np.inf
    for k in range(count):
        d = _angle_between(np.ascontiguousarray(Rs[k]), R0)
        dt, dn = 0.0, 0.0
        for a in range(3):
            dt += (ts[k, a] - t0[a]) ** 2
            dn += (ns[k, a] - n0[a]) ** 2
        d += math.sqrt(dt) + math.sqrt(dn)
        if d < best_d:
            best, best_d = k, d
    return best


@njit("Tuple((i8, i8, f8[:, :, ::1], f8[:, ::1], f8[:, ::1], f8[::1], f8[::1], f8[:, ::1], f8[:, ::1], "
      "f8[::1], f8[::1], f8[:, ::1], b1, f8, f8, b1))"
      "(f8[:, ::1], f8[:, ::1], f8[:, ::1], i8[::1], f8[:, ::1], f8[::1], f8[::1])",
      cache=True, error_model="numpy")
def hl_previous(p, p_star, K, ref, R0, t0, n0):
    """HL with previous= (its reference points ``ref`` kept, the solution nearest to (R0, t0, n0),
    section 4.3) in one call, as servo.estimation's numpy path: H, its physical solutions, rho and
    beta, and near degeneracy the closed form's H kept if it reprojects better. Returns (status,
    count, Rs, ts, ns (the candidates), rho, beta, H, R, t, n, m* (n, 3), nearly degenerate, its rms
    (generic g), its rms (closed form), closed form kept)."""
    n = p.shape[0]
    Kinv = _inv3(K)
    p_h, ps_h = np.ones((n, 3)), np.ones((n, 3))
    p_h[:, :2] = p
    ps_h[:, :2] = p_star
    m, ms = np.empty((n, 3)), np.empty((n, 3))
    for j in range(n):
        m[j] = _mv(Kinv, p_h[j])
        ms[j] = _mv(Kinv, ps_h[j])
    status, H, Rs, ts, ns, count, _, H2, Rs2, ts2, ns2, count2, _ = plane(p_h, ps_h, m, ms, K, Kinv, ref)
    if status < 0:
        zn, z33 = np.zeros(n), np.zeros((3, 3))
        return (status, 0, Rs, ts, ns, zn, zn, z33, z33, np.zeros(3), np.zeros(3), ms, False, 0.0, 0.0, False)
    on_plane = np.zeros(n, dtype=np.bool_)
    on_plane[ref] = True
    i = _nearest(Rs, ts, ns, count, R0, t0, n0)
    R, t, nv = np.ascontiguousarray(Rs[i]), np.ascontiguousarray(ts[i]), np.ascontiguousarray(ns[i])
    rho, beta = rho_beta(H, R, t, nv, m, ms, on_plane)
    err, err2, switched = 0.0, 0.0, False
    if count2 > 0:
        err = transfer_rms_px(p, K, H, t, ms, beta)
        i2 = _nearest(Rs2, ts2, ns2, count2, R0, t0, n0)
        R2, t2 = np.ascontiguousarray(Rs2[i2]), np.ascontiguousarray(ts2[i2])
        n2 = np.ascontiguousarray(ns2[i2])
        rho2, beta2 = rho_beta(H2, R2, t2, n2, m, ms, on_plane)
        err2 = transfer_rms_px(p, K, H2, t2, ms, beta2)
        if err2 < err:
            switched = True
            H, Rs, ts, ns, count = H2, Rs2, ts2, ns2, count2
            R, t, nv, rho, beta = R2, t2, n2, rho2, beta2
    return (status, count, Rs, ts, ns, rho, beta, H, R, t, nv, ms, count2 > 0, err, err2, switched)


# --- the plane model of the refinement (servo.estimation._homography_model) -------------------


@njit(cache=True, error_model="numpy")
def plane_model(G, p, p_star, K, ref, R0, t0, n0, normal_prior, use_prior, out_Rtn, out_H, out_rho):
    """servo.estimation._homography_model after OpenCV's least-squares G (p ~ G p*): H = K^-1 G K
    normalised (32, the sign by every point), its physical solutions (33) for the reference points
    ``ref``, the one whose normal is nearest ``normal_prior`` (use_prior) or nearest (R0, t0, n0),
    rho of every point on the plane (34). Fills out_Rtn (5, 3: R, t, n as rows), out_H, out_rho (n,);
    returns G's transfer rms (px), or -1 when a point maps behind the camera."""
    N = p.shape[0]
    acc = 0.0
    for j in range(N):
        q0 = G[0, 0] * p_star[j, 0] + G[0, 1] * p_star[j, 1] + G[0, 2]
        q1 = G[1, 0] * p_star[j, 0] + G[1, 1] * p_star[j, 1] + G[1, 2]
        q2 = G[2, 0] * p_star[j, 0] + G[2, 1] * p_star[j, 1] + G[2, 2]
        if not q2 > 0:
            return -1.0
        e0, e1 = q0 / q2 - p[j, 0], q1 / q2 - p[j, 1]
        acc += e0 * e0 + e1 * e1
    rms = math.sqrt(acc / N)
    Kinv = _inv3(K)
    m, ms = np.empty((N, 3)), np.empty((N, 3))
    for j in range(N):
        for a in range(3):
            m[j, a] = Kinv[a, 0] * p[j, 0] + Kinv[a, 1] * p[j, 1] + Kinv[a, 2]
            ms[j, a] = Kinv[a, 0] * p_star[j, 0] + Kinv[a, 1] * p_star[j, 1] + Kinv[a, 2]
    H = _mm3(_mm3(Kinv, G), K)
    s1 = svd3(H)[1][1]
    sign = 0.0
    for j in range(N):
        for a in range(3):
            sign += m[j, a] * (H[a, 0] * ms[j, 0] + H[a, 1] * ms[j, 1] + H[a, 2] * ms[j, 2])
    scale = (1.0 if sign >= 0 else -1.0) / s1
    for a in range(3):
        for b in range(3):
            H[a, b] *= scale
    m_ref, ms_ref = np.empty((3, 3)), np.empty((3, 3))
    for r in range(3):
        for a in range(3):
            m_ref[r, a], ms_ref[r, a] = m[ref[r], a], ms[ref[r], a]
    Rs, ts, ns, count = decompose(H, m_ref, ms_ref)
    best = 0
    if use_prior:
        best_d = -np.inf
        for k in range(count):
            d = ns[k, 0] * normal_prior[0] + ns[k, 1] * normal_prior[1] + ns[k, 2] * normal_prior[2]
            if d > best_d:
                best, best_d = k, d
    else:
        best = _nearest(Rs, ts, ns, count, R0, t0, n0)
    r = _det3(H)
    for a in range(3):
        for b in range(3):
            out_Rtn[a, b] = Rs[best, a, b]
            out_H[a, b] = H[a, b]
        out_Rtn[3, a], out_Rtn[4, a] = ts[best, a], ns[best, a]
    nc = np.empty(3)
    for a in range(3):
        nc[a] = Rs[best, a, 0] * ns[best, 0] + Rs[best, a, 1] * ns[best, 1] + Rs[best, a, 2] * ns[best, 2]
    for j in range(N):
        out_rho[j] = r * (ms[j, 0] * ns[best, 0] + ms[j, 1] * ns[best, 1] + ms[j, 2] * ns[best, 2]) / (
            m[j, 0] * nc[0] + m[j, 1] * nc[1] + m[j, 2] * nc[2])
    return rms
