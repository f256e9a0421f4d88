"""`cellgate scan [--json]`: the CANopen nodes on the bus, like a CANopen master's boot scan.

For --listen seconds it collects heartbeats and boot-up messages and, at the start, sends an SDO
upload request of 0x1000 to every node id 1..127 at once (the usual SDO ping). Every node that
answers or sends a heartbeat is listed: its device type 0x1000, device name 0x1008 and identity
0x1018 read over SDO, its NMT state from its last heartbeat. A stopped node answers no SDO: it is
listed from its heartbeat alone.
"""

from __future__ import annotations

import argparse
import struct
import time

from ..common import (
    CliError,
    add_bus,
    add_config,
    add_json,
    bus_config_of,
    emit,
    finite_float,
    subcommand,
    table,
)
from ..nodes import Session, add_timeout, axis_of

SDO_REQUEST, SDO_RESPONSE = 0x600, 0x580
_UPLOAD_1000 = bytes([0x40, 0x00, 0x10, 0x00, 0, 0, 0, 0])
_IDENTITY = ("vendor_id", "product_code", "revision", "serial")


def register(sub: argparse._SubParsersAction) -> None:
    p = subcommand(
        sub,
        "scan",
        "list the CANopen nodes on the bus (heartbeat and SDO ping, then 0x1000, 0x1008, 0x1018)",
        "cellgate scan --config config/cell.yaml --bus socketcan:vcan0 --json",
    )
    add_config(p)
    add_bus(p)
    add_json(p)
    p.add_argument(
        "--listen",
        type=finite_float,
        default=1.0,
        metavar="S",
        help="collect heartbeats and answers, s (default 1)",
    )
    add_timeout(p)
    p.set_defaults(func=run)


def text(d: dict) -> str:
    if not d["nodes"]:
        return "no node answered"
    rows = [
        (
            n["id"],
            n["axis"] or "",
            n["state"] or "?",
            "" if n["device_type"] is None else f"0x{n['device_type']:08X} {n['profile']}",
            n["name"] or "",
        )
        for n in d["nodes"]
    ]
    return table(rows, ("id", "axis", "state", "device type", "name"))


def run(args: argparse.Namespace) -> int:
    if args.listen <= 0:
        raise CliError(f"--listen must be > 0 s, not {args.listen:g}")
    cfg = bus_config_of(args)
    device_types: dict[int, int | None] = {}

    def on_frame(msg) -> None:
        node = msg.arbitration_id - SDO_RESPONSE
        if 0 < node < 0x80 and len(msg.data) == 8 and msg.data[1:4] == _UPLOAD_1000[1:4]:
            expedited = msg.data[0] & 0xE2 == 0x42  # initiate upload response, expedited
            device_types[node] = struct.unpack_from("<I", msg.data, 4)[0] if expedited else None

    with Session(cfg, args.timeout or cfg.gateway.sdo_timeout_s) as session:
        session.watchers.append(on_frame)
        for node in range(1, 0x80):
            session.send(SDO_REQUEST + node, _UPLOAD_1000)
        time.sleep(args.listen)
        session.watchers.remove(on_frame)
        nodes = []
        for node in sorted(set(device_types) | set(session.heartbeats)):
            nodes.append(_describe(session, node, node in device_types, device_types.get(node)))
    emit({"nodes": nodes}, args.json, text)
    return 0


def _describe(session: Session, node: int, answered: bool, dtype: int | None) -> dict:
    from gateway.master.decode import device_type

    out = {
        "id": node,
        "axis": axis_of(session.cfg, node),
        "device_type": dtype,
        "profile": None if dtype is None else device_type(dtype),
        "name": None,
        "state": session.state(node),
        "sdo": answered,
    }
    if node == session.cfg.gateway.node_id and not answered:
        out["name"] = "cellgate gateway (heartbeat producer)"
    if answered:
        od = session.od
        out["name"] = _try(session, node, od[0x1008])
        for key, sub in zip(_IDENTITY, range(1, 5)):
            out[key] = _try(session, node, od[0x1018][sub])
    return out


def _try(session: Session, node: int, var):
    try:
        return session.read(node, var)
    except CliError:
        return None  # an optional object the node lacks (abort) or did not answer in time
