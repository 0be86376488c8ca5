"""Plots of closed-loop runs, like the papers' figures ([MC00] Figs. 11-15)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_points_run(res, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = res.history
    s = res.summary
    it = np.arange(len(h["twist"]))
    tw = h["twist"]
    fig, ax = plt.subplots(2, 3, figsize=(15, 8))
    a = ax[0, 0]
    for k, lab in enumerate(["vx", "vy", "vz"]):
        a.plot(it, tw[:, k] * 100, label=lab)
    a.set_title("translational velocity (cm/s)")
    a.legend()
    a = ax[0, 1]
    for k, lab in enumerate(["wx", "wy", "wz"]):
        a.plot(it, np.degrees(tw[:, 3 + k]), label=lab)
    a.set_title("rotational velocity (deg/s)")
    a.legend()
    a = ax[0, 2]
    a.semilogy(it, np.maximum(h["feature_error_px"], 1e-3), label="true feature error (ground truth)")
    a.semilogy(it, np.maximum(h["image_error_px"], 1e-3), alpha=0.6, label="measured image error")
    a.axhline(0.5, color="k", lw=0.5, ls="--")
    a.set_title("mean error over the marks (px)")
    a.legend()
    a = ax[1, 0]
    tu = np.degrees(h["thetau"])
    for k, lab in enumerate(["ux theta", "uy theta", "uz theta"]):
        a.plot(it, tu[:, k], label=lab)
    a.set_title("estimated rotation theta u (deg)")
    a.legend()
    a = ax[1, 1]
    td = h["t_dstar"]
    for k, lab in enumerate(["tx/d*", "ty/d*", "tz/d*"]):
        a.plot(it, td[:, k], label=lab)
    a.set_title("estimated scaled translation t/d*")
    a.legend()
    a = ax[1, 2]
    P = h["truth_px"]
    for j in range(P.shape[1]):
        a.plot(P[:, j, 0], P[:, j, 1], lw=0.8)
        a.plot(P[0, j, 0], P[0, j, 1], "o", ms=3, color="gray")
        a.plot(P[-1, j, 0], P[-1, j, 1], "+", ms=6, color="k")
    ref = int(h["reference"][-1]) if len(h["reference"]) else -1
    if ref >= 0:
        a.plot(P[:, ref, 0], P[:, ref, 1], lw=2, color="r", label=f"reference mark {ref}")
        a.legend()
    a.set_xlim(0, 640)
    a.set_ylim(480, 0)
    a.set_aspect("equal")
    a.set_title("image trajectories of the marks (o start, + end)")
    for a in ax.ravel()[:5]:
        a.set_xlabel("iteration")
        a.grid(alpha=0.3)
    fig.suptitle(f"{s['scenario']}, method {s['method']}{' + ML' if s['refine'] else ''}: "
                 f"{'converged' if s['converged'] else 'not converged'} in {s['iterations']} frames, "
                 f"final feature error {s['final_feature_error_px']:.2f} px")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)
