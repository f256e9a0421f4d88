"""`cellgate nmt start|stop|preop|reset|reset-comm NODE|all`: an NMT command, confirmed by heartbeat.

After the command the node's next heartbeat must show the state it asked for (a reset: the boot-up
message, then pre-operational) within --timeout; `--no-wait` only sends it. A stopped node answers
no SDO and sends no PDO until `nmt start` or `nmt preop`.
"""

from __future__ import annotations

import argparse
import time

from ..common import CliError, add_bus, add_config, add_json, bus_config_of, emit, finite_float, subcommand
from ..nodes import Session, axis_of, node_label, resolve_node

# command -> (NMT command specifier, heartbeat states that confirm it)
COMMANDS = {
    "start": (0x01, (0x05,)),
    "stop": (0x02, (0x04,)),
    "preop": (0x80, (0x7F,)),
    "reset": (0x81, (0x00, 0x7F)),
    "reset-comm": (0x82, (0x00, 0x7F)),
}


def register(sub: argparse._SubParsersAction) -> None:
    p = subcommand(
        sub,
        "nmt",
        "send an NMT command to one node or all, and confirm it from the heartbeat",
        "cellgate nmt stop 2 --config config/cell.yaml\n  cellgate nmt start all --bus socketcan:vcan0",
    )
    p.add_argument("verb", choices=tuple(COMMANDS), metavar="|".join(COMMANDS))
    p.add_argument("node", metavar="NODE|all", help="node id, axis name, or all")
    add_config(p)
    add_bus(p)
    add_json(p)
    p.add_argument(
        "--timeout",
        type=finite_float,
        default=1.0,
        metavar="S",
        help="wait for the confirming heartbeat, s (default 1)",
    )
    p.add_argument("--no-wait", action="store_true", help="send the command only")
    p.set_defaults(func=run)


def text(d: dict) -> str:
    return "\n".join(f"{n['label']}: {n['state'] or 'sent'}" for n in d["nodes"])


def run(args: argparse.Namespace) -> int:
    from gateway.master.decode import NMT_STATES

    cfg = bus_config_of(args)
    nodes = [cfg.axes[n].node_id for n in cfg.axes] if args.node == "all" else [resolve_node(cfg, args.node)]
    cs, confirm = COMMANDS[args.verb]
    with Session(cfg, args.timeout) as session:
        sent = time.monotonic()
        session.send(0, bytes([cs, 0 if args.node == "all" else nodes[0]]))
        states = {}
        for node in nodes:
            if args.no_wait:
                states[node] = None
                continue
            after = sent
            for state in confirm:  # a reset: the boot-up message, then a pre-operational heartbeat
                after = session.wait_heartbeat(node, state, after, sent + args.timeout)
                if after is None:
                    last = session.state(node)
                    seen = f"its last heartbeat says {last}" if last else "no heartbeat from it"
                    raise CliError(
                        f"nmt {args.verb}: no {NMT_STATES[state]} from {node_label(cfg, node)} "
                        f"within {args.timeout:g} s ({seen})"
                    )
            states[node] = NMT_STATES[confirm[-1]]
    out = {
        "command": args.verb,
        "nodes": [
            {"id": n, "axis": axis_of(cfg, n), "label": node_label(cfg, n), "state": s}
            for n, s in states.items()
        ],
    }
    emit(out, args.json, text)
    return 0
