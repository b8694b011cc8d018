"""The `x80hil` command. Each subcommand's module registers its parsers (`add_parsers`).

Exit codes: 0 done; 1 the run failed (RunFailed: a process died, the firmware faulted); 2 bad
input (InputError: one line naming the file, key or option); 130 interrupted (Ctrl-C), 143
terminated (SIGTERM). Anything else is a
bug and shows its traceback."""
from __future__ import annotations

import argparse
import sys

from tools import eco_table, gains, kalman_design

from . import cmd_deploy, cmd_faults, cmd_hil, cmd_identify, cmd_info, cmd_offline, cmd_optimum
from .errors import InputError, RunFailed, Terminated

COMMAND_MODULES = (cmd_hil, cmd_offline, cmd_deploy, cmd_identify, cmd_info, cmd_optimum, cmd_faults, gains,
                   kalman_design, eco_table)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="x80hil",
        description="Hardware-in-the-loop emulation of the Dr Robot X80 drive: offline and CAN bus "
                    "runs of open-loop, PID, predictive and energy-optimal (eco) controllers across "
                    "terrain, the energy bound they are held to, firmware images and their tables, "
                    "deployment to a PMS5005 board, parameter identification from logs, and a fault "
                    "campaign. `x80hil COMMAND --help` for each.")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for module in COMMAND_MODULES:
        module.add_parsers(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        code: int = args.func(args) or 0
        return code
    except Terminated:
        print("x80hil: terminated", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print("x80hil: interrupted", file=sys.stderr)
        return 130
    except InputError as exc:
        print(f"x80hil {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except RunFailed as exc:
        print(f"x80hil {args.command}: run failed: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
