"""Finding the trihedron in an image without the operator: its three edges and their junction.

An orthogonal trihedron seen from inside (the corner of a box) images as a **Y junction**: three
edges leaving one point, every angle between consecutive edges below 180 degrees. The outer corners
of its faces are arrow or L junctions (the three directions within a half-plane, or two edges), so
the Y shape picks the trihedron's own junction.

1. line segments: OpenCV's LSD (``cv2.createLineSegmentDetector``);
2. collinear fragments merged (texture or a face's shading splits an edge): direction within
   ``merge_angle_deg``, lateral offset below ``merge_offset_px``, gap below ``merge_gap_px``;
3. segments shorter than ``min_length_px`` dropped;
4. candidates: three segments with one endpoint each within ``junction_radius_px`` of their common
   point, every gap between the three directions between ``min_gap_deg`` and ``max_gap_deg``;
5. score: the three lengths' sum; the best candidate wins, unless the runner-up scores within
   ``ambiguity_ratio`` of it (then no answer: ask the operator). The junction is the least-squares
   intersection of the three segments' lines, the ends their far endpoints.

The answer seeds ``tracking.lines.TrihedronTracker.initialise`` exactly as the operator's clicks do.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field

import cv2
import numpy as np


@dataclass(frozen=True)
class DetectParams:
    min_length_px: float = 30.0
    min_fragment_px: float = 8.0  # shorter LSD segments (texture) are not even merged
    merge_angle_deg: float = 8.0
    merge_offset_px: float = 2.0
    merge_gap_px: float = 15.0
    junction_reach_px: float = 25.0  # an edge's segment may stop this short of the junction
    line_tolerance_px: float = 2.5  # the junction's distance to each edge's line
    overshoot_px: float = 12.0  # a segment may run this far past the junction (merged fragments, shading)
    min_gap_deg: float = 20.0
    max_gap_deg: float = 170.0
    ambiguity_ratio: float = 0.85  # runner-up / best score above this: ambiguous
    max_segments: int = 40  # the longest ones are kept (texture makes many short ones)


@dataclass
class TrihedronDetection:
    ok: bool
    reason: str
    junction: np.ndarray | None = None  # (2,) px
    ends: np.ndarray | None = None  # (3, 2) px, far ends of the three edges
    score: float = 0.0
    candidates: int = 0
    segments: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)), repr=False)


def line_segments(gray: np.ndarray) -> np.ndarray:
    """LSD segments (n, 4): x1, y1, x2, y2 px."""
    seg = cv2.createLineSegmentDetector().detect(gray)[0]
    return np.zeros((0, 4)) if seg is None else seg.reshape(-1, 4).astype(float)


def merge_collinear(seg: np.ndarray, angle_deg: float, offset_px: float, gap_px: float) -> np.ndarray:
    """Join fragments of one straight edge (repeated until nothing merges)."""
    seg = [s.copy() for s in seg]
    cos_max = np.cos(np.radians(angle_deg))
    merged = True
    while merged:
        merged = False
        for i, j in itertools.combinations(range(len(seg)), 2):
            a, b = seg[i], seg[j]
            da, db = a[2:] - a[:2], b[2:] - b[:2]
            la, lb = np.linalg.norm(da), np.linalg.norm(db)
            if la < 1e-9 or lb < 1e-9 or abs(da @ db) / (la * lb) < cos_max:
                continue
            if lb > la:  # the longer one defines the line: a short fragment's direction is uncertain
                a, b, da, la = b, a, db, lb
            u = da / la
            n = np.array([-u[1], u[0]])
            if max(abs((b[:2] - a[:2]) @ n), abs((b[2:] - a[:2]) @ n)) > offset_px:
                continue
            ta = np.array([0.0, la])
            tb = np.array([(b[:2] - a[:2]) @ u, (b[2:] - a[:2]) @ u])
            gap = max(tb.min() - ta.max(), ta.min() - tb.max())
            if gap > gap_px:
                continue
            pts = np.array([a[:2], a[2:], b[:2], b[2:]])
            t = (pts - a[:2]) @ u
            seg[i] = np.r_[a[:2] + t.min() * u, a[:2] + t.max() * u]  # on the longer one's line
            del seg[j]
            merged = True
            break
    return np.array(seg).reshape(-1, 4)


def _intersection(lines_pts: list[tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """Least-squares common point of lines given by two points each."""
    A, b = [], []
    for p, q in lines_pts:
        d = (q - p) / np.linalg.norm(q - p)
        n = np.array([-d[1], d[0]])
        A.append(n)
        b.append(n @ p)
    return np.linalg.lstsq(np.array(A), np.array(b), rcond=None)[0]


def _edge_from(J: np.ndarray, s: np.ndarray, p: DetectParams):
    """Segment s as an edge leaving J: (far end, length) or None (J not on its line, too far from its
    near end, or well inside the segment: a T junction)."""
    q0, q1 = s[:2], s[2:]
    if np.linalg.norm(q1 - J) < np.linalg.norm(q0 - J):
        q0, q1 = q1, q0
    d = q1 - q0
    L = float(np.linalg.norm(d))
    u = d / L
    if abs((J - q0) @ np.array([-u[1], u[0]])) > p.line_tolerance_px:
        return None
    t = (J - q0) @ u  # J's position along the segment from its near end (<= 0: before it)
    if t > p.overshoot_px or -t > p.junction_reach_px:
        return None
    return q1, L


def find_trihedron(image: np.ndarray, params: DetectParams | None = None) -> TrihedronDetection:
    p = params or DetectParams()
    gray = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    seg = line_segments(gray)
    Ls = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
    seg = seg[np.argsort(-Ls)][: 4 * p.max_segments]
    seg = seg[np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1]) >= p.min_fragment_px]
    seg = merge_collinear(seg, p.merge_angle_deg, p.merge_offset_px, p.merge_gap_px)
    L = np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])
    keep = np.argsort(-L)[: p.max_segments]
    keep = keep[L[keep] >= p.min_length_px]
    seg, L = seg[keep], L[keep]
    if len(seg) < 3:
        return TrihedronDetection(False, f"only {len(seg)} straight edges longer than {p.min_length_px:.0f} px",
                                  segments=seg)
    # pairs of edges that can share a junction: their lines' intersection near both near ends
    n = len(seg)
    pairs: dict[tuple[int, int], np.ndarray] = {}
    for i, j in itertools.combinations(range(n), 2):
        try:
            X = _intersection([(seg[i, :2], seg[i, 2:]), (seg[j, :2], seg[j, 2:])])
        except np.linalg.LinAlgError:
            continue
        if _edge_from(X, seg[i], p) is not None and _edge_from(X, seg[j], p) is not None:
            pairs[(i, j)] = X
    cands = []
    lo, hi = np.radians(p.min_gap_deg), np.radians(p.max_gap_deg)
    for (i, j), X in pairs.items():
        for k in range(j + 1, n):
            if (i, k) not in pairs or (j, k) not in pairs:
                continue
            J = _intersection([(seg[m, :2], seg[m, 2:]) for m in (i, j, k)])
            edges = [_edge_from(J, seg[m], p) for m in (i, j, k)]
            if any(e is None for e in edges):
                continue
            far = np.array([e[0] for e in edges])
            ang = np.sort(np.arctan2(far[:, 1] - J[1], far[:, 0] - J[0]))
            gaps = np.diff(np.r_[ang, ang[0] + 2 * np.pi])
            if gaps.max() > hi or gaps.min() < lo:
                continue  # an arrow / L junction, or two edges nearly along each other
            cands.append((float(sum(e[1] for e in edges)), J, far))
    if not cands:
        return TrihedronDetection(False, f"no Y junction of three edges among {len(seg)} straight edges", segments=seg)
    cands.sort(key=lambda c: -c[0])
    score, J, E = cands[0]
    rival = next((c for c in cands[1:] if np.linalg.norm(c[1] - J) > p.junction_reach_px), None)
    if rival is not None and rival[0] > p.ambiguity_ratio * score:
        return TrihedronDetection(False, f"ambiguous: two Y junctions ({score:.0f} and {rival[0]:.0f} px of edges) "
                                  f"at ({J[0]:.0f}, {J[1]:.0f}) and ({rival[1][0]:.0f}, {rival[1][1]:.0f})",
                                  candidates=len(cands), segments=seg)
    return TrihedronDetection(True, "", J, E, score, len(cands), seg)
