"""The `x80hil` command. Each subcommand lives in the module that does the work and registers
itself here through `add_parsers(subparsers)`; errors the user can fix print one line and exit 2."""
from __future__ import annotations

import argparse
import sys

from tools import gains

from . import commands, hil_run

COMMAND_MODULES = [commands, hil_run, gains]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="x80hil",
        description="Hardware-in-the-loop emulation of the Dr Robot X80 drive: offline and CAN bus "
                    "runs of open-loop, PID and predictive controllers across terrain, and DMC "
                    "gain-table generation.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMAND_MODULES:
        module.add_parsers(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args) or 0
    except KeyboardInterrupt:
        print("x80hil: interrupted", file=sys.stderr)
        return 130
    except (ValueError, OSError) as exc:   # bad input, unwritable output: one line
        print(f"x80hil {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
