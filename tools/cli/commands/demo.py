"""`cellgate demo`: the whole simulated cell on the embedded default, corrected and uncorrected."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..common import CliError, add_config, add_json, config_of, emit, table


def register(sub: argparse._SubParsersAction) -> None:
    from ..demo.camera_feed import error_args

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
    error_args(p)
    p.set_defaults(func=run_demo)


def run_demo(args: argparse.Namespace) -> int:
    from gateway.canbus import foreign_interfaces

    from .. import netns
    from ..demo.camera_feed import error_of
    from ..demo.cell import run_once

    cfg = config_of(args)
    error = error_of(args)
    if args.drives != "daemon" and foreign_interfaces():  # not in a loopback-only namespace yet
        if netns.available():
            # the same command line again inside; argparse takes the last --drives
            return netns.run([sys.executable, "-m", "cellgate.main", *sys.argv[1:], "--drives", "process"])
        if args.drives == "process":
            raise CliError("--drives process: no loopback-only network namespace can be made here")
        args.drives = "daemon"
    progress = (lambda msg: print(msg, file=sys.stderr)) if args.json else print
    runs = {}
    for name in ("corrected", "uncorrected"):
        if args.only in (None, name):
            runs[name] = run_once(
                cfg,
                error,
                corrected=(name == "corrected"),
                log=progress,
                drives_process=args.drives != "daemon",
                keep=args.keep / name if args.keep else None,
            )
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
    head = (
        f"nacelle calibration error: yaw {error.yaw_deg} deg, pitch {error.pitch_deg} deg, "
        f"offset {list(error.offset_mm)} mm; paused: {str(out['paused']).lower()}"
    )
    return head + "\n" + table(rows, ("", "unit", *runs))
