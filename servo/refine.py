"""Two-view maximum-likelihood refinement of a displacement (the "doing better" step after HL).

HL fixes the virtual plane with three reference points taken as exact, so their image noise goes
straight into H; the other points only fix two ratios. Under Gaussian pixel noise the best estimate
minimises the reprojection error of every point in both images (Hartley & Zisserman, sec. 11.4.3;
the paper's "NL" family), which we solve by Levenberg-Marquardt started from HL's solution:

    unknowns: R, t (scale-free), and per point its desired normalised coordinates m*_j = (x*_j, y*_j, 1)
              and inverse depth w_j = 1 / Z*_j;     X*_j = m*_j / w_j,  X_j = R X*_j + t
    residuals: K m*_j - p*_j                 (desired image, 2 per point)
               K pi(R m*_j + w_j t) - p_j    (current image, 2 per point; pi(q) = q / q_z)

The Jacobian is sparse by blocks: the camera unknowns a = (omega, t) (omega: left perturbation of R)
and, per point, b_j = (x*_j, y*_j, w_j), which enter only the 4 residuals of point j. Each step solves
the damped normal equations by the Schur complement over the b_j (Hartley & Zisserman A6.3):

    [U  W] [da]   [-g_a]       S = U - sum_j W_j V_j^-1 W_j^T   (6 x 6)
    [W' V] [db] = [-g_b]  ->   S da = -g_a + sum_j W_j V_j^-1 g_bj,   db_j = V_j^-1 (-g_bj - W_j^T da)

vectorised over the points (batched 3 x 3 inverses). Damping is Marquardt's (lambda times the
diagonal) with Nielsen's update (lambda *= max(1/3, 1 - (2 rho - 1)^3) after a step whose gain ratio
rho is positive, lambda *= nu, nu *= 2 after a rejected one); a step that puts a point behind either
camera ((R m*_j + w_j t)_z <= 0) is rejected; the inverse depths are kept positive by projection
(w_j >= W_FLOOR times their geometric mean; a depth at the floor that the gradient pushes out is frozen for
the step, an active set). Iterations stop on convergence: relative
cost decrease below ``ftol``, step below ``xtol``, or gradient below ``gtol`` (``max_iterations`` is a
safety cap, reported in ``info["reason"]``).

``translation=False`` fits the rotation-only model (t = 0: X = R X*, the depths unobservable): the
unknowns are R and the m*_j only. servo.estimation compares the two models' costs (F-test) near the
goal, where t is below what the noise can resolve.

In degenerate configurations (t -> 0) the depths become unobservable; the damping then keeps them
at their starting values while R stays well determined -- unlike the epipolar constraint, the
reprojection error does not vanish for every R when t = 0.

The iterations run in the compiled kernel servo.refine_jit.lm_kernel (numba) by default; the numpy
loop of :func:`refine_two_view` is the reference (``compiled=False``), and the tests compare the two.

:func:`refine_two_view_scipy` solves the same problem with scipy's least_squares (trf, analytic
Jacobian, w_j >= 0): the reference the tests and bench/estimation.py compare against.
"""

from __future__ import annotations

import importlib.util
import math

import numpy as np
from servocell.servo.geometry import rotation_from_thetau

# the compiled kernel (numba, a dependency; servo.refine_jit, imported at its first use: numba's import
# costs half a second); the numpy loop below is the reference
_NUMBA = importlib.util.find_spec("numba") is not None

