"""A run's settings (`Scenario`) and how they are built from names: a controller or a preset, a
terrain name or file, a parameter file and overrides. The firmware image and the plant setup a
scenario flashes are built from it in hil/flash.py."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

from plant_emulator.params import ParamsError, RobotParams, load_params
from plant_emulator.terrain import Terrain, TerrainError, load_terrain

from .controllers import CONTROLLERS
from .errors import InputError
from .presets import PRESETS

# The paper: a 14 s run sampled at Ts = 20 ms.
DEFAULT_TS = 0.02
DEFAULT_DURATION = 14.0
# The paper does not give its speed setpoint. 0.35 m/s crosses the 4.3 m ditch well within the
# 14 s at the paper's PID gains (the level sections at the setpoint, the uphill somewhat slower).
DEFAULT_SPEED_REF = 0.35
DEFAULT_OPEN_LOOP_VOLTAGE = 3.0
MAX_DURATION = 3600.0          # an hour of 20 ms periods: a longer run is a typo
# The predictive controllers' voltage range, eq 13.
PREDICTIVE_VOLTAGE_LIMIT = 4.3
ESTIMATORS = ("kalman", "difference")


@dataclass(frozen=True)
class Scenario:
    controller: str
    terrain: Terrain
    params: RobotParams
    seed: int = 0
    duration: float = DEFAULT_DURATION
    ts: float = DEFAULT_TS
    speed_ref: float = DEFAULT_SPEED_REF
    open_loop_voltage: float = DEFAULT_OPEN_LOOP_VOLTAGE
    controller_options: dict[str, Any] = field(default_factory=dict)
    estimator: str = "kalman"      # or "difference": the raw count difference per period
    pid_gains: tuple[float, float, float] = (10.0, 0.7, 0.01)   # the paper's Kp, Ki, Kd (wheel rad/s)
    command_delay: float = 0.0     # s after the sample instant that a command takes effect (Kalman model)
    label: str = ""                # the preset's name, or the controller's
    deadline: float | None = None  # s, eco's arrival deadline; None: the run's duration

    @property
    def arrival_deadline(self) -> float:
        """When eco must be across: `deadline`, else the end of the run."""
        return self.n_steps * self.ts if self.deadline is None else self.deadline

    @property
    def n_steps(self) -> int:
        return int(round(self.duration / self.ts))

    @property
    def predictive(self) -> bool:
        return CONTROLLERS[self.controller].predictive

    @property
    def table(self) -> str | None:
        """The table a predictive controller is flashed with ("gains" or "eco"); None: none."""
        return CONTROLLERS[self.controller].table if self.predictive else None

    @property
    def voltage_limit(self) -> float:
        if self.predictive:
            return min(PREDICTIVE_VOLTAGE_LIMIT, self.params.battery_voltage)
        return self.params.battery_voltage


def make_scenario(controller: str, terrain: str = "ditch", params: str | None = None,
                  overrides: dict[str, float] | None = None, **kw: Any) -> Scenario:
    """Build a scenario from command-line style names: a controller, a terrain name or file, a
    parameter file and parameter overrides; the other Scenario fields by keyword (None: the
    default). InputError names anything that is wrong."""
    if controller not in CONTROLLERS:
        raise InputError(f"unknown controller {controller!r}; choose from {', '.join(CONTROLLERS)}")
    missing = CONTROLLERS[controller].missing()
    if missing is not None:
        raise InputError(f"{controller} needs an optional dependency: {missing}")
    unknown = set(kw) - {f for f in Scenario.__dataclass_fields__} - {"controller", "terrain", "params"}
    if unknown:
        raise InputError(f"unknown scenario setting {sorted(unknown)[0]!r}")
    ts = kw.get("ts") or DEFAULT_TS
    duration = kw.get("duration")
    if duration is not None and not (math.isfinite(duration) and round(duration / ts) >= 1):
        raise InputError(f"duration must be a finite number of seconds, at least one control period "
                         f"({ts:g} s), got {duration}")
    if duration is not None and duration > MAX_DURATION:
        raise InputError(f"duration must be at most {MAX_DURATION:g} s, got {duration:g}")
    speed = kw.get("speed_ref")
    if speed is not None and not (math.isfinite(speed) and speed > 0):
        raise InputError(f"speed setpoint must be > 0 m/s, got {speed}")
    seed = kw.get("seed")
    if seed is not None and (isinstance(seed, bool) or not isinstance(seed, int) or seed < 0):
        raise InputError(f"seed must be a whole number >= 0, got {seed!r}")
    voltage = kw.get("open_loop_voltage")
    if voltage is not None and not math.isfinite(voltage):
        raise InputError(f"open-loop voltage must be a finite number of volts, got {voltage}")
    deadline = kw.get("deadline")
    if deadline is not None and not (math.isfinite(deadline) and deadline > 0):
        raise InputError(f"deadline must be a positive number of seconds, got {deadline}")
    if kw.get("estimator") not in (None, *ESTIMATORS):
        raise InputError(f"unknown estimator {kw['estimator']!r}; choose from {', '.join(ESTIMATORS)}")
    kw = {k: v for k, v in kw.items() if v is not None}
    kw.setdefault("label", controller)
    try:
        return Scenario(controller=controller, terrain=load_terrain(terrain),
                        params=load_params(params, overrides), **kw)
    except (ParamsError, TerrainError) as exc:
        raise InputError(str(exc)) from None


def preset_scenario(name: str, **kw: Any) -> Scenario:
    """The scenario of a preset: its controller and settings; a preset's own settings win over
    the keywords (so a table's rows stay what they say)."""
    if name not in PRESETS:
        raise InputError(f"unknown preset {name!r}; choose from {', '.join(PRESETS)} (x80hil presets)")
    p = PRESETS[name]
    return make_scenario(p.controller, **{**kw, **p.options, "label": p.name})
