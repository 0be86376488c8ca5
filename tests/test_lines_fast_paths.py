"""The lines path's per-frame implementations (issue 18) against the code paths before it
(impl="reference"), on the shipped scenarios: the same tracks, spots, orientations and commands."""

from __future__ import annotations

import numpy as np
import pytest

from servocell.servo.control import LawStatus
from servocell.servo.geometry import invert_T, rotation_from_thetau, thetau_from_rotation
from servocell.servo.line_laws import LineFeatures, LineLawConfig, LineServo
from servocell.servo.trihedron import trihedron_orientations
from servocell.sim.scenario import build_world
from servocell.tracking.laser_spot import EpipolarLine, LaserSpotDetector
from servocell.tracking.lines import TrihedronTracker

TRACK_TOL_PX = 1e-6  # the gradient of a smaller crop differs by float32 rounding only
SPOT_TOL_PX = 1e-6
TWIST_TOL = 1e-9


def _interp(T0, T1, s):
    D = invert_T(T0) @ T1
    T = np.eye(4)
    T[:3, :3] = rotation_from_thetau(s * thetau_from_rotation(D[:3, :3]))
    T[:3, 3] = s * D[:3, 3]
    return T0 @ T


def _frames(name, n=60, laser_off_at=None):
    """Renders from the goal towards the start; a blank frame (lost) and the last one again (resumed)."""
    world = build_world(name, auto_advance=False, record_history=False)
    world.laser.on()
    T_start = world.T_base_camera
    world.set_camera_pose(world.T_base_goal)
    gt = world.truth()
    ends = np.array([world.camera.project((p + ln.length * d)[None])[0]
                     for ln, p, d in zip(world.scene.lines, gt.lines.points_cam, gt.lines.directions_cam)])
    imgs = [world.render().image]
    for k in range(1, n + 1):
        if k == laser_off_at:
            world.laser.off()
        world.set_camera_pose(_interp(world.T_base_goal, T_start, k / n))
        imgs.append(world.render().image)
    imgs += [np.full_like(imgs[0], 20), imgs[-1]]
    return world, imgs, gt.junction_px, ends, gt.laser.epipolar_line


def _taught(world, imgs, J0, E0, epi):
    """What teaching gives at the goal: u*, h_bar*, s* (reference implementation)."""
    tr = TrihedronTracker(impl="reference")
    t = tr.initialise(imgs[0], J0, E0)
    o = trihedron_orientations(t.lines, t.junction, t.ends, world.camera.K, impl="reference")
    size = (imgs[0].shape[1], imgs[0].shape[0])
    s = LaserSpotDetector(EpipolarLine(epi), size, impl="reference").detect(imgs[0])
    assert t.ok and o.ok and s.found
    return o.u, o.h_bar, s.s


@pytest.mark.parametrize("name,activation", [("lines_laser_generic", "simultaneous"),
                                             ("lines_complex_motion", "sequential"),
                                             ("trihedron_textured_noisy", "simultaneous")])
def test_the_whole_lines_path_equals_the_reference(name, activation):
    world, imgs, J0, E0, epi = _frames(name, laser_off_at=45)
    K = world.camera.K
    size = (imgs[0].shape[1], imgs[0].shape[0])
    u_star, h_star, s_star = _taught(world, imgs, J0, E0, epi)
    cfg = LineLawConfig(laser_k=-150.0, activation=activation, rotation_done_deg=30.0, partial_pose_done=1.0)
    paths = {}
    for impl in ("fast", "reference"):
        tr = TrihedronTracker(impl=impl)
        assert tr.initialise(imgs[0], J0, E0).ok
        paths[impl] = (tr, LaserSpotDetector(EpipolarLine(epi), size, impl=impl),
                       LineServo(u_star, h_star, s_star, cfg, impl=impl))
    statuses, found = [], []
    for k, img in enumerate(imgs[1:], start=1):
        out = {}
        for impl, (tr, det, law) in paths.items():
            t = tr.update(img)
            s = det.detect(img)
            o = trihedron_orientations(t.lines, t.junction, t.ends, K, impl=impl)
            f = LineFeatures(o.u, o.h_bar, o.u_l, valid=o.ok, reason=o.reason, laser_s=s.s,
                             laser_confidence=s.confidence)
            out[impl] = (t, s, o, law.step(f, k * 16_666_667))
        (ta, sa, oa, ca), (tb, sb, ob, cb) = out["fast"], out["reference"]
        assert ta.ok == tb.ok and ta.reason == tb.reason, k
        if ta.ok:
            assert np.array_equal(ta.inliers, tb.inliers)
            assert np.abs(ta.junction - tb.junction).max() < TRACK_TOL_PX
            assert np.abs(ta.ends - tb.ends).max() < TRACK_TOL_PX
            assert np.abs(ta.lines[:, 2] - tb.lines[:, 2]).max() < TRACK_TOL_PX
            assert np.abs(ta.lines[:, :2] - tb.lines[:, :2]).max() < 1e-9
        assert sa.found == sb.found and sa.reason == sb.reason and sa.peak == pytest.approx(sb.peak, abs=1e-3)
        if sa.found:
            assert np.abs(sa.pixel - sb.pixel).max() < SPOT_TOL_PX and abs(sa.s - sb.s) < SPOT_TOL_PX
            assert sa.confidence == pytest.approx(sb.confidence, abs=1e-9)
        assert oa.ok == ob.ok and oa.reason == ob.reason
        assert np.abs(oa.u - ob.u).max() < 1e-9 and np.abs(oa.h_bar - ob.h_bar).max() < 1e-9
        assert ca.status == cb.status and ca.reason == cb.reason
        assert np.abs(ca.twist - cb.twist).max() < TWIST_TOL and np.all(np.isfinite(ca.twist))
        statuses.append(ca.status)
        found.append(sa.found)
    # the scenario exercised what it should: tracking, the spot lost with the laser off, a stop
    assert statuses.count(LawStatus.RUNNING) >= 25 and LawStatus.STOPPED in statuses
    assert any(found) and not all(found)


