"""`cellgate job start [--path FILE] [--wait] | pause | resume | abort | reset`: command the daemon."""

from __future__ import annotations

import argparse
import sys
import time

from ..common import CliError, add_config, add_json, config_of, emit

_ENDED = ("completed", "aborted", "faulted")


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("job", help="start, pause, resume, abort a job or reset a fault (over Zenoh)")
    actions = p.add_subparsers(dest="action", metavar="ACTION", required=True)
    for name, text in (
        ("start", "plan the path and start the job"),
        ("pause", "controlled stop on the path; resumable"),
        ("resume", "continue a paused job"),
        ("abort", "controlled stop; the job ends"),
        ("reset", "clear a fault: recover lost drives, fault-reset, re-enable"),
    ):
        a = actions.add_parser(name, help=text)
        add_config(a)
        add_json(a)
        if name == "start":
            a.add_argument("--path", metavar="FILE", help="path CSV in frame B (default: trajectory.path)")
            a.add_argument(
                "--wait", action="store_true", help="block until the job ends; exit 0 only if it completed"
            )
        a.add_argument(
            "--timeout", type=float, default=60.0, metavar="S", help="answer timeout, s (default 60)"
        )
        a.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from gateway.daemon.client import DaemonClient, DaemonError

    cfg = config_of(args)
    extra = {}
    if args.action == "start" and args.path:
        extra["path"] = str(cfg.resolve(args.path)) if not args.path.startswith("/") else args.path
    try:
        with DaemonClient(cfg) as client:
            result = client.command(args.action, timeout=args.timeout, **extra)
            if args.action == "start" and args.wait:
                result["final"] = _wait_job(client, result["job"])
    except DaemonError as exc:
        raise CliError(str(exc)) from None
    emit(
        result,
        args.json,
        lambda r: (
            " ".join(f"{k}={v}" for k, v in r.items() if k != "final")
            + (f"\njob {r['final']['state']}" if "final" in r else "")
        ),
    )
    if "final" in result and result["final"]["state"] != "completed":
        return 1
    return 0


def _wait_job(client, job_id: int) -> dict:
    """Follow the status until job `job_id` ends; its last job status."""
    last: dict = {}
    done = []

    def on_status(status) -> None:
        job = status.job
        if job is not None and job.id == job_id:
            last.update(
                job.model_dump(mode="json"),
                daemon_state=status.state,
                fault=status.fault.message if status.fault else None,
            )
            if job.state in _ENDED:
                done.append(True)

    sub = client.watch_status(on_status)
    try:
        while not done:
            time.sleep(0.05)
    except KeyboardInterrupt:
        print("job start --wait: interrupted; the job keeps running", file=sys.stderr)
        raise
    finally:
        sub.undeclare()
    return last
