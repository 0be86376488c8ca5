"""The points path's fast paths (issue 18) against the whole-image reference: blobs detected in
windows (tracking.blobs.detect_blobs_in_windows) against detect_blobs, and MarkDetector + MarkTracker
(impl="fast") against the whole image + MarkTracker(impl="reference"), frame after frame, on the
shipped board12 scenes: a path played back and forth, noise, marks that leave the image and come
back, marks that merge, a sudden jump."""

import cv2
import numpy as np
import pytest

from servocell.sim.devices.world_camera import interpolate_pose
from servocell.sim.scenario import build_world
from servocell.tracking import blobs as blobs_mod
from servocell.tracking.blobs import BlobParams, detect_blobs, detect_blobs_in_windows
from servocell.tracking.marks import MarkDetector, MarkTracker

CENTROID_TOL_PX = 1e-9  # the same sums in another order: float64 rounding only


# --- detect_blobs_in_windows against detect_blobs -------------------------------------------------

def _component_of(image, threshold, points):
    """The full image's 8-connected labels, and the label under each point (rounded)."""
    _, binary = cv2.threshold(image, threshold, 255, cv2.THRESH_BINARY)
    _, labels = cv2.connectedComponents(binary, connectivity=8, ltype=cv2.CV_32S)
    p = np.rint(points).astype(int)
    return labels, labels[p[:, 1], p[:, 0]]


def _check_windows(image, windows, ref, params=None):
    """Every blob found in the windows is one of the whole image's (centroid, area, peak), none twice,
    and every whole-image blob with a pixel in a window is found (a window grown to take in a
    component its side cut may hold more). Returns the windowed blobs (or
    None if they did not settle)."""
    b = detect_blobs_in_windows(image, windows, ref.threshold, params)
    if b is None:
        return None
    assert b.threshold == ref.threshold
    D = np.linalg.norm(b.centroids[:, None] - ref.centroids[None], axis=2)
    j = D.argmin(axis=1) if len(ref) else np.zeros(len(b), int)
    assert len(set(j.tolist())) == len(b), "a blob found twice"
    assert np.all(D[np.arange(len(b)), j] <= CENTROID_TOL_PX), D[np.arange(len(b)), j].max()
    assert np.array_equal(b.areas, ref.areas[j]) and np.array_equal(b.peaks, ref.peaks[j])
    labels, lab = _component_of(image, ref.threshold, ref.centroids)
    assert np.all(lab > 0)
    h, w = image.shape[:2]
    wanted = set()
    for x0, y0, x1, y1 in np.clip(np.round(windows), 0, [w, h, w, h]).astype(int):
        wanted |= set(np.unique(labels[y0:y1, x0:x1]).tolist())
    assert set(j.tolist()) >= {k for k in range(len(ref)) if lab[k] in wanted}  # (grown windows: more)
    return b


SCENES = ["pure_translation", "pure_rotation", "large_displacement", "generic_displacement", "planar",
          "board12_noisy", "board12_partial", "board12_occlusion", "points_cloud"]


@pytest.mark.parametrize("scenario", SCENES)
def test_windowed_blobs_are_the_whole_images_blobs(scenario):
    img = build_world(scenario).camera.read().image
    ref = detect_blobs(img)
    assert len(ref) >= 4
    c = ref.centroids
    r = np.sqrt(ref.areas.max() / np.pi)
    # the detector's windows (gate + radius + 2 px), small windows that cut every blob (they grow),
    # one window per blob and one for the whole image
    for half in (12 + r + 2, 3.0, 0.5):
        b = _check_windows(img, np.concatenate([c - half, c + half + 1], axis=1), ref)
        assert b is not None and len(b) == len(ref)
    assert len(_check_windows(img, np.array([[0, 0, img.shape[1], img.shape[0]]]), ref)) == len(ref)
    # random windows: empty ones, ones at the image's sides, overlapping ones, ones cutting blobs
    rng = np.random.default_rng(18)
    settled = 0
    for _ in range(20):
        k = rng.integers(1, 8)
        x0, y0 = rng.uniform(-20, 640, k), rng.uniform(-20, 480, k)
        win = np.stack([x0, y0, x0 + rng.uniform(1, 120, k), y0 + rng.uniform(1, 120, k)], axis=1)
        settled += _check_windows(img, win, ref) is not None
    assert settled >= 15
    # a window holding only part of the image, the blobs it cuts within its reach
    half = np.array([[0, 0, 330, 250]])
    b = _check_windows(img, half, ref)
    assert b is None or len(b) >= 1


