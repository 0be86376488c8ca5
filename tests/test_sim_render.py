"""Synthetic camera against ground truth: mark centroids, edges, occlusion, effects, frames."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from servocell.drivers.interfaces import Camera, CameraIntrinsics, Frame
from servocell.servo.geometry import T_from_thetau
from servocell.sim.camera import ImageEffects, SyntheticCamera, disc_image_conic
from servocell.sim.scenario import build_world
from servocell.sim.scene import load_scene
from servocell.sim.world import World


def _without_marks(world: World) -> np.ndarray:
    marks = world.scene.marks
    world.scene.marks = []
    try:
        return world.camera.render(world.scene, world.T_camera_object).astype(float)
    finally:
        world.scene.marks = marks


def ellipse_bbox(C: np.ndarray) -> tuple[float, float, float, float]:
    """(xmin, xmax, ymin, ymax) of the ellipse p^T C p = 0, from its dual conic: the tangent lines
    x = k, i.e. l = (1, 0, -k), satisfy l^T C* l = 0."""
    Cs = np.linalg.inv(C)
    out = []
    for i in (0, 1):
        a, b, c = Cs[2, 2], -2 * Cs[i, 2], Cs[i, i]
        r = np.sort(np.roots([a, b, c]).real)
        out.extend(r)
    return out[0], out[1], out[2], out[3]


def measured_centroids(world: World) -> tuple[np.ndarray, np.ndarray]:
    """Centroid of (image - image without marks) in a window 2 px larger than each fully visible
    mark's ellipse, for marks whose window overlaps no other mark. Returns (indices, centroids)."""
    img = world.camera.render(world.scene, world.T_camera_object).astype(float)
    D = img - _without_marks(world)
    gt = world.truth().marks
    K = world.camera.K
    R, t = world.T_camera_object[:3, :3], world.T_camera_object[:3, 3]
    boxes = []
    for i, m in enumerate(world.scene.marks):
        if not (gt.visible[i] and gt.in_image[i]):
            boxes.append(None)
            continue
        x0, x1, y0, y1 = ellipse_bbox(disc_image_conic(R @ m.centre + t, R @ m.normal, m.radius, K))
        boxes.append((int(np.floor(x0)) - 2, int(np.ceil(x1)) + 3, int(np.floor(y0)) - 2, int(np.ceil(y1)) + 3))
    idx, cents = [], []
    for i, bx in enumerate(boxes):
        if bx is None:
            continue
        x0, x1, y0, y1 = bx
        if any(j != i and b is not None and b[0] < x1 and x0 < b[1] and b[2] < y1 and y0 < b[3]
               for j, b in enumerate(boxes)):
            continue
        P = D[y0:y1, x0:x1]
        ys, xs = np.mgrid[y0:y1, x0:x1]
        idx.append(i)
        cents.append([(P * xs).sum() / P.sum(), (P * ys).sum() / P.sum()])
    return np.array(idx), np.array(cents)


@pytest.mark.parametrize("name", ["pure_rotation", "generic_displacement", "large_displacement", "planar",
                                  "points_cloud"])
def test_mark_centroids_match_ellipse_centroids_within_0p1_px(name):
    world = build_world(name, overrides={"effects": {"noise_sigma": 0.0}})
    idx, cents = measured_centroids(world)
    gt = world.truth().marks
    assert len(idx) >= 10
    err = np.linalg.norm(cents - gt.centroid_px[idx], axis=1)
    assert err.max() < 0.1, err
    assert err.max() < 0.05  # the renderer is in fact ~0.01-0.03 px exact with 4x4 supersampling


def test_perspective_bias_is_what_the_renderer_shows():
    # a strongly tilted mark: the projected ellipse's centroid is measurably off the centre's image
    K = CameraIntrinsics(800, 800, 320, 240, 640, 480)
    world = World(load_scene("planar"), SyntheticCamera(K))
    T = load_scene("planar").T_object_goal @ T_from_thetau(np.array([0.25, 0.0, 0.15]), np.radians([0, -45.0, 0]))
    world.set_camera_pose(world.T_base_object @ T)
    idx, cents = measured_centroids(world)
    gt = world.truth().marks
    bias = np.linalg.norm(gt.centroid_px[idx] - gt.centre_px[idx], axis=1)
    err_centroid = np.linalg.norm(cents - gt.centroid_px[idx], axis=1)
    assert bias.max() > 0.1  # the bias is real here
    k = np.argmax(bias)
    err_centre = np.linalg.norm(cents[k] - gt.centre_px[idx[k]])
    assert err_centroid[k] < 0.05 < err_centre


