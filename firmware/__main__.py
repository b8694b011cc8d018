"""`python -m firmware`: the motor-board firmware emulator as a CAN bus process (see can_shell.py)."""
from __future__ import annotations

import sys

from hil.bus import proc_main, process_parser


def build_parser():
    p = process_parser(
        "python -m firmware",
        "X80 motor-board firmware emulator on a CAN bus: reads encoder and current feedback, runs "
        "the fixed-point controller, sends motor commands (hil/x80hil.dbc).",
        clock_help="lockstep: one step per feedback; realtime: fixed-rate loop at Ts")
    p.add_argument("--stale", type=float, default=None,
                   help="seconds without fresh feedback before a fault (default 0.1 realtime, 1 lockstep)")
    return p


def run(args, bus, sc) -> dict:
    from firmware.can_shell import FirmwareShell
    from hil import wire
    wire.database()
    shell = FirmwareShell(sc, bus, clock=args.clock, stale_s=args.stale, autostart=args.autostart)
    return shell.run()


def main(argv=None) -> int:
    return proc_main("firmware", build_parser(), run, argv,
                     filters=("HilControl", "EncoderFeedback", "CurrentFeedback", "PlantStatus"))


if __name__ == "__main__":
    sys.exit(main())
