"""The scenario as command-line options, one definition for `sim`, `hil`, `flash`, `compare` and
`demo`: which run (`--controller` or `--preset`), and the scenario options."""
from __future__ import annotations

import argparse
from typing import Any

from plant_emulator.params import ParamsError, parse_overrides
from plant_emulator.terrain import shipped_names

from .controllers import CONTROLLERS
from .errors import InputError
from .presets import PRESETS
from .scenario import DEFAULT_DURATION, DEFAULT_SPEED_REF, ESTIMATORS, Scenario, make_scenario, preset_scenario


def add_run_choice(p: argparse.ArgumentParser) -> None:
    """--controller C or --preset P: exactly one."""
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--controller", metavar="C",
                   help=f"a controller with its default settings: {', '.join(CONTROLLERS)}")
    g.add_argument("--preset", metavar="P",
                   help=f"a named run, as a row of compare/demo (x80hil presets): {', '.join(PRESETS)}")


def add_scenario_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--terrain", default="ditch",
                   help=f"a shipped terrain ({', '.join(shipped_names())}) or a JSON terrain file")
    p.add_argument("--params", default=None,
                   help="robot parameter file (none: the built-in X80 set; x80hil params lists it)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one robot parameter, e.g. --set mass=4.0 (repeatable; x80hil params "
                        "lists the keys)")
    p.add_argument("--seed", type=int, default=0, help="seed of every random source")
    p.add_argument("--duration", type=float, default=DEFAULT_DURATION, help="seconds to run")
    p.add_argument("--deadline", type=float, default=None,
                   help="eco: arrive at the finish line by this many seconds (default: --duration)")
    p.add_argument("--speed-ref", type=float, default=DEFAULT_SPEED_REF,
                   help="ground speed setpoint, m/s (a preset's own setpoint wins)")
    p.add_argument("--estimator", default="kalman", choices=ESTIMATORS,
                   help="firmware speed/current estimator: the Kalman filter or the raw encoder "
                        "count difference per period")


def scenario_args(args: argparse.Namespace) -> dict[str, Any]:
    try:
        overrides = parse_overrides(list(args.set or []))
    except ParamsError as exc:
        raise InputError(str(exc)) from None
    return {"terrain": args.terrain, "params": args.params, "overrides": overrides or None,
            "seed": args.seed, "duration": args.duration, "speed_ref": args.speed_ref,
            "estimator": args.estimator, "deadline": getattr(args, "deadline", None)}


def scenario_from_args(args: argparse.Namespace, preset: str | None = None, **extra: Any) -> Scenario:
    """The scenario of a command line: `preset` (else --preset, else --controller)."""
    kw = {**scenario_args(args), **extra}
    name = preset or getattr(args, "preset", None)
    if name is not None:
        return preset_scenario(name, **kw)
    return make_scenario(args.controller, **kw)
