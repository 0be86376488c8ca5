"""Collineation of a virtual plane from point matches: HL (Malis & Chaumette, section 4.2) and
VP (Boufama & Mohr, section 3.2.2 of the same paper).

Notation follows [MC00]: pixels p (current image) and p* (desired image), p ~ G p* for points of
the virtual plane pi through three reference points. After the change of projective coordinates
p~ = M^-1 p, p~* = M*^-1 p* with M = [p1 p2 p3], M* = [p1* p2* p3*] the collineation is diagonal:

    G~ = M^-1 G M* = diag(gu, gv, gw)                                       (15)

The epipolar line of point j is l_j = p~_j x G~ p~*_j (22). All epipolar lines meet at the epipole, so
for any three of them |l_i l_k l_l| = 0 (23-25): a homogeneous cubic in g = (gu, gv, gw).

Deriving the row of the measurement matrix (26) from (25) -- the printed appendix and eq. (27) are
garbled, so they are rebuilt here and checked numerically in tests/test_estimation.py:

* l_j is linear in g: l_j = B_j g with B_j = [p~_j]x diag(p~*_j).
* |B_i g, B_k g, B_l g| is trilinear in its columns, so it is a cubic form in g. The pure cubes
  vanish: with g = (gu, 0, 0) every column is parallel to p~_j x e1, i.e. orthogonal to e1, so the
  three columns are coplanar. The cubic therefore lives in the span of the 7 monomials

      x = [gu^2 gv, gu gv^2, gu^2 gw, gv^2 gw, gu gw^2, gv gw^2, gu gv gw]^T        (26, corrected)

* Its 7 coefficients c (the row of C_g for the triple i, k, l) are read off exactly by evaluating
  the cubic T(g) = |l_i l_k l_l| at seven fixed g, since on those samples the monomials decouple:
      T(1, 1,0) = c1 + c2     T(1,-1,0) = -c1 + c2
      T(1,0, 1) = c3 + c5     T(1,0,-1) = -c3 + c5
      T(0,1, 1) = c4 + c6     T(0,1,-1) = -c4 + c6
      T(1, 1,1) = c1 + ... + c7
  (see :func:`hl_measurement_matrix`; :func:`hl_row_trilinear` expands the determinant term by
  term, as the appendix does, and the tests check that both agree).

The unknown x is the eigenvector of the 7x7 normal matrix C^T C with the smallest eigenvalue, and g
follows from the bilinear relations x_a g_b = x_c g_d between the monomials (eq. 27, corrected and
complete: twelve rows instead of the eight printed).
"""

from __future__ import annotations

import functools
import itertools

import numpy as np

# Sample points g at which the cubic is evaluated, and how the 7 coefficients follow from them.
_G_SAMPLES = np.array([
    [1.0, 1.0, 0.0], [1.0, -1.0, 0.0],
    [1.0, 0.0, 1.0], [1.0, 0.0, -1.0],
    [0.0, 1.0, 1.0], [0.0, 1.0, -1.0],
    [1.0, 1.0, 1.0],
])


def monomials(g: np.ndarray) -> np.ndarray:
    """x(g) of eq. (26): [gu^2 gv, gu gv^2, gu^2 gw, gv^2 gw, gu gw^2, gv gw^2, gu gv gw]."""
    gu, gv, gw = np.asarray(g, dtype=float)
    return np.array([gu * gu * gv, gu * gv * gv, gu * gu * gw, gv * gv * gw, gu * gw * gw, gv * gw * gw, gu * gv * gw])


# Eq. (27), corrected and complete: every relation x_a g_b = x_c g_d between the monomials, as
# rows of A(x) g = 0. Each row: (x index, g column, +1) and (x index, g column, -1).
_RELATIONS = [
    # (a, b, c, d): x_a g_b - x_c g_d = 0        common monomial
    (0, 1, 1, 0),  # x1 gv = x2 gu                 gu^2 gv^2
    (0, 2, 2, 1),  # x1 gw = x3 gv                 gu^2 gv gw
    (0, 2, 6, 0),  # x1 gw = x7 gu
    (1, 2, 3, 0),  # x2 gw = x4 gu                 gu gv^2 gw
    (1, 2, 6, 1),  # x2 gw = x7 gv
    (2, 2, 4, 0),  # x3 gw = x5 gu                 gu^2 gw^2
    (2, 1, 6, 0),  # x3 gv = x7 gu
    (3, 2, 5, 1),  # x4 gw = x6 gv                 gv^2 gw^2
    (3, 0, 6, 1),  # x4 gu = x7 gv
    (4, 1, 5, 0),  # x5 gv = x6 gu                 gu gv gw^2
    (4, 1, 6, 2),  # x5 gv = x7 gw
    (5, 0, 6, 2),  # x6 gu = x7 gw
]
_REL = np.array(_RELATIONS)
_ROWS = np.arange(len(_RELATIONS))


