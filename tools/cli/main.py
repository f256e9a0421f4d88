"""`cellgate` entry point: builds the parser from the subcommand registry and maps errors to exit 2."""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

from gateway.errors import CellgateError

from . import commands


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="cellgate",
        description="Motion-controller gateway of an aircraft engine assembly cell.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        importlib.import_module(f"{commands.__name__}.{info.name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (CellgateError, ValueError, OSError) as exc:
        # every cellgate error, and the bad values and files the libraries below refuse: one line, exit 2
        print(f"cellgate {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
