"""PID speed controller in Q16.16 fixed point.

Acts on wheel angular speed in rad/s and outputs armature voltage in V, so the paper's gains read
Kp = 10 V per rad/s, Ki = 0.7 V per rad, Kd = 0.01 V*s per rad/s. (On the motor shaft speed
those gains would make the 50 Hz loop unstable: the motor's speed gain is ~49 rad/s per V and its
time constant 0.13 s, so Kp*gain*Ts/tau >> 2; on the wheel speed, 50 times slower, the loop is
stable.)

Discrete form per period Ts, error e = r - y:
    integ = clamp(integ + (Ki*Ts)*e, u_min, u_max)      (anti-windup: the integral term is bounded
                                                         by the output range)
    u     = clamp(Kp*e + integ + (Kd/Ts)*(e - e_prev), u_min, u_max)
The first update has no derivative kick (e_prev = e). All state is three integers.
"""
from __future__ import annotations

from .fixedpoint import INT32_MAX, INT32_MIN, Q, to_q

HALF = 1 << (Q - 1)


class PidQ16:
    def __init__(self, kp: float, ki: float, kd: float, ts: float, u_min: float, u_max: float):
        if ts <= 0:
            raise ValueError("ts must be > 0")
        if u_min >= u_max:
            raise ValueError("u_min must be < u_max")
        self.kp_q = to_q(kp)
        self.ki_ts_q = to_q(ki * ts)
        self.kd_ts_q = to_q(kd / ts)
        self.u_min_q = to_q(u_min)
        self.u_max_q = to_q(u_max)
        self.integ_q = 0
        self.prev_err_q = 0
        self.started = False

    def reset(self) -> None:
        self.integ_q = 0
        self.prev_err_q = 0
        self.started = False

    def update(self, ref_q: int, meas_q: int) -> int:
        # mul_q, clamp and sat32 of firmware/fixedpoint.py written out: this runs every period
        # for each motor, and CPython's calls cost more than the arithmetic.
        lo, hi = self.u_min_q, self.u_max_q
        err = ref_q - meas_q
        err = INT32_MAX if err > INT32_MAX else INT32_MIN if err < INT32_MIN else err
        if not self.started:
            self.prev_err_q = err
            self.started = True
        integ = self.integ_q + ((self.ki_ts_q * err + HALF) >> Q)
        self.integ_q = integ = lo if integ < lo else hi if integ > hi else integ
        u = ((self.kp_q * err + HALF) >> Q) + integ + ((self.kd_ts_q * (err - self.prev_err_q) + HALF) >> Q)
        self.prev_err_q = err
        return lo if u < lo else hi if u > hi else u
