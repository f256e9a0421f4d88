"""`cellgate busload [--measure S] [--json]`: the bus budget of one cycle, and the load measured live.

The computed budget is gateway.busload's: SYNC plus every cyclic PDO of the configured layout,
nominal and with worst-case bit stuffing, against the cycle time and gateway.max_bus_load. With
--measure S it also listens S seconds and counts every frame's bits with its actual stuff bits:
the load over the whole time, and per cycle (frames between two SYNCs) the mean and the busiest.
"""

from __future__ import annotations

import argparse
import itertools
import statistics
import time

from ..common import CliError, add_bus, add_config, add_json, bus_config_of, emit, finite_float, subcommand


def register(sub: argparse._SubParsersAction) -> None:
    p = subcommand(
        sub,
        "busload",
        "the computed bus budget per cycle beside the load measured on the live bus",
        "cellgate busload --config config/cell.yaml --measure 5 --bus socketcan:vcan0 --json",
    )
    add_config(p)
    add_bus(p)
    add_json(p)
    p.add_argument(
        "--measure", type=finite_float, metavar="S", help="also measure the live bus for S seconds"
    )
    p.set_defaults(func=run)


def measure(cfg, seconds: float) -> dict:
    from gateway.busload import exact_frame_bits, frame_bits
    from gateway.canbus import open_bus

    bus = open_bus(cfg.can)
    frames = nominal = exact = 0
    syncs: list[float] = []
    cycle_bits: list[int] = []
    in_cycle = 0
    try:
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            msg = bus.recv(min(left, 0.1))
            if msg is None or msg.is_error_frame or msg.is_extended_id or msg.is_fd:
                continue
            data = bytes(msg.data)
            bits = exact_frame_bits(msg.arbitration_id, data)
            frames, nominal, exact = frames + 1, nominal + frame_bits(len(data))[0], exact + bits
            if msg.arbitration_id == 0x080:
                if syncs:
                    cycle_bits.append(in_cycle)
                syncs.append(msg.timestamp)
                in_cycle = 0
            in_cycle += bits  # a cycle: its SYNC and the frames until the next SYNC
    finally:
        bus.shutdown()
    bitrate = cfg.can.bitrate
    out = {
        "seconds": seconds,
        "frames": frames,
        "bits": exact,
        "load": round(exact / (seconds * bitrate), 6),
        "nominal_load": round(nominal / (seconds * bitrate), 6),
        "syncs": len(syncs),
        "cycle_ms": None,
        "cycle_bits_mean": None,
        "cycle_bits_max": None,
        "cycle_share_max": None,
    }
    if len(syncs) >= 2:
        period_ms = 1000 * statistics.median(b - a for a, b in itertools.pairwise(syncs))
        out |= {
            "cycle_ms": round(period_ms, 4),
            "cycle_bits_mean": round(statistics.fmean(cycle_bits), 1),
            "cycle_bits_max": max(cycle_bits),
            "cycle_share_max": round(1000 * max(cycle_bits) / bitrate / period_ms, 6),
        }
    return out


def text(d: dict) -> str:
    c = d["computed"]
    lines = [
        f"computed ({c['layout']} PDO layout, {c['axes']} axes, {c['cycle_ms']:g} ms cycle, "
        f"{c['bitrate']} bit/s):",
        f"  {c['nominal_bits']} bits nominal, {c['worst_bits']} worst case = {c['worst_ms']:.3f} ms: "
        f"{100 * c['nominal_share']:.1f}% nominal, {100 * c['worst_share']:.1f}% worst case "
        f"(limit {100 * c['max_share']:.0f}%, {'fits' if c['fits'] else 'does NOT fit'}; "
        f"shortest cycle {c['min_cycle_ms']:.3f} ms)",
    ]
    m = d.get("measured")
    if m:
        lines.append(
            f"measured over {m['seconds']:g} s: {m['frames']} frames, {m['bits']} bits: "
            f"load {100 * m['load']:.1f}% ({100 * m['nominal_load']:.1f}% without stuff bits)"
        )
        if m["cycle_ms"] is not None:
            lines.append(
                f"  {m['syncs']} SYNCs, cycle {m['cycle_ms']:.3f} ms: {m['cycle_bits_mean']:.0f} bits "
                f"per cycle on average, busiest {m['cycle_bits_max']} bits = "
                f"{100 * m['cycle_share_max']:.1f}% of the cycle"
            )
        else:
            lines.append("  no SYNC on the bus: no cycle to compare")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    from gateway.busload import bus_load
    from gateway.config import AXIS_NAMES
    from gateway.master.layout import layout_of

    if args.measure is not None and args.measure <= 0:
        raise CliError(f"--measure must be > 0 s, not {args.measure:g}")
    cfg = bus_config_of(args)
    load = bus_load(layout_of(cfg), len(AXIS_NAMES), cfg.cycle_ms, cfg.can.bitrate)
    out = {"computed": load.as_dict(cfg.gateway.max_bus_load)}
    if args.measure is not None:
        out["measured"] = measure(cfg, args.measure)
    emit(out, args.json, text)
    return 0
