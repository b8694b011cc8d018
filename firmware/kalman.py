"""Per-motor steady-state Kalman filter in Q16.16 fixed point: wheel speed and signed armature
current from the quadrature counter and the current-magnitude ADC.

Designed offline by `tools/kalman_design.py` (model, noise, Riccati solution, error bound; its
docstring has the derivation); this module only runs the constant-gain recursion. Pure: no I/O,
no numpy, no allocation after construction, plain integer arithmetic with C99 int32/int64
semantics (see firmware/fixedpoint.py).

Why this state model
--------------------
At Ts = 20 ms the armature current is not a useful state: its time constant La/Ra = 0.45 ms makes
its discrete pole exp(-Ts*Ra/La) = 8e-20, so a current state would be an algebraic copy of the
voltage and speed with a numerically degenerate row, and the ADC does not even sample it: it
reports the MEAN current over the period (the plant's charge through the armature divided by Ts).
So the current is quasi-steady and enters only as a measurement, and the state is mechanical:

    x_k = [p_k, w_k, d_k, p_{k-1}, w_{k-1}]

wheel angle in counts, wheel speed, load torque as an equivalent armature current (T_load/Ka: a
random walk, because the road load is unknown to the firmware and steps at slope boundaries),
plus the previous period's angle and speed. The augmentation makes the mean-current measurement
exact and linear: integrating the armature equation over the period gives

    I_mean,k = cu1*u_{k-1} + cu2*u_{k-2} - cp*(p_k - p_{k-1}) + cw*(w_k - w_{k-1})

(back-emf of the mean speed, which is the position increment over Ts, plus the small inductive
terms, which matter when the voltage steps by volts from one period to the next). The counter
measures p with a quantisation variance of 1/12 count^2 (std 0.29 count) and the ADC measures
the position increment p_k - p_{k-1} with a std of (3 counts / 728) / cp = 0.044 count: the ADC
is a back-emf speed sensor seven times finer than the counter, and the encoder pins down the
absolute angle and the current's sign. The pair (F, H) is detectable: the only unobservable
direction is the copy w_{k-1} (with a trace of p_{k-1}), which the next prediction overwrites
(eigenvalue 0); on the observable part the noise-scaled observability matrix has a condition
number of 27. The steady-state error dynamics (I - K H) F have poles 0, 0, 0.28, 0.28 and 0.86,
the slow one a common offset of p and p_{k-1}: the absolute angle, which only the quantised counter
sees and the filter averages slowly; speed and current do not depend on it. A current state
(ZOH of the armature equation) would add a pole exp(-Ts*Ra/La) = 8e-20, a numerically degenerate
row that the ADC does not even sample. Without d the filter cannot follow the load steps: with d
nearly frozen (0.001 A per period) its speed RMS error on the ditch is 0.26 rad/s, no better than
the raw count difference, against 0.03 rad/s with the design's 0.1 A per period.

The ADC reads |I|; the sign comes from the filter itself (derivation in tools/kalman_design.py):
the sign of the current implied by the encoder increment when that is clearly away from zero or
the counter innovation shows a load step, else the maximum-likelihood branch under the
steady-state prior. (Taking the prior's sign alone locks the filter onto the mirror solution at
the downhill entry, where the current changes sign while the load steps.)

Per period (call `update` once per motor, after reading the sensors):
    update(raw_count, adc, u_prev_q) -> (wheel_speed_q16 rad/s, current_q16 A signed)
raw_count is the 16-bit counter as read (it wraps: the modular difference is used, as in
encoder.EncoderOdometry), adc the raw 12-bit reading, u_prev_q the voltage command (Q16 V)
applied over the period that just ended, i.e. the previous call's controller output as clamped.
The speed returned is the estimate at the sampling instant; the current is the estimate of the
mean current over the period that just ended (the quantity the ADC measures and the run record's
i_a column holds). A reading at the ADC's full scale is clipped: that period uses the encoder
alone with its own steady-state gain. The first call only initialises (at rest, angle at the
middle of the count) and returns (0, 0).

Q formats: states p, p_prev in Q16 counts relative to the last raw count (re-based each period,
so |p| < a few counts however far the robot drives: no unbounded angle is held), w, w_prev in Q16
wheel rad/s, d and currents in Q16 A, u in Q16 V; coefficients Q8.24 (int32); the ADC scale Q0.32.
Each sum of products is formed in int64 and shifted back with rounding; the design checks that
the |coefficients| of each sum add up to < 64 (2^30 in Q24), so with operands that are int32 or
the difference of two int32 (< 2^32) |sum| < 2^62: the int64 accumulator cannot overflow. Every
int32 result is saturated.
"""
from __future__ import annotations

