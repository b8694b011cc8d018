"""Per-motor steady-state Kalman filters in Q16.16 fixed point: wheel speed and signed armature
current from the quadrature counter and the current-magnitude ADC. Two models, one per command
mode, chosen by the constants' "model" (`make_filter`): `KalmanQ16` for a voltage-commanded drive
(the applied voltage is its input), `KalmanCurrentQ16` for a current-commanded one (the inner
current loop's output is its input; see that class).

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

# -3: the constants say which model they are for ("model": "voltage" or "current"); a -2
# document (voltage only, no "model") is refused by the image loader and here.
FORMAT = "x80hil-kalman-3"
MODELS = ("voltage", "current")
_STATES = 5
_KEYS = ("pw", "pd", "pu", "pv", "ww", "wd", "wu", "wv", "cu1", "cu2", "cp", "cw", "lam",
         *(f"k{i}{m}" for i in range(_STATES) for m in "pi"), *(f"e{i}p" for i in range(_STATES)))
_INTS = ("encoder_modulus", "adc_full_scale", "amps_per_count_q32", "adc_offset_q32",
         "sign_threshold_q16", "encoder_gate_q16", "q_coef", "q_signal", "q_adc")


def _check_header(constants: object, model: str, ts: float | None) -> None:
    if not isinstance(constants, dict) or constants.get("format") != FORMAT:
        raise ValueError(f"Kalman constants must be a mapping of format {FORMAT!r}")
    if constants.get("model") != model:
        raise ValueError(f"Kalman constants are for the {constants.get('model')!r} model, this "
                         f"filter runs the {model!r} one")
    if ts is not None and constants.get("ts") != ts:
        raise ValueError(f"Kalman constants were designed for Ts = {constants.get('ts')!r} s, "
                         f"the loop runs at {ts!r} s")


def _check_constants(constants: object, model: str, ts: float | None, ints: tuple[str, ...],
                     keys: tuple[str, ...]) -> dict[str, int]:
    """The checks both filters make of their constants; returns the Q24 coefficients."""
    _check_header(constants, model, ts)
    assert isinstance(constants, dict)
    for key in ints:
        v = constants.get(key)
        if isinstance(v, bool) or not isinstance(v, int):
            raise ValueError(f"Kalman constants: {key!r} must be an integer, got {v!r}")
    if (constants["q_coef"], constants["q_signal"], constants["q_adc"]) != (24, 16, 32):
        raise ValueError("Kalman constants: unsupported Q formats (expected Q24 coefficients, "
                         "Q16 signals, Q32 ADC scale)")
    coef = constants.get("coef_q24")
    if not isinstance(coef, dict):
        raise ValueError("Kalman constants: 'coef_q24' missing")
    for key in keys:
        v = coef.get(key)
        if isinstance(v, bool) or not isinstance(v, int) or not INT32_MIN <= v <= INT32_MAX:
            raise ValueError(f"Kalman constants: coefficient {key!r} must be an int32, got {v!r}")
    modulus = constants["encoder_modulus"]
    if modulus < 256 or modulus & (modulus - 1):
        raise ValueError(f"Kalman constants: encoder_modulus {modulus} must be a power of two >= 256")
    return coef


class KalmanQ16:
    """One motor's filter. `constants` is the dict `tools.kalman_design.design(...).constants`
    (or its JSON file, loaded); with `ts` given, the design's period must match it."""

    def __init__(self, constants: dict[str, Any], ts: float | None = None):
        coef = _check_constants(constants, "voltage", ts, _INTS, _KEYS)
        modulus = constants["encoder_modulus"]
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


_CURRENT_KEYS = ("pw", "pd", "pi", "ww", "wd", "wi", "lag", "bemf", "k0", "k1", "k2", "f0", "f1", "f2")
_CURRENT_INTS = ("encoder_modulus", "adc_full_scale", "amps_per_count_q32", "adc_offset_q32",
                 "drive_limit_q16", "step_gate_q16", "step_hold", "q_coef", "q_signal", "q_adc")


