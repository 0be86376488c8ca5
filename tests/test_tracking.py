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
    # an error sweeping through zero within the window (an overshoot) averages to nothing as a whole
    crit = ConvergenceCriterion(0.3, frames=20)
    sweep = [crit.update(np.tile([[0.14 * (k - 9.5), 0.0]], (12, 1))) for k in range(20)]  # -1.33 .. +1.33 px
    assert crit.averaged_error < 0.3 and not sweep[-1]


def test_convergence_criterion_equals_its_definition_with_unseen_features():
    # the ring of sums (servo.control) against the definition written with nanmean, on windows with
    # features unseen in some frames and one unseen in all of them, over a window that wraps around
    import warnings

    def mean_norm(stack):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            norms = np.linalg.norm(np.nanmean(stack, axis=0), axis=1)
        return float(np.nanmean(norms)) if np.any(np.isfinite(norms)) else float("inf")

    rng = np.random.default_rng(5)
    for frames in (1, 3, 20):
        crit, window = ConvergenceCriterion(0.25, frames=frames), []
        for k in range(3 * frames + 7):
            e = rng.normal(0, 0.3, (9, 2)) * (1.0 + (k % 5 == 0))
            e[rng.random(9) < 0.2] = np.nan
            e[4] = np.nan  # never seen
            window = (window + [e])[-frames:]
            hit = crit.update(e)
            if len(window) < frames:
                assert not hit and crit.averaged_error == np.inf
                continue
            stack, half = np.stack(window), frames // 2
            assert crit.averaged_error == pytest.approx(mean_norm(stack), rel=1e-12)
            expect = mean_norm(stack) < 0.25 and (half < 2 or max(mean_norm(stack[:half]), mean_norm(stack[half:])) < 0.25)
            assert hit == expect, (frames, k)
    crit.reset()
    assert not crit.update(np.zeros((9, 2)))  # a reset empties the window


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


# --- the vectorised detect_blobs against the per-blob loop it replaced (issue 18) ---------------------

def _reference_blobs(image, params=None):
    """The per-blob definition, written out independently of tracking/blobs.py (the implementation
    before issue 18): threshold, 8-connected components, filters, then per kept component the
    window (bbox + grow + 1), background = median of the window's border, weights = grey - bg
    (clipped at 0) over the component dilated by ``grow``, centroid = weighted mean; peak = window max."""
    import cv2

    from servocell.tracking.blobs import auto_threshold

    params = params or BlobParams()
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    thr = params.threshold if params.threshold is not None else auto_threshold(gray)
    _, binary = cv2.threshold(gray, thr, 255, cv2.THRESH_BINARY)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8)
    h, w = gray.shape
    g = params.grow
    out = []
    for k in range(1, n):
        x, y, bw, bh, area = stats[k]
        if not params.min_area <= area <= params.max_area:
            continue
        if area / float(bw * bh) < params.min_fill or max(bw, bh) > params.max_aspect * min(bw, bh):
            continue
        x0, y0, x1, y1 = max(x - g - 1, 0), max(y - g - 1, 0), min(x + bw + g + 1, w), min(y + bh + g + 1, h)
        win = gray[y0:y1, x0:x1].astype(np.float64)
        bg = float(np.median(np.concatenate([win[0], win[-1], win[:, 0], win[:, -1]])))
        mask = (labels[y0:y1, x0:x1] == k).astype(np.uint8)
        if g > 0:
            mask = cv2.dilate(mask, np.ones((2 * g + 1, 2 * g + 1), np.uint8))
        wgt = np.clip(win - bg, 0.0, None) * mask
        s = wgt.sum()
        if s <= 0:
            continue
        ys, xs = np.mgrid[y0:y1, x0:x1]
        out.append(((wgt * xs).sum() / s, (wgt * ys).sum() / s, area, win.max()))
    return np.array(out, float).reshape(-1, 4), thr


CENTROID_TOL_PX = 1e-9  # the same sums in another order: float64 rounding only


