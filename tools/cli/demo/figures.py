"""`cellgate demo --plots DIR`: the closed loop's figures from the demo's run records.

Per run (DIR/corrected, DIR/uncorrected), as paper 000's figures 6-8 show them:
- `path.png` (cellgate plot): the planned and corrected target path in X-Z and X-Y;
- `axes.png` (cellgate plot): each axis's command, actual and following error, corrections marked;
- `deviation.png`: the target's deviation that vision measured (position and engine-axis angle,
  in frame B, against where the calibrated plan put it) over time, every correction marked;
- `estimate.png`: the nacelle estimate (the calibration error, five parameters) converging, with
  its 3-sigma band, against the true error the plant was given.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..commands.plot import plot_axes, plot_path
from ..runs import load_run

_PARAMS = ("dx (mm)", "dy (mm)", "dz (mm)", "pitch (deg)", "yaw (deg)")


def write_figures(cfg, record_root: Path, out: Path, truth: list[float] | None) -> list[Path]:
    """Every figure of the newest run record under `record_root`, into `out`; the files written."""
    run = load_run(str(record_root))
    out.mkdir(parents=True, exist_ok=True)
    written = [p for p in (plot_path(run, cfg, out), plot_axes(run, out)) if p is not None]
    estimates = [e for e in run.events if e.get("kind") == "estimate"]
    poses = [e for e in run.events if e.get("kind") == "vision_pose"]
    corrections = [e["t"] for e in run.events if e.get("kind") == "correction"]
    if poses:
        written.append(_deviation(poses, corrections, out))
    if estimates:
        written.append(_estimate(estimates, truth, out))
    return written


def _deviation(poses: list[dict], corrections: list[float], out: Path) -> Path:
    """What vision measured in the true frame B over the job (the path wants y = z = 0 and the
    path's own pitch, yaw 0): the deviation the corrections remove, each correction marked."""
    import matplotlib.pyplot as plt

    t0 = poses[0]["t"]
    t = np.array([p["t"] - t0 for p in poses])
    z = np.array([p["z"] for p in poses])
    bad = np.array([p.get("refused") is not None for p in poses])
    fig, (pos, ang) = plt.subplots(2, 1, figsize=(11, 7), sharex=True)
    for k, name in ((1, "y"), (2, "z")):
        pos.plot(t[~bad], z[~bad, k], ".", ms=3, label=name)
    pos.plot(t[bad], z[bad, 1], "x", color="tab:red", ms=4, label="refused")
    for k, name in ((3, "pitch"), (4, "yaw")):
        ang.plot(t[~bad], z[~bad, k], ".", ms=3, label=name)
    for ax in (pos, ang):
        for tc in corrections:
            ax.axvline(tc - t0, color="tab:green", lw=0.4, alpha=0.6)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    pos.set_ylabel("target centre (mm, true frame B)")
    ang.set_ylabel("engine axis (deg, true frame B)")
    ang.set_xlabel("time (s)")
    fig.suptitle("what vision measured; corrections in green")
    fig.tight_layout()
    path = out / "deviation.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def _estimate(estimates: list[dict], truth: list[float] | None, out: Path) -> Path:
    import matplotlib.pyplot as plt

    t0 = estimates[0]["stamp"]
    t = np.array([e["stamp"] - t0 for e in estimates])
    x = np.array([e["x"] for e in estimates])
    s = np.array([e["sigma"] for e in estimates])
    fig, axes = plt.subplots(5, 1, figsize=(10, 11), sharex=True)
    for k, ax in enumerate(axes):
        ax.fill_between(t, x[:, k] - 3 * s[:, k], x[:, k] + 3 * s[:, k], alpha=0.25, label="3 sigma")
        ax.plot(t, x[:, k], lw=1, label="estimate")
        if truth is not None:
            ax.axhline(truth[k], color="k", lw=0.8, ls="--", label="true")
        lo, hi = np.percentile(x[:, k], [5, 95])
        pad = max(hi - lo, 3 * float(s[-1, k]), 1e-3)
        ax.set_ylim(lo - pad, hi + pad)
        ax.set_ylabel(_PARAMS[k])
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8, loc="upper right")
    axes[-1].set_xlabel("image stamp (s from the first fused pose)")
    fig.suptitle("the nacelle estimate (calibration error) converging")
    fig.tight_layout()
    path = out / "estimate.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
