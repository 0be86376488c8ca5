"""Small geometry toolbox: rotations <-> theta-u, skew matrices, SE(3) helpers, projection.

Conventions (see README):
- ``T_a_b`` is the 4x4 pose of frame b in frame a: ``X_a = T_a_b @ X_b``.
- Current camera frame F, desired F*: ``X = R X* + t``.
- Pixels p, normalised points m = K^-1 p.

Rotation conversions go through scipy's ``Rotation`` (stable near 0 and pi).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def skew(v: np.ndarray) -> np.ndarray:
    """[v]x, the antisymmetric matrix with [v]x w = v x w."""
    x, y, z = np.asarray(v, dtype=float).reshape(3)
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def cross3(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for two 3-vectors (np.cross costs ~50x more per call on small vectors)."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def unskew(S: np.ndarray) -> np.ndarray:
    """Inverse of :func:`skew` (antisymmetric part of S)."""
    S = np.asarray(S, dtype=float)
    return 0.5 * np.array([S[2, 1] - S[1, 2], S[0, 2] - S[2, 0], S[1, 0] - S[0, 1]])


def rotation_from_thetau(thetau: np.ndarray) -> np.ndarray:
    """Rotation matrix R = exp([theta u]x) (Rodrigues)."""
    return Rotation.from_rotvec(np.asarray(thetau, dtype=float).reshape(3)).as_matrix()


def thetau_from_rotation(R: np.ndarray) -> np.ndarray:
    """theta u with theta in [0, pi] such that R = exp([theta u]x)."""
    return Rotation.from_matrix(project_to_so3(R)).as_rotvec()


def project_to_so3(R: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (Frobenius) to a 3x3 matrix, via SVD."""
    U, _, Vt = np.linalg.svd(np.asarray(R, dtype=float))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def rotation_angle(R: np.ndarray) -> float:
    """Rotation angle of R in radians, in [0, pi] (geodesic distance to I)."""
    R = np.asarray(R, dtype=float)
    c = (np.trace(R) - 1.0) / 2.0  # cos(theta)
    s = np.linalg.norm(unskew(R))  # sin(theta): the antisymmetric part of R is sin(theta) [u]x
    return float(np.arctan2(s, c))  # accurate near 0 and pi, unlike arccos


def rotation_error_deg(R: np.ndarray, R_hat: np.ndarray) -> float:
    """Paper section 5: angle of R R_hat^T, in degrees."""
    return float(np.degrees(rotation_angle(np.asarray(R) @ np.asarray(R_hat).T)))


def angle_between_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle in degrees between two non-zero vectors."""
    a = np.asarray(a, dtype=float).ravel()
    b = np.asarray(b, dtype=float).ravel()
    na, nb = np.linalg.norm(a), np.linalg.norm(b)
    if na == 0.0 or nb == 0.0:
        raise ValueError("angle_between_deg: zero-length vector")
    return float(np.degrees(np.arccos(np.clip(a @ b / (na * nb), -1.0, 1.0))))


# --- SE(3) -----------------------------------------------------------------


def make_T(R: np.ndarray | None = None, t: np.ndarray | None = None) -> np.ndarray:
    """4x4 homogeneous transform from R (3x3) and t (3,)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=float).reshape(3)
    return T


def T_from_thetau(t: np.ndarray, thetau: np.ndarray) -> np.ndarray:
    """4x4 transform from a translation and a theta-u rotation vector."""
    return make_T(rotation_from_thetau(thetau), t)


def invert_T(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform without a general matrix inverse."""
    R, t = T[:3, :3], T[:3, 3]
    Ti = np.eye(4)
    Ti[:3, :3] = R.T
    Ti[:3, 3] = -R.T @ t
    return Ti


def transform_points(T: np.ndarray, X: np.ndarray) -> np.ndarray:
    """Apply T to (n, 3) points: returns (n, 3)."""
    X = np.asarray(X, dtype=float)
    return X @ T[:3, :3].T + T[:3, 3]


def twist_adjoint(T_a_b: np.ndarray) -> np.ndarray:
    """6x6 adjoint mapping a twist (v, w) of a frame expressed in b to frame a's axes
    for the same moving point: v_a = R v_b + [t]x R w_b, w_a = R w_b."""
    R, t = T_a_b[:3, :3], T_a_b[:3, 3]
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[:3, 3:] = skew(t) @ R
    A[3:, 3:] = R
    return A


def relative_pose(T_w_current: np.ndarray, T_w_desired: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) with X_current = R X_desired + t, from two camera poses in a common frame."""
    T_c_d = invert_T(T_w_current) @ T_w_desired
    return T_c_d[:3, :3], T_c_d[:3, 3]


# --- projection --------------------------------------------------------------


def homogeneous(p: np.ndarray) -> np.ndarray:
    """(n, 2) -> (n, 3) with a trailing 1."""
    p = np.asarray(p, dtype=float)
    return np.hstack([p, np.ones((p.shape[0], 1))])


def project(X_cam: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pinhole projection of (n, 3) camera-frame points to (n, 2) pixels (no distortion)."""
    X_cam = np.asarray(X_cam, dtype=float)
    m = X_cam[:, :2] / X_cam[:, 2:3]
    return m @ K[:2, :2].T + K[:2, 2]


def normalise(p: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (n, 2) -> normalised homogeneous points m = K^-1 p, (n, 3)."""
    return homogeneous(p) @ np.linalg.inv(K).T


def intrinsics_matrix(fx: float, fy: float, cx: float, cy: float, skew_coeff: float = 0.0) -> np.ndarray:
    """K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]] (the paper's A, eq. 19)."""
    return np.array([[fx, skew_coeff, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
