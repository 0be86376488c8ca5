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


class _Gradient:
    """The smoothed image gradient (gx, gy) of a region of interest, sampled bilinearly in full-image
    pixels. Only the region the edges can reach is filtered (a margin keeps the values there equal
    to the full image's); both components come from one gather."""

    MARGIN = 8  # > Gaussian radius + Sobel radius + the bilinear neighbour

    def __init__(self, image: np.ndarray, blur: float, box=None, reference: bool = False) -> None:
        g = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
        self.shape = g.shape[:2]
        h, w = self.shape
        x0, y0, x1, y1 = 0, 0, w, h
        if box is not None:
            m = self.MARGIN
            x0, y0 = max(0, int(np.floor(box[0])) - m), max(0, int(np.floor(box[1])) - m)
            x1, y1 = min(w, int(np.ceil(box[2])) + m + 1), min(h, int(np.ceil(box[3])) + m + 1)
            if x1 - x0 < 2 or y1 - y0 < 2:
                x0, y0, x1, y1 = 0, 0, w, h
        self.x0, self.y0 = x0, y0
        m = self.MARGIN
        # where the values equal the full image's (the crop's own borders are filtered differently);
        # a sample outside is treated as outside the image
        self.valid = (1 if x0 == 0 else x0 + m, 1 if y0 == 0 else y0 + m,
                      w - 2 if x1 == w else x1 - 1 - m, h - 2 if y1 == h else y1 - 1 - m)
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
        """``impl``: "fast" (flat-index bilinear sampling, closed-form 2x2 eigenvector) or
        "reference" (the code path before issue 18, kept for the tests and bench/frame_profile.py)."""
        if impl not in ("fast", "reference"):
            raise ValueError(f"TrihedronTracker: impl must be 'fast' or 'reference', got {impl!r}")
        self.p = params or EdgeTrackerParams()
        self.reference = impl == "reference"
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
        grad = _Gradient(image, self.p.blur_sigma, self._reach(self.p.search_px), reference=self.reference)
        tr = self._track(grad, self.p.search_px)
        if tr.ok:
            self._prev_J, self._prev_E = J0, E0
        else:
            self.J, self.E = J0, E0  # keep the last good state (the caller stops the arm)
        return tr
