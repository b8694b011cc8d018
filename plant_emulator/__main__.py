"""`python -m plant_emulator`: the plant emulator as a CAN bus process (see process.py)."""
from __future__ import annotations

import sys

from hil.bus import proc_main, process_parser


def build_parser():
    p = process_parser(
        "python -m plant_emulator",
        "X80 plant emulator on a CAN bus: publishes encoder, current, status and truth frames "
        "(hil/x80hil.dbc), applies motor commands, watchdog 100 ms.",
        clock_help="lockstep: one period per Step frame; realtime: one period per Ts of wall time")
    p.add_argument("--command-wait", type=float, default=None,
                   help="lockstep: seconds a Step waits for its commands (default 0.5)")
    return p


def run(args, bus, sc) -> dict:
    from hil import wire
    from plant_emulator.process import COMMAND_WAIT_S, PlantShell
    wire.database()        # load the DBC before the run starts
    wait = COMMAND_WAIT_S if args.command_wait is None else args.command_wait
    shell = PlantShell(sc, bus, clock=args.clock, command_wait=wait, autostart=args.autostart)
    return shell.run()


def main(argv=None) -> int:
    return proc_main("plant_emulator", build_parser(), run, argv,
                     filters=("HilControl", "Step", "MotorCmdLeft", "MotorCmdRight", "FirmwareStatus"))


if __name__ == "__main__":
    sys.exit(main())
