"""Compiled (numba) kernel of servo.refine's Levenberg-Marquardt iterations.

The same algorithm as the numpy reference loop in :func:`servocell.servo.refine.refine_two_view`,
step by step (residuals, per-point Jacobian blocks, Schur complement over the per-point unknowns,
Marquardt damping with Nielsen's update, projected positive inverse depths with an active set, the
scale gauge, the same stopping tests), written as explicit loops over the points: the numpy version
is dominated by the overhead of ~40 small array calls per iteration, this one by its arithmetic.
tests/test_estimation.py compares the two to tight tolerances.

Nothing is compiled at import: the kernels compile at their first call (``cache=True``: loaded from
numba's cache after the first run on a machine), which servo.estimation.warm_up makes before a servo
loop starts. For a cold compile of seconds rather than minutes they are written in scalar loops only
(no array slice assignment, fancy indexing, array expressions or sorting: numba compiles a generic
implementation of each, with its error paths, for every type combination it meets).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# stop reasons, as returned by lm_kernel (servo.refine.REASONS maps them to names)
MAX_ITERATIONS, GRADIENT, FTOL, XTOL, NO_DECREASE = 0, 1, 2, 3, 4



@njit(cache=True, error_model="numpy")
def _exp_left(x, y, z, R, out):
    """out = exp([(x, y, z)]x) @ R (Rodrigues, as servo.geometry.rotation_from_thetau)."""
    th = math.sqrt(x * x + y * y + z * z)
    if th < 1e-8:
        a, b = 1.0, 0.5
    else:
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / (th * th)
    E = np.empty((3, 3))
    E[0, 0] = 1.0 - b * (y * y + z * z)
    E[0, 1] = b * x * y - a * z
    E[0, 2] = b * x * z + a * y
    E[1, 0] = b * x * y + a * z
    E[1, 1] = 1.0 - b * (x * x + z * z)
    E[1, 2] = b * y * z - a * x
    E[2, 0] = b * x * z - a * y
    E[2, 1] = b * y * z + a * x
    E[2, 2] = 1.0 - b * (x * x + y * y)
    for i in range(3):
        for j in range(3):
            out[i, j] = E[i, 0] * R[0, j] + E[i, 1] * R[1, j] + E[i, 2] * R[2, j]


@njit(cache=True, error_model="numpy")
def _residuals(R, t, ms, w, p, p_star, K, rc, rd, qz):
    """Fills rc, rd (n, 2) and qz (n,) = (R m*_j + w_j t)_z; returns the cost (sum of squares)."""
    n = p.shape[0]
    cost = 0.0
    for j in range(n):
        mx, my, mz = ms[j, 0], ms[j, 1], ms[j, 2]
        q0 = R[0, 0] * mx + R[0, 1] * my + R[0, 2] * mz + w[j] * t[0]
        q1 = R[1, 0] * mx + R[1, 1] * my + R[1, 2] * mz + w[j] * t[1]
        q2 = R[2, 0] * mx + R[2, 1] * my + R[2, 2] * mz + w[j] * t[2]
        qz[j] = q2
        iz = 1.0 / q2
        u, v = q0 * iz, q1 * iz
        rc[j, 0] = K[0, 0] * u + K[0, 1] * v + K[0, 2] - p[j, 0]
        rc[j, 1] = K[1, 0] * u + K[1, 1] * v + K[1, 2] - p[j, 1]
        rd[j, 0] = K[0, 0] * mx + K[0, 1] * my + K[0, 2] - p_star[j, 0]
        rd[j, 1] = K[1, 0] * mx + K[1, 1] * my + K[1, 2] - p_star[j, 1]
        cost += rc[j, 0] ** 2 + rc[j, 1] ** 2 + rd[j, 0] ** 2 + rd[j, 1] ** 2
    return cost


@njit(cache=True, error_model="numpy")
def _solve_in_place(S, b, m):
    """Solves S[:m, :m] x = b[:m] by Gaussian elimination with partial pivoting (S and b are
    overwritten; x is left in b). False if a pivot is exactly zero (singular, as LAPACK's gesv)."""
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
            if f != 0.0:
                for j in range(k, m):
                    S[i, j] -= f * S[k, j]
                b[i] -= f * b[k]
    for k in range(m - 1, -1, -1):
        s = b[k]
        for j in range(k + 1, m):
            s -= S[k, j] * b[j]
        b[k] = s / S[k, k]
    return True


@njit(cache=True, error_model="numpy")
def _inverse_small(V, m, out):
    """out[:m, :m] = V[:m, :m]^-1 for m = 2 or 3 (adjugate); False if the determinant is zero."""
    if m == 2:
        det = V[0, 0] * V[1, 1] - V[0, 1] * V[1, 0]
        if det == 0.0:
            return False
        idet = 1.0 / det
        out[0, 0] = V[1, 1] * idet
        out[0, 1] = -V[0, 1] * idet
        out[1, 0] = -V[1, 0] * idet
        out[1, 1] = V[0, 0] * idet
        return True
    c00 = V[1, 1] * V[2, 2] - V[1, 2] * V[2, 1]
    c01 = V[1, 2] * V[2, 0] - V[1, 0] * V[2, 2]
    c02 = V[1, 0] * V[2, 1] - V[1, 1] * V[2, 0]
    det = V[0, 0] * c00 + V[0, 1] * c01 + V[0, 2] * c02
    if det == 0.0:
        return False
    idet = 1.0 / det
    out[0, 0] = c00 * idet
    out[1, 0] = c01 * idet
    out[2, 0] = c02 * idet
    out[0, 1] = (V[0, 2] * V[2, 1] - V[0, 1] * V[2, 2]) * idet
    out[1, 1] = (V[0, 0] * V[2, 2] - V[0, 2] * V[2, 0]) * idet
    out[2, 1] = (V[0, 1] * V[2, 0] - V[0, 0] * V[2, 1]) * idet
    out[0, 2] = (V[0, 1] * V[1, 2] - V[0, 2] * V[1, 1]) * idet
    out[1, 2] = (V[0, 2] * V[1, 0] - V[0, 0] * V[1, 2]) * idet
    out[2, 2] = (V[0, 0] * V[1, 1] - V[0, 1] * V[1, 0]) * idet
    return True


@njit(cache=True, error_model="numpy")
def _copy(a):
    """A C-contiguous copy of a 1-D or 2-D array (by loops: see the module docstring)."""
    out = np.empty(a.shape)
    if a.ndim == 1:
        for i in range(a.shape[0]):
            out[i] = a[i]
    else:
        for i in range(a.shape[0]):
            for j in range(a.shape[1]):
                out[i, j] = a[i, j]
    return out


@njit(cache=True, error_model="numpy")
def _blocks(R, t, ms, w, qz, rc, rd, K, translation, w_floor, na, nb, U, g_a, W, V, g_b, dU, dV, P, A, B):
    """The normal equations' blocks at the current state (the numpy reference's _blocks): U (na x na),
    g_a, and per point W_j (na x nb), V_j (nb x nb), g_b_j, the desired image's rows included, a depth at
    its active bound frozen; their diagonals dU, dV floored. Returns (max |gradient|, max dU)."""
    n = ms.shape[0]
    # desired-image rows: d(K m*)/d(x*, y*) = K2 (the upper-left 2 x 2 of K), nothing else
    D00 = K[0, 0] * K[0, 0] + K[1, 0] * K[1, 0]
    D01 = K[0, 0] * K[0, 1] + K[1, 0] * K[1, 1]
    D11 = K[0, 1] * K[0, 1] + K[1, 1] * K[1, 1]
    for a in range(6):
        g_a[a] = 0.0
        for b in range(6):
            U[a, b] = 0.0
    for j in range(n):
        mx, my, mz = ms[j, 0], ms[j, 1], ms[j, 2]
        Rm0 = R[0, 0] * mx + R[0, 1] * my + R[0, 2] * mz
        Rm1 = R[1, 0] * mx + R[1, 1] * my + R[1, 2] * mz
        Rm2 = R[2, 0] * mx + R[2, 1] * my + R[2, 2] * mz
        z = qz[j]
        qx, qy = Rm0 + w[j] * t[0], Rm1 + w[j] * t[1]
        # P = K2 dpi, dpi = [[1/z, 0, -x/z^2], [0, 1/z, -y/z^2]]
        iz = 1.0 / z
        ex, ey = -qx * iz * iz, -qy * iz * iz
        for r in range(2):
            P[r, 0] = K[r, 0] * iz
            P[r, 1] = K[r, 1] * iz
            P[r, 2] = K[r, 0] * ex + K[r, 1] * ey
            # dq/d omega = -[R m*]x: row v of P gives (R m* x v)
            A[r, 0] = Rm1 * P[r, 2] - Rm2 * P[r, 1]
            A[r, 1] = Rm2 * P[r, 0] - Rm0 * P[r, 2]
            A[r, 2] = Rm0 * P[r, 1] - Rm1 * P[r, 0]
            B[r, 0] = P[r, 0] * R[0, 0] + P[r, 1] * R[1, 0] + P[r, 2] * R[2, 0]
            B[r, 1] = P[r, 0] * R[0, 1] + P[r, 1] * R[1, 1] + P[r, 2] * R[2, 1]
            if translation:
                A[r, 3] = P[r, 0] * w[j]
                A[r, 4] = P[r, 1] * w[j]
                A[r, 5] = P[r, 2] * w[j]
                B[r, 2] = P[r, 0] * t[0] + P[r, 1] * t[1] + P[r, 2] * t[2]
        for a in range(na):
            g_a[a] += A[0, a] * rc[j, 0] + A[1, a] * rc[j, 1]
            for b in range(a, na):
                U[a, b] += A[0, a] * A[0, b] + A[1, a] * A[1, b]
            for b in range(nb):
                W[j, a, b] = A[0, a] * B[0, b] + A[1, a] * B[1, b]
        for a in range(nb):
            g_b[j, a] = B[0, a] * rc[j, 0] + B[1, a] * rc[j, 1]
            for b in range(nb):
                V[j, a, b] = B[0, a] * B[0, b] + B[1, a] * B[1, b]
        V[j, 0, 0] += D00
        V[j, 0, 1] += D01
        V[j, 1, 0] += D01
        V[j, 1, 1] += D11
        g_b[j, 0] += rd[j, 0] * K[0, 0] + rd[j, 1] * K[1, 0]
        g_b[j, 1] += rd[j, 0] * K[0, 1] + rd[j, 1] * K[1, 1]
        # active bound (projected LM): a depth at its floor that the gradient pushes
        # further out is frozen for this step
        if translation and w[j] <= w_floor * (1.0 + 1e-9) and g_b[j, 2] > 0:
            for a in range(na):
                W[j, a, 2] = 0.0
            for a in range(3):
                V[j, 2, a] = 0.0
                V[j, a, 2] = 0.0
            V[j, 2, 2] = 1.0
            g_b[j, 2] = 0.0
    for a in range(na):
        for b in range(a):
            U[a, b] = U[b, a]
    dmax, gmax = 0.0, 0.0
    for a in range(na):
        dU[a] = U[a, a]
        dmax = max(dmax, dU[a])
        gmax = max(gmax, abs(g_a[a]))
    for j in range(n):
        for a in range(nb):
            dV[j, a] = V[j, a, a]
            dmax = max(dmax, dV[j, a])
            gmax = max(gmax, abs(g_b[j, a]))
    floor = 1e-12 * max(dmax, 1e-300)
    dUmax = 0.0
    for a in range(na):
        dU[a] = max(dU[a], floor)
        dUmax = max(dUmax, dU[a])
    for j in range(n):
        for a in range(nb):
            dV[j, a] = max(dV[j, a], floor)
    return gmax, dUmax


@njit(cache=True, error_model="numpy")
def _damped_step(U, dU, V, dV, W, g_a, g_b, lam, na, nb, S, rhs, Vd, Vinv, WVinv, da, db):
    """The damped normal equations solved by the Schur complement over the per-point blocks: da (na),
    db (n, nb). Returns (singular, predicted decrease, |step|^2)."""
    n = V.shape[0]
    for a in range(na):
        rhs[a] = -g_a[a]
        for b in range(na):
            S[a, b] = U[a, b]
        S[a, a] += lam * dU[a]
    for j in range(n):
        for a in range(nb):
            for b in range(nb):
                Vd[a, b] = V[j, a, b]
            Vd[a, a] += lam * dV[j, a]
        if not _inverse_small(Vd, nb, Vinv[j]):
            return True, 0.0, 0.0
        for a in range(na):
            s_rhs = 0.0
            for b in range(nb):
                acc = 0.0
                for k in range(nb):
                    acc += W[j, a, k] * Vinv[j, k, b]
                WVinv[j, a, b] = acc
                s_rhs += acc * g_b[j, b]
            rhs[a] += s_rhs
            for b in range(a, na):  # S is symmetric: the upper triangle, mirrored below
                acc = 0.0
                for k in range(nb):
                    acc += WVinv[j, a, k] * W[j, b, k]
                S[a, b] -= acc
    for a in range(na):
        da[a] = rhs[a]
        for b in range(a):
            S[a, b] = S[b, a]
    if not _solve_in_place(S, da, na):
        return True, 0.0, 0.0
    pred = 0.0
    step2 = 0.0
    for a in range(na):
        pred += -da[a] * g_a[a] + lam * dU[a] * da[a] * da[a]
        step2 += da[a] * da[a]
    for j in range(n):
        for a in range(nb):
            acc = g_b[j, a]
            for k in range(na):
                acc += W[j, k, a] * da[k]
            rhs[a] = acc  # g_b + W^T da (rhs reused as scratch)
        for a in range(nb):
            acc = 0.0
            for k in range(nb):
                acc += Vinv[j, a, k] * rhs[k]
            db[j, a] = -acc
            pred += -db[j, a] * g_b[j, a] + lam * dV[j, a] * db[j, a] * db[j, a]
            step2 += db[j, a] * db[j, a]
    return False, pred, step2


@njit(cache=True, error_model="numpy")
def _propose(R, t, ms, w, da, db, translation, w_floor, w_scale, R_new, t_new, ms_new, w_new):
    """The candidate state (R_new, t_new, ms_new, w_new) of the step (da, db): depths projected on
    w >= w_floor, the scale gauge fixed (the geometric mean of w kept)."""
    n = ms.shape[0]
    _exp_left(da[0], da[1], da[2], R, R_new)
    for j in range(n):
        ms_new[j, 0] = ms[j, 0] + db[j, 0]
        ms_new[j, 1] = ms[j, 1] + db[j, 1]
        ms_new[j, 2] = ms[j, 2]
    if translation:
        logsum = 0.0
        for j in range(n):
            w_new[j] = max(w[j] + db[j, 2], w_floor)  # projected on w >= w_floor
            logsum += math.log(w_new[j])
        # the scale gauge fixed: the geometric mean of w kept
        s_gauge = math.exp(logsum / n) / w_scale
        for j in range(n):
            w_new[j] /= s_gauge
        for a in range(3):
            t_new[a] = (t[a] + da[3 + a]) * s_gauge
    else:
        for j in range(n):
            w_new[j] = w[j]
        for a in range(3):
            t_new[a] = t[a]


@njit(cache=True, error_model="numpy")
def lm_kernel(p, p_star, K, R, t, ms, w, translation, max_iterations, ftol, xtol, gtol, w_floor_ratio,
              lambda_min):
    """servo.refine.refine_two_view's iterations (its module docstring): p, p_star (n, 2) pixels,
    K (3, 3); the start R (3, 3), t (3,), ms (n, 3) (an empty (0, 3) array: the measured rays
    K^-1 p*), w (n,) positive (inputs are copied, not modified); w_floor_ratio: the inverse depths'
    floor relative to their geometric mean. Returns (R, t, ms, w, cost, iterations, reason code)."""
    n = p.shape[0]
    na, nb = (6, 3) if translation else (3, 2)
    R = _copy(R)
    if translation:
        t = _copy(t)
    else:
        t = np.zeros(3)
    if ms.shape[0] == 0:
        Kinv = np.empty((3, 3))
        _inverse_small(K, np.int64(3), Kinv)  # np.int64: a literal 3 would compile it once more
        ms = np.empty((n, 3))
        for j in range(n):
            for a in range(3):
                ms[j, a] = Kinv[a, 0] * p_star[j, 0] + Kinv[a, 1] * p_star[j, 1] + Kinv[a, 2]
    else:
        ms = _copy(ms)
    w = _copy(w)
    # positive depths: w_j >= w_floor (a point at 1 / w_floor_ratio times the mean depth is at infinity)
    w_scale, w_floor = 1.0, 0.0
    if translation:
        logsum = 0.0
        for j in range(n):
            logsum += math.log(w[j])
        w_scale = math.exp(logsum / n)  # geometric mean
        w_floor = w_floor_ratio * w_scale
        for j in range(n):
            w[j] = max(w[j], w_floor)
    rc, rd, qz = np.empty((n, 2)), np.empty((n, 2)), np.empty(n)
    rc_new, rd_new, qz_new = np.empty((n, 2)), np.empty((n, 2)), np.empty(n)
    U, S = np.zeros((6, 6)), np.zeros((6, 6))
    W, V, Vinv, WVinv = np.zeros((n, 6, 3)), np.zeros((n, 3, 3)), np.zeros((n, 3, 3)), np.zeros((n, 6, 3))
    g_a, g_b = np.zeros(6), np.zeros((n, 3))
    dU, dV = np.zeros(6), np.zeros((n, 3))
    da, db, rhs = np.zeros(6), np.zeros((n, 3)), np.zeros(6)
    A, B, P = np.zeros((2, 6)), np.zeros((2, 3)), np.zeros((2, 3))
    Vd = np.zeros((3, 3))
    ms_new, w_new, t_new, R_new = np.empty((n, 3)), np.empty(n), np.empty(3), np.empty((3, 3))

    cost = _residuals(R, t, ms, w, p, p_star, K, rc, rd, qz)
    lam, nu = -1.0, 2.0
    reason, it = MAX_ITERATIONS, 0
    need_blocks = True
    for it in range(1, max_iterations + 1):
        if need_blocks:
            gmax, dUmax = _blocks(R, t, ms, w, qz, rc, rd, K, translation, w_floor, na, nb, U, g_a, W, V, g_b,
                                  dU, dV, P, A, B)
            if gmax <= gtol * math.sqrt(max(cost, 1e-300)) * max(math.sqrt(dUmax), 1.0):
                reason = GRADIENT
                break
            if lam < 0:
                lam = 1e-3
            need_blocks = False
        singular, pred, step2 = _damped_step(U, dU, V, dV, W, g_a, g_b, lam, na, nb, S, rhs, Vd, Vinv, WVinv, da,
                                             db)
        if singular:  # singular to rounding (the scale gauge, t -> 0): more damping
            lam, nu = lam * nu, nu * 2.0
            if lam > 1e16:
                reason = NO_DECREASE
                break
            continue
        _propose(R, t, ms, w, da, db, translation, w_floor, w_scale, R_new, t_new, ms_new, w_new)
        cost_new = _residuals(R_new, t_new, ms_new, w_new, p, p_star, K, rc_new, rd_new, qz_new)
        feasible = True
        for j in range(n):
            if not qz_new[j] > 0:
                feasible = False
                break
        if not feasible:
            cost_new = np.inf
        gain = (cost - cost_new) / pred if pred > 0 else -1.0
        if feasible and gain > 0:
            size2 = 0.0
            for a in range(3):
                size2 += t[a] * t[a]
                for b in range(3):
                    size2 += R[a, b] * R[a, b]
            for j in range(n):
                size2 += ms[j, 0] * ms[j, 0] + ms[j, 1] * ms[j, 1] + w[j] * w[j]
            decrease = cost - cost_new
            # the new state becomes the current one (buffers swapped, not copied)
            R, R_new = R_new, R
            t, t_new = t_new, t
            ms, ms_new = ms_new, ms
            w, w_new = w_new, w
            rc, rc_new = rc_new, rc
            rd, rd_new = rd_new, rd
            qz, qz_new = qz_new, qz
            cost = cost_new
            lam = max(lam * max(1.0 / 3.0, 1.0 - (2.0 * gain - 1.0) ** 3), lambda_min)
            nu = 2.0
            need_blocks = True
            if decrease <= ftol * cost or cost <= 1e-24 * n:
                reason = FTOL
                break
            if math.sqrt(step2) <= xtol * (math.sqrt(size2) + xtol) and lam <= 1e-2:
                reason = XTOL
                break
        else:
            lam *= nu
            nu *= 2.0
            if lam > 1e16:  # no decrease in any direction the damping allows
                reason = NO_DECREASE
                break
    return R, t, ms, w, cost, it, reason


@njit(cache=True, error_model="numpy")
def fit_models(p, p_star, K, R0, t0, ms0, w0, ref, n_hint, fit_rotation, rotation_from_general, Rr0, msr0,
               max_iterations, ftol, xtol, gtol, w_floor_ratio, lambda_min):
    """servo.estimation._ml_solution's two fits in one call: the general model from (R0, t0, ms0, w0),
    the plane of the reference points ``ref`` in its solution (n* oriented like n_hint, t/d*, and
    rho_j = (R m*_j + w_j t)_z), and, if fit_rotation, the rotation-only model from (Rr0, or the general
    fit's R if rotation_from_general; msr0, empty: the measured rays). Returns the general fit (R, t,
    m*, w, cost, iterations, reason), (n*, t/d*, rho), and the rotation fit (R, m*, cost, iterations,
    reason; cost nan and reason -1 when not fitted: Rr0 and msr0 are returned)."""
    # np.bool_: a constant True / False would be typed as a literal, and lm_kernel compiled once per value
    R_g, t_s, ms_r, w, cost_g, it_g, code_g = lm_kernel(p, p_star, K, R0, t0, ms0, w0, np.bool_(True), max_iterations,
                                                        ftol, xtol, gtol, w_floor_ratio, lambda_min)
    X = np.empty((3, 3))
    for r in range(3):
        for a in range(3):
            X[r, a] = ms_r[ref[r], a] / w[ref[r]]
    a0, a1, a2 = X[1, 0] - X[0, 0], X[1, 1] - X[0, 1], X[1, 2] - X[0, 2]
    b0, b1, b2 = X[2, 0] - X[0, 0], X[2, 1] - X[0, 1], X[2, 2] - X[0, 2]
    c0, c1, c2 = a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0
    inv = 1.0 / math.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
    if c0 * n_hint[0] + c1 * n_hint[1] + c2 * n_hint[2] < 0:
        inv = -inv
    nv = np.empty(3)
    nv[0], nv[1], nv[2] = c0 * inv, c1 * inv, c2 * inv
    d_star = nv[0] * X[0, 0] + nv[1] * X[0, 1] + nv[2] * X[0, 2]
    t_d = np.empty(3)
    for a in range(3):
        t_d[a] = t_s[a] / d_star
    n = p.shape[0]
    rho = np.empty(n)
    for j in range(n):
        rho[j] = R_g[2, 0] * ms_r[j, 0] + R_g[2, 1] * ms_r[j, 1] + R_g[2, 2] * ms_r[j, 2] + w[j] * t_s[2]
    if fit_rotation:
        R_start = R_g if rotation_from_general else Rr0
        R_r, _, ms_rot, _, cost_r, it_r, code_r = lm_kernel(p, p_star, K, R_start, np.zeros(3), msr0, w,
                                                            np.bool_(False), max_iterations, ftol, xtol, gtol,
                                                            w_floor_ratio, lambda_min)
    else:
        R_r, ms_rot, cost_r, it_r, code_r = _copy(Rr0), _copy(msr0), np.nan, 0, -1
    return R_g, t_s, ms_r, w, cost_g, it_g, code_g, nv, t_d, rho, R_r, ms_rot, cost_r, it_r, code_r


@njit(cache=True, error_model="numpy")
def start_inverse_depths(ms, n, beta):
    """servo.estimation._refine_plane_solution's start for 1/Z*_j (d* = 1 units): n*^T m*_j + beta_j
    (the virtual parallax), at least 1e-3 times the median of n*^T m*_j (and 1e-9)."""
    N = ms.shape[0]
    d_inv = np.empty(N)
    for j in range(N):
        d_inv[j] = ms[j, 0] * n[0] + ms[j, 1] * n[1] + ms[j, 2] * n[2]
    s = _copy(d_inv)  # sorted by insertion (a few tens of values)
    for i in range(1, N):
        v, k = s[i], i - 1
        while k >= 0 and s[k] > v:
            s[k + 1] = s[k]
            k -= 1
        s[k + 1] = v
    floor = 1e-3 * max(0.5 * (s[(N - 1) // 2] + s[N // 2]), 1e-6)
    out = np.empty(N)
    for j in range(N):
        out[j] = max(d_inv[j] + beta[j], floor)
    return out
