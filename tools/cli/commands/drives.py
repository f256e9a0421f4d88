"""`cellgate drives`: the simulated CiA 402 drives of the configured cell as one process.

All axes share one bus connection. The process prints one JSON line `{"ready": ...}` on stdout once
every node has booted, then reads runtime-control commands from stdin, one per line (see
`DriveSet.control`), answering each with one line; SIGTERM or SIGINT stops it cleanly (exit 0).
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import signal
import subprocess
import sys
import threading

from ..common import CliError, add_bus, add_config, config_of, integer


def _node_value(text: str) -> tuple[str, str]:
    node, sep, value = text.partition(":")
    if not sep or not node or not value:
        raise argparse.ArgumentTypeError(f"expected NODE:VALUE, not {text!r}")
    return node, value


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "drives",
        help="run the simulated CiA 402 drives on the configured bus",
        description="Simulated CiA 402 servo drives, one per configured axis, on one bus connection. "
        "Runtime control on stdin: silence NODE on|off, delay NODE MS, drop NODE N|all|off, "
        "fault NODE CODE, status [NODE] (NODE: node id or axis name).",
    )
    add_config(p)
    add_bus(p)
    p.add_argument("--cycle-ms", type=float, metavar="MS", help="expected SYNC period (0x1006), ms")
    p.add_argument(
        "--heartbeat-ms", type=integer, metavar="MS", help="heartbeat producer period (0x1017), ms"
    )
    p.add_argument("--sync-loss-periods", type=integer, metavar="N", help="SYNC periods missed before 0x8700")
    p.add_argument("--silence", action="append", default=[], metavar="NODE", help="start this node silenced")
    p.add_argument(
        "--delay-tpdo",
        action="append",
        default=[],
        type=_node_value,
        metavar="NODE:MS",
        help="send its TPDOs MS later",
    )
    p.add_argument(
        "--drop-tpdo",
        action="append",
        default=[],
        type=_node_value,
        metavar="NODE:N|all",
        help="drop its next N TPDOs",
    )
    p.add_argument(
        "--fault",
        action="append",
        default=[],
        type=_node_value,
        metavar="NODE:CODE",
        help="fault it at start",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from drives import DriveSet
    from gateway.canbus import open_bus
    from gateway.config import load_config

    cfg = config_of(args)
    overrides: dict = {}
    if args.bus:
        overrides["can"] = {"interface": args.bus[0], "channel": args.bus[1]}
    if args.cycle_ms is not None:
        overrides["cycle_ms"] = args.cycle_ms
    drives_over = {"heartbeat_ms": args.heartbeat_ms, "sync_loss_periods": args.sync_loss_periods}
    if any(v is not None for v in drives_over.values()):
        overrides["drives"] = {k: v for k, v in drives_over.items() if v is not None}
    if overrides:
        cfg = load_config(args.config, overrides=overrides)
    commands = [f"delay {n} {v}" for n, v in args.delay_tpdo]
    commands += [f"drop {n} {v}" for n, v in args.drop_tpdo]
    commands += [f"fault {n} {v}" for n, v in args.fault]

    drives = DriveSet(cfg, lambda: open_bus(cfg.can))
    for line in commands + [f"silence {n} on" for n in args.silence]:  # bad flags: exit 2, bus untouched
        _check(drives, line)
    for node in args.silence:
        drives[node].silenced = True  # from power-on: not even a boot-up message
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    drives.start()
    gc.freeze()  # the dictionaries and modules loaded so far never need collecting: no 20 ms gen-2 pauses
    memory = None
    if os.sched_getscheduler(0) == os.SCHED_FIFO:  # started real-time (chrt), as a drive answers in time
        from gateway.rt.clock import lock_memory

        memory = lock_memory()
    try:
        for line in commands:
            drives.control(line)
        print(
            json.dumps(
                {
                    "ready": True,
                    "bus": f"{cfg.can.interface}:{cfg.can.channel}",
                    "nodes": {d.name: d.node.id for d in drives},
                    **({"memory": memory} if memory else {}),
                }
            ),
            flush=True,
        )
        threading.Thread(target=_serve_stdin, args=(drives, stop), daemon=True).start()
        stop.wait()
    finally:
        drives.stop()
    return 0


def spawn(args: list[str]) -> tuple[subprocess.Popen, dict]:
    """`cellgate drives ARGS` as a child process (stdin: runtime control, stdout: its replies), once
    it is ready: (process, its ready line). RuntimeError if it exits or says something else first."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "cellgate.main", "drives", *args],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    line = proc.stdout.readline()
    try:
        ready = json.loads(line)
    except json.JSONDecodeError:
        ready = {}
    if not isinstance(ready, dict) or ready.get("ready") is not True:
        proc.kill()
        proc.wait()
        raise RuntimeError(f"cellgate drives did not become ready (exit {proc.returncode}): {line.strip()!r}")
    return proc, ready


def _check(drives, line: str) -> None:
    try:
        drives.parse(line)
    except (KeyError, ValueError) as exc:
        raise CliError(f"--{line.split()[0]}: {exc.args[0] if exc.args else exc}") from None


def _serve_stdin(drives, stop: threading.Event) -> None:
    """Runtime control: one command per stdin line, one reply line on stdout; `quit` stops."""
    for line in sys.stdin:
        if line.strip() in ("quit", "exit"):
            break
        reply = drives.control(line)
        if reply:
            print(reply, flush=True)
    else:
        return  # stdin closed (e.g. /dev/null under systemd): keep running until a signal
    stop.set()
