"""A run's scenario as command-line options: one definition shared by `x80hil sim/compare/hil/
demo` and the plant and firmware processes, so that the runner and both processes build the same
`hil.scenario.Scenario` from the same words (`RunSpec.cli_args` passes them on)."""
from __future__ import annotations

import json
from dataclasses import dataclass, field

DEFAULT_DURATION = 14.0    # the paper's run
# The paper does not give its speed setpoint. 0.35 m/s crosses the 4.3 m ditch well within the
# 14 s at the paper's PID gains (the level sections at the setpoint, the uphill somewhat slower).
DEFAULT_SPEED_REF = 0.35
ESTIMATORS = ("kalman", "difference")


def add_scenario_args(p) -> None:
    p.add_argument("--terrain", default="ditch", help="built-in terrain name (ditch) or a JSON terrain file")
    p.add_argument("--params", default=None, help="robot parameter file (default: the built-in X80 set)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one robot parameter, e.g. --set mass=4.0 (repeatable)")
    p.add_argument("--seed", type=int, default=0, help="seed of every random source (default 0)")
    p.add_argument("--duration", type=float, default=None, help=f"seconds to run (default {DEFAULT_DURATION:g})")
    p.add_argument("--speed-ref", type=float, default=None,
                   help=f"ground speed setpoint in m/s (default {DEFAULT_SPEED_REF:g})")
    p.add_argument("--estimator", default=None, choices=ESTIMATORS,
                   help="firmware speed/current estimator: the Kalman filter (default) or the raw "
                        "encoder count difference per period")


@dataclass(frozen=True)
class RunSpec:
    controller: str
    terrain: str = "ditch"
    params: str | None = None
    seed: int = 0
    duration: float | None = None
    speed_ref: float | None = None
    options: dict = field(default_factory=dict)   # further Scenario fields (hil.compare ENTRIES)
    overrides: dict = field(default_factory=dict)  # robot parameter overrides (--set KEY=VALUE)
    estimator: str | None = None

    def cli_args(self) -> list[str]:
        args = ["--controller", self.controller, "--terrain", self.terrain, "--seed", str(self.seed)]
        for flag, value in (("--params", self.params), ("--duration", self.duration),
                            ("--speed-ref", self.speed_ref), ("--estimator", self.estimator)):
            if value is not None:
                args += [flag, value if isinstance(value, str) else repr(value)]
        if self.options:
            args += ["--options", json.dumps(self.options)]
        for key, value in self.overrides.items():
            args += ["--set", f"{key}={value!r}"]
        return args

    def scenario(self):
        """The Scenario; ValueError (one line) for any bad input."""
        from firmware.core import CONTROLLERS   # noqa: PLC0415 - keep `import hil.options` light
        from plant_emulator.params import ParamsError
        from plant_emulator.terrain import TerrainError

        from .scenario import make_scenario
        if self.controller not in CONTROLLERS:
            raise ValueError(f"unknown controller {self.controller!r}; choose from {', '.join(CONTROLLERS)}")
        try:
            # An entry's own options win over the command line's (named tunings).
            return make_scenario(self.controller, terrain=self.terrain, params=self.params,
                                 overrides=dict(self.overrides) or None, seed=self.seed,
                                 **{"duration": self.duration, "speed_ref": self.speed_ref,
                                    "estimator": self.estimator, **self.options})
        except (ParamsError, TerrainError) as exc:
            raise ValueError(str(exc)) from None
        except TypeError as exc:
            raise ValueError(f"--options: {exc}") from None


def run_spec_from_args(args, controller: str | None = None, options: dict | None = None) -> RunSpec:
    """RunSpec from parsed options; `controller` and `options` default to --controller and
    --options (the bus processes take those on their command line)."""
    from plant_emulator.params import parse_overrides   # noqa: PLC0415

    if options is None:
        options = {}
        if getattr(args, "options", None):
            try:
                options = json.loads(args.options)
            except json.JSONDecodeError as exc:
                raise ValueError(f"--options: not valid JSON ({exc.msg})") from None
            if not isinstance(options, dict):
                raise ValueError("--options: expected a JSON object")
    return RunSpec(controller or args.controller, args.terrain, args.params, args.seed, args.duration,
                   args.speed_ref, dict(options), parse_overrides(list(args.set or [])), args.estimator)
