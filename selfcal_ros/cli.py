"""`selfcal <command>`: one CLI. Each command lives in `selfcal_ros/commands/<name>.py` with `register(subparsers)`
that adds its parser and sets `func(args) -> int`; commands are discovered, so adding one touches no other file."""
from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

from selfcal_ros import commands
from selfcal_ros.errors import UserError


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="selfcal", description="selfcal_ros tools: data, training, replay, demo.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name):
        importlib.import_module(f"{commands.__name__}.{info.name}").register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UserError as e:
        print(f"selfcal {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