def test_windowed_blobs_edge_cases():
    img = np.full((60, 80), 40, np.uint8)
    img[20:26, 10:16] = 220  # two blobs 2 px apart: their grown masks overlap (the per-blob path)
    img[20:26, 18:24] = 240
    img[0:5, 0:6] = 250  # in the corner
    img[40:46, 60:66] = 230
    img[43, 68] = 255  # a one-pixel speck near it (too small), in its window
    img[10:12, 30:75] = 200  # a streak (fails the fill test) crossing a window's side
    p = BlobParams(threshold=150)
    ref = detect_blobs(img, p)
    assert len(ref) == 4
    for win in ([[5, 15, 30, 30]], [[12, 18, 14, 20], [19, 19, 21, 21]], [[0, 0, 3, 3]], [[55, 5, 70, 50]],
                [[0, 0, 80, 60]], [[58, 38, 70, 48], [0, 0, 8, 8], [8, 16, 28, 30]]):
        assert _check_windows(img, np.array(win, float), ref, p) is not None
    for g in (0, 1, 4):
        q = BlobParams(threshold=150, grow=g, min_area=1)
        ref = detect_blobs(img, q)
        _check_windows(img, np.array([[5, 15, 30, 30], [55, 35, 80, 50]], float), ref, q)
    # colour frames, no window, a negative threshold, a bad image, bad windows
    bgr = np.dstack([img, img, img])
    assert len(detect_blobs_in_windows(bgr, np.array([[5, 15, 30, 30]]), 150.0, p)) == 2
    assert detect_blobs_in_windows(img, np.zeros((0, 4)), 150.0, p) is None
    assert detect_blobs_in_windows(img, np.array([[5, 15, 30, 30]]), -1.0, p) is None
    assert detect_blobs_in_windows(img, np.array([[100, 100, 120, 120]]), 150.0, p) is None  # off the image
    with pytest.raises(ValueError, match="8-bit"):
        detect_blobs_in_windows(img.astype(np.float32), np.array([[5, 15, 30, 30]]), 150.0, p)
    with pytest.raises(ValueError, match="finite"):
        detect_blobs_in_windows(img, np.array([[np.nan, 15, 30, 30]]), 150.0, p)


def test_a_window_that_does_not_settle_gives_none(monkeypatch):
    """A long component crossing a window's side: the window grows towards it; with no growing
    allowed the call says so (None) and MarkDetector falls back to the whole image."""
    img = np.full((60, 80), 40, np.uint8)
    img[20:26, 10:16] = 220
    img[30:32, 0:80] = 200  # a bar across the image
    p = BlobParams(threshold=150)
    ref = detect_blobs(img, p)
    win = np.array([[5, 15, 22, 35]], float)
    assert _check_windows(img, win, ref, p) is not None  # it grows to take the bar in
    monkeypatch.setattr(blobs_mod, "WINDOW_GROW_ROUNDS", 0)
    assert detect_blobs_in_windows(img, win, ref.threshold, p) is None


# --- MarkDetector + MarkTracker against the whole image ---------------------------------------------

def _board_frames(scenario, n, poses=None, overrides=None):
    """Renders along the camera path start -> goal (or the given fractions of it), the taught marks
    (the goal's blobs) and their positions in the first frame (matched through the ground truth)."""
    w = build_world(scenario, overrides, auto_advance=False, record_history=False)
    T_start = w.T_base_camera
    w.set_camera_pose(w.T_base_goal)
    desired = detect_blobs(w.render().image).centroids
    ids = np.linalg.norm(desired[:, None] - w.truth().marks.centroid_px[None], axis=2).argmin(1)
    s = np.linspace(0.0, 0.5, n) if poses is None else np.asarray(poses)
    imgs = []
    for k, sk in enumerate(s):
        w.set_camera_pose(interpolate_pose(T_start, w.T_base_goal, float(sk)))
        imgs.append(w.render().image)
        if k == 0:
            truth = w.truth().marks.centroid_px[ids]
            b = detect_blobs(imgs[0]).centroids
            start = b[np.linalg.norm(truth[:, None] - b[None], axis=2).argmin(1)]
    return imgs, desired, start


