"""Moving-edges tracking of the three edges of an orthogonal trihedron ([AEH01] section 4.3), and
their junction.

Each edge is a segment from the junction J to its far end E_i (pixels). Every frame, for each edge:

1. prediction: J and E_i extrapolated at constant velocity from the last two frames;
2. moving edges (as ViSP's vpMeLine): sample points along the predicted segment (away from the
   junction, where the three edges meet), search along the segment's normal within +-``search_px``
   for the strongest intensity step **of the taught polarity and strength** (signed gradient along
   the normal: each edge of the trihedron separates two faces of different shades, so each has its
   own signed contrast), sub-pixel by a parabola through the peak;
3. samples whose search window would reach the predicted line of another edge (two edges coming
   close: the paper's complex motion) are skipped, so one edge's points never feed another's fit;
4. robust fit: total least squares with Tukey weights (IRLS), then the far end re-estimated by
   probing the step response along the line beyond and before the old end.

The junction is the least-squares common point of the three fitted lines. An edge with too few
inliers is reported lost (``TrihedronTrack.ok`` False, a reason): never a guessed line.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from servocell.servo.trihedron import junction_from_lines


@dataclass(frozen=True)
class EdgeTrackerParams:
    search_px: float = 8.0  # half-range of the normal search
    step_px: float = 0.5
    samples: int = 40  # sample points per edge
    skip_junction_px: float = 8.0  # no samples closer than this to the junction
    min_length_px: float = 20.0  # a shorter edge image is reported lost (an edge seen end-on)
    end_margin: float = 0.06  # fraction of the length kept clear at the far end
    min_response_ratio: float = 0.4  # a peak must reach this fraction of the taught step (same sign)
    min_inliers: int = 8
    min_inlier_fraction: float = 0.35
    tukey_c_px: float = 1.5
    blur_sigma: float = 0.8
    max_end_step_px: float = 4.0  # the far end moves at most this much beyond its prediction per frame


@dataclass
class TrihedronTrack:
    ok: bool
    reason: str
    lines: np.ndarray  # (3, 3) (a, b, c), a^2 + b^2 = 1, normal oriented: +90 deg from J -> E_i
    junction: np.ndarray  # (2,)
    ends: np.ndarray  # (3, 2) far ends (a pixel on each visible half)
    inliers: np.ndarray  # (3,) inlier counts
    points: list = field(default_factory=list, repr=False)  # per edge: (m, 2) inlier edge points


def _crop_box(shape, box, margin: int) -> tuple[int, int, int, int]:
    """The crop (x0, y0, x1, y1) (x1, y1 exclusive) filtered for the pixel box (x0, y0, x1, y1): the
    box widened by ``margin`` and clipped to the image; the whole image for None or a degenerate box."""
    h, w = shape[:2]
    if box is None:
        return 0, 0, w, h
    x0, y0 = max(0, int(np.floor(box[0])) - margin), max(0, int(np.floor(box[1])) - margin)
    x1, y1 = min(w, int(np.ceil(box[2])) + margin + 1), min(h, int(np.ceil(box[3])) + margin + 1)
    if x1 - x0 < 2 or y1 - y0 < 2:
        return 0, 0, w, h
    return x0, y0, x1, y1


def _valid_box(shape, crop, margin: int) -> tuple[int, int, int, int]:
    """Where a crop's filtered values equal the full image's (its own borders are filtered differently,
    the image's are not): (x0, y0, x1, y1) inclusive. A sample outside is treated as outside the image."""
    h, w = shape[:2]
    x0, y0, x1, y1 = crop
    return (1 if x0 == 0 else x0 + margin, 1 if y0 == 0 else y0 + margin,
            w - 2 if x1 == w else x1 - 1 - margin, h - 2 if y1 == h else y1 - 1 - margin)


class _Gradient:
    """The smoothed image gradient (gx, gy) of a region of interest, sampled bilinearly in full-image
    pixels. Only the region the edges can reach is filtered (a margin keeps the values there equal
    to the full image's); both components come from one gather."""

    MARGIN = 8  # > Gaussian radius + Sobel radius + the bilinear neighbour

    def __init__(self, image: np.ndarray, blur: float, box=None, reference: bool = False) -> None:
        g = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        self.shape = g.shape[:2]
        x0, y0, x1, y1 = _crop_box(self.shape, box, self.MARGIN)
        self.x0, self.y0 = x0, y0
        self.valid = _valid_box(self.shape, (x0, y0, x1, y1), self.MARGIN)
        roi = g[y0:y1, x0:x1].astype(np.float32)
        if blur > 0:
            roi = cv2.GaussianBlur(roi, (0, 0), blur)
        gx = cv2.Sobel(roi, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
        gy = cv2.Sobel(roi, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
        self.reference = reference
        if reference:
            self.G = np.dstack([gx, gy])  # (h', w', 2)
        else:
            self.hw = gx.shape
            self.gx, self.gy = gx.ravel(), gy.ravel()

    def inside(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        vx0, vy0, vx1, vy1 = self.valid
        return (x >= vx0) & (x <= vx1) & (y >= vy0) & (y <= vy1)

    def along(self, x: np.ndarray, y: np.ndarray, n: np.ndarray) -> np.ndarray:
        """The gradient's component along the unit vector n at full-image pixels (x, y) (bilinear)."""
        if not self.reference:
            return self._along_flat(x, y, n)
        hh, ww = self.G.shape[:2]
        x = np.clip(np.asarray(x, float) - self.x0, 0, ww - 1.001)
        y = np.clip(np.asarray(y, float) - self.y0, 0, hh - 1.001)
        x0, y0 = np.floor(x).astype(np.intp), np.floor(y).astype(np.intp)
        fx, fy = (x - x0)[..., None], (y - y0)[..., None]
        G = self.G
        v = ((1 - fx) * (1 - fy) * G[y0, x0] + fx * (1 - fy) * G[y0, x0 + 1]
             + (1 - fx) * fy * G[y0 + 1, x0] + fx * fy * G[y0 + 1, x0 + 1])
        return v @ np.asarray(n, float)

    def _along_flat(self, x, y, n):
        """:meth:`along` with one flat index per neighbour and the two components kept apart (no
        (..., 2) fancy indexing): the same products and sums."""
        hh, ww = self.hw
        x = np.clip(np.asarray(x, float) - self.x0, 0, ww - 1.001)
        y = np.clip(np.asarray(y, float) - self.y0, 0, hh - 1.001)
        xi, yi = np.floor(x), np.floor(y)
        fx, fy = x - xi, y - yi
        i00 = yi.astype(np.intp) * ww + xi.astype(np.intp)
        i01 = i00 + ww
        w00, w10, w01, w11 = (1 - fx) * (1 - fy), fx * (1 - fy), (1 - fx) * fy, fx * fy
        gx, gy = self.gx, self.gy
        vx = w00 * gx[i00] + w10 * gx[i00 + 1] + w01 * gx[i01] + w11 * gx[i01 + 1]
        vy = w00 * gy[i00] + w10 * gy[i00 + 1] + w01 * gy[i01] + w11 * gy[i01 + 1]
        n = np.asarray(n, float)
        return vx * n[0] + vy * n[1]


class _CropGradients:
    """The smoothed gradient (gx, gy) on a few small crops of the image (per edge: the band its
    samples reach), the same filters as :class:`_Gradient` (a crop's values equal the full image's
    more than ``EXACT`` px from its own borders, to float32 rounding). All the crops share one flat
    buffer, kept from frame to frame, so every sample of every edge is gathered at once by a flat
    index (crop offset + row * crop width + column)."""

    MARGIN = 6  # > EXACT
    EXACT = 5  # a crop's values are the full image's this far (px) from its own borders (3 + 1 + 1)

    def __init__(self, blur: float) -> None:
        self.blur = blur
        self.g = np.zeros((2, 0), np.float32)  # gx, gy: rows of one buffer (one gather gives both)
        self._f = self._b = np.zeros(0, np.float32)
        self.shape = (0, 0)
        self._work: dict = {}
        self.start(np.zeros((0, 0), np.uint8))

    def start(self, gray: np.ndarray) -> None:
        """A new frame: no crops yet."""
        self.img, self.shape = gray, gray.shape[:2]
        self.used = 0
        self.crops: list[tuple[int, int, int, int, int]] = []  # (x0, y0, x1, y1, offset in the buffer)

    def _reserve(self, n: int) -> None:
        cap = self.g.shape[1]
        if self.used + n <= cap:
            return
        cap = max(2 * cap, self.used + n)
        new = np.empty((2, cap), np.float32)
        new[:, : self.used] = self.g[:, : self.used]
        self.g = new
        self._work.clear()  # their gy offsets are the old capacity
        self._f, self._b = np.empty(cap, np.float32), np.empty(cap, np.float32)

    def add(self, box) -> int:
        """Filters the crop around the sample box (x0, y0, x1, y1) (full-image px, inclusive); its id."""
        x0, y0, x1, y1 = _crop_box(self.shape, box, self.MARGIN)
        h, w = y1 - y0, x1 - x0
        n = h * w
        self._reserve(n)
        f = self._f[:n].reshape(h, w)
        # to float32, as _Gradient (a blur straight from the uint8 crop, cv2.sepFilter2D, differs by
        # 1e-5 grey levels, which moves the sub-pixel peaks by up to 5e-6 px: not done here)
        np.copyto(f, self.img[y0:y1, x0:x1])
        if self.blur > 0:
            b = self._b[:n].reshape(h, w)
            cv2.GaussianBlur(f, (0, 0), self.blur, dst=b)
            f = b
        o = self.used
        cv2.Sobel(f, cv2.CV_32F, 1, 0, dst=self.g[0, o:o + n].reshape(h, w), ksize=3, scale=0.125)
        cv2.Sobel(f, cv2.CV_32F, 0, 1, dst=self.g[1, o:o + n].reshape(h, w), ksize=3, scale=0.125)
        self.used += n
        self.crops.append((x0, y0, x1, y1, o))
        return len(self.crops) - 1

    def covers(self, cid: int, x0: float, y0: float, x1: float, y1: float) -> bool:
        """Whether crop ``cid`` gives the full image's values (bilinear neighbours included) at every
        sample of the box (x0, y0, x1, y1); at the image's borders a crop is clipped as the image is."""
        cx0, cy0, cx1, cy1, _ = self.crops[cid]
        h, w = self.shape
        e = self.EXACT
        return ((cx0 == 0 or x0 >= cx0 + e) and (cy0 == 0 or y0 >= cy0 + e)
                and (cx1 == w or x1 <= cx1 - 2 - e) and (cy1 == h or y1 <= cy1 - 2 - e))

    def along(self, x: np.ndarray, y: np.ndarray, cid: np.ndarray, nx, ny, clip: bool = True,
              cache: bool = True) -> np.ndarray:
        """The gradient's component along (nx, ny) at full-image pixels (x, y), each sample from crop
        ``cid`` (an int array broadcasting against x): :meth:`_Gradient.along`'s products and sums,
        in work buffers kept per shape (the result is one: valid until the next call with this shape).
        ``clip`` False: every sample is known to lie inside its crop (the clipping would not move it).
        ``cache`` False: a shape seen once (fresh buffers, not kept)."""
        c = np.array(self.crops)[cid]  # (*cid.shape, 5)
        cx0, cy0, cw, off = c[..., 0], c[..., 1], c[..., 2] - c[..., 0], c[..., 4]
        wk = self._work.get(x.shape) if cache else None
        if wk is None:
            s2 = (2,) + x.shape
            wk = ([np.empty(x.shape) for _ in range(8)], np.empty(x.shape, np.intp),
                  [np.empty(s2, np.intp) for _ in range(4)], np.empty(s2, np.float32), np.empty(s2),
                  np.empty(s2), np.array([0, self.g.shape[1]]).reshape((2,) + (1,) * x.ndim))
            if cache:
                self._work[x.shape] = wk
        (fx, fy, a, b, w00, w10, w01, w11), t, (i00, i10, i01, i11), g32, acc, tmp, comp = wk
        np.subtract(x, cx0, out=fx)
        np.subtract(y, cy0, out=fy)
        if clip:
            np.minimum(np.maximum(fx, 0.0, out=fx), cw - 1.001, out=fx)
            np.minimum(np.maximum(fy, 0.0, out=fy), c[..., 3] - cy0 - 1.001, out=fy)
        i00[0] = fx  # >= 0: truncation is the floor
        t[...] = fy
        fx -= i00[0]  # the fractions
        fy -= t
        t *= cw
        t += off
        np.add(i00[0], t, out=t)  # offset + row * width + column
        np.add(t, comp, out=i00)  # gx's and gy's
        np.add(i00, 1, out=i10)
        np.add(i00, cw, out=i01)
        np.add(i01, 1, out=i11)
        np.subtract(1.0, fx, out=a)
        np.subtract(1.0, fy, out=b)
        np.multiply(a, b, out=w00)
        np.multiply(fx, b, out=w10)
        np.multiply(a, fy, out=w01)
        np.multiply(fx, fy, out=w11)
        G = self.g.reshape(-1)
        np.multiply(w00, np.take(G, i00, out=g32), out=acc)
        acc += np.multiply(w10, np.take(G, i10, out=g32), out=tmp)
        acc += np.multiply(w01, np.take(G, i01, out=g32), out=tmp)
        acc += np.multiply(w11, np.take(G, i11, out=g32), out=tmp)
        np.multiply(acc[0], nx, out=fx)
        fx += np.multiply(acc[1], ny, out=fy)
        return fx


def _junction(lines: np.ndarray) -> np.ndarray | None:
    """servo.trihedron.junction_from_lines for three finite lines, the 2x2 normal equations in plain
    floats: their condition number from the eigenvalues (a symmetric positive matrix), Cramer's rule."""
    (a0, b0, c0), (a1, b1, c1), (a2, b2, c2) = lines.tolist()
    a00, a01, a11 = a0 * a0 + a1 * a1 + a2 * a2, a0 * b0 + a1 * b1 + a2 * b2, b0 * b0 + b1 * b1 + b2 * b2
    r0, r1 = -(a0 * c0 + a1 * c1 + a2 * c2), -(b0 * c0 + b1 * c1 + b2 * c2)
    half, disc = 0.5 * (a00 + a11), math.hypot(0.5 * (a00 - a11), a01)
    lo, hi = half - disc, half + disc
    if not (lo > 0 and hi / lo <= 1e8):
        return None
    det = a00 * a11 - a01 * a01
    return np.array([(a11 * r0 - a01 * r1) / det, (a00 * r1 - a01 * r0) / det])


def _smallest_axis(C: np.ndarray) -> np.ndarray:
    """Unit eigenvector of the smaller eigenvalue of the symmetric 2x2 matrix C, in closed form: the
    normal to the principal axis at angle 0.5 atan2(2 C01, C00 - C11)."""
    th = 0.5 * np.arctan2(2.0 * C[0, 1], C[0, 0] - C[1, 1])
    return np.array([-np.sin(th), np.cos(th)])


def _line_through(J: np.ndarray, E: np.ndarray) -> np.ndarray:
    d = (E - J) / np.linalg.norm(E - J)
    n = np.array([-d[1], d[0]])
    return np.array([n[0], n[1], -n @ J])


def _fit_line(P: np.ndarray, c: float, n_ref: np.ndarray, reference: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Tukey-weighted total least squares line through points P; normal oriented like n_ref.
    ``reference``: the normal from np.linalg.eigh (before issue 18) rather than the closed form."""
    w = np.ones(len(P))
    line = None
    for _ in range(4):
        m = (w[:, None] * P).sum(0) / w.sum()
        Q = P - m
        C = (w[:, None] * Q).T @ Q
        n = np.linalg.eigh(C)[1][:, 0] if reference else _smallest_axis(C)
        if n @ n_ref < 0:
            n = -n
        line = np.array([n[0], n[1], -n @ m])
        r = P @ n + line[2]
        w = np.where(np.abs(r) < c, (1 - (r / c) ** 2) ** 2, 0.0)
        if w.sum() < 3:
            break
    r = P @ line[:2] + line[2]
    return line, np.abs(r) < c


class TrihedronTracker:
    """Tracks the three edges from an initial rough junction and far ends (e.g. the operator's
    clicks at teach time, or a detector), refined on the first image by :meth:`initialise`."""

    def __init__(self, params: EdgeTrackerParams | None = None, impl: str = "fast") -> None:
        """``impl``: "fast" (:meth:`update` by :meth:`_track_fast`: the gradient on one crop per edge,
        the three edges at once; :meth:`initialise` with the flat-index sampling and the closed-form
        2x2 eigenvector) or "reference" (the code path before issue 18, kept for the tests and
        bench/frame_profile.py). Both give the same tracks to rounding (tests: 1e-6 px)."""
        if impl not in ("fast", "reference"):
            raise ValueError(f"TrihedronTracker: impl must be 'fast' or 'reference', got {impl!r}")
        self.p = params or EdgeTrackerParams()
        self.reference = impl == "reference"
        self._crops = _CropGradients(self.p.blur_sigma)
        self.J = self.E = None
        self._prev_J = self._prev_E = None
        self.contrast = None  # (3,) taught signed step (grey levels / px) along each edge's normal
        self.last: TrihedronTrack | None = None

    # --- one edge ------------------------------------------------------------------------------

    def _measure(self, grad, J, E, i, search, others):
        p = self.p
        L = np.linalg.norm(E - J)
        if L < p.min_length_px:
            return np.zeros((0, 2)), np.zeros(0)
        d = (E - J) / L
        n = np.array([-d[1], d[0]])
        t = np.linspace(p.skip_junction_px / L, 1.0 - p.end_margin, p.samples)
        S = J[None] + t[:, None] * L * d[None]  # (m, 2)
        # skip samples whose search window reaches another edge's predicted line
        keep = np.ones(len(S), bool)
        for (Jo, Eo) in others:  # distance to the other edge's segment (not its infinite line)
            do = Eo - Jo
            to = np.clip(((S - Jo) @ do) / max(do @ do, 1e-12), 0.0, 1.0)
            dist = np.linalg.norm(S - (Jo[None] + to[:, None] * do[None]), axis=1)
            keep &= dist > search + 2.0
        S = S[keep]
        if len(S) == 0:
            return np.zeros((0, 2)), np.zeros(0)
        k = np.arange(-search, search + 1e-9, p.step_px)
        X = S[:, None, 0] + k[None, :] * n[0]
        Y = S[:, None, 1] + k[None, :] * n[1]
        inside = grad.inside(X, Y)
        g = grad.along(X, Y, n)
        sign = 1.0 if self.contrast is None else np.sign(self.contrast[i])
        g = np.where(inside, g * sign, -np.inf)
        thr = 5.0 if self.contrast is None else p.min_response_ratio * abs(self.contrast[i])
        if self.contrast is None:  # initialisation: the strongest step
            j = np.argmax(g, axis=1)
        else:  # the local maximum of the taught polarity nearest to the prediction (another step
            # of the same sign nearby, e.g. a silhouette converging on the edge, is not taken)
            locmax = np.zeros_like(g, dtype=bool)
            locmax[:, 1:-1] = (g[:, 1:-1] > g[:, :-2]) & (g[:, 1:-1] >= g[:, 2:]) & (g[:, 1:-1] > thr)
            cost = np.where(locmax, np.abs(k)[None, :], np.inf)
            j = np.argmin(cost, axis=1)
        peak = g[np.arange(len(S)), j]
        ok = (peak > thr) & (j > 0) & (j < len(k) - 1)
        jj = np.clip(j, 1, len(k) - 2)
        gm, g0, gp = g[np.arange(len(S)), jj - 1], peak, g[np.arange(len(S)), jj + 1]
        with np.errstate(invalid="ignore", divide="ignore"):
            den = gm - 2 * g0 + gp
            off = np.where(np.isfinite(den) & (den < 0), 0.5 * (gm - gp) / den, 0.0)
        off = np.clip(np.nan_to_num(off), -0.5, 0.5)
        pos = k[jj] + off * p.step_px
        P = S + pos[:, None] * n[None]
        return P[ok], peak[ok] * sign

    def _update_end(self, grad, line, J, E, i):
        """Far end: the last point along the line (from 0.5 to 1.3 of the old length) where the
        step of the taught sign is still present."""
        d = (E - J) / np.linalg.norm(E - J)
        L = np.linalg.norm(E - J)
        n = line[:2]
        t = np.linspace(0.5 * L, 1.3 * L, 60)
        S = J[None] + t[:, None] * d[None]
        inside = grad.inside(S[:, 0], S[:, 1])
        Q = S[None] + np.array([-1.0, -0.5, 0.0, 0.5, 1.0])[:, None, None] * n[None, None]  # (5, m, 2)
        best = np.max(np.maximum(grad.along(Q[..., 0], Q[..., 1], n) * np.sign(self.contrast[i]), 0.0), axis=0)
        good = inside & (best > 0.5 * abs(self.contrast[i]))
        if not good.any():
            return E
        # the end is the last good sample of the first run of good samples
        idx = np.flatnonzero(good)
        runs = np.split(idx, np.flatnonzero(np.diff(idx) > 6) + 1)  # tolerate short dips
        L_new = float(t[runs[0][-1]])
        L_new = float(np.clip(L_new, L - self.p.max_end_step_px, L + self.p.max_end_step_px))
        return J + L_new * d

    # --- the per-frame path, all edges at once ----------------------------------------------------

    END_SLACK_PX = 3.0  # the far-end search is planned around the predicted edge with this slack
    _OTHERS = np.array([[1, 2], [0, 2], [0, 1]])

    def _track_fast(self, gray: np.ndarray, search: float) -> TrihedronTrack:
        """:meth:`_track` (not learning) for the three edges at once: the gradient only on a crop
        around each edge's samples, every edge's normals sampled in one gather, the local maxima,
        parabolic peaks, Tukey fits and far-end searches vectorised over the edges: the samples and
        arithmetic of :meth:`_measure`, :func:`_fit_line` and :meth:`_update_end`."""
        p = self.p
        J, E = self.J, self.E
        D = E - J
        dd = (D * D).sum(1)
        L = np.sqrt(dd)
        if not L.min() >= p.min_length_px:  # an edge seen end-on: the general path reports it
            return self._track(_Gradient(gray, p.blur_sigma, self._reach(search)), search)
        Jl, El = J.tolist(), E.tolist()
        # self._reach(search) in plain floats (the same operations)
        ext = [Jl] + [[Jl[0] + 1.3 * (e[0] - Jl[0]), Jl[1] + 1.3 * (e[1] - Jl[1])] for e in El]
        pad = 3.0 * search + 10.0
        reach = (min(q[0] for q in ext) - pad, min(q[1] for q in ext) - pad,
                 max(q[0] for q in ext) + pad, max(q[1] for q in ext) + pad)
        valid = _valid_box(gray.shape, _crop_box(gray.shape, reach, _Gradient.MARGIN), _Gradient.MARGIN)
        vx0, vy0, vx1, vy1 = valid
        d = D / L[:, None]
        n = d[:, ::-1] * self._ROT  # (-d_y, d_x)
        m = p.samples
        t0 = p.skip_junction_px / L  # np.linspace(t0, 1 - end_margin, m), for the three edges
        t = np.arange(m) * ((1.0 - p.end_margin - t0) / (m - 1))[:, None] + t0[:, None]
        t[:, -1] = 1.0 - p.end_margin
        S = J + (t * L[:, None])[..., None] * d[:, None, :]  # (3, m, 2)
        # samples whose search window reaches another edge's predicted segment are skipped
        Sm = S - J
        Do = D[self._OTHERS]  # (3, 2, 2): the two other edges of each
        to = (Sm @ Do.transpose(0, 2, 1)) / np.maximum(dd[self._OTHERS], 1e-12)[:, None]
        to = np.minimum(np.maximum(to, 0.0), 1.0)  # (3, m, 2)
        R = Sm[:, :, None, :] - to[..., None] * Do[:, None]
        keep = ((R * R).sum(-1) > (search + 2.0) ** 2).all(-1)  # (3, m): distance > search + 2
        k = np.arange(-search, search + 1e-9, p.step_px)
        K = len(k)
        sgn = np.sign(self.contrast)
        nxs, nys = n[:, 0, None, None], n[:, 1, None, None]
        X = S[..., 0, None] + k * nxs  # (3, m, K)
        Y = S[..., 1, None] + k * nys
        # the grid's corners bound it (and the valid box, which is convex, holds it if it holds them)
        cx, cy = X[:, ::m - 1, ::K - 1].reshape(3, 4).tolist(), Y[:, ::m - 1, ::K - 1].reshape(3, 4).tolist()
        all_in = (min(map(min, cx)) > vx0 and max(map(max, cx)) < vx1 and min(map(min, cy)) > vy0
                  and max(map(max, cy)) < vy1)
        # one crop per edge: its sample grid and, a little wider, the far-end search ahead (J + 0.5 D
        # to J + 1.3 D); within the valid box
        r = 1.0 + self.END_SLACK_PX
        boxes = []
        for i, (ex, ey) in enumerate(El):
            dx, dy = ex - Jl[0], ey - Jl[1]
            qx, qy = (Jl[0] + 0.5 * dx, Jl[0] + 1.3 * dx), (Jl[1] + 0.5 * dy, Jl[1] + 1.3 * dy)
            boxes.append((max(min(min(cx[i]), min(qx) - r), vx0 - 1),
                          max(min(min(cy[i]), min(qy) - r), vy0 - 1),
                          min(max(max(cx[i]), max(qx) + r), vx1 + 1),
                          min(max(max(cy[i]), max(qy) + r), vy1 + 1)))
        grad = self._crops
        grad.start(gray)
        for box in boxes:
            grad.add(box)
        # the signed step along the normal (the sign folded into the normal: exact); inside the
        # valid box every sample is inside its crop (no clipping needed). The local maximum of the
        # taught polarity nearest to the prediction (as _measure) is looked for within +-WINDOW
        # samples first: one found there is nearer than any beyond; only the kept lines without
        # one there are searched over their whole range.
        nsx, nsy = nxs * sgn[:, None, None], nys * sgn[:, None, None]
        thr = (p.min_response_ratio * np.abs(self.contrast))[:, None]
        c0 = K // 2 - self.WINDOW if K % 2 == 1 and k[K // 2] == 0.0 and K // 2 > self.WINDOW else 0
        with np.errstate(invalid="ignore", divide="ignore"):
            win = slice(c0, K - c0)
            j, jj, peak, gm, gp, found = self._nearest_peak(grad, X[..., win], Y[..., win], self._cid3, nsx,
                                                            nsy, thr[..., None], k[win], all_in, valid)
            j, jj = j + c0, jj + c0
            redo = np.flatnonzero(~found & keep)
            if redo.size:  # a whole line's search for these (as _measure)
                e = redo // m
                Xr, Yr = X.reshape(-1, K)[redo], Y.reshape(-1, K)[redo]
                r = self._nearest_peak(grad, Xr, Yr, e[:, None], nsx[e, 0], nsy[e, 0], thr[e], k, all_in,
                                       valid, cache=False)
                for a, b in zip((j, jj, peak, gm, gp), r):
                    a.reshape(-1)[redo] = b
            ok = keep & (peak > thr) & (j > 0) & (j < K - 1)
            den = gm - 2 * peak + gp
            # _measure's parabola: only a finite negative curvature gives an offset
            off = np.where((den < 0) & (den > -np.inf), 0.5 * (gm - gp) / den, 0.0)
        pos = k[jj] + np.minimum(np.maximum(off, -0.5), 0.5) * p.step_px
        P = S + pos[..., None] * n[:, None, :]  # (3, m, 2) edge points, the ok ones used
        count = ok.sum(1).tolist()
        lines, inlier = self._fit_lines(P, ok, n)
        inl = inlier.sum(1)
        need = max(p.min_inliers, int(p.min_inlier_fraction * p.samples * 0.5))
        for i, ni in enumerate(inl.tolist()):
            if count[i] < need:
                return self._lost(f"edge {i}: {int(count[i])} edge points (need {need})")
            if ni < need:
                return self._lost(f"edge {i}: {int(ni)} inliers (need {need})")
        Jn = _junction(lines)
        if Jn is None or not np.isfinite(Jn).all():
            return self._lost("the three lines have no common point")
        En, lengths = self._ends_fast(grad, lines, Jn, valid)
        for i, le in enumerate(lengths):
            if le < p.min_length_px:
                return self._lost(f"edge {i}: segment shorter than {p.min_length_px:.0f} px (seen end-on)")
        self.J, self.E = Jn, En
        pts = [P[i][inlier[i]] for i in range(3)]
        self.last = TrihedronTrack(True, "", lines, Jn.copy(), En.copy(), inl.astype(int), pts)
        return self.last

    _ROT = np.array([-1.0, 1.0])
    _cid3 = np.arange(3).reshape(3, 1, 1)
    _cid_e = np.arange(3)[:, None]
    _O5 = np.array([-1.0, -0.5, 0.0, 0.5, 1.0])[:, None, None]
    _I60 = np.arange(60)
    _BIG60 = np.full((3, 1), 1000)

    WINDOW = 8  # samples each side of the prediction searched first (the search_px range is the fallback)

    @staticmethod
    def _nearest_peak(grad, X, Y, cid, nx, ny, thr, k, all_in, valid, cache=True):
        """Along each sample line (the last axis of X, Y): the index j of the local maximum of the
        signed step above ``thr`` nearest to k = 0 (the first of two as near; 0 if none), jj = j
        clipped to the interior, the step there and at jj -+ 1, and whether one was found."""
        g = grad.along(X, Y, cid, nx, ny, clip=not all_in, cache=cache)
        if not all_in:
            vx0, vy0, vx1, vy1 = valid
            g = np.where((X >= vx0) & (X <= vx1) & (Y >= vy0) & (Y <= vy1), g, -np.inf)
        gc = g[..., 1:-1]
        locmax = (gc > g[..., :-2]) & (gc >= g[..., 2:]) & (gc > thr)
        j = np.argmin(np.where(locmax, np.abs(k[1:-1]), np.inf), axis=-1) + 1
        found = locmax.any(-1)
        j[~found] = 0  # none: _measure's argmin over the inf costs gives 0 (rejected)
        jj = np.minimum(np.maximum(j, 1), g.shape[-1] - 2)
        n = g.shape[-1]
        gf, row = g.reshape(-1), np.arange(0, g.size, n).reshape(g.shape[:-1])
        return j, jj, gf[row + j], gf[row + jj - 1], gf[row + jj + 1], found

    def _ends_fast(self, grad: _CropGradients, lines: np.ndarray, Jn: np.ndarray,
                   valid) -> tuple[np.ndarray, list]:
        """:meth:`_update_end` for the three edges at once: the old far ends projected on the new
        lines, then searched along them (the per-edge quantities in plain floats, the same
        operations). The new ends and their distances to the junction."""
        p = self.p
        vx0, vy0, vx1, vy1 = valid
        jx, jy = Jn.tolist()
        Ll, El = lines.tolist(), self.E.tolist()
        ei, de, start, step, stop = [], [], [], [], []
        for (a, b, c), (ex, ey) in zip(Ll, El):
            q = a * ex + b * ey + c
            ex, ey = ex - q * a, ey - q * b  # the old end projected on the new line
            dx, dy = ex - jx, ey - jy
            le = math.sqrt(dx * dx + dy * dy)
            ei.append((ex, ey, le))
            de.append((dx / le, dy / le) if le > 0 else (0.0, 0.0))  # 0: the end on the junction (lost below)
            # np.linspace(0.5 L, 1.3 L, 60)
            start.append(0.5 * le)
            stop.append(1.3 * le)
            step.append((1.3 * le - 0.5 * le) / 59)
        te = self._I60 * np.array(step)[:, None] + np.array(start)[:, None]
        te[:, -1] = stop
        dn = np.array(de)
        Se = Jn + te[..., None] * dn[:, None, :]  # (3, 60, 2)
        sx, sy = Se[..., 0], Se[..., 1]
        nl = lines[:, :2]
        QX = sx + self._O5 * nl[:, 0, None]  # (5, 3, 60)
        QY = sy + self._O5 * nl[:, 1, None]
        # the samples' box (the search segment +-1 px along the normal) against each edge's crop
        lo, hi = [], []
        for i, (a, b, _) in enumerate(Ll):
            x0, y0 = jx + start[i] * de[i][0], jy + start[i] * de[i][1]
            x1, y1 = jx + stop[i] * de[i][0], jy + stop[i] * de[i][1]
            lo.append((min(x0, x1) - abs(a), min(y0, y1) - abs(b)))
            hi.append((max(x0, x1) + abs(a), max(y0, y1) + abs(b)))
        all_in = all(lo[i][0] >= vx0 and lo[i][1] >= vy0 and hi[i][0] <= vx1 and hi[i][1] <= vy1
                     for i in range(3))
        inside = None if all_in else (sx >= vx0) & (sx <= vx1) & (sy >= vy0) & (sy <= vy1)
        cid = self._cid_e
        for i in range(3):
            if not grad.covers(i, lo[i][0], lo[i][1], hi[i][0], hi[i][1]):
                # the junction moved far from its prediction, or the search leaves the valid box: the
                # used samples' own box (a crop of its own if this one misses it)
                u = slice(None) if inside is None else inside[i]
                qx, qy = QX[:, i][:, u], QY[:, i][:, u]
                if qx.size == 0:
                    continue
                box = (qx.min(), qy.min(), qx.max(), qy.max())
                if not grad.covers(i, *box):
                    cid = cid.copy()
                    cid[i] = grad.add(box)
        sg = np.sign(self.contrast)[:, None]
        along = grad.along(QX, QY, cid, nl[:, 0, None] * sg, nl[:, 1, None] * sg, clip=not all_in)
        good = along.max(0) > 0.5 * np.abs(self.contrast)[:, None]  # (3, 60)  (max(., 0) > c > 0)
        if inside is not None:
            good &= inside
        # the end is the last good sample of the first run of good samples (gaps up to 6 samples): the
        # first good sample whose next good one is more than 6 samples away
        idx = self._I60
        nxt = np.minimum.accumulate(np.where(good, idx, 1000)[:, :0:-1], axis=1)[:, ::-1]  # next good after
        last = np.argmax(good & (np.concatenate([nxt, self._BIG60], 1) - idx > 6), axis=1).tolist()
        any_good = good.any(1).tolist()
        ends, lengths = [], []
        for i in range(3):
            ex, ey, le = ei[i]
            if any_good[i]:
                t = stop[i] if last[i] == 59 else last[i] * step[i] + start[i]  # te[i, last]
                t = min(max(t, le - p.max_end_step_px), le + p.max_end_step_px)
                ex, ey = jx + t * de[i][0], jy + t * de[i][1]
            ends.append((ex, ey))
            lengths.append(math.sqrt((ex - jx) ** 2 + (ey - jy) ** 2))
        return np.array(ends), lengths

    def _fit_lines(self, P: np.ndarray, ok: np.ndarray, n_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:func:`_fit_line` for the three edges at once: P (3, m, 2), ok (3, m) the points used (the
        others weigh 0), n_ref (3, 2). The weighted mean and scatter come from the raw moments of
        (x, y, 1) (one product for the three edges; P is within a few hundred px, so this loses
        nothing that matters against the centred sums); the 2x2 normal and the line in plain floats.
        An edge whose Tukey weights sum below 3 keeps its line from then on (_fit_line's break)."""
        c = self.p.tukey_c_px
        A = np.concatenate([P, np.ones(P.shape[:2] + (1,))], axis=2)  # (3, m, 3): x, y, 1
        okf = ok.astype(float)
        w = okf
        nr = n_ref.tolist()
        lines = [[0.0, 0.0, 0.0] for _ in range(3)]
        active = [True, True, True]
        for it in range(4):
            M = (A.transpose(0, 2, 1) @ (w[..., None] * A)).tolist()  # (3, 3, 3) weighted moments
            for i in range(3):
                if not active[i]:
                    continue
                (sxx, sxy, sx), (_, syy, sy), (_, _, sw) = M[i]
                if not sw >= (3 if it > 0 else 1e-300):  # _fit_line's break (no points: left to the caller)
                    active[i] = False
                    if it == 0:
                        lines[i] = [math.nan] * 3
                    continue
                mx, my = sx / sw, sy / sw
                cxx, cxy, cyy = sxx - sx * mx, sxy - sx * my, syy - sy * my
                th = 0.5 * math.atan2(2.0 * cxy, cxx - cyy)
                nx, ny = -math.sin(th), math.cos(th)
                if nx * nr[i][0] + ny * nr[i][1] < 0:
                    nx, ny = -nx, -ny
                lines[i] = [nx, ny, -(nx * mx + ny * my)]
            if it == 3 or not any(active):
                break
            r = (A @ np.array(lines)[:, :, None])[..., 0]  # (3, m) residuals
            # Tukey's biweight, zero at and beyond c (and for the points not used)
            w = np.square(np.maximum(1.0 - np.square(r / c), 0.0)) * okf
        Ln = np.array(lines)
        r = (A @ Ln[:, :, None])[..., 0]
        return Ln, ok & (np.abs(r) < c)

    # --- public ---------------------------------------------------------------------------------

    def initialise(self, image: np.ndarray, junction_px, ends_px, iterations: int = 4) -> TrihedronTrack:
        self.J = np.asarray(junction_px, float).reshape(2).copy()
        self.E = np.asarray(ends_px, float).reshape(3, 2).copy()
        self.contrast = None
        grad = _Gradient(image, self.p.blur_sigma, reference=self.reference)
        # polarity and strength of each edge: median of the strongest |step| along the normal
        for it in range(iterations):
            tr = self._track(grad, search=max(self.p.search_px, 15.0) if it == 0 else self.p.search_px,
                             learn=True)
            if not tr.ok:
                return tr
        self._prev_J, self._prev_E = self.J.copy(), self.E.copy()
        return tr

    def _track(self, grad, search, learn=False) -> TrihedronTrack:
        p = self.p
        lines = np.zeros((3, 3))
        inl = np.zeros(3, int)
        pts = []
        contrast = np.zeros(3)
        for i in range(3):
            others = [(self.J, self.E[j]) for j in range(3) if j != i]
            if learn and self.contrast is None:
                # unknown polarity: search both signs, keep the stronger
                self.contrast = np.ones(3)
                P1, r1 = self._measure(grad, self.J, self.E[i], i, search, others)
                self.contrast[i] = -1.0
                P2, r2 = self._measure(grad, self.J, self.E[i], i, search, others)
                self.contrast = None
                P, r = (P1, r1) if np.sum(np.abs(r1)) >= np.sum(np.abs(r2)) else (P2, r2)
            else:
                P, r = self._measure(grad, self.J, self.E[i], i, search, others)
            need = max(p.min_inliers, int(p.min_inlier_fraction * p.samples * 0.5))
            if len(P) < need:
                return self._lost(f"edge {i}: {len(P)} edge points (need {need})")
            n_ref = _line_through(self.J, self.E[i])[:2]
            line, inlier = _fit_line(P, p.tukey_c_px, n_ref, self.reference)
            if inlier.sum() < need:
                return self._lost(f"edge {i}: {int(inlier.sum())} inliers (need {need})")
            lines[i], inl[i] = line, int(inlier.sum())
            pts.append(P[inlier])
            contrast[i] = float(np.median(r[inlier]))
        J = junction_from_lines(lines)
        if J is None or not np.all(np.isfinite(J)):
            return self._lost("the three lines have no common point")
        if learn:
            self.contrast = contrast
        E = np.zeros((3, 2))
        for i in range(3):
            # project the old far end on the new line, then re-estimate it along the line
            Ei = self.E[i] - (lines[i][:2] @ self.E[i] + lines[i][2]) * lines[i][:2]
            E[i] = self._update_end(grad, lines[i], J, Ei, i) if self.contrast is not None else Ei
            if np.linalg.norm(E[i] - J) < p.min_length_px:
                return self._lost(f"edge {i}: segment shorter than {p.min_length_px:.0f} px (seen end-on)")
        self.J, self.E = J, E
        self.last = TrihedronTrack(True, "", lines, J.copy(), E.copy(), inl, pts)
        return self.last

    def _lost(self, reason: str) -> TrihedronTrack:
        self.last = TrihedronTrack(False, reason, np.full((3, 3), np.nan), np.full(2, np.nan),
                                   np.full((3, 2), np.nan), np.zeros(3, int))
        return self.last

    def _reach(self, search: float) -> tuple[float, float, float, float]:
        """Bounding box (x0, y0, x1, y1) of every pixel a tracking step can sample: the edges from the
        predicted junction out to 1.3 times their length (the far-end search), widened by the normal
        search and the junction's possible move."""
        P = np.vstack([self.J[None], self.J[None] + 1.3 * (self.E - self.J[None])])
        pad = 3.0 * search + 10.0
        return (P[:, 0].min() - pad, P[:, 1].min() - pad, P[:, 0].max() + pad, P[:, 1].max() + pad)

    def update(self, image: np.ndarray) -> TrihedronTrack:
        if self.J is None or self.contrast is None:
            raise RuntimeError("TrihedronTracker.update: call initialise first")
        J0, E0 = self.J.copy(), self.E.copy()
        if self._prev_J is not None:  # constant-velocity prediction
            self.J = 2 * J0 - self._prev_J
            self.E = 2 * E0 - self._prev_E
        if self.reference:
            grad = _Gradient(image, self.p.blur_sigma, self._reach(self.p.search_px), reference=True)
            tr = self._track(grad, self.p.search_px)
        else:
            gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
            tr = self._track_fast(gray, self.p.search_px)
        if tr.ok:
            self._prev_J, self._prev_E = J0, E0
        else:
            self.J, self.E = J0, E0  # keep the last good state (the caller stops the arm)
        return tr