def g_from_monomials_matrix(x: np.ndarray) -> np.ndarray:
    """The linear system A(x) g = 0 of eq. (27), corrected: every relation x_a g_b = x_c g_d."""
    x = np.asarray(x, dtype=float)
    A = np.zeros((len(_RELATIONS), 3))
    A[_ROWS, _REL[:, 1]] = x[_REL[:, 0]]
    A[_ROWS, _REL[:, 3]] = -x[_REL[:, 2]]
    return A


def g_from_monomials(x: np.ndarray) -> np.ndarray:
    """Solve A(x) g = 0 in the least-squares sense (unit g, sign arbitrary)."""
    A = g_from_monomials_matrix(x)
    return np.linalg.eigh(A.T @ A)[1][:, 0]


@functools.lru_cache(maxsize=64)
def triples(n: int) -> np.ndarray:
    """All (n choose 3) index triples i < k < l, as an (m, 3) int array (cached per n)."""
    return np.array(list(itertools.combinations(range(n), 3)), dtype=np.intp).reshape(-1, 3)


def to_projective_basis(p: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """p~ = M^-1 p with M = [p_ref0 p_ref1 p_ref2], rows normalised to unit length.

    p: (n, 3) homogeneous points. The normalisation is harmless (each equation is homogeneous in
    each point) and balances the rows of the measurement matrix.
    """
    pt = p @ np.linalg.inv(p[ref].T).T
    return pt / np.sqrt((pt * pt).sum(1))[:, None]


def cross_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (..., 3) arrays (np.cross without its per-call overhead)."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _coefficients_from_samples(T: np.ndarray) -> np.ndarray:
    """(..., 7) values of the cubic at _G_SAMPLES -> (..., 7) coefficients c1..c7 (see module doc)."""
    c1, c2 = (T[..., 0] - T[..., 1]) / 2, (T[..., 0] + T[..., 1]) / 2
    c3, c5 = (T[..., 2] - T[..., 3]) / 2, (T[..., 2] + T[..., 3]) / 2
    c4, c6 = (T[..., 4] - T[..., 5]) / 2, (T[..., 4] + T[..., 5]) / 2
    c7 = T[..., 6] - (c1 + c2 + c3 + c4 + c5 + c6)
    return np.stack([c1, c2, c3, c4, c5, c6, c7], axis=-1)


# c = W T: the linear map from the 7 sample values to the 7 coefficients, as a matrix.
_W = _coefficients_from_samples(np.eye(7)).T


def _sample_lines(pt: np.ndarray, pt_star: np.ndarray) -> np.ndarray:
    """Epipolar lines l_j(g) = p~_j x (g * p~*_j) (22) at the 7 sample g: shape (7, n, 3)."""
    return cross_rows(pt[None, :, :], _G_SAMPLES[:, None, :] * pt_star[None, :, :])


def hl_measurement_matrix(pt: np.ndarray, pt_star: np.ndarray, idx: np.ndarray | None = None) -> np.ndarray:
    """C_g of eq. (26): one row of 7 coefficients per triple of non-reference points.

    pt, pt_star: (n, 3) points in the projective bases (reference points excluded).
    idx: (m, 3) triples of rows of pt; default all of them.
    """
    if idx is None:
        idx = triples(pt.shape[0])
    L = _sample_lines(pt, pt_star)
    a, b, c = L[:, idx[:, 0]], L[:, idx[:, 1]], L[:, idx[:, 2]]
    T = np.einsum("smx,smx->ms", a, cross_rows(b, c))  # |l_i l_k l_l| at each sample (25)
    return _coefficients_from_samples(T)


def hl_normal_matrix(pt: np.ndarray, pt_star: np.ndarray) -> np.ndarray:
    """C_g^T C_g over all triples, without forming C_g.

    Row t of C is W T_t with T_t[s] = |L^s_i L^s_k L^s_l| (L^s: the n lines at sample s). By the
    Cauchy-Binet formula, sum over all triples S of |L^s_S| |L^r_S| = det((L^s)^T L^r), so

        C^T C = W D W^T,   D[s, r] = det((L^s)^T L^r)   (a 3x3 determinant each)

    which costs O(n) instead of O(n^3): identical to the paper's normal matrix, for any n.
    """
    L = _sample_lines(pt, pt_star)  # (7, n, 3)
    n = L.shape[1]
    Lf = L.transpose(1, 0, 2).reshape(n, 21)
    gram = (Lf.T @ Lf).reshape(7, 3, 7, 3).transpose(0, 2, 1, 3)  # (L^s)^T L^r for all s, r
    D = np.linalg.det(gram)
    return _W @ D @ _W.T


def hl_row_trilinear(pt_i, pt_k, pt_l, ps_i, ps_k, ps_l) -> np.ndarray:
    """Reference expansion of one row of (26): |B_i g, B_k g, B_l g| = sum_abc g_a g_b g_c D_abc with
    D_abc = |B_i e_a, B_k e_b, B_l e_c| and B_j e_a = p~*_j[a] (p~_j x e_a). Slow; for tests."""
    E = np.eye(3)
    B = [np.stack([s[a] * np.cross(p, E[a]) for a in range(3)], axis=1) for p, s in
         ((pt_i, ps_i), (pt_k, ps_k), (pt_l, ps_l))]
    D = np.zeros((3, 3, 3))
    for a, b, c in itertools.product(range(3), repeat=3):
        D[a, b, c] = np.linalg.det(np.stack([B[0][:, a], B[1][:, b], B[2][:, c]], axis=1))
    exps = [(2, 1, 0), (1, 2, 0), (2, 0, 1), (0, 2, 1), (1, 0, 2), (0, 1, 2), (1, 1, 1)]
    row = np.zeros(7)
    for a, b, c in itertools.product(range(3), repeat=3):
        e = [0, 0, 0]
        for k in (a, b, c):
            e[k] += 1
        if tuple(e) in exps:
            row[exps.index(tuple(e))] += D[a, b, c]
        else:
            assert max(e) == 3  # only the pure cubes are left out
    return row


# Sign pattern of the rows in the degenerate case (appendix, eq. 28-30):
# c ~ alpha [1/(gu^2 gv), -1/(gv^2 gu), -1/(gu^2 gw), 1/(gv^2 gw), 1/(gw^2 gu), -1/(gw^2 gv), 0]
_DEGENERATE_SIGNS = np.array([1.0, -1.0, -1.0, 1.0, 1.0, -1.0])


def _degenerate_monomials(c: np.ndarray) -> np.ndarray:
    """x(g) of the degenerate case from the common row c of C (eqs. 28-31)."""
    if np.min(np.abs(c[:6])) <= 1e-12 * np.max(np.abs(c[:6])):
        raise np.linalg.LinAlgError("degenerate measurement matrix with a zero coefficient")
    x = np.append(_DEGENERATE_SIGNS / c[:6], 0.0)
    x[6] = np.cbrt(x[0] * x[3] * x[4])  # gu gv gw = cbrt(gu^2 gv * gv^2 gw * gw^2 gu)
    return x


def solve_diagonal_collineation(N: np.ndarray, degenerate_ratio: float = 1e-9,
                                near_degenerate_ratio: float = 1e-4) -> tuple[np.ndarray, dict]:
    """g = (gu, gv, gw) from the 7x7 normal matrix N = C^T C of the measurement matrix (26).

    Generic case: x = eigenvector of C^T C with the smallest eigenvalue, then g from eq. (27).
    Degenerate case (object planar or pure rotation: all rows proportional, rank C = 1, detected when
    the second eigenvalue is below ``degenerate_ratio`` times the first): the paper's closed form,
    x(g) ~ signs * 1 / c for the common row c (from eqs. 28-31: the three solution sets meet at g).

    Nearly degenerate (second eigenvalue below ``near_degenerate_ratio`` times the first: near the
    goal of a servo task, t -> 0): the smallest eigenvector is then fitted to the noise and its g can
    be far off (docs/estimation.md, "Nearly degenerate configurations"); the closed form's g is
    returned too, as ``info["g_degenerate"]``, for the caller to judge both against the points.
    """
    evals, evecs = np.linalg.eigh(N)  # ascending
    info = {"eigenvalues": evals, "degenerate": False}
    if evals[-1] <= 0:
        raise np.linalg.LinAlgError("measurement matrix is zero")
    if evals[-2] <= degenerate_ratio * evals[-1]:
        x = _degenerate_monomials(evecs[:, -1])
        info["degenerate"] = True
    else:
        x = evecs[:, 0]
        if evals[-2] <= near_degenerate_ratio * evals[-1]:
            try:
                info["g_degenerate"] = g_from_monomials(_degenerate_monomials(evecs[:, -1]))
            except np.linalg.LinAlgError:
                pass
    return g_from_monomials(x), info


def hl_diagonal_collineation(p: np.ndarray, p_star: np.ndarray, ref: np.ndarray):
    """HL (section 4.2): g with G~ = diag(g), from homogeneous points p, p_star (n, 3) and the 3
    reference indices, using every triple of the other points. Returns (g, info)."""
    others = np.ones(p.shape[0], dtype=bool)
    others[ref] = False
    pt = to_projective_basis(p, ref)[others]
    ps = to_projective_basis(p_star, ref)[others]
    g, info = solve_diagonal_collineation(hl_normal_matrix(pt, ps))
    k = p.shape[0] - 3
    info["triples"] = k * (k - 1) * (k - 2) // 6
    return g, info


# --- VP: Boufama & Mohr's virtual parallax (section 3.2.2) --------------------------------


def projective_basis_4(p: np.ndarray, ref4: np.ndarray) -> np.ndarray:
    """M for the 4-point basis: p_ref[0..2] -> e1, e2, e3 and p_ref[3] -> (1, 1, 1)."""
    M3 = p[ref4[:3]].T
    lam = np.linalg.solve(M3, p[ref4[3]])
    return M3 * lam


def vp_diagonal_collineation(p: np.ndarray, p_star: np.ndarray, ref4: np.ndarray):
    """VP: joint estimate of the epipole e~ and of G~ = diag(g) (plane of the first 3 of ref4).

    Eq. (16): p~^T [e~]x diag(g) p~* = 0 is linear in the 6 products
    f~ = [ex gw, ex gv, ey gu, ey gw, ez gv, ez gu]                             (17)
    ([e]x diag(g) has entries ([e]x)_ab g_b, zero on the diagonal). Solved by SVD; then g from
    ez gu / ez gv, ex gw / ex gv, ey gu / ey gw. Returns (g, e~, M, M*).
    """
    M = projective_basis_4(p, ref4)
    Ms = projective_basis_4(p_star, ref4)
    others = np.setdiff1d(np.arange(p.shape[0]), ref4[:3])
    q = np.linalg.solve(M, p[others].T).T
    qs = np.linalg.solve(Ms, p_star[others].T).T
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    qs /= np.linalg.norm(qs, axis=1, keepdims=True)
    u, v, w = q.T
    us, vs, ws = qs.T
    # p^T [e]x diag(g) p* with [e]x = [[0,-ez,ey],[ez,0,-ex],[-ey,ex,0]]:
    #   = u(-ez gv vs + ey gw ws) + v(ez gu us - ex gw ws) + w(-ey gu us + ex gv vs)
    Cf = np.stack([-v * ws, w * vs, -w * us, u * ws, -u * vs, v * us], axis=1)  # columns of f~ (17)
    _, s, Vt = np.linalg.svd(Cf)
    f = Vt[-1]
    rank = int(np.count_nonzero(s >= 1e-9 * s[0]))
    if rank < 5:
        # exact degeneracy (no motion, pure rotation, planar object): every epipole fits and the null
        # space holds the products e_a g_b for all e; a generic combination of it avoids the
        # axis-aligned e for which only a ratio of g would be known (section 3.2.2)
        f = np.array([1.0, 0.71, 0.53, 0.37, 0.29, 0.19])[: 6 - rank] @ Vt[rank:]
    exgw, exgv, eygu, eygw, ezgv, ezgu = f
    A = np.array([
        [-ezgv, ezgu, 0.0],   # ez gu * gv = ez gv * gu
        [0.0, exgw, -exgv],   # ex gw * gv = ex gv * gw
        [-eygw, 0.0, eygu],   # ey gu * gw = ey gw * gu
    ])
    _, _, Vt = np.linalg.svd(A)
    g = Vt[-1]
    # epipole (up to scale) from the products: e ~ (ex, ey, ez)
    gu, gv, gw = g
    e = np.array([
        (exgw * gw + exgv * gv) / (gw * gw + gv * gv),
        (eygu * gu + eygw * gw) / (gu * gu + gw * gw),
        (ezgv * gv + ezgu * gu) / (gv * gv + gu * gu),
    ])
    return g, e, M, Ms
