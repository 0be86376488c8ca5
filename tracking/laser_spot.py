"""Laser spot detection constrained to the calibrated laser epipolar line ([AEH01] section 4.2).

The spot of a laser rigidly fixed to the camera always lies on one image line (the image of the
beam). The detector looks only in a narrow band around it: the band is resampled into a straight
strip (cv2.remap), a morphological top-hat removes the shading of the faces (steps between faces
are wider than the structuring element), and the strongest residual peak within ``band_px`` of the
line is the spot. Its sub-pixel position is the weighted centroid of the top-hat response; its
position along the line is the signed coordinate ``s`` (pixels) from a fixed origin (the foot of
the perpendicular from the principal point), along a fixed direction. The confidence is the peak
height over the expected spot contrast, clipped to [0, 1]. No peak over the threshold: ``found``
False and a reason (never a guess).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


def _blur_kernel(sigma: float) -> np.ndarray | None:
    """The float32 Gaussian kernel cv2.GaussianBlur(float32 image, (0, 0), sigma) applies, if
    cv2.sepFilter2D with it straight on the uint8 image gives the same values to float32 rounding
    (OpenCV sums the uint8 rows in another order: differences of 1e-5 grey levels, which leave the
    spot where it was); checked once on a random patch, so a change of OpenCV's kernel size rule
    falls back to the conversion. None then."""
    if not sigma > 0:
        return None
    k = cv2.getGaussianKernel(int(round(sigma * 4 * 2 + 1)) | 1, sigma, cv2.CV_32F)
    patch = np.random.default_rng(0).integers(0, 256, (24, 40), dtype=np.uint8)
    diff = np.abs(cv2.sepFilter2D(patch, cv2.CV_32F, k, k)
                  - cv2.GaussianBlur(patch.astype(np.float32), (0, 0), sigma))
    return k if diff.max() < 1e-3 else None


class EpipolarLine:
    """The laser's image line (a, b, c) (pixels) with a fixed origin and direction for s."""

    def __init__(self, line_px, origin_hint=(320.0, 240.0)) -> None:
        l = np.asarray(line_px, float).reshape(3)
        n = float(np.hypot(l[0], l[1]))
        if not np.isfinite(n) or n == 0.0:
            raise ValueError(f"EpipolarLine: not a line {line_px}")
        self.line = l / n
        a, b, c = self.line
        d = np.array([-b, a])
        if d[1] < 0 or (d[1] == 0 and d[0] < 0):  # fixed orientation: downwards in the image
            d = -d
        self.direction = d
        self.normal = np.array([a, b])
        q = np.asarray(origin_hint, float)
        self.origin = q - (self.normal @ q + c) * self.normal

    def s_of(self, p) -> float:
        return float((np.asarray(p, float) - self.origin) @ self.direction)

    def point(self, s: float) -> np.ndarray:
        return self.origin + s * self.direction

    def distance(self, p) -> float:
        return float(np.asarray(p, float) @ self.normal + self.line[2])


@dataclass(frozen=True)
class SpotParams:
    band_px: float = 4.0  # the spot must be within this distance of the line
    context_px: int = 8  # extra strip width around the band for the top-hat
    tophat_px: int = 11  # structuring element (> spot diameter, < face widths)
    min_peak: float = 35.0  # grey levels above the local background (texture + noise reach ~25)
    expected_peak: float = 50.0  # for the confidence
    blur_sigma: float = 0.7


@dataclass
class SpotResult:
    found: bool
    pixel: np.ndarray | None
    s: float | None
    confidence: float
    peak: float
    reason: str = ""


