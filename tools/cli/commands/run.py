"""`cellgate run`: the gateway daemon (see gateway.daemon.main and config/cellgate.service)."""

from __future__ import annotations

import argparse

from ..common import CliError, add_config, config_of


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "run",
        help="the gateway daemon: CANopen master, real-time CSP loop, Zenoh commands and status",
        description="Boot and configure the drives, enable them and stream a target to every axis every "
        "cycle; commands on cell/<id>/gateway/cmd/<verb>, status on cell/<id>/gateway/status. "
        "Logs are JSON lines on stderr. SIGTERM: controlled stop, drives disabled, exit 0.",
    )
    add_config(p)
    p.add_argument(
        "--rt-priority",
        type=int,
        metavar="N",
        default=None,
        help="SCHED_FIFO priority of the loop thread (overrides gateway.rt_priority; 0 = off)",
    )
    p.add_argument(
        "--sim-drives",
        action="store_true",
        help="also run the simulated drives in this process (virtual bus only: the cell without CAN)",
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from gateway.config import load_config
    from gateway.daemon.main import run_daemon, setup_logging
    from gateway.master import MasterError

    cfg = config_of(args)
    if args.rt_priority is not None:
        if not 0 <= args.rt_priority <= 99:
            raise CliError(f"--rt-priority must be 0..99, got {args.rt_priority}")
        cfg = load_config(args.config, overrides={"gateway": {"rt_priority": args.rt_priority}})
    setup_logging()
    try:
        return run_daemon(cfg, drives=_sim_drives(cfg) if args.sim_drives else None)
    except (MasterError, TimeoutError) as exc:
        raise CliError(str(exc)) from None


def _sim_drives(cfg):
    """The simulated drives, running in this process on python-can's virtual bus."""
    from drives import DriveSet
    from gateway.canbus import open_bus

    if cfg.can.interface != "virtual":
        raise CliError(f"--sim-drives needs can.interface virtual, not {cfg.can.interface}")
    return DriveSet(cfg, open_bus(cfg.can)).start()