def _assert_same_as_reference(img, params=None):
    ref, thr = _reference_blobs(img, params)
    b = detect_blobs(img, params)
    assert b.threshold == thr
    assert len(b) == ref.shape[0]
    assert np.allclose(b.centroids, ref[:, :2], rtol=0, atol=CENTROID_TOL_PX), np.abs(b.centroids - ref[:, :2]).max()
    assert np.array_equal(b.areas, ref[:, 2]) and np.array_equal(b.peaks, ref[:, 3])
    return b


@pytest.mark.parametrize("scenario", ["pure_rotation", "generic_displacement", "board12_noisy"])
def test_fast_blobs_equal_the_per_blob_loop_on_renders(scenario):
    w = build_world(scenario)
    b = _assert_same_as_reference(w.camera.read().image)
    assert len(b) >= 4


def test_fast_blobs_equal_the_loop_on_edge_cases():
    rng = np.random.default_rng(18)
    img = np.full((60, 80), 40, np.uint8)
    assert len(_assert_same_as_reference(img)) == 0  # no blob
    assert len(_assert_same_as_reference(img, BlobParams(threshold=30))) == 0  # whole image: fails max_area
    img[0:5, 0:6] = 250  # touching two borders
    img[55:60, 70:80] = 230  # bottom-right corner
    img[30, 40] = 255  # one-pixel blobs
    img[10, 60] = 200
    img[20:26, 10:16] = 220  # two blobs 2 px apart: grown masks overlap (per-blob path)
    img[20:26, 18:24] = 240
    img[40:46, 20:26] = 210  # a blob with a rejected one-pixel speck beside it
    img[43, 28] = 255
    for p in (BlobParams(threshold=150), BlobParams(threshold=150, min_area=1), BlobParams(threshold=150, grow=0),
              BlobParams(threshold=150, min_area=1, grow=4), BlobParams(threshold=150, grow=1, min_fill=0.9)):
        b = _assert_same_as_reference(img, p)
        assert len(b) >= 4
    assert len(_assert_same_as_reference(img, BlobParams(threshold=150, min_area=1))) == 8
    noisy = np.clip(img + rng.normal(0, 25, img.shape), 0, 255).astype(np.uint8)  # speckle components too
    for thr in (120.0, 150.0, 200.0):
        _assert_same_as_reference(noisy, BlobParams(threshold=thr, min_area=1))
        _assert_same_as_reference(noisy, BlobParams(threshold=thr))
    bgr = np.dstack([noisy, noisy, noisy])
    _assert_same_as_reference(bgr)


def test_fast_blobs_equal_the_loop_on_random_discs():
    rng = np.random.default_rng(7)
    for _ in range(5):
        img = rng.normal(60, 8, (120, 160))
        yy, xx = np.mgrid[0:120, 0:160]
        for _ in range(12):
            cx, cy, r = rng.uniform(-3, 163), rng.uniform(-3, 123), rng.uniform(0.8, 6)
            img += 160 * np.clip(r + 0.5 - np.hypot(xx - cx, yy - cy), 0, 1)
        img = np.clip(img, 0, 255).astype(np.uint8)
        _assert_same_as_reference(img)
        _assert_same_as_reference(img, BlobParams(min_area=1, grow=3))


def test_component_statistics_equal_opencvs():
    import cv2

    from servocell.tracking.blobs import _components

    rng = np.random.default_rng(5)
    cases = [np.zeros((30, 40), np.uint8), np.full((30, 40), 255, np.uint8)]
    cases += [((rng.random((60, 80)) < p) * 255).astype(np.uint8) for p in (0.02, 0.3, 0.6)]
    for b in cases:
        n1, l1, s1, _ = cv2.connectedComponentsWithStats(b, connectivity=8)
        n2, l2, s2 = _components(b)
        assert n1 == n2 and np.array_equal(l1, l2) and np.array_equal(s1[1:], s2[1:])
