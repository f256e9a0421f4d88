"""`cellgate plot RUN --out DIR`: the figures of a run record as PNGs.

- `path.png`: the target path in X-Z and X-Y of frame A: planned (the record's pose), commanded
  and actual (forward kinematics of the commanded and actual counts).
- `axes.png`: per axis, command and actual position and the following error over time, with the
  corrections taking effect (green), faults (red) and held cycles (orange, where the record has
  them) marked.
- `timing.png`: histograms of the SYNC jitter and of the cycle's work time.

RUN is a run record directory, or a directory holding run records (the newest is plotted).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from ..common import CliError, add_config, add_json, config_of, emit, subcommand
from ..runs import Run, load_run

MARK_COLOURS = {"correction": "tab:green", "fault": "tab:red", "held": "tab:orange"}


def register(sub: argparse._SubParsersAction) -> None:
    p = subcommand(
        sub,
        "plot",
        "plot a run record: path in X-Z and X-Y, axes over time, cycle timing (PNGs)",
        "cellgate plot runs/20261216T063000.000000Z --out plots/",
    )
    p.add_argument("run", metavar="RUN", help="a run record directory (or one holding records: the newest)")
    p.add_argument("--out", required=True, type=Path, metavar="DIR", help="directory for the PNGs")
    add_config(p)
    add_json(p)
    p.set_defaults(func=run)


def _mark(ax, marks: dict[str, list[float]]) -> None:
    for kind, times in marks.items():
        for i, t in enumerate(times):
            ax.axvline(t, color=MARK_COLOURS[kind], lw=0.8, alpha=0.7, label=kind if i == 0 else None)


def plot_path(run: Run, cfg, out: Path) -> Path | None:
    import matplotlib.pyplot as plt

    from gateway.kinematics import PosePlatform

    paths = {}
    if run.has("pose"):
        paths["planned"] = np.asarray(run.rows["pose"], dtype=float)
    platform = PosePlatform.from_config(cfg)
    for name in ("cmd", "actual"):
        if run.has(name):
            paths["commanded" if name == "cmd" else name] = platform.forward(run.axis_units(name))
    if not paths:
        return None
    fig, (xz, xy) = plt.subplots(1, 2, figsize=(12, 5))
    for label, pose in paths.items():
        xz.plot(pose[:, 0], pose[:, 2], label=label, lw=1)
        xy.plot(pose[:, 0], pose[:, 1], label=label, lw=1)
    for ax, ylabel in ((xz, "Z"), (xy, "Y")):
        ax.set_xlabel("X (mm, frame A)")
        ax.set_ylabel(f"{ylabel} (mm, frame A)")
        ax.set_title(f"target path, X-{ylabel}")
        ax.legend()
        ax.grid(alpha=0.3)
    fig.suptitle(run.path.name)
    fig.tight_layout()
    path = out / "path.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def plot_axes(run: Run, out: Path) -> Path | None:
    import matplotlib.pyplot as plt

    from gateway.config import AXIS_UNITS

    series = [name for name in ("cmd", "actual") if run.has(name)]
    if not series and not run.has("ferr"):
        return None
    t, marks = run.t, run.marks()
    fig, grid = plt.subplots(len(run.axes), 2, figsize=(14, 2.4 * len(run.axes)), sharex=True, squeeze=False)
    for k, axis in enumerate(run.axes):
        unit = AXIS_UNITS.get(axis, "")
        pos, ferr = grid[k]
        for name in series:
            pos.plot(t, run.axis_units(name)[:, k], lw=1, label={"cmd": "command", "actual": "actual"}[name])
        pos.set_ylabel(f"{axis} ({unit})")
        if run.has("ferr"):
            ferr.plot(t, run.axis_units("ferr")[:, k], lw=1, color="tab:purple")
        ferr.set_ylabel(f"{axis} f.error ({unit})")
        for ax in (pos, ferr):
            _mark(ax, marks)
            ax.grid(alpha=0.3)
    grid[0][0].legend(loc="upper right", fontsize="small")
    if any(marks.values()):
        grid[0][1].legend(loc="upper right", fontsize="small")
    grid[0][0].set_title("command and actual position")
    grid[0][1].set_title("following error")
    for ax in grid[-1]:
        ax.set_xlabel("t (s, loop clock)")
    fig.tight_layout()
    path = out / "axes.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def plot_timing(run: Run, out: Path) -> Path | None:
    import matplotlib.pyplot as plt

    fields = [
        (n, label) for n, label in (("jitter_us", "SYNC jitter"), ("busy_us", "cycle work")) if run.has(n)
    ]
    if not fields or not len(run.rows):
        return None
    fig, axes = plt.subplots(1, len(fields), figsize=(6 * len(fields), 4), squeeze=False)
    for ax, (name, label) in zip(axes[0], fields):
        values = np.asarray(run.rows[name], dtype=float)
        ax.hist(values, bins=100, log=True)
        p99 = np.percentile(values, 99)
        ax.axvline(p99, color="tab:red", lw=0.8, label=f"p99 {p99:.1f} us")
        ax.set_xlabel(f"{label} (us)")
        ax.set_ylabel("cycles")
        ax.set_title(f"{label}: {len(values)} cycles")
        ax.legend()
    fig.tight_layout()
    path = out / "timing.png"
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def run(args: argparse.Namespace) -> int:
    import matplotlib

    matplotlib.use("Agg")
    record = load_run(args.run)
    if not len(record.rows):
        raise CliError(f"{record.path}: the run record holds no cycle")
    cfg = config_of(args)
    try:
        args.out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CliError(f"--out {args.out}: {exc.strerror or exc}") from None
    written = [
        p
        for p in (
            plot_path(record, cfg, args.out),
            plot_axes(record, args.out),
            plot_timing(record, args.out),
        )
        if p
    ]
    marks = record.marks()
    out = {
        "run": str(record.path),
        "cycles": len(record.rows),
        "files": [str(p) for p in written],
        "corrections": len(marks["correction"]),
        "faults": len(marks["fault"]),
        "held": len(marks.get("held", ())),
    }
    emit(out, args.json, lambda d: "\n".join(d["files"]))
    return 0
