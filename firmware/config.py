"""What the board is flashed with (`FirmwareConfig`), the command modes, and the interface every
controller implements (`Controller`). Pure: the firmware image loader (firmware/image.py) builds
the config from files; the core only reads it."""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from .supervisor import SupervisorLimits

# The command modes as the motor command frame carries them (the DBC's VAL_ table of
# MotorCmd*.Mode; tests/test_layers.py ties the two together).
MODE_VOLTAGE = 0
MODE_CURRENT = 1

# The most control periods one step may span (feedback lost in between). The Kalman filter
# replays each lost period, so this bounds the step's worst case at MAX_PERIODS filter updates per
# motor. Beyond it the estimators start again from the new reading. 8 periods (160 ms at 20 ms)
# is more than the shell's stale-feedback timeout (100 ms in real time), which stops the loop first.
MAX_PERIODS = 8


@dataclass(frozen=True)
class FirmwareConfig:
    """What the board is flashed with: sensor scalings, period, limits and controller settings."""
    ts: float
    counts_per_rev: int
    encoder_modulus: int
    wheel_radius: float
    adc_counts_per_amp: float
    voltage_limit: float          # the controller's output range is +-voltage_limit (V)
    speed_ref: float              # ground speed setpoint (m/s)
    open_loop_voltage: float = 3.0
    pid_kp: float = 10.0          # V per wheel rad/s
    pid_ki: float = 0.7           # V per wheel rad
    pid_kd: float = 0.01          # V*s per wheel rad/s
    # DMC (firmware/dmc.py): the checked gain-table document (tools/gains.py) and the terrain map
    # as data: inner segment boundaries in encoder counts along the path, road torque per motor
    # per segment (N*m, v > 0); preview speed in m/s (None: speed_ref).
    gain_table: dict[str, Any] | None = None
    terrain_ends_counts: tuple[int, ...] = ()
    terrain_torque: tuple[float, ...] = ()
    dmc_preview_speed: float | None = None
    # eco (firmware/eco.py): the checked eco table document (tools/eco_table.py).
    eco_table: dict[str, Any] | None = None
    # Kalman filter constants (tools/kalman_design.py); None: count-difference speed.
    kalman: dict[str, Any] | None = None
    current_limit: float = 5.6    # A, the current-mode setpoint range (the ADC's full scale)
    # The safety supervisor's limits (firmware/supervisor.py); None: no supervisor.
    supervisor: SupervisorLimits | None = None

    @property
    def counts_per_meter(self) -> float:
        return self.counts_per_rev / (2.0 * math.pi * self.wheel_radius)


class Controller(Protocol):
    """A controller as the core calls it, once per motor and step: speed in Q16 wheel rad/s,
    signed current in Q16 A, distance in encoder counts along the path, `periods` the control
    periods since the previous step (more than one after lost feedback: the controllers that
    keep time, eco and the identification schedule, count them; the others need not); returns
    the setpoint in Q16 V (mode MODE_VOLTAGE) or Q16 A (MODE_CURRENT). Firmware controllers are integer-only;
    host-side ones (tools/mpc_qp.py) implement the same protocol."""
    mode: int

    def update(self, motor: int, speed_q: int, current_q: int, distance_counts: int, periods: int = 1) -> int: ...


ControllerFactory = Callable[[FirmwareConfig], Controller]
