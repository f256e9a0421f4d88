"""`cellgate sdo read|write NODE INDEX[:SUB] [VALUE]`: one object of a drive over SDO, by the EDS.

Names and types come from the drive EDS; the value is in the object's unit (counts, counts/s, ms),
with the axis's unit beside it where the object is in counts; a write of a counts object also takes
the axis's unit (`2.5mm`). An SDO abort is printed with its CiA 301 meaning (exit 2).
"""

from __future__ import annotations

import argparse

from ..common import CliError, add_bus, add_config, add_json, bus_config_of, emit, subcommand
from ..nodes import (
    Session,
    add_timeout,
    axis_of,
    in_units,
    node_label,
    parse_value,
    resolve_node,
    resolve_object,
    var_name,
)


def register(sub: argparse._SubParsersAction) -> None:
    p = subcommand(
        sub,
        "sdo",
        "read or write one object of a drive over SDO",
        "cellgate sdo read 2 0x1000 --config config/cell.yaml --json\n"
        "  cellgate sdo write X 0x6065 0.5mm --bus socketcan:vcan0",
        description="Read or write one object of a drive over SDO. NODE: node id or axis name; "
        "INDEX[:SUB]: index in hex (0x6064, 607D:2) or the EDS name; VALUE in the object's unit "
        "(counts objects also take the axis unit: 0.5mm, 2deg).",
    )
    p.add_argument("action", choices=("read", "write"))
    p.add_argument("node", metavar="NODE")
    p.add_argument("object", metavar="INDEX[:SUB]")
    p.add_argument("value", nargs="?", metavar="VALUE", help="the value to write (write only)")
    add_config(p)
    add_bus(p)
    add_json(p)
    add_timeout(p)
    p.set_defaults(func=run)


def text(d: dict) -> str:
    where = f"node {d['node']}" + (f" ({d['axis']})" if d.get("axis") else "")
    value = d["value"]
    shown = f"{value} (0x{value:X})" if isinstance(value, int) and d.get("meaning") else str(value)
    line = f"{where} 0x{d['index']:04X}:{d['sub']:02X} {d['name']} = {shown}"
    if d.get("unit"):
        line += f" {d['unit']}"
    if "axis_value" in d:
        line += f" ({d['axis_value']:.6g} {d['axis_unit']})"
    if d.get("meaning"):
        line += f": {d['meaning']}"
    return line


def run(args: argparse.Namespace) -> int:
    cfg = bus_config_of(args)
    node = resolve_node(cfg, args.node)
    if (args.action == "write") != (args.value is not None):
        raise CliError(
            "sdo write takes NODE INDEX[:SUB] VALUE" if args.value is None else "sdo read takes no VALUE"
        )
    with Session(cfg, args.timeout or cfg.gateway.sdo_timeout_s) as session:
        var = resolve_object(session.od, args.object)
        what = f"{node_label(cfg, node)} 0x{var.index:04X}:{var.subindex:02X} {var.name}"
        if args.action == "write":
            if not var.writable:
                raise CliError(f"{what} is read-only ({var.access_type})")
            session.write(node, var, parse_value(cfg, node, var, args.value))
        elif not var.readable:
            raise CliError(f"{what} is write-only")
        value = session.read(node, var)
    out = {
        "node": node,
        "axis": axis_of(cfg, node),
        "index": var.index,
        "sub": var.subindex,
        "name": var_name(var),
        **in_units(cfg, node, var, value),
    }
    emit(out, args.json, text)
    return 0