class LaserSpotDetector:
    """``impl``: "fast" (the strip filtered chunk by chunk: only the pixels the band reads are
    blurred) or "reference" (the whole image blurred, the code path before issue 18); both give the
    same spot (to float32 rounding of the blurred values)."""

    CHUNK = 96  # strip columns (1 px along the line each) per blurred image crop in the fast path

    def __init__(self, epipolar: EpipolarLine, image_size: tuple[int, int], params: SpotParams | None = None,
                 impl: str = "fast") -> None:
        if impl not in ("fast", "reference"):
            raise ValueError(f"LaserSpotDetector: impl must be 'fast' or 'reference', got {impl!r}")
        self.reference = impl == "reference"
        self.epi = epipolar
        self.p = params or SpotParams()
        w, h = image_size
        self.image_size = (int(w), int(h))
        # the part of the line inside the image: s range
        ss = []
        a, b, c = self.epi.line
        for x in (0.0, w - 1.0):
            if abs(b) > 1e-12:
                y = -(a * x + c) / b
                if 0 <= y <= h - 1:
                    ss.append(self.epi.s_of([x, y]))
        for y in (0.0, h - 1.0):
            if abs(a) > 1e-12:
                x = -(b * y + c) / a
                if 0 <= x <= w - 1:
                    ss.append(self.epi.s_of([x, y]))
        if len(ss) < 2:
            raise ValueError("LaserSpotDetector: the epipolar line does not cross the image")
        self.s_min, self.s_max = min(ss), max(ss)
        half = int(np.ceil(self.p.band_px)) + self.p.context_px
        self.offsets = np.arange(-half, half + 1, dtype=np.float32)
        self.s_samples = np.arange(self.s_min, self.s_max, 1.0, dtype=np.float32)
        P = (self.epi.origin[None, None, :] + self.s_samples[None, :, None] * self.epi.direction[None, None, :]
             + self.offsets[:, None, None] * self.epi.normal[None, None, :])
        self.map_x = P[..., 0].astype(np.float32)
        self.map_y = P[..., 1].astype(np.float32)
        self.kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (self.p.tophat_px, self.p.tophat_px))
        self.band = np.abs(self.offsets) <= self.p.band_px
        self._kernel = _blur_kernel(self.p.blur_sigma)
        self._plan_chunks()

    def _plan_chunks(self) -> None:
        """The fast path's fixed plan (the line does not move): the strip transposed (one row per
        sample along the line, so a chunk of it is contiguous), cut into chunks of ``CHUNK`` rows; per
        chunk the image crop its samples read (bilinear neighbours and the blur's reach included,
        clipped to the image, whose borders are then handled as the whole image's), its maps in
        crop pixels (an integer shift: the same interpolation weights) and its buffers."""
        w, h = self.image_size
        s = self.p.blur_sigma
        ksize = int(round(s * 4 * 2 + 1)) | 1 if s > 0 else 1  # OpenCV's rule for float32 images
        m = ksize // 2 + 2
        mx, my = self.map_x.T, self.map_y.T  # (n_s, n_off)
        n_s = mx.shape[0]
        self.strip_t = np.empty((n_s, len(self.offsets)), np.float32)
        self.chunks = []
        for j0 in range(0, n_s, self.CHUNK):
            j1 = min(n_s, j0 + self.CHUNK)
            cx, cy = mx[j0:j1], my[j0:j1]
            # the pixels read (outside the image: its border, replicated), widened by the blur's reach
            x0 = max(0, int(np.floor(np.clip(cx.min(), 0, w - 1))) - m)
            y0 = max(0, int(np.floor(np.clip(cy.min(), 0, h - 1))) - m)
            x1 = min(w, int(np.floor(np.clip(cx.max(), 0, w - 1))) + m + 2)
            y1 = min(h, int(np.floor(np.clip(cy.max(), 0, h - 1))) + m + 2)
            hw = (y1 - y0, x1 - x0)
            self.chunks.append(((x0, y0, x1, y1), np.ascontiguousarray(cx - np.float32(x0)),
                                np.ascontiguousarray(cy - np.float32(y0)), self.strip_t[j0:j1],
                                np.empty(hw, np.float32), np.empty(hw, np.float32)))

    def _strip_fast(self, g: np.ndarray) -> np.ndarray:
        """The top-hat of the strip (n_off, n_s), as the reference's."""
        k = self._kernel if g.dtype == np.uint8 else None
        for (x0, y0, x1, y1), cx, cy, dst, f, b in self.chunks:
            if k is not None:  # the blur of the float32 crop, straight from its uint8 pixels
                cv2.sepFilter2D(g[y0:y1, x0:x1], cv2.CV_32F, k, k, dst=b)
                f = b
            else:
                np.copyto(f, g[y0:y1, x0:x1])
                if self.p.blur_sigma > 0:
                    cv2.GaussianBlur(f, (0, 0), self.p.blur_sigma, dst=b)
                    f = b
            cv2.remap(f, cx, cy, cv2.INTER_LINEAR, dst=dst, borderMode=cv2.BORDER_REPLICATE)
        # OpenCV's morphology is faster along rows: back to the reference's layout (a copy) first
        return cv2.morphologyEx(cv2.transpose(self.strip_t), cv2.MORPH_TOPHAT, self.kernel)

    def detect(self, image: np.ndarray) -> SpotResult:
        g = image
        if g.ndim == 3:
            g = g[..., 2]  # red channel (bgr8): the spot is red
        if self.reference:
            g = g.astype(np.float32)
            if self.p.blur_sigma > 0:
                g = cv2.GaussianBlur(g, (0, 0), self.p.blur_sigma)
            strip = cv2.remap(g, self.map_x, self.map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            top = cv2.morphologyEx(strip, cv2.MORPH_TOPHAT, self.kernel)
            tb = np.where(self.band[:, None], top, 0.0)
            i, j = np.unravel_index(int(np.argmax(tb)), tb.shape)
            peak = float(tb[i, j])
        else:
            top = self._strip_fast(g)
            ib = np.flatnonzero(self.band)
            tb = top[ib[0]:ib[-1] + 1]  # the band's rows (top-hat >= 0: the rows outside never win)
            i, j = np.unravel_index(int(np.argmax(tb)), tb.shape)  # row-major: the reference's first maximum
            i += int(ib[0])
            peak = float(top[i, j])
        if peak < self.p.min_peak:
            return SpotResult(False, None, None, 0.0, peak,
                              f"no spot in the band (peak {peak:.1f} < {self.p.min_peak:.0f} grey levels)")
        r = 4
        i0, i1 = max(0, i - r), min(top.shape[0], i + r + 1)
        j0, j1 = max(0, j - r), min(top.shape[1], j + r + 1)
        win = top[i0:i1, j0:j1]
        wgt = np.clip(win - 0.3 * peak, 0, None)
        if wgt.sum() <= 0:
            return SpotResult(False, None, None, 0.0, peak, "degenerate spot window")
        oi = float((wgt.sum(1) * self.offsets[i0:i1]).sum() / wgt.sum())
        sj = float((wgt.sum(0) * self.s_samples[j0:j1]).sum() / wgt.sum())
        px = self.epi.origin + sj * self.epi.direction + oi * self.epi.normal
        conf = float(np.clip(peak / self.p.expected_peak, 0.0, 1.0))
        return SpotResult(True, px, self.epi.s_of(px), conf, peak)


class SpotTracker:
    """The spot followed over frames: a detection that jumps more than ``jump_px`` along the line
    from the last accepted one is held back (``found`` False, the reason says so) until it persists,
    within ``match_px`` of itself, for ``confirm_frames`` frames; then it is accepted (the beam did
    move to another surface: a real depth discontinuity).

    Why: a bright convex corner of a face against a darker one survives the top-hat like a spot. In
    the simulated lines_laser_generic run (simultaneous activation) one frame's detection jumped from
    s = 13 to s = -151 px to such a corner (peak 49 grey levels against the spot's 48) and the depth
    law answered with a one-frame command at the 0.1 m/s saturation. The spot moves along its line at
    |k| v: at most ~1 px per frame at the servo speeds, so 25 px is a generous gate."""

    def __init__(self, detector: LaserSpotDetector, jump_px: float = 25.0, confirm_frames: int = 3,
                 match_px: float = 3.0) -> None:
        self.detector = detector
        self.jump_px = float(jump_px)
        self.confirm_frames = int(confirm_frames)
        self.match_px = float(match_px)
        self.reset()

    def reset(self) -> None:
        self.s_last: float | None = None
        self._candidate: float | None = None
        self._count = 0
        self.rejected = 0

    def update(self, image: np.ndarray) -> SpotResult:
        r = self.detector.detect(image)
        if not r.found:
            return r
        if self.s_last is None or abs(r.s - self.s_last) <= self.jump_px:
            self.s_last, self._candidate, self._count = r.s, None, 0
            return r
        if self._candidate is not None and abs(r.s - self._candidate) <= self.match_px:
            self._count += 1
        else:
            self._candidate, self._count = r.s, 1
        if self._count >= self.confirm_frames:
            self.s_last, self._candidate, self._count = r.s, None, 0
            return r
        self.rejected += 1
        return SpotResult(False, None, None, 0.0, r.peak,
                          f"jump of {r.s - self.s_last:+.1f} px along the line (gate {self.jump_px:.0f} px): "
                          f"held until seen {self.confirm_frames} frames")
