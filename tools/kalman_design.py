"""Offline design of the per-motor steady-state Kalman filter that `firmware/kalman.py` runs.

    python -m tools.kalman_design [--params FILE] [--ts 0.02] [--load-noise 0.1]
                                  [--speed-noise 0.01] [--out kalman.json]

Builds the discrete model from the plant's own physics constants (RobotParams), the noise
covariances, the steady-state gain and covariance (scipy.linalg.solve_discrete_are) and the
fixed-point constants the firmware is flashed with. Prints a summary; with --out writes the
constants as JSON (floats written with repr, so they round-trip exactly), all or nothing.

The model (one motor; wheel side; see firmware/kalman.py for why this state choice)
-------------------------------------------------------------------------------------
Quasi-steady armature current: the electrical time constant La/Ra = 0.45 ms is 1/44 of Ts, so
within a period I = (g*u - Ka*N*w)/Ra (g = 1 - brush drop fraction) and the current is not a state.
Continuous dynamics, with J = rotor_inertia + reflected_inertia (motor side) and N the gear ratio:

    dp/dt = C*w                    p: wheel angle in encoder counts, C = counts_per_rev/(2*pi)
    dw/dt = -a*w + bu*u - bd*d     w: wheel speed (rad/s), u: terminal voltage (V)
    dd/dt = 0 (+ random walk)      d: load torque as an equivalent armature current, T_load/Ka (A)

    a = (Ka^2/Ra + D)/J,  bu = Ka*g/(Ra*J*N),  bd = Ka/(J*N)

discretised exactly with u held over the period (zero-order hold). The state is augmented with the
previous period's angle and speed, x_k = [p_k, w_k, d_k, p_{k-1}, w_{k-1}], because the current ADC
reads the MEAN current over the last period, which is exactly a function of both ends:
integrating La*dI/dt = g*u - Ra*I - Ka*N*w over the period, with I quasi-steady at both ends,

    I_mean,k = (g/Ra)(1 - tau_e/Ts) u_{k-1} + (g/Ra)(tau_e/Ts) u_{k-2}
               - Ka*N/(Ra*C*Ts) (p_k - p_{k-1}) + Ka*N*tau_e/(Ra*Ts) (w_k - w_{k-1})

(tau_e = La/Ra). The tau_e/Ts terms are the inductive part: 2.3 % of a voltage step, which with a
PID on raw encoder speed (voltage steps of volts) leaves an RMS model error six times the ADC
noise (0.024 A against 0.0041 A; with them, 0.0001 A), so they are kept.
Measurements z_k = [p_k + v_p, I_mean,k + v_I]: the counter is floor(p), so the firmware feeds
count + 0.5 and v_p is the quantisation error, variance 1/12 count^2; v_I is the ADC noise and its
rounding, (sigma_adc^2 + 1/12)/728^2 A^2. Process noise (Van Loan discretisation of white noise):
on w (unmodelled torques, e.g. the other motor through the rigid chassis) and on d (the road load
changes by steps at slope boundaries: 1.4 A equivalent from level to the -47 deg downhill).

The ADC reads |I|; the filter chooses its sign every period. With y_s = [e_p, s|z| - I_pred] the
innovation under sign s and S its steady-state covariance, y_+' S^-1 y_+ < y_-' S^-1 y_- exactly
when I_pred + lam*e_p > 0, lam = S12/S11: the maximum-likelihood sign is that of the current
predicted after the encoder update. That rule trusts the steady-state prior, which is too
confident at a load step: when the robot tips into the downhill the current crosses zero within a
period or two, a filter that takes the wrong branch there locks onto the mirror solution (the
wrong sign, a speed off by 2|I|*Ra/(Ka*N), self-consistent with the next |z|): in the design
runs a prior-only sign rule stayed there for the rest of the run, speed off by 4 rad/s.
So the encoder overrules the prior where it can tell: the current implied by the counter alone,
I_enc = I_pred - cp*e_p (the position increment from the filter's p_{k-1} to count + 0.5, as a
back-emf), decides the sign when |I_enc| > sign_sigmas standard deviations of its error, or when
the counter innovation |e_p| exceeds sign_sigmas*sqrt(S11) (the model broke: the prior is not to
be trusted). Otherwise, near zero current, the ML rule decides, and a wrong sign costs at most
2|I|, below the threshold.

Fixed-point constants (what `firmware.kalman.KalmanQ16` takes)
--------------------------------------------------------------
States and signals are Q16.16 in int32 (firmware/fixedpoint.py): p and p_prev in counts relative
to the last raw count (re-based every period, so |p| stays within a few counts however far the
robot drives), w and w_prev in wheel rad/s, d and currents in A, u in V. Model and gain
coefficients are Q8.24 in int32 (resolution 6e-8, |value| < 128). Every accumulation is a sum of
products coefficient (Q24, int32) x signal (Q16, int32) formed in int64 and shifted back by 24
with rounding; the design checks that the coefficients of every such sum add up to less than 64
in magnitude (2^30 in Q24), so with operands that are int32 or the difference of two int32
(< 2^32), |sum| < 2^62 and the int64 accumulator cannot overflow; each result is saturated to
int32. The ADC scale 1/728 A per count is Q32 (5.9e6 in int32: 23 significant bits where Q24
would leave 15); times a 12-bit reading it stays below 2^35.
"""
from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.linalg

from firmware.image import KALMAN_FORMAT, document_bytes
from hil.errors import InputError
from hil.files import write_atomic
from hil.helpformat import DefaultsHelpFormatter
from plant_emulator.driver import CurrentDriver
from plant_emulator.model import Plant
from plant_emulator.params import ParamsError, RobotParams, load_params
from plant_emulator.terrain import Terrain

FORMAT = KALMAN_FORMAT
Q_COEF = 24          # model and gain coefficients: Q8.24
Q_SIG = 16           # states, measurements, inputs: Q16.16 (firmware/fixedpoint.py)
Q_ADC = 32           # amps per ADC count: Q0.32
COEF_ROW_LIMIT = 64.0  # sum of |coefficients| of one accumulation, real units

# State order of the augmented model.
P, W, D, PP, WP = range(5)
STATE_NAMES = ("p_counts", "w_wheel_rad_s", "d_load_amps", "p_prev_counts", "w_prev_wheel_rad_s")

