"""`cellgate drive NODE [--watch] [--json]`: one drive's CiA 402 state, mode, position and last error.

Read over SDO (statusword 0x6041, mode display 0x6061, position actual 0x6064, following error
actual 0x60F4, error code 0x603F, error register 0x1001), the NMT state from the node's heartbeat.
While the daemon runs, the drive's TPDOs are on the bus: the statusword and the position then come
from the latest TPDO (the gateway's configured PDO layout), fresher than an SDO round trip.
"""

from __future__ import annotations

import argparse
import json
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
    subcommand,
)
from ..nodes import Session, add_timeout, axis_of, in_units, resolve_node

_SDO = {
    "statusword": 0x6041,
    "mode": 0x6061,
    "position": 0x6064,
    "following_error": 0x60F4,
    "error_code": 0x603F,
    "error_register": 0x1001,
}
_PDO_FIELDS = {"Statusword": "statusword", "Position actual value": "position"}


def register(sub: argparse._SubParsersAction) -> None:
    p = subcommand(
        sub,
        "drive",
        "one drive's CiA 402 state, mode, position, following error and last error",
        "cellgate drive X --config config/cell.yaml --json\n  cellgate drive 2 --watch --bus socketcan:vcan0",
    )
    p.add_argument("node", metavar="NODE", help="node id or axis name")
    add_config(p)
    add_bus(p)
    add_json(p)
    p.add_argument("--watch", action="store_true", help="keep printing, one line (or JSON object) per sample")
    p.add_argument(
        "--interval", type=finite_float, default=0.5, metavar="S", help="--watch period, s (default 0.5)"
    )
    p.add_argument("--count", type=integer, metavar="N", help="with --watch: stop after N samples")
    add_timeout(p)
    p.set_defaults(func=run)


class _Pdos:
    """The latest statusword and position of one node from its TPDOs, decoded by the PDO layout."""

    def __init__(self, cfg, node: int):
        from gateway.master.decode import Decoder

        self.decoder, self.node, self.values = Decoder(cfg), node, {}

    def __call__(self, msg) -> None:
        can_id = msg.arbitration_id
        if can_id & 0x7F == self.node and can_id & 0x780 in (0x180, 0x280, 0x380, 0x480):
            fields = self.decoder.decode(can_id, bytes(msg.data)).get("fields")
            if isinstance(fields, dict):
                for name, key in _PDO_FIELDS.items():
                    if isinstance(fields.get(name), int):
                        self.values[key] = fields[name]


def sample(session: Session, node: int, pdos: _Pdos) -> dict:
    from gateway.master import drive_state
    from gateway.master.decode import MODES, emcy_meaning

    od, cfg = session.od, session.cfg
    raw = {key: session.read(node, od[index]) for key, index in _SDO.items()}
    source = {"statusword": "sdo", "position": "sdo"}
    for key, value in pdos.values.items():
        raw[key], source[key] = value, "pdo"
    code = raw["error_code"]
    history = session.read(node, od[0x1003][0])  # newest first: sub 1 outlives a fault reset
    last = session.read(node, od[0x1003][1]) & 0xFFFF if history else 0
    return {
        "node": node,
        "axis": axis_of(cfg, node),
        "nmt": session.state(node),
        "state": drive_state(raw["statusword"]),
        "statusword": raw["statusword"],
        "mode": raw["mode"],
        "mode_name": MODES.get(raw["mode"], "unsupported mode"),
        "position": in_units(cfg, node, od[0x6064], raw["position"]),
        "following_error": in_units(cfg, node, od[0x60F4], raw["following_error"]),
        "error": {"code": f"0x{code:04X}", "meaning": emcy_meaning(code)},
        "last_error": {"code": f"0x{last:04X}", "meaning": emcy_meaning(last)} if history else None,
        "error_register": raw["error_register"],
        "source": source,
    }


def _quantity(q: dict) -> str:
    if "axis_value" in q:
        return f"{q['axis_value']:.4f} {q['axis_unit']} ({q['value']} counts)"
    return f"{q['value']} {q.get('unit', '')}".rstrip()


def text(d: dict) -> str:
    return (
        f"{node_label_of(d)}: {d['state']} (statusword 0x{d['statusword']:04X}), NMT {d['nmt'] or '?'}\n"
        f"mode {d['mode']} ({d['mode_name']})\n"
        f"position {_quantity(d['position'])} [{d['source']['position']}]\n"
        f"following error {_quantity(d['following_error'])}\n"
        f"error {d['error']['code']}: {d['error']['meaning']} (error register 0x{d['error_register']:02X})\n"
        + (
            f"last error {d['last_error']['code']}: {d['last_error']['meaning']}"
            if d["last_error"]
            else "no error in the history (0x1003)"
        )
    )


def line(d: dict) -> str:
    return (
        f"{node_label_of(d)} {d['state']} mode {d['mode']} position {_quantity(d['position'])} "
        f"f.error {_quantity(d['following_error'])} error {d['error']['code']} [{d['source']['position']}]"
    )


def node_label_of(d: dict) -> str:
    return f"node {d['node']}" + (f" ({d['axis']})" if d["axis"] else "")


def run(args: argparse.Namespace) -> int:
    if args.interval <= 0:
        raise CliError(f"--interval must be > 0 s, not {args.interval:g}")
    cfg = bus_config_of(args)
    node = resolve_node(cfg, args.node)
    timeout = args.timeout or cfg.gateway.sdo_timeout_s
    with Session(cfg, timeout) as session:
        pdos = _Pdos(cfg, node)
        session.watchers.append(pdos)
        # the heartbeat tells the NMT state; wait for one, but not longer than a heartbeat period or so
        session.wait_any_heartbeat(node, time.monotonic() + max(timeout, 0.3))
        if not args.watch:
            emit(sample(session, node, pdos), args.json, text)
            return 0
        n = 0
        try:
            while args.count is None or n < args.count:
                d = sample(session, node, pdos)
                sys.stdout.write((json.dumps(d) if args.json else line(d)) + "\n")
                sys.stdout.flush()
                n += 1
                time.sleep(args.interval)
        except BrokenPipeError:
            sys.stderr.close()
    return 0