from typing import Any

from .encoder import counter_delta
from .fixedpoint import INT32_MAX, INT32_MIN

FORMAT = "x80hil-kalman-2"
_STATES = 5
_KEYS = ("pw", "pd", "pu", "pv", "ww", "wd", "wu", "wv", "cu1", "cu2", "cp", "cw", "lam",
         *(f"k{i}{m}" for i in range(_STATES) for m in "pi"), *(f"e{i}p" for i in range(_STATES)))
_INTS = ("encoder_modulus", "adc_full_scale", "amps_per_count_q32", "adc_offset_q32",
         "sign_threshold_q16", "encoder_gate_q16", "q_coef", "q_signal", "q_adc")


class KalmanQ16:
    """One motor's filter. `constants` is the dict `tools.kalman_design.design(...).constants`
    (or its JSON file, loaded); with `ts` given, the design's period must match it."""

    def __init__(self, constants: dict[str, Any], ts: float | None = None):
        if not isinstance(constants, dict) or constants.get("format") != FORMAT:
            raise ValueError(f"Kalman constants must be a mapping of format {FORMAT!r}")
        if ts is not None and constants.get("ts") != ts:
            raise ValueError(f"Kalman constants were designed for Ts = {constants.get('ts')!r} s, "
                             f"the loop runs at {ts!r} s")
        for key in _INTS:
            v = constants.get(key)
            if isinstance(v, bool) or not isinstance(v, int):
                raise ValueError(f"Kalman constants: {key!r} must be an integer, got {v!r}")
        if (constants["q_coef"], constants["q_signal"], constants["q_adc"]) != (24, 16, 32):
            raise ValueError("Kalman constants: unsupported Q formats (expected Q24 coefficients, "
                             "Q16 signals, Q32 ADC scale)")
        coef = constants.get("coef_q24")
        if not isinstance(coef, dict):
            raise ValueError("Kalman constants: 'coef_q24' missing")
        for key in _KEYS:
            v = coef.get(key)
            if isinstance(v, bool) or not isinstance(v, int) or not INT32_MIN <= v <= INT32_MAX:
                raise ValueError(f"Kalman constants: coefficient {key!r} must be an int32, got {v!r}")
        modulus = constants["encoder_modulus"]
        if modulus < 256 or modulus & (modulus - 1):
            raise ValueError(f"Kalman constants: encoder_modulus {modulus} must be a power of two >= 256")
        self.modulus = modulus
        self.full_scale = constants["adc_full_scale"]
        self.apc = constants["amps_per_count_q32"]
        self.off = constants["adc_offset_q32"]
        self.thr = constants["sign_threshold_q16"]
        self.gate = constants["encoder_gate_q16"]
        if self.thr < 0 or self.gate < 0:
            raise ValueError("Kalman constants: sign_threshold_q16 and encoder_gate_q16 must be >= 0")
        # Model, measurement and gain coefficients (Q24) in one tuple: one unpack per update is
        # the cheapest way for CPython to bring them into local variables.
        self.model = tuple(coef[k] for k in ("pw", "pd", "pu", "pv", "ww", "wd", "wu", "wv",
                                             "cu1", "cu2", "cp", "cw", "lam"))
        self.gain = tuple(coef[f"k{i}{m}"] for i in range(_STATES) for m in "pi")
        self.gain_enc = tuple(coef[f"e{i}p"] for i in range(_STATES))
        self.reset()

    def reset(self) -> None:
        """Forget everything: the next update initialises again."""
        self.last: int | None = None      # raw counter value of the last update
        self.total = 0        # counts travelled since the first update (int32 on the board)
        self.p = self.pp = 0  # Q16 counts relative to `last`
        self.w = self.wp = 0  # Q16 wheel rad/s
        self.d = 0            # Q16 A, load torque / Ka
        self.u2 = 0           # Q16 V, the voltage of the period before the last
        self.current = 0      # Q16 A, last current estimate
        self.negative = False  # the sign chosen for the last ADC reading
        self.innovation_p = 0  # Q16 counts, the last counter innovation (for the supervisor)
        self.innovation_i = 0  # Q16 A, the last current innovation (0 while the ADC clips)

    def update(self, raw_count: int, adc: int, u_prev_q: int) -> tuple[int, int]:
        hi, lo = INT32_MAX, INT32_MIN
        if self.last is None:
            self.last = raw_count
            self.p = self.pp = 32768          # 0.5 count: the counter floors the angle
            self.w = self.wp = self.d = 0
            self.u2 = u_prev_q
            self.current = 0
            return 0, 0
        delta = counter_delta(raw_count, self.last, self.modulus)
        self.last = raw_count
        self.total += delta
        pw, pd, pu, pv, ww, wd, wu, wv, cu1, cu2, cp, cw, lam = self.model
        u = u_prev_q
        u2 = self.u2
        pp = self.p
        wp = self.w
        d = self.d
        # Predict: the position advance and the speed over the period (Q24 x Q16 -> Q16).
        dp = (pw * wp + pd * d + pu * u + pv * u2 + 8388608) >> 24
        if dp > hi: dp = hi
        elif dp < lo: dp = lo
        w = (ww * wp + wd * d + wu * u + wv * u2 + 8388608) >> 24
        if w > hi: w = hi
        elif w < lo: w = lo
        dw = w - wp
        if dw > hi: dw = hi
        elif dw < lo: dw = lo
        # Innovation of the counter: count + 0.5 relative to the last count, minus the predicted
        # angle pp + dp.
        e_p = (delta << 16) + 32768 - pp - dp
        if e_p > hi: e_p = hi
        elif e_p < lo: e_p = lo
        self.innovation_p = e_p
        self.innovation_i = 0
        if adc >= self.full_scale:
            # Clipped ADC: the encoder alone, with its own steady-state gain.
            k0, k1, k2, k3, k4 = self.gain_enc
            p = pp + dp + ((k0 * e_p + 8388608) >> 24)
            w += (k1 * e_p + 8388608) >> 24
            d += (k2 * e_p + 8388608) >> 24
            pp += (k3 * e_p + 8388608) >> 24
            wp += (k4 * e_p + 8388608) >> 24
        else:
            i_pred = (cu1 * u + cu2 * u2 - cp * dp + cw * dw + 8388608) >> 24
            if i_pred > hi: i_pred = hi
            elif i_pred < lo: i_pred = lo
            # Sign of |I|: the current the encoder implies, when clearly non-zero or when the
            # counter innovation shows a load step; else the maximum-likelihood branch under
            # the steady-state prior.
            s = i_pred - ((cp * e_p + 8388608) >> 24)
            if -self.thr <= s <= self.thr and -self.gate <= e_p <= self.gate:
                s = i_pred + ((lam * e_p + 8388608) >> 24)
            neg = self.negative = s < 0
            z = (adc * self.apc - self.off + 32768) >> 16
            e_i = (-z if neg else z) - i_pred
            if e_i > hi: e_i = hi
            elif e_i < lo: e_i = lo
            self.innovation_i = e_i
            k0p, k0i, k1p, k1i, k2p, k2i, k3p, k3i, k4p, k4i = self.gain
            p = pp + dp + ((k0p * e_p + k0i * e_i + 8388608) >> 24)
            w += (k1p * e_p + k1i * e_i + 8388608) >> 24
            d += (k2p * e_p + k2i * e_i + 8388608) >> 24
            pp += (k3p * e_p + k3i * e_i + 8388608) >> 24
            wp += (k4p * e_p + k4i * e_i + 8388608) >> 24
        # Re-base the angles on the new count (exact), saturate, store.
        shift = delta << 16
        p -= shift
        pp -= shift
        if p > hi: p = hi
        elif p < lo: p = lo
        if pp > hi: pp = hi
        elif pp < lo: pp = lo
        if w > hi: w = hi
        elif w < lo: w = lo
        if d > hi: d = hi
        elif d < lo: d = lo
        if wp > hi: wp = hi
        elif wp < lo: wp = lo
        self.p = p
        self.pp = pp
        self.w = w
        self.wp = wp
        self.d = d
        self.u2 = u
        # Mean current over the period just ended, from the updated state.
        i = (cu1 * u + cu2 * u2 - cp * (p - pp) + cw * (w - wp) + 8388608) >> 24
        if i > hi: i = hi
        elif i < lo: i = lo
        self.current = i
        return w, i

    @property
    def load_q(self) -> int:
        """Estimated load torque as an equivalent armature current (Q16 A; torque = Ka * this)."""
        return self.d
