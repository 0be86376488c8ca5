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


def detect_blobs(image: np.ndarray, params: BlobParams | None = None) -> Blobs:
    """Bright blobs in an 8-bit mono (or BGR) image.

    Vectorised over the components: the filters on the component statistics, the window border
    medians (one sort), the window maxima (``np.maximum.reduceat``) and the weighted moments
    (``np.bincount`` over the grown labels) have no per-blob Python loop. Components whose grown
    masks overlap (closer than ``2 * grow + 1`` pixels) go through :func:`_detect_blobs_loop`, the
    per-blob definition, so the result is that of the loop for every component."""
    params = params or BlobParams()
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if gray.dtype != np.uint8:
        raise ValueError(f"detect_blobs: expected an 8-bit image, got {gray.dtype}")
    thr = params.threshold if params.threshold is not None else auto_threshold(gray)
    _, binary = cv2.threshold(gray, thr, 255, cv2.THRESH_BINARY)
    n, labels, stats = _components(binary)
    h, w = gray.shape
    g = params.grow
    st = stats[1:].astype(np.int64)
    x, y, bw, bh, area = st.T
    ok = (area >= params.min_area) & (area <= params.max_area)
    ok &= ~(area / (bw * bh).astype(np.float64) < params.min_fill)
    ok &= np.maximum(bw, bh) <= params.max_aspect * np.minimum(bw, bh)
    keep = np.flatnonzero(ok) + 1  # component labels
    m = keep.size
    if m == 0:
        return Blobs(np.zeros((0, 2)), np.array([]), np.array([]), thr)
    x, y, bw, bh = stats[keep, :4].astype(np.int64).T
    area = stats[keep, 4]
    x0, y0 = np.maximum(x - g - 1, 0), np.maximum(y - g - 1, 0)
    x1, y1 = np.minimum(x + bw + g + 1, w), np.minimum(y + bh + g + 1, h)
    # everything below happens in the rectangle holding every window
    cx0, cy0, cx1, cy1 = int(x0.min()), int(y0.min()), int(x1.max()), int(y1.max())
    cw = cx1 - cx0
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
    lab = labels[cy0:cy1, cx0:cx1]
    if n >= np.iinfo(np.uint16).max:
        return _detect_blobs_loop(gray, labels, stats, n, thr, params)
    lab16 = lab.astype(np.uint16)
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
        cents[j], valid[j] = _blob_moments(gray, labels, keep[j], stats, g)
    return Blobs(cents[valid].reshape(-1, 2), area[valid], peaks[valid], thr)


def _blob_moments(gray, labels, comps, stats, g):
    """Centroids (len(comps), 2) and validity of the given components, one window at a time."""
    h, w = gray.shape
    cents = np.zeros((len(comps), 2))
    valid = np.zeros(len(comps), bool)
    for i, k in enumerate(comps):
        x, y, bw, bh, _ = stats[k]
        x0, y0, x1, y1 = max(x - g - 1, 0), max(y - g - 1, 0), min(x + bw + g + 1, w), min(y + bh + g + 1, h)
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
        c, ok = _blob_moments(gray, labels, [k], stats, g)
        if not ok[0]:
            continue
        x0, y0, x1, y1 = max(x - g - 1, 0), max(y - g - 1, 0), min(x + bw + g + 1, w), min(y + bh + g + 1, h)
        cents.append(c[0])
        areas.append(area)
        peaks.append(float(gray[y0:y1, x0:x1].max()))
    return Blobs(np.array(cents, dtype=float).reshape(-1, 2), np.array(areas), np.array(peaks), thr)


def detect_blobs_per_blob(image: np.ndarray, params: BlobParams | None = None) -> Blobs:
    """:func:`detect_blobs` one Python iteration per component (the implementation before issue 18):
    the same result, kept as the reference for the tests and bench/frame_profile.py."""
    params = params or BlobParams()
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if gray.dtype != np.uint8:
        raise ValueError(f"detect_blobs: expected an 8-bit image, got {gray.dtype}")
    thr = params.threshold if params.threshold is not None else auto_threshold(gray)
    _, binary = cv2.threshold(gray, thr, 255, cv2.THRESH_BINARY)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8)
    return _detect_blobs_loop(gray, labels, stats, n, thr, params)
