"""`cellgate demo`: the whole simulated cell on the embedded default, corrected and uncorrected."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..common import CliError, add_config, add_json, config_of, emit, table


def register(sub: argparse._SubParsersAction) -> None:
    from ..demo import error_args

    p = sub.add_parser(
        "demo",
        help="run the whole simulated cell along the standard path, with and without vision correction",
        description=(
            "Runs the gateway daemon with the simulated CiA 402 drives on python-can's virtual bus, the "
            "camera simulator (fed by the cell plant with a nacelle calibration error) and the vision "
            "service over Zenoh on loopback, along the standard path: once with online correction and once "
            "without. Each run takes about a minute of real time."
        ),
    )
    add_config(p)
    add_json(p)
    p.add_argument("--only", choices=("corrected", "uncorrected"), help="run one of the two runs only")
    p.add_argument(
        "--keep",
        type=Path,
        metavar="DIR",
        help="run in DIR/corrected and DIR/uncorrected and keep them (config, process logs, run records)",
    )
    p.add_argument(
        "--drives",
        choices=("auto", "process", "daemon"),
        default="auto",
        help="simulated drives in their own process on udp_multicast inside a loopback-only network "
        "namespace (process; the demo re-executes itself there), or inside the daemon on the virtual "
        "bus (daemon); auto: process where such a namespace can be made",
    )
    p.add_argument(
        "--sim-time",
        action="store_true",
        help="run in simulated time: the same daemon code, drives, plant, camera and vision on a stepped "
        "clock, as fast as the CPU allows, deterministic for a seed",
    )
    p.add_argument("--seed", type=int, default=1, help="random seed of the simulated camera (--sim-time)")
    p.add_argument(
        "--plots",
        type=Path,
        metavar="DIR",
        help="write the closed loop's figures (path, axes, measured deviation, nacelle estimate) "
        "to DIR/<run>",
    )
    error_args(p)
    p.set_defaults(func=run_demo)


def run_demo(args: argparse.Namespace) -> int:
    from gateway.canbus import foreign_interfaces

    from .. import netns
    from ..demo import error_of
    from ..demo.cell import run_once

    cfg = config_of(args)
    error = error_of(args)
    progress = (lambda msg: print(msg, file=sys.stderr)) if args.json else print
    if args.sim_time:
        from ..demo.simtime import run_sim

        def one(name: str) -> dict:
            keep = _keep(args, name)
            run = run_sim(cfg, error, name == "corrected", seed=args.seed, log=progress, keep=keep)
            if args.plots:
                _figures(cfg, keep / "runs", args.plots / name, error)
            return run

        return _report(
            args, error, {n: one(n) for n in ("corrected", "uncorrected") if args.only in (None, n)}
        )
    if args.drives != "daemon" and foreign_interfaces():  # not in a loopback-only namespace yet
        if netns.available():
            # the same command line again inside; argparse takes the last --drives
            return netns.run([sys.executable, "-m", "cellgate.main", *sys.argv[1:], "--drives", "process"])
        if args.drives == "process":
            raise CliError("--drives process: no loopback-only network namespace can be made here")
        args.drives = "daemon"
    runs = {}
    for name in ("corrected", "uncorrected"):
        if args.only in (None, name):
            keep = _keep(args, name)
            runs[name] = run_once(
                cfg,
                error,
                corrected=(name == "corrected"),
                log=progress,
                drives_process=args.drives != "daemon",
                keep=keep,
            )
            if args.plots:
                _figures(cfg, keep / "runs", args.plots / name, error)
    return _report(args, error, runs)


def _keep(args: argparse.Namespace, name: str) -> Path | None:
    """Where a run is kept: --keep DIR, else --plots DIR (the figures need its record), else nowhere."""
    root = args.keep or args.plots
    return root / name if root else None


def _figures(cfg, records: Path, out: Path, error) -> None:
    from ..demo.figures import write_figures

    truth = [*error.offset_mm, error.pitch_deg, error.yaw_deg]
    for path in write_figures(cfg, records, out, truth):
        print(f"wrote {path}", file=sys.stderr)


def _report(args: argparse.Namespace, error, runs: dict) -> int:
    out = {**runs, "paused": any(r.pop("paused") for r in runs.values())}
    emit(out, args.json, lambda o: _text(o, error))
    return 0 if all(r["job"] == "completed" for r in runs.values()) else 1


def _text(out: dict, error) -> str:
    runs = [k for k in ("corrected", "uncorrected") if k in out]
    rows = [
        ("final position error", "mm", *(f"{out[k]['final_position_error_mm']:.3f}" for k in runs)),
        ("final angle error", "deg", *(f"{out[k]['final_angle_error_deg']:.4f}" for k in runs)),
        ("corrections", "", *(str(out[k]["corrections"]) for k in runs)),
        ("max following error", "mm", *(f"{out[k]['max_following_error_mm']:.3f}" for k in runs)),
        ("limit violations", "", *(str(out[k]["limit_violations"]) for k in runs)),
        ("cycle period", "ms", *(f"{out[k]['cycle']['period_ms']:.3f}" for k in runs)),
        ("SYNC jitter p99", "us", *(f"{out[k]['cycle']['jitter_p99_us']:.1f}" for k in runs)),
        ("missed cycles", "", *(str(out[k]["cycle"]["missed"]) for k in runs)),
        ("job", "", *(str(out[k]["job"]) for k in runs)),
    ]
    if any(out[k].get("final_alignment") for k in runs):
        rows.insert(3, ("final alignment", "", *(_final(out[k].get("final_alignment")) for k in runs)))
    if any(out[k].get("drilling") for k in runs):
        rows.insert(
            4, ("drilling: tool off normal", "deg", *(_drilling(out[k].get("drilling")) for k in runs))
        )
    head = (
        f"nacelle calibration error: yaw {error.yaw_deg} deg, pitch {error.pitch_deg} deg, "
        f"offset {list(error.offset_mm)} mm; paused: {str(out['paused']).lower()}"
    )
    return head + "\n" + table(rows, ("", "unit", *runs))


def _final(final: dict | None) -> str:
    if not final:
        return "-"
    return f"{final['state']}, {final['moves']} move(s), {final['seconds']:.1f} s"


def _drilling(drilling: dict | None) -> str:
    if not drilling:
        return "-"
    return f"{drilling['normal_error_deg']:.4f} ({drilling['steps']} step(s))"
