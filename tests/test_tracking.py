"""tracking: blob centroids against the renderer's ground truth, matching, frame-to-frame tracking."""

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from servocell.servo.control import ConvergenceCriterion
from servocell.sim.scenario import build_world
from servocell.tracking.blobs import BlobParams, detect_blobs
from servocell.tracking.marks import MarkTracker, MatchError, match_marks


def _errors(found, truth):
    D = np.linalg.norm(found[:, None] - truth[None], axis=2)
    r, c = linear_sum_assignment(D)
    return D[r, c]


@pytest.mark.parametrize("scenario", ["generic_displacement", "planar", "board12_noisy"])
def test_blob_centroids_match_ground_truth(scenario):
    w = build_world(scenario)
    frame = w.camera.read()
    gt = w.truth().marks
    blobs = detect_blobs(frame.image)
    truth = gt.centroid_px[gt.visible & gt.in_image]
    assert len(blobs) == len(truth)
    err = _errors(blobs.centroids, truth)
    limit = 0.1 if scenario != "board12_noisy" else 0.3  # noise, blur and lens distortion there
    assert err.max() < limit, err


def test_blob_detector_ignores_flat_images_and_streaks():
    img = np.full((120, 160), 100, np.uint8)
    assert len(detect_blobs(img)) == 0
    img[60, 10:150] = 255  # a one-pixel line: fails the fill / aspect tests
    img[20:28, 20:28] = 255  # a square blob
    b = detect_blobs(img, BlobParams(threshold=180))
    assert len(b) == 1 and np.allclose(b.centroids[0], [23.5, 23.5], atol=0.05)
    with pytest.raises(ValueError, match="8-bit"):
        detect_blobs(img.astype(np.float32))


def _teach_and_view(scenario, T_goal_cam=None):
    w = build_world(scenario)
    T_start = w.T_base_camera
    w.set_camera_pose(w.T_base_goal)
    desired = detect_blobs(w.render().image).centroids
    ids_d = np.linalg.norm(desired[:, None] - w.truth().marks.centroid_px[None], axis=2).argmin(1)
    w.set_camera_pose(T_start if T_goal_cam is None else w.T_base_goal @ T_goal_cam)
    current = detect_blobs(w.render().image).centroids
    ids_c = np.linalg.norm(current[:, None] - w.truth().marks.centroid_px[None], axis=2).argmin(1)
    return desired, ids_d, current, ids_c, w


@pytest.mark.parametrize("scenario", ["pure_rotation", "planar"])
def test_static_matching_is_right_where_it_applies(scenario):
    desired, ids_d, current, ids_c, _ = _teach_and_view(scenario)
    res = match_marks(desired, current)
    ok = res.index >= 0
    assert ok.sum() == len(desired)
    assert np.array_equal(ids_d[ok], ids_c[res.index[ok]])


def test_static_matching_refuses_a_symmetric_layout():
    g = np.array([[x, y] for x in (100.0, 200.0, 300.0) for y in (100.0, 200.0, 300.0)])
    c = g[:, ::-1].copy()  # the same grid: every 90 deg rotation explains it
    with pytest.raises(MatchError, match="ambiguous"):
        match_marks(g, c)
    with pytest.raises(MatchError, match="at least 4"):
        match_marks(g[:3], c)


def test_tracker_follows_a_motion_and_reports_lost_and_refound():
    w = build_world("generic_displacement")
    T_start = w.T_base_camera
    w.set_camera_pose(w.T_base_goal)
    desired = detect_blobs(w.render().image).centroids
    ids = np.linalg.norm(desired[:, None] - w.truth().marks.centroid_px[None], axis=2).argmin(1)
    tr = MarkTracker(desired)
    tr.start_at(desired)
    from servocell.sim.devices.world_camera import interpolate_pose as _interpolate

    for k in range(1, 61):
        w.set_camera_pose(_interpolate(w.T_base_goal, T_start, k / 60))
        st = tr.update(detect_blobs(w.render().image).centroids)
        truth = w.truth().marks.centroid_px[ids]
        assert st.tracked.all()
        assert np.abs(st.points - truth).max() < 0.1  # never a swap: each mark on its own truth
    blobs = detect_blobs(w.render().image).centroids
    hidden = np.linalg.norm(blobs - st.points[3], axis=1).argmin()
    st = tr.update(np.delete(blobs, hidden, axis=0))
    assert st.lost == [3] and np.isnan(st.points[3]).all()
    st = tr.update(blobs)
    assert st.refound == [3] and np.allclose(st.points[3], blobs[hidden])


def test_tracker_never_swaps_two_marks_that_meet():
    desired = np.array([[100.0, 100.0], [140.0, 100.0], [300.0, 300.0], [50.0, 300.0]])
    tr = MarkTracker(desired, gate_px=15.0, ambiguity_ratio=1.5)
    tr.start_at(desired)
    # marks 0 and 1 move towards each other until only one blob is seen between them
    pos = desired.copy()
    for _ in range(6):
        pos[0, 0] += 3
        pos[1, 0] -= 3
        st = tr.update(pos)
    merged = np.array([[120.0, 100.0], pos[2], pos[3]])
    st = tr.update(merged)
    assert not st.tracked[0] and not st.tracked[1]  # neither mark claims the ambiguous blob
    assert set(st.ambiguous) <= {0, 1} and st.tracked[2] and st.tracked[3]


def test_convergence_criterion_averages_noise_out_but_not_bias():
    rng = np.random.default_rng(0)
    crit = ConvergenceCriterion(0.2, frames=20)
    hits = [crit.update(rng.normal(0, 0.3, (12, 2))) for _ in range(40)]  # noise only: mean norm 0.37
    assert hits[-1] and not hits[0]
    crit = ConvergenceCriterion(0.2, frames=20)
    hits = [crit.update(rng.normal(0, 0.3, (12, 2)) + [0.3, 0.0]) for _ in range(40)]  # a 0.3 px offset
    assert not any(hits)


def test_merged_blobs_are_taught_and_given_to_no_mark():
    """A blob twice the usual area is two marks merged: its centroid is neither mark, so no mark
    gets it (reported in ``merged``); the next frame where the marks are apart they are re-found."""
    from servocell.tracking.marks import merged_blobs

    assert merged_blobs([100, 110, 95, 230, 105]).tolist() == [False, False, False, True, False]
    assert not merged_blobs([100, 200]).any()  # too few blobs to know the usual area
    desired = np.array([[100.0, 100.0], [200.0, 100.0], [300.0, 100.0], [150.0, 200.0]])
    tr = MarkTracker(desired)
    tr.start_at(desired)
    # marks 1 and 2 (moved together) make one big blob midway
    blobs = np.array([[100.0, 100.0], [204.0, 100.0], [150.0, 200.0]])
    st = tr.update(blobs, np.array([100.0, 240.0, 105.0]))
    assert st.merged == [1]
    assert np.isnan(st.points[1]).all() and np.isnan(st.points[2]).all()
    assert np.allclose(st.points[[0, 3]], desired[[0, 3]])
    st = tr.update(desired, np.full(4, 100.0))
    assert st.tracked.all() and sorted(st.refound) == [1, 2]
    with pytest.raises(ValueError, match="3 areas for 4 blobs"):
        tr.update(desired, np.full(3, 100.0))
