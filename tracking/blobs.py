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


def detect_blobs(image: np.ndarray, params: BlobParams | None = None) -> Blobs:
    """Bright blobs in an 8-bit mono (or BGR) image."""
    params = params or BlobParams()
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if gray.dtype != np.uint8:
        raise ValueError(f"detect_blobs: expected an 8-bit image, got {gray.dtype}")
    thr = params.threshold if params.threshold is not None else auto_threshold(gray)
    _, binary = cv2.threshold(gray, thr, 255, cv2.THRESH_BINARY)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8)
    h, w = gray.shape
    cents, areas, peaks = [], [], []
    g = params.grow
    for k in range(1, n):
        x, y, bw, bh, area = stats[k]
        if not params.min_area <= area <= params.max_area:
            continue
        if area / float(bw * bh) < params.min_fill or max(bw, bh) > params.max_aspect * min(bw, bh):
            continue
        x0, y0, x1, y1 = max(x - g - 1, 0), max(y - g - 1, 0), min(x + bw + g + 1, w), min(y + bh + g + 1, h)
        win = gray[y0:y1, x0:x1].astype(np.float64)
        border = np.concatenate([win[0], win[-1], win[:, 0], win[:, -1]])
        bg = float(np.median(border))
        mask = (labels[y0:y1, x0:x1] == k).astype(np.uint8)
        if g > 0:
            mask = cv2.dilate(mask, np.ones((2 * g + 1, 2 * g + 1), np.uint8))
        wgt = np.clip(win - bg, 0.0, None) * mask
        s = wgt.sum()
        if s <= 0:
            continue
        ys, xs = np.mgrid[y0:y1, x0:x1]
        cents.append(((wgt * xs).sum() / s, (wgt * ys).sum() / s))
        areas.append(area)
        peaks.append(win.max())
    return Blobs(np.array(cents, dtype=float).reshape(-1, 2), np.array(areas), np.array(peaks), thr)
