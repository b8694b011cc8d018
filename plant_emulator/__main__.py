"""`python -m plant_emulator`: the plant emulator as a CAN bus process (see process.py)."""
from __future__ import annotations

import sys

from hil.bus import proc_main


def build_parser():
    import argparse

    from hil.bus import add_bus_args, add_run_spec_args
    p = argparse.ArgumentParser(
        prog="python -m plant_emulator",
        description="X80 plant emulator on a CAN bus: publishes encoder, current, status and truth "
                    "frames (hil/x80hil.dbc), applies motor commands, watchdog 100 ms.")
    add_bus_args(p, required=True)
    add_run_spec_args(p)
    p.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep",
                   help="lockstep: one period per Step frame; realtime: one period per Ts of wall time")
    p.add_argument("--autostart", action="store_true", help="start at once instead of on a START frame")
    p.add_argument("--command-wait", type=float, default=None,
                   help="lockstep: seconds a Step waits for its commands (default 0.5)")
    p.add_argument("--stats", default=None, help="write run statistics (JSON) here on exit")
    return p


def run(args, bus, sc) -> dict:
    from hil import wire  # noqa: F401 - load the DBC before the run starts
    from plant_emulator.process import COMMAND_WAIT_S, PlantShell
    wire.database()
    wait = COMMAND_WAIT_S if args.command_wait is None else args.command_wait
    shell = PlantShell(sc, bus, clock=args.clock, command_wait=wait, autostart=args.autostart)
    return shell.run()


def main(argv=None) -> int:
    return proc_main("plant_emulator", build_parser(), run, argv,
                     filters=("HilControl", "Step", "MotorCmdLeft", "MotorCmdRight", "FirmwareStatus"))


if __name__ == "__main__":
    sys.exit(main())
