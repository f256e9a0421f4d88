"""`cellgate plan`: the standard path to per-cycle axis targets, as CSV, with a plot and a summary."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from gateway.config import AXIS_NAMES, AXIS_UNITS

from ..common import add_config, add_json, config_of, emit, table

if TYPE_CHECKING:
    from gateway.trajectory import Plan


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "plan",
        help="time-parameterize the standard path into per-cycle axis targets (CSV, plot)",
        description="Plan the standard path (or --path FILE, frame B) at the configured cycle: every axis "
        "within vmax/amax/jmax after IK, the target within trajectory.corridor_mm, rest at both ends.",
    )
    add_config(p)
    add_json(p)
    p.add_argument(
        "--path", metavar="FILE", help="path CSV in frame B (x_mm,z_mm,alpha_deg); default: config"
    )
    p.add_argument("--out", metavar="FILE.csv", required=True, help="write one row per cycle here")
    p.add_argument(
        "--plot", metavar="FILE.png", help="also plot the path (X-Z, X-Y) and axis rates vs limits"
    )
    p.set_defaults(func=run_plan)


class _Progress:
    """Progress on stderr, shown only once the work has taken more than a moment."""

    def __init__(self, delay_s: float = 0.5):
        self.start = time.perf_counter()
        self.delay_s = delay_s
        self.shown = False

    def __call__(self, fraction: float, message: str) -> None:
        if time.perf_counter() - self.start < self.delay_s:
            return
        sys.stderr.write(f"\rplanning: {100 * fraction:3.0f}% {message:<40}")
        sys.stderr.flush()
        self.shown = True

    def done(self) -> None:
        if self.shown:
            sys.stderr.write("\n")


def run_plan(args: argparse.Namespace) -> int:
    # the planner (toppra, scipy) is imported here, not at the parser's build: every subcommand
    # builds the parser, and the operator's `job start` must start fast (2.2 s instead of 0.9 s here)
    from gateway.trajectory import duration_lower_bound, peak_ratios, plan_path

    cfg = config_of(args)
    progress = _Progress()
    t0 = time.perf_counter()
    plan = plan_path(cfg, args.path, progress)
    plan_s = time.perf_counter() - t0
    progress(0.96, "writing the CSV")
    write_csv(plan, Path(args.out))
    if args.plot:
        progress(0.98, "plotting")
        plot(plan, Path(args.plot))
    progress(1.0, "done")
    progress.done()
    bound = duration_lower_bound(cfg, args.path)
    ratios = peak_ratios(plan.q, plan.dt, plan.full_limits)
    out = {
        "samples": len(plan),
        "cycle_ms": plan.dt * 1000.0,
        "duration_s": plan.duration,
        "lower_bound_s": bound["lower_bound_s"],
        "duration_ratio": plan.duration / bound["lower_bound_s"],
        "corridor_mm": plan.corridor_mm,
        "corridor_limit_mm": plan.corridor_limit_mm,
        "max_roll_deg": plan.roll_deg,
        "peak_ratio": {
            n: {
                "velocity": float(ratios[0, j]),
                "acceleration": float(ratios[1, j]),
                "jerk": float(ratios[2, j]),
            }
            for j, n in enumerate(AXIS_NAMES)
        },
        "plan_s": plan_s,
        "out": str(args.out),
        "plot": args.plot,
    }
    emit(out, args.json, _text)
    return 0


def _text(o: dict) -> str:
    rows = [
        (
            n,
            AXIS_UNITS[n],
            *(f"{100 * o['peak_ratio'][n][k]:.1f}%" for k in ("velocity", "acceleration", "jerk")),
        )
        for n in AXIS_NAMES
    ]
    return (
        f"{o['samples']} targets at {o['cycle_ms']:g} ms: {o['duration_s']:.3f} s "
        f"({o['duration_ratio']:.3f} x the lower bound {o['lower_bound_s']:.3f} s)\n"
        f"corridor: {o['corridor_mm']:.4f} mm of {o['corridor_limit_mm']:g} mm; "
        f"leftover roll up to {o['max_roll_deg']:.4f} deg\n"
        + table(rows, ("axis", "unit", "peak v/vmax", "a/amax", "j/jmax"))
        + f"\nwrote {o['out']}"
        + (f" and {o['plot']}" if o["plot"] else "")
    )


def write_csv(plan: Plan, out: Path) -> None:
    """One row per cycle, the contract's columns (docs/cli.md: t_s, the pose, the axes, their
    counts), then `progress` (share of the path done, 0..1); axis values with 12 decimals (rates
    survive differencing)."""
    from gateway.kinematics import POSE_FIELDS

    columns = ("t_s", *POSE_FIELDS, *AXIS_NAMES, *(f"{n}_counts" for n in AXIS_NAMES), "progress")
    data = np.column_stack([plan.t, plan.pose, plan.q, plan.counts, plan.progress])
    fmt = ["%.6f"] + ["%.9f"] * 5 + ["%.12f"] * 5 + ["%d"] * 5 + ["%.9f"]
    with out.open("w", encoding="utf-8", newline="") as fh:
        np.savetxt(fh, data, fmt=fmt, delimiter=",", header=",".join(columns), comments="")


def plot(plan: Plan, out: Path) -> None:
    """Paper figs. 6 and 7 (the path in X-Z and X-Y, frame A), axis velocity and acceleration vs limits."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from gateway.trajectory import differences

    v, a, _ = differences(plan.q, plan.dt)
    t_v = (np.arange(len(v)) - 2.5) * plan.dt
    t_a = (np.arange(len(a)) - 2.0) * plan.dt
    fig, ax = plt.subplots(2, 2, figsize=(13, 8), constrained_layout=True)
    for panel, (k, label) in zip(ax[0], ((2, "z (mm)"), (1, "y (mm)"))):
        panel.plot(plan.path[:, 0], plan.path[:, k], color="tab:red", lw=3, alpha=0.4, label="path")
        panel.plot(plan.pose[:, 0], plan.pose[:, k], color="tab:blue", lw=1, label="planned targets")
        panel.set(
            xlabel="x (mm), frame A",
            ylabel=f"{label}, frame A",
            title=f"path in the X-{label[0].upper()} plane",
        )
        panel.legend(loc="best")
    for panel, rates, t, lim, name in (
        (ax[1, 0], v, t_v, plan.full_limits.vmax, "velocity"),
        (ax[1, 1], a, t_a, plan.full_limits.amax, "acceleration"),
    ):
        for j, n in enumerate(AXIS_NAMES):
            panel.plot(
                t,
                100.0 * rates[:, j] / lim[j],
                lw=1,
                label=f"{n} (limit {lim[j]:g} {AXIS_UNITS[n]}/s" + ("" if name == "velocity" else "²") + ")",
            )
        frac = 100.0 * (plan.limits.rates[0 if name == "velocity" else 1] / lim).max()
        for level, style in ((100.0, "-"), (frac, ":")):
            panel.axhline(level, color="k", ls=style, lw=0.8)
            panel.axhline(-level, color="k", ls=style, lw=0.8)
        panel.set(xlabel="t (s)", ylabel=f"{name} / limit (%)", title=f"axis {name} (dotted: plan's share)")
        panel.legend(loc="lower left", fontsize="small", ncol=2)
    fig.savefig(out, dpi=110)
    plt.close(fig)
