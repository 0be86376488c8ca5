"""Synthetic camera: renders a :class:`sim.scene.Scene` into 8-bit images, as a real camera would.

Rendering model (all in the camera frame, z forward, pixels with integer centres):

- Faces (opaque planar convex polygons) are clipped against the near plane and a frustum slightly
  larger than the image, sorted back to front (a plane-side test between overlapping faces, mean
  depth otherwise: painter's algorithm) and filled with analytic anti-aliasing: the coverage of a
  pixel is ``clip(0.5 + d, 0, 1)`` with d the signed distance (px) from the pixel centre to the
  nearest polygon edge, so an edge's 50 % grey level lies exactly on its projected line.
  (cv2.fillPoly with LINE_AA was measured to shift edges by ~0.7 px, so it is not used.)
- Marks (discs) are rendered as the true perspective image of the 3D disc: every pixel of a small
  patch is supersampled s x s times; each sample ray is intersected with the disc plane and kept if
  it falls inside the disc and no nearer face lies on the ray (occlusion by depth, per sample).
- The laser spot is an additive Gaussian (sigma, peak) at the pixel the World computed.
- Distortion (OpenCV radial-tangential): the ideal pinhole image is rendered on a canvas large
  enough to cover the distorted field of view and resampled with cv2.remap at the undistorted
  position of every output pixel (maps computed once).
- Effects, in this order: gain (exposure scale), Gaussian blur, Gaussian pixel noise (seeded numpy
  Generator), rounding to uint8 (saturating).

The class also implements :class:`drivers.interfaces.Camera` once bound to a World (``read``).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from servocell.drivers.interfaces import CameraIntrinsics, Frame
from servocell.sim.scene import Face, Mark, Scene, Texture


@dataclass(frozen=True)
class ImageEffects:
    """Per-scenario image degradations (all off by default)."""

    noise_sigma: float = 0.0  # grey levels, Gaussian, independent per pixel and frame
    blur_sigma: float = 0.0  # px, Gaussian point-spread of the optics
    gain: float = 1.0  # exposure x gain scale on the ideal intensities (saturates at 255)

    def __post_init__(self) -> None:
        for k in ("noise_sigma", "blur_sigma", "gain"):
            v = getattr(self, k)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"ImageEffects.{k} must be finite and >= 0, got {v}")


@dataclass(frozen=True)
class SpotSpec:
    """A laser spot to draw: ideal (undistorted) pixel, Gaussian sigma (px) and peak (grey levels)."""

    u: float
    v: float
    sigma: float = 1.5
    peak: float = 255.0


# --- geometry helpers ------------------------------------------------------------------------


def image_line(point: np.ndarray, direction: np.ndarray, K: np.ndarray) -> np.ndarray | None:
    """Image (a, b, c) of the 3D line point + s direction (camera frame), a^2 + b^2 = 1, pixels.

    The interpretation plane has normal h = P x u; its image line is l ~ K^-T h. None if the line
    passes through the optical centre (it images to a point)."""
    h = np.cross(np.asarray(point, float), np.asarray(direction, float))
    lvec = np.linalg.inv(K).T @ h
    n = np.hypot(lvec[0], lvec[1])
    if n < 1e-12 * max(1.0, np.linalg.norm(lvec)) or n == 0.0:
        return None
    return lvec / n


def disc_image_conic(centre: np.ndarray, normal: np.ndarray, radius: float, K: np.ndarray) -> np.ndarray:
    """3x3 conic C (p^T C p = 0, pixels) of the perspective image of a disc (camera frame)."""
    e1, e2 = _plane_axes(normal)
    H = K @ np.column_stack([e1, e2, centre])  # disc coordinates (x, y, 1) -> pixels
    Hi = np.linalg.inv(H)
    Q = np.diag([1.0, 1.0, -radius * radius])
    return Hi.T @ Q @ Hi


def conic_centre(C: np.ndarray) -> np.ndarray:
    """Centre of an ellipse given by its conic matrix: solves A c = -b for C = [[A, b], [b^T, f]]."""
    return np.linalg.solve(C[:2, :2], -C[:2, 2])


def _plane_axes(normal: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors (e1, e2) with (e1, e2, normal) orthonormal and right-handed."""
    n = np.asarray(normal, float)
    x, y, z = n
    if abs(x) < 0.9:  # a = n x e_x
        a = np.array([0.0, z, -y])
    else:  # a = n x e_y
        a = np.array([-z, 0.0, x])
    a /= np.sqrt(a @ a)
    b = np.array([y * a[2] - z * a[1], z * a[0] - x * a[2], x * a[1] - y * a[0]])  # n x a
    return a, b


