"""The synthetic camera's fast path (renderer="fast", the default for untextured scenes) against the
reference renderer: the same images on the shipped scenes, at random poses around each scenario's
start and goal, at 640x480 and at the fast cell's 320x240, and the same mark centroids."""

from __future__ import annotations

import numpy as np
import pytest
from servocell.servo.geometry import T_from_thetau
from servocell.sim.camera import SyntheticCamera
from servocell.sim.scenario import build_world, list_scenarios
from servocell.tracking.blobs import detect_blobs

PIXEL_TOL = 1e-3  # grey levels, on the float image (in practice 0: the same arithmetic)
CENTROID_TOL_PX = 0.01

UNTEXTURED = [n for n in list_scenarios() if n not in ("calibration_board", "trihedron_textured_noisy")]
HALF = {"camera": {"fx": 400.0, "fy": 400.0, "cx": 160.0, "cy": 120.0, "width": 320, "height": 240}}


def _poses(world, n: int, seed: int) -> list[np.ndarray]:
    """n camera poses (base frame) between start and goal, each jittered by ~2 cm and ~6 deg."""
    rng = np.random.default_rng(seed)
    T0, T1 = world.T_base_camera.copy(), world.T_base_goal
    out = []
    for k in range(n):
        T = T0 if k % 2 == 0 else T1
        out.append(T @ T_from_thetau(rng.normal(0.0, 0.02, 3), rng.normal(0.0, 0.1, 3)))
    return out


def _both(world) -> tuple[np.ndarray, np.ndarray]:
    cam = world.camera
    T = world.T_camera_object
    cam.renderer = "reference"
    ref = cam.render_ideal(world.scene, T).copy()
    cam.renderer = "fast"
    return ref, cam.render_ideal(world.scene, T).copy()


@pytest.mark.parametrize("name", UNTEXTURED)
def test_fast_path_renders_the_reference_image(name):
    world = build_world(name, auto_advance=False, record_history=False)
    differs = 0
    for T in _poses(world, 8, seed=sum(map(ord, name))):
        world.set_camera_pose(T)
        ref, fast = _both(world)
        assert ref.shape == fast.shape
        assert np.abs(ref - fast).max() <= PIXEL_TOL, name
        differs += not np.array_equal(ref, np.full_like(ref, ref.flat[0]))
    assert differs >= 4  # the poses see the scene (not a blank image)


@pytest.mark.parametrize(
    "name", ["pure_rotation", "generic_displacement", "board12_occlusion", "board12_partial", "points_cloud"]
)
def test_fast_path_at_320x240_and_its_mark_centroids(name):
    world = build_world(name, overrides=HALF, auto_advance=False, record_history=False)
    assert world.camera.intrinsics.width == 320
    n_marks = 0
    for T in _poses(world, 6, seed=7):
        world.set_camera_pose(T)
        ref, fast = _both(world)
        assert np.abs(ref - fast).max() <= PIXEL_TOL
        a = detect_blobs(np.clip(np.rint(ref), 0, 255).astype(np.uint8)).centroids
        b = detect_blobs(np.clip(np.rint(fast), 0, 255).astype(np.uint8)).centroids
        assert a.shape == b.shape
        if len(a):
            assert np.abs(a - b).max() <= CENTROID_TOL_PX
        n_marks += len(a)
    assert n_marks >= 12  # marks were found and compared


def test_fast_path_with_distortion_and_effects_gives_the_same_frame():
    """The whole frame (distortion remap, gain, blur; noise off: it draws from the camera's generator)."""
    ov = {"effects": {"noise_sigma": 0.0}}
    world = build_world("board12_noisy", overrides=ov, auto_advance=False, record_history=False)
    assert world.camera.intrinsics.has_distortion and world.camera.effects.blur_sigma > 0
    for T in _poses(world, 4, seed=3):
        world.set_camera_pose(T)
        cam = world.camera
        cam.renderer = "reference"
        ref = cam.render(world.scene, world.T_camera_object).astype(int)
        cam.renderer = "fast"
        fast = cam.render(world.scene, world.T_camera_object).astype(int)
        assert np.abs(ref - fast).max() == 0


def test_edge_on_faces_and_faces_across_the_image_border():
    """Poses that exercise the fallbacks: a block's side seen almost edge-on (a thin sliver: every
    pixel of its box), the board cut by the image border (clipped by the frustum), marks half out."""
    world = build_world("pure_rotation", auto_advance=False, record_history=False)
    T1 = world.T_base_goal
    for shift, tilt in (
        ([0.0, 0.0, 0.0], [0.0, 0.0, 0.0]),
        ([0.16, 0.0, 0.0], [0.0, 0.0, 0.0]),
        ([0.12, 0.1, -0.25], [0.0, 0.0, 0.3]),
        ([-0.3, 0.0, -0.1], [0.0, -0.5, 0.0]),
        ([0.0, 0.35, 0.2], [0.6, 0.0, 0.0]),
    ):
        world.set_camera_pose(T1 @ T_from_thetau(np.array(shift), np.array(tilt)))
        ref, fast = _both(world)
        assert np.abs(ref - fast).max() <= PIXEL_TOL, (shift, tilt)


def test_textured_scenes_use_the_reference_and_the_option_is_checked():
    world = build_world(
        "trihedron_textured_noisy",
        overrides={"effects": {"noise_sigma": 0.0}},
        auto_advance=False,
        record_history=False,
    )
    ref, fast = _both(world)  # the fast path hands textured faces to the reference
    assert np.array_equal(ref, fast)
    with pytest.raises(ValueError, match="renderer must be one of fast, reference"):
        SyntheticCamera(world.camera.intrinsics, renderer="quick")
