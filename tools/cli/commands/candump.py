"""`cellgate candump [--config CFG] [--bus IFACE:CHANNEL] [--file LOG]`: CAN frames decoded as CANopen.

Reads a live bus (the config's `can:` section, e.g. socketcan vcan0, or --bus) or a log file: a
`candump -L` log, or any format python-can reads (.asc, .blf, .trc, .csv), and prints one line per
frame as `gateway.master.decode.Decoder` names it. With --json, one JSON object per frame.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Iterator

from ..common import (
    CliError,
    add_bus,
    add_config,
    add_json,
    bus_config_of,
    finite_float,
    integer,
    stop_on_signals,
    subcommand,
)


def register(sub: argparse._SubParsersAction) -> None:
    p = subcommand(
        sub,
        "candump",
        "decode CAN traffic as CANopen (live bus, or a candump -L, asc, blf or trc log)",
        "cellgate candump --config config/cell.yaml --bus socketcan:vcan0 --count 20",
    )
    add_config(p)
    add_bus(p)
    add_json(p)
    p.add_argument(
        "--file", metavar="LOG", help="a log file instead of the live bus (candump -L, .asc, .blf, .trc)"
    )
    p.add_argument("--count", type=integer, metavar="N", help="stop after N frames")
    p.add_argument("--seconds", type=finite_float, metavar="S", help="live bus: stop after S seconds")
    p.add_argument(
        "--layout",
        choices=("config", "eds"),
        default="config",
        help="PDO mapping: the gateway's configured layout (default) or the EDS defaults",
    )
    p.set_defaults(func=run)


def live(cfg, seconds: float | None = None) -> Iterator[tuple[float, str, int, bytes]]:
    from gateway.canbus import open_bus

    bus = open_bus(cfg.can)
    end = time.monotonic() + seconds if seconds is not None else float("inf")
    try:
        with stop_on_signals() as stop:
            while (left := end - time.monotonic()) > 0 and not stop.is_set():
                msg = bus.recv(min(left, 0.2))
                if msg is not None and not msg.is_error_frame:
                    yield msg.timestamp, cfg.can.channel, msg.arbitration_id, bytes(msg.data)
    finally:
        bus.shutdown()


def text(t: float, iface: str, can_id: int, d: dict) -> str:
    kind = d.pop("type")
    node = d.pop("node", None)
    axis = d.pop("axis", None)
    who = f" node {node}" + (f" ({axis})" if axis else "") if node else ""
    fields = d.pop("fields", None)
    rest = " ".join(f"{k}={v}" for k, v in d.items())
    if isinstance(fields, dict):
        rest = " ".join(f"{k}={v}" for k, v in fields.items()) + (f" {rest}" if rest else "")
    elif fields:
        rest = f"data={fields}"
    return f"({t:.6f}) {iface} {can_id:03X} {kind}{who} {rest}".rstrip()


def run(args: argparse.Namespace) -> int:
    from gateway.master.decode import Decoder, read_log

    if args.seconds is not None and args.seconds <= 0:
        raise CliError(f"--seconds must be > 0, not {args.seconds:g}")
    cfg = bus_config_of(args)
    decoder = Decoder(cfg, args.layout)
    frames = read_log(args.file) if args.file else live(cfg, args.seconds)
    try:
        for n, (t, iface, can_id, data) in enumerate(frames, start=1):
            d = decoder.decode(can_id, data)
            if args.json:
                print(json.dumps({"t": t, "iface": iface, "id": can_id, **d}, default=str))
            else:
                print(text(t, iface, can_id, d))
            if args.count and n >= args.count:
                break
    except BrokenPipeError:
        sys.stderr.close()
    return 0