def _clip_polygon(V: np.ndarray, planes: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman: keep the part of polygon V (n, 3) with planes @ [X, 1] >= 0."""
    S = V @ planes[:, :3].T + planes[:, 3]
    if S.min() >= 0:  # entirely inside: the common case
        return V
    for p in planes:
        if len(V) == 0:
            break
        s = V @ p[:3] + p[3]
        if s.min() >= 0:
            continue
        if np.all(s < 0):
            return V[:0]
        out = []
        n = len(V)
        for i in range(n):
            j = (i + 1) % n
            a, b, sa, sb = V[i], V[j], s[i], s[j]
            if sa >= 0:
                out.append(a)
            if (sa >= 0) != (sb >= 0):
                out.append(a + (b - a) * (sa / (sa - sb)))
        V = np.array(out)
    return V


@dataclass
class _FaceDraw:
    face: Face
    Vc: np.ndarray  # clipped vertices, camera frame
    P: np.ndarray  # projected clipped polygon (ideal pixels), counter-clockwise in the image
    n: np.ndarray  # plane normal, camera frame
    h: float  # plane offset n . X = h
    depth: float
    bbox: tuple[int, int, int, int]  # x0, y0, x1, y1 (exclusive), clipped to the canvas
    edges: np.ndarray  # (m, 3) inward edge lines of P (see _polygon_edges)
    zmin: float = 0.0  # nearest depth of the clipped polygon
    T_co: np.ndarray | None = None  # object -> camera transform of this frame
    grown: bool = False  # an edge pushed out by a seam (the fast path's painter's order sets it)


def _polygon_edges(P: np.ndarray) -> np.ndarray:
    """Inward unit normals and offsets (a, b, c) with a x + b y + c = signed distance (> 0 inside)
    for a counter-clockwise (in image axes, y down: signed area > 0) polygon."""
    Q = np.concatenate([P[1:], P[:1]])
    d = Q - P
    L = np.hypot(d[:, 0], d[:, 1])
    keep = L > 1e-9
    P, d, L = P[keep], d[keep], L[keep]
    # for positive shoelace area in (x, y) the interior is to the left of each edge: (-dy, dx)
    a, b = -d[:, 1] / L, d[:, 0] / L
    c = -(a * P[:, 0] + b * P[:, 1])
    return np.column_stack([a, b, c])


def _signed_area(P: np.ndarray) -> float:
    x, y = P[:, 0], P[:, 1]
    return 0.5 * float(x[:-1] @ y[1:] - x[1:] @ y[:-1] + x[-1] * y[0] - x[0] * y[-1])


CHARUCO_TEXELS = 128  # texels per ChArUco square: finer than the pixels (24 gave blocky edges whose
# corner-detection errors biased the calibrated principal point by 3 px)


def charuco_board(t: Texture):
    """The OpenCV ChArUco board a ``charuco`` texture shows (square side t.cell, metres)."""
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, t.dictionary))
    return cv2.aruco.CharucoBoard(tuple(t.squares), t.cell, t.cell * t.marker_ratio, dictionary)


def charuco_raster(t: Texture, width_m: float, height_m: float, face: str) -> tuple[np.ndarray, float]:
    """Raster (values in [-1, 1], one texel of margin) of a ChArUco board covering a face of
    width_m x height_m along its plane axes (e1, e2). Rows run along e2 and (e1, e2, normal) is
    right-handed, so the board image is flipped vertically to be seen unmirrored from the front."""
    sx, sy = t.squares
    if abs(width_m - sx * t.cell) > 1e-6 or abs(height_m - sy * t.cell) > 1e-6:
        raise ValueError(f"face {face}: a {sx}x{sy} ChArUco of {t.cell} m squares needs a "
                         f"{sx * t.cell:.4f} x {sy * t.cell:.4f} m rectangle, got {width_m:.4f} x {height_m:.4f}")
    r = t.cell / CHARUCO_TEXELS
    img = charuco_board(t).generateImage((sx * CHARUCO_TEXELS, sy * CHARUCO_TEXELS))
    tex = np.ones((img.shape[0] + 2, img.shape[1] + 2), np.float32)
    tex[1:-1, 1:-1] = img[::-1].astype(np.float32) / 127.5 - 1.0
    return tex, r


class _TextureCache:
    """Per-face texture rasters (values in [-1, 1]) over the face's extent in its plane axes."""

    def __init__(self) -> None:
        self._grids: dict[int, np.ndarray] = {}
        self._rasters: dict[int, tuple] = {}

    def grid(self, t: Texture) -> np.ndarray:
        if t.seed not in self._grids:
            rng = np.random.default_rng(t.seed)
            self._grids[t.seed] = rng.uniform(-1.0, 1.0, (64, 64)).astype(np.float32)
        return self._grids[t.seed]

    def raster(self, f: Face) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
        """(raster, origin, e1, e2, texel size): texel (i, j) is at origin + r (i e1 + j e2)."""
        key = id(f)
        if key not in self._rasters:
            t = f.texture
            e1, e2 = _plane_axes(f.normal)
            V = f.vertices - f.vertices[0]
            a, b = V @ e1, V @ e2
            ext = max(a.max() - a.min(), b.max() - b.min())
            r = max(t.cell / 4.0, ext / 2048.0)  # 4 texels per cell, at most 2048 texels a side
            na = int(np.ceil((a.max() - a.min()) / r)) + 2
            nb = int(np.ceil((b.max() - b.min()) / r)) + 2
            A = (a.min() + r * (np.arange(na) - 0.5)) / t.cell  # in cells
            B = (b.min() + r * (np.arange(nb) - 0.5)) / t.cell
            if t.kind == "charuco":
                tex, r = charuco_raster(t, a.max() - a.min(), b.max() - b.min(), f.name)
            elif t.kind == "checker":
                tex = (((np.floor(A)[None, :] + np.floor(B)[:, None]) % 2) * 2 - 1).astype(np.float32)
            else:
                u = np.broadcast_to(np.mod(A, 64)[None, :], (nb, na)).astype(np.float32)
                v = np.broadcast_to(np.mod(B, 64)[:, None], (nb, na)).astype(np.float32)
                tex = cv2.remap(self.grid(t), u, v, cv2.INTER_LINEAR, borderMode=cv2.BORDER_WRAP)
            o = f.vertices[0] + (a.min() - 0.5 * r) * e1 + (b.min() - 0.5 * r) * e2
            self._rasters[key] = (tex, o, e1, e2, r)
        return self._rasters[key]


# --- the camera ------------------------------------------------------------------------------


RENDERERS = ("fast", "reference")


class SyntheticCamera:
    """Pinhole (+ optional distortion) renderer with image effects, and a drivers Camera.

    ``render(scene, T_camera_object, spot)`` returns the uint8 image (mono8 or bgr8). Bound to a
    :class:`sim.world.World` (done by the World), ``read()`` returns :class:`Frame` objects stamped
    with the world's simulated clock, one per frame period (``fps``).
    """

    def __init__(self, intrinsics: CameraIntrinsics, fps: float = 60.0, effects: ImageEffects | None = None,
                 encoding: str = "mono8", name: str = "sim_camera", seed: int = 0, supersample: int = 4,
                 near: float = 0.01, auto_advance: bool = True, timestamps: str = "sim",
                 renderer: str = "fast") -> None:
        if encoding not in ("mono8", "bgr8"):
            raise ValueError(f"SyntheticCamera: encoding must be mono8 or bgr8, got {encoding!r}")
        if not (np.isfinite(fps) and fps > 0):
            raise ValueError(f"SyntheticCamera: fps must be > 0, got {fps}")
        if timestamps not in ("sim", "monotonic"):
            raise ValueError(f"SyntheticCamera: timestamps must be 'sim' or 'monotonic', got {timestamps!r}")
        if renderer not in RENDERERS:
            raise ValueError(f"SyntheticCamera: renderer must be one of {', '.join(RENDERERS)}, "
                             f"got {renderer!r}")
        if not (1 <= int(supersample) <= 16):
            raise ValueError(f"SyntheticCamera: supersample must be in 1..16, got {supersample}")
        self._intr = intrinsics
        self.name = name
        self.fps = float(fps)
        self.effects = effects or ImageEffects()
        self.encoding = encoding
        self.supersample = int(supersample)
        self.renderer = renderer  # "fast" (untextured scenes; the same image) or "reference"
        self.near = float(near)
        self.auto_advance = auto_advance
        self.timestamps = timestamps  # "sim": the world's clock (SimArm.time_ns); "monotonic": host clock
        self.rng = np.random.default_rng(seed)
        self.frame_id = -1
        self._running = False
        self._world = None
        self._last_capture_ns: int | None = None
        self._tex = _TextureCache()
        self._setup_canvas()

    # --- drivers.interfaces.Camera --------------------------------------------------------

    @property
    def intrinsics(self) -> CameraIntrinsics:
        return self._intr

    @property
    def period_ns(self) -> int:
        return int(round(1e9 / self.fps))

    def start(self) -> None:
        self._running = True

    def stop(self) -> None:
        self._running = False

    def close(self) -> None:
        self._running = False

    def bind(self, world) -> None:
        """Attach the world whose view ``read`` captures (World does this)."""
        self._world = world

    def read(self, timeout_s: float = 1.0) -> Frame | None:
        """The next frame of the bound world, never a stale one.

        A frame is due one period (of the world's clock) after the previous capture. Frames are
        stamped with the world's clock, or ``time.monotonic_ns()`` if ``timestamps="monotonic"``
        (frame pacing still follows the world's clock). If the world's clock has not reached
        it: with ``auto_advance`` the world is stepped to the due time (a closed loop then runs at
        the camera's rate in simulated time), otherwise None is returned."""
        if not self._running or self._world is None:
            return None
        w = self._world
        if self._last_capture_ns is not None:
            due = self._last_capture_ns + self.period_ns
            if w.time_ns < due:
                if not self.auto_advance:
                    return None
                w.advance_to(due)
        return w.render()

    def capture(self, image: np.ndarray, timestamp_ns: int) -> Frame:
        """Wrap a rendered image into a Frame with the next frame counter (used by World)."""
        self.frame_id += 1
        self._last_capture_ns = self._world.time_ns if self._world is not None else int(timestamp_ns)
        return Frame(image, int(timestamp_ns), self.frame_id, self.name, self.encoding)

    # --- projection (what the ground truth uses) -------------------------------------------

    @property
    def K(self) -> np.ndarray:
        return self._intr.K

    def project(self, X_cam: np.ndarray) -> np.ndarray:
        """(n, 3) camera-frame points -> (n, 2) pixels, with the camera's distortion."""
        X = np.asarray(X_cam, float).reshape(-1, 3)
        m = X[:, :2] / X[:, 2:3]
        return self.distort_normalised(m)

    def distort_normalised(self, m: np.ndarray) -> np.ndarray:
        """(n, 2) normalised undistorted coordinates -> (n, 2) pixels (OpenCV model)."""
        m = np.asarray(m, float).reshape(-1, 2)
        if not self._intr.has_distortion:
            return m @ self.K[:2, :2].T + self.K[:2, 2]
        pts = np.column_stack([m, np.ones(len(m))]).reshape(-1, 1, 3)
        p, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), self.K, np.array(self._intr.distortion, float))
        return p.reshape(-1, 2)

    # --- rendering ---------------------------------------------------------------------------

    def _setup_canvas(self) -> None:
        """Ideal canvas: the image itself, or (with distortion) a larger pinhole canvas covering
        the undistorted positions of every output pixel, plus the remap tables."""
        it = self._intr
        self._maps = None
        self._ox = self._oy = 0
        W, H = it.width, it.height
        if it.has_distortion:
            u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
            pts = np.column_stack([u.ravel(), v.ravel()]).reshape(-1, 1, 2)
            crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-6)
            dist = np.array(it.distortion, float)
            try:  # OpenCV >= 5: criteria is an argument of undistortPoints
                und = cv2.undistortPoints(pts, it.K, dist, R=None, P=it.K, criteria=crit)
            except (TypeError, cv2.error):  # OpenCV 4.x python binding
                und = cv2.undistortPointsIter(pts, it.K, dist, None, it.K, crit)
            und = und.reshape(H, W, 2)
            ox = int(np.floor(min(0.0, und[..., 0].min()))) - 2
            oy = int(np.floor(min(0.0, und[..., 1].min()))) - 2
            W2 = int(np.ceil(max(W - 1.0, und[..., 0].max()))) + 3 - ox
            H2 = int(np.ceil(max(H - 1.0, und[..., 1].max()))) + 3 - oy
            self._ox, self._oy = ox, oy
            mx = (und[..., 0] - ox).astype(np.float32)
            my = (und[..., 1] - oy).astype(np.float32)
            self._maps = cv2.convertMaps(mx, my, cv2.CV_16SC2)
            W, H = W2, H2
        self._cw, self._ch = W, H
        self._band_mask = np.zeros((H, W), np.uint8)  # the fast path's face bands (zero between faces)
        self._canvas_box = np.array([W, H, W, H], float)
        # canvas intrinsics: principal point shifted by the canvas origin
        self._Kc = self.K.copy()
        self._Kc[0, 2] -= self._ox
        self._Kc[1, 2] -= self._oy
        self._Kci = np.linalg.inv(self._Kc)
        fx, fy, cx, cy = self._Kc[0, 0], self._Kc[1, 1], self._Kc[0, 2], self._Kc[1, 2]
        m = 8.0  # frustum margin (px) so that anti-aliased borders are right at the image edge
        xl, xr = (-m - cx) / fx, (W - 1 + m - cx) / fx
        yt, yb = (-m - cy) / fy, (H - 1 + m - cy) / fy
        self._frustum_rays = np.array([[xl, yt, 1.0], [xr, yt, 1.0], [xr, yb, 1.0], [xl, yb, 1.0]])
        # planes a . X + d >= 0 (camera frame)
        self._planes = np.array([
            [0, 0, 1, -self.near],
            [1, 0, -xl, 0], [-1, 0, xr, 0],
            [0, 1, -yt, 0], [0, -1, yb, 0],
        ], float)

    def _project_canvas(self, X: np.ndarray) -> np.ndarray:
        m = X[:, :2] / X[:, 2:3]
        return m @ self._Kc[:2, :2].T + self._Kc[:2, 2]

    def _prepare_faces(self, scene: Scene, T_co: np.ndarray) -> list[_FaceDraw]:
        R, t = T_co[:3, :3], T_co[:3, 3]
        draws = []
        for f in scene.faces:
            Vc = f.vertices @ R.T + t
            n = R @ f.normal
            h = float(n @ Vc[0])
            if not f.two_sided and h >= 0:  # camera behind a one-sided face: culled
                continue
            Vk = _clip_polygon(Vc, self._planes)
            if len(Vk) < 3:
                continue
            P = self._project_canvas(Vk)
            area = _signed_area(P)
            if abs(area) < 1e-6:
                continue
            if area < 0:
                P = P[::-1]
                Vk = Vk[::-1]
            (px0, py0), (px1, py1) = P.min(axis=0), P.max(axis=0)
            x0 = max(int(np.floor(px0)) - 1, 0)
            y0 = max(int(np.floor(py0)) - 1, 0)
            x1 = min(int(np.ceil(px1)) + 2, self._cw)
            y1 = min(int(np.ceil(py1)) + 2, self._ch)
            if x1 <= x0 or y1 <= y0:
                continue
            draws.append(_FaceDraw(f, Vk, P, n, h, float(Vk[:, 2].mean()), (x0, y0, x1, y1), _polygon_edges(P),
                                   float(Vk[:, 2].min()), T_co))
        return _painter_order(draws)

    def _face_values(self, d: _FaceDraw, xs: np.ndarray, ys: np.ndarray) -> np.ndarray | float:
        """The face's grey, or (textured) its texture warped into the bbox: the texture is a raster
        in the face's plane axes (object frame, so it sticks to the face), and texel -> pixel is
        the homography Kc [R e1 r, R e2 r, R o + t] of the plane."""
        f = d.face
        if f.texture is None:
            return f.grey
        tex, o, e1, e2, r = self._tex.raster(f)
        R, t = d.T_co[:3, :3], d.T_co[:3, 3]
        H = self._Kc @ np.column_stack([R @ e1 * r, R @ e2 * r, R @ o + t])
        x0, y0 = int(xs[0]), int(ys[0])
        H = np.array([[1.0, 0, -x0], [0, 1.0, -y0], [0, 0, 1.0]]) @ H
        vals = cv2.warpPerspective(tex, H, (len(xs), len(ys)), flags=cv2.INTER_LINEAR,
                                   borderMode=cv2.BORDER_REPLICATE)
        return np.clip(np.float32(f.grey) + np.float32(f.texture.amplitude) * vals, 0, 255)

    _BLOCK = 8  # px, tiles of the face filler

    def _draw_face(self, canvas: np.ndarray, d: _FaceDraw) -> None:
        """Blend the face over the canvas with coverage clip(0.5 + min_k d_k, 0, 1), d_k the signed
        distance of the pixel centre to edge k. Large plain faces go by 8x8 tiles: the distance
        is 1-Lipschitz, so a tile whose centre is farther than its half-diagonal from the boundary
        is filled (or skipped) whole, and only the tiles along the edges are computed per pixel."""
        x0, y0, x1, y1 = d.bbox
        E = d.edges
        if len(E) < 3:
            return
        corners = np.array([[x0, y0], [x1 - 1, y0], [x0, y1 - 1], [x1 - 1, y1 - 1]], float)
        full = bool(np.all(corners @ E[:, :2].T + E[:, 2] >= 0.5))
        Bk = self._BLOCK
        if d.face.texture is None and not full and (x1 - x0) * (y1 - y0) > 16 * Bk * Bk:
            self._draw_face_tiled(canvas, d)
            return
        xs = np.arange(x0, x1, dtype=np.float32)
        ys = np.arange(y0, y1, dtype=np.float32)
        val = self._face_values(d, xs, ys)
        if full:  # bbox fully inside: plain fill
            canvas[y0:y1, x0:x1] = val
            return
        dmin = None
        for a, b, c in E.astype(np.float32):
            dist = (a * xs)[None, :] + (b * ys + c)[:, None]
            dmin = dist if dmin is None else np.minimum(dmin, dist, out=dmin)
        cov = np.clip(dmin + 0.5, 0.0, 1.0, out=dmin)
        patch = canvas[y0:y1, x0:x1]
        patch += (val - patch) * cov

    def _draw_face_tiled(self, canvas: np.ndarray, d: _FaceDraw) -> None:
        Bk = self._BLOCK
        x0, y0, x1, y1 = d.bbox
        bx0, by0 = x0 // Bk * Bk, y0 // Bk * Bk
        bx1 = min(-(-x1 // Bk) * Bk, canvas.shape[1])  # the canvas is padded to whole tiles
        by1 = min(-(-y1 // Bk) * Bk, canvas.shape[0])
        nbx, nby = (bx1 - bx0) // Bk, (by1 - by0) // Bk
        E = d.edges
        cx = bx0 + Bk * np.arange(nbx) + (Bk - 1) / 2.0
        cy = by0 + Bk * np.arange(nby) + (Bk - 1) / 2.0
        dc = np.min(E[:, 0, None, None] * cx[None, None, :] + (E[:, 1, None] * cy[None, :] + E[:, 2, None])[:, :, None],
                    axis=0)  # (nby, nbx) distance at tile centres
        half = (Bk - 1) / 2.0 * np.sqrt(2.0)
        inner = dc - half >= 0.5
        edge = (dc + half > -0.5) & ~inner
        tiles = canvas[by0:by1, bx0:bx1].reshape(nby, Bk, nbx, Bk).transpose(0, 2, 1, 3)  # a view
        grey = np.float32(d.face.grey)
        tiles[inner] = grey
        ty, tx = np.nonzero(edge)
        if len(ty) == 0:
            return
        px = (bx0 + Bk * tx[:, None] + np.arange(Bk)[None, :]).astype(np.float32)  # (m, Bk)
        py = (by0 + Bk * ty[:, None] + np.arange(Bk)[None, :]).astype(np.float32)
        dmin = None
        for a, b, c in E.astype(np.float32):
            dist = (a * px)[:, None, :] + (b * py + c)[:, :, None]  # (m, Bk, Bk)
            dmin = dist if dmin is None else np.minimum(dmin, dist, out=dmin)
        cov = np.clip(dmin + 0.5, 0.0, 1.0, out=dmin)
        blk = tiles[ty, tx]
        blk += (grey - blk) * cov
        tiles[ty, tx] = blk

    def _draw_marks(self, canvas: np.ndarray, marks: list[Mark], R: np.ndarray, t: np.ndarray,
                    faces: list[_FaceDraw]) -> None:
        """Marks: s x s sample rays per pixel of each mark's bounding box, kept if they meet the
        disc and no nearer face covers them; the kept fraction is the pixel's coverage.

        With m = K^-1 p = (mx, my, 1) the sample ray, the disc plane n . X = n . C is met at
        X = z m, z = (n . C) / (n . m), and in the disc's axes (e1, e2) the hit is
        u_i = ((n . C)(e_i . m) - (C . e_i)(n . m)) / (n . m): numerator and denominator are
        affine in the pixel (x, y), so on the supersampled grid each is one broadcast sum and the
        test |u| <= r becomes A1^2 + A2^2 <= r^2 D^2 (float32, no division). All marks are done
        together on patches of a common size (the largest bounding box)."""
        if not marks:
            return
        C = np.array([m.centre for m in marks]) @ R.T + t
        N = np.array([m.normal for m in marks]) @ R.T
        rad = np.array([m.radius for m in marks])
        hC = np.einsum("ij,ij->i", N, C)
        ok = hC < 0  # front side towards the camera
        if not np.any(ok):
            return
        idx = np.flatnonzero(ok)
        C, N, rad, hC = C[idx], N[idx], rad[idx], hC[idx]
        ax = [_plane_axes(n) for n in N]
        e1 = np.array([a for a, _ in ax])
        e2 = np.array([b for _, b in ax])
        th = np.linspace(0, 2 * np.pi, 24, endpoint=False)
        B = C[:, None, :] + rad[:, None, None] * (np.cos(th)[None, :, None] * e1[:, None, :]
                                                   + np.sin(th)[None, :, None] * e2[:, None, :])
        ahead = np.all(B[..., 2] > self.near, axis=1)
        Bz = np.where(ahead[:, None], B[..., 2], 1.0)
        Pb = B[..., :2] / Bz[..., None] * np.diag(self._Kc)[:2] + self._Kc[:2, 2]
        x0 = np.floor(Pb[..., 0].min(axis=1)).astype(int) - 1
        y0 = np.floor(Pb[..., 1].min(axis=1)).astype(int) - 1
        x1 = np.ceil(Pb[..., 0].max(axis=1)).astype(int) + 2
        y1 = np.ceil(Pb[..., 1].max(axis=1)).astype(int) + 2
        keep = ahead & (x1 > 0) & (y1 > 0) & (x0 < self._cw) & (y0 < self._ch)
        if not np.any(keep):
            return
        k = np.flatnonzero(keep)
        W, H = int((x1 - x0)[k].max()), int((y1 - y0)[k].max())
        if len(k) > 1 and W * H * len(k) > 4 * int(((x1 - x0) * (y1 - y0))[k].sum()):
            groups = [[i] for i in k]  # very different sizes: one patch each
        else:
            groups = [list(k)]
        s = self.supersample
        o = (np.arange(s) + 0.5) / s - 0.5
        Ki = self._Kci
        for g in groups:
            g = np.array(g)
            W, H = int((x1 - x0)[g].max()), int((y1 - y0)[g].max())
            xs = (x0[g, None] + (np.arange(W)[:, None] + o[None, :]).ravel()[None, :]).astype(np.float32)  # (n, W s)
            ys = (y0[g, None] + (np.arange(H)[:, None] + o[None, :]).ravel()[None, :]).astype(np.float32)  # (n, H s)

            def affine(v: np.ndarray) -> np.ndarray:
                """v_i . K^-1 (x, y, 1) on each mark's sample grid, (n, H s, W s) float32."""
                c = (v @ Ki).astype(np.float32)  # (n, 3)
                return (c[:, 0, None, None] * xs[:, None, :]) + (c[:, 1, None] * ys + c[:, 2, None])[:, :, None]

            D = affine(N[g])
            A1 = affine(hC[g, None] * e1[g] - np.einsum("ij,ij->i", C[g], e1[g])[:, None] * N[g])
            A2 = affine(hC[g, None] * e2[g] - np.einsum("ij,ij->i", C[g], e2[g])[:, None] * N[g])
            A1 *= A1  # in place: A1^2 + A2^2 <= r^2 D^2
            A2 *= A2
            A1 += A2
            D2 = D * D
            D2 *= (rad[g] ** 2).astype(np.float32)[:, None, None]
            inside = A1 <= D2
            inside &= D < 0  # z = hC / D > 0
            for j, i in enumerate(g):
                self._occlude_mark(inside[j], marks[idx[i]], B[i], float(hC[i]), D[j], xs[j], ys[j],
                                   (x0[i], y0[i], x1[i], y1[i]), faces)
            # coverage = number of kept samples per pixel / s^2 (two uint8 sums: fast and exact)
            cnt = inside.view(np.uint8).reshape(len(g), H, s, W * s).sum(axis=2, dtype=np.uint8)
            cnt = cnt.reshape(len(g), H, W, s).sum(axis=3, dtype=np.uint16)
            cov = cnt.astype(np.float32) * np.float32(1.0 / (s * s))
            for j, i in enumerate(g):
                cx0, cy0 = max(x0[i], 0), max(y0[i], 0)
                cx1, cy1 = min(x0[i] + W, self._cw), min(y0[i] + H, self._ch)
                c = cov[j, cy0 - y0[i]:cy1 - y0[i], cx0 - x0[i]:cx1 - x0[i]]
                patch = canvas[cy0:cy1, cx0:cx1]
                patch += (np.float32(marks[idx[i]].grey) - patch) * c

    def _occlude_mark(self, inside: np.ndarray, mk: Mark, B: np.ndarray, hC: float, D: np.ndarray,
                      xs: np.ndarray, ys: np.ndarray, bbox: tuple, faces: list[_FaceDraw]) -> None:
        """Clear the samples of one mark that a nearer face (not the one it is printed on) covers."""
        x0, y0, x1, y1 = bbox
        zmax = float(B[:, 2].max())
        Ki = self._Kci
        for d in faces:
            if d.zmin >= zmax or d.face.is_background or d.face.name == mk.face:
                continue
            fx0, fy0, fx1, fy1 = d.bbox
            if fx1 <= x0 or fx0 >= x1 or fy1 <= y0 or fy0 >= y1:
                continue
            # the whole disc on the camera's side of the face's plane: the face cannot hide it
            if np.all((B @ d.n - d.h) * np.sign(-d.h) >= -1e-9):
                continue
            cover = np.ones(inside.shape, bool)
            for ea, eb, ec in d.edges:
                cover &= ((ea * xs)[None, :] + (eb * ys + ec)[:, None]) > 0
            cx, cy, c0 = (d.n @ Ki).astype(np.float32)
            Df = (cx * xs)[None, :] + (cy * ys + c0)[:, None]
            inside &= ~(cover & _nearer(np.float32(d.h), Df, np.float32(hC), D))

    @staticmethod
    def _draw_spot(canvas: np.ndarray, u: float, v: float, sigma: float, peak: float) -> None:
        """Add peak * exp(-|p - (u, v)|^2 / (2 sigma^2)) around (u, v) (canvas pixels)."""
        r = int(np.ceil(4 * sigma)) + 1
        x0, x1 = max(int(u) - r, 0), min(int(u) + r + 1, canvas.shape[1])
        y0, y1 = max(int(v) - r, 0), min(int(v) + r + 1, canvas.shape[0])
        if x1 <= x0 or y1 <= y0:
            return
        gx = np.exp(-0.5 * ((np.arange(x0, x1) - u) / sigma) ** 2)
        gy = np.exp(-0.5 * ((np.arange(y0, y1) - v) / sigma) ** 2)
        canvas[y0:y1, x0:x1] += (peak * np.outer(gy, gx)).astype(np.float32)

    # --- the fast path (renderer="fast"): the same image, fewer and cheaper operations ---------------
    #
    # Faces: the same coverage clip(0.5 + min_k d_k, 0, 1), computed only on a band of pixels around
    # the polygon's outline (an OpenCV thick polyline on a mask); the pixels inside the band are
    # set by cv2.fillConvexPoly. Every pixel whose coverage is neither 0 nor 1 lies within the band
    # (its half-width bounds how far the 1 px seam dilation and the mitred corners reach), so the
    # image equals the per-pixel formula's. Face geometry, painter's order and seams as the
    # reference, in arrays. Marks: the same samples; the occlusion test only for the (mark, face)
    # pairs it can concern, the coverage blended in one scatter when no two marks' boxes overlap.

    def _covers_frustum(self, Vc: np.ndarray, n: np.ndarray, h: float) -> bool:
        """True if the convex face (camera-frame vertices Vc, counter-clockwise about its normal n,
        plane n . X = h) meets the four edge rays of the frustum ahead of the near plane: its part
        in the frustum is then the whole cross-section, i.e. it covers the canvas and its margin."""
        r = self._frustum_rays
        nr = r @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            z = h / nr
        if not np.all(z > self.near):
            return False
        X = r * z[:, None]
        e = np.concatenate([Vc[1:], Vc[:1]]) - Vc  # (k, 3) edges; inside: (n x e_i) . (X - v_i) >= 0
        m = np.column_stack([n[1] * e[:, 2] - n[2] * e[:, 1], n[2] * e[:, 0] - n[0] * e[:, 2],
                             n[0] * e[:, 1] - n[1] * e[:, 0]])
        return bool(np.all(X @ m.T > (m * Vc).sum(axis=1)))

    def _prepare_faces_fast(self, scene: Scene, T_co: np.ndarray) -> tuple[list[_FaceDraw], float | None]:
        """:meth:`_prepare_faces` for all faces at once (the faces the frustum clips one by one), and
        the grey of a background face that covers the whole canvas (drawn as a fill, not listed)."""
        faces = scene.faces
        if not faces:
            return [], None
        R, t = T_co[:3, :3], T_co[:3, 3]
        counts = [len(f.vertices) for f in faces]
        k = max(counts)
        if min(counts) == k:
            V = np.concatenate([f.vertices for f in faces]).reshape(len(faces), k, 3) @ R.T + t
        else:  # padded with the last vertex (a zero-length edge, dropped as _polygon_edges does)
            V = np.stack([np.concatenate([f.vertices, np.repeat(f.vertices[-1:], k - len(f.vertices), 0)])
                          for f in faces]) @ R.T + t
        N = np.array([f.normal for f in faces]) @ R.T
        h = (N * V[:, 0]).sum(axis=1)
        nxt = np.r_[1:k, 0]
        S = V.reshape(-1, 3) @ self._planes[:, :3].T + self._planes[:, 3]
        inside = (S.reshape(len(faces), -1).min(axis=1) >= 0).tolist()
        visible = [f.two_sided or hi < 0 for f, hi in zip(faces, h.tolist())]
        with np.errstate(divide="ignore", invalid="ignore"):
            P = self._project_canvas(V.reshape(-1, 3)).reshape(len(faces), k, 2)
        Pn = P[:, nxt]
        area = 0.5 * (P[..., 0] * Pn[..., 1] - Pn[..., 0] * P[..., 1]).sum(axis=1)
        flip = area < 0
        P = np.where(flip[:, None, None], P[:, ::-1], P)
        Vr = np.where(flip[:, None, None], V[:, ::-1], V)
        lo, hi = P.min(axis=1), P.max(axis=1)
        with np.errstate(invalid="ignore"):  # (faces behind the camera: not inside, not used)
            box = np.concatenate([np.floor(lo) - 1, np.ceil(hi) + 2], axis=1)  # x0, y0, x1, y1
            box = np.maximum(np.minimum(box, self._canvas_box), 0).astype(int).tolist()
        d = P[:, nxt] - P
        L = np.hypot(d[..., 0], d[..., 1])
        with np.errstate(divide="ignore", invalid="ignore"):
            a, b = -d[..., 1] / L, d[..., 0] / L
            c = -(a * P[..., 0] + b * P[..., 1])
        edges = np.stack([a, b, c], axis=2)
        good = (L > 1e-9).tolist()
        area = np.abs(area).tolist()
        zall = Vr[..., 2]
        zm, zmin = zall.mean(axis=1).tolist(), zall.min(axis=1).tolist()
        draws = []
        fill = None
        bgs = [i for i, f in enumerate(faces) if f.is_background and visible[i]]
        if len(bgs) == 1 and not inside[bgs[0]] and self._covers_frustum(
                faces[bgs[0]].vertices @ R.T + t, N[bgs[0]], float(h[bgs[0]])):
            fill = float(faces[bgs[0]].grey)
        for i, f in enumerate(faces):
            if not visible[i] or (fill is not None and i == bgs[0]):
                continue
            if not inside[i]:  # clipped by the frustum: the reference's way
                Vk = _clip_polygon(V[i, :counts[i]], self._planes)
                if len(Vk) < 3:
                    continue
                Pk = self._project_canvas(Vk)
                ar = _signed_area(Pk)
                if abs(ar) < 1e-6:
                    continue
                if ar < 0:
                    Pk, Vk = Pk[::-1], Vk[::-1]
                (px0, py0), (px1, py1) = Pk.min(axis=0), Pk.max(axis=0)
                bb = (max(int(np.floor(px0)) - 1, 0), max(int(np.floor(py0)) - 1, 0),
                      min(int(np.ceil(px1)) + 2, self._cw), min(int(np.ceil(py1)) + 2, self._ch))
                if bb[2] <= bb[0] or bb[3] <= bb[1]:
                    continue
                draws.append(_FaceDraw(f, Vk, Pk, N[i], float(h[i]), float(Vk[:, 2].mean()), bb,
                                       _polygon_edges(Pk), float(Vk[:, 2].min()), T_co))
                continue
            if area[i] < 1e-6:
                continue
            bb = box[i]
            if bb[2] <= bb[0] or bb[3] <= bb[1]:
                continue
            n_i = counts[i]
            if n_i < k:  # padded: its own vertices (the reversed ones start with the padding)
                Vk = Vr[i, k - n_i:] if flip[i] else Vr[i, :n_i]
                Pk = P[i][k - n_i:] if flip[i] else P[i, :n_i]
                zmean_i = float(Vk[:, 2].mean())
            else:
                Vk, Pk, zmean_i = Vr[i], P[i], zm[i]
            E = edges[i] if all(good[i]) else edges[i][np.array(good[i])]
            draws.append(_FaceDraw(f, Vk, Pk, N[i], float(h[i]), zmean_i, tuple(bb), E,
                                   zmin[i] if n_i == k else float(Vk[:, 2].min()), T_co))
        return _painter_order_fast(draws), fill

    def _draw_face_fast(self, canvas: np.ndarray, d: _FaceDraw) -> None:
        """:meth:`_draw_face` for an untextured face, the same pixels (``canvas`` contiguous)."""
        x0, y0, x1, y1 = d.bbox
        E = d.edges
        if len(E) < 3:
            return
        grey = np.float32(d.face.grey)
        corners = np.array([[x0, y0], [x1 - 1, y0], [x0, y1 - 1], [x1 - 1, y1 - 1]], float)
        if np.all(corners @ E[:, :2].T + E[:, 2] >= 0.5):  # the box inside the face: plain fill
            canvas[y0:y1, x0:x1] = grey
            return
        Bk = self._BLOCK
        if (x1 - x0) * (y1 - y0) > 16 * Bk * Bk:  # the reference's tiles reach the whole tiles' box
            x0, y0 = x0 // Bk * Bk, y0 // Bk * Bk
            x1, y1 = min(-(-x1 // Bk) * Bk, self._cw), min(-(-y1 // Bk) * Bk, self._ch)
        E32 = E.astype(np.float32)
        # the coverage is in (0, 1) only within 0.5 px of the edge lines, which are the polygon's
        # or 1 px out (a seam's); outside the polygon that is at most 0.5 (1.5 with a seam) /
        # sin(theta / 2) px from it (theta its sharpest interior angle). The band: that, plus 1 px for
        # the rasterisers' rounding (fillConvexPoly may fill or miss a pixel within 1 px of the outline).
        n = E[:, :2]
        n2 = np.concatenate([n[1:], n[:1]])
        cos_turn = n[:, 0] * n2[:, 0] + n[:, 1] * n2[:, 1]
        s_half = float(np.sqrt(max(0.0, (1.0 + cos_turn.min()) / 2.0)))
        half = (1.5 if d.grown else 0.5) / max(s_half, 1e-3) + 1.0
        if s_half < 0.5 or (x1 - x0) * (y1 - y0) < 2 * ((x1 - x0) + (y1 - y0)) * (2 * np.ceil(half) + 1):
            # thin or small: every pixel of the box, as the reference's per-pixel path
            xs = np.arange(x0, x1, dtype=np.float32)
            ys = np.arange(y0, y1, dtype=np.float32)
            dist = (E32[:, 0, None, None] * xs[None, None, :]
                    + (E32[:, 1, None] * ys[None, :] + E32[:, 2, None])[:, :, None])
            cov = np.clip(dist.min(axis=0) + np.float32(0.5), 0.0, 1.0)
            patch = canvas[y0:y1, x0:x1]
            patch += (grey - patch) * cov
            return
        patch = canvas[y0:y1, x0:x1]
        mask = self._band_mask[:y1 - y0, :x1 - x0]
        pts = np.round((d.P - (x0, y0)) * 16.0).astype(np.int32)  # 4 bits of sub-pixel position
        cv2.polylines(mask, [pts], True, 1, 2 * int(np.ceil(half)) + 1, cv2.LINE_8, 4)
        nz = cv2.findNonZero(mask)  # the band's (x, y): ~20x faster than np.nonzero here
        mask[...] = 0  # the mask stays zero between faces
        if nz is None:  # the band outside the image
            cv2.fillConvexPoly(patch, pts, float(grey), cv2.LINE_8, 4)
            return
        nz = nz.reshape(-1, 2)
        px = nz[:, 0] + x0
        py = nz[:, 1] + y0
        idx = py * self._cw + px
        flat = canvas.reshape(-1)
        old = flat.take(idx)
        cv2.fillConvexPoly(patch, pts, float(grey), cv2.LINE_8, 4)
        px = px.astype(np.float32)
        py = py.astype(np.float32)
        dist = E32[:, 0, None] * px[None, :] + (E32[:, 1, None] * py[None, :] + E32[:, 2, None])
        cov = np.clip(dist.min(axis=0) + np.float32(0.5), 0.0, 1.0)
        flat[idx] = old + (grey - old) * cov

    def _draw_marks_fast(self, canvas: np.ndarray, marks: list[Mark], R: np.ndarray, t: np.ndarray,
                         faces: list[_FaceDraw]) -> None:
        """:meth:`_draw_marks` with the occlusion test skipped for the faces that cannot hide a mark
        (vectorised: background, the mark's own face, a face beyond the disc, a box apart, the disc
        wholly on the camera's side of the face's plane) and the coverage blended in one scatter."""
        if not marks:
            return
        C = np.array([m.centre for m in marks]) @ R.T + t
        N = np.array([m.normal for m in marks]) @ R.T
        rad = np.array([m.radius for m in marks])
        hC = (N * C).sum(axis=1)
        idx = np.flatnonzero(hC < 0)
        if len(idx) == 0:
            return
        C, N, rad, hC = C[idx], N[idx], rad[idx], hC[idx]
        e1, e2 = _plane_axes_many(N)
        B = C[:, None, :] + rad[:, None, None] * (_COS24[None, :, None] * e1[:, None, :]
                                                   + _SIN24[None, :, None] * e2[:, None, :])
        ahead = np.all(B[..., 2] > self.near, axis=1)
        Bz = np.where(ahead[:, None], B[..., 2], 1.0)
        Pb = B[..., :2] / Bz[..., None] * np.diag(self._Kc)[:2] + self._Kc[:2, 2]
        x0 = np.floor(Pb[..., 0].min(axis=1)).astype(int) - 1
        y0 = np.floor(Pb[..., 1].min(axis=1)).astype(int) - 1
        x1 = np.ceil(Pb[..., 0].max(axis=1)).astype(int) + 2
        y1 = np.ceil(Pb[..., 1].max(axis=1)).astype(int) + 2
        keep = ahead & (x1 > 0) & (y1 > 0) & (x0 < self._cw) & (y0 < self._ch)
        if not np.any(keep):
            return
        # (mark, face) pairs the occlusion test may concern (the reference's own skips, for all at once)
        occluders: dict[int, list[_FaceDraw]] = {}
        cand = [d for d in faces if not d.face.is_background]
        if cand:
            Fn = np.array([d.n for d in cand])
            Fh = np.array([d.h for d in cand])
            fb = np.array([d.bbox for d in cand])
            fz = np.array([d.zmin for d in cand])
            side = (B @ Fn.T - Fh) * np.sign(-Fh)  # (marks, 24, faces)
            pair = (fz[None, :] < B[..., 2].max(axis=1)[:, None]) & (side.min(axis=1) < -1e-9) \
                & (fb[None, :, 2] > x0[:, None]) & (fb[None, :, 0] < x1[:, None]) \
                & (fb[None, :, 3] > y0[:, None]) & (fb[None, :, 1] < y1[:, None]) & keep[:, None]
            pi, pj = np.nonzero(pair)
            if len(pi):
                # an edge of the face with the whole box of the mark's samples outside it: no cover
                ke = max(len(d.edges) for d in cand)
                Ep = np.zeros((len(cand), ke, 3))
                Ep[:, :, 2] = 1.0  # padding: an edge every sample is inside of
                for j, d in enumerate(cand):
                    Ep[j, :len(d.edges)] = d.edges
                E = Ep[pj]  # (pairs, edges, 3)
                cx = np.stack([x0[pi] - 0.5, x1[pi] - 0.5], axis=1)  # (pairs, 2)
                cy = np.stack([y0[pi] - 0.5, y1[pi] - 0.5], axis=1)
                vals = (E[:, :, 0, None, None] * cx[:, None, None, :]
                        + (E[:, :, 1, None] * cy[:, None, :] + E[:, :, 2, None])[:, :, :, None])
                apart = np.any(vals.reshape(len(pi), ke, 4).max(axis=2) < -1e-6, axis=1)
                for i, j in zip(pi[~apart].tolist(), pj[~apart].tolist()):
                    if cand[j].face.name != marks[idx[i]].face:
                        occluders.setdefault(i, []).append(cand[j])
        k = np.flatnonzero(keep)
        W, H = int((x1 - x0)[k].max()), int((y1 - y0)[k].max())
        if len(k) > 1 and W * H * len(k) > 4 * int(((x1 - x0) * (y1 - y0))[k].sum()):
            groups = [np.array([i]) for i in k]  # very different sizes: one patch each
        else:
            groups = [k]
        s = self.supersample
        o = (np.arange(s) + 0.5) / s - 0.5
        Ki = self._Kci
        for g in groups:
            W, H = int((x1 - x0)[g].max()), int((y1 - y0)[g].max())
            xs = (x0[g, None] + (np.arange(W)[:, None] + o[None, :]).ravel()[None, :]).astype(np.float32)
            ys = (y0[g, None] + (np.arange(H)[:, None] + o[None, :]).ravel()[None, :]).astype(np.float32)
            c = np.stack([N[g], hC[g, None] * e1[g] - (C[g] * e1[g]).sum(axis=1)[:, None] * N[g],
                          hC[g, None] * e2[g] - (C[g] * e2[g]).sum(axis=1)[:, None] * N[g]]) @ Ki
            c = c.astype(np.float32)  # (3, n, 3): D, A1, A2 = c . (x, y, 1), as the reference's affine()
            D, A1, A2 = (c[:, :, 0, None, None] * xs[None, :, None, :]) \
                + (c[:, :, 1, None] * ys[None] + c[:, :, 2, None])[:, :, :, None]
            A1 *= A1
            A2 *= A2
            A1 += A2
            D2 = D * D
            D2 *= (rad[g] ** 2).astype(np.float32)[:, None, None]
            inside = A1 <= D2
            inside &= D < 0
            for j, i in enumerate(g):
                if int(i) in occluders:
                    self._occlude_mark(inside[j], marks[idx[i]], B[i], float(hC[i]), D[j], xs[j], ys[j],
                                       (x0[i], y0[i], x1[i], y1[i]), occluders[int(i)])
            if s & (s - 1) == 0:  # s^2 a power of two: the box mean of 0 / 1 samples is exact
                cov = cv2.resize(inside.view(np.uint8).reshape(len(g) * H * s, W * s).astype(np.float32),
                                 (W, len(g) * H), interpolation=cv2.INTER_AREA).reshape(len(g), H, W)
            else:
                cnt = inside.view(np.uint8).reshape(len(g), H, s, W * s).sum(axis=2, dtype=np.uint8)
                cnt = cnt.reshape(len(g), H, W, s).sum(axis=3, dtype=np.uint16)
                cov = cnt.astype(np.float32) * np.float32(1.0 / (s * s))
            gx0, gy0, gx1, gy1 = x0[g], y0[g], x1[g], y1[g]
            apart = len(g) == 1 or not np.any(
                (gx0[:, None] < gx1[None, :]) & (gx0[None, :] < gx1[:, None]) & (gy0[:, None] < gy1[None, :])
                & (gy0[None, :] < gy1[:, None]) & ~np.eye(len(g), dtype=bool))
            if not apart:  # marks whose boxes overlap: blended one after the other, as the reference
                for j, i in enumerate(g):
                    cx0, cy0 = max(x0[i], 0), max(y0[i], 0)
                    cx1, cy1 = min(x0[i] + W, self._cw), min(y0[i] + H, self._ch)
                    cj = cov[j, cy0 - y0[i]:cy1 - y0[i], cx0 - x0[i]:cx1 - x0[i]]
                    patch = canvas[cy0:cy1, cx0:cx1]
                    patch += (np.float32(marks[idx[i]].grey) - patch) * cj
                continue
            flat = np.flatnonzero(cov)  # pixels a mark covers, each covered by one mark only
            jj, rem = np.divmod(flat, H * W)
            yy, xx = np.divmod(rem, W)
            yy = yy + gy0[jj]
            xx = xx + gx0[jj]
            ok = (yy >= 0) & (yy < self._ch) & (xx >= 0) & (xx < self._cw)
            jj, yy, xx = jj[ok], yy[ok], xx[ok]
            grey = np.array([marks[idx[i]].grey for i in g], np.float32)[jj]
            old = canvas[yy, xx]
            canvas[yy, xx] = old + (grey - old) * cov[jj, yy - gy0[jj], xx - gx0[jj]]

    def _render_ideal_fast(self, scene: Scene, T_camera_object: np.ndarray,
                           spot: SpotSpec | None) -> np.ndarray:
        canvas = np.full((self._ch, self._cw), np.float32(scene.clear_grey), np.float32)
        T = np.asarray(T_camera_object, float)
        faces, fill = self._prepare_faces_fast(scene, T)
        if fill is not None:
            canvas[...] = fill
        for d in faces:
            self._draw_face_fast(canvas, d)
        self._draw_marks_fast(canvas, scene.marks, T[:3, :3], T[:3, 3], faces)
        if spot is not None and self.encoding == "mono8":
            self._draw_spot(canvas, spot.u - self._ox, spot.v - self._oy, spot.sigma, spot.peak)
        return canvas

    def render_ideal(self, scene: Scene, T_camera_object: np.ndarray, spot: SpotSpec | None = None) -> np.ndarray:
        """Float32 noise-free image on the ideal pinhole canvas (before distortion and effects)."""
        if self.renderer == "fast" and all(f.texture is None for f in scene.faces):
            return self._render_ideal_fast(scene, T_camera_object, spot)
        Bk = self._BLOCK  # padded to whole tiles for the face filler, cropped on return
        canvas = np.full((-(-self._ch // Bk) * Bk, -(-self._cw // Bk) * Bk), np.float32(scene.clear_grey), np.float32)
        faces = self._prepare_faces(scene, np.asarray(T_camera_object, float))
        for d in faces:
            self._draw_face(canvas, d)
        R, t = T_camera_object[:3, :3], T_camera_object[:3, 3]
        self._draw_marks(canvas, scene.marks, R, t, faces)
        if spot is not None and self.encoding == "mono8":  # ideal pixel -> canvas pixel
            self._draw_spot(canvas, spot.u - self._ox, spot.v - self._oy, spot.sigma, spot.peak)
        return canvas[:self._ch, :self._cw]

    def render(self, scene: Scene, T_camera_object: np.ndarray, spot: SpotSpec | None = None) -> np.ndarray:
        """The uint8 image the camera delivers (mono8 (h, w) or bgr8 (h, w, 3))."""
        img = self.render_ideal(scene, T_camera_object, spot)
        if self._maps is not None:
            img = cv2.remap(img, self._maps[0], self._maps[1], cv2.INTER_LINEAR)
        if self.encoding == "bgr8":
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
            if spot is not None:  # a red laser: mostly the red channel, at the distorted pixel
                red = np.zeros(img.shape[:2], np.float32)
                m = (np.array([spot.u, spot.v]) - self.K[:2, 2]) / np.diag(self.K)[:2]
                u, v = self.distort_normalised(m[None])[0]
                self._draw_spot(red, u, v, spot.sigma, spot.peak)
                img[..., 2] += red
                img[..., 1] += 0.25 * red
                img[..., 0] += 0.25 * red
        return self._apply_effects(img)

    def _noise(self, shape: tuple[int, ...]) -> np.ndarray:
        """A field of i.i.d. standard normal samples, fast: the sum of two windows, at random offsets
        and flips, of a bank of seeded Gaussian samples twice the image size, divided by sqrt(2).
        (numpy's standard_normal costs ~9 ms per 640x480 frame on the target machines; this ~1 ms.)
        Every frame gets a fresh field (about 1e12 distinct combinations)."""
        if len(shape) == 3:  # independent noise per channel
            return np.dstack([self._noise(shape[:2]) for _ in range(shape[2])])
        h, w = shape
        bank = getattr(self, "_bank", None)
        if bank is None or bank.shape[0] < 2 * h or bank.shape[1] < 2 * w:
            bank = self._bank = self.rng.standard_normal((2 * h, 2 * w), dtype=np.float32)
        oy, ox = self.rng.integers(0, h + 1, 2), self.rng.integers(0, w + 1, 2)
        fl = self.rng.integers(0, 2, 3)
        a = bank[oy[0]:oy[0] + h, ox[0]:ox[0] + w]
        b = bank[oy[1]:oy[1] + h, ox[1]:ox[1] + w]
        a = a[::-1] if fl[0] else a
        b = b[:, ::-1] if fl[1] else b
        return np.subtract(a, b) if fl[2] else np.add(a, b)

    def _apply_effects(self, img: np.ndarray) -> np.ndarray:
        e = self.effects
        if e.gain != 1.0:
            img *= np.float32(e.gain)
        if e.blur_sigma > 0:
            img = cv2.GaussianBlur(img, (0, 0), e.blur_sigma)
        if e.noise_sigma > 0:
            img += self._noise(img.shape) * np.float32(e.noise_sigma / np.sqrt(2.0))
        cv2.threshold(img, 0, 0, cv2.THRESH_TOZERO, dst=img)  # negatives -> 0
        return cv2.convertScaleAbs(img)  # round to nearest, saturate at 255


_TH24 = np.linspace(0, 2 * np.pi, 24, endpoint=False)  # the marks' boundary points (their image boxes)
_COS24, _SIN24 = np.cos(_TH24), np.sin(_TH24)


def _plane_axes_many(N: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`_plane_axes` of every row of N (n, 3), the same arithmetic."""
    x, y, z = N[:, 0], N[:, 1], N[:, 2]
    if np.abs(x).max() < 0.9:  # every row a = n x e_x = (0, z, -y) / |.|: the same arithmetic, fewer steps
        r = np.sqrt(z * z + y * y)
        a1, a2 = z / r, -y / r
        a = np.column_stack([np.zeros_like(x), a1, a2])
        return a, np.column_stack([y * a2 - z * a1, z * 0.0 - x * a2, x * a1 - y * 0.0])
    zero = np.zeros_like(x)
    a = np.where((np.abs(x) < 0.9)[:, None], np.column_stack([zero, z, -y]), np.column_stack([-z, zero, x]))
    a = a / np.sqrt((a * a).sum(axis=1))[:, None]
    b = np.column_stack([y * a[:, 2] - z * a[:, 1], z * a[:, 0] - x * a[:, 2], x * a[:, 1] - y * a[:, 0]])
    return a, b


def _nearer(hf: np.float32, Df: np.ndarray, hm: np.float32, Dm: np.ndarray) -> np.ndarray:
    """Where the face (depth hf / Df along the ray) is in front of the mark (depth hm / Dm > 0)."""
    with np.errstate(divide="ignore", invalid="ignore"):
        zf = hf / Df
        zm = hm / Dm
    return (zf > 0) & (zf < zm - np.float32(1e-6))


def _painter_order(draws: list[_FaceDraw]) -> list[_FaceDraw]:
    """Back-to-front order. Background first; for two faces whose boxes overlap, A is in front of
    B if all of A lies on the camera's side of B's plane or all of B lies beyond A's plane; ties and
    cycles fall back to mean depth (far first)."""
    bg = [d for d in draws if d.face.is_background]
    rest = sorted((d for d in draws if not d.face.is_background), key=lambda d: -d.depth)
    n = len(rest)
    if n > 1:
        eps = 1e-7
        kmax = max(len(d.Vc) for d in rest)
        V = np.full((n, kmax, 3), np.nan)
        for i, d in enumerate(rest):
            V[i, :len(d.Vc)] = d.Vc
        N = np.array([d.n for d in rest])
        H = np.array([d.h for d in rest])
        # side[i, j, v]: vertex v of face i relative to face j's plane, > 0 on the camera's side
        side = (np.einsum("jc,ivc->ijv", N, V) - H[None, :, None]) * np.sign(-H)[None, :, None]
        valid = ~np.isnan(side)
        cam_side = np.all(np.where(valid, side >= -eps, True), axis=2)  # all of i in front of plane j
        far_side = np.all(np.where(valid, side <= eps, True), axis=2)  # all of i beyond plane j
        bb = np.array([d.bbox for d in rest])
        overlap = (bb[:, None, 0] < bb[None, :, 2]) & (bb[None, :, 0] < bb[:, None, 2]) \
            & (bb[:, None, 1] < bb[None, :, 3]) & (bb[None, :, 1] < bb[:, None, 3])
        front = cam_side | far_side.T  # front[a, b]: a is in front of b
        # behind[i, j]: j must be drawn before i (i in front of j, and not the other way round)
        behind = overlap & front & ~front.T
        np.fill_diagonal(behind, False)
    else:
        behind = np.zeros((n, n), bool)
    order: list[int] = []
    done = np.zeros(n, bool)
    while len(order) < n:
        ready = np.flatnonzero(~done & ~np.any(behind & ~done[None, :], axis=1))
        i = int(ready[0]) if len(ready) else int(np.flatnonzero(~done)[0])  # cycle: farthest
        order.append(i)
        done[i] = True
    out = bg + [rest[i] for i in order]
    _dilate_shared_edges(out)
    return out


def _painter_order_fast(draws: list[_FaceDraw]) -> list[_FaceDraw]:
    """:func:`_painter_order` (and its seams) with the vertices of all faces in one array instead
    of a NaN-padded block, and the order taken in plain Python: the same order."""
    bg = [d for d in draws if d.face.is_background]
    rest = sorted((d for d in draws if not d.face.is_background), key=lambda d: -d.depth)
    n = len(rest)
    order = list(range(n))
    if n > 1:
        eps = 1e-7
        counts = [len(d.Vc) for d in rest]
        first = np.cumsum([0] + counts[:-1])
        V = np.concatenate([d.Vc for d in rest])
        N = np.array([d.n for d in rest])
        H = np.array([d.h for d in rest])
        side = (V @ N.T - H[None, :]) * np.sign(-H)[None, :]  # (vertices, planes), > 0 on the camera's side
        cam_side = np.logical_and.reduceat(side >= -eps, first, axis=0)  # [i, j]: all of i before plane j
        far_side = np.logical_and.reduceat(side <= eps, first, axis=0)
        bb = np.array([d.bbox for d in rest])
        overlap = (bb[:, None, 0] < bb[None, :, 2]) & (bb[None, :, 0] < bb[:, None, 2]) \
            & (bb[:, None, 1] < bb[None, :, 3]) & (bb[None, :, 1] < bb[:, None, 3])
        front = cam_side | far_side.T
        behind = (overlap & front & ~front.T).tolist()
        order, done = [], [False] * n
        while len(order) < n:
            nxt = next((i for i in range(n) if not done[i]
                        and not any(behind[i][j] and not done[j] for j in range(n) if j != i)), None)
            if nxt is None:  # a cycle: the farthest
                nxt = done.index(False)
            order.append(nxt)
            done[nxt] = True
    out = bg + [rest[i] for i in order]
    if len(out) > 1:
        E = np.concatenate([d.edges for d in out])
        owner = np.repeat(np.arange(len(out)), [len(d.edges) for d in out])
        same = (np.abs(E[:, None, 0] + E[None, :, 0]) < 1e-6) & (np.abs(E[:, None, 1] + E[None, :, 1]) < 1e-6)
        same &= (np.abs(E[:, None, 2] + E[None, :, 2]) < 1e-3) & (owner[None, :] > owner[:, None])
        grow = np.flatnonzero(np.any(same, axis=1))
        if len(grow):
            k = np.cumsum([0] + [len(d.edges) for d in out])
            for g in grow:
                i = int(np.searchsorted(k, g, side="right")) - 1
                out[i].edges[g - k[i], 2] += 1.0
                out[i].grown = True
    return out


def _dilate_shared_edges(draws: list[_FaceDraw]) -> None:
    """Seams: where a face shares an edge with a face drawn after it, push that edge out by 1 px.

    Without this, the anti-aliased pixels along a shared edge would blend the later face over a
    half-covered earlier face (background showing through the seam), which biases the edge. The
    extra pixel of the earlier face is covered by the later one, so the edge's 50 % level between
    the two face greys lies exactly on the projected line."""
    if len(draws) < 2:
        return
    E = np.concatenate([d.edges for d in draws])
    owner = np.concatenate([np.full(len(d.edges), i) for i, d in enumerate(draws)])
    same = (np.abs(E[:, None, 0] + E[None, :, 0]) < 1e-6) & (np.abs(E[:, None, 1] + E[None, :, 1]) < 1e-6) \
        & (np.abs(E[:, None, 2] + E[None, :, 2]) < 1e-3) & (owner[None, :] > owner[:, None])
    grow = np.any(same, axis=1)
    k = 0
    for d in draws:
        m = len(d.edges)
        d.edges[grow[k:k + m], 2] += 1.0
        k += m
