"""The `rig` command line: one entry point, one module per subcommand.

Each module named in COMMANDS lives in this package and exposes
`register(subparsers)`, which adds its subcommand and sets `func` on the parser;
`func(args)` returns the process exit code.
"""
from __future__ import annotations

import argparse
import importlib
import sys

COMMANDS = ("sim", "demo", "sil", "tune", "emulate", "run", "report", "identify", "campaign")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rig",
        description="Rollover-prevention HIL rig: simulate, emulate, run, report.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMANDS:
        importlib.import_module(f"rig.cli.{name}_cmd").register(sub)
    return parser


class CliError(Exception):
    """A user-facing error: printed without a traceback, exit code 2."""


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except CliError as exc:
        print(f"rig {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
