"""Helpers shared by the subcommands: the --config option, output, and errors."""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from typing import Any

from gateway.config import DEFAULT_CONFIG, CellConfig, load_config
from gateway.errors import CellgateError


class CliError(CellgateError):
    """A user-facing error: printed as one line, exit status 2."""


def add_config(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config", "-c", metavar="CFG", default=None, help=f"cell config YAML (default: {DEFAULT_CONFIG})"
    )


def inherit(child: argparse.ArgumentParser, *dests: str) -> None:
    """Options that a command and its subcommand both take: given before the subcommand
    (`cellgate laser --config CFG serve`), they keep their value (argparse would let the
    subcommand's default overwrite it)."""
    for action in child._actions:  # set_defaults would put SUPPRESS itself into the namespace
        if action.dest in dests:
            action.default = argparse.SUPPRESS


def add_json(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON object on stdout")


def config_of(args: argparse.Namespace) -> CellConfig:
    return load_config(args.config)


def finite_float(text: str) -> float:
    """argparse type: a finite float (NaN and infinity are refused, never passed on)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"must be finite: {text!r}")
    return value


def integer(text: str) -> int:
    try:
        return int(text, 0)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None


def emit(obj: dict[str, Any], as_json: bool, text: Callable[[dict[str, Any]], str]) -> None:
    """Print `obj` as one JSON object, or as the readable text `text(obj)`."""
    if as_json:
        json.dump(obj, sys.stdout, allow_nan=False)
        sys.stdout.write("\n")
    else:
        sys.stdout.write(text(obj).rstrip("\n") + "\n")


def table(rows: Sequence[Sequence[Any]], header: Sequence[str]) -> str:
    """A plain aligned text table."""
    cells = [[str(c) for c in header]] + [[str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = [
        "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(r, widths))) for r in cells
    ]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def bus_spec(text: str) -> tuple[str, str]:
    """argparse type of --bus: IFACE:CHANNEL, e.g. socketcan:vcan0."""
    from gateway.config.bus import BUS_INTERFACES

    iface, sep, channel = text.partition(":")
    if not sep or iface not in BUS_INTERFACES or not channel:
        raise argparse.ArgumentTypeError(
            f"--bus takes INTERFACE:CHANNEL ({', '.join(BUS_INTERFACES)}), not {text!r}"
        )
    return iface, channel


def add_bus(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--bus",
        type=bus_spec,
        metavar="IFACE:CHANNEL",
        help="override the config's can: e.g. socketcan:vcan0",
    )


def bus_config_of(args: argparse.Namespace, **overrides: Any) -> CellConfig:
    """The config with the --bus override (and any other section overrides) applied."""
    if getattr(args, "bus", None):
        overrides["can"] = {"interface": args.bus[0], "channel": args.bus[1]}
    return load_config(args.config, overrides=overrides or None)


def subcommand(
    sub: argparse._SubParsersAction, name: str, help: str, example: str, description: str = ""
) -> argparse.ArgumentParser:
    """A subcommand parser whose --help ends with an example command line."""
    return sub.add_parser(
        name,
        help=help,
        description=description or help[:1].upper() + help[1:] + ".",
        epilog=f"example:\n  {example}",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )


@contextlib.contextmanager
def stop_on_signals() -> Iterator[threading.Event]:
    """An Event set by SIGINT or SIGTERM while the block runs (a clean stop, exit 0), then the
    previous handlers back. Outside the main thread no handler can be set: the Event stays unset."""
    stop = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
