"""`cellgate record --out LOG [--seconds S]`: the bus to a `candump -L` log (like `candump -L`).

Every frame received is written as one line `(epoch seconds) IFACE ID#DATA`, which can-utils'
canplayer and python-can's CanutilsLogReader read, as do `cellgate replay` and
`cellgate candump --file`. Runs until --seconds or --count is reached, or SIGINT/SIGTERM.
"""

from __future__ import annotations

import argparse
import sys
import time

from ..common import (
    CliError,
    add_bus,
    add_config,
    add_json,
    bus_config_of,
    emit,
    finite_float,
    integer,
    stop_on_signals,
    subcommand,
)


def register(sub: argparse._SubParsersAction) -> None:
    p = subcommand(
        sub,
        "record",
        "record the bus to a candump -L log (readable by canplayer and python-can)",
        "cellgate record --out run.log --seconds 10 --bus socketcan:vcan0",
    )
    add_config(p)
    add_bus(p)
    add_json(p)
    p.add_argument("--out", required=True, metavar="LOG", help="the log file to write")
    p.add_argument("--seconds", type=finite_float, metavar="S", help="stop after S seconds")
    p.add_argument("--count", type=integer, metavar="N", help="stop after N frames")
    p.add_argument(
        "--iface", metavar="NAME", help="interface name written in the log (default: the bus channel)"
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from gateway.canbus import open_bus
    from gateway.master.decode import log_line

    if args.seconds is not None and args.seconds <= 0:
        raise CliError(f"--seconds must be > 0, not {args.seconds:g}")
    cfg = bus_config_of(args)
    iface = args.iface or cfg.can.channel
    if not iface or any(c.isspace() for c in iface):
        raise CliError(f"--iface: a log's interface name has no spaces, not {iface!r}")
    bus = open_bus(cfg.can)
    started = time.monotonic()
    end = started + args.seconds if args.seconds is not None else float("inf")
    frames = 0
    try:
        with (
            stop_on_signals() as stop,
            open(args.out, "w", encoding="utf-8", buffering=1) as log,  # line-buffered: a kill loses nothing
        ):
            while not stop.is_set() and (args.count is None or frames < args.count):
                left = end - time.monotonic()
                if left <= 0:
                    break
                msg = bus.recv(min(left, 0.1))
                if msg is not None and not msg.is_error_frame:
                    log.write(log_line(msg.timestamp, iface, msg.arbitration_id, bytes(msg.data)) + "\n")
                    frames += 1
    finally:
        bus.shutdown()
    out = {"out": args.out, "frames": frames, "seconds": round(time.monotonic() - started, 3)}
    if args.json:
        emit(out, True, str)
    else:
        print(f"{frames} frames in {out['seconds']:.1f} s to {args.out}", file=sys.stderr)
    return 0