def test_distorted_mark_centroids_close_to_ground_truth():
    world = build_world("board12_noisy", overrides={"effects": {"noise_sigma": 0.0, "blur_sigma": 0.0, "gain": 1.0}})
    assert world.camera.intrinsics.has_distortion
    idx, cents = measured_centroids(world)
    gt = world.truth().marks
    assert len(idx) >= 10
    assert np.linalg.norm(cents - gt.centroid_px[idx], axis=1).max() < 0.1
    # and distortion matters: the undistorted projection is off by more than the tolerance
    K = world.camera.K
    X = gt.points_cam[idx]
    ideal = (X[:, :2] / X[:, 2:3]) @ K[:2, :2].T + K[:2, 2]
    assert np.linalg.norm(ideal - gt.centre_px[idx], axis=1).max() > 0.5


def _edge_offsets(img: np.ndarray, line: np.ndarray, p0: np.ndarray, p1: np.ndarray) -> np.ndarray:
    """Signed distance (px) from the line to the 50 % level crossing of intensity profiles taken
    across it at 15 places between 20 % and 80 % of the segment p0-p1."""
    a, b, c = line
    nrm = np.array([a, b])
    ts = np.linspace(-4.0, 4.0, 161)
    f = img.astype(np.float32)
    offs = []
    for s in np.linspace(0.2, 0.8, 15):
        p = p0 + s * (p1 - p0)
        p = p - (nrm @ p + c) * nrm
        pts = (p[None] + ts[:, None] * nrm[None]).astype(np.float32)
        vals = cv2.remap(f, pts[:, 0].reshape(1, -1), pts[:, 1].reshape(1, -1), cv2.INTER_LINEAR)[0]
        lo, hi = vals[:20].mean(), vals[-20:].mean()
        assert abs(hi - lo) > 30  # there is a step
        mid = 0.5 * (lo + hi)
        k = np.where(np.diff(np.sign(vals - mid)) != 0)[0]
        assert len(k) == 1
        k = k[0]
        offs.append(ts[k] + (mid - vals[k]) / (vals[k + 1] - vals[k]) * (ts[k + 1] - ts[k]))
    return np.array(offs)


@pytest.mark.parametrize("name", ["lines_pure_translation", "lines_pure_rotation", "lines_laser_generic"])
def test_trihedron_edges_are_where_the_projection_says(name):
    world = build_world(name, overrides={"laser": {"on": False}})
    img = world.render().image
    g = world.truth()
    assert g.lines.lines_px.shape == (3, 3)
    assert np.allclose(np.hypot(g.lines.lines_px[:, 0], g.lines.lines_px[:, 1]), 1.0)
    # the three edge lines pass through the junction pixel
    jp = np.append(g.junction_px, 1.0)
    assert np.abs(g.lines.lines_px @ jp).max() < 1e-6
    for i in range(3):
        P, D = g.lines.points_cam[i], g.lines.directions_cam[i]
        p0, p1 = world.camera.project(np.array([P, P + 0.15 * D]))
        offs = _edge_offsets(img, g.lines.lines_px[i], p0, p1)
        assert np.abs(offs).max() < 0.15, (i, offs)
        assert abs(offs.mean()) < 0.05


def test_edge_lines_3d_are_the_camera_frame_trihedron():
    world = build_world("lines_laser_generic")
    P, D = world.edge_lines_3d()
    assert np.allclose(D @ D.T, np.eye(3), atol=1e-12)  # orthogonal unit directions
    jc = world.truth().junction_cam
    assert np.allclose(P, jc[None])
    # the depth of the junction is the distance along z in the camera frame
    assert jc[2] == pytest.approx(world.T_camera_object[2, 3])


