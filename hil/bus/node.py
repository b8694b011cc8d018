"""What the two bus processes (`python -m firmware`, `python -m plant_emulator`) share around
their shells: the command line (the bus, the clock, --autostart, --stats) and `node_main`, which
loads the node's input files, opens the bus, runs the shell and reports.

Exit codes: 0 done, 1 the run failed (RunFailed), 2 bad input (InputError: a file, an option, the
bus), 143 terminated. A bug is not caught: its traceback goes to stderr, which the runner shows.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import sys
from collections.abc import Callable
from types import FrameType
from typing import Any, TypeVar

import can

from ..errors import InputError, RunFailed, Terminated
from ..files import write_atomic
from ..helpformat import DefaultsHelpFormatter
from . import wire
from .config import BusConfigError, add_bus_args, config_from_args, open_bus, shutdown_bus

Loaded = TypeVar("Loaded")


REALTIME_PRIORITY = 10          # SCHED_FIFO priority: above every normal process, far below the kernel's


def realtime_scheduling() -> dict[str, Any]:
    """A real-time node asks Linux for SCHED_FIFO (granted to root or with CAP_SYS_NICE); what was
    in effect goes into its statistics. The loops sleep in `recv` between periods, so a FIFO
    process takes the CPU only for its work."""
    if not hasattr(os, "sched_setscheduler"):      # not Linux
        return {"policy": "the platform's default", "refused": "no SCHED_FIFO on this platform", "cpus": None}
    policy = "SCHED_OTHER"
    why = None
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(REALTIME_PRIORITY))
        policy = f"SCHED_FIFO {REALTIME_PRIORITY}"
    except OSError as exc:
        why = f"SCHED_FIFO refused: {exc}"
    return {"policy": policy, "refused": why, "cpus": sorted(os.sched_getaffinity(0))}


def node_parser(prog: str, description: str, clock_help: str) -> argparse.ArgumentParser:
    """The bus processes' common options; the caller adds what it loads (its input files)."""
    p = argparse.ArgumentParser(prog=prog, description=description,
                                formatter_class=DefaultsHelpFormatter)
    add_bus_args(p, required=True)
    p.add_argument("--clock", choices=tuple(wire.CLOCKS), default="lockstep", help=clock_help)
    p.add_argument("--autostart", action="store_true", help="start at once instead of on a START frame")
    p.add_argument("--stats", default=None, help="write run statistics (JSON) here on exit")
    return p


def raise_interrupt(signum: int, frame: FrameType | None) -> None:
    """A signal handler (SIGTERM) that unwinds like Ctrl-C, so `finally` blocks clean up."""
    raise Terminated


def node_main(prog: str, parser: argparse.ArgumentParser,
              load: Callable[[argparse.Namespace], Loaded],
              run: Callable[[argparse.Namespace, can.BusABC, Loaded], dict[str, Any]],
              argv: list[str] | None = None, filters: tuple[str, ...] = ()) -> int:
    """Parse, `load(args)` the node's inputs, open the bus (server-side filters on a remote
    bus), `run(args, bus, loaded) -> stats`, write --stats, close."""
    args = parser.parse_args(argv)
    try:
        loaded = load(args)
        cfg = config_from_args(args)
        if cfg is None:
            raise BusConfigError("needs -i/--interface and -c/--channel")
    except InputError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    signal.signal(signal.SIGTERM, raise_interrupt)
    scheduler = realtime_scheduling() if args.clock == "realtime" else None
    bus = None
    stats: dict[str, Any] = {}
    code = 1                     # until the run returns: a bug propagates with its traceback
    try:
        bus = open_bus(cfg, wire.filters(*filters) if filters else None, retries=5.0)
        stats = run(args, bus, loaded)
        code = 0
    except KeyboardInterrupt:
        code = 143
    except InputError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        code = 2
    except RunFailed as exc:
        print(f"{prog}: run failed: {exc}", file=sys.stderr)
        code = 1
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        shutdown_bus(bus)
        if args.stats:
            # The top-level packages this process loaded: what it really depends on at run time.
            packages = sorted({name.partition(".")[0] for name in sys.modules if not name.startswith("_")})
            try:
                write_atomic(args.stats, json.dumps({**stats, "exit_code": code, "packages": packages,
                                                     "scheduler": scheduler}))
            except OSError as exc:
                print(f"{prog}: error: cannot write --stats: {exc}", file=sys.stderr)
                code = code or 1
    return code
