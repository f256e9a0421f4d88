"""`cellgate replay LOG [--rate X]`: the frames of a log back onto the bus with their timing.

Like can-utils' canplayer: every frame of a `candump -L` log (or of an .asc, .blf, .trc log that
python-can reads) is sent on the configured bus at its recorded time offset, --rate times faster
(2: twice as fast). The whole log is read first, so a malformed line sends nothing.
"""

from __future__ import annotations

import argparse
import sys
import time

from ..common import CliError, add_bus, add_config, add_json, bus_config_of, emit, finite_float, subcommand


def register(sub: argparse._SubParsersAction) -> None:
    p = subcommand(
        sub,
        "replay",
        "send the frames of a candump -L (or asc, blf, trc) log onto the bus with their timing",
        "cellgate replay run.log --rate 2 --bus socketcan:vcan0",
    )
    p.add_argument("log", metavar="LOG")
    add_config(p)
    add_bus(p)
    add_json(p)
    p.add_argument(
        "--rate", type=finite_float, default=1.0, metavar="X", help="speed factor (default 1: as recorded)"
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import can

    from gateway.canbus import open_bus
    from gateway.master.decode import read_log

    if args.rate <= 0:
        raise CliError(f"--rate must be > 0, not {args.rate:g}")
    frames = list(read_log(args.log))
    cfg = bus_config_of(args)
    bus = open_bus(cfg.can)
    started = time.monotonic()
    try:
        for t, _, can_id, data in frames:
            due = started + (t - frames[0][0]) / args.rate
            delay = due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            bus.send(can.Message(arbitration_id=can_id, data=data, is_extended_id=can_id > 0x7FF))
    except can.CanError as exc:
        raise CliError(f"send on {cfg.can.interface}:{cfg.can.channel}: {exc}") from None
    finally:
        bus.shutdown()
    out = {"log": args.log, "frames": len(frames), "seconds": round(time.monotonic() - started, 3)}
    if args.json:
        emit(out, True, str)
    else:
        print(f"{len(frames)} frames from {args.log} in {out['seconds']:.1f} s", file=sys.stderr)
    return 0
