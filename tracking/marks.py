"""Matching the taught marks to the blobs of a new image once, then tracking them frame to frame.

Initial matching (the paper assumes it is given; here it is automatic for the board and point
scenes): the cyclic order of the convex hull of a set of marks is kept by any camera motion that
keeps the object in front (for a planar layout exactly, for a shallow 3D layout nearly). So we take
4 well-spread hull vertices of the desired marks and try every 4 hull vertices of the current blobs
in the same cyclic order (h^2-ish candidates, h = hull size); each gives a homography, which maps all
the desired marks; an optimal assignment (Hungarian) with a gate counts the inliers. The best
hypothesis wins if it explains enough marks and clearly beats the runner-up with a different
assignment. What it cannot handle (it says so with MatchError rather than guess): layouts with a
symmetry (a square grid rotated by 90 deg is ambiguous), views where the hull changes (marks near
the hull hidden, or depth parallax larger than about a third of the mark spacing), fewer than 4
matching hull vertices, and spurious blobs on the hull.

Tracking: each seen mark is predicted with a constant velocity, each lost mark at its last known
position carried along by the frame-to-frame homography of the seen marks; blobs are assigned to
predictions by the Hungarian algorithm with a gate, and a blob that is the best match of two marks
within an ambiguity ratio is given to neither (no silent swaps). Unassigned marks are reported
lost; a lost mark is re-found when a blob appears at its predicted position.

Merged marks: two marks close in the image make one blob whose centroid is neither mark. A blob whose
area is above MERGED_AREA_RATIO times the median area of the blobs is taken as such a merge
(:func:`merged_blobs`): at teach time it is not taught (the loops call it), and while tracking it is
given to no mark (``MarkTracker.update(blobs, areas)``; those marks are reported in ``merged`` and
left out of the frame, so the estimate never sees a merged centroid).

Crowded marks and hold (optional, ``crowd_margin_px`` / ``hold_frames``): a mark whose blob comes
within ``r_i + r_j + crowd_margin_px`` of another blob (r from the blob areas, as discs) is about to
merge, or its centroid window already takes in the neighbour's pixels; it is left out of the frame
(reported in ``crowded``). A mark left out for any reason (lost, merged, ambiguous, crowded) stays
out of the frame for ``hold_frames`` frames after the last one, though it is still tracked: the set
of marks handed to the estimate changes once, not at every frame of a flicker. Marks crowded in the
image the tracker starts from (:meth:`MarkTracker.start_at` with areas: the taught image) are set
aside for good, since the servo brings them back together at the goal.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import ConvexHull, QhullError


# A blob larger than this many times the median blob area is two (or more) marks merged.
MERGED_AREA_RATIO = 1.6


def crowding_gap(points: np.ndarray, areas: np.ndarray) -> np.ndarray:
    """(n,) px: the gap from each point's disc (radius sqrt(area / pi), centred on the point) to the
    nearest other one; inf for NaN rows and when there is no other point."""
    p = np.asarray(points, float).reshape(-1, 2)
    r = np.sqrt(np.maximum(np.asarray(areas, float).reshape(-1), 0.0) / np.pi)
    ok = np.all(np.isfinite(p), axis=1) & np.isfinite(r)
    gap = np.full(len(p), np.inf)
    if ok.sum() < 2:
        return gap
    q, rq = p[ok], r[ok]
    D = np.linalg.norm(q[:, None] - q[None], axis=2) - (rq[:, None] + rq[None])
    np.fill_diagonal(D, np.inf)
    gap[ok] = D.min(1)
    return gap


def crowded(points: np.ndarray, areas: np.ndarray, margin_px: float) -> np.ndarray:
    """(n,) bool: the points (blob centroids, px) whose disc is less than margin_px from another's
    (:func:`crowding_gap`). NaN rows are never crowded and crowd no one."""
    return crowding_gap(points, areas) < margin_px


def merged_blobs(areas: np.ndarray, ratio: float = MERGED_AREA_RATIO) -> np.ndarray:
    """(n,) bool: the blobs whose area is above ``ratio`` times the median area (merged marks)."""
    a = np.asarray(areas, dtype=float).reshape(-1)
    if a.size < 3:
        return np.zeros(a.size, dtype=bool)
    return a > ratio * float(np.median(a))


class MatchError(RuntimeError):
    """The initial matching is not reliable; the message says why."""


def _hull_ccw(p: np.ndarray) -> np.ndarray:
    """Indices of the convex hull vertices, counter-clockwise in image coordinates (y down)."""
    try:
        return ConvexHull(p).vertices
    except (QhullError, ValueError) as exc:
        raise MatchError(f"marks are degenerate (collinear or too few): {exc}") from exc


def _spread_four(p: np.ndarray, hull: np.ndarray) -> np.ndarray:
    """4 hull vertices (in hull order) spanning the largest quadrilateral."""
    h = len(hull)
    best, best_area = None, -1.0
    for a in range(h):
        for b in range(a + 1, h):
            for c in range(b + 1, h):
                for d in range(c + 1, h):
                    q = p[hull[[a, b, c, d]]]
                    x, y = q[:, 0], q[:, 1]
                    area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
                    if area > best_area:
                        best, best_area = hull[[a, b, c, d]], area
    return best


@dataclass
class MatchResult:
    index: np.ndarray  # (n_desired,) blob index per desired mark, -1 if unmatched
    inliers: int
    residual_px: float  # mean distance of the matched blobs to the homography's prediction
    H: np.ndarray  # desired -> current pixels


def match_marks(desired: np.ndarray, blobs: np.ndarray, gate_fraction: float = 0.35,
                min_fraction: float = 0.75) -> MatchResult:
    """Match desired mark positions (n, 2) to blob centroids (m, 2) of another view of the object.

    gate_fraction: gate radius as a fraction of the median nearest-neighbour spacing of the marks in
    the current view. Raises MatchError when no hypothesis explains min_fraction of the marks or when
    two hypotheses with different assignments explain them equally well (ambiguous layout).
    """
    desired = np.asarray(desired, float)
    blobs = np.asarray(blobs, float)
    n, m = len(desired), len(blobs)
    if n < 4 or m < 4:
        raise MatchError(f"need at least 4 marks in each image, got {n} desired and {m} seen")
    hd = _spread_four(desired, _hull_ccw(desired))
    hb = _hull_ccw(blobs)
    if len(hb) < 4:
        raise MatchError(f"the seen marks' convex hull has {len(hb)} vertices; need 4")
    spacing = np.median(np.sort(np.linalg.norm(blobs[:, None] - blobs[None], axis=2), axis=1)[:, 1])
    gate = gate_fraction * spacing
    hyps = []
    h = len(hb)
    for a in range(h):
        for b in range(1, h):
            for c in range(b + 1, h):
                for d in range(c + 1, h):
                    if d >= h:
                        continue
                    idx = hb[[(a + k) % h for k in (0, b, c, d)]]
                    H = cv2.getPerspectiveTransform(desired[hd].astype(np.float32), blobs[idx].astype(np.float32))
                    proj = cv2.perspectiveTransform(desired[None].astype(np.float64), H)[0]
                    if not np.all(np.isfinite(proj)):
                        continue
                    D = np.linalg.norm(proj[:, None] - blobs[None], axis=2)
                    r, cidx = linear_sum_assignment(np.minimum(D, 10 * gate))
                    ok = D[r, cidx] < gate
                    assign = np.full(n, -1)
                    assign[r[ok]] = cidx[ok]
                    hyps.append((int(ok.sum()), float(D[r[ok], cidx[ok]].mean()) if ok.any() else np.inf, assign, H))
    if not hyps:
        raise MatchError("no matching hypothesis could be formed")
    hyps.sort(key=lambda t: (-t[0], t[1]))
    best = hyps[0]
    if best[0] < max(4, int(np.ceil(min_fraction * min(n, m)))):
        raise MatchError(f"best hypothesis explains only {best[0]} of {n} marks (need {min_fraction:.0%}); "
                         "the view is too different from the taught one")
    for other in hyps[1:]:
        if other[0] < best[0]:
            break
        if not np.array_equal(other[2], best[2]) and other[1] < 1.5 * best[1] + 0.05 * gate:
            raise MatchError("ambiguous: two different assignments explain the marks equally well "
                             "(a symmetric layout?)")
    # refine with every match: homography from all inliers, re-assign (parallax of 3D layouts)
    assign, H = best[2], best[3]
    sel = assign >= 0
    if sel.sum() >= 4:
        H2, _ = cv2.findHomography(desired[sel], blobs[assign[sel]], 0)
        if H2 is not None:
            proj = cv2.perspectiveTransform(desired[None], H2)[0]
            D = np.linalg.norm(proj[:, None] - blobs[None], axis=2)
            r, cidx = linear_sum_assignment(np.minimum(D, 10 * gate))
            ok = D[r, cidx] < gate
            if ok.sum() >= sel.sum():
                assign = np.full(n, -1)
                assign[r[ok]] = cidx[ok]
                H = H2
    proj = cv2.perspectiveTransform(desired[None], H)[0]
    sel = assign >= 0
    return MatchResult(assign, int(sel.sum()), float(np.linalg.norm(proj[sel] - blobs[assign[sel]], axis=1).mean()), H)


@dataclass
class TrackState:
    """Positions of the taught marks in the current frame: NaN rows for marks not seen."""

    points: np.ndarray  # (n, 2)
    tracked: np.ndarray  # (n,) bool
    lost: list[int] = field(default_factory=list)  # lost this frame
    refound: list[int] = field(default_factory=list)  # re-found this frame
    ambiguous: list[int] = field(default_factory=list)  # left out this frame: two marks claimed one blob
    merged: list[int] = field(default_factory=list)  # left out this frame: their blob is a merge of marks
    crowded: list[int] = field(default_factory=list)  # left out this frame: another blob too close
    held: list[int] = field(default_factory=list)  # tracked, but out of the frame (hold_frames, set aside)


class MarkTracker:
    """Frame-to-frame tracking of n taught marks among detected blobs.

    gate_px: a blob farther than this from a mark's prediction is not that mark.
    ambiguity_ratio: if a blob's distance to its mark is not at least this many times smaller than
    its distance to another mark's prediction, both are dropped for the frame (never a silent swap).
    """

    def __init__(self, desired: np.ndarray, gate_px: float = 12.0, ambiguity_ratio: float = 1.5,
                 crowd_margin_px: float | None = None, hold_frames: int = 0, keep_at_least: int = 0):
        self.desired = np.asarray(desired, float)
        self.n = len(self.desired)
        self.gate_px = float(gate_px)
        self.ambiguity_ratio = float(ambiguity_ratio)
        if crowd_margin_px is not None and not (np.isfinite(crowd_margin_px) and crowd_margin_px >= 0):
            raise ValueError(f"MarkTracker: crowd_margin_px must be None or a finite number >= 0, "
                             f"got {crowd_margin_px!r}")
        if isinstance(hold_frames, bool) or not isinstance(hold_frames, (int, np.integer)) or hold_frames < 0:
            raise ValueError(f"MarkTracker: hold_frames must be an integer >= 0, got {hold_frames!r}")
        if isinstance(keep_at_least, bool) or not isinstance(keep_at_least, (int, np.integer)) or keep_at_least < 0:
            raise ValueError(f"MarkTracker: keep_at_least must be an integer >= 0, got {keep_at_least!r}")
        self.crowd_margin_px = crowd_margin_px
        self.hold_frames = int(hold_frames)
        self.keep_at_least = int(keep_at_least)
        self.set_aside = np.zeros(self.n, dtype=bool)  # never handed out (crowded in the start image)
        self._hold_left = np.zeros(self.n, dtype=int)
        self.points = np.full((self.n, 2), np.nan)
        self.last_known = np.full((self.n, 2), np.nan)
        self.velocity = np.zeros((self.n, 2))
        self.initialised = False

    def start_at(self, points: np.ndarray, areas: np.ndarray | None = None) -> None:
        """Start tracking from known positions of the marks (e.g. the taught image itself). areas
        (one per mark, px) with crowd_margin_px: the marks crowded there are set aside for good."""
        pts = np.asarray(points, float)
        if pts.shape != self.desired.shape:
            raise ValueError(f"start_at: expected shape {self.desired.shape}, got {pts.shape}")
        if areas is not None and self.crowd_margin_px is not None:
            if len(areas) != self.n:
                raise ValueError(f"start_at: {len(areas)} areas for {self.n} marks")
            gap = crowding_gap(pts, areas)
            aside = np.flatnonzero(gap < self.crowd_margin_px)
            room = max(self.n - self.keep_at_least, 0)  # keep_at_least marks stay, the least crowded
            self.set_aside = np.zeros(self.n, dtype=bool)
            self.set_aside[aside[np.argsort(gap[aside])][:room]] = True
        self.points = pts.copy()
        self.last_known = pts.copy()
        self.velocity[:] = 0.0
        self.initialised = True

    def initialise(self, blobs: np.ndarray) -> MatchResult:
        """Match the taught marks to the blobs of the current image (see match_marks) and start."""
        res = match_marks(self.desired, blobs)
        self.points = np.full((self.n, 2), np.nan)
        ok = res.index >= 0
        self.points[ok] = blobs[res.index[ok]]
        self.last_known = cv2.perspectiveTransform(self.desired[None], res.H)[0]
        self.last_known[ok] = self.points[ok]
        self.velocity[:] = 0.0
        self.initialised = True
        return res

    def _predict(self) -> np.ndarray:
        """Seen marks: constant velocity. Lost marks: their last known position, carried along by
        the frame-to-frame homography of the seen marks (incremental, so depth parallax between
        the taught and the current view does not matter)."""
        seen = np.all(np.isfinite(self.points), axis=1)
        pred = self.points + self.velocity
        pred[~seen] = self.last_known[~seen]
        return pred

    def _carry_lost(self, before: np.ndarray, after: np.ndarray, lost: np.ndarray) -> None:
        both = np.all(np.isfinite(before), axis=1) & np.all(np.isfinite(after), axis=1)
        if lost.any() and both.sum() >= 4:
            H, _ = cv2.findHomography(before[both], after[both], 0)
            if H is not None and np.all(np.isfinite(self.last_known[lost])):
                self.last_known[lost] = cv2.perspectiveTransform(self.last_known[lost][None], H)[0]

    def update(self, blobs: np.ndarray, areas: np.ndarray | None = None) -> TrackState:
        """Assign the blobs (centroids, px) to the marks. areas (optional, one per blob): a blob
        that is a merge of marks (merged_blobs) is given to no mark; the marks it would have gone to
        are reported in ``merged``."""
        if not self.initialised:
            raise RuntimeError("MarkTracker.update before initialise")
        blobs = np.asarray(blobs, float).reshape(-1, 2)
        if areas is not None and len(areas) != len(blobs):
            raise ValueError(f"MarkTracker.update: {len(areas)} areas for {len(blobs)} blobs")
        is_merged = merged_blobs(areas) if areas is not None else np.zeros(len(blobs), dtype=bool)
        merged: list[int] = []
        was = np.all(np.isfinite(self.points), axis=1)
        pred = self._predict()
        new = np.full((self.n, 2), np.nan)
        blob_of = np.full(self.n, -1)
        ambiguous: list[int] = []
        valid_pred = np.all(np.isfinite(pred), axis=1)
        if len(blobs) and valid_pred.any():
            P = np.where(valid_pred[:, None], pred, 1e9)
            D = np.linalg.norm(P[:, None] - blobs[None], axis=2)
            r, c = linear_sum_assignment(np.minimum(D, 10 * self.gate_px))
            for i, j in zip(r, c):
                if D[i, j] >= self.gate_px:
                    continue
                if is_merged[j]:
                    merged.append(int(i))
                    continue
                others = np.delete(D[:, j], i)
                if others.size and others.min() < self.ambiguity_ratio * D[i, j]:
                    ambiguous.append(int(i))
                    continue
                new[i] = blobs[j]
                blob_of[i] = j
        now = np.all(np.isfinite(new), axis=1)
        crowd = np.zeros(self.n, dtype=bool)
        gap = np.full(self.n, np.inf)
        if self.crowd_margin_px is not None and areas is not None and now.any():
            gap[now] = crowding_gap(blobs, areas)[blob_of[now]]
            crowd = gap < self.crowd_margin_px
        both = now & was
        self._carry_lost(self.points, new, ~now)
        self.velocity[both] = new[both] - self.points[both]
        self.velocity[~now] = 0.0
        self.points = new
        self.last_known[now] = new[now]
        # out of the frame: not seen, crowded, held since the last time, or set aside
        out = ~now | crowd | (self._hold_left > 0) | self.set_aside
        short = self.keep_at_least - int(np.sum(~out))
        if short > 0:  # too few left: hand back the seen marks left out, the least crowded first
            back = np.flatnonzero(now & out)
            back = back[np.lexsort((-gap[back], self.set_aside[back]))][:short]
            out[back] = False
            crowd[back] = False
        self._hold_left = np.maximum(self._hold_left - 1, 0)
        self._hold_left[~now | crowd] = self.hold_frames
        pts = new.copy()
        pts[out] = np.nan
        return TrackState(pts, ~out, lost=np.flatnonzero(was & ~now).tolist(),
                          refound=np.flatnonzero(~was & now).tolist(), ambiguous=ambiguous, merged=merged,
                          crowded=np.flatnonzero(crowd).tolist(), held=np.flatnonzero(now & out).tolist())
