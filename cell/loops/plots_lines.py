"""Plots of closed-loop line-servoing runs, like [AEH01]'s Figures 8-13 and 16-22: rotation and
translation controls, the three errors (orientation, image lines, laser spot) and the trihedron's
image trajectory (junction path, start / end / desired edges)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _draw_lines(a, lines, style, label=None, w=640, h=480):
    for k, l in enumerate(lines):
        if not np.all(np.isfinite(l)):
            continue
        a_, b_, c_ = l
        if abs(b_) > abs(a_):
            xs = np.array([0.0, w - 1.0])
            ys = -(a_ * xs + c_) / b_
        else:
            ys = np.array([0.0, h - 1.0])
            xs = -(b_ * ys + c_) / a_
        a.plot(xs, ys, style, lw=0.8, label=label if k == 0 else None)


def plot_lines_run(res, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = res.history
    s = res.summary
    t = h["t"] - h["t"][0] if len(h["t"]) else np.zeros(0)
    tw = h["twist"]
    fig, ax = plt.subplots(2, 2, figsize=(12, 9))
    a = ax[0, 0]
    for k, lab in enumerate(["wx", "wy", "wz"]):
        a.plot(t, np.degrees(tw[:, 3 + k]), label=lab)
    a.set_title("rotation control (deg/s)")
    a = ax[0, 1]
    for k, lab in enumerate(["vx", "vy", "vz"]):
        a.plot(t, tw[:, k] * 100, label=lab)
    a.set_title("translation control (cm/s)")
    a = ax[1, 0]
    a.semilogy(t, np.maximum(h["true_orientation_error_deg"], 1e-4), "-", label="orientation: sum angle(u_i, u_i*) (deg)")
    a.semilogy(t, np.maximum(h["true_image_error"], 1e-6), ":", label="image lines: sum |h_i - h_i*|")
    if s.get("laser"):
        a.semilogy(t, np.maximum(np.abs(h["true_laser_error_px"]), 1e-3), "--", label="laser spot |s - s*| (px)")
        a.axhline(0.5, color="k", lw=0.5)
    a.set_title("errors (ground truth)")
    phases = h["phase"]
    for p, col in (("translation", "tab:orange"), ("depth", "tab:green")):
        idx = np.flatnonzero(phases == p)
        if len(idx):
            for b in ax.ravel()[:3]:
                b.axvline(t[idx[0]], color=col, lw=0.8, ls="--")
    a = ax[1, 1]
    J = h["junction_px"]
    a.plot(J[:, 0], J[:, 1], "r-", lw=1.5, label="junction")
    L = h["lines_px"]
    if len(L):
        _draw_lines(a, L[0], "c-", "start")
        _draw_lines(a, L[-1], "k-", "end")
        _draw_lines(a, res.history.get("goal_lines_px", L[-1:])[0] if "goal_lines_px" in res.history else [], "g--", "desired")
    a.set_xlim(0, 640)
    a.set_ylim(480, 0)
    a.set_aspect("equal")
    a.set_title("trihedron in the image (junction path)")
    for b in ax.ravel():
        b.legend(fontsize=8)
        b.grid(alpha=0.3)
    for b in ax.ravel()[:3]:
        b.set_xlabel("time (s)")
    le = s.get("final_laser_error_px")
    fig.suptitle(f"{s['scenario']}, {s['activation']}, mu_u {s['gains']['mu_u']}, mu_h {s['gains']['mu_h']}"
                 f"{', laser' if s.get('laser') else ', no laser'}: "
                 f"{'converged' if s['converged'] else 'NOT converged'} in {s['iterations']} frames; "
                 f"orientation {s['final_orientation_error_deg']:.3f} deg, lines {s['final_image_line_error']:.1e}"
                 + (f", laser {le:.2f} px" if le is not None else ""), fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)
