"""A run's settings, and the firmware configuration flashed for it."""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache

from firmware.core import FirmwareConfig
from plant_emulator.params import RobotParams, load_params
from plant_emulator.terrain import Terrain, load_terrain

from .options import DEFAULT_DURATION, DEFAULT_SPEED_REF, ESTIMATORS
from tools import mpc_qp  # noqa: F401  (registers the host-side "mpc-qp" controller)
from tools.gains import firmware_fields
from tools.kalman_design import design as design_kalman

# The paper: a 14 s run sampled at Ts = 20 ms.
DEFAULT_TS = 0.02
DEFAULT_OPEN_LOOP_VOLTAGE = 3.0
# The predictive controllers (gain tables, tools/gains.py) and their voltage range, eq 13.
PREDICTIVE = ("dmc-voltage", "dmc-current", "mpc-qp")
PREDICTIVE_VOLTAGE_LIMIT = 4.3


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
    controller_options: dict = field(default_factory=dict)
    estimator: str = "kalman"      # or "difference": the raw count difference per period

    @property
    def n_steps(self) -> int:
        return int(round(self.duration / self.ts))

    @property
    def voltage_limit(self) -> float:
        if self.controller in PREDICTIVE:
            return min(PREDICTIVE_VOLTAGE_LIMIT, self.params.battery_voltage)
        return self.params.battery_voltage

    def firmware_config(self) -> FirmwareConfig:
        p = self.params
        return FirmwareConfig(
            ts=self.ts, counts_per_rev=p.encoder_counts_per_rev, encoder_modulus=p.encoder_modulus,
            wheel_radius=p.wheel_radius, adc_counts_per_amp=p.current_adc_counts_per_amp,
            voltage_limit=self.voltage_limit, speed_ref=self.speed_ref,
            open_loop_voltage=self.open_loop_voltage,
            kalman=kalman_constants(p, self.ts) if self.estimator == "kalman" else None,
            current_limit=p.current_adc_full_scale / p.current_adc_counts_per_amp,
            **(firmware_fields(p, self.terrain, self.controller, self.ts, self.controller_options)
               if self.controller in PREDICTIVE else {}))


@lru_cache(maxsize=8)
def kalman_constants(params: RobotParams, ts: float) -> dict:
    """The filter's fixed-point constants for these parameters (designed once per set)."""
    return design_kalman(params, ts).constants


def make_scenario(controller: str, terrain: str = "ditch", params: str | None = None,
                  overrides: dict[str, float] | None = None, **kw) -> Scenario:
    """Build a scenario from command-line style names: terrain name or file, parameter file and
    parameter overrides."""
    ts = kw.get("ts") or DEFAULT_TS
    duration = kw.get("duration")
    if duration is not None and not (math.isfinite(duration) and round(duration / ts) >= 1):
        raise ValueError(f"duration must be a finite number of seconds, at least one control period "
                         f"({ts:g} s), got {duration}")
    speed = kw.get("speed_ref")
    if speed is not None and not (math.isfinite(speed) and speed > 0):
        raise ValueError(f"speed setpoint must be > 0 m/s, got {speed}")
    if kw.get("estimator") not in (None, *ESTIMATORS):
        raise ValueError(f"unknown estimator {kw['estimator']!r}; choose from {', '.join(ESTIMATORS)}")
    kw = {k: v for k, v in kw.items() if v is not None}
    return Scenario(controller=controller, terrain=load_terrain(terrain), params=load_params(params, overrides), **kw)
