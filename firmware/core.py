"""The firmware control core: one fixed-rate step from sensor readings to motor commands.

Pure: no I/O, no clock, no allocation after construction. The I/O shells (CAN now, later serial)
read the sensors, call `step` once per period and send what it returns.

Per motor: the estimator turns the encoder counter and the current ADC into wheel speed (Q16
rad/s) and the signed armature current (Q16 A); then the controller computes the setpoint (Q16 V
in voltage mode, Q16 A in current mode).

Estimators: the Kalman filter (firmware/kalman.py, constants from tools/kalman_design.py) when
the config carries its constants, of the model for the drive's mode: the applied voltage as its
input for a voltage-commanded drive, the measured current (signed by the command the inner loop
tracks) for a current-commanded one; otherwise the count difference per period, with the ADC's
magnitude signed like the previous command (right for a current-commanded drive, whose inner
loop tracks the command's sign, except where it saturates; wrong for a voltage drive while it
regenerates, which is one reason the filter is the default).

Integer arithmetic with C semantics throughout (firmware/fixedpoint.py: `div_trunc`,
`wrap_counter`), so the step transcribes line for line to C.
"""
from __future__ import annotations

from .config import MAX_PERIODS, MODE_VOLTAGE, Controller, FirmwareConfig
from .encoder import EncoderOdometry, counter_delta
from .fixedpoint import clamp, div_trunc, floor_q, to_q, wrap_counter
from .kalman import KalmanCurrentQ16, KalmanQ16, make_filter
from .supervisor import Supervisor


class FirmwareCore:
    def __init__(self, config: FirmwareConfig, controller: Controller):
        """controller: a firmware controller (firmware.controllers.make_controller) or a
        host-side one implementing the same `Controller` protocol."""
        self.config = config
        self.controller = controller
        self.mode = controller.mode
        self.kalman: tuple[KalmanQ16 | KalmanCurrentQ16, KalmanQ16 | KalmanCurrentQ16] | None = None
        self.odometry: tuple[EncoderOdometry, EncoderOdometry] | None = None
        if config.kalman is not None:
            model = "voltage" if self.mode == MODE_VOLTAGE else "current"
            if config.kalman.get("model") != model:
                raise ValueError(f"the Kalman constants are for the {config.kalman.get('model')!r} "
                                 f"model; this controller commands the {model}")
            # The third argument of each update is then the setpoint the drive ran on: V or A.
            self.kalman = (make_filter(config.kalman, ts=config.ts), make_filter(config.kalman, ts=config.ts))
        else:
            self.odometry = (EncoderOdometry(config.counts_per_rev, config.encoder_modulus, config.ts),
                             EncoderOdometry(config.counts_per_rev, config.encoder_modulus, config.ts))
        self.modulus = config.encoder_modulus
        self.amps_per_count_q = to_q(1.0 / config.adc_counts_per_amp)
        self.limit_q = floor_q(config.voltage_limit if self.mode == MODE_VOLTAGE else config.current_limit)
        self.speed_q = [0, 0]
        self.current_q = [0, 0]
        self.command_q = [0, 0]
        self.restarts = 0          # estimator restarts after gaps of more than MAX_PERIODS
        self.supervisor = None if config.supervisor is None else Supervisor(config.supervisor, self.limit_q)
        self.fault_step = -1       # the step (count of calls) at which the supervisor latched
        self.steps = 0

    @property
    def faults(self) -> int:
        """The supervisor's latched fault bits (firmware/supervisor.py); 0: none."""
        return 0 if self.supervisor is None else self.supervisor.faults

    def step(self, counts: tuple[int, int], adc: tuple[int, int], periods: int = 1,
             applied: tuple[int, int] | None = None) -> tuple[int, int]:
        """One control period: sensor readings in, the two setpoints (Q16, unit by `mode`) out.
        `periods` is the number of control periods since the previous step: more than one when
        feedback frames were lost, and the estimators then account for the time that passed (at
        most MAX_PERIODS; a longer gap restarts the Kalman filters from this reading).
        `applied`: the setpoints the drive really ran on over the period that just ended, when
        the drive says (a late command leaves the previous one applied, a coasting motor 0);
        None: the last setpoints this step returned."""
        if periods < 1:
            raise ValueError(f"periods must be >= 1, got {periods}")
        elapsed = periods                # for the controller: a filter restart below resets `periods`
        if applied is not None:
            self.command_q[0], self.command_q[1] = applied
        if self.kalman is not None:
            if periods > MAX_PERIODS:
                self.restarts += 1
                for kf in self.kalman:
                    kf.reset()
                periods = 1
            for m in (0, 1):   # command_q still holds the setpoint applied since the last step
                kf = self.kalman[m]
                if periods > 1 and kf.last is not None:
                    # The lost periods: the counter's advance shared out evenly, the same ADC
                    # reading, the command held.
                    start = kf.last
                    delta = counter_delta(counts[m], start, self.modulus)
                    for i in range(1, periods):
                        kf.update(wrap_counter(start + div_trunc(delta * i, periods), self.modulus),
                                  adc[m], self.command_q[m])
                self.speed_q[m], self.current_q[m] = kf.update(counts[m], adc[m], self.command_q[m])
            distance = div_trunc(self.kalman[0].total + self.kalman[1].total, 2)
        else:
            assert self.odometry is not None
            for m in (0, 1):
                self.speed_q[m] = self.odometry[m].update(counts[m], periods)
                magnitude = adc[m] * self.amps_per_count_q
                self.current_q[m] = -magnitude if self.command_q[m] < 0 else magnitude
            # Distance along the path: the mean of both wheels, in encoder counts.
            distance = div_trunc(self.odometry[0].total + self.odometry[1].total, 2)
        self.steps += 1
        if self.supervisor is not None and self.supervise(adc, periods):
            self.command_q[0] = self.command_q[1] = 0
            return 0, 0
        for m in (0, 1):
            u = self.controller.update(m, self.speed_q[m], self.current_q[m], distance, elapsed)
            self.command_q[m] = clamp(u, -self.limit_q, self.limit_q)
        return self.command_q[0], self.command_q[1]

    def supervise(self, adc: tuple[int, int], periods: int = 1) -> int:
        """The supervisor's checks on both motors; returns the latched fault bits (non-zero: the
        output is zero from this step on)."""
        assert self.supervisor is not None
        already = self.supervisor.faults
        faults = 0
        for m in (0, 1):
            kf = None if self.kalman is None else self.kalman[m]
            faults = self.supervisor.check(m, self.speed_q[m], self.command_q[m], adc[m],
                                           0 if kf is None else kf.innovation_p,
                                           0 if kf is None else kf.innovation_i, periods)
        if faults and not already:
            self.fault_step = self.steps - 1
        return faults
