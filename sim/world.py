"""The simulated workcell: scene + UR-like arm + flange camera + laser, with ground truth.

Frames: ``base`` (robot base), ``flange`` (the SimArm TCP), ``camera`` (rigid on the flange through
the hand-eye transform ``T_flange_camera``), ``object`` (the scene, at ``T_base_object``) and
``goal`` (the desired camera pose, recorded by :func:`sim.scenario.build_world`).

    T_base_camera = T_base_flange @ T_flange_camera

``step(dt)`` advances the arm (and the simulated clock, SimArm.time_ns) and records the true camera
pose; ``render()`` returns a :class:`drivers.interfaces.Frame`; ``truth()`` returns everything a
test may compare with: mark pixels and depths, trihedron edge lines (image and 3D), the junction,
the laser hit point, its pixel and the laser's epipolar line, and the poses.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from servocell.drivers.interfaces import Frame
from servocell.servo.geometry import camera_twist_to_base, invert_T, relative_pose
from servocell.sim.arm import SimArm
from servocell.sim.camera import SpotSpec, SyntheticCamera, _plane_axes, image_line
from servocell.sim.laser import SimLaser
from servocell.sim.scene import Face, Scene


@dataclass(frozen=True)
class MarkTruth:
    """Per mark (scene order). ``centre_px``: projection of the 3D disc centre; ``centroid_px``:
    centre of the projected ellipse (= centroid of its area: what a blob detector measures without
    noise); they differ by the perspective bias. Pixels include lens distortion (for the centroid,
    the ideal ellipse centre is distorted as a point). ``depth``: z of the centre in the camera
    frame. ``visible``: front face towards the camera, centre not occluded and inside the image;
    ``in_image``: the whole disc boundary projects inside the image."""

    names: tuple[str, ...]
    centre_px: np.ndarray
    centroid_px: np.ndarray
    depth: np.ndarray
    points_cam: np.ndarray
    visible: np.ndarray
    in_image: np.ndarray


@dataclass(frozen=True)
class LineTruth:
    """Scene lines (trihedron edges). ``lines_px``: (n, 3) image lines (a, b, c), a^2 + b^2 = 1, of
    the ideal pinhole image (undistorted pixels; with distortion the imaged edges are curves);
    ``points_cam`` / ``directions_cam``: a point and the unit direction of each 3D line in the
    camera frame (the point is the segment start, the trihedron corner)."""

    names: tuple[str, ...]
    lines_px: np.ndarray
    points_cam: np.ndarray
    directions_cam: np.ndarray


@dataclass(frozen=True)
class LaserTruth:
    on: bool
    hit_cam: np.ndarray | None  # ray / surface hit point, camera frame (None: the ray hits nothing)
    pixel: np.ndarray | None  # its pixel (with distortion), None if no hit
    visible: bool  # on, hit in front of the camera, not occluded, inside the image
    face: str | None
    depth: float | None
    epipolar_line: np.ndarray | None  # image of the ray (ideal pixels), a^2 + b^2 = 1


@dataclass(frozen=True)
class GroundTruth:
    time_ns: int
    T_base_camera: np.ndarray
    T_camera_goal: np.ndarray | None
    marks: MarkTruth
    lines: LineTruth
    junction_px: np.ndarray | None
    junction_cam: np.ndarray | None
    laser: LaserTruth | None


class _FaceTable:
    """All faces of a scene as arrays (object frame), for vectorised ray casting.

    Face f: plane n_f . X = h_f; convex polygon: m_fk . X >= c_fk for its edges k, with the
    in-plane inward normal m_fk = n_f x (V_k+1 - V_k) and c_fk = m_fk . V_k (padded edges: always true).
    """

    def __init__(self, faces: list[Face]) -> None:
        self.names = [f.name for f in faces]
        F = len(faces)
        kmax = max((len(f.vertices) for f in faces), default=3)
        self.n = np.zeros((F, 3))
        self.h = np.zeros(F)
        self.m = np.zeros((F, kmax, 3))
        self.c = np.full((F, kmax), -1.0)
        for i, f in enumerate(faces):
            V = f.vertices
            E = np.roll(V, -1, axis=0) - V
            M = np.cross(f.normal, E)
            self.n[i], self.h[i] = f.normal, f.normal @ V[0]
            self.m[i, :len(V)] = M
            self.c[i, :len(V)] = np.einsum("kj,kj->k", M, V)
        self.key = [id(f) for f in faces]

    def hits(self, o: np.ndarray, d: np.ndarray) -> np.ndarray:
        """(N, F) ray parameters s > 0 with o + s d on face f (inf where the ray misses it)."""
        o = np.atleast_2d(o)
        d = np.atleast_2d(d)
        den = d @ self.n.T  # (N, F)
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (self.h[None, :] - o @ self.n.T) / den
            Y = o[:, None, :] + s[..., None] * d[:, None, :]  # (N, F, 3)
            inside = np.all(np.einsum("fkj,nfj->nfk", self.m, Y) >= self.c[None] - 1e-12, axis=2)
        ok = inside & (s > 1e-9) & np.isfinite(s) & (np.abs(den) > 1e-12)
        return np.where(ok, s, np.inf)


class World:
    def __init__(self, scene: Scene, camera: SyntheticCamera, arm: SimArm | None = None,
                 T_flange_camera: np.ndarray | None = None, T_base_object: np.ndarray | None = None,
                 laser: SimLaser | None = None, physics_dt: float = 0.002, record_history: bool = True) -> None:
        self.scene = scene
        self.camera = camera
        self.arm = arm or SimArm()
        self.T_flange_camera = np.eye(4) if T_flange_camera is None else np.asarray(T_flange_camera, float).copy()
        self.T_base_object = np.eye(4) if T_base_object is None else np.asarray(T_base_object, float).copy()
        self.arm.T_tcp_camera = self.T_flange_camera  # the arm's speed_camera moves this camera
        self.laser = laser
        if laser is not None:
            laser.clock = lambda: self.arm.time_ns
        if not (physics_dt > 0):
            raise ValueError(f"World: physics_dt must be > 0, got {physics_dt}")
        self.physics_dt = float(physics_dt)
        self.record_history = record_history
        self.T_base_goal: np.ndarray | None = None
        self.scenario = None  # set by sim.scenario.build_world
        self._hist_t: list[int] = []
        self._hist_T: list[np.ndarray] = []
        camera.bind(self)
        camera.start()
        self._record()

    # --- clock and motion ----------------------------------------------------------------

    @property
    def time_ns(self) -> int:
        return self.arm.time_ns

    def step(self, dt: float) -> None:
        """Advance the simulated clock by dt seconds (arm motion integrated in one step)."""
        self.arm.step(dt)
        self._record()

    def advance_to(self, t_ns: int) -> None:
        """Step in increments of at most ``physics_dt`` until the clock reaches t_ns."""
        while self.time_ns < t_ns:
            self.step(min(self.physics_dt, (t_ns - self.time_ns) * 1e-9))

    def _record(self) -> None:
        if self.record_history:
            self._hist_t.append(self.time_ns)
            self._hist_T.append(self.T_base_camera)

    def history(self) -> tuple[np.ndarray, np.ndarray]:
        """(times_ns (n,), T_base_camera (n, 4, 4)) recorded at every step (and at set-up)."""
        return np.array(self._hist_t, dtype=np.int64), np.array(self._hist_T).reshape(-1, 4, 4)

    def clear_history(self) -> None:
        self._hist_t.clear()
        self._hist_T.clear()
        self._record()

    # --- poses -----------------------------------------------------------------------------

    @property
    def T_base_camera(self) -> np.ndarray:
        return self.arm.T_base_tcp @ self.T_flange_camera

    @property
    def T_camera_object(self) -> np.ndarray:
        return invert_T(self.T_base_camera) @ self.T_base_object

    @property
    def T_object_camera(self) -> np.ndarray:
        return invert_T(self.T_camera_object)

    def set_camera_pose(self, T_base_camera: np.ndarray) -> None:
        """Teleport the arm so that the camera is at T_base_camera (velocities cleared)."""
        self.arm.set_pose(np.asarray(T_base_camera, float) @ invert_T(self.T_flange_camera))
        self._record()

    def set_goal_here(self) -> None:
        """Record the current camera pose as the goal (desired camera frame F*)."""
        self.T_base_goal = self.T_base_camera

    @property
    def T_camera_goal(self) -> np.ndarray | None:
        """Pose of the goal camera frame in the current camera frame (X_c = T X_goal)."""
        return None if self.T_base_goal is None else invert_T(self.T_base_camera) @ self.T_base_goal

    def relative_to_goal(self) -> tuple[np.ndarray, np.ndarray]:
        """(R, t) of the papers' convention X = R X* + t (current F from desired F*)."""
        if self.T_base_goal is None:
            raise RuntimeError("World: no goal recorded (set_goal_here or build_world)")
        return relative_pose(self.T_base_camera, self.T_base_goal)

    # --- commands --------------------------------------------------------------------------

    def camera_twist_to_base(self, twist_camera: np.ndarray) -> np.ndarray:
        """Flange (TCP) twist in the base frame that moves the camera with twist (v, w) given in
        the camera frame (see :func:`servo.geometry.camera_twist_to_base`)."""
        return camera_twist_to_base(twist_camera, self.arm.T_base_tcp, self.T_flange_camera)

    def speed_camera(self, twist_camera: np.ndarray, expires_ns: int | None = None) -> bool:
        """Command a camera-frame twist (what the servo core outputs) through speedL; ``expires_ns``
        on the simulated clock (see :meth:`sim.arm.SimArm.speed_base`)."""
        return self.arm.speed_base(self.camera_twist_to_base(twist_camera), expires_ns)

    def stop(self) -> None:
        """speedStop: the arm decelerates to rest."""
        self.arm.stop()

    # --- images ------------------------------------------------------------------------------

    def render(self) -> Frame:
        """Render the current view and return it as the camera's next Frame (stamped now)."""
        spot = None
        lt = self._laser_truth()
        if lt is not None and lt.visible:
            X = lt.hit_cam
            p = self.camera.K @ (X / X[2])
            spot = SpotSpec(p[0], p[1], self.laser.spot_sigma_px, self.laser.spot_peak)
        img = self.camera.render(self.scene, self.T_camera_object, spot)
        stamp = self.time_ns if self.camera.timestamps == "sim" else time.monotonic_ns()
        return self.camera.capture(img, stamp)

    # --- ground truth ------------------------------------------------------------------------

    def _faces(self) -> _FaceTable:
        ft = getattr(self, "_face_table", None)
        if ft is None or ft.key != [id(f) for f in self.scene.faces]:
            ft = self._face_table = _FaceTable(self.scene.faces)
        return ft

    def _occluded_many(self, X_cam: np.ndarray, exclude: list[str | None]) -> np.ndarray:
        """(N,) True where a face other than exclude[i] lies between the optical centre and X_cam[i]."""
        X_cam = np.atleast_2d(X_cam)
        ft = self._faces()
        if len(X_cam) == 0 or len(ft.names) == 0:
            return np.zeros(len(X_cam), bool)
        T = self.T_object_camera
        c = T[:3, 3]
        Xo = X_cam @ T[:3, :3].T + c
        s = ft.hits(np.broadcast_to(c, Xo.shape), Xo - c)  # s = 1 at X
        names = np.array(ft.names, dtype=object)
        mask = names[None, :] != np.array(exclude, dtype=object)[:, None]
        return np.any((s < 1.0 - 1e-7) & mask, axis=1)

    def occluded(self, X_cam: np.ndarray, exclude: str | None = None) -> bool:
        """True if a face (other than the one named ``exclude``) lies between the optical centre and
        the camera-frame point X_cam: the world's own ray caster, independent of the renderer."""
        return bool(self._occluded_many(np.asarray(X_cam, float)[None], [exclude])[0])

    def _in_image(self, p: np.ndarray) -> np.ndarray:
        it = self.camera.intrinsics
        p = np.atleast_2d(p)
        return (p[:, 0] >= 0) & (p[:, 0] <= it.width - 1) & (p[:, 1] >= 0) & (p[:, 1] <= it.height - 1)

    def _mark_truth(self, R: np.ndarray, t: np.ndarray) -> MarkTruth:
        cam = self.camera
        K = cam.K
        marks = self.scene.marks
        n = len(marks)
        names = tuple(m.name for m in marks)
        if n == 0:
            z2, z3, zb = np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0, bool)
            return MarkTruth(names, z2, z2.copy(), np.zeros(0), z3, zb, zb.copy())
        C = np.array([m.centre for m in marks]) @ R.T + t
        N = np.array([m.normal for m in marks]) @ R.T
        rad = np.array([m.radius for m in marks])
        with np.errstate(divide="ignore", invalid="ignore"):
            centre_px = cam.project(C)
        front = (np.einsum("ij,ij->i", N, C) < 0) & (C[:, 2] > cam.near)
        centroid = np.full((n, 2), np.nan)
        in_image = np.zeros(n, bool)
        f = np.flatnonzero(front)
        if len(f):
            # image conic of each disc: C_img = H^-T diag(1, 1, -r^2) H^-1, H = K [e1 e2 C]
            # (disc coordinates -> pixels); the ellipse centre solves A c = -b
            ax = [_plane_axes(N[i]) for i in f]
            e1 = np.array([a for a, _ in ax])
            e2 = np.array([b for _, b in ax])
            H = K @ np.stack([e1, e2, C[f]], axis=2)
            Hi = np.linalg.inv(H)
            Q = np.zeros((len(f), 3, 3))
            Q[:, 0, 0] = Q[:, 1, 1] = 1.0
            Q[:, 2, 2] = -rad[f] ** 2
            Ci = np.transpose(Hi, (0, 2, 1)) @ Q @ Hi
            c = np.linalg.solve(Ci[:, :2, :2], -Ci[:, :2, 2:3])[..., 0]
            centroid[f] = cam.distort_normalised((c - K[:2, 2]) / np.diag(K)[:2])
            th = np.linspace(0, 2 * np.pi, 32, endpoint=False)
            B = C[f, None, :] + rad[f, None, None] * (np.cos(th)[None, :, None] * e1[:, None, :]
                                                      + np.sin(th)[None, :, None] * e2[:, None, :])
            ahead = np.all(B[..., 2] > cam.near, axis=1)
            with np.errstate(divide="ignore", invalid="ignore"):
                rim = cam.project(B.reshape(-1, 3)).reshape(len(f), -1, 2)
            inside = self._in_image(rim.reshape(-1, 2)).reshape(len(f), -1)
            in_image[f] = ahead & np.all(inside, axis=1)
        occluded = self._occluded_many(C, [m.face for m in marks])
        visible = front & self._in_image(centre_px) & ~occluded
        return MarkTruth(names, centre_px, centroid, C[:, 2].copy(), C, visible, in_image)

    def _line_truth(self, R: np.ndarray, t: np.ndarray) -> LineTruth:
        L = self.scene.lines
        P = np.array([R @ ln.point + t for ln in L]).reshape(-1, 3)
        D = np.array([R @ ln.direction for ln in L]).reshape(-1, 3)
        lines = []
        for p, d in zip(P, D):
            li = image_line(p, d, self.camera.K)
            lines.append(np.full(3, np.nan) if li is None else li)
        return LineTruth(tuple(ln.name for ln in L), np.array(lines).reshape(-1, 3), P, D)

    def _laser_truth(self) -> LaserTruth | None:
        lz = self.laser
        if lz is None:
            return None
        ft = self._faces()
        best = face = None
        if ft.names:
            To = self.T_object_camera
            s = ft.hits(To[:3, :3] @ lz.origin + To[:3, 3], To[:3, :3] @ lz.direction)[0]
            k = int(np.argmin(s))
            if np.isfinite(s[k]):
                best, face = float(s[k]), ft.names[k]
        epi = lz.epipolar_line(self.camera.K)
        if best is None:
            return LaserTruth(lz.is_on, None, None, False, None, None, epi)
        X = lz.origin + best * lz.direction
        front = X[2] > self.camera.near
        px = self.camera.project(X[None])[0] if front else None
        visible = bool(lz.is_on and front and self._in_image(px)[0] and not self.occluded(X, face))
        return LaserTruth(lz.is_on, X, px, visible, face, float(X[2]), epi)

    def truth(self) -> GroundTruth:
        T = self.T_camera_object
        R, t = T[:3, :3], T[:3, 3]
        jc = jp = None
        if self.scene.junction is not None:
            jc = R @ self.scene.junction + t
            jp = self.camera.project(jc[None])[0]
        return GroundTruth(self.time_ns, self.T_base_camera, self.T_camera_goal, self._mark_truth(R, t),
                           self._line_truth(R, t), jp, jc, self._laser_truth())

    # shorthands ----------------------------------------------------------------------------

    def mark_pixels(self, which: str = "centroid") -> np.ndarray:
        """(n, 2) true mark pixels: ``centroid`` (of the projected ellipse) or ``centre``."""
        mt = self.truth().marks
        if which not in ("centroid", "centre"):
            raise ValueError(f"mark_pixels: which must be 'centroid' or 'centre', got {which!r}")
        return mt.centroid_px if which == "centroid" else mt.centre_px

    def mark_depths(self) -> np.ndarray:
        return self.truth().marks.depth

    def edge_lines(self) -> np.ndarray:
        """(n, 3) image lines (a, b, c), a^2 + b^2 = 1, of the scene lines (trihedron edges)."""
        return self.truth().lines.lines_px

    def edge_lines_3d(self) -> tuple[np.ndarray, np.ndarray]:
        """(points (n, 3), unit directions (n, 3)) of the scene lines in the camera frame."""
        lt = self.truth().lines
        return lt.points_cam, lt.directions_cam

    def laser_spot(self) -> LaserTruth | None:
        return self._laser_truth()
