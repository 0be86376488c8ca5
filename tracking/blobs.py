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


def _components(binary: np.ndarray, gray: np.ndarray | None = None):
    """8-connected components of a 0 / 255 image: (n, labels, stats) as cv2.connectedComponentsWithStats
    (stats rows x, y, width, height, area; row 0, the background, left at zero), the statistics from
    the foreground pixels only (cv2.findNonZero): the labelling alone costs a fraction of the labelling
    with statistics over the whole image. With ``gray``, also each component's brightest grey level
    (n,) and one of its pixels (n, 2) (x, y) (row 0: zeros)."""
    n, labels = cv2.connectedComponents(binary, connectivity=8, ltype=cv2.CV_32S)
    stats = np.zeros((n, 5), np.int32)
    top, pixel = np.zeros(n, np.uint8), np.zeros((n, 2), np.int64)
    if n <= 1:
        return (n, labels, stats) if gray is None else (n, labels, stats, top, pixel)
    xy = cv2.findNonZero(binary).reshape(-1, 2)
    lab = labels[xy[:, 1], xy[:, 0]]
    order = np.argsort(lab, kind="stable")
    lab, x, y = lab[order], xy[order, 0], xy[order, 1]
    counts = np.bincount(lab, minlength=n)[1:]
    start = np.cumsum(counts) - counts
    xmin, xmax = np.minimum.reduceat(x, start), np.maximum.reduceat(x, start)
    ymin, ymax = np.minimum.reduceat(y, start), np.maximum.reduceat(y, start)
    stats[1:] = np.stack([xmin, ymin, xmax - xmin + 1, ymax - ymin + 1, counts], axis=1)
    if gray is None:
        return n, labels, stats
    top[1:] = np.maximum.reduceat(gray[y, x], start)
    pixel[1:, 0], pixel[1:, 1] = x[start], y[start]
    return n, labels, stats, top, pixel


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


