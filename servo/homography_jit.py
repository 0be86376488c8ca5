"""Compiled (numba) HL ([MC00] sections 4.2-4.3): servo.virtual_parallax's and servo.estimation's
numpy path, fused into a few kernels.

:func:`hl_collineation` does what ``servo.estimation._collineation("hl", ...)`` does with
:func:`servocell.servo.virtual_parallax.hl_diagonal_collineation`: the change of projective basis
(15), the epipolar lines at the seven sample g (22), the normal matrix C^T C of (26) by Cauchy-Binet
(O(n)), its eigen-decomposition, g from the corrected (27) and, when (nearly) degenerate, the closed
form (28)-(31); then G = M diag(g) M*^-1 (15). :func:`hl_first` and :func:`hl_previous` are HL's
whole first call and servo-loop call; :func:`plane_model` the refinement's plane model. The numpy
functions stay the reference (tests/test_estimation.py compares the two); these avoid their ~40
small array calls per plane, which made the first call of the estimator (4 planes) cost milliseconds.

Nothing is compiled at import: each kernel compiles at its first call (``cache=True``: loaded from
numba's cache after the first run on a machine), which servo.estimation.warm_up makes before a servo
loop starts. For a cold compile of seconds rather than minutes the kernels are written in scalar
loops only: no array slice assignment, fancy indexing, array expressions, np.sort / partition /
cross / eye (numba compiles a generic implementation of each, with its error paths, for every type
combination it meets) and no ``inline="always"`` (numba's IR inlining is slow).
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


# --- small dense helpers (scalar loops) ------------------------------------------------------


@njit(cache=True, error_model="numpy")
def _copy2(A):
    out = np.empty((A.shape[0], A.shape[1]))
    for i in range(A.shape[0]):
        for j in range(A.shape[1]):
            out[i, j] = A[i, j]
    return out


@njit(cache=True, error_model="numpy")
def _eye(n):
    out = np.zeros((n, n))
    for i in range(n):
        out[i, i] = 1.0
    return out


@njit(cache=True, error_model="numpy")
def _ascending_order(v):
    """Indices sorting v ascending (insertion sort, stable: for the few values here)."""
    n = v.shape[0]
    order = np.empty(n, dtype=np.int64)
    for i in range(n):
        order[i] = i
    for i in range(1, n):
        o, k = order[i], i - 1
        while k >= 0 and v[order[k]] > v[o]:
            order[k + 1] = order[k]
            k -= 1
        order[k + 1] = o
    return order


@njit(cache=True, error_model="numpy")
def _det3(M):
    return (M[0, 0] * (M[1, 1] * M[2, 2] - M[1, 2] * M[2, 1])
            - M[0, 1] * (M[1, 0] * M[2, 2] - M[1, 2] * M[2, 0])
            + M[0, 2] * (M[1, 0] * M[2, 1] - M[1, 1] * M[2, 0]))


@njit(cache=True, error_model="numpy")
def _mm3(A, B):
    """A @ B for 3 x 3 matrices (numba's @ calls BLAS: slower at this size)."""
    out = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            out[i, j] = A[i, 0] * B[0, j] + A[i, 1] * B[1, j] + A[i, 2] * B[2, j]
    return out


@njit(cache=True, error_model="numpy")
def _mv(A, x):
    out = np.empty(3)
    for i in range(3):
        out[i] = A[i, 0] * x[0] + A[i, 1] * x[1] + A[i, 2] * x[2]
    return out


@njit(cache=True, error_model="numpy")
def _inv3(M):
    out = np.empty((3, 3))
    c00 = M[1, 1] * M[2, 2] - M[1, 2] * M[2, 1]
    c01 = M[1, 2] * M[2, 0] - M[1, 0] * M[2, 2]
    c02 = M[1, 0] * M[2, 1] - M[1, 1] * M[2, 0]
    det = M[0, 0] * c00 + M[0, 1] * c01 + M[0, 2] * c02
    out[0, 0] = c00 / det
    out[1, 0] = c01 / det
    out[2, 0] = c02 / det
    out[0, 1] = (M[0, 2] * M[2, 1] - M[0, 1] * M[2, 2]) / det
    out[1, 1] = (M[0, 0] * M[2, 2] - M[0, 2] * M[2, 0]) / det
    out[2, 1] = (M[0, 1] * M[2, 0] - M[0, 0] * M[2, 1]) / det
    out[0, 2] = (M[0, 1] * M[1, 2] - M[0, 2] * M[1, 1]) / det
    out[1, 2] = (M[0, 2] * M[1, 0] - M[0, 0] * M[1, 2]) / det
    out[2, 2] = (M[0, 0] * M[1, 1] - M[0, 1] * M[1, 0]) / det
    return out


@njit(cache=True, error_model="numpy")
def _columns_of(p, ref):
    """The 3 x 3 matrix whose columns are the rows ref[0..2] of p (n, 3)."""
    M = np.empty((3, 3))
    for r in range(3):
        for a in range(3):
            M[a, r] = p[ref[r], a]
    return M


@njit(cache=True, error_model="numpy")
def eigh_jacobi(A):
    """Eigenvalues (ascending) and eigenvectors (columns) of the symmetric matrix A by cyclic Jacobi
    rotations, stopped when every off-diagonal entry is below 1e-16 sqrt(|a_pp a_qq|) (for a positive
    semi-definite A such as C^T C this resolves the small eigenvalues to high relative accuracy,
    Demmel & Veselic 1992). LAPACK's eigh through numba costs more than the rest of a plane for
    these 7 x 7 and 3 x 3 matrices."""
    n = A.shape[0]
    A = _copy2(A)
    V = _eye(n)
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
                    A[k, p] = c * akp - s * akq
                    A[k, q] = s * akp + c * akq
                for k in range(n):  # J^T A
                    apk, aqk = A[p, k], A[q, k]
                    A[p, k] = c * apk - s * aqk
                    A[q, k] = s * apk + c * aqk
                A[p, q] = 0.0
                A[q, p] = 0.0
                for k in range(n):
                    vkp, vkq = V[k, p], V[k, q]
                    V[k, p] = c * vkp - s * vkq
                    V[k, q] = s * vkp + c * vkq
        if not rotated:
            break
    diag = np.empty(n)
    for k in range(n):
        diag[k] = A[k, k]
    order = _ascending_order(diag)
    evals, evecs = np.empty(n), np.empty((n, n))
    for r in range(n):
        evals[r] = diag[order[r]]
        for i in range(n):
            evecs[i, r] = V[i, order[r]]
    return evals, evecs


@njit(cache=True, error_model="numpy")
def svd3(H):
    """U, s (descending), V^T of a 3 x 3 matrix by one-sided Jacobi (Hestenes) rotations of its
    columns: accurate to rounding without forming H^T H."""
    A = _copy2(H)
    V = _eye(np.int64(3))  # np.int64: a literal 3 would compile _eye once more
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
                    A[k, i] = c * aki - s * akj
                    A[k, j] = s * aki + c * akj
                    vki, vkj = V[k, i], V[k, j]
                    V[k, i] = c * vki - s * vkj
                    V[k, j] = s * vki + c * vkj
        if not rotated:
            break
    neg = np.empty(3)
    for k in range(3):
        neg[k] = -math.sqrt(A[0, k] * A[0, k] + A[1, k] * A[1, k] + A[2, k] * A[2, k])
    order = _ascending_order(neg)  # descending singular values
    U, Vt, s_out = np.empty((3, 3)), np.empty((3, 3)), np.empty(3)
    for r in range(3):
        k = order[r]
        sk = -neg[k]
        s_out[r] = sk
        for i in range(3):
            U[i, r] = A[i, k] / sk if sk > 0 else 0.0
            Vt[r, i] = V[i, k]
    return U, s_out, Vt


# --- the collineation of one reference plane (section 4.2) ----------------------------------


@njit(cache=True, error_model="numpy")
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
    V = eigh_jacobi(AtA)[1]
    g = np.empty(3)
    for a in range(3):
        g[a] = V[a, 0]
    return g


@njit(cache=True, error_model="numpy")
def _degenerate_monomials(c, x):
    """vpx._degenerate_monomials of the eigenvector c (column 6 of V) into x; False if a coefficient
    is zero."""
    cmin, cmax = np.inf, 0.0
    for k in range(6):
        cmin, cmax = min(cmin, abs(c[k, 6])), max(cmax, abs(c[k, 6]))
    if cmin <= 1e-12 * cmax:
        return False
    for k in range(6):
        x[k] = _SIGNS[k] / c[k, 6]
    x[6] = np.cbrt(x[0] * x[3] * x[4])  # gu gv gw = cbrt(gu^2 gv * gv^2 gw * gw^2 gu)
    return True


@njit(cache=True, error_model="numpy")
def _usable(g):
    """servo.estimation._usable_diagonal: finite and not singular."""
    gmin, gmax = np.inf, 0.0
    for k in range(3):
        if not math.isfinite(g[k]):
            return False
        gmin, gmax = min(gmin, abs(g[k])), max(gmax, abs(g[k]))
    return gmin >= 1e-12 * gmax


@njit(cache=True, error_model="numpy")
def _projective_basis(p, ref):
    """vpx.to_projective_basis: rows of p in the basis of p[ref], normalised to unit length."""
    Minv = _inv3(_columns_of(p, ref))
    n = p.shape[0]
    out = np.empty((n, 3))
    for j in range(n):
        s = 0.0
        for a in range(3):
            v = Minv[a, 0] * p[j, 0] + Minv[a, 1] * p[j, 1] + Minv[a, 2] * p[j, 2]
            out[j, a] = v
            s += v * v
        s = 1.0 / math.sqrt(s)
        for a in range(3):
            out[j, a] *= s
    return out


@njit(cache=True, error_model="numpy")
def _collineation_of(M, g, Ms_inv):
    """G = M diag(g) M*^-1 (15)."""
    G = np.empty((3, 3))
    for a in range(3):
        for b in range(3):
            G[a, b] = M[a, 0] * g[0] * Ms_inv[0, b] + M[a, 1] * g[1] * Ms_inv[1, b] + M[a, 2] * g[2] * Ms_inv[2, b]
    return G


@njit(cache=True, error_model="numpy")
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
            D[s, r] = (gram[i, k] * (gram[i + 1, k + 1] * gram[i + 2, k + 2] - gram[i + 1, k + 2] * gram[i + 2, k + 1])
                       - gram[i, k + 1] * (gram[i + 1, k] * gram[i + 2, k + 2] - gram[i + 1, k + 2] * gram[i + 2, k])
                       + gram[i, k + 2] * (gram[i + 1, k] * gram[i + 2, k + 1] - gram[i + 1, k + 1] * gram[i + 2, k]))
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
    for a in range(7):  # symmetrised
        for b in range(a):
            N[a, b] = N[b, a] = 0.5 * (N[a, b] + N[b, a])
    evals, evecs = eigh_jacobi(N)
    zero = np.zeros((3, 3))
    if evals[6] <= 0:
        return zero, zero, ZERO_MATRIX, evals
    x = np.empty(7)
    status = GENERIC
    g_alt = np.zeros(3)
    if evals[5] <= _DEGENERATE_RATIO * evals[6]:
        if not _degenerate_monomials(evecs, x):
            return zero, zero, ZERO_COEFFICIENT, evals
        status = DEGENERATE
    else:
        for k in range(7):
            x[k] = evecs[k, 0]
        if evals[5] <= _NEAR_DEGENERATE_RATIO * evals[6]:
            x_alt = np.empty(7)
            if _degenerate_monomials(evecs, x_alt):
                g_alt = _g_from_monomials(x_alt)
                if _usable(g_alt):
                    status = NEAR_DEGENERATE
    g = _g_from_monomials(x)
    if not _usable(g):
        return zero, zero, SINGULAR_G, evals
    M = _columns_of(p, ref)
    Ms_inv = _inv3(_columns_of(p_star, ref))
    G = _collineation_of(M, g, Ms_inv)  # G = M diag(g) M*^-1  (15)
    for a in range(3):
        for b in range(3):
            if not math.isfinite(G[a, b]):
                return zero, zero, SINGULAR_G, evals
    G_alt = _collineation_of(M, g_alt, Ms_inv) if status == NEAR_DEGENERATE else zero
    return G, G_alt, status, evals


# --- reference triples (section 4.2) --------------------------------------------------------


@njit(cache=True, error_model="numpy")
def _quality(p, i, k, l):
    """servo.estimation._triangle_quality of one triangle: 4 sqrt(3) area / (a^2 + b^2 + c^2)."""
    abx, aby = p[k, 0] - p[i, 0], p[k, 1] - p[i, 1]
    acx, acy = p[l, 0] - p[i, 0], p[l, 1] - p[i, 1]
    bcx, bcy = p[l, 0] - p[k, 0], p[l, 1] - p[k, 1]
    area = 0.5 * abs(abx * acy - aby * acx)
    sides = abx * abx + aby * aby + acx * acx + acy * acy + bcx * bcx + bcy * bcy
    return 4.0 * math.sqrt(3.0) * area / max(sides, 1e-300)


@njit(cache=True, error_model="numpy")
def _double_areas(p, idx, out):
    """out = twice the area of each triangle if smaller than out already holds (out starts at inf):
    the shoelace on centred coordinates (as estimation._all_double_areas)."""
    n = p.shape[0]
    cx, cy = 0.0, 0.0
    for j in range(n):
        cx += p[j, 0]
        cy += p[j, 1]
    cx, cy = cx / n, cy / n
    for r in range(idx.shape[0]):
        i, k, l = idx[r, 0], idx[r, 1], idx[r, 2]
        xi, yi, xk, yk, xl, yl = p[i, 0] - cx, p[i, 1] - cy, p[k, 0] - cx, p[k, 1] - cy, p[l, 0] - cx, p[l, 1] - cy
        out[r] = min(out[r], abs((xi * yk - xk * yi) + (xk * yl - xl * yk) + (xl * yi - xi * yl)))


@njit(cache=True, error_model="numpy")
def _kth_largest(values, k):
    """The k-th largest of values (k >= 1), by quickselect on a copy."""
    a = np.empty(values.shape[0])
    for i in range(values.shape[0]):
        a[i] = values[i]
    target = a.shape[0] - k  # its index in ascending order
    lo, hi = 0, a.shape[0] - 1
    while lo < hi:
        pivot = a[(lo + hi) // 2]
        i, j = lo, hi
        while i <= j:
            while a[i] < pivot:
                i += 1
            while a[j] > pivot:
                j -= 1
            if i <= j:
                tmp = a[i]
                a[i] = a[j]
                a[j] = tmp
                i += 1
                j -= 1
        if target <= j:
            hi = j
        elif target >= i:
            lo = i
        else:
            break
    return a[target]


@njit(cache=True, error_model="numpy")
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
    score = np.empty(m)
    for t in range(m):
        score[t] = np.inf
    _double_areas(p, idx, score)
    _double_areas(p_star, idx, score)
    for t in range(m):
        score[t] *= 0.5
    thr = 0.0
    if m > top:
        thr = _kth_largest(score, top)
    ok = np.empty(m, dtype=np.int64)  # collinearity test, computed when needed
    for t in range(m):
        ok[t] = -1
    refs = np.empty((1 + extra, 3), dtype=np.int64)
    for r in range(1 + extra):
        refs[r, 0] = refs[r, 1] = refs[r, 2] = -1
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
        for a in range(3):
            refs[slot, a] = idx[best, a]
            used[idx[best, a]] = 1
        count += 1
    return refs, count


# --- H -> (R, t/d*, n*) (section 4.3) -------------------------------------------------------


@njit(cache=True, error_model="numpy")
def _solution(H, v2, u, Hv2, Rs, ts, ns, k):
    """Rs[k], ts[k], ns[k] = the solution of the unit vector u (homography_solutions): n = v2 x u,
    R = [H v2, H u, H v2 x H u] [v2, u, n]^T, t = (H - R) n; and (R, -t, -n) at k + 1."""
    n0, n1, n2 = v2[1] * u[2] - v2[2] * u[1], v2[2] * u[0] - v2[0] * u[2], v2[0] * u[1] - v2[1] * u[0]
    Hu = _mv(H, u)
    w = np.empty(3)  # H v2 x H u
    w[0], w[1], w[2] = Hv2[1] * Hu[2] - Hv2[2] * Hu[1], Hv2[2] * Hu[0] - Hv2[0] * Hu[2], Hv2[0] * Hu[1] - Hv2[1] * Hu[0]
    for i in range(3):
        Wi0, Wi1, Wi2 = Hv2[i], Hu[i], w[i]
        Rs[k, i, 0] = Wi0 * v2[0] + Wi1 * u[0] + Wi2 * n0
        Rs[k, i, 1] = Wi0 * v2[1] + Wi1 * u[1] + Wi2 * n1
        Rs[k, i, 2] = Wi0 * v2[2] + Wi1 * u[2] + Wi2 * n2
    ns[k, 0], ns[k, 1], ns[k, 2] = n0, n1, n2
    for i in range(3):
        ti = (H[i, 0] - Rs[k, i, 0]) * n0 + (H[i, 1] - Rs[k, i, 1]) * n1 + (H[i, 2] - Rs[k, i, 2]) * n2
        ts[k, i] = ti
        ts[k + 1, i] = -ti
        ns[k + 1, i] = -ns[k, i]
        for j in range(3):
            Rs[k + 1, i, j] = Rs[k, i, j]


@njit(cache=True, error_model="numpy")
def decompose(H, m_ref, ms_ref):
    """servo.estimation.homography_solutions followed by decompose_homography's visibility test
    (same construction, same order): H normalised to sigma_2 = 1, the reference points m_ref,
    ms_ref (k, 3) in both frames. Returns (Rs, ts, ns, count): the first ``count`` solutions are the
    physical ones (all of them if none passes)."""
    Rs, ts, ns = np.zeros((4, 3, 3)), np.zeros((4, 3)), np.zeros((4, 3))
    _, s, Vt = svd3(H)
    s3sq, s1sq = s[2] ** 2, s[0] ** 2
    if s1sq - s3sq < 1e-12:
        c = 1.0 / np.cbrt(_det3(H))
        for i in range(3):
            for j in range(3):
                Rs[0, i, j] = H[i, j] * c
        ns[0, 2] = 1.0
        return Rs, ts, ns, 1
    a = math.sqrt(max(1.0 - s3sq, 0.0))
    b = math.sqrt(max(s1sq - 1.0, 0.0))
    c = math.sqrt(s1sq - s3sq)
    v2, u = np.empty(3), np.empty(3)
    for i in range(3):
        v2[i] = Vt[1, i]
    Hv2 = _mv(H, v2)
    for k in range(2):
        sign = 1.0 if k == 0 else -1.0
        for i in range(3):
            u[i] = (a * Vt[0, i] + sign * b * Vt[2, i]) / c
        _solution(H, v2, u, Hv2, Rs, ts, ns, 2 * k)
    keep = np.empty(4, dtype=np.int64)
    count = 0
    for k in range(4):
        front = True
        Rn = _mv(Rs[k], ns[k])
        for r in range(m_ref.shape[0]):
            d_star = ms_ref[r, 0] * ns[k, 0] + ms_ref[r, 1] * ns[k, 1] + ms_ref[r, 2] * ns[k, 2]
            d = m_ref[r, 0] * Rn[0] + m_ref[r, 1] * Rn[1] + m_ref[r, 2] * Rn[2]
            if not (d_star > 0 and d > 0):
                front = False
                break
        if front:
            keep[count] = k
            count += 1
    if count == 0:  # numerical edge (n nearly parallel to the image plane): keep them all
        return Rs, ts, ns, 4
    Rk, tk, nk = np.empty((count, 3, 3)), np.empty((count, 3)), np.empty((count, 3))
    for q in range(count):
        for i in range(3):
            tk[q, i], nk[q, i] = ts[keep[q], i], ns[keep[q], i]
            for j in range(3):
                Rk[q, i, j] = Rs[keep[q], i, j]
    return Rk, tk, nk, count


@njit(cache=True, error_model="numpy")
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


@njit(cache=True, error_model="numpy")
def _normalised_homography(G, K, Kinv, m, ms, ref):
    """servo.estimation.normalise_homography(K^-1 G K, m[ref], ms[ref]) ([MC00] eq. 32), or with
    every point when ref is empty."""
    H = _mm3(_mm3(Kinv, G), K)
    s = svd3(H)[1]
    acc = 0.0
    count = ref.shape[0] if ref.shape[0] > 0 else m.shape[0]
    for r in range(count):
        j = ref[r] if ref.shape[0] > 0 else r
        Hms = _mv(H, ms[j])
        acc += m[j, 0] * Hms[0] + m[j, 1] * Hms[1] + m[j, 2] * Hms[2]
    scale = (-1.0 if acc < 0 else 1.0) / s[1]
    for i in range(3):
        for j in range(3):
            H[i, j] *= scale
    return H


@njit(cache=True, error_model="numpy")
def _rows_of(m, ref):
    """m[ref] for a 3-index ref."""
    out = np.empty((3, 3))
    for r in range(3):
        for a in range(3):
            out[r, a] = m[ref[r], a]
    return out


@njit(cache=True, error_model="numpy")
def _violations(H, Rs, ts, ns, count, m, ms):
    """servo.estimation._visibility_violations of each candidate: points with rho <= 0."""
    out = np.zeros(count, dtype=np.int64)
    none = np.zeros(m.shape[0], dtype=np.bool_)
    for k in range(count):
        rho = rho_beta(H, Rs[k], ts[k], ns[k], m, ms, none)[0]
        for j in range(rho.shape[0]):
            if rho[j] <= 0:
                out[k] += 1
    return out


@njit(cache=True, error_model="numpy")
def plane(p_h, ps_h, m, ms, K, Kinv, ref):
    """One reference plane of HL: hl_collineation, H = K^-1 G K normalised (32), its physical
    solutions (33) and their visibility violations; the same for the closed form's H when nearly
    degenerate (else count_alt = 0). Returns (status, H, Rs, ts, ns, count, viol, H_alt, Rs_alt,
    ts_alt, ns_alt, count_alt, viol_alt)."""
    G, G_alt, status, _ = hl_collineation(p_h, ps_h, ref)
    m_ref, ms_ref = _rows_of(m, ref), _rows_of(ms, ref)
    empty_R, empty_v, empty_i = np.zeros((0, 3, 3)), np.zeros((0, 3)), np.zeros(0, dtype=np.int64)
    if status < 0:
        z = np.zeros((3, 3))
        return status, z, empty_R, empty_v, empty_v, 0, empty_i, z, empty_R, empty_v, empty_v, 0, empty_i
    H = _normalised_homography(G, K, Kinv, m, ms, ref)
    Rs, ts, ns, count = decompose(H, m_ref, ms_ref)
    viol = _violations(H, Rs, ts, ns, count, m, ms)
    if status != NEAR_DEGENERATE:
        return status, H, Rs, ts, ns, count, viol, np.zeros((3, 3)), empty_R, empty_v, empty_v, 0, empty_i
    H2 = _normalised_homography(G_alt, K, Kinv, m, ms, ref)
    Rs2, ts2, ns2, count2 = decompose(H2, m_ref, ms_ref)
    viol2 = _violations(H2, Rs2, ts2, ns2, count2, m, ms)
    return status, H, Rs, ts, ns, count, viol, H2, Rs2, ts2, ns2, count2, viol2


@njit(cache=True, error_model="numpy")
def _angle_between(A, B):
    """servo.geometry.rotation_angle(A B^T)."""
    C = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            C[i, j] = A[i, 0] * B[j, 0] + A[i, 1] * B[j, 1] + A[i, 2] * B[j, 2]
    sx, sy, sz = 0.5 * (C[2, 1] - C[1, 2]), 0.5 * (C[0, 2] - C[2, 0]), 0.5 * (C[1, 0] - C[0, 1])
    return math.atan2(math.sqrt(sx * sx + sy * sy + sz * sz), (C[0, 0] + C[1, 1] + C[2, 2] - 1.0) / 2.0)


@njit(cache=True, error_model="numpy")
def agreement(Rs, count, other_Rs, other_counts):
    """For each candidate rotation: the sum over the other planes of the angle to the nearest of that
    plane's rotations (section 4.3: the rotation is common to every plane's decomposition)."""
    out = np.zeros(count)
    for k in range(count):
        for q in range(other_counts.size):
            best = np.inf
            for r in range(other_counts[q]):
                best = min(best, _angle_between(Rs[k], other_Rs[q, r]))
            out[k] += best
    return out


# --- the first call of HL, whole (servo.estimation._estimate_hl_compiled) ---------------------

# disambiguation codes of hl_first
UNIQUE, OTHER_PLANES, NORMAL_PRIOR = 0, 1, 2
NO_REFERENCE = -4  # status: every candidate triple is (nearly) collinear


@njit(cache=True, error_model="numpy")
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


@njit(cache=True, error_model="numpy")
def _rays(p, p_star, K):
    """Homogeneous pixels p_h, ps_h and the rays m = K^-1 p_h, ms = K^-1 ps_h (n, 3), and K^-1."""
    n = p.shape[0]
    Kinv = _inv3(K)
    p_h, ps_h, m, ms = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
    for j in range(n):
        p_h[j, 0], p_h[j, 1], p_h[j, 2] = p[j, 0], p[j, 1], 1.0
        ps_h[j, 0], ps_h[j, 1], ps_h[j, 2] = p_star[j, 0], p_star[j, 1], 1.0
        for a in range(3):
            m[j, a] = Kinv[a, 0] * p[j, 0] + Kinv[a, 1] * p[j, 1] + Kinv[a, 2]
            ms[j, a] = Kinv[a, 0] * p_star[j, 0] + Kinv[a, 1] * p_star[j, 1] + Kinv[a, 2]
    return p_h, ps_h, m, ms, Kinv


@njit(cache=True, error_model="numpy")
def hl_first(p, p_star, K, idx, extra, top, min_quality, normal_prior, ambiguity_ratio, ambiguity_rad):
    """HL without previous, from the pixels to the disambiguated solution, in one call: the same steps
    as servo.estimation's numpy path (_estimate_plane_method): reference triples (4.2) among ``idx``
    (all triples), the plane's H (15, 32), its physical solutions (33), the disambiguation by
    ``extra`` other planes and the normal prior (4.3), rho and beta (34, virtual parallax), and near
    degeneracy the closed form's H kept if it reprojects better. Returns (status, disambiguation
    code, count, Rs, ts, ns (the candidates), ref, the other references used, rho, beta, H, R, t, n,
    m* (n, 3), nearly degenerate, its rms (generic g), its rms (closed form), closed form kept)."""
    n = p.shape[0]
    p_h, ps_h, m, ms, Kinv = _rays(p, p_star, K)
    refs, nref = reference_triples(p, p_star, idx, extra, top, min_quality)
    ref = np.empty(3, dtype=np.int64)
    for a in range(3):
        ref[a] = refs[0, a]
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
    # the other planes' rotations (needed unless the decomposition is unique), packed
    other_Rs = np.zeros((nref - 1, 4, 3, 3))
    other_counts = np.zeros(nref - 1, dtype=np.int64)
    used = np.zeros(nref - 1, dtype=np.int64)
    n_used = 0
    if count > 1 or count2 > 1:
        for q in range(1, nref):
            st, _, R_q, _, _, c_q, _, _, _, _, _, _, _ = plane(p_h, ps_h, m, ms, K, Kinv, refs[q])
            if st >= 0:
                for r in range(c_q):
                    for i in range(3):
                        for j in range(3):
                            other_Rs[n_used, r, i, j] = R_q[r, i, j]
                other_counts[n_used] = c_q
                used[n_used] = q
                n_used += 1
    oR, oc = other_Rs[:n_used], other_counts[:n_used]
    on_plane = np.zeros(n, dtype=np.bool_)
    for a in range(3):
        on_plane[ref[a]] = True
    i, code = _choose(Rs, ns, count, viol, oR, oc, normal_prior, ambiguity_ratio, ambiguity_rad)
    R, t, nv = Rs[i], ts[i], ns[i]
    rho, beta = rho_beta(H, R, t, nv, m, ms, on_plane)
    err, err2, switched = 0.0, 0.0, False
    if count2 > 0:
        err = transfer_rms_px(p, K, H, t, ms, beta)
        i2, code2 = _choose(Rs2, ns2, count2, viol2, oR, oc, normal_prior, ambiguity_ratio, ambiguity_rad)
        R2, t2, n2 = Rs2[i2], ts2[i2], ns2[i2]
        rho2, beta2 = rho_beta(H2, R2, t2, n2, m, ms, on_plane)
        err2 = transfer_rms_px(p, K, H2, t2, ms, beta2)
        if err2 < err:
            switched = True
            H, Rs, ts, ns, count, code = H2, Rs2, ts2, ns2, count2, code2
            R, t, nv, rho, beta = R2, t2, n2, rho2, beta2
    ref_used = np.empty((n_used if (count > 1 or count2 > 1) else 0, 3), dtype=np.int64)
    for q in range(ref_used.shape[0]):
        for a in range(3):
            ref_used[q, a] = refs[used[q], a]
    return (status, code, count, Rs, ts, ns, ref, ref_used, rho, beta, H, _copy2(R), _copy1(t), _copy1(nv), ms,
            count2 > 0, err, err2, switched)


@njit(cache=True, error_model="numpy")
def _copy1(v):
    out = np.empty(v.shape[0])
    for i in range(v.shape[0]):
        out[i] = v[i]
    return out


@njit(cache=True, error_model="numpy")
def _nearest(Rs, ts, ns, count, R0, t0, n0):
    """servo.estimation._solution_distance's nearest candidate to (R0, t0, n0): rotation angle
    + |t - t0| + |n - n0| (the first of equals)."""
    best, best_d = 0, np.inf
    for k in range(count):
        d = _angle_between(Rs[k], R0)
        dt, dn = 0.0, 0.0
        for a in range(3):
            dt += (ts[k, a] - t0[a]) ** 2
            dn += (ns[k, a] - n0[a]) ** 2
        d += math.sqrt(dt) + math.sqrt(dn)
        if d < best_d:
            best, best_d = k, d
    return best


@njit(cache=True, error_model="numpy")
def hl_previous(p, p_star, K, ref, R0, t0, n0):
    """HL with previous= (its reference points ``ref`` kept, the solution nearest to (R0, t0, n0),
    section 4.3) in one call, as servo.estimation's numpy path: H, its physical solutions, rho and
    beta, and near degeneracy the closed form's H kept if it reprojects better. Returns (status,
    count, Rs, ts, ns (the candidates), rho, beta, H, R, t, n, m* (n, 3), nearly degenerate, its rms
    (generic g), its rms (closed form), closed form kept)."""
    n = p.shape[0]
    p_h, ps_h, m, ms, Kinv = _rays(p, p_star, K)
    status, H, Rs, ts, ns, count, _, H2, Rs2, ts2, ns2, count2, _ = plane(p_h, ps_h, m, ms, K, Kinv, ref)
    if status < 0:
        zn, z33 = np.zeros(n), np.zeros((3, 3))
        return (status, 0, Rs, ts, ns, zn, zn, z33, z33, np.zeros(3), np.zeros(3), ms, False, 0.0, 0.0, False)
    on_plane = np.zeros(n, dtype=np.bool_)
    for a in range(3):
        on_plane[ref[a]] = True
    i = _nearest(Rs, ts, ns, count, R0, t0, n0)
    R, t, nv = Rs[i], ts[i], ns[i]
    rho, beta = rho_beta(H, R, t, nv, m, ms, on_plane)
    err, err2, switched = 0.0, 0.0, False
    if count2 > 0:
        err = transfer_rms_px(p, K, H, t, ms, beta)
        i2 = _nearest(Rs2, ts2, ns2, count2, R0, t0, n0)
        R2, t2, n2 = Rs2[i2], ts2[i2], ns2[i2]
        rho2, beta2 = rho_beta(H2, R2, t2, n2, m, ms, on_plane)
        err2 = transfer_rms_px(p, K, H2, t2, ms, beta2)
        if err2 < err:
            switched = True
            H, Rs, ts, ns, count = H2, Rs2, ts2, ns2, count2
            R, t, nv, rho, beta = R2, t2, n2, rho2, beta2
    return (status, count, Rs, ts, ns, rho, beta, H, _copy2(R), _copy1(t), _copy1(nv), ms, count2 > 0, err, err2,
            switched)


# --- the plane model of the refinement (servo.estimation._homography_model) -------------------


@njit(cache=True, error_model="numpy")
def plane_model(p, p_star, K, ref, R0, t0, n0, normal_prior, use_prior, out_Rtn, out_H, out_rho):
    """servo.estimation._homography_model: the least-squares G (p ~ G p*, ls_homography), H = K^-1 G K
    normalised (32, the sign by every point), its physical solutions (33) for the reference points
    ``ref``, the one whose normal is nearest ``normal_prior`` (use_prior) or nearest (R0, t0, n0),
    rho of every point on the plane (34). Fills out_Rtn (5, 3: R, t, n as rows), out_H, out_rho (n,);
    returns G's transfer rms (px), or -1 when no homography fits or a point maps behind the camera."""
    N = p.shape[0]
    G = np.empty((3, 3))
    if not ls_homography(p_star, p, G):
        return -1.0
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
    _, _, m, ms, Kinv = _rays(p, p_star, K)
    H = _normalised_homography(G, K, Kinv, m, ms, np.empty(0, dtype=np.int64))  # the sign by every point
    Rs, ts, ns, count = decompose(H, _rows_of(m, ref), _rows_of(ms, ref))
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
    nc = _mv(Rs[best], ns[best])
    for j in range(N):
        out_rho[j] = r * (ms[j, 0] * ns[best, 0] + ms[j, 1] * ns[best, 1] + ms[j, 2] * ns[best, 2]) / (
            m[j, 0] * nc[0] + m[j, 1] * nc[1] + m[j, 2] * nc[2])
    return rms


@njit(cache=True, error_model="numpy")
def _hartley(p):
    """(s, cx, cy): T = [[s, 0, -s cx], [0, s, -s cy], [0, 0, 1]] centres p and scales its mean distance
    to sqrt(2) (Hartley 1997)."""
    n = p.shape[0]
    cx, cy = 0.0, 0.0
    for j in range(n):
        cx += p[j, 0]
        cy += p[j, 1]
    cx, cy = cx / n, cy / n
    d = 0.0
    for j in range(n):
        d += math.sqrt((p[j, 0] - cx) ** 2 + (p[j, 1] - cy) ** 2)
    return math.sqrt(2.0) / max(d / n, 1e-12), cx, cy


@njit(cache=True, error_model="numpy")
def ls_homography(p_star, p, G):
    """The least-squares homography p ~ G p* of every point, as OpenCV's findHomography(p*, p, 0)
    computes it: the normalised DLT, then Levenberg-Marquardt on the transfer error in p (sum over
    the points of |p_j - pi(G p*_j)|^2) with G[2, 2] = 1, here to convergence. Fills G; False when no
    homography fits (a degenerate DLT or G[2, 2] = 0)."""
    n = p.shape[0]
    s1, ax, ay = _hartley(p_star)
    s2, bx, by = _hartley(p)
    AtA = np.zeros((9, 9))
    row = np.empty(9)
    for j in range(n):
        x, y = s1 * (p_star[j, 0] - ax), s1 * (p_star[j, 1] - ay)
        u, v = s2 * (p[j, 0] - bx), s2 * (p[j, 1] - by)
        for r in range(2):
            for k in range(9):
                row[k] = 0.0
            c = u if r == 0 else v
            o = 3 * r
            row[o], row[o + 1], row[o + 2] = -x, -y, -1.0
            row[6], row[7], row[8] = c * x, c * y, c
            for a in range(9):
                if row[a] != 0.0:
                    for b in range(9):
                        AtA[a, b] += row[a] * row[b]
    h = eigh_jacobi(AtA)[1]
    # G = T^-1 Gn T*: Gn from the eigenvector of the smallest eigenvalue
    Gn = np.empty((3, 3))
    for a in range(3):
        for b in range(3):
            Gn[a, b] = h[3 * a + b, 0]
    Ts, Tinv = np.zeros((3, 3)), np.zeros((3, 3))
    Ts[0, 0], Ts[1, 1], Ts[0, 2], Ts[1, 2], Ts[2, 2] = s1, s1, -s1 * ax, -s1 * ay, 1.0
    Tinv[0, 0], Tinv[1, 1], Tinv[0, 2], Tinv[1, 2], Tinv[2, 2] = 1.0 / s2, 1.0 / s2, bx, by, 1.0
    G0 = _mm3(_mm3(Tinv, Gn), Ts)
    if G0[2, 2] == 0.0 or not math.isfinite(G0[2, 2]):
        return False
    g = np.empty(8)
    for k in range(8):
        g[k] = G0[k // 3, k % 3] / G0[2, 2]
    JtJ, Jtr, S, step, g_new, J = np.empty((8, 8)), np.empty(8), np.empty((8, 8)), np.empty(8), np.empty(8), np.empty(8)
    cost = _transfer_cost(g, p_star, p)
    lam = 1e-3
    for _ in range(100):
        for a in range(8):
            Jtr[a] = 0.0
            for b in range(8):
                JtJ[a, b] = 0.0
        for j in range(n):
            x, y = p_star[j, 0], p_star[j, 1]
            iw = 1.0 / (g[6] * x + g[7] * y + 1.0)
            u, v = (g[0] * x + g[1] * y + g[2]) * iw, (g[3] * x + g[4] * y + g[5]) * iw
            for r in range(2):  # d u / d g, d v / d g
                c = u if r == 0 else v
                for k in range(8):
                    J[k] = 0.0
                o = 3 * r
                J[o], J[o + 1], J[o + 2] = x * iw, y * iw, iw
                J[6], J[7] = -c * x * iw, -c * y * iw
                e = c - p[j, r]
                for a in range(8):
                    Jtr[a] += J[a] * e
                    for b in range(8):
                        JtJ[a, b] += J[a] * J[b]
        improved = False
        while lam < 1e16:
            for a in range(8):
                step[a] = -Jtr[a]
                for b in range(8):
                    S[a, b] = JtJ[a, b]
                S[a, a] += lam * max(JtJ[a, a], 1e-300)
            if _solve8(S, step):
                for k in range(8):
                    g_new[k] = g[k] + step[k]
                cost_new = _transfer_cost(g_new, p_star, p)
                if cost_new < cost:
                    decrease = cost - cost_new
                    for k in range(8):
                        g[k] = g_new[k]
                    cost = cost_new
                    lam = max(lam / 10.0, 1e-12)
                    improved = True
                    break
            lam *= 10.0
        if not improved or decrease <= 1e-12 * cost:
            break
    for k in range(8):
        G[k // 3, k % 3] = g[k]
    G[2, 2] = 1.0
    return math.isfinite(cost)


@njit(cache=True, error_model="numpy")
def _transfer_cost(g, p_star, p):
    """Sum of |p_j - pi(G p*_j)|^2 for G = [g, 1] (inf if a point maps to infinity)."""
    cost = 0.0
    for j in range(p.shape[0]):
        x, y = p_star[j, 0], p_star[j, 1]
        w = g[6] * x + g[7] * y + 1.0
        if w == 0.0:
            return np.inf
        eu = (g[0] * x + g[1] * y + g[2]) / w - p[j, 0]
        ev = (g[3] * x + g[4] * y + g[5]) / w - p[j, 1]
        cost += eu * eu + ev * ev
    return cost


@njit(cache=True, error_model="numpy")
def _solve8(S, b):
    """S x = b (8 x 8) by Gaussian elimination with partial pivoting, x left in b; False if singular.

    refine_jit._solve_in_place is the same elimination; it is not called from here on purpose: numba's
    on-disk cache of this module's kernels would not be invalidated by a change in another file."""
    m = b.shape[0]
    for k in range(m):
        piv, best = k, abs(S[k, k])
        for i in range(k + 1, m):
            if abs(S[i, k]) > best:
                piv, best = i, abs(S[i, k])
        if best == 0.0:
            return False
        if piv != k:
            for j in range(m):
                tmp = S[k, j]
                S[k, j] = S[piv, j]
                S[piv, j] = tmp
            tmp = b[k]
            b[k] = b[piv]
            b[piv] = tmp
        for i in range(k + 1, m):
            f = S[i, k] / S[k, k]
            for j in range(k, m):
                S[i, j] -= f * S[k, j]
            b[i] -= f * b[k]
    for k in range(m - 1, -1, -1):
        acc = b[k]
        for j in range(k + 1, m):
            acc -= S[k, j] * b[j]
        b[k] = acc / S[k, k]
    return True
