"""tracking.lines (moving edges on the trihedron) and tracking.laser_spot against the renderer's
ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from servocell.sim.scenario import build_world
from servocell.servo.geometry import invert_T, rotation_from_thetau, thetau_from_rotation
from servocell.tracking.laser_spot import EpipolarLine, LaserSpotDetector
from servocell.tracking.lines import TrihedronTracker


def _interp(T0, T1, s):
    D = invert_T(T0) @ T1
    T = np.eye(4)
    T[:3, :3] = rotation_from_thetau(s * thetau_from_rotation(D[:3, :3]))
    T[:3, 3] = s * D[:3, 3]
    return T0 @ T


def _segments(world):
    gt = world.truth()
    ends = np.array([world.camera.project((p + ln.length * d)[None])[0]
                     for ln, p, d in zip(world.scene.lines, gt.lines.points_cam, gt.lines.directions_cam)])
    return gt, ends


def _line_error_px(line, gt_line, J, E):
    """Max distance of the true segment's end points to the fitted line (px)."""
    return max(abs(line[:2] @ J + line[2]), abs(line[:2] @ E + line[2]))


@pytest.mark.parametrize("name,frames,tol", [("lines_laser_generic", 60, 0.15), ("lines_complex_motion", 60, 0.5),
                                              ("trihedron_textured_noisy", 40, 0.3)])
def test_tracker_follows_the_edges_from_goal_to_start(name, frames, tol):
    world = build_world(name)
    T_start = world.T_base_camera
    world.set_camera_pose(world.T_base_goal)
    gt, ends = _segments(world)
    rng = np.random.default_rng(0)
    tr = TrihedronTracker()
    st = tr.initialise(world.render().image, gt.junction_px + rng.normal(0, 2, 2), ends + rng.normal(0, 3, (3, 2)))
    assert st.ok, st.reason
    worst_j = worst_l = 0.0
    for k in range(1, frames + 1):
        world.set_camera_pose(_interp(world.T_base_goal, T_start, k / frames))
        st = tr.update(world.render().image)
        assert st.ok, (k, st.reason)
        gt, ends = _segments(world)
        worst_j = max(worst_j, float(np.linalg.norm(st.junction - gt.junction_px)))
        for i in range(3):  # each tracked line is the right edge (no swap) and on it
            worst_l = max(worst_l, _line_error_px(st.lines[i], gt.lines.lines_px[i], gt.junction_px, ends[i]))
    assert worst_j < 2 * tol and worst_l < 2 * tol + 0.5, (worst_j, worst_l)
    assert np.linalg.norm(st.junction - gt.junction_px) < tol


def test_tracker_reports_a_lost_edge_instead_of_guessing():
    world = build_world("lines_laser_generic")
    world.set_camera_pose(world.T_base_goal)
    gt, ends = _segments(world)
    tr = TrihedronTracker()
    img = world.render().image
    assert tr.initialise(img, gt.junction_px, ends).ok
    blank = np.full_like(img, 20)
    st = tr.update(blank)
    assert not st.ok and "edge" in st.reason and np.all(np.isnan(st.lines))
    st = tr.update(img)  # the last good state was kept: tracking resumes
    assert st.ok


def test_laser_spot_on_the_epipolar_line_and_absent_spot():
    world = build_world("lines_laser_generic")
    T_start = world.T_base_camera
    gt = world.truth()
    epi = EpipolarLine(gt.laser.epipolar_line)
    det = LaserSpotDetector(epi, (640, 480))
    for k in (0, 40, 80, 120):
        world.set_camera_pose(_interp(world.T_base_goal, T_start, k / 120))
        gt = world.truth()
        r = det.detect(world.render().image)
        assert gt.laser.visible and r.found and r.confidence > 0.9
        assert np.linalg.norm(r.pixel - gt.laser.pixel) < 0.6
        assert abs(r.s - epi.s_of(gt.laser.pixel)) < 0.6
    world.set_camera_pose(world.T_base_goal)
    r = det.detect(world.render().image)
    assert abs(r.s - epi.s_of(world.truth().laser.pixel)) < 0.1  # at the goal: the reference s*
    world.laser.off()
    r = det.detect(world.render().image)
    assert not r.found and r.s is None and r.pixel is None and "no spot" in r.reason


def test_spot_off_the_band_is_not_taken():
    world = build_world("lines_laser_generic")
    world.set_camera_pose(world.T_base_goal)
    gt = world.truth()
    l = gt.laser.epipolar_line.copy()
    l[2] -= 15.0  # a line 15 px away from the real one
    det = LaserSpotDetector(EpipolarLine(l), (640, 480))
    r = det.detect(world.render().image)
    assert not r.found


def test_textured_noisy_laser_off_reports_absent():
    world = build_world("trihedron_textured_noisy")
    det = LaserSpotDetector(EpipolarLine(world.truth().laser.epipolar_line), (640, 480))
    assert det.detect(world.render().image).found
    world.laser.off()
    for _ in range(3):
        assert not det.detect(world.render().image).found