def test_the_end_search_outside_the_planned_crop_gets_a_crop_of_its_own():
    """No slack around the predicted far-end search: every frame's end search leaves its edge's crop
    and the extra crops give the same tracks as the reference."""
    world, imgs, J0, E0, _ = _frames("lines_laser_generic", n=20)
    fast, ref = TrihedronTracker(), TrihedronTracker(impl="reference")
    fast.END_SLACK_PX = -12.0
    fast.initialise(imgs[0], J0, E0)
    ref.initialise(imgs[0], J0, E0)
    extra = 0
    for img in imgs[1:-2]:
        a, b = fast.update(img), ref.update(img)
        assert a.ok and b.ok
        extra += len(fast._crops.crops) - 3
        assert np.abs(a.junction - b.junction).max() < TRACK_TOL_PX
        assert np.abs(a.ends - b.ends).max() < TRACK_TOL_PX
    assert extra >= 20


def test_frames_skipped_and_a_short_edge_give_the_reference_answer():
    world, imgs, J0, E0, _ = _frames("lines_complex_motion", n=30)
    fast, ref, whole = TrihedronTracker(), TrihedronTracker(impl="reference"), TrihedronTracker()
    whole.WINDOW = 1000  # no first search near the prediction: every line over +-search_px
    redone = []
    near = fast._nearest_peak

    def spy(grad, X, *a, **kw):
        redone.append(X.shape[0] if not kw.get("cache", True) else 0)
        return near(grad, X, *a, **kw)

    fast._nearest_peak = spy
    for tr in (fast, ref, whole):
        tr.initialise(imgs[0], J0, E0)
    for img in imgs[1:-2:4]:  # every 4th frame: the predictions are off by several px
        a, b, c = fast.update(img), ref.update(img), whole.update(img)
        assert a.ok == b.ok == c.ok and a.reason == b.reason
        if a.ok:
            assert np.abs(a.junction - b.junction).max() < TRACK_TOL_PX
            assert np.abs(a.ends - b.ends).max() < TRACK_TOL_PX
            assert np.array_equal(a.junction, c.junction) and np.array_equal(a.lines, c.lines)
    assert sum(redone) > 0  # some lines had their nearest step beyond the first window
    for tr in (fast, ref):  # an edge seen end-on: lost, with the same reason
        tr.E[1] = tr.J + np.array([6.0, 0.0])
        tr._prev_E = tr.E.copy()
        tr._prev_J = tr.J.copy()
    a, b = fast.update(imgs[-1]), ref.update(imgs[-1])
    assert not a.ok and a.reason == b.reason and "edge" in a.reason