# Lower bound of the damping: keeps the normal equations regular along the scale gauge (t -> s t,
# w -> w / s leaves every residual unchanged).
LAMBDA_MIN = 1e-10
# Lower bound of the inverse depths, relative to their geometric mean (projected steps).
W_FLOOR = 1e-4
# Stop reasons, by the codes servo.refine_jit.lm_kernel returns.
REASONS = ("max_iterations", "gradient", "ftol", "xtol", "no_decrease")
_NO_RAYS = np.zeros((0, 3))  # the kernel's "m_star not given"
_ZERO3 = np.zeros(3)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise cross product of (..., 3) arrays."""
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def _residuals(R, t, ms, w, p, p_star, K2, c):
    """q_j = R m*_j + w_j t, current-image and desired-image residuals (n, 2) each."""
    q = ms @ R.T + w[:, None] * t
    r_cur = (q[:, :2] / q[:, 2:3]) @ K2.T + c - p
    r_des = ms[:, :2] @ K2.T + c - p_star
    return q, r_cur, r_des


def _blocks(R, t, ms, w, q, K2, translation):
    """Per-point Jacobian blocks of the current-image residuals: A_j (n, 2, 6 or 3) for (omega[, t]),
    B_j (n, 2, 3 or 2) for (x*_j, y*_j[, w_j])."""
    z = q[:, 2]
    # d(K pi(q))/dq = K2 [[1/z, 0, -x/z^2], [0, 1/z, -y/z^2]]
    dpi = np.zeros((q.shape[0], 2, 3))
    dpi[:, 0, 0] = dpi[:, 1, 1] = 1.0 / z
    dpi[:, :, 2] = -q[:, :2] / (z * z)[:, None]
    P = K2 @ dpi  # (n, 2, 3)
    Rm = ms @ R.T
    # dq/d omega = -[R m*]x: a row v of P gives v^T (-[a]x) = (a x v)^T
    A_rot = _cross(Rm[:, None, :], P)
    PR = P @ R[:, :2]  # dq/d(x*, y*) = R[:, :2]
    if not translation:
        return A_rot, PR
    A = np.concatenate([A_rot, P * w[:, None, None]], axis=2)  # dq/dt = w I
    B = np.concatenate([PR, (P @ t)[:, :, None]], axis=2)  # dq/dw = t
    return A, B


def refine_two_view(p: np.ndarray, p_star: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray,
                    inv_depth: np.ndarray, translation: bool = True, max_iterations: int = 200,
                    ftol: float = 1e-5, xtol: float = 1e-8, gtol: float = 1e-10, m_star=None,
                    compiled: bool | None = None):
    """Minimise the reprojection error in both images over (R, t, m*_j, w_j) (module docstring).

    p, p_star: (n, 2) pixels; R, t: start (t in any scale, w in the matching scale: X* = m* / w);
    inv_depth: (n,) start for w_j, positive; m_star: (n, 3) start for the desired rays (default: the
    measured ones). translation=False: the rotation-only model (t stays 0).
    compiled: run the iterations in the numba kernel (servo.refine_jit; default: when numba is
    installed) or in the numpy loop below (False; the reference the tests compare the kernel with).
    Returns (R, t, m_star (n, 3), w (n,), info) with info: cost (px^2, sum of squares), rms_px,
    iterations, converged, reason.
    """
    p = np.asarray(p, dtype=float)
    p_star = np.asarray(p_star, dtype=float)
    n = p.shape[0]
    K = np.asarray(K, dtype=float)
    w = np.asarray(inv_depth, dtype=float).reshape(n)
    if translation and not w.min() > 0:
        raise ValueError(f"refine_two_view: inv_depth must be positive, got min {w.min()}")
    if compiled is None:
        compiled = _NUMBA
    if compiled:
        if not _NUMBA:
            raise RuntimeError("refine_two_view: compiled=True needs numba, which is not installed")
        from servocell.servo.refine_jit import lm_kernel

        ms = _NO_RAYS if m_star is None else np.asarray(m_star, dtype=float)
        t = np.asarray(t, dtype=float).reshape(3) if translation else _ZERO3
        R, t, ms, w, cost, it, code = lm_kernel(p, p_star, K, np.asarray(R, dtype=float), t, ms, w,
                                                bool(translation), int(max_iterations), float(ftol), float(xtol),
                                                float(gtol), W_FLOOR, LAMBDA_MIN)
        return R, t, ms, w, {"cost": cost, "rms_px": math.sqrt(cost / (4 * n)), "iterations": it,
                             "converged": code != 0, "reason": REASONS[code]}
    K2, c = K[:2, :2], K[:2, 2]
    Kinv = np.linalg.inv(K)
    ms = (np.hstack([p_star, np.ones((n, 1))]) @ Kinv.T) if m_star is None else np.array(m_star, dtype=float)
    w = w.copy()
    R = np.array(R, dtype=float)
    t = np.array(t, dtype=float).reshape(3) if translation else np.zeros(3)
    na, nb = (6, 3) if translation else (3, 2)
    # positive depths: w_j >= w_floor (a point at 10^4 times the mean depth is at infinity)
    w_scale = float(np.exp(np.log(w).mean())) if translation else 1.0  # geometric mean
    w_floor = W_FLOOR * w_scale if translation else 0.0
    w = np.maximum(w, w_floor)
    # desired-image rows: d(K m*)/d(x*, y*) = K2, nothing else; their normal-matrix block is constant
    DtD = np.zeros((nb, nb))
    DtD[:2, :2] = K2.T @ K2

    q, r_cur, r_des = _residuals(R, t, ms, w, p, p_star, K2, c)
    cost = float((r_cur ** 2).sum() + (r_des ** 2).sum())
    lam, nu = None, 2.0
    reason, it = "max_iterations", 0
    need_blocks = True
    for it in range(1, max_iterations + 1):
        if need_blocks:
            A, B = _blocks(R, t, ms, w, q, K2, translation)
            A_flat = A.reshape(2 * n, na)
            U = A_flat.T @ A_flat
            At = A.transpose(0, 2, 1)
            Bt = B.transpose(0, 2, 1)
            W = At @ B
            V = Bt @ B + DtD
            g_a = A_flat.T @ r_cur.ravel()
            g_b = (Bt @ r_cur[:, :, None])[:, :, 0]
            g_b[:, :2] += r_des @ K2
            if translation:
                # active bound (projected LM): a depth at its floor that the gradient pushes further
                # out is frozen for this step; it is released as soon as the gradient turns
                active = (w <= w_floor * (1.0 + 1e-9)) & (g_b[:, 2] > 0)
                if active.any():
                    W[active, :, 2] = 0.0
                    V[active, 2, :] = V[active, :, 2] = 0.0
                    V[active, 2, 2] = 1.0
                    g_b[active, 2] = 0.0
            dU = np.diagonal(U).copy()
            dV = np.diagonal(V, axis1=1, axis2=2).copy()
            floor = 1e-12 * max(float(dU.max()), float(dV.max()), 1e-300)
            dU, dV = np.maximum(dU, floor), np.maximum(dV, floor)
            if max(np.abs(g_a).max(), np.abs(g_b).max()) <= gtol * max(cost, 1e-300) ** 0.5 * max(
                    float(np.sqrt(dU.max())), 1.0):
                reason = "gradient"
                break
            if lam is None:
                lam = 1e-3
            need_blocks = False
        Vd = V.copy()
        Vd[:, np.arange(nb), np.arange(nb)] += lam * dV
        try:
            Vinv = np.linalg.inv(Vd)
            WVinv = W @ Vinv  # (n, na, nb)
            S = U + np.diag(lam * dU) - WVinv.transpose(1, 0, 2).reshape(na, -1) @ W.transpose(1, 0, 2).reshape(na, -1).T
            rhs = (WVinv @ g_b[:, :, None]).sum(0)[:, 0] - g_a
            da = np.linalg.solve(S, rhs)
        except np.linalg.LinAlgError:  # singular to rounding (the scale gauge, t -> 0): more damping
            lam, nu = lam * nu, nu * 2.0
            if lam > 1e16:
                reason = "no_decrease"
                break
            continue
        db = -(Vinv @ (g_b + (da @ W))[:, :, None])[:, :, 0]
        # predicted decrease of the linear model: -delta.g + lambda delta^T D delta (delta solves the
        # damped equations)
        pred = -(da @ g_a + (db * g_b).sum()) + lam * (da @ (dU * da) + (db * dV * db).sum())
        R_new = rotation_from_thetau(da[:3]) @ R
        t_new = t + da[3:6] if translation else t
        ms_new = ms.copy()
        ms_new[:, :2] += db[:, :2]
        if translation:
            w_new = np.maximum(w + db[:, 2], w_floor)  # projected on w >= w_floor
            # the scale gauge (t -> s t, w -> w / s changes no residual) fixed: the geometric mean
            # of w kept
            s_gauge = float(np.exp(np.log(w_new).mean())) / w_scale
            w_new, t_new = w_new / s_gauge, t_new * s_gauge
        else:
            w_new = w
        q_new, rc_new, rd_new = _residuals(R_new, t_new, ms_new, w_new, p, p_star, K2, c)
        feasible = bool((q_new[:, 2] > 0).all())
        cost_new = float((rc_new ** 2).sum() + (rd_new ** 2).sum()) if feasible else np.inf
        gain = (cost - cost_new) / pred if pred > 0 else -1.0
        if feasible and gain > 0:
            step = np.sqrt(da @ da + (db * db).sum())
            size = np.sqrt(float((R * R).sum() + t @ t + (ms[:, :2] ** 2).sum() + w @ w))
            decrease = cost - cost_new
            R, t, ms, w, q, r_cur, r_des = R_new, t_new, ms_new, w_new, q_new, rc_new, rd_new
            cost = cost_new
            lam = max(lam * max(1.0 / 3.0, 1.0 - (2.0 * gain - 1.0) ** 3), LAMBDA_MIN)
            nu = 2.0
            need_blocks = True
            if decrease <= ftol * cost or cost <= 1e-24 * n:
                reason = "ftol"
                break
            if step <= xtol * (size + xtol) and lam <= 1e-2:  # a small step only when barely damped
                reason = "xtol"
                break
        else:
            lam *= nu
            nu *= 2.0
            if lam > 1e16:  # no decrease in any direction the damping allows: a minimum to rounding
                reason = "no_decrease"
                break
    info = {"cost": cost, "rms_px": float(np.sqrt(cost / (4 * n))), "iterations": it,
            "converged": reason != "max_iterations", "reason": reason}
    return R, t, ms, w, info


# --- reference solution with scipy (tests, bench) ------------------------------------------------


def _left_jacobian(phi: np.ndarray) -> np.ndarray:
    """J_l(phi) of SO(3): d exp(phi) / d phi = [J_l(phi) dphi]x exp(phi) (left-perturbation form)."""
    th = float(np.linalg.norm(phi))
    S = np.array([[0.0, -phi[2], phi[1]], [phi[2], 0.0, -phi[0]], [-phi[1], phi[0], 0.0]])
    if th < 1e-6:
        return np.eye(3) + 0.5 * S + S @ S / 6.0
    return np.eye(3) + (1.0 - np.cos(th)) / th ** 2 * S + (th - np.sin(th)) / th ** 3 * S @ S


def refine_two_view_scipy(p, p_star, K, R, t, inv_depth, m_star=None):
    """The same minimisation with scipy.optimize.least_squares (method "trf", analytic Jacobian,
    w_j >= 0; R = exp([phi]x) R0). Returns (R, t, m_star, w, info) like refine_two_view."""
    from scipy.optimize import least_squares

    p, p_star, K = (np.asarray(a, dtype=float) for a in (p, p_star, K))
    n = p.shape[0]
    K2, c = K[:2, :2], K[:2, 2]
    R0 = np.asarray(R, dtype=float)
    ms0 = (np.hstack([p_star, np.ones((n, 1))]) @ np.linalg.inv(K).T) if m_star is None else np.asarray(m_star)
    x0 = np.concatenate([np.zeros(3), np.asarray(t, dtype=float), np.column_stack([ms0[:, :2], inv_depth]).ravel()])

    def unpack(x):
        b = x[6:].reshape(n, 3)
        ms = np.column_stack([b[:, :2], np.ones(n)])
        return rotation_from_thetau(x[:3]) @ R0, x[3:6], ms, b[:, 2]

    def fun(x):
        R, t, ms, w = unpack(x)
        _, rc, rd = _residuals(R, t, ms, w, p, p_star, K2, c)
        return np.concatenate([rc.ravel(), rd.ravel()])

    def jac(x):
        R, t, ms, w = unpack(x)
        q = ms @ R.T + w[:, None] * t
        A, B = _blocks(R, t, ms, w, q, K2, True)
        J = np.zeros((4 * n, 6 + 3 * n))
        J[: 2 * n, :6] = A.reshape(2 * n, 6)
        J[: 2 * n, :3] = J[: 2 * n, :3] @ _left_jacobian(x[:3])  # omega = J_l(phi) dphi
        rows = 2 * np.arange(n)
        for k in range(3):
            J[rows, 6 + 3 * np.arange(n) + k] = B[:, 0, k]
            J[rows + 1, 6 + 3 * np.arange(n) + k] = B[:, 1, k]
        J[2 * n + rows, 6 + 3 * np.arange(n)] = K2[0, 0]
        J[2 * n + rows, 7 + 3 * np.arange(n)] = K2[0, 1]
        J[2 * n + rows + 1, 7 + 3 * np.arange(n)] = K2[1, 1]
        return J

    lower = np.full(x0.size, -np.inf)
    lower[8::3] = 0.0
    res = least_squares(fun, x0, jac=jac, method="trf", bounds=(lower, np.inf), x_scale="jac",
                        ftol=1e-12, xtol=1e-12, gtol=1e-12, max_nfev=2000)
    R, t, ms, w = unpack(res.x)
    cost = float(2.0 * res.cost)
    return R, t, ms, w, {"cost": cost, "rms_px": float(np.sqrt(cost / (4 * n))), "iterations": res.nfev,
                         "converged": res.status > 0, "reason": res.message}