def test_occluded_marks_do_not_render():
    world = build_world("board12_occlusion")
    img = world.render().image
    gt = world.truth().marks
    hidden = ~gt.visible
    assert hidden.sum() == 4 and list(np.flatnonzero(hidden)) == [4, 5, 6, 7]  # block1's marks
    px = np.round(gt.centre_px).astype(int)
    assert np.all(img[px[hidden, 1], px[hidden, 0]] < 100)
    assert np.all(img[px[~hidden, 1], px[~hidden, 0]] > 150)
    # what shows of the hidden marks (their far rims peek over block2's top edge) is really
    # visible: the ray through each such pixel meets block1's top inside a mark at a point the
    # world's own ray caster (independent of the renderer) finds unoccluded
    marks = world.scene.marks
    world.scene.marks = [m for i, m in enumerate(marks) if not hidden[i]]
    try:
        img2 = world.camera.render(world.scene, world.T_camera_object)
    finally:
        world.scene.marks = marks
    ys, xs = np.nonzero(img.astype(int) - img2.astype(int) > 128)
    assert 0 < len(ys) < 200
    R, t = world.T_camera_object[:3, :3], world.T_camera_object[:3, 3]
    n, z0 = R[:, 2], R @ np.array([0, 0, 0.03]) + t  # block1's top plane in the camera frame
    Ki = np.linalg.inv(world.camera.K)
    for x, y in zip(xs, ys):
        d = Ki @ np.array([x, y, 1.0])
        X = d * (n @ z0) / (n @ d)
        assert not world.occluded(X, "block1")


def test_marks_partly_outside_the_image():
    world = build_world("board12_partial")
    img = world.render().image
    gt = world.truth().marks
    cut = np.flatnonzero(~gt.in_image)
    assert len(cut) >= 1
    # a cut mark whose centre is just outside still lights the border column it overlaps
    for i in cut:
        c = gt.centre_px[i]
        r_px = world.camera.K[0, 0] * world.scene.marks[i].radius / gt.depth[i]
        if -r_px * 0.5 < c[0] < 0:
            assert img[int(round(c[1])), 0] > 150
    assert img.shape == (480, 640)


def test_effects_gain_noise_blur():
    base = build_world("pure_rotation")
    img0 = base.render().image.astype(float)
    gt = base.truth().marks
    # gain scales the ideal intensities (the board at 25 -> 25 * 0.5)
    half = build_world("pure_rotation", overrides={"effects": {"gain": 0.5}}).render().image.astype(float)
    flat = (slice(10, 40), slice(10, 40))  # the table, grey 110
    assert img0[flat].mean() == pytest.approx(110, abs=0.5)
    assert half[flat].mean() == pytest.approx(55, abs=0.6)
    # noise: sigma as asked, zero mean, seeded
    w1 = build_world("pure_rotation", overrides={"effects": {"noise_sigma": 4.0}})
    n1 = w1.render().image.astype(float)
    d = n1[flat] - img0[flat]
    assert d.std() == pytest.approx(4.0, rel=0.15) and abs(d.mean()) < 0.6
    n1b = build_world("pure_rotation", overrides={"effects": {"noise_sigma": 4.0}}).render().image
    n2 = build_world("pure_rotation", overrides={"effects": {"noise_sigma": 4.0}}, seed=99).render().image
    assert np.array_equal(n1, n1b) and not np.array_equal(n1, n2)
    assert not np.array_equal(w1.render().image, n1)  # fresh noise every frame
    # blur spreads a mark: fewer saturated pixels, same centroid
    wb = build_world("pure_rotation", overrides={"effects": {"blur_sigma": 2.0}})
    b = wb.render().image.astype(float)
    assert (b > 230).sum() < (img0 > 230).sum()
    idx, cents = measured_centroids(wb)
    assert np.linalg.norm(cents - gt.centroid_px[idx], axis=1).max() < 0.1