def _measure_canvas(gray, labels, binary, n, keep, area, top, x0, y0, x1, y1, g):
    """:func:`_measure` for a small image (the windows' canvas, fewer than 65535 labels, ``binary``
    its thresholded image, ``area`` the kept components' areas, ``top`` each component's brightest grey
    level, as ``_components`` gives it), on the pixels within reach of one component only rather than on gathers of the windows:
    here the cost is the number of numpy calls and passes over the canvas, not the pixels. The same
    definition: the weight of a pixel for component k is grey - background(k) (clipped at 0) if the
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
    # peaks: the window's maximum is its component's brightest pixel (the other pixels in it are below
    # the threshold) unless another component has pixels in the window: then the window is read
    ii = cv2.integral(binary, sdepth=cv2.CV_32S).ravel()
    iw = cw + 1
    fg = ii[y1 * iw + x1] - ii[y0 * iw + x1] - ii[y1 * iw + x0] + ii[y0 * iw + x0]
    peaks = top[keep].astype(np.float64)
    for j in np.flatnonzero(fg != 255 * area).tolist():
        peaks[j] = float(gray[y0[j]:y1[j], x0[j]:x1[j]].max())
    if single is not None and not single.all():  # the components within reach of a clash
        near = cv2.dilate((~single).view(np.uint8), kernel).view(bool)
        j = np.flatnonzero(np.isin(keep, labels[near]))
        if j.size:
            wins = np.stack([x0, y0, x1, y1], axis=1)[j]
            cents[j], valid[j] = _blob_moments(gray, labels, keep[j], wins, g)
    return cents, valid, peaks


def _pack(ws: np.ndarray, hs: np.ndarray, gap: int) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Places of rectangles (widths, heights) in one image, row after row (tallest first), ``gap``
    blank pixels between them and after the last row and column: (x, y) of each, image width, height."""
    width = max(int(ws.max()), int(np.sqrt(float(np.sum((ws + gap) * (hs + gap))))) + 1)
    px, py = np.zeros(ws.size, np.int64), np.zeros(ws.size, np.int64)
    x = y = row_h = 0
    for i in np.argsort(-hs, kind="stable").tolist():
        wi, hi = int(ws[i]), int(hs[i])
        if x > 0 and x + wi > width:
            x, y, row_h = 0, y + row_h + gap, 0
        px[i], py[i] = x, y
        x += wi + gap
        row_h = max(row_h, hi)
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
    leaves its window would read pixels the window lacks: that window grows to take the component in
    (with its centroid window) and the canvas is made again, at most WINDOW_GROW_ROUNDS times; None if
    it is still not settled (the caller then detects in the whole image). A component found whole in
    two overlapping windows is one blob (the same box and area). None too for no window, or a
    threshold below 0 (the canvas' blank pixels would be foreground)."""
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
    r = r[(r[:, 2] > r[:, 0]) & (r[:, 3] > r[:, 1])]
    if r.shape[0] == 0:
        return None
    for _ in range(WINDOW_GROW_ROUNDS + 1):
        rw, rh = r[:, 2] - r[:, 0], r[:, 3] - r[:, 1]
        px, py, cw, ch = _pack(rw, rh, g + 1)
        canvas = np.zeros((ch, cw), np.uint8)
        for (x0, y0, x1, y1), cx, cy in zip(r.tolist(), px.tolist(), py.tolist()):
            canvas[cy:cy + y1 - y0, cx:cx + x1 - x0] = gray[y0:y1, x0:x1]
        _, binary = cv2.threshold(canvas, thr, 255, cv2.THRESH_BINARY)
        n, labels, stats, top, pixel = _components(binary, canvas)
        if n >= np.iinfo(np.uint16).max:
            return None
        st = stats[1:].astype(np.int64)
        # the window of each component: the one holding its box's corner (the windows are apart)
        ri = np.argmax((st[:, :1] >= px) & (st[:, :1] < px + rw) & (st[:, 1:2] >= py) & (st[:, 1:2] < py + rh), axis=1)
        wx0, wy0, wx1, wy1 = r[ri].T
        bx, by, bw, bh = st[:, 0] - px[ri], st[:, 1] - py[ri], st[:, 2], st[:, 3]  # box, window coordinates
        X, Y = bx + wx0, by + wy0  # image coordinates
        cut = ((bx == 0) & (wx0 > 0)) | ((bx + bw == rw[ri]) & (wx1 < w)) | \
              ((by == 0) & (wy0 > 0)) | ((by + bh == rh[ri]) & (wy1 < h))
        ok = _passes(st, params)
        # the centroid window of a kept blob, image coordinates
        x0, y0 = np.maximum(X - g - 1, 0), np.maximum(Y - g - 1, 0)
        x1, y1 = np.minimum(X + bw + g + 1, w), np.minimum(Y + bh + g + 1, h)
        out = ok & ((x0 < wx0) | (y0 < wy0) | (x1 > wx1) | (y1 > wy1))
        bad = cut | out
        if bad.any():
            # a component whole (and with its centroid window) in another window is that window's
            # blob: one of its pixels is there, in a component neither cut nor out
            b = np.flatnonzero(bad)
            qx, qy = pixel[b + 1, 0] - px[ri[b]] + wx0[b], pixel[b + 1, 1] - py[ri[b]] + wy0[b]
            inside = (qx[:, None] >= r[:, 0]) & (qx[:, None] < r[:, 2]) & (qy[:, None] >= r[:, 1]) & (qy[:, None] < r[:, 3])
            inside[np.arange(b.size), ri[b]] = False
            bi, wi = np.nonzero(inside)
            there = labels[qy[bi] - r[wi, 1] + py[wi], qx[bi] - r[wi, 0] + px[wi]]  # > 0: the same pixels
            covered = np.zeros(b.size, bool)
            covered[bi[~bad[there - 1]]] = True
            ok[b[covered]] = False
            bad[b[covered]] = False
            bad &= ~(cut & (st[:, 4] > params.max_area))  # too large already: not a blob whatever its rest
        bad = np.flatnonzero(bad)
        if bad.size == 0:
            break
        # grow: the component's centroid window, and as far again as it is long where it is cut
        e = np.where(cut[bad], np.maximum(bw[bad], bh[bad]), 0) + 1
        grown = np.stack([np.maximum(x0[bad] - e, 0), np.maximum(y0[bad] - e, 0),
                          np.minimum(x1[bad] + e, w), np.minimum(y1[bad] + e, h)], axis=1)
        i = ri[bad]
        np.minimum.at(r[:, 0], i, grown[:, 0])
        np.minimum.at(r[:, 1], i, grown[:, 1])
        np.maximum.at(r[:, 2], i, grown[:, 2])
        np.maximum.at(r[:, 3], i, grown[:, 3])
    else:
        return None
    # kept blobs, once each (a blob whole in two overlapping windows: the same box and area)
    key = (((st[:, 4] * (h + 1) + bh) * (w + 1) + bw) * (h + 1) + Y) * (w + 1) + X
    keep = np.flatnonzero(ok)
    keep = keep[np.unique(key[keep], return_index=True)[1]]
    if keep.size == 0:
        return Blobs(np.zeros((0, 2)), np.array([]), np.array([]), thr)
    # the centroid windows in canvas coordinates (inside their window: checked above)
    dx, dy = wx0[keep] - px[ri[keep]], wy0[keep] - py[ri[keep]]
    cents, valid, peaks = _measure_canvas(canvas, labels, binary, n, keep + 1, st[keep, 4], top, x0[keep] - dx, y0[keep] - dy,
                                          x1[keep] - dx, y1[keep] - dy, g)
    cents += np.stack([dx, dy], axis=1)
    return Blobs(cents[valid].reshape(-1, 2), st[keep, 4][valid], peaks[valid], thr)
