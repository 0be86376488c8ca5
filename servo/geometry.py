"""Small geometry toolbox: rotations <-> theta-u, skew matrices, SE(3) helpers, UR poses, twists
between frames, projection. numpy only (the arm driver's real-time loop uses it).

Conventions (see README):
- ``T_a_b`` is the 4x4 pose of frame b in frame a: ``X_a = T_a_b @ X_b``.
- Current camera frame F, desired F*: ``X = R X* + t``.
- Pixels p, normalised points m = K^-1 p.
- A rotation vector theta u (UR's axis-angle ``rx, ry, rz``) has theta in [0, pi].
- A twist (v, w) of a frame: v the velocity of its origin, w the angular velocity.
"""

from __future__ import annotations

import math

import numpy as np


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
    """Rotation matrix R = exp([theta u]x) = I + sin(theta) [u]x + (1 - cos(theta)) [u]x^2 (Rodrigues)."""
    x, y, z = (float(c) for c in np.asarray(thetau, dtype=float).reshape(3))
    th = math.sqrt(x * x + y * y + z * z)
    if th < 1e-8:  # second order, exact to double precision: sin(th)/th = 1, (1 - cos(th))/th^2 = 1/2
        a, b = 1.0, 0.5
    else:
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / (th * th)
    # I + a [r]x + b [r]x^2, with [r]x^2 = r r^T - |r|^2 I
    return np.array([[1.0 - b * (y * y + z * z), b * x * y - a * z, b * x * z + a * y],
                     [b * x * y + a * z, 1.0 - b * (x * x + z * z), b * y * z - a * x],
                     [b * x * z - a * y, b * y * z + a * x, 1.0 - b * (x * x + y * y)]])


def thetau_from_rotation(R: np.ndarray) -> np.ndarray:
    """theta u with theta in [0, pi] such that R = exp([theta u]x) (a matrix that is not a rotation
    to 1e-9 is projected to SO(3) first).

    R = c I + s [u]x + (1 - c) u u^T with c = cos(theta), s = sin(theta): the antisymmetric part
    gives s u, theta = atan2(s, c) is accurate everywhere; near pi, where s u vanishes, the axis
    comes from the symmetric part (1 - c) u u^T, its sign from s u."""
    R = np.asarray(R, dtype=float)
    if R.shape != (3, 3):
        raise ValueError(f"thetau_from_rotation: needs a 3x3 matrix, got shape {R.shape}")
    if np.abs(R.T @ R - _I3).max() > 1e-9 or float(R[0] @ cross3(R[1], R[2])) < 0:  # not orthonormal, det < 0
        R = project_to_so3(R)
    c = (R[0, 0] + R[1, 1] + R[2, 2] - 1.0) / 2.0
    su = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2.0
    s = math.sqrt(float(su @ su))
    th = math.atan2(s, c)
    if th < 1e-6:
        return su  # theta u = s u to third order
    if th < 2.0:
        return su * (th / s)
    S = ((R + R.T) / 2.0 - c * _I3) / (1.0 - c)  # = u u^T
    k = int(np.argmax(np.diag(S)))
    u = S[:, k] / math.sqrt(S[k, k])
    if u @ su < 0:
        u = -u
    return u * th


_I3 = np.eye(3)
_I3.flags.writeable = False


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


def T_from_ur_pose(pose) -> np.ndarray:
    """UR pose (x, y, z, rx, ry, rz): position and rotation vector -> 4x4."""
    p = np.asarray(pose, dtype=float)
    if p.shape != (6,):
        raise ValueError(f"T_from_ur_pose: a UR pose has 6 numbers (x, y, z, rx, ry, rz), got shape {p.shape}")
    return T_from_thetau(p[:3], p[3:])


def ur_pose_from_T(T: np.ndarray) -> np.ndarray:
    """4x4 -> UR pose (x, y, z, rx, ry, rz), the rotation vector's angle in [0, pi]."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4):
        raise ValueError(f"ur_pose_from_T: needs a 4x4 transform, got shape {T.shape}")
    return np.concatenate([T[:3, 3], thetau_from_rotation(T[:3, :3])])


def camera_twist_to_base(twist_camera: np.ndarray, T_base_tcp: np.ndarray, T_tcp_camera: np.ndarray) -> np.ndarray:
    """TCP twist in base axes (what speedL takes) that moves a camera rigidly mounted at
    ``T_tcp_camera`` with the twist (v_c, w_c) given in camera axes.

    With R_bt, R_tc the rotations of T_base_tcp, T_tcp_camera and t_tc the camera origin in the
    TCP frame:

        w_b   = R_bt R_tc w_c                          (same rigid body, new axes)
        v_tcp = R_bt (R_tc v_c + t_tc x (R_tc w_c))    (v_tcp = v_cam + w x (p_tcp - p_cam))

    i.e. diag(R_bt, R_bt) Ad(T_tcp_camera) (v_c, w_c). With T_tcp_camera = I: a TCP twist in TCP
    axes rotated to base axes."""
    tw = np.asarray(twist_camera, dtype=float).reshape(6)
    R_bt = np.asarray(T_base_tcp, dtype=float)[:3, :3]
    T_tc = np.asarray(T_tcp_camera, dtype=float)
    R_tc, t_tc = T_tc[:3, :3], T_tc[:3, 3]
    w_t = R_tc @ tw[3:]
    v_t = R_tc @ tw[:3] + cross3(t_tc, w_t)
    return np.concatenate([R_bt @ v_t, R_bt @ w_t])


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