DEFAULT_TS = 0.02
DEFAULT_LOAD_NOISE = 0.1      # A (load-equivalent current) per sqrt(period)
DEFAULT_SPEED_NOISE = 0.01    # wheel rad/s per sqrt(period)
DEFAULT_SIGN_SIGMAS = 3.0
ENCODER_QUANT_VAR = 1.0 / 12.0


class DesignError(InputError):
    """Design inputs (noise levels, period, parameters) for which no usable filter exists."""


def _positive(name: str, value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise DesignError(f"{name} must be a number, got {value!r}")
    value = float(value)
    if not math.isfinite(value) or value <= 0:
        raise DesignError(f"{name} must be > 0, got {value!r}")
    return value


def _q(x: float, frac: int) -> int:
    """Nearest fixed-point value (half away from zero); refuses what int32 cannot hold."""
    scaled = x * (1 << frac)
    q = int(scaled + 0.5) if scaled >= 0 else -int(-scaled + 0.5)
    if not -(1 << 31) <= q < (1 << 31):
        raise DesignError(f"constant {x!r} does not fit int32 at Q{frac}")
    return q


@dataclass(frozen=True)
class KalmanDesign:
    """The float design (numpy arrays) and the fixed-point constants derived from it."""
    ts: float
    F: np.ndarray          # 5x5 state transition
    B: np.ndarray          # 5x2 input matrix on [u_{k-1}, u_{k-2}] (the second column is zero)
    H: np.ndarray          # 2x5 measurement matrix: [count + 0.5, signed mean current]
    Dm: np.ndarray         # 2x2 feedthrough of [u_{k-1}, u_{k-2}] into the measurements
    Q: np.ndarray
    R: np.ndarray
    K: np.ndarray          # 5x2 steady-state gain
    P_prior: np.ndarray    # steady-state covariance after predict
    P_post: np.ndarray     # ... and after update
    K_enc: np.ndarray      # 5x1 steady-state gain with the encoder alone (ADC at full scale)
    lam: float             # S12/S11: current per count of position innovation (ML sign rule)
    sign_threshold: float  # A: |I_enc| beyond which its sign is trusted
    encoder_gate: float    # counts: |e_p| beyond which the prior is not trusted with the sign
    constants: dict[str, Any] = field(repr=False)

    @property
    def closed_loop(self) -> np.ndarray:
        """Error dynamics of the steady-state filter, (I - K H) F."""
        a: np.ndarray = (np.eye(5) - self.K @ self.H) @ self.F
        return a


def _check_rows(coef: dict[str, float], rows: dict[str, tuple[str, ...]]) -> None:
    """Each row of products must fit the board's Q8.24 int64 accumulator with margin."""
    for row, names in rows.items():
        total = sum(abs(coef[k]) for k in names)
        if not total < COEF_ROW_LIMIT:
            raise DesignError(f"coefficients of the {row} sum to {total:.3g} >= {COEF_ROW_LIMIT}: "
                             "they do not fit the Q8.24 int64 accumulator with margin")


def _sensor_constants(p: RobotParams, ts: float, model: str) -> dict[str, Any]:
    """What both filters' constants say of the format, the period and the sensors."""
    return {
        "format": FORMAT, "model": model,
        "q_coef": Q_COEF, "q_signal": Q_SIG, "q_adc": Q_ADC,
        "ts": ts,
        "params_sha256": p.sha256,
        "encoder_modulus": p.encoder_modulus,
        "counts_per_rev": p.encoder_counts_per_rev,
        "adc_full_scale": p.current_adc_full_scale,
        "amps_per_count": 1.0 / p.current_adc_counts_per_amp,
        "adc_offset_amps": p.current_adc_offset / p.current_adc_counts_per_amp,
        "amps_per_count_q32": _q(1.0 / p.current_adc_counts_per_amp, Q_ADC),
        "adc_offset_q32": _q(p.current_adc_offset / p.current_adc_counts_per_amp, Q_ADC),
    }


def design(params: RobotParams, ts: float = DEFAULT_TS, *, load_noise: float = DEFAULT_LOAD_NOISE,
           speed_noise: float = DEFAULT_SPEED_NOISE, encoder_var: float = ENCODER_QUANT_VAR,
           adc_noise_counts: float | None = None, sign_sigmas: float = DEFAULT_SIGN_SIGMAS,
           command_delay: float = 0.0) -> KalmanDesign:
    """Design the filter for one motor. Noise arguments are standard deviations per control
    period (load_noise in A of load-equivalent current, speed_noise in wheel rad/s), the encoder
    variance in count^2 and the ADC noise in counts (default: the parameter file's noise with the
    ADC's rounding, sqrt(sigma^2 + 1/12)). `command_delay` (s) is how long after the sample
    instant a command takes effect (a PMS5005 board applies it at its next loop tick, after the
    link); the period's voltage is then the previous command for that long and the new one for
    the rest. Raises ValueError naming a bad input."""
    if not isinstance(params, RobotParams):
        raise ValueError(f"params must be a RobotParams, got {type(params).__name__}")
    ts = _positive("control period ts (s)", ts)
    load_noise = _positive("load_noise (A per period)", load_noise)
    speed_noise = _positive("speed_noise (rad/s per period)", speed_noise)
    encoder_var = _positive("encoder_var (count^2)", encoder_var)
    sign_sigmas = _positive("sign_sigmas", sign_sigmas)
    if adc_noise_counts is None:
        adc_noise_counts = math.sqrt(params.current_adc_noise ** 2 + 1.0 / 12.0)
    adc_noise_counts = _positive("adc_noise_counts (ADC counts)", adc_noise_counts)

    p = params
    ra, la, ka, n = p.armature_resistance, p.armature_inductance, p.motor_constant, p.gear_ratio
    j = p.effective_inertia
    g = p.armature_gain
    c = p.encoder_counts_per_rev / (2.0 * math.pi)
    a = (ka * ka / ra + p.viscous_damping) / j
    bu = ka * g / (ra * j * n)
    bd = ka / (j * n)

    ac = np.array([[0.0, c, 0.0], [0.0, -a, -bd], [0.0, 0.0, 0.0]])
    bc = np.array([0.0, bu, 0.0])
    m = np.zeros((4, 4))
    m[:3, :3], m[:3, 3] = ac, bc
    if not (isinstance(command_delay, (int, float)) and 0.0 <= command_delay < 0.5 * ts):
        raise DesignError(f"command delay must be in [0, Ts/2) s, got {command_delay!r}")
    e = scipy.linalg.expm(m * ts)
    phi = e[:3, :3]
    # The voltage held over the period: u_{k-2} for the first `command_delay`, then u_{k-1}.
    # x(Ts) = phi x0 + gam_late u_{k-1} + gam_early u_{k-2}, gam_late = Gamma(Ts - delay),
    # gam_early = expm(A (Ts - delay)) Gamma(delay); with no delay gam_early = 0.
    late = scipy.linalg.expm(m * (ts - command_delay))
    gam = late[:3, 3]
    gam_early = late[:3, :3] @ scipy.linalg.expm(m * command_delay)[:3, 3]
    # Van Loan: white noise on w and d with the given per-period standard deviations.
    qc = np.diag([0.0, speed_noise ** 2 / ts, load_noise ** 2 / ts])
    v = np.zeros((6, 6))
    v[:3, :3], v[:3, 3:], v[3:, 3:] = -ac, qc, ac.T
    ev = scipy.linalg.expm(v * ts)
    q3 = ev[3:, 3:].T @ ev[:3, 3:]
    q3 = 0.5 * (q3 + q3.T)

    F = np.zeros((5, 5))
    F[:3, :3] = phi
    F[PP, P] = F[WP, W] = 1.0
    B = np.zeros((5, 2))
    B[:3, 0], B[:3, 1] = gam, gam_early
    Q = np.zeros((5, 5))
    Q[:3, :3] = q3
    tau = la / ra
    cp = ka * n / (ra * c * ts)            # A per count of position increment
    cw = ka * n * tau / (ra * ts)          # A per wheel rad/s of speed change (inductive)
    # The mean of g u / Ra over the period, and the inductive lag of the step at `command_delay`.
    cu1 = g / ra * (1.0 - (tau + command_delay) / ts)
    cu2 = g / ra * ((tau + command_delay) / ts)
    H = np.array([[1.0, 0.0, 0.0, 0.0, 0.0], [-cp, cw, 0.0, cp, -cw]])
    Dm = np.array([[0.0, 0.0], [cu1, cu2]])
    R = np.diag([encoder_var, (adc_noise_counts / p.current_adc_counts_per_amp) ** 2])

    P_prior, K = _steady_state(F, H, Q, R)
    P_post = (np.eye(5) - K @ H) @ P_prior
    P_post = 0.5 * (P_post + P_post.T)
    _, K_enc = _steady_state(F, H[:1], Q, R[:1, :1])
    S = H @ P_prior @ H.T + R
    lam = float(S[0, 1] / S[0, 0])
    # I_enc = I_pred - cp*e_p depends on the prior only through w, p_prev, w_prev.
    a_enc = np.array([0.0, cw, 0.0, cp, -cw])
    sign_threshold = sign_sigmas * math.sqrt(float(a_enc @ P_prior @ a_enc) + cp * cp * encoder_var)
    # A counter innovation beyond this many sigmas means the model broke (a load step): the
    # steady-state prior is then not to be trusted with the sign.
    encoder_gate = sign_sigmas * math.sqrt(float(S[0, 0]))

    for name, mat in (("closed loop", (np.eye(5) - K @ H) @ F),
                      ("encoder-only closed loop", (np.eye(5) - K_enc @ H[:1]) @ F)):
        rho = max(abs(np.linalg.eigvals(mat)))
        if not rho < 1.0:
            raise DesignError(f"{name} of the filter is not stable (spectral radius {rho:.4f})")

    coef = {
        "pw": F[P, W], "pd": F[P, D], "pu": B[P, 0], "pv": B[P, 1],
        "ww": F[W, W], "wd": F[W, D], "wu": B[W, 0], "wv": B[W, 1],
        "cu1": cu1, "cu2": cu2, "cp": cp, "cw": cw, "lam": lam,
    }
    for i, _ in enumerate(STATE_NAMES):
        coef[f"k{i}p"], coef[f"k{i}i"] = K[i, 0], K[i, 1]
        coef[f"e{i}p"] = K_enc[i, 0]
    rows = {"dp": ("pw", "pd", "pu", "pv"), "w": ("ww", "wd", "wu", "wv"), "current": ("cu1", "cu2", "cp", "cw"),
            **{f"update {s}": (f"k{i}p", f"k{i}i") for i, s in enumerate(STATE_NAMES)}}
    _check_rows(coef, rows)
    constants = {
        **_sensor_constants(p, ts, "voltage"),
        "sign_threshold_q16": _q(sign_threshold, Q_SIG),
        "encoder_gate_q16": _q(encoder_gate, Q_SIG),
        "coef_q24": {k: _q(val, Q_COEF) for k, val in coef.items()},
        "coef_float": {k: float(val) for k, val in coef.items()},
        "command_delay_s": command_delay,
        "noise": {"load_noise_a": load_noise, "speed_noise_rad_s": speed_noise,
                  "encoder_var_count2": encoder_var, "adc_noise_counts": adc_noise_counts,
                  "sign_sigmas": sign_sigmas},
        "state": list(STATE_NAMES),
    }
    return KalmanDesign(ts, F, B, H, Dm, Q, R, K, P_prior, P_post, K_enc, lam, sign_threshold,
                        encoder_gate, constants)


def _steady_state(F: np.ndarray, H: np.ndarray, Q: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Steady-state prior covariance and gain: the filter form of the discrete Riccati equation."""
    P = scipy.linalg.solve_discrete_are(F.T, H.T, Q, R)
    P = 0.5 * (P + P.T)
    K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
    return P, K


# ---- the current-commanded drive's filter (firmware.kalman.KalmanCurrentQ16) -----------------

CURRENT_STATE_NAMES = ("p_counts", "w_wheel_rad_s", "d_load_amps")
DEFAULT_CURRENT_LOAD_NOISE = 0.01   # A per sqrt(period), a quiet load (bench/kalman_accuracy.py --scan)
DEFAULT_STEP_LOAD_NOISE = 0.3       # ... and one that is stepping: the gain after a gated innovation
DEFAULT_STEP_GATE_SIGMAS = 4.0      # counter innovation, in its steady-state sigmas, that means a step
DEFAULT_STEP_HOLD = 5               # periods on the fast gain after the last such innovation
CURRENT_STEP_PROBE = 0.5            # A, the step inner_loop_lag commands


def inner_loop_lag(params: RobotParams, ts: float) -> float:
    """The emulator's inner current loop's lag (s): how much of a current step's charge the first
    period's mean misses, as a time. Measured on plant_emulator's CurrentDriver itself, a step of
    CURRENT_STEP_PROBE from rest on level ground: (I_2 - I_1)/step * Ts, the first period's mean
    against the second's, so the constant error of the integral following the back-emf ramp
    (present in both) cancels. A real board's loop is another: pass its lag to `design_current`."""
    level = Terrain("level", (1000.0,), (0.0,))
    plant = Plant(params, level, ts)
    drv = CurrentDriver(plant, params.battery_voltage)
    drv.step(CURRENT_STEP_PROBE, CURRENT_STEP_PROBE)
    first = plant.mean_current[0]
    drv.step(CURRENT_STEP_PROBE, CURRENT_STEP_PROBE)
    return (plant.mean_current[0] - first) / CURRENT_STEP_PROBE * ts


@dataclass(frozen=True)
class CurrentKalmanDesign:
    """The float design of the current-commanded drive's filter and its fixed-point constants."""
    ts: float
    F: np.ndarray          # 3x3 state transition, x = [p, w, d]
    G: np.ndarray          # 3x1 input matrix on the period's mean current
    H: np.ndarray          # 1x3: the counter (count + 0.5)
    Q: np.ndarray          # process noise, the ADC's noise on the input included
    R: np.ndarray
    K: np.ndarray          # 3x1 steady-state gain (quiet load)
    K_fast: np.ndarray     # 3x1 steady-state gain of the stepping load
    P_prior: np.ndarray
    P_post: np.ndarray
    step_gate: float       # counts
    lag: float             # fraction of a command step the period's mean misses
    drive_limit: float     # A: g*V_lim/Ra, the current the inner loop's voltage drives at rest
    bemf: float            # A per wheel rad/s: Ka*N/Ra
    constants: dict[str, Any] = field(repr=False)

    @property
    def closed_loop(self) -> np.ndarray:
        a: np.ndarray = (np.eye(3) - self.K @ self.H) @ self.F
        return a

    @property
    def closed_loop_fast(self) -> np.ndarray:
        a: np.ndarray = (np.eye(3) - self.K_fast @ self.H) @ self.F
        return a


def design_current(params: RobotParams, ts: float = DEFAULT_TS, *, voltage_limit: float | None = None,
                   load_noise: float = DEFAULT_CURRENT_LOAD_NOISE, speed_noise: float = DEFAULT_SPEED_NOISE,
                   encoder_var: float = ENCODER_QUANT_VAR, adc_noise_counts: float | None = None,
                   current_lag: float | None = None, command_delay: float = 0.0,
                   step_load_noise: float = DEFAULT_STEP_LOAD_NOISE,
                   step_gate_sigmas: float = DEFAULT_STEP_GATE_SIGMAS,
                   step_hold: int = DEFAULT_STEP_HOLD) -> CurrentKalmanDesign:
    """Design the filter of one motor of a current-commanded drive (the model: firmware/kalman.py
    KalmanCurrentQ16). `voltage_limit` is the inner loop's (V; None: the battery), `current_lag`
    its lag in s (None: `inner_loop_lag`, the emulator's); the rest as `design`. The model:

        dp/dt = C*w,   dw/dt = -a*w + b*(I - d),   dd/dt = 0 (+ random walk)
        a = D/J,  b = Ka/(J*N)   (no back-emf term: the inner loop holds the current)

    discretised exactly with I, the period's mean current, held over the period. The true
    current is not flat within the period (the loop's lag after a step): against the held mean
    that shifts the position by about C*b*dI*tau_c*Ts/2 = 0.03 counts per ampere of step, a tenth
    of the counter's quantisation, so it is left out. The ADC's noise and rounding, variance
    sigma_I^2, enter as process noise G sigma_I^2 G'; white noise on w and d as in `design`
    (Van Loan). The one measurement is count + 0.5 = p + v, var(v) = 1/12 count^2; the pair
    (F, H) is observable (w through the angle's increments, d through their curvature), and the
    steady-state gain follows from the Riccati equation.

    Two gains (why: KalmanCurrentQ16): K for a quiet load (load_noise, 0.01 A per period: the
    ADC is the torque input, so d carries only the road load, not the mismatch of a back-emf
    measurement as in `design`) and K_fast for a stepping one (step_load_noise, 0.3 A), taken
    for step_hold periods after a counter innovation beyond step_gate_sigmas*sqrt(S) of the
    quiet filter. Both error dynamics (I - K H) F are stable. The defaults are the best of a
    scan on the seeded ditch runs of dmc-current and dmc-current-momentum (slow 0.003/0.01,
    fast 0.1/0.3/1, gate 2.5/3/4 sigma, hold 5/10/20): speed RMS error 0.068 rad/s against
    0.116 for the best single gain and 0.153 for the raw count difference."""
    if not isinstance(params, RobotParams):
        raise ValueError(f"params must be a RobotParams, got {type(params).__name__}")
    ts = _positive("control period ts (s)", ts)
    load_noise = _positive("load_noise (A per period)", load_noise)
    step_load_noise = _positive("step_load_noise (A per period)", step_load_noise)
    step_gate_sigmas = _positive("step_gate_sigmas", step_gate_sigmas)
    if isinstance(step_hold, bool) or not isinstance(step_hold, int) or not 0 <= step_hold <= 1000:
        raise DesignError(f"step_hold must be a whole number of periods in 0..1000, got {step_hold!r}")
    speed_noise = _positive("speed_noise (rad/s per period)", speed_noise)
    encoder_var = _positive("encoder_var (count^2)", encoder_var)
    p = params
    if adc_noise_counts is None:
        adc_noise_counts = math.sqrt(p.current_adc_noise ** 2 + 1.0 / 12.0)
    adc_noise_counts = _positive("adc_noise_counts (ADC counts)", adc_noise_counts)
    v_lim = _positive("voltage_limit (V)", p.battery_voltage if voltage_limit is None else voltage_limit)
    v_lim = min(v_lim, p.battery_voltage)      # the H-bridge's limit
    if current_lag is None:
        current_lag = inner_loop_lag(p, ts)
    if isinstance(current_lag, bool) or not isinstance(current_lag, (int, float)) or not current_lag >= 0:
        raise DesignError(f"current_lag must be a number of seconds >= 0, got {current_lag!r}")
    if not (isinstance(command_delay, (int, float)) and 0.0 <= command_delay < 0.5 * ts):
        raise DesignError(f"command delay must be in [0, Ts/2) s, got {command_delay!r}")
    lag = (current_lag + command_delay) / ts
    if not lag < 1.0:
        raise DesignError(f"inner-loop lag {current_lag!r} s plus command delay exceed the period")
    ra, ka, n, j, g = p.armature_resistance, p.motor_constant, p.gear_ratio, p.effective_inertia, p.armature_gain
    c = p.encoder_counts_per_rev / (2.0 * math.pi)
    a = p.viscous_damping / j
    b = ka / (j * n)
    ac = np.array([[0.0, c, 0.0], [0.0, -a, -b], [0.0, 0.0, 0.0]])
    bc = np.array([0.0, b, 0.0])
    m = np.zeros((4, 4))
    m[:3, :3], m[:3, 3] = ac, bc
    e = scipy.linalg.expm(m * ts)
    F, G = e[:3, :3], e[:3, 3:4]
    sigma_i = adc_noise_counts / p.current_adc_counts_per_amp

    def process_noise(load: float) -> np.ndarray:
        qc = np.diag([0.0, speed_noise ** 2 / ts, load ** 2 / ts])
        v = np.zeros((6, 6))
        v[:3, :3], v[:3, 3:], v[3:, 3:] = -ac, qc, ac.T
        ev = scipy.linalg.expm(v * ts)
        q: np.ndarray = ev[3:, 3:].T @ ev[:3, 3:] + (G @ G.T) * sigma_i ** 2
        sym: np.ndarray = 0.5 * (q + q.T)
        return sym
    Q = process_noise(load_noise)
    H = np.array([[1.0, 0.0, 0.0]])
    R = np.array([[encoder_var]])
    P_prior, K = _steady_state(F, H, Q, R)
    _, K_fast = _steady_state(F, H, process_noise(step_load_noise), R)
    P_post = (np.eye(3) - K @ H) @ P_prior
    P_post = 0.5 * (P_post + P_post.T)
    step_gate = step_gate_sigmas * math.sqrt(float(P_prior[0, 0] + encoder_var))
    for name, gain in (("quiet-load", K), ("load-step", K_fast)):
        rho = max(abs(np.linalg.eigvals((np.eye(3) - gain @ H) @ F)))
        if not rho < 1.0:
            raise DesignError(f"{name} closed loop of the filter is not stable (spectral radius {rho:.4f})")
    drive_limit = g * v_lim / ra
    bemf = ka * n / ra
    coef = {"pw": F[0, 1], "pd": F[0, 2], "pi": G[0, 0], "ww": F[1, 1], "wd": F[1, 2], "wi": G[1, 0],
            "lag": lag, "bemf": bemf, "k0": K[0, 0], "k1": K[1, 0], "k2": K[2, 0],
            "f0": K_fast[0, 0], "f1": K_fast[1, 0], "f2": K_fast[2, 0]}
    rows = {"dp": ("pw", "pd", "pi"), "w": ("ww", "wd", "wi"), "mean speed's back-emf": ("bemf",)}
    _check_rows(coef, rows)
    constants = {
        **_sensor_constants(p, ts, "current"),
        "voltage_limit": v_lim,
        "drive_limit_q16": _q(drive_limit, Q_SIG),
        "step_gate_q16": _q(step_gate, Q_SIG), "step_hold": step_hold,
        "current_lag_s": float(current_lag),
        "command_delay_s": command_delay,
        "coef_q24": {k: _q(val, Q_COEF) for k, val in coef.items()},
        "coef_float": {k: float(val) for k, val in coef.items()},
        "noise": {"load_noise_a": load_noise, "speed_noise_rad_s": speed_noise,
                  "encoder_var_count2": encoder_var, "adc_noise_counts": adc_noise_counts,
                  "step_load_noise_a": step_load_noise, "step_gate_sigmas": step_gate_sigmas},
        "state": list(CURRENT_STATE_NAMES),
    }
    return CurrentKalmanDesign(ts, F, G, H, Q, R, K, K_fast, P_prior, P_post, step_gate, lag, drive_limit,
                               bemf, constants)


class ReferenceCurrentFilter:
    """The float reference of `KalmanCurrentQ16`: filterpy's KalmanFilter on the design's (F, G,
    H, Q, R), P at the steady state, the period's current as its control input, with the same
    sign and clip rules in floats. Positions are absolute (unwrapped) counts."""

    def __init__(self, des: CurrentKalmanDesign):
        from filterpy.kalman import KalmanFilter  # noqa: PLC0415 - filterpy is a test-only oracle, not a run dependency

        self.des = des
        self.kf = KalmanFilter(dim_x=3, dim_z=1, dim_u=1)
        self.kf.F, self.kf.B, self.kf.H = des.F.copy(), des.G.copy(), des.H.copy()
        self.kf.Q, self.kf.R = des.Q.copy(), des.R.copy()
        c = des.constants
        self.modulus, self.full_scale = c["encoder_modulus"], c["adc_full_scale"]
        self.amps_per_count, self.offset = c["amps_per_count"], c["adc_offset_amps"]
        self.last: int | None = None
        self.position = 0
        self.current = 0.0
        self.negative = False
        self.innovation_i = 0.0
        self.fast = 0
        self.modes: list[bool] = []     # per update: the fast gain taken
        self.maxima = dict.fromkeys(("w", "d", "i", "e_p", "adc"), 0.0)

    def update(self, raw_count: int, adc: int, i_prev: float) -> tuple[float, float]:
        kf, des = self.kf, self.des
        if self.last is None:
            self.last, self.position, self.current = raw_count, 0, 0.0
            kf.x = np.array([[0.5], [0.0], [0.0]])
            kf.P = des.P_post.copy()
            return 0.0, 0.0
        delta = (raw_count - self.last + self.modulus // 2) % self.modulus - self.modulus // 2
        self.last = raw_count
        self.position += delta
        w0, d = float(kf.x[1, 0]), float(kf.x[2, 0])
        told = i_prev - des.lag * (i_prev - self.current)
        w1 = des.F[1, 1] * w0 + des.F[1, 2] * d + des.G[1, 0] * told
        e = des.bemf * 0.5 * (w0 + w1)
        ic = min(max(told, -des.drive_limit - e), des.drive_limit - e)
        if adc >= self.full_scale:
            i, self.innovation_i = ic, 0.0
        else:
            z = adc * self.amps_per_count - self.offset
            i = -z if ic < 0 else z
            lo, hi = min(ic, told), max(ic, told)
            self.innovation_i = i - hi if i > hi else i - lo if i < lo else 0.0
        self.negative = i < 0
        kf.predict(u=np.array([[i]]))
        e_p = self.position + 0.5 - float(kf.x[0, 0])
        if abs(e_p) > des.step_gate:
            self.fast = des.constants["step_hold"]
        fast = self.fast > 0
        self.modes.append(fast)
        if fast:
            # The load-step gain, applied as the firmware does (filterpy's update would compute
            # the quiet gain from P), and P back at the quiet steady state.
            self.fast -= 1
            kf.x = kf.x + des.K_fast * e_p
            kf.P = des.P_post.copy()
        else:
            kf.update(np.array([[self.position + 0.5]]))
        mx = self.maxima
        for k, val in (("w", w0), ("d", d), ("i", i), ("e_p", e_p), ("adc", adc),
                       ("w", kf.x[1, 0]), ("d", kf.x[2, 0])):
            mx[k] = max(mx[k], abs(float(val)))
        self.current = i
        return float(kf.x[1, 0]), i


def current_fixed_point_error_bound(des: CurrentKalmanDesign, maxima: dict[str, float],
                                    modes: list[bool]) -> dict[str, Any]:
    """Bound on |fixed-point - float| of `KalmanCurrentQ16`'s speed (rad/s) and current (A)
    over a run in which the ADC never clips and both filters choose the same sign and the same
    gain (`modes`: per update, the fast gain taken) every period.

    Derivation, as `fixed_point_error_bound`: the firmware runs x' = (I - K H)(F x + G i) + K z
    with Q24 coefficients and each sum rounded once to Q16 (<= 2^-17). Its input i differs from
    the float one by the ADC scale's and offset's Q32 errors and the rounding of z, r_i. Against
    the exact recursion from the same state, e_k = A_k e_{k-1} + eta_k, A_k = (I - K_k H) F with
    K_k the gain of period k, |eta_k| <= |I - K_k H| (r_pred + |G| r_i) + r_upd,k (r_pred the
    prediction rows' coefficient errors times the operands' maxima plus rounding, r_upd =
    |dK_k| |e_p| + 2^-17). So |e_k| <= sum_j |A_k ... A_{j+1}| eta_j along the run's own gain
    sequence (the gains switch, so no single matrix power series bounds it: elementwise |A| of
    the quiet gain has a spectral radius above 1). `maxima`: w, d, i, e_p, adc."""
    c, cq = des.constants["coef_float"], des.constants["coef_q24"]
    dq = {k: abs(cq[k] / 2.0 ** Q_COEF - c[k]) for k in c}
    half = 2.0 ** -(Q_SIG + 1)
    mx = {k: float(maxima[k]) for k in ("w", "d", "i", "e_p", "adc")}
    k = des.constants
    d_apc = abs(k["amps_per_count_q32"] / 2.0 ** Q_ADC - k["amps_per_count"])
    d_off = abs(k["adc_offset_q32"] / 2.0 ** Q_ADC - k["adc_offset_amps"])
    r_i = d_apc * mx["adc"] + d_off + half
    r_pred = np.array([dq["pw"] * mx["w"] + dq["pd"] * mx["d"] + dq["pi"] * mx["i"] + half,
                       dq["ww"] * mx["w"] + dq["wd"] * mx["d"] + dq["wi"] * mx["i"] + half, 0.0])
    r_in = r_pred + np.abs(des.G[:, 0]) * r_i
    ikh = {False: np.eye(3) - des.K @ des.H, True: np.eye(3) - des.K_fast @ des.H}
    eta = {fast: np.abs(ikh[fast]) @ r_in
           + np.array([dq[f"{'f' if fast else 'k'}{i}"] * mx["e_p"] + half for i in range(3)])
           for fast in (False, True)}
    amat = {fast: ikh[fast] @ des.F for fast in (False, True)}
    total = np.zeros((len(modes), 3))
    for j, fast in enumerate(modes):
        phi = np.eye(3)
        for kk in range(j, len(modes)):
            if kk > j:
                phi = amat[modes[kk]] @ phi
                if np.abs(phi).max() < 1e-12:
                    break
            total[kk] += np.abs(phi) @ eta[fast]
    worst = total.max(axis=0) if len(modes) else np.zeros(3)
    return {"state": worst, "speed": float(worst[1]), "current": r_i}


# ---- the float reference: the same filter on filterpy's KalmanFilter --------------------------

class ReferenceFilter:
    """The float reference of `KalmanQ16`: filterpy's KalmanFilter with the design's matrices, P
    initialised at the steady-state covariance (so its gain is the steady-state gain at every
    step), fed exactly what the firmware is fed. Positions are absolute (unwrapped) counts."""

    def __init__(self, des: KalmanDesign):
        from filterpy.kalman import KalmanFilter  # noqa: PLC0415 - filterpy is a test-only oracle, not a run dependency

        self.des = des
        self.kf = KalmanFilter(dim_x=5, dim_z=2, dim_u=2)
        self.kf.F, self.kf.B, self.kf.H = des.F.copy(), des.B.copy(), des.H.copy()
        self.kf.Q, self.kf.R = des.Q.copy(), des.R.copy()
        c = des.constants
        self.modulus, self.full_scale = c["encoder_modulus"], c["adc_full_scale"]
        self.amps_per_count, self.offset = c["amps_per_count"], c["adc_offset_amps"]
        self.cp = c["coef_float"]["cp"]
        self.last: int | None = None
        self.position = 0
        self.u2 = 0.0
        self.negative = False
        # Running maxima of every operand the fixed-point bound needs (fixed_point_error_bound).
        self.maxima = dict.fromkeys(("w", "d", "u", "dp", "dw", "e_p", "e_i", "adc"), 0.0)

    def _track(self, **values: float) -> None:
        mx = self.maxima
        for k, v in values.items():
            v = abs(float(v))
            if v > mx[k]:
                mx[k] = v

    def update(self, raw_count: int, adc: int, u_prev: float) -> tuple[float, float]:
        kf, des = self.kf, self.des
        if self.last is None:
            self.last, self.position, self.u2 = raw_count, 0, u_prev
            kf.x = np.array([[0.5], [0.0], [0.0], [0.5], [0.0]])
            kf.P = des.P_post.copy()
            return 0.0, 0.0
        delta = (raw_count - self.last + self.modulus // 2) % self.modulus - self.modulus // 2
        self.last = raw_count
        self.position += delta
        uv = np.array([[u_prev], [self.u2]])
        kf.predict(u=uv)
        x = kf.x[:, 0]
        feed = des.Dm @ uv
        pred = des.H @ kf.x + feed
        e_p = self.position + 0.5 - float(pred[0, 0])
        i_pred = float(pred[1, 0])
        self._track(w=x[W], d=x[D], u=u_prev, dp=x[P] - x[PP], dw=x[W] - x[WP], e_p=e_p, adc=adc)
        if adc >= self.full_scale:
            # ADC clipped: the encoder alone, with its own steady-state gain (and P kept at the
            # joint steady state, so the next period's gain is the steady-state one again).
            kf.x = kf.x + des.K_enc * e_p
            kf.P = des.P_post.copy()
        else:
            i_enc = i_pred - self.cp * e_p
            if abs(i_enc) > des.sign_threshold or abs(e_p) > des.encoder_gate:
                self.negative = i_enc < 0
            else:
                self.negative = i_pred + des.lam * e_p < 0
            mag = adc * self.amps_per_count - self.offset
            z_i = -mag if self.negative else mag
            self._track(e_i=z_i - i_pred)
            kf.update(np.array([[self.position + 0.5], [z_i]]) - feed)
        x = kf.x[:, 0]
        self._track(w=x[W], d=x[D], dp=x[P] - x[PP], dw=x[W] - x[WP])
        out = des.H @ kf.x + des.Dm @ uv
        self.u2 = u_prev
        return float(kf.x[W, 0]), float(out[1, 0])


# ---- the fixed-point error bound --------------------------------------------------------------

def fixed_point_error_bound(des: KalmanDesign, maxima: dict[str, float]) -> dict[str, Any]:
    """Bound on |fixed-point - float| of the speed (rad/s) and current (A) estimates.

    `maxima` bounds the magnitudes of the signals over the run: w, d, u (V), dp (counts advanced
    per period), dw (speed change per period), e_p (counts), e_i (A), adc (counts).

    Derivation. The firmware runs x' = (I - K H)(F x + B u) + K (z - D u) with every coefficient
    c replaced by its Q24 value c_q (|c_q - c| known) and each accumulation rounded once to Q16
    (<= 2^-17). Against the exact recursion started from the same (exactly representable) state,
    the error e obeys e_{k+1} = A e_k + eta_k with A = (I - K H) F and a local error
    |eta| <= |I - K H| r_pred + |K_i| r_zi + r_upd elementwise, where
        r_pred = [sum |dc| |operand| + 2^-17 for dp and for w; 0 for d, p_prev, w_prev (copies)]
        r_zi   = error of the current innovation: its prediction's coefficient and rounding
                 errors plus the ADC scale's (|d(1/728)| adc + 2^-17)
        r_upd  = |dK_p| |e_p| + |dK_i| |e_i| + 2^-17 per state.
    Hence |e_k| <= sum_n |A^n| eta (summed until the terms vanish). The speed bound is that
    sum's w entry; the current output adds |H_I| |e| and its own coefficient and rounding error.
    First order: the operands' fixed-point values differ from the float ones by the bound
    itself, negligible against the maxima (callers give maxima with a margin). It assumes both
    filters choose the same current sign every period (the test checks that separately)."""
    c, cq = des.constants["coef_float"], des.constants["coef_q24"]
    dq = {k: abs(cq[k] / 2.0 ** Q_COEF - c[k]) for k in c}
    half = 2.0 ** -(Q_SIG + 1)
    mx = {k: float(maxima[k]) for k in ("w", "d", "u", "dp", "dw", "e_p", "e_i", "adc")}
    r_pred = np.zeros(5)
    r_pred[P] = dq["pw"] * mx["w"] + dq["pd"] * mx["d"] + (dq["pu"] + dq["pv"]) * mx["u"] + half
    r_pred[W] = dq["ww"] * mx["w"] + dq["wd"] * mx["d"] + (dq["wu"] + dq["wv"]) * mx["u"] + half
    r_current = (dq["cu1"] * mx["u"] + dq["cu2"] * mx["u"] + dq["cp"] * mx["dp"] + dq["cw"] * mx["dw"]
                 + half)
    k = des.constants
    d_apc = abs(k["amps_per_count_q32"] / 2.0 ** Q_ADC - k["amps_per_count"])
    d_off = abs(k["adc_offset_q32"] / 2.0 ** Q_ADC - k["adc_offset_amps"])
    r_zi = r_current + d_apc * mx["adc"] + d_off + half
    r_upd = np.array([dq[f"k{i}p"] * mx["e_p"] + dq[f"k{i}i"] * mx["e_i"] + half for i in range(5)])
    ikh = np.eye(5) - des.K @ des.H
    eta = np.abs(ikh) @ r_pred + np.abs(des.K[:, 1]) * r_zi + r_upd
    A = des.closed_loop
    total = np.zeros(5)
    power = np.eye(5)
    for _ in range(100000):
        total += np.abs(power) @ eta
        power = A @ power
        if np.abs(power).max() < 1e-12:
            break
    else:
        raise ValueError("error bound series did not converge")
    h_i = np.abs(des.H[1])
    return {"state": total, "speed": float(total[W]),
            "current": float(h_i @ total + r_current), "local": eta}


# ---- output -----------------------------------------------------------------------------------

def write_constants(des: KalmanDesign | CurrentKalmanDesign, path: str | Path) -> None:
    """Write the constants as JSON, atomically (a temporary file renamed over the target), byte
    for byte the kalman.json a firmware image carries."""
    write_atomic(path, document_bytes(des.constants))


def summary(des: KalmanDesign) -> str:
    c = des.constants
    lines = [f"Kalman design ({FORMAT}): Ts {des.ts} s, params sha256 {c['params_sha256'][:12]}",
             f"  states {', '.join(STATE_NAMES)}",
             "  closed-loop poles |(I-KH)F|: "
             + ", ".join(f"{abs(z):.4f}" for z in sorted(np.linalg.eigvals(des.closed_loop), key=abs)),
             f"  steady-state std: speed {math.sqrt(des.P_post[W, W]):.4f} rad/s, "
             f"load {math.sqrt(des.P_post[D, D]):.4f} A, position {math.sqrt(des.P_post[P, P]):.4f} counts",
             f"  sign rule: lam {des.lam:.6f} A/count, encoder-current threshold "
             f"{des.sign_threshold:.4f} A, counter-innovation gate {des.encoder_gate:.4f} counts",
             "  gain K (columns: count innovation, current innovation):"]
    for i, name in enumerate(STATE_NAMES):
        lines.append(f"    {name:20s} {des.K[i, 0]: .6e} {des.K[i, 1]: .6e}   (encoder only {des.K_enc[i, 0]: .6e})")
    lines.append("  Q8.24 coefficients: " + ", ".join(f"{k}={v}" for k, v in c["coef_q24"].items()
                                                     if not k.startswith(("k", "e"))))
    return "\n".join(lines)


def summary_current(des: CurrentKalmanDesign) -> str:
    c = des.constants
    poles = {name: ", ".join(f"{abs(z):.4f}" for z in sorted(np.linalg.eigvals(a), key=abs))
             for name, a in (("quiet", des.closed_loop), ("step", des.closed_loop_fast))}
    return "\n".join([
        f"Kalman design ({FORMAT}, current-commanded drive): Ts {des.ts} s, params sha256 "
        f"{c['params_sha256'][:12]}",
        f"  states {', '.join(CURRENT_STATE_NAMES)}; input: the measured mean current",
        f"  inner loop: limit {c['voltage_limit']} V ({des.drive_limit:.4f} A at rest), lag "
        f"{c['current_lag_s'] * 1e3:.3f} ms + command delay {c['command_delay_s'] * 1e3:.3f} ms",
        f"  closed-loop poles |(I-KH)F|: quiet load {poles['quiet']}; load step {poles['step']}",
        f"  steady-state std (quiet): speed {math.sqrt(des.P_post[1, 1]):.4f} rad/s, "
        f"load {math.sqrt(des.P_post[2, 2]):.4f} A, position {math.sqrt(des.P_post[0, 0]):.4f} counts",
        f"  step gate {des.step_gate:.4f} counts, hold {c['step_hold']} periods",
        "  gain K quiet / step: " + ", ".join(f"{n} {des.K[i, 0]:.6e} / {des.K_fast[i, 0]:.6e}"
                                              for i, n in enumerate(CURRENT_STATE_NAMES))])


def _add_args(ap: argparse.ArgumentParser) -> None:
    ap.add_argument("--params", help="robot parameter file (none: the built-in X80 set)")
    ap.add_argument("--ts", type=float, default=DEFAULT_TS, help="control period, s")
    ap.add_argument("--load-noise", type=float,
                    help=f"load random walk, A (equivalent armature current) per sqrt(period) "
                         f"(default: {DEFAULT_LOAD_NOISE} voltage model, {DEFAULT_CURRENT_LOAD_NOISE} current)")
    ap.add_argument("--speed-noise", type=float, default=DEFAULT_SPEED_NOISE,
                    help="speed process noise, wheel rad/s per sqrt(period)")
    ap.add_argument("--command-delay", type=float, default=0.0,
                    help="seconds after the sample instant that a command takes effect (the board's latency)")
    ap.add_argument("--model", choices=("voltage", "current"), default="voltage",
                    help="the drive the filter is for: voltage-commanded, or current-commanded "
                         "(an inner current loop; its input is the measured current)")
    ap.add_argument("--voltage-limit", type=float,
                    help="current model: the inner loop's voltage limit, V (default: the battery)")
    ap.add_argument("--current-lag", type=float,
                    help="current model: the inner loop's lag after a step, s (default: measured "
                         "on the emulator's current driver)")
    ap.add_argument("--out", help="write the fixed-point constants to this JSON file")


def add_parsers(sub: Any) -> None:
    p = sub.add_parser("kalman", help="design the firmware's Kalman filter (its constants as JSON)",
                       formatter_class=DefaultsHelpFormatter,
                       description=__doc__.split("\n")[0] if __doc__ else None)
    _add_args(p)
    p.set_defaults(func=cmd_kalman)


def cmd_kalman(args: argparse.Namespace) -> int:
    """Bad input raises InputError (the caller prints one line and exits 2)."""
    try:
        params = load_params(args.params)
    except ParamsError as exc:
        raise InputError(str(exc)) from None
    des: KalmanDesign | CurrentKalmanDesign
    if args.model == "current":
        des = design_current(params, args.ts, voltage_limit=args.voltage_limit,
                             load_noise=args.load_noise if args.load_noise is not None else DEFAULT_CURRENT_LOAD_NOISE,
                             speed_noise=args.speed_noise, current_lag=args.current_lag,
                             command_delay=args.command_delay)
        print(summary_current(des))
    else:
        des = design(params, args.ts, load_noise=args.load_noise if args.load_noise is not None else DEFAULT_LOAD_NOISE,
                     speed_noise=args.speed_noise, command_delay=args.command_delay)
        print(summary(des))
    if args.out:
        try:
            write_constants(des, args.out)
        except OSError as exc:
            raise InputError(f"cannot write {args.out}: {exc.strerror}") from None
        print(f"wrote {args.out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.kalman_design",
                                 formatter_class=DefaultsHelpFormatter,
                                 description=__doc__.split("\n")[0] if __doc__ else None)
    _add_args(ap)
    try:
        return cmd_kalman(ap.parse_args(argv))
    except InputError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
