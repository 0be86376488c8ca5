"""Simulated laser: the Laser protocol, ray casting, the spot on the analytic epipolar line."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from servocell.drivers.interfaces import Laser, LaserStatus
from servocell.servo.geometry import T_from_thetau
from servocell.sim.laser import SimLaser
from servocell.sim.scenario import build_world


def spot_centroid(world) -> np.ndarray:
    """Centroid of (image with laser - image without) around the brightest difference."""
    on = world.render().image.astype(float)
    world.laser.off()
    off = world.render().image.astype(float)
    world.laser.on()
    D = on - off
    v, u = np.unravel_index(np.argmax(D), D.shape)
    r = 7
    P = D[v - r:v + r + 1, u - r:u + r + 1]
    ys, xs = np.mgrid[v - r:v + r + 1, u - r:u + r + 1]
    return np.array([(P * xs).sum() / P.sum(), (P * ys).sum() / P.sum()])


def test_protocol_on_off_state_and_gone():
    t = [0]
    lz = SimLaser(clock=lambda: t[0])
    assert isinstance(lz, Laser)
    assert lz.state().status is LaserStatus.OFF
    t[0] = 5
    assert lz.on() and lz.state() .status is LaserStatus.ON and lz.state().timestamp_ns == 5
    t[0] = 9
    assert lz.off() and lz.state().status is LaserStatus.OFF and lz.state().timestamp_ns == 9
    lz.gone()
    assert lz.state().status is LaserStatus.GONE and not lz.on() and not lz.is_on
    lz.gone(False)
    assert lz.on() and lz.is_on


def test_bad_ray_rejected():
    with pytest.raises(ValueError, match="direction"):
        SimLaser(direction=(0, 0, 0))
    with pytest.raises(ValueError, match="spot_sigma"):
        SimLaser(spot_sigma_px=0)


def test_laser_state_follows_world_clock():
    w = build_world("lines_laser_generic")
    w.step(0.1)
    w.laser.off()
    assert w.laser.state().timestamp_ns == w.time_ns == 100_000_000


def test_rendered_spot_at_ground_truth_and_on_epipolar_line():
    w = build_world("lines_laser_generic", overrides={"laser": {"spot_peak": 40.0}})
    lt = w.truth().laser
    assert lt.visible and lt.face == "tri_x"
    c = spot_centroid(w)
    assert np.linalg.norm(c - lt.pixel) < 0.1
    a, b, cc = lt.epipolar_line
    assert abs(a * c[0] + b * c[1] + cc) < 0.1
    # the hit point is on the ray and on the face's plane (x = 0 in the object frame)
    s = (lt.hit_cam - w.laser.origin) @ w.laser.direction
    assert np.allclose(w.laser.origin + s * w.laser.direction, lt.hit_cam, atol=1e-12)
    X_obj = np.linalg.inv(w.T_camera_object) @ np.append(lt.hit_cam, 1.0)
    assert abs(X_obj[0]) < 1e-9 and lt.depth == pytest.approx(lt.hit_cam[2])


@settings(max_examples=25, deadline=None)
@given(t=st.lists(st.floats(-0.08, 0.08), min_size=3, max_size=3),
       r=st.lists(st.floats(-15.0, 15.0), min_size=3, max_size=3))
def test_spot_always_on_the_same_epipolar_line(t, r):
    """Whatever the pose (and so the surface and depth hit), the spot lies on one fixed image line."""
    w = build_world("lines_laser_generic", overrides={"start": {"translation": t, "rotation_deg": r}})
    lt = w.truth().laser
    line = w.laser.epipolar_line(w.camera.K)
    assert np.allclose(lt.epipolar_line, line)
    if lt.pixel is not None:
        assert abs(line[:2] @ lt.pixel + line[2]) < 1e-6


def test_spot_rendered_on_line_at_several_depths_and_moves_monotonically():
    # a dim spot (no saturation at 255, which would clip it asymmetrically near a face edge)
    w = build_world("lines_laser_generic", overrides={"start": {"translation": [0, 0, 0], "rotation_deg": [0, 0, 0]},
                                                      "laser": {"spot_peak": 40.0}})
    line = w.laser.epipolar_line(w.camera.K)
    T0 = w.T_base_camera
    pos = []
    for dz in (-0.15, -0.05, 0.05, 0.12):  # move along the optical axis
        w.set_camera_pose(T0 @ T_from_thetau(np.array([0, 0, dz]), np.zeros(3)))
        lt = w.truth().laser
        assert lt.visible and lt.face == "tri_z"
        c = spot_centroid(w)
        assert abs(line[:2] @ c + line[2]) < 0.1 and np.linalg.norm(c - lt.pixel) < 0.1
        pos.append(np.array([-line[1], line[0]]) @ c)  # abscissa along the line
    assert np.all(np.diff(pos) > 0) or np.all(np.diff(pos) < 0)


def test_epipolar_line_is_the_image_of_the_ray():
    lz = SimLaser(origin=(0.04, 0.03, 0.0), direction=(-0.06, -0.01, 1.0))
    K = np.array([[800.0, 0, 320], [0, 790.0, 240], [0, 0, 1]])
    line = lz.epipolar_line(K)
    for z in (0.2, 0.5, 1.0, 3.0, 100.0):
        X = lz.point_at_depth(z)
        p = K @ (X / X[2])
        assert abs(line @ p) < 1e-9
    # a ray through the optical centre images to a point: no line
    assert SimLaser(origin=(0, 0, 0), direction=(0.1, 0, 1)).epipolar_line(K) is None


def test_no_spot_when_off_behind_or_occluded():
    w = build_world("lines_laser_generic")
    w.laser.off()
    assert not w.truth().laser.visible
    img_off = w.render().image
    # with the laser off, the frame equals a scene without laser at all
    lz, w.laser = w.laser, None
    assert np.array_equal(w.render().image, img_off)
    w.laser = lz
    # a ray pointing away from the scene hits nothing
    w.laser.on()
    w.laser.direction = np.array([0.0, 0.0, -1.0])
    lt = w.truth().laser
    assert lt.hit_cam is None and not lt.visible
    # a hit the camera cannot see: the ray leaves from 30 cm beside the camera, behind a face
    w2 = build_world("lines_laser_generic")
    w2.laser.origin = np.array([0.3, 0.0, 0.0])
    w2.laser.direction = np.array([0.0, 0.0, 1.0])
    found = False
    for ox in np.linspace(-0.4, 0.4, 33):
        for oy in np.linspace(-0.4, 0.4, 33):
            w2.laser.origin = np.array([ox, oy, 0.3])
            lt = w2.truth().laser
            if lt.hit_cam is not None and lt.pixel is not None and not lt.visible:
                found = True
                break
        if found:
            break
    assert found
    on = w2.render().image
    w2.laser.off()
    assert np.array_equal(on, w2.render().image)  # hidden spot: not drawn


def test_beam_link_carries_the_firmware_switch_to_another_reader():
    import pytest

    from servocell.drivers.laser import SerialLaser
    from servocell.sim.laser import LaserBeamLink
    from servocell.sim.laser_firmware import LaserFirmwareEmulator

    beam = LaserBeamLink()
    reader = LaserBeamLink(beam.path)  # as the camera node's process attaches
    try:
        with LaserFirmwareEmulator(beam) as fw:
            laser = SerialLaser(fw.link)
            try:
                assert not reader.is_on
                assert laser.on()
                assert reader.is_on
                assert laser.off()
                assert not reader.is_on
            finally:
                laser.close()
    finally:
        reader.close()
        beam.close()
    with pytest.raises(ValueError, match="no laser link"):
        LaserBeamLink(beam.path)  # removed by its owner