def _run(imgs, desired, start, impl, params=None, full_every=60, **tracker_kw):
    tr = MarkTracker(desired, impl=impl, **tracker_kw)
    tr.start_at(start)
    det = MarkDetector(tr, params, full_every=full_every, impl=impl)
    states, full = [], []
    det.why = []
    for img in imgs:
        b = det.detect(img)
        states.append(tr.update(b.centroids, b.areas))
        full.append(det.full)
        det.why.append(det.why_full)
    return states, full, det


def _compare(ref, fast, tol=CENTROID_TOL_PX):
    for k, (a, b) in enumerate(zip(ref, fast)):
        assert np.array_equal(a.tracked, b.tracked), k
        for f in ("lost", "refound", "ambiguous", "merged", "crowded", "held"):
            assert getattr(a, f) == getattr(b, f), (k, f)
        ok = a.tracked
        err = np.abs(a.points[ok] - b.points[ok])
        assert np.all(err <= tol), (k, err.max())


def test_the_fast_path_tracks_as_the_whole_image_on_a_path_back_and_forth():
    imgs, desired, start = _board_frames("pure_rotation", 45)
    imgs = imgs + imgs[-2:0:-1] + imgs  # back and forth, 133 frames
    ref, ref_full, _ = _run(imgs, desired, start, "reference")
    fast, full, det = _run(imgs, desired, start, "fast", full_every=60)
    assert all(ref_full) and all(s.tracked.all() for s in ref)
    _compare(ref, fast)
    # whole-image detections: the first frame and every 60th only
    assert np.flatnonzero(full).tolist() == [0, 60, 120]
    assert det.counts == {"full": 3, "windows": len(imgs) - 3, "unsettled": 0}


@pytest.mark.parametrize("scenario", ["pure_translation", "large_displacement", "generic_displacement",
                                      "planar"])
def test_the_fast_path_tracks_as_the_whole_image_on_the_closed_loop_scenes(scenario):
    """tests/test_sim_points.py's scenes: along half the path start -> goal and back, the same states
    on every frame, most frames in windows."""
    imgs, desired, start = _board_frames(scenario, 30)
    imgs = imgs + imgs[-2::-1]
    ref = _run(imgs, desired, start, "reference")[0]
    fast, full, det = _run(imgs, desired, start, "fast")
    _compare(ref, fast)
    assert det.counts["windows"] >= 0.8 * len(imgs), det.counts


def test_noise_and_the_held_threshold():
    """board12_noisy: the automatic threshold moves by half a grey level from frame to frame; the
    windows use the last whole-image one. With the threshold fixed the two paths agree exactly; with
    the automatic one, within 0.02 px (the threshold's effect on the centroids), the same marks."""
    imgs, desired, start = _board_frames("board12_noisy", 40)
    thresholds = {blobs_mod.auto_threshold(i) for i in imgs}
    assert len(thresholds) > 1  # the case under test
    p = BlobParams(threshold=150.0)
    ref = _run(imgs, desired, start, "reference", p)[0]
    _compare(ref, _run(imgs, desired, start, "fast", p, full_every=25)[0])
    ref = _run(imgs, desired, start, "reference")[0]
    fast, full, _ = _run(imgs, desired, start, "fast", full_every=25)
    assert sum(full) == 2
    _compare(ref, fast, tol=0.02)


def test_marks_that_leave_the_image_and_come_back():
    """board12_partial: the left column leaves the image on the way to the start and comes back. The
    frame after a loss is a whole-image one, and so are the frames while a mark is lost; both paths
    lose and re-find the same marks on the same frames."""
    s = np.concatenate([np.linspace(1.0, -0.3, 40), np.linspace(-0.3, 1.0, 40)])  # goal, past the start, goal
    imgs, desired, start = _board_frames("board12_partial", 0, poses=s)
    ref, _, _ = _run(imgs, desired, start, "reference")
    fast, full, det = _run(imgs, desired, start, "fast")
    _compare(ref, fast)
    lost = [k for k, st in enumerate(fast) if st.lost]
    refound = [k for k, st in enumerate(fast) if st.refound]
    assert lost and refound and max(refound) > min(lost)
    since = 0  # frames since the last whole-image one
    for k in range(1, len(fast)):
        if not fast[k - 1].tracked.all():
            assert det.why[k] == "a mark was not seen at the last frame"
        elif since + 1 >= 60:
            assert det.why[k] == "periodic"
        else:  # windows, unless their blobs leave a mark out of its gate (the frame a mark is lost)
            assert det.why[k] in ("", "the windows' blobs do not settle the assignment"), det.why[k]
            assert full[k] or not fast[k].lost
        since = 0 if full[k] else since + 1
    assert det.counts["windows"] > 10 and det.counts["unsettled"] >= 1