class KalmanCurrentQ16:
    """One motor's filter for a current-commanded drive (the DMC on I_a: the board's inner PI
    loop turns the current setpoint into the armature voltage, which the firmware never sees).

    Why this model. The inner loop hides the back-emf from the ADC: the current follows the
    command whatever the speed, so the ADC reading is no longer a speed sensor, as it is for the
    voltage filter, and a state model with the command as input and the ADC as a measurement of
    a current equal to that input would have a measurement row of zeros. What the ADC does
    measure is the mean armature current over the period, and that is exactly the torque input of
    the mechanics: J dw/dt = Ka*(I - d) - D*w (wheel side; d the load torque as an equivalent
    current, T_load/Ka). So the measured current is the model's INPUT (as an accelerometer is in
    dead reckoning), its noise process noise (0.0043 A: 0.003 rad/s per period), and the encoder
    the one measurement:

        x_k = [p_k, w_k, d_k],   x_k = F x_{k-1} + G I_k,   count_k + 0.5 = p_k + v

    This is better than taking the command itself as the input: the mean current misses the
    command by the inner loop's lag after every step (1.3 ms of a 20 ms period on the emulator's
    loop) and, where the loop saturates at its voltage limit, by whatever the voltage cannot
    drive (on the ditch's downhill the robot regenerates while the DMC still asks for current);
    the ADC sees both. The current is not a state (its time constant La/Ra = 0.45 ms; the
    voltage filter's docstring), and the filter needs no augmentation: the mean current is the
    input, not a function of the state.

    Two steady-state gains. With the torque measured, d is the road load alone: constant on a
    slope, a step of up to 1.4 A where the slope changes. One constant gain must trade the two:
    a small load noise averages the counter's quantisation well (speed RMS error 0.03 rad/s on
    the ditch's slopes) but lags every step by a second (2 rad/s off after it; RMS over the
    ditch 0.23 rad/s, worse than the raw count difference's 0.15), a large one follows steps and
    passes the quantisation through (0.12 rad/s overall at the best single value). So the filter
    runs the gain designed for a quiet load (k) and switches to the gain of a fast-moving one (f)
    for `step_hold` periods whenever the counter innovation leaves its steady-state gate
    (`step_gate_q16`, a few sigma): a load step shows within a period or two as an innovation
    of counts. The design's figures: tools/kalman_design.py design_current.

    The command still has two uses. The ADC reads |I|: the sign is that of the current the
    command predicts, I_c = i_cmd - lag*(i_cmd - I_prev) (the lag fraction (tau_c + delay)/Ts of
    the step from the last period's current), bounded by what the inner loop's voltage limit can
    drive at the period's mean speed, (+-g*V_lim - Ka*N*w)/Ra (the mean speed predicted with
    I_c). A wrong sign near zero costs at most 2|I|, below the lag's error. And the difference
    z - I_c is the filter's current innovation (`innovation_i`, what the supervisor averages):
    the ADC against what the drive was told to do and could do, which a stuck, dead or noisy
    ADC breaks (where the limit cuts the command, the distance from the span between the two,
    since the limit's value moves with the speed estimate's error by 0.23 A per rad/s). A
    reading at the ADC's full scale is clipped: I_c is then the input, the innovation 0.

    Per period: update(raw_count, adc, i_prev_q) -> (wheel_speed_q16, current_q16), i_prev_q the
    current setpoint (Q16 A) applied over the period that just ended; outputs as `KalmanQ16`'s
    (the current is the signed ADC reading, or I_c while it clips). Q formats as `KalmanQ16`:
    p in Q16 counts relative to the last raw count, w Q16 wheel rad/s, d and currents Q16 A,
    coefficients Q8.24, the ADC scale Q0.32, the drive's current limit g*V_lim/Ra Q16 A. Sums of
    products in int64 (the design checks each row's |coefficients| add up to < 64), int32 results
    saturated."""

    def __init__(self, constants: dict[str, Any], ts: float | None = None):
        coef = _check_constants(constants, "current", ts, _CURRENT_INTS, _CURRENT_KEYS)
        modulus = constants["encoder_modulus"]
        if constants["drive_limit_q16"] <= 0 or not 0 <= coef["lag"] < 1 << 24:
            raise ValueError("Kalman constants: drive_limit_q16 must be > 0 and the lag in [0, 1)")
        if constants["step_gate_q16"] <= 0 or not 0 <= constants["step_hold"] <= 1000:
            raise ValueError("Kalman constants: step_gate_q16 must be > 0 and step_hold in 0..1000")
        self.gate = constants["step_gate_q16"]
        self.hold = constants["step_hold"]
        self.modulus = modulus
        self.full_scale = constants["adc_full_scale"]
        self.apc = constants["amps_per_count_q32"]
        self.off = constants["adc_offset_q32"]
        self.ilim = constants["drive_limit_q16"]
        self.coef = tuple(coef[k] for k in _CURRENT_KEYS)
        self.reset()

    def reset(self) -> None:
        """Forget everything: the next update initialises again."""
        self.last: int | None = None
        self.total = 0
        self.p = 0            # Q16 counts relative to `last`
        self.w = 0            # Q16 wheel rad/s
        self.d = 0            # Q16 A, load torque / Ka
        self.current = 0      # Q16 A, the last period's signed mean current
        self.negative = False
        self.innovation_p = 0
        self.innovation_i = 0
        self.fast = 0         # periods left on the fast gain (a load step seen)

    def update(self, raw_count: int, adc: int, i_prev_q: int) -> tuple[int, int]:
        hi, lo = INT32_MAX, INT32_MIN
        if self.last is None:
            self.last = raw_count
            self.p = 32768                    # 0.5 count: the counter floors the angle
            self.w = self.d = self.current = self.fast = 0
            return 0, 0
        delta = counter_delta(raw_count, self.last, self.modulus)
        self.last = raw_count
        self.total += delta
        pw, pd, pi, ww, wd, wi, lag, bemf, k0, k1, k2, f0, f1, f2 = self.coef
        w0 = self.w
        d = self.d
        # The current the command predicts: the step from the last period's current, minus the
        # inner loop's lag ...
        told = i_prev_q - ((lag * (i_prev_q - self.current) + 8388608) >> 24)
        if told > hi: told = hi
        elif told < lo: told = lo
        # ... within what the loop's voltage limit drives at the period's mean speed.
        w1 = (ww * w0 + wd * d + wi * told + 8388608) >> 24
        e = (bemf * ((w0 + w1) >> 1) + 8388608) >> 24
        top = self.ilim - e
        bottom = -self.ilim - e
        ic = told
        if ic > top: ic = top
        elif ic < bottom: ic = bottom
        if ic > hi: ic = hi
        elif ic < lo: ic = lo
        if adc >= self.full_scale:
            i = ic
            self.innovation_i = 0
        else:
            z = (adc * self.apc - self.off + 32768) >> 16
            i = -z if ic < 0 else z
            # Where the limit cuts the command, the current lies between the two (the limit's
            # value moves with the speed estimate, 0.23 A per rad/s): no innovation in between.
            if ic < told:
                e_i = i - told if i > told else i - ic if i < ic else 0
            else:
                e_i = i - ic if i > ic else i - told if i < told else 0
            if e_i > hi: e_i = hi
            elif e_i < lo: e_i = lo
            self.innovation_i = e_i
        self.negative = i < 0
        # Predict with the period's current, correct with the counter.
        dp = (pw * w0 + pd * d + pi * i + 8388608) >> 24
        if dp > hi: dp = hi
        elif dp < lo: dp = lo
        w = (ww * w0 + wd * d + wi * i + 8388608) >> 24
        p0 = self.p
        e_p = (delta << 16) + 32768 - p0 - dp
        if e_p > hi: e_p = hi
        elif e_p < lo: e_p = lo
        self.innovation_p = e_p
        if e_p > self.gate or e_p < -self.gate:
            self.fast = self.hold
        if self.fast > 0:
            self.fast -= 1
            k0, k1, k2 = f0, f1, f2
        p = p0 + dp + ((k0 * e_p + 8388608) >> 24) - (delta << 16)   # re-based on the new count
        w += (k1 * e_p + 8388608) >> 24
        d += (k2 * e_p + 8388608) >> 24
        if p > hi: p = hi
        elif p < lo: p = lo
        if w > hi: w = hi
        elif w < lo: w = lo
        if d > hi: d = hi
        elif d < lo: d = lo
        self.p = p
        self.w = w
        self.d = d
        self.current = i
        return w, i

    @property
    def load_q(self) -> int:
        """Estimated load torque as an equivalent armature current (Q16 A; torque = Ka * this)."""
        return self.d


def make_filter(constants: dict[str, Any], ts: float | None = None) -> KalmanQ16 | KalmanCurrentQ16:
    """The filter the constants were designed for (their "model")."""
    if isinstance(constants, dict) and constants.get("model") == "current":
        return KalmanCurrentQ16(constants, ts)
    return KalmanQ16(constants, ts)