def test_frames_are_drivers_frames_and_camera_protocol():
    world = build_world("pure_rotation")
    cam = world.camera
    assert isinstance(cam, Camera)
    f0 = cam.read()
    f1 = cam.read()
    assert isinstance(f0, Frame) and f0.image.dtype == np.uint8 and f0.image.shape == (480, 640)
    assert f0.encoding == "mono8" and f1.frame_id == f0.frame_id + 1
    assert f1.timestamp_ns - f0.timestamp_ns == cam.period_ns == round(1e9 / 60)
    assert f1.timestamp_ns == world.time_ns
    # without auto-advance no frame is returned until the world's clock reaches the next period
    cam.auto_advance = False
    assert cam.read() is None
    world.step(cam.period_ns * 1e-9)
    f2 = cam.read()
    assert f2 is not None and f2.frame_id == f1.frame_id + 1
    cam.stop()
    assert cam.read(timeout_s=0.0) is None


def test_bgr_encoding_and_red_laser():
    world = build_world("lines_laser_generic", overrides={"camera": {"encoding": "bgr8"}})
    f = world.render()
    assert f.encoding == "bgr8" and f.image.shape == (480, 640, 3)
    u, v = np.round(world.truth().laser.pixel).astype(int)
    b, g, r = f.image[v, u].astype(int)
    assert r > g and r > b and r >= 200


def test_invalid_camera_settings():
    K = CameraIntrinsics(800, 800, 320, 240, 640, 480)
    with pytest.raises(ValueError, match="encoding"):
        SyntheticCamera(K, encoding="rgb8")
    with pytest.raises(ValueError, match="fps"):
        SyntheticCamera(K, fps=0)
    with pytest.raises(ValueError, match="noise_sigma"):
        ImageEffects(noise_sigma=-1)


def test_texture_is_attached_to_the_faces():
    """The same object points show the same texture value from two viewpoints."""
    world = build_world("trihedron_textured_noisy", overrides={"effects": {"noise_sigma": 0.0, "blur_sigma": 0.0},
                                                              "laser": {"on": False}})
    rng = np.random.default_rng(0)
    P = np.column_stack([rng.uniform(0.02, 0.13, 200), rng.uniform(0.02, 0.13, 200), np.zeros(200)])  # on tri_z
    samples, inside = [], np.ones(len(P), bool)
    for T in (world.T_base_camera, world.T_base_goal):
        world.set_camera_pose(T)
        img = world.render().image.astype(np.float32)
        Tco = world.T_camera_object
        p = world.camera.project(P @ Tco[:3, :3].T + Tco[:3, 3]).astype(np.float32)
        inside &= (p[:, 0] > 2) & (p[:, 0] < 637) & (p[:, 1] > 2) & (p[:, 1] < 477)
        samples.append(cv2.remap(img, p[:, 0:1], p[:, 1:2], cv2.INTER_LINEAR).ravel())
    assert inside.sum() > 100
    a, b = samples[0][inside], samples[1][inside]
    assert a.std() > 5  # there is texture
    assert np.corrcoef(a, b)[0, 1] > 0.9
    assert np.corrcoef(a, rng.permutation(b))[0, 1] < 0.3


def test_monotonic_timestamps_option():
    import time
    world = build_world("pure_rotation", overrides={"camera": {"timestamps": "monotonic"}})
    t0 = time.monotonic_ns()
    f0, f1 = world.camera.read(), world.camera.read()
    assert t0 <= f0.timestamp_ns <= f1.timestamp_ns <= time.monotonic_ns()
    assert world.time_ns == world.camera.period_ns  # pacing still on the simulated clock


def test_convex_trihedron_edges():
    import tomllib
    from servocell.sim.scene import SCENES_DIR, scene_from_dict
    data = tomllib.loads((SCENES_DIR / "trihedron.toml").read_text())
    data["trihedron"]["concave"] = False
    scene = scene_from_dict(data, "convex.toml")
    K = CameraIntrinsics(800, 800, 320, 240, 640, 480)
    world = World(scene, SyntheticCamera(K))
    world.set_camera_pose(scene.T_object_goal)
    img = world.render().image
    g = world.truth()
    assert np.allclose(g.lines.directions_cam @ np.linalg.inv(world.T_camera_object)[:3, :3].T, -np.eye(3))
    for i in range(3):
        P, D = g.lines.points_cam[i], g.lines.directions_cam[i]
        p0, p1 = world.camera.project(np.array([P, P + 0.15 * D]))
        assert np.abs(_edge_offsets(img, g.lines.lines_px[i], p0, p1)).max() < 0.15
