"""The firmware's safety supervisor: latching checks once per motor and period, in integers.

Pure, preallocated, C semantics (firmware/fixedpoint.py), like the core that calls it after the
estimator and before the controller. Each check latches its own fault bit; a latched fault makes
the core drive zero output on both motors until the firmware is restarted (a board reset), and
the shell reports the bits in its heartbeat (FirmwareStatus.Err*, hil/bus/x80hil.dbc).

  over-current  the current ADC at or above `overcurrent_adc` for `overcurrent_periods` periods in
                a row (the ADC clips at its full scale, so the threshold sits just below it: a
                current the sensor cannot measure any more, or a sensor stuck at full scale);
  stall         |command| >= `stall_fraction` of the command range (the voltage limit, or the
                current limit of a current-mode drive) for `stall_periods` periods in a row
                while the wheel's mean speed over them is at most `stall_speed` (a wheel blocked,
                or an encoder that stopped counting);
  runaway       |speed| above `runaway_speed`, once: faster than the motor could turn at the
                battery's voltage with margin, so the speed is a sensor fault or the robot is falling;
  estimator     the Kalman filter's innovations, as a running mean of their magnitude (an
                exponential average over 2**INNOVATION_SHIFT periods), above
                `innovation_counts` (encoder) or `innovation_amps` (current ADC): the sensors no
                longer agree with the filter's model (an encoder jump or a stuck or noisy ADC).

The limits come with the firmware image (config.json; hil/flash.py derives them from the robot
parameters); a limit of 0 disables its check.
"""
from __future__ import annotations

from dataclasses import dataclass

from .fixedpoint import div_trunc, to_q

FAULT_OVERCURRENT = 1
FAULT_STALL = 2
FAULT_RUNAWAY = 4
FAULT_ESTIMATOR = 8
# Bit -> the heartbeat's error signal (hil/bus/x80hil.dbc FirmwareStatus).
FAULT_SIGNALS = ((FAULT_OVERCURRENT, "ErrOverCurrent"), (FAULT_STALL, "ErrStall"),
                 (FAULT_RUNAWAY, "ErrRunaway"), (FAULT_ESTIMATOR, "ErrEstimator"))
INNOVATION_SHIFT = 6            # running mean over about 64 periods (1.3 s at 20 ms)


@dataclass(frozen=True)
class SupervisorLimits:
    overcurrent_adc: int            # ADC counts
    overcurrent_periods: int
    stall_fraction: float           # of the command range
    stall_speed: float              # wheel rad/s
    stall_periods: int
    runaway_speed: float            # wheel rad/s
    innovation_counts: float        # encoder counts, running mean of |innovation|
    innovation_amps: float          # A, running mean of |innovation|


class Supervisor:
    def __init__(self, limits: SupervisorLimits, command_limit_q: int):
        """command_limit_q: the core's output range, Q16 V or A."""
        self.limits = limits
        self.stall_q = div_trunc(command_limit_q * to_q(limits.stall_fraction), 1 << 16)
        self.stall_speed_q = to_q(limits.stall_speed)
        self.runaway_q = to_q(limits.runaway_speed)
        self.innov_p_limit_q = to_q(limits.innovation_counts)
        self.innov_i_limit_q = to_q(limits.innovation_amps)
        self.faults = 0                         # latched bits, both motors
        self.motor_faults = [0, 0]              # the bits each motor raised
        self.overcurrent_run = [0, 0]           # periods in a row over the limit
        self.stall_run = [0, 0]                 # periods of the current window
        self.stall_travel = [0, 0]              # Q16 sum of the speeds over it
        self.innov_p = [0, 0]                   # Q16 running means of |innovation|
        self.innov_i = [0, 0]

    def check(self, motor: int, speed_q: int, command_q: int, adc: int,
              innovation_p_q: int, innovation_i_q: int, periods: int = 1) -> int:
        """One motor's checks for the `periods` control periods since the last call (more than
        one when feedback was lost; the readings stand for all of them), `command_q` the command
        applied over them; returns the latched bits of both motors."""
        lim = self.limits
        bits = 0
        if lim.overcurrent_adc > 0:
            self.overcurrent_run[motor] = self.overcurrent_run[motor] + periods if adc >= lim.overcurrent_adc else 0
            if self.overcurrent_run[motor] >= lim.overcurrent_periods:
                bits |= FAULT_OVERCURRENT
        if self.stall_q > 0:
            if abs(command_q) >= self.stall_q:
                # The mean speed over a window of stall_periods with the command high all along:
                # a count-difference speed flickers between 0 and one count per period.
                self.stall_run[motor] += periods
                self.stall_travel[motor] += speed_q * periods      # int64 on the board
                if self.stall_run[motor] >= lim.stall_periods:
                    if abs(self.stall_travel[motor]) <= self.stall_speed_q * lim.stall_periods:
                        bits |= FAULT_STALL
                    self.stall_run[motor] = self.stall_travel[motor] = 0
            else:
                self.stall_run[motor] = self.stall_travel[motor] = 0
        if self.runaway_q > 0 and abs(speed_q) > self.runaway_q:
            bits |= FAULT_RUNAWAY
        mp = self.innov_p[motor]
        mp += div_trunc(abs(innovation_p_q) - mp, 1 << INNOVATION_SHIFT)
        mi = self.innov_i[motor]
        mi += div_trunc(abs(innovation_i_q) - mi, 1 << INNOVATION_SHIFT)
        self.innov_p[motor], self.innov_i[motor] = mp, mi
        if (self.innov_p_limit_q > 0 and mp > self.innov_p_limit_q) or (
                self.innov_i_limit_q > 0 and mi > self.innov_i_limit_q):
            bits |= FAULT_ESTIMATOR
        self.motor_faults[motor] |= bits
        self.faults |= bits
        return self.faults