def test_spot_tracker_holds_a_jump_until_it_persists():
    from servocell.tracking.laser_spot import SpotResult, SpotTracker

    class Scripted:
        def __init__(self, s_values):
            self.s = list(s_values)

        def detect(self, image):
            s = self.s.pop(0)
            if s is None:
                return SpotResult(False, None, None, 0.0, 0.0, "no spot")
            return SpotResult(True, np.array([s, 0.0]), s, 1.0, 50.0)

    # 10 -> 11 (follows), a one-frame jump to -150 (held), back to 11.5 (follows), then a real move to
    # -150 seen three frames in a row: accepted on the third
    tr = SpotTracker(Scripted([10.0, 11.0, -150.0, 11.5, None, -150.0, -150.5, -150.2, -149.9]), jump_px=25.0,
                     confirm_frames=3)
    got = [tr.update(None) for _ in range(9)]
    assert [r.found for r in got] == [True, True, False, True, False, False, False, True, True]
    assert "jump of -161.0 px" in got[2].reason and got[3].s == 11.5 and got[7].s == -150.2
    assert tr.rejected == 3


@pytest.mark.parametrize("name", ["lines_laser_generic", "lines_pure_rotation", "lines_pure_translation",
                                  "lines_complex_motion", "trihedron_textured_noisy"])
def test_the_trihedron_is_found_without_clicks_at_the_goal(name):
    from servocell.tracking.trihedron_detect import find_trihedron

    w = build_world(name, auto_advance=False, record_history=False)
    w.set_camera_pose(w.T_base_goal)
    img = w.render().image
    d = find_trihedron(img)
    assert d.ok, d.reason
    gt = w.truth()
    assert np.linalg.norm(d.junction - gt.junction_px) < 0.5
    tr = TrihedronTracker().initialise(img, d.junction, d.ends)
    assert tr.ok and np.linalg.norm(tr.junction - gt.junction_px) < 0.2


def test_trihedron_finder_refuses_scenes_without_one():
    from servocell.tracking.trihedron_detect import find_trihedron

    for name in ("pure_rotation", "calibration_board"):  # board12 squares, a ChArUco board: no Y junction
        img = build_world(name, auto_advance=False, record_history=False).render().image
        d = find_trihedron(img)
        assert not d.ok and "no Y junction" in d.reason and d.junction is None
    d = find_trihedron(np.zeros((480, 640), np.uint8))
    assert not d.ok and "straight edges" in d.reason


# --- the fast edge sampling / line fit against the code path before issue 18 -------------------------

TRACK_TOL_PX = 1e-6  # same products in another order, closed-form vs LAPACK eigenvector: rounding only


@pytest.mark.parametrize("name", ["lines_laser_generic", "lines_complex_motion", "trihedron_textured_noisy"])
def test_fast_tracker_equals_the_reference_path(name):
    world = build_world(name)
    T_start = world.T_base_camera
    world.set_camera_pose(world.T_base_goal)
    gt, ends = _segments(world)
    rng = np.random.default_rng(1)
    J0, E0 = gt.junction_px + rng.normal(0, 2, 2), ends + rng.normal(0, 3, (3, 2))
    imgs = [world.render().image]
    for k in range(1, 61):  # as test_tracker_follows_the_edges_from_goal_to_start
        world.set_camera_pose(_interp(world.T_base_goal, T_start, k / 60))
        imgs.append(world.render().image)
    imgs.append(np.full_like(imgs[0], 20))  # lost, then resumed
    imgs.append(imgs[-2])
    fast, ref = TrihedronTracker(), TrihedronTracker(impl="reference")
    a, b = fast.initialise(imgs[0], J0, E0), ref.initialise(imgs[0], J0, E0)
    assert a.ok and b.ok
    assert np.allclose(fast.contrast, ref.contrast, rtol=0, atol=1e-6)
    oks = []
    for img in imgs[1:]:
        a, b = fast.update(img), ref.update(img)
        assert a.ok == b.ok and a.reason == b.reason
        oks.append(a.ok)
        if a.ok:
            assert np.array_equal(a.inliers, b.inliers)
            assert np.allclose(a.junction, b.junction, rtol=0, atol=TRACK_TOL_PX)
            assert np.allclose(a.ends, b.ends, rtol=0, atol=TRACK_TOL_PX)
            assert np.allclose(a.lines[:, 2], b.lines[:, 2], rtol=0, atol=TRACK_TOL_PX)
            assert np.allclose(a.lines[:, :2], b.lines[:, :2], rtol=0, atol=1e-9)
            for p, q in zip(a.points, b.points):
                assert p.shape == q.shape and np.allclose(p, q, rtol=0, atol=TRACK_TOL_PX)
    assert sum(oks) >= 60 and not oks[-2] and oks[-1]


def test_closed_form_axis_is_the_eigh_one():
    from servocell.tracking.lines import _smallest_axis

    rng = np.random.default_rng(3)
    for _ in range(200):
        A = rng.normal(size=(2, 2)) * rng.uniform(0.01, 100)
        C = A @ A.T + np.diag(rng.uniform(0, 1, 2)) * rng.choice([0.0, 1.0])
        n = _smallest_axis(C)
        v = np.linalg.eigh(C)[1][:, 0]
        assert abs(np.linalg.norm(n) - 1) < 1e-12
        assert abs(abs(n @ v) - 1) < 1e-9 or np.isclose(*np.linalg.eigvalsh(C), rtol=1e-9)
    n = _smallest_axis(np.diag([5.0, 1.0]))  # principal axis x: the normal is y
    assert np.allclose(np.abs(n), [0, 1])


def test_tracker_impl_is_checked():
    with pytest.raises(ValueError, match="impl"):
        TrihedronTracker(impl="numba")
