"""The firmware control core: one fixed-rate step from sensor readings to motor commands.

Pure: no I/O, no clock, no allocation after construction. The I/O shells (CAN, later serial)
read the sensors, call `step` once per period and send what it returns.

Per motor: the estimator turns the encoder counter and the current ADC into wheel speed (Q16
rad/s) and the signed armature current (Q16 A); then the selected controller computes the
setpoint (Q16 V in voltage mode, Q16 A in current mode).

Estimators: the Kalman filter (firmware/kalman.py, constants from tools/kalman_design.py) when
the config carries its constants and the drive is voltage-commanded (its model takes the applied
voltage as input); otherwise the count difference per period, with the ADC's magnitude signed like
the previous command (right for a current-commanded drive, whose inner loop tracks the command's
sign; wrong for a voltage drive while it regenerates, which is one reason the filter is the default).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from .encoder import EncoderOdometry, counter_delta
from .fixedpoint import clamp, floor_q, to_q
from .kalman import KalmanQ16
from .pid import PidQ16

MODE_VOLTAGE = 0
MODE_CURRENT = 1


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
    gain_table: dict | None = None
    terrain_ends_counts: tuple = ()
    terrain_torque: tuple = ()
    dmc_preview_speed: float | None = None
    # Kalman filter constants (tools/kalman_design.py); None: count-difference speed.
    kalman: dict | None = None
    current_limit: float = 5.6    # A, the current-mode setpoint range (the ADC's full scale)

    @property
    def counts_per_meter(self) -> float:
        return self.counts_per_rev / (2.0 * math.pi * self.wheel_radius)


class OpenLoop:
    """Constant armature voltage: the paper's open-loop case."""
    mode = MODE_VOLTAGE

    def __init__(self, config: FirmwareConfig):
        lim = floor_q(config.voltage_limit)
        self.u_q = clamp(to_q(config.open_loop_voltage), -lim, lim)

    def update(self, motor: int, speed_q: int, current_q: int, distance_counts: int) -> int:
        return self.u_q


class PidSpeed:
    """The paper's PID speed loop on each wheel, setpoint the constant reference speed."""
    mode = MODE_VOLTAGE

    def __init__(self, config: FirmwareConfig):
        lim = config.voltage_limit
        self.ref_q = to_q(config.speed_ref / config.wheel_radius)
        self.loops = tuple(PidQ16(config.pid_kp, config.pid_ki, config.pid_kd, config.ts, -lim, lim)
                           for _ in range(2))

    def update(self, motor: int, speed_q: int, current_q: int, distance_counts: int) -> int:
        return self.loops[motor].update(self.ref_q, speed_q)


# Controller classes: built from a FirmwareConfig, each has a class attribute `mode` and
# `update(motor, speed_q, current_q, distance_counts) -> setpoint_q` (speed Q16 wheel rad/s,
# signed current Q16 A, distance in encoder counts along the path, setpoint Q16 V or A by `mode`).
CONTROLLERS = {"open-loop": OpenLoop, "pid": PidSpeed}

from .dmc import DmcCurrent, DmcVoltage  # noqa: E402  (dmc does not import core)

CONTROLLERS.update({"dmc-voltage": DmcVoltage, "dmc-current": DmcCurrent})


class FirmwareCore:
    def __init__(self, config: FirmwareConfig, controller):
        """controller: a name in CONTROLLERS, or an object with `mode` and `update` (e.g. a
        host-side controller such as tools/mpc_qp.py)."""
        if isinstance(controller, str):
            if controller not in CONTROLLERS:
                raise ValueError(f"unknown controller {controller!r}; choose from {', '.join(CONTROLLERS)}")
            controller = CONTROLLERS[controller](config)
        self.config = config
        self.controller = controller
        self.mode = self.controller.mode
        if config.kalman is not None and self.mode == MODE_VOLTAGE:
            self.kalman = tuple(KalmanQ16(config.kalman, ts=config.ts) for _ in range(2))
            self.odometry = None
        else:
            self.kalman = None
            self.odometry = tuple(EncoderOdometry(config.counts_per_rev, config.encoder_modulus, config.ts)
                                  for _ in range(2))
        self.amps_per_count_q = to_q(1.0 / config.adc_counts_per_amp)
        self.limit_q = floor_q(config.voltage_limit if self.mode == MODE_VOLTAGE else config.current_limit)
        self.speed_q = [0, 0]
        self.current_q = [0, 0]
        self.command_q = [0, 0]

    def step(self, counts: tuple[int, int], adc: tuple[int, int], periods: int = 1) -> list[int]:
        """One control period: sensor readings in, the two setpoints (Q16, unit by `mode`) out.
        `periods` is the number of control periods since the previous step: more than one when
        feedback frames were lost, and the estimators then account for the time that passed."""
        if periods < 1:
            raise ValueError(f"periods must be >= 1, got {periods}")
        if self.kalman is not None:
            for m in (0, 1):   # command_q still holds the voltage applied since the last step
                kf = self.kalman[m]
                if periods > 1 and kf.last is not None:
                    # The lost periods: the counter's advance shared out evenly, the same ADC
                    # reading, the command held.
                    start = kf.last
                    delta = counter_delta(counts[m], start, self.config.encoder_modulus)
                    for i in range(1, periods):
                        kf.update((start + delta * i // periods) % self.config.encoder_modulus,
                                  adc[m], self.command_q[m])
                self.speed_q[m], self.current_q[m] = kf.update(counts[m], adc[m], self.command_q[m])
            wheels = self.kalman
        else:
            for m in (0, 1):
                self.speed_q[m] = self.odometry[m].update(counts[m], periods)
                magnitude = adc[m] * self.amps_per_count_q
                self.current_q[m] = -magnitude if self.command_q[m] < 0 else magnitude
            wheels = self.odometry
        # Distance along the path: the mean of both wheels, in encoder counts.
        distance = (wheels[0].total + wheels[1].total) // 2
        for m in (0, 1):
            u = self.controller.update(m, self.speed_q[m], self.current_q[m], distance)
            self.command_q[m] = clamp(u, -self.limit_q, self.limit_q)
        return self.command_q
