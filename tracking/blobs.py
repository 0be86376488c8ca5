"""Bright marks (blobs) with sub-pixel centroids.

Detection: threshold -> connected components (OpenCV) -> size / shape filters -> intensity-weighted
centroid over the component grown by ``grow`` pixels (so the anti-aliased rim counts), with the
local background (median of the window's border) subtracted. On rendered discs this is within a few
hundredths of a pixel of the true image-area centroid without noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass
class Blobs:
    centroids: np.ndarray  # (m, 2) pixels, x right, y down
    areas: np.ndarray  # (m,) pixels above threshold
    peaks: np.ndarray  # (m,) max grey level
    threshold: float

    def __len__(self) -> int:
        return int(self.centroids.shape[0])


@dataclass(frozen=True)
class BlobParams:
    threshold: float | None = None  # grey level; None: halfway between the median and the 99.9th percentile
    min_area: int = 6  # pixels
    max_area: int = 20000
    min_fill: float = 0.5  # area / bounding-box area: rejects thin streaks and edges
    max_aspect: float = 4.0  # bounding box long side / short side
    grow: int = 2  # pixels added around each component for the centroid window

    def __post_init__(self) -> None:
        if self.min_area < 1 or self.max_area < self.min_area:
            raise ValueError(f"BlobParams: need 1 <= min_area <= max_area, got {self.min_area}, {self.max_area}")
        if not 0 < self.min_fill <= 1 or self.max_aspect < 1:
            raise ValueError("BlobParams: min_fill must be in (0, 1] and max_aspect >= 1")


def auto_threshold(gray: np.ndarray) -> float:
    """Halfway between the median grey level and the 99.9th percentile (from the histogram); above
    the brightest pixel if the image has no contrast (no blob then)."""
    hist = cv2.calcHist([gray], [0], None, [256], [0, 256]).ravel()
    cdf = np.cumsum(hist) / hist.sum()
    lo, hi = float(np.searchsorted(cdf, 0.5)), float(np.searchsorted(cdf, 0.999))
    return lo + 0.5 * (hi - lo) if hi - lo > 20 else hi + 1


def _components(binary: np.ndarray):
    """8-connected components of a 0 / 255 image: (n, labels, stats) as cv2.connectedComponentsWithStats
    (stats rows x, y, width, height, area; row 0, the background, left at zero), the statistics from
    the foreground pixels only (cv2.findNonZero): the labelling alone costs a fraction of the labelling
    with statistics over the whole image."""
    n, labels = cv2.connectedComponents(binary, connectivity=8, ltype=cv2.CV_32S)
    stats = np.zeros((n, 5), np.int32)
    if n <= 1:
        return n, labels, stats
    xy = cv2.findNonZero(binary).reshape(-1, 2)
    lab = labels[xy[:, 1], xy[:, 0]]
    order = np.argsort(lab, kind="stable")
    lab, x, y = lab[order], xy[order, 0], xy[order, 1]
    counts = np.bincount(lab, minlength=n)[1:]
    start = np.cumsum(counts) - counts
    xmin, xmax = np.minimum.reduceat(x, start), np.maximum.reduceat(x, start)
    ymin, ymax = np.minimum.reduceat(y, start), np.maximum.reduceat(y, start)
    stats[1:] = np.stack([xmin, ymin, xmax - xmin + 1, ymax - ymin + 1, counts], axis=1)
    return n, labels, stats


def _rect_pixels(x0, y0, x1, y1, w):
    """Flat indices (row-major, image width ``w``) of every pixel of the rectangles [x0, x1) x [y0, y1),
    rectangle after rectangle, rows top to bottom; the rectangle index, column and row of each pixel."""
    rw, rh = x1 - x0, y1 - y0
    counts = rw * rh
    seg = np.repeat(np.arange(counts.size), counts)
    start = np.cumsum(counts) - counts
    i = np.arange(int(counts.sum())) - start[seg]
    r, c = np.divmod(i, rw[seg])
    xs, ys = x0[seg] + c, y0[seg] + r
    return ys * w + xs, seg, xs, ys


def _segment_medians(values, seg, m):
    """np.median of ``values[seg == j]`` for j in 0..m-1 (every segment non-empty)."""
    order = np.lexsort((values, seg))
    v = values[order].astype(np.float64)
    counts = np.bincount(seg, minlength=m)
    start = np.cumsum(counts) - counts
    lo, hi = start + (counts - 1) // 2, start + counts // 2
    return 0.5 * (v[lo] + v[hi])


def _gray(image: np.ndarray, who: str) -> np.ndarray:
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if gray.dtype != np.uint8:
        raise ValueError(f"{who}: expected an 8-bit image, got {gray.dtype}")
    return gray


def _passes(stats: np.ndarray, params: BlobParams) -> np.ndarray:
    """(len(stats),) bool: the components (stats rows x, y, width, height, area) the size and shape
    filters keep."""
    x, y, bw, bh, area = stats.astype(np.int64).T
    ok = (area >= params.min_area) & (area <= params.max_area)
    ok &= ~(area / (bw * bh).astype(np.float64) < params.min_fill)
    ok &= np.maximum(bw, bh) <= params.max_aspect * np.minimum(bw, bh)
    return ok


def detect_blobs(image: np.ndarray, params: BlobParams | None = None) -> Blobs:
    """Bright blobs in an 8-bit mono (or BGR) image.

    Vectorised over the components: the filters on the component statistics, the window border
    medians (one sort), the window maxima (``np.maximum.reduceat``) and the weighted moments
    (``np.bincount`` over the grown labels) have no per-blob Python loop. Components whose grown
    masks overlap (closer than ``2 * grow + 1`` pixels) go through :func:`_blob_moments`, the
    per-blob definition, so the result is that of the loop for every component."""
    params = params or BlobParams()
    gray = _gray(image, "detect_blobs")
    thr = params.threshold if params.threshold is not None else auto_threshold(gray)
    _, binary = cv2.threshold(gray, thr, 255, cv2.THRESH_BINARY)
    n, labels, stats = _components(binary)
    if n >= np.iinfo(np.uint16).max:
        return _detect_blobs_loop(gray, labels, stats, n, thr, params)
    h, w = gray.shape
    g = params.grow
    keep = np.flatnonzero(_passes(stats[1:], params)) + 1  # component labels
    if keep.size == 0:
        return Blobs(np.zeros((0, 2)), np.array([]), np.array([]), thr)
    x, y, bw, bh = stats[keep, :4].astype(np.int64).T
    x0, y0 = np.maximum(x - g - 1, 0), np.maximum(y - g - 1, 0)
    x1, y1 = np.minimum(x + bw + g + 1, w), np.minimum(y + bh + g + 1, h)
    cents, valid, peaks = _measure(gray, labels, keep, x0, y0, x1, y1, g)
    return Blobs(cents[valid].reshape(-1, 2), stats[keep, 4][valid], peaks[valid], thr)


def _measure(gray, labels, keep, x0, y0, x1, y1, g):
    """Centroids (m, 2), validity and peaks of the components ``keep`` of ``labels`` (fewer than
    65535 labels), in the windows [x0, x1) x [y0, y1) of ``gray`` (each holding its component and
    ``grow`` + 1 pixels around it, but where the image ends): the per-blob definition
    (:func:`_blob_moments`) for every window at once."""
    m = keep.size
    # everything below happens in the rectangle holding every window
    cx0, cy0, cx1, cy1 = int(x0.min()), int(y0.min()), int(x1.max()), int(y1.max())
    cw = cx1 - cx0
    wins = np.stack([x0, y0, x1, y1], axis=1)
    x0, x1, y0, y1 = x0 - cx0, x1 - cx0, y0 - cy0, y1 - cy0
    flat = np.ascontiguousarray(gray[cy0:cy1, cx0:cx1]).ravel()
    # background: median of the window's border, rows 0 and -1 then columns 0 and -1 (corners twice)
    one = np.ones_like(x0)
    parts = [_rect_pixels(x0, y0, x1, y0 + one, cw), _rect_pixels(x0, y1 - one, x1, y1, cw),
             _rect_pixels(x0, y0, x0 + one, y1, cw), _rect_pixels(x1 - one, y0, x1, y1, cw)]
    bidx = np.concatenate([p[0] for p in parts])
    bseg = np.concatenate([p[1] for p in parts])
    bg = _segment_medians(flat[bidx], bseg, m)
    # every window pixel, window after window; peaks: the window's maximum
    widx, wseg, wx, wy = _rect_pixels(x0, y0, x1, y1, cw)
    wsize = (x1 - x0) * (y1 - y0)
    vals = flat[widx]
    peaks = np.maximum.reduceat(vals, np.cumsum(wsize) - wsize).astype(np.float64)
    # the grown mask of component k: the pixels within g (Chebyshev) of one of its pixels. Max filter
    # of the labels = min filter of the non-zero labels = k there and nowhere else: only k in reach.
    # Where they differ two components are in reach: such a window goes through the per-blob loop.
    lab16 = labels[cy0:cy1, cx0:cx1].astype(np.uint16)
    comp = keep[wseg]
    if g > 0:
        kernel = np.ones((2 * g + 1, 2 * g + 1), np.uint8)
        hi = cv2.dilate(lab16, kernel).ravel()[widx]
        lo = cv2.erode(lab16 - np.uint16(1), kernel).ravel()[widx].astype(np.int64) + 1  # 0 -> 65535 + 1
        mask = (hi == comp) & (lo == comp)
        clash = (hi != lo) & (lo != 65536)
    else:
        mask = lab16.ravel()[widx] == comp
        clash = np.zeros(0, bool)
    wgt = np.clip(vals - bg[wseg], 0.0, None) * mask
    sw = np.bincount(wseg, wgt, m)
    sx = np.bincount(wseg, wgt * wx, m) + cx0 * sw
    sy = np.bincount(wseg, wgt * wy, m) + cy0 * sw
    with np.errstate(invalid="ignore", divide="ignore"):
        cents = np.stack([sx / sw, sy / sw], axis=1)
    valid = sw > 0
    if clash.any():  # two components within reach of a window pixel: the per-blob definition there
        j = np.unique(wseg[clash])
        cents[j], valid[j] = _blob_moments(gray, labels, keep[j], wins[j], g)
    return cents, valid, peaks


def _blob_moments(gray, labels, comps, wins, g):
    """Centroids (len(comps), 2) and validity of the given components, one window (x0, y0, x1, y1)
    at a time."""
    cents = np.zeros((len(comps), 2))
    valid = np.zeros(len(comps), bool)
    for i, (k, (x0, y0, x1, y1)) in enumerate(zip(comps, wins)):
        win = gray[y0:y1, x0:x1].astype(np.float64)
        border = np.concatenate([win[0], win[-1], win[:, 0], win[:, -1]])
        bg = float(np.median(border))
        mask = (labels[y0:y1, x0:x1] == k).astype(np.uint8)
        if g > 0:
            mask = cv2.dilate(mask, np.ones((2 * g + 1, 2 * g + 1), np.uint8))
        wgt = np.clip(win - bg, 0.0, None) * mask
        s = wgt.sum()
        if s > 0:
            ys, xs = np.mgrid[y0:y1, x0:x1]
            cents[i] = ((wgt * xs).sum() / s, (wgt * ys).sum() / s)
            valid[i] = True
    return cents, valid


def _detect_blobs_loop(gray, labels, stats, n, thr, params) -> Blobs:
    """The per-blob definition (one Python iteration per component)."""
    cents, areas, peaks = [], [], []
    h, w = gray.shape
    g = params.grow
    for k in range(1, n):
        x, y, bw, bh, area = stats[k]
        if not params.min_area <= area <= params.max_area:
            continue
        if area / float(bw * bh) < params.min_fill or max(bw, bh) > params.max_aspect * min(bw, bh):
            continue
        x0, y0, x1, y1 = max(x - g - 1, 0), max(y - g - 1, 0), min(x + bw + g + 1, w), min(y + bh + g + 1, h)
        c, ok = _blob_moments(gray, labels, [k], [(x0, y0, x1, y1)], g)
        if not ok[0]:
            continue
        cents.append(c[0])
        areas.append(area)
        peaks.append(float(gray[y0:y1, x0:x1].max()))
    return Blobs(np.array(cents, dtype=float).reshape(-1, 2), np.array(areas), np.array(peaks), thr)


def detect_blobs_per_blob(image: np.ndarray, params: BlobParams | None = None) -> Blobs:
    """:func:`detect_blobs` one Python iteration per component (the implementation before issue 18):
    the same result, kept as the reference for the tests and bench/frame_profile.py."""
    params = params or BlobParams()
    gray = _gray(image, "detect_blobs")
    thr = params.threshold if params.threshold is not None else auto_threshold(gray)
    _, binary = cv2.threshold(gray, thr, 255, cv2.THRESH_BINARY)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8)
    return _detect_blobs_loop(gray, labels, stats, n, thr, params)


def _measure_canvas(gray, labels, n, keep, x0, y0, x1, y1, g):
    """:func:`_measure` for a small image (the windows' canvas, fewer than 65535 labels), on the
    pixels within reach of one component only rather than on gathers of the windows: here the cost
    is the number of numpy calls and passes over the canvas.
    The same definition: the weight of a pixel for component k is grey - background(k) (clipped at 0) if the
    pixel is within ``grow`` of k (then inside k's window), the background the median of the window's
    border, the peak the window's maximum; components with another one within reach of their grown
    mask go through the per-blob loop (:func:`_blob_moments`)."""
    m = keep.size
    cw = gray.shape[1]
    flat = gray.ravel()
    # background: the border of each window, its four sides as runs of flat indices
    ww, wh = x1 - x0, y1 - y0
    counts = np.concatenate([ww, ww, wh, wh])
    starts = np.concatenate([y0 * cw + x0, (y1 - 1) * cw + x0, y0 * cw + x0, y0 * cw + x1 - 1])
    strides = np.repeat(np.array([1, 1, cw, cw]), m)
    run = np.repeat(np.arange(4 * m), counts)
    pos = np.arange(run.size) - np.repeat(np.cumsum(counts) - counts, counts)
    v = np.sort((run % m) * 256 + flat[starts[run] + pos * strides[run]]) & 255  # by window, then grey
    nb = 2 * (ww + wh)
    first = np.cumsum(nb) - nb
    bgl = np.zeros(n)
    bgl[keep] = 0.5 * (v[first + (nb - 1) // 2] + v[first + nb // 2])
    # the one component within reach of each pixel (max filter of the labels = min filter of the
    # non-zero labels), 0 where none is or two are (a clash)
    small = labels.astype(np.uint8 if n < 256 else np.uint16)  # the filters are faster on 8 bits
    if g > 0:
        kernel = np.ones((2 * g + 1, 2 * g + 1), np.uint8)
        one = small.dtype.type(1)
        hi = cv2.dilate(small, kernel)
        single = hi == cv2.erode(small - one, kernel) + one  # none in reach: the largest value + 1 = 0
        owner = hi * single
    else:
        single, owner = None, small
    xy = cv2.findNonZero(owner.astype(bool).view(np.uint8))  # every pixel within reach of one component
    xx, yy = (xy.reshape(-1, 2).T if xy is not None else np.zeros((2, 0), np.int32)).astype(np.int64)
    own = yy * cw + xx
    o = owner.ravel()[own]
    wgt = flat[own] - bgl[o]
    np.maximum(wgt, 0.0, out=wgt)
    sw = np.bincount(o, wgt, n)[keep]
    sx = np.bincount(o, wgt * xx, n)[keep]
    sy = np.bincount(o, wgt * yy, n)[keep]
    valid = sw > 0
    cents = np.zeros((m, 2))
    np.divide(np.stack([sx, sy], axis=1), sw[:, None], out=cents, where=valid[:, None])
    peaks = np.array([gray[ya:yb, xa:xb].max()  # the window's maximum
                      for ya, yb, xa, xb in zip(y0.tolist(), y1.tolist(), x0.tolist(), x1.tolist())],
                     np.float64)
    if single is not None and not single.all():  # the components within reach of a clash
        near = cv2.dilate((~single).view(np.uint8), kernel).view(bool)
        j = np.flatnonzero(np.isin(keep, labels[near]))
        if j.size:
            wins = np.stack([x0, y0, x1, y1], axis=1)[j]
            cents[j], valid[j] = _blob_moments(gray, labels, keep[j], wins, g)
    return cents, valid, peaks


def _pack(ws: list, hs: list, gap: int) -> tuple[list, list, int, int]:
    """Places of rectangles (widths, heights) in one image, row after row (tallest first), ``gap``
    blank pixels between them and after the last row and column: (x, y) of each, image width, height."""
    width = max(max(ws), int(sum((a + gap) * (b + gap) for a, b in zip(ws, hs)) ** 0.5) + 1)
    px, py = [0] * len(ws), [0] * len(ws)
    x = y = row_h = 0
    for i in sorted(range(len(ws)), key=lambda i: -hs[i]):
        if x > 0 and x + ws[i] > width:
            x, y, row_h = 0, y + row_h + gap, 0
        px[i], py[i] = x, y
        x += ws[i] + gap
        row_h = max(row_h, hs[i])
    return px, py, width + gap, y + row_h + gap


# a component cut by a window's side: the window grows this many times at most, then None (whole image)
WINDOW_GROW_ROUNDS = 4


def detect_blobs_in_windows(image: np.ndarray, windows: np.ndarray, threshold: float,
                            params: BlobParams | None = None) -> Blobs | None:
    """The blobs of ``detect_blobs(image, BlobParams(threshold=threshold, ...))`` that have a pixel in
    one of the windows (k, 4) [x0, y0, x1, y1) (pixels, clipped to the image; a window grown as below
    may hold more), each the same blob (the same component, area, peak, and centroid to float64
    rounding; not in the same order): only the windows' pixels are thresholded and labelled.

    The windows are laid side by side into one small image (a canvas), ``grow`` + 1 blank pixels
    between them, which is thresholded and labelled once. A component that touches a window's side
    inside the image may go on outside it, and a blob whose centroid window (its box + ``grow`` + 1)
    leaves its window would read pixels the window lacks: such a component found whole (with its
    centroid window) in another window is that window's blob; otherwise its window grows to take it
    in and the canvas is made again, at most WINDOW_GROW_ROUNDS times; None if it is still not settled
    (the caller then detects in the whole image). A blob whole in two overlapping windows is one blob
    (the same box and area). None too for no window, or a threshold below 0 (the canvas' blank pixels
    would be foreground). The per-component bookkeeping is in plain Python: a frame has a few tens of
    components, for which numpy's per-call cost is more than the work."""
    params = params or BlobParams()
    gray = _gray(image, "detect_blobs_in_windows")
    h, w = gray.shape
    g = params.grow
    thr = float(threshold)
    win = np.asarray(windows, float).reshape(-1, 4)
    if not np.all(np.isfinite(win)):
        raise ValueError("detect_blobs_in_windows: windows must be finite")
    if win.shape[0] == 0 or thr < 0:
        return None
    r = np.clip(np.round(win), 0, [w, h, w, h]).astype(np.int64)
    rects = [q for q in r.tolist() if q[2] > q[0] and q[3] > q[1]]
    if not rects or len(rects) >= 65535:
        return None
    lo_a, hi_a, fill, aspect = params.min_area, params.max_area, params.min_fill, params.max_aspect
    for _ in range(WINDOW_GROW_ROUNDS + 1):
        ws, hs = [q[2] - q[0] for q in rects], [q[3] - q[1] for q in rects]
        px, py, cw, ch = _pack(ws, hs, g + 1)
        canvas = np.zeros((ch, cw), np.uint8)
        tile = np.zeros((ch, cw), np.uint16)  # window index + 1
        for i, (x0, y0, x1, y1) in enumerate(rects):
            canvas[py[i]:py[i] + y1 - y0, px[i]:px[i] + x1 - x0] = gray[y0:y1, x0:x1]
            tile[py[i]:py[i] + y1 - y0, px[i]:px[i] + x1 - x0] = i + 1
        _, binary = cv2.threshold(canvas, thr, 255, cv2.THRESH_BINARY)
        # on a small image OpenCV's statistics cost less than _components' (a sort of the pixels)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8, ltype=cv2.CV_32S)
        if n >= np.iinfo(np.uint16).max:
            return None
        tid = (tile[stats[1:, 1], stats[1:, 0]].astype(np.int64) - 1).tolist()  # the box's corner's window
        comps, bad = [], []  # per component: window, image box, area, kept, centroid window
        for k, ((cx, cy, bw, bh, area), i) in enumerate(zip(stats[1:].tolist(), tid)):
            X0, Y0, X1, Y1 = rects[i]
            X, Y = cx - px[i] + X0, cy - py[i] + Y0
            cut = (X == X0 > 0) or (X + bw == X1 < w) or (Y == Y0 > 0) or (Y + bh == Y1 < h)
            ok = (lo_a <= area <= hi_a and not area / float(bw * bh) < fill
                  and max(bw, bh) <= aspect * min(bw, bh))
            x0, y0 = max(X - g - 1, 0), max(Y - g - 1, 0)
            x1, y1 = min(X + bw + g + 1, w), min(Y + bh + g + 1, h)
            comps.append([i, X, Y, bw, bh, area, ok, x0, y0, x1, y1, cut])
            if cut or (ok and (x0 < X0 or y0 < Y0 or x1 > X1 or y1 > Y1)):
                bad.append(k)
        grow = []
        for k in bad:
            c = comps[k]
            # whole (with its centroid window) in another window: that window's blob. One of its pixels
            # is there, in a component neither cut nor out
            i = c[0]
            cx, cy = int(stats[k + 1, 0]), int(stats[k + 1, 1])  # a pixel of it: on its box's top row
            cx += int(np.argmax(labels[cy, cx:cx + c[3]] == k + 1))
            qx, qy = cx - px[i] + rects[i][0], cy - py[i] + rects[i][1]
            covered = False
            for j, (X0, Y0, X1, Y1) in enumerate(rects):
                if j != i and X0 <= qx < X1 and Y0 <= qy < Y1:
                    there = int(labels[qy - Y0 + py[j], qx - X0 + px[j]]) - 1  # >= 0: the same pixels
                    if there not in bad:
                        covered = True
                        break
            if covered:
                c[6] = False
            elif not (c[11] and c[5] > hi_a):  # too large already: not a blob whatever its rest
                grow.append(c)
        if not grow:
            break
        # grow: the component's centroid window, and as far again as it is long where it is cut
        for i, X, Y, bw, bh, area, ok, x0, y0, x1, y1, cut in grow:
            e = (max(bw, bh) if cut else 0) + 1
            q = rects[i]
            rects[i] = [min(q[0], max(x0 - e, 0)), min(q[1], max(y0 - e, 0)), max(q[2], min(x1 + e, w)),
                        max(q[3], min(y1 + e, h))]
    else:
        return None
    # kept blobs, once each (a blob whole in two overlapping windows: the same box and area)
    seen, keep, win_c = set(), [], []
    for k, (i, X, Y, bw, bh, area, ok, x0, y0, x1, y1, cut) in enumerate(comps):
        if ok and (X, Y, bw, bh, area) not in seen:
            seen.add((X, Y, bw, bh, area))
            dx, dy = rects[i][0] - px[i], rects[i][1] - py[i]  # image = canvas + (dx, dy)
            keep.append(k + 1)
            win_c.append((x0 - dx, y0 - dy, x1 - dx, y1 - dy, dx, dy, area))
    if not keep:
        return Blobs(np.zeros((0, 2)), np.array([]), np.array([]), thr)
    keep = np.array(keep)
    x0, y0, x1, y1, dx, dy, area = np.array(win_c, np.int64).T
    cents, valid, peaks = _measure_canvas(canvas, labels, n, keep, x0, y0, x1, y1, g)
    cents += np.stack([dx, dy], axis=1)
    return Blobs(cents[valid].reshape(-1, 2), area[valid].astype(np.int32), peaks[valid], thr)
