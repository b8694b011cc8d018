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

from .fixedpoint import clamp, mul_q, sat32, to_q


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
        err = sat32(ref_q - meas_q)
        if not self.started:
            self.prev_err_q = err
            self.started = True
        self.integ_q = clamp(self.integ_q + mul_q(self.ki_ts_q, err), self.u_min_q, self.u_max_q)
        deriv = mul_q(self.kd_ts_q, sat32(err - self.prev_err_q))
        self.prev_err_q = err
        return clamp(sat32(mul_q(self.kp_q, err) + self.integ_q + deriv), self.u_min_q, self.u_max_q)
