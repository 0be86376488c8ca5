"""Random two-view point scenes for the estimation experiments of [MC00], section 5.

Each sample is an object (3D points in the desired camera frame F*), a displacement (R, t) with
X = R X* + t, and the pixel projections in both images. Scenarios follow the paper:

* ``planar``          -- 16 coplanar points in a 30 x 30 cm square; desired camera 50 cm in front of it;
                         current camera rotated up to 60 deg around a random axis and looking at the
                         object from 50 cm (the translation keeps the points in the field of view).
* ``final_position``  -- points in a 30 cm cube, R = I, t = 0 (the camera at its goal).
* ``pure_rotation``   -- points in a 30 cm cube, a 10 deg rotation around a random axis, t = 0.
* ``generic``         -- points in a 30 cm cube, a random rotation (up to 60 deg) and a current camera
                         looking at the object from 0.35-1.2 m (the object may be small in the image).

Only samples whose points are all in front of both cameras and inside both images are kept.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from servocell.servo.geometry import intrinsics_matrix, project, rotation_from_thetau

SCENARIOS = ("planar", "final_position", "pure_rotation", "generic")
# The camera of the experiments (the paper does not give one): a 768 x 576 CCIR camera with an
# 8.5 mm lens, f = 800 px (51 deg horizontal field of view), as on the robots of the time.
WIDTH, HEIGHT = 768, 576
K_DEFAULT = intrinsics_matrix(800.0, 800.0, 384.0, 288.0)


@dataclass
class TwoViewSample:
    X_star: np.ndarray  # (n, 3) points in F*
    R: np.ndarray
    t: np.ndarray
    p: np.ndarray  # (n, 2) noise-free pixels in the current image
    p_star: np.ndarray  # (n, 2) noise-free pixels in the desired image
    K: np.ndarray

    @property
    def X(self) -> np.ndarray:
        return self.X_star @ self.R.T + self.t


def _random_axis(rng) -> np.ndarray:
    a = rng.normal(size=3)
    return a / np.linalg.norm(a)


def _look_at_rotation(direction: np.ndarray, rng, roll_deg: float = 180.0) -> np.ndarray:
    """Rotation R_w_c of a camera whose optical axis (z) points along ``direction``, random roll."""
    z = direction / np.linalg.norm(direction)
    helper = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=1)
    return R @ rotation_from_thetau(np.array([0.0, 0.0, np.radians(rng.uniform(-roll_deg, roll_deg))]))


def _object(kind: str, n: int, rng, distance: float) -> np.ndarray:
    """Points in F*: a 30 cm square (z = distance) or a 30 cm cube centred at depth ``distance``."""
    X = rng.uniform(-0.15, 0.15, size=(n, 3))
    if kind == "planar":
        X[:, 2] = 0.0
    X[:, 2] += distance
    return X


def _displacement(kind: str, centre: np.ndarray, rng) -> tuple[np.ndarray, np.ndarray]:
    if kind == "final_position":
        return np.eye(3), np.zeros(3)
    if kind == "pure_rotation":
        return rotation_from_thetau(np.radians(10.0) * _random_axis(rng)), np.zeros(3)
    if kind == "planar":
        angle, dist = np.radians(rng.uniform(0.0, 60.0)), 0.5
    else:  # generic
        angle, dist = np.radians(rng.uniform(0.0, 60.0)), rng.uniform(0.35, 1.2)
    # current camera looks at the object centre from `dist`, its axis tilted by `angle` from F*'s axis
    R_star_cam = rotation_from_thetau(angle * _random_axis(rng))
    if kind == "generic":  # aim off-centre by up to 10 deg so that the object is not always centred
        R_star_cam = R_star_cam @ rotation_from_thetau(np.radians(rng.uniform(-10, 10, 3)))
    C = centre - dist * R_star_cam[:, 2]  # current optical centre in F*
    R = R_star_cam.T  # X = R (X* - C)
    return R, -R @ C


def random_sample(kind: str, n: int, rng: np.random.Generator, K: np.ndarray = K_DEFAULT,
                  width: int = WIDTH, height: int = HEIGHT, max_tries: int = 1000) -> TwoViewSample:
    """One random object + displacement of scenario ``kind`` with n points, all visible in both images."""
    if kind not in SCENARIOS:
        raise ValueError(f"unknown scenario {kind!r}; expected one of {', '.join(SCENARIOS)}")
    if n < 3:
        raise ValueError(f"need at least 3 points, got {n}")
    distance = 0.5 if kind == "planar" else 0.6
    for _ in range(max_tries):
        X_star = _object(kind, n, rng, distance)
        R, t = _displacement(kind, np.array([0.0, 0.0, distance]), rng)
        X = X_star @ R.T + t
        if np.any(X[:, 2] < 0.05) or np.any(X_star[:, 2] < 0.05):
            continue
        p, p_star = project(X, K), project(X_star, K)
        inside = all(np.all((q[:, 0] >= 0) & (q[:, 0] < width) & (q[:, 1] >= 0) & (q[:, 1] < height))
                     for q in (p, p_star))
        if inside:
            return TwoViewSample(X_star, R, t, p, p_star, K)
    raise RuntimeError(f"could not draw a visible {kind} sample with {n} points in {max_tries} tries")
