"""`cellgate status [--json] [--watch]`: the daemon's status (state, axes, job, cycle statistics)."""

from __future__ import annotations

import argparse
import json
import sys
import threading

from gateway.config import AXIS_NAMES, AXIS_UNITS

from ..common import CliError, add_config, add_json, config_of, emit, table


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("status", help="the gateway daemon's status (over Zenoh)")
    add_config(p)
    add_json(p)
    p.add_argument("--watch", action="store_true", help="keep printing every published status")
    p.add_argument("--timeout", type=float, default=5.0, metavar="S", help="wait for a status, s (default 5)")
    p.set_defaults(func=run)


def text(s: dict) -> str:
    fault = f"  fault: {s['fault']['kind']}: {s['fault']['message']}" if s.get("fault") else ""
    job = s.get("job")
    job_line = (
        f"job {job['id']} {job['name']}: {job['state']}"
        + (f", {100 * job['progress']:.1f}%" if job.get("progress") is not None else "")
        if job
        else "no job"
    )
    rows = [
        (
            n,
            AXIS_UNITS[n],
            f"{a['actual']:.4f}",
            f"{a['target']:.4f}",
            f"{a['following_error']:+.4f}",
            a["drive_state"],
        )
        for n, a in ((n, s["axes"][n]) for n in AXIS_NAMES)
    ]
    c = s["cycle"]
    cyc = (
        f"cycle {c['period_ms']:g} ms: jitter p99 {c['jitter_us']['p99']:.1f} us, "
        f"late {c['late']}, missed {c['missed']}, overruns {c['overruns']}"
    )
    return (
        f"state {s['state']}{fault}\n{job_line}\n"
        + table(rows, ("axis", "unit", "actual", "target", "f.error", "drive"))
        + "\n"
        + cyc
    )


def run(args: argparse.Namespace) -> int:
    from gateway.daemon.client import DaemonClient, DaemonError

    cfg = config_of(args)
    try:
        with DaemonClient(cfg) as client:
            if not args.watch:
                emit(client.next_status(args.timeout).model_dump(mode="json"), args.json, text)
                return 0
            client.next_status(args.timeout)
            lock = threading.Lock()

            def show(status) -> None:
                with lock:
                    if args.json:
                        sys.stdout.write(json.dumps(status.model_dump(mode="json")) + "\n")
                    else:
                        sys.stdout.write(text(status.model_dump(mode="json")) + "\n\n")
                    sys.stdout.flush()

            sub = client.watch_status(show)
            try:
                threading.Event().wait()
            finally:
                sub.undeclare()
    except DaemonError as exc:
        raise CliError(str(exc)) from None
    return 0
