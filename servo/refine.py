"""Two-view maximum-likelihood refinement of a displacement (the "doing better" step after HL).

HL fixes the virtual plane with three reference points taken as exact, so their image noise goes
straight into H; the other points only fix two ratios. Under Gaussian pixel noise the best estimate
minimises the reprojection error of every point in both images (Hartley & Zisserman, sec. 11.4.3;
the paper's "NL" family), which we solve by Levenberg-Marquardt started from HL's solution:

    unknowns: R, t (scale-free), and per point its desired normalised coordinates m*_j = (x*_j, y*_j, 1)
              and inverse depth w_j = 1 / Z*_j;     X*_j = m*_j / w_j,  X_j = R X*_j + t
    residuals: K (m*_j) - p*_j        (desired image, 2 per point)
               K pi(R m*_j + w_j t) - p_j   (current image, 2 per point; pi(q) = q / q_z)

The Jacobian is small and dense (4n x (6 + 3n)) and is solved through its normal equations
(docs/estimation.md says why not a Schur complement). In degenerate configurations (t -> 0) the
depths become unobservable; the damping then
keeps them at their starting values while R stays well determined -- unlike the epipolar constraint,
the reprojection error does not vanish for every R when t = 0.
"""

from __future__ import annotations

import numpy as np

from servocell.servo.geometry import rotation_from_thetau


def _project(q: np.ndarray, K: np.ndarray) -> np.ndarray:
    return (q[:, :2] / q[:, 2:3]) @ K[:2, :2].T + K[:2, 2]


def refine_two_view(p: np.ndarray, p_star: np.ndarray, K: np.ndarray, R: np.ndarray, t: np.ndarray,
                    inv_depth: np.ndarray, iterations: int = 10, tol: float = 1e-6):
    """Minimise the reprojection error in both images over (R, t, m*_j, w_j).

    p, p_star: (n, 2) pixels; R, t: start (t in any scale, w in the matching scale: X* = m* / w);
    inv_depth: (n,) start for w_j. Returns (R, t, m_star (n, 3), w (n,), info).
    """
    Kinv = np.linalg.inv(K)
    fx_fy = K[:2, :2]
    ms = np.hstack([p_star, np.ones((len(p), 1))]) @ Kinv.T  # start: the measured desired rays
    w = np.asarray(inv_depth, dtype=float).copy()
    R = np.asarray(R, dtype=float).copy()
    t = np.asarray(t, dtype=float).copy()
    n = len(p)

    def residuals(R, t, ms, w):
        q = ms @ R.T + w[:, None] * t
        r_cur = _project(q, K) - p
        r_des = ms[:, :2] @ fx_fy.T + K[:2, 2] - p_star
        return q, r_cur, r_des

    q, r_cur, r_des = residuals(R, t, ms, w)
    cost = float((r_cur ** 2).sum() + (r_des ** 2).sum())
    # Jacobian layout: columns [omega (3), t (3), then (x*_j, y*_j, w_j) per point];
    # rows [current image: 2 per point, then desired image: 2 per point]. The desired-image rows
    # are constant: d(K m*)/d(x*, y*) = diag(fx, fy).
    J = np.zeros((4 * n, 6 + 3 * n))
    rows_des = 2 * n + 2 * np.arange(n)
    cols_pt = 6 + 3 * np.arange(n)
    J[rows_des, cols_pt] = fx_fy[0, 0]
    J[rows_des + 1, cols_pt + 1] = fx_fy[1, 1]
    lam = 1e-3
    it = 0
    for it in range(1, iterations + 1):
        qz = q[:, 2]
        Jpi = np.zeros((n, 2, 3))  # d pi_K / dq
        Jpi[:, 0, 0] = K[0, 0] / qz
        Jpi[:, 1, 1] = K[1, 1] / qz
        Jpi[:, 0, 2] = -K[0, 0] * q[:, 0] / qz ** 2
        Jpi[:, 1, 2] = -K[1, 1] * q[:, 1] / qz ** 2
        Rm = ms @ R.T
        skew_Rm = np.zeros((n, 3, 3))
        skew_Rm[:, 0, 1], skew_Rm[:, 0, 2] = -Rm[:, 2], Rm[:, 1]
        skew_Rm[:, 1, 0], skew_Rm[:, 1, 2] = Rm[:, 2], -Rm[:, 0]
        skew_Rm[:, 2, 0], skew_Rm[:, 2, 1] = -Rm[:, 1], Rm[:, 0]
        # current image: dq/d omega = -[R m*]x (left perturbation), dq/dt = w I,
        # dq/d(x*, y*) = R[:, :2], dq/dw = t
        J[: 2 * n, :3] = (Jpi @ -skew_Rm).reshape(2 * n, 3)
        J[: 2 * n, 3:6] = (Jpi * w[:, None, None]).reshape(2 * n, 3)
        B = np.concatenate([Jpi @ R[:, :2], (Jpi @ t)[:, :, None]], axis=2)  # (n, 2, 3)
        for k in range(3):
            J[2 * np.arange(n), cols_pt + k] = B[:, 0, k]
            J[2 * np.arange(n) + 1, cols_pt + k] = B[:, 1, k]
        res = np.concatenate([r_cur.ravel(), r_des.ravel()])
        JtJ = J.T @ J
        g = J.T @ res
        diag = np.diag(JtJ).copy()
        improved = False
        for _ in range(8):
            delta = np.linalg.solve(JtJ + np.diag(lam * (diag + 1e-9)), -g)
            R_new = rotation_from_thetau(delta[:3]) @ R
            t_new = t + delta[3:6]
            db = delta[6:].reshape(n, 3)
            ms_new = ms.copy()
            ms_new[:, :2] += db[:, :2]
            w_new = w + db[:, 2]
            q_new, rc_new, rd_new = residuals(R_new, t_new, ms_new, w_new)
            cost_new = float((rc_new ** 2).sum() + (rd_new ** 2).sum())
            if np.all(q_new[:, 2] > 0) and np.all(w_new > 0) and cost_new <= cost:
                R, t, ms, w, q, r_cur, r_des = R_new, t_new, ms_new, w_new, q_new, rc_new, rd_new
                improved = cost - cost_new > tol * max(cost, 1e-30)
                cost = cost_new
                lam = max(lam / 10.0, 1e-9)
                break
            lam *= 10.0
        if not improved:
            break
    return R, t, ms, w, {"cost": cost, "rms_px": float(np.sqrt(cost / (4 * n))), "iterations": it}