def test_colour_frames_and_an_absent_spot():
    world, imgs, J0, E0, epi = _frames("lines_laser_generic", n=4)
    size = (imgs[0].shape[1], imgs[0].shape[0])
    fast = LaserSpotDetector(EpipolarLine(epi), size)
    ref = LaserSpotDetector(EpipolarLine(epi), size, impl="reference")
    bgr = np.dstack([imgs[2] // 2, imgs[2] // 3, imgs[2]])  # the spot is in the red channel
    a, b = fast.detect(bgr), ref.detect(bgr)
    assert a.found and b.found and np.abs(a.pixel - b.pixel).max() < SPOT_TOL_PX
    dark = np.full_like(imgs[0], 20)
    a, b = fast.detect(dark), ref.detect(dark)
    assert not a.found and not b.found and a.reason == b.reason and a.pixel is None
    # a line near the image's corner: the band's chunks at the border replicate it as the whole image's
    corner = EpipolarLine([1.0, 1.0, -30.0])  # x + y = 30
    a = LaserSpotDetector(corner, size).detect(imgs[2])
    b = LaserSpotDetector(corner, size, impl="reference").detect(imgs[2])
    assert a.found == b.found and a.peak == pytest.approx(b.peak, abs=1e-3)


def test_orientations_bad_data_same_reasons():
    K = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    rng = np.random.default_rng(5)
    J = np.array([320.0, 250.0])
    ends = J + np.array([[-60.0, 100.0], [130.0, 10.0], [-30.0, -120.0]])
    lines = []
    for E in ends:
        d = (E - J) / np.linalg.norm(E - J)
        n = np.array([-d[1], d[0]])
        lines.append([n[0], n[1], -n @ J])
    lines = np.array(lines)
    cases = [(lines, J, ends), (np.full((3, 3), np.nan), J, ends), (lines, J, np.repeat(J[None], 3, 0)),
             (np.zeros((3, 3)), J, ends), (lines[[0, 0, 2]], J, ends), (lines, J, ends[::-1])]
    for _ in range(30):
        cases.append((lines + rng.normal(0, [0.05, 0.05, 5.0], (3, 3)), J + rng.normal(0, 3, 2),
                      ends + rng.normal(0, 5, (3, 2))))
    oks = 0
    for ln, j, e in cases:
        for concave in (True, False):
            a = trihedron_orientations(ln, j, e, K, concave=concave)
            b = trihedron_orientations(ln, j, e, K, concave=concave, impl="reference")
            assert a.ok == b.ok and a.reason == b.reason
            assert np.abs(a.u - b.u).max() < 1e-12 and np.abs(a.h_bar - b.h_bar).max() < 1e-12
            assert np.abs(a.u_l - b.u_l).max() < 1e-12
            oks += a.ok
    assert 0 < oks < 2 * len(cases)


@pytest.mark.parametrize("cfg", [dict(activation="sequential"), dict(activation="simultaneous"),
                                 dict(translation_law="general", h_hat=(0.4, 0.5, 0.6)),
                                 dict(use_laser=False)])
def test_line_law_steps_equal_the_reference(cfg):
    rng = np.random.default_rng(11)
    U0 = np.linalg.qr(rng.normal(size=(3, 3)))[0].T
    H0 = np.linalg.qr(rng.normal(size=(3, 3)))[0].T
    config = LineLawConfig(laser_k=-120.0, rotation_done_deg=40.0, partial_pose_done=2.0, **cfg)
    laws = [LineServo(U0, H0, 3.0, config, impl=impl) for impl in ("fast", "reference")]
    for k in range(300):
        a = max(0.0, 1.0 - k / 150)  # errors shrink to 0: every phase, then convergence
        u = U0 + a * 0.3 * rng.normal(size=(3, 3)) + 1e-5 * rng.normal(size=(3, 3))
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        h = H0 + a * 0.3 * rng.normal(size=(3, 3)) + 1e-6 * rng.normal(size=(3, 3))
        h /= np.linalg.norm(h, axis=1, keepdims=True)
        dropout = k in (200, 201, 240, 241, 242, 243, 244)
        s = None if dropout else 3.0 + a * 20 * rng.normal() + 0.01 * rng.normal()
        f = LineFeatures(u, h, u_l=np.array([0.1, 0.0, 0.995]), laser_s=s,
                         laser_confidence=rng.uniform(0.6, 1.0), valid=k != 50, reason="test")
        ca, cb = (law.step(f, k * 16_666_667) for law in laws)
        assert ca.status == cb.status and ca.reason == cb.reason, k
        assert np.abs(ca.twist - cb.twist).max() < 1e-12
        assert ca.error.shape == cb.error.shape
        assert np.allclose(ca.error, cb.error, rtol=0, atol=1e-12, equal_nan=True)
        for key, v in cb.info.items():
            assert ca.info[key] == v or (isinstance(v, float) and (np.isnan(v) and np.isnan(ca.info[key])
                                                                   or abs(ca.info[key] - v) < 1e-12)), key
        if cb.status is LawStatus.STOPPED and k > 50:
            laws = [LineServo(U0, H0, 3.0, config, impl=impl) for impl in ("fast", "reference")]


def test_impl_names_are_checked():
    with pytest.raises(ValueError, match="impl"):
        LaserSpotDetector(EpipolarLine([0.6, -0.8, 28.5]), (640, 480), impl="gpu")
    with pytest.raises(ValueError, match="impl"):
        trihedron_orientations(np.eye(3), [0, 0], np.zeros((3, 2)), np.eye(3), impl="gpu")
    with pytest.raises(ValueError, match="impl"):
        LineServo(np.eye(3), np.eye(3), 0.0, LineLawConfig(laser_k=1.0), impl="gpu")