def _discs(centres, r=6.0, shape=(240, 320), bg=40.0, fg=220.0):
    img = np.full(shape, bg)
    yy, xx = np.mgrid[0:shape[0], 0:shape[1]]
    for cx, cy in centres:
        img = np.maximum(img, bg + (fg - bg) * np.clip(r + 0.5 - np.hypot(xx - cx, yy - cy), 0, 1))
    return np.clip(img, 0, 255).astype(np.uint8)


def test_marks_that_merge_and_part_and_a_sudden_jump():
    """Twelve discs; marks 0 and 1 move towards each other until their blobs merge (the merged blob is
    given to neither) and part again; then the image jumps by 5 px (inside the gates: windows) and by 40 px,
    which brings mark 0's blob where mark 1 was: the windows alone would give it to mark 1 (mark 1's
    own blob is out of its window), the whole image's assignment gives it to mark 0 (then out of its
    gate: lost). The jumps' frames are detected in the whole image, and the two paths agree."""
    rng = np.random.default_rng(3)
    base = np.stack([rng.uniform(30, 290, 12), rng.uniform(30, 210, 12)], axis=1)
    base[0], base[1] = (100.0, 120.0), (140.0, 120.0)
    base[2:] += np.where(np.linalg.norm(base[2:] - [120, 120], axis=1, keepdims=True) < 40, 80, 0)
    frames = []
    for k in list(range(0, 20)) + list(range(20, -1, -1)):
        c = base.copy()
        c[0, 0] += k
        c[1, 0] -= k
        frames.append(c)
    shifts = [(0, 0)] * 5 + [(5, 0)] * 5 + [(40, 0)] * 3 + [(5, 0)] * 5
    frames += [base + s for s in shifts]
    imgs = [_discs(c) for c in frames]
    desired = base.copy()
    ref, _, _ = _run(imgs, desired, base, "reference")
    fast, full, det = _run(imgs, desired, base, "fast")
    _compare(ref, fast)
    assert any(st.merged for st in fast) and any(st.ambiguous for st in fast)
    assert any(full[k] and k > 0 for k in range(41))  # after the merge, whole-image frames
    assert not full[44]  # before the jumps: windows
    jump = 41 + 5
    assert fast[jump].tracked.all() and not any(full[jump:jump + 5])  # 5 px: inside the windows and gates
    big = 41 + 10
    assert full[big] and full[big + 1] and not fast[big].tracked.any()  # 40 px: every mark lost
    assert fast[-1].tracked.sum() == 12 and fast[big + 3].refound  # back: re-found by the whole image
    # the windows alone would have taken mark 0's blob for mark 1
    tr = MarkTracker(desired)
    tr.start_at(base)
    d = MarkDetector(tr)
    for img in imgs[:big]:
        b = d.detect(img)
        tr.update(b.centroids, b.areas)
    b = detect_blobs_in_windows(imgs[big], d.windows(), d.threshold)
    st = tr.update(b.centroids, b.areas)
    assert st.tracked[1] and np.allclose(st.points[1], base[0] + (40, 0), atol=0.05)  # the wrong blob


def test_mark_detector_arguments():
    tr = MarkTracker(np.array([[10.0, 10.0], [50.0, 10.0], [10.0, 50.0], [50.0, 50.0]]))
    with pytest.raises(ValueError, match="full_every"):
        MarkDetector(tr, full_every=0)
    with pytest.raises(ValueError, match="impl"):
        MarkDetector(tr, impl="windows")
    with pytest.raises(ValueError, match="impl"):
        MarkTracker(tr.desired, impl="loop")
    det = MarkDetector(tr)
    img = _discs(tr.desired, shape=(80, 80))
    det.detect(img)
    assert det.full and det.why_full == "tracker not initialised"
    tr.start_at(tr.desired)
    det = MarkDetector(tr)
    tr.update(det.detect(img).centroids)
    assert det.full and det.why_full == "first frame"
    tr.update(det.detect(img).centroids)
    assert not det.full and det.why_full == "" and det.counts == {"full": 1, "windows": 1, "unsettled": 0}
