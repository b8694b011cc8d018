"""Identification of the robot's motor and road-load parameters from logged runs: an output-error
fit of the project's own plant (plant_emulator/model.py `Plant`) to what the board reported.

Input (`Measurements`, one per log; hil/cmd_identify.py reads them from deploy, HIL and sim
folders): the voltage applied in each period, the encoder counts at each sample and the current
AD of each period. The fit simulates the plant on the logged voltages, at the board's own plant
step, and compares what its sensors would have read:
- encoder: the wheel's travel in counts. The board's counter truncates (floor) in the motor's
  own sense, so a wheel-forward count reads on average half a count below the travel (above,
  for a mirrored motor); `count_offset` says which. Its error is the quantisation (uniform, SD
  1/sqrt(12) count) as long as the model is right.
- current: the AD of the magnitude of the period's mean current, AD = |I|*counts_per_amp +
  offset + noise, rounded and clipped at 0: near zero current its mean is not |I|*k but the
  mean of a clipped normal (`expected_ad`), which the fit uses, so that the coasting and rest
  periods do not bias it. The AD's magnitude carries no sign; the plant's current does, and
  the fit compares magnitudes.

Weights: each channel's residuals are divided by their own RMS (a first pass with the nominal
noise, then the RMS of its residuals), so the counts and the ADs count by their information.
Uncertainty: the Gauss-Newton covariance at the optimum, each channel's rows deflated by its
residuals' lag-1 autocorrelation ((1 + rho)/(1 - rho), the variance of an AR(1) mean), so that
slowly varying model error does not pass for independent samples.

What the data can separate (straight runs on level ground, the current and the wheel angle
measured): i = (g V - Ka N w)/Ra once the electrical transient (La/Ra, below a millisecond) is
over, and J_eff N/Ka dw/dt = i - D N/Ka w - road/Ka (w the wheel speed). So the brush drop g
scales Ra and Ka together and is not separable (held at its prior, the paper's 2 %); the gear
ratio, the mass, the mass factor and the gearbox efficiency only enter through J_eff and the
rolling torque f*m*g*r/(2*eta*N), so the rotor inertia and the rolling coefficient are fitted
with them held at their priors; La does not show at a 50 ms period. The gearbox efficiency
shows in part, but only through the model's overrun law (driving backwards on the level, the
rolling torque counts as the wheel driving the motor and passes overrun_efficiency instead of
1/eta): an artefact of eq 4 on level ground, not a measurement of eta, so it is held too.
`separability` measures each of these on the data: how much of its effect the free parameters
explain.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy.optimize import least_squares
from scipy.special import erf

from hil.errors import InputError
from plant_emulator.model import Plant
from plant_emulator.params import ParamsError, RobotParams, params_from_values
from plant_emulator.terrain import Terrain

# Fitted: the motor's resistance and constant, the effective inertia (as the rotor's part, the
# chassis' held at its prior), viscous damping, rolling resistance.
FREE = ("armature_resistance", "motor_constant", "rotor_inertia", "viscous_damping", "rolling_coefficient")
# Held at their prior; `separability` shows on the data why.
HELD = ("brush_drop_fraction", "gear_ratio", "mass", "gearbox_efficiency", "armature_inductance")
QUANTISATION_SD = 1.0 / math.sqrt(12.0)     # counts: a uniform error over one count
SEPARABLE_R2 = 0.999        # a held parameter whose effect the free ones explain to this: not separable
UNOBSERVABLE = 1e-3         # ... whose effect is this small against the free ones': not observable

# Bad data (InputError, before any fit).
MIN_PERIODS_S = 10.0        # seconds of log at least (the experiment's first direction and more)
MIN_VOLTAGE_SD = 0.5        # V: the commands must vary at least this much
MIN_MOVING_FRACTION = 0.2   # of the periods with |V| > 1 V, the share in which a wheel's count changes
# Current ADs this close to the full scale: clipped, or past where a real current mirror is linear
# (also the firmware supervisor's over-current limit, hil/flash.py).
SATURATION_FRACTION = 0.95


@dataclass(frozen=True)
class Measurements:
    """One log, as the board reported it. Row k of `volts` and `current` is the period after
    sample k; `counts` has one row more (the samples at both ends of each period)."""
    name: str
    sha256: str                  # of the log's files (the identified file names its logs by it)
    ts: float                    # the sample period
    plant_ts: float              # the plant's step that reproduces the board (the board's loop)
    terrain: Terrain
    volts: np.ndarray            # (n, 2) V applied per period, left and right
    counts: np.ndarray           # (n + 1, 2) wheel-forward counts since the first sample
    count_offset: tuple[float, float]   # mean quantiser offset per wheel while moving
    current_ad: np.ndarray       # (n, 2) AD readings: magnitude of each period's mean current
    params_sha256: str           # the prior parameters the run was made with
    setup: dict[str, Any] = field(default_factory=dict)   # what must agree between logs

    @property
    def n(self) -> int:
        return int(self.volts.shape[0])


@dataclass
class Prediction:
    counts: np.ndarray           # (n + 1, 2) travel in counts
    current: np.ndarray          # (n, 2) mean current per period, signed (A)
    energy_j: float              # sum of v * i over both motors


def simulate(params: RobotParams, m: Measurements) -> Prediction:
    """The plant on the logged voltages from rest: each period's voltage held over the plant
    steps of that period (the board's loop ticks), the currents averaged over them."""
    plant = Plant(params, m.terrain, m.plant_ts)
    sub = max(1, round(m.ts / m.plant_ts))
    cpm = params.counts_per_meter
    counts = np.zeros((m.n + 1, 2))
    current = np.zeros((m.n, 2))
    volts = m.volts.tolist()
    x = plant.x
    for k in range(m.n):
        vl, vr = volts[k]
        il = ir = 0.0
        if vl == vr == 0.0 and x[0] == x[1] == x[2] == x[3] == 0.0 and m.terrain.slopes_deg == (0.0,):
            # No current, no speed, no voltage, level ground: it stays where it is.
            counts[k + 1] = counts[k]
            continue
        for _ in range(sub):
            plant.step(vl, vr)
            il += plant.mean_current[0]
            ir += plant.mean_current[1]
        current[k] = (il / sub, ir / sub)
        s_l, s_r = plant.wheel_travel
        counts[k + 1] = (s_l * cpm, s_r * cpm)
    return Prediction(counts, current, plant.energy_j)


def expected_ad(mu: np.ndarray, sigma: float) -> np.ndarray:
    """Mean of max(round(mu + sigma*Z), 0): the AD of a magnitude mu (in counts) with normal
    noise, rounded and clipped at 0, as the mean of max(Y, -1/2) (the rounding, for sigma of a
    count or more, is a zero-mean error otherwise)."""
    a = mu + 0.5
    z = a / sigma
    cdf = 0.5 * (1.0 + erf(z / math.sqrt(2.0)))
    pdf = np.exp(-0.5 * z * z) / math.sqrt(2.0 * math.pi)
    out: np.ndarray = a * cdf + sigma * pdf - 0.5
    return out


def check_measurements(m: Measurements, params: RobotParams) -> None:
    """Bad data: InputError naming the log and what is wrong with it."""
    seconds = m.n * m.ts
    if seconds < MIN_PERIODS_S:
        raise InputError(f"{m.name}: log too short: {m.n} periods ({seconds:.1f} s); identification needs "
                         f"at least {MIN_PERIODS_S:g} s (x80hil deploy --experiment identify --duration 30)")
    full = params.current_adc_full_scale
    over = m.current_ad >= SATURATION_FRACTION * full
    if over.any():
        k = int(np.argmax(over.any(axis=1)))
        raise InputError(f"{m.name}: saturated current: {int(over.sum())} AD readings at or above "
                         f"{100 * SATURATION_FRACTION:g} % of the full scale {full} (first at {k * m.ts:.2f} s); "
                         "the fit cannot use a clipped current: lower --voltage-limit")
    if float(m.volts.std()) < MIN_VOLTAGE_SD or float(np.abs(m.volts).max()) < 1.0:
        raise InputError(f"{m.name}: no excitation: the voltage varies by {m.volts.std():.2f} V (SD) and "
                         f"peaks at {np.abs(m.volts).max():.2f} V; identification needs steps of a few volts "
                         "(x80hil deploy --experiment identify)")
    driven = np.abs(m.volts).max(axis=1) > 1.0
    moved = np.diff(m.counts, axis=0) != 0
    for wheel, side in enumerate(("left", "right")):
        share = float(moved[driven, wheel].mean())
        if share < MIN_MOVING_FRACTION:
            raise InputError(f"{m.name}: encoder stuck: the {side} wheel's count changed in {100 * share:.0f} % "
                             f"of the {int(driven.sum())} periods driven above 1 V")
    if not np.all(m.counts[0] == 0):
        raise InputError(f"{m.name}: the counts must start from 0 at the first sample")


@dataclass
class Fit:
    params: RobotParams                     # the prior with the free values replaced
    prior: RobotParams
    free: tuple[str, ...]
    estimate: dict[str, float]
    standard_error: dict[str, float]
    ci95: dict[str, tuple[float, float]]
    correlation: list[list[float]]
    residuals: dict[str, Any]               # per log and channel: RMS, mean, lag-1 autocorrelation
    separability: dict[str, dict[str, Any]]
    current_noise_ad: float                 # the AD's noise SD the residuals show
    iterations: int                         # simulations of every log (the Jacobians' included)
    cost: float
    seconds: float = 0.0


class _Problem:
    """The residual function of the fit over several logs, in relative parameters x = value/prior."""

    def __init__(self, logs: Sequence[Measurements], prior: RobotParams, names: Sequence[str]):
        self.logs, self.prior, self.names = list(logs), prior, tuple(names)
        self.base = prior.values()
        self.scale = np.array([self.base[k] for k in self.names], dtype=float)
        self.sd_counts = [np.full(2, QUANTISATION_SD) for _ in self.logs]
        self.sd_ad = [np.full(2, max(prior.current_adc_noise, 1.0)) for _ in self.logs]
        self.ad_sigma = max(prior.current_adc_noise, QUANTISATION_SD)
        self.simulations = 0

    def params(self, x: np.ndarray) -> RobotParams:
        values: dict[str, object] = dict(self.base)
        for name, xi, s in zip(self.names, x, self.scale):
            values[name] = float(xi * s)
        try:
            return params_from_values(values, "identification")
        except ParamsError as exc:            # a step outside the physical range
            raise ValueError(str(exc)) from None

    def channels(self, x: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per log: (count residuals (n, 2), AD residuals (n, 2)), unweighted."""
        p = self.params(x)
        self.simulations += 1
        out = []
        k_ad, off = p.current_adc_counts_per_amp, p.current_adc_offset
        for m in self.logs:
            pred = simulate(p, m)
            c = pred.counts[1:]
            quant = np.array(m.count_offset) * np.minimum(np.abs(c), 1.0)
            r_c = m.counts[1:] - (c + quant)
            r_a = m.current_ad - expected_ad(np.abs(pred.current) * k_ad + off, self.ad_sigma)
            out.append((r_c, r_a))
        return out

    def residuals(self, x: np.ndarray) -> np.ndarray:
        parts = []
        for (r_c, r_a), sc, sa in zip(self.channels(x), self.sd_counts, self.sd_ad):
            parts += [(r_c / sc).ravel(), (r_a / sa).ravel()]
        return np.concatenate(parts)

    def reweight(self, x: np.ndarray) -> None:
        """Each channel's SD from its residuals (not below the nominal noise)."""
        for i, (r_c, r_a) in enumerate(self.channels(x)):
            self.sd_counts[i] = np.maximum(np.sqrt(np.mean(r_c ** 2, axis=0)), QUANTISATION_SD)
            moving = np.abs(self.logs[i].current_ad) > 3 * self.ad_sigma
            sd = np.array([np.sqrt(np.mean(r_a[moving[:, w], w] ** 2)) if moving[:, w].any() else 1.0
                           for w in (0, 1)])
            self.sd_ad[i] = np.maximum(sd, QUANTISATION_SD)
        self.ad_sigma = float(np.mean(self.sd_ad))


def _lag1(r: np.ndarray) -> float:
    r = r - r.mean()
    den = float(r @ r)
    return 0.0 if den == 0 else float(r[1:] @ r[:-1]) / den


def fit(logs: Sequence[Measurements], prior: RobotParams, free: Sequence[str] = FREE,
        held: Sequence[str] = HELD) -> Fit:
    """Fit `free` (relative to the prior, from the prior) to every log at once."""
    for m in logs:
        check_measurements(m, prior)
    problem = _Problem(logs, prior, free)
    x0 = np.ones(len(free))
    lower = np.array([0.0 if k in ("viscous_damping", "rolling_coefficient") else 0.05 for k in free])
    upper = np.full(len(free), 20.0)
    kw: dict[str, Any] = {"bounds": (lower, upper), "diff_step": 1e-4, "x_scale": 1.0, "xtol": 1e-8,
                          "ftol": 1e-8}
    first = least_squares(problem.residuals, x0, max_nfev=60, **kw)
    problem.reweight(first.x)
    res = least_squares(problem.residuals, first.x, max_nfev=40, **kw)
    r, jac = res.fun, res.jac           # the weighted residuals and their Jacobian at the optimum
    # Rows per channel, deflated by each channel's autocorrelation.
    deflate = np.ones_like(r)
    summary: dict[str, Any] = {}
    pos = 0
    for m, (r_c, r_a), sc, sa in zip(logs, problem.channels(res.x), problem.sd_counts, problem.sd_ad):
        entry = {}
        for name, raw, sd in (("counts", r_c, sc), ("current_ad", r_a, sa)):
            for w, side in enumerate(("left", "right")):
                rho = min(max(_lag1(raw[:, w]), 0.0), 0.95)
                entry[f"{name}_{side}"] = {"rms": float(np.sqrt(np.mean(raw[:, w] ** 2))),
                                           "mean": float(raw[:, w].mean()), "lag1": rho, "sd_used": float(sd[w])}
            # ravel order: rows (periods) then wheels
            n = raw.size
            f = np.array([(1 + entry[f"{name}_{s}"]["lag1"]) / (1 - entry[f"{name}_{s}"]["lag1"])
                          for s in ("left", "right")])
            deflate[pos:pos + n] = np.tile(f, n // 2)
            pos += n
        summary[m.name] = entry
    jw = jac / np.sqrt(deflate)[:, None]
    dof = max(r.size - len(free), 1)
    s2 = float(r @ r) / dof
    try:
        cov_x = np.linalg.inv(jw.T @ jw) * s2
    except np.linalg.LinAlgError:
        weakest = free[int(np.argmin(np.linalg.norm(jw, axis=0)))]
        raise InputError(f"these logs do not determine every parameter (the fit's Jacobian is singular; "
                         f"least visible: {weakest}): excite the drive more (x80hil deploy --experiment "
                         f"identify)") from None
    se_x = np.sqrt(np.diag(cov_x))
    corr = cov_x / np.outer(se_x, se_x)
    estimate = {k: float(x * s) for k, x, s in zip(free, res.x, problem.scale)}
    se = {k: float(e * s) for k, e, s in zip(free, se_x, problem.scale)}
    ci = {k: (estimate[k] - 1.96 * se[k], estimate[k] + 1.96 * se[k]) for k in free}
    sep = separability(problem, res.x, jac, held)
    return Fit(problem.params(res.x), prior, tuple(free), estimate, se, ci, corr.tolist(), summary, sep,
               problem.ad_sigma, problem.simulations, float(res.cost))


def separability(problem: _Problem, x: np.ndarray, jac_free: np.ndarray,
                 held: Sequence[str]) -> dict[str, dict[str, Any]]:
    """For each held parameter: the effect of a relative change of it on the weighted residuals,
    how much of it the free parameters can mimic (R^2 of its column regressed on theirs), and
    with which (the regression's coefficients: the relative changes of the free parameters that
    compensate a +1 relative change of the held one)."""
    out: dict[str, dict[str, Any]] = {}
    p = problem.params(x)
    base = p.values()
    r0 = problem.residuals(x)
    size = float(np.linalg.norm(jac_free, axis=0).max())
    for name in held:
        h = 1e-3
        values: dict[str, object] = dict(base)
        if name == "brush_drop_fraction":
            values[name] = float(base[name]) + h       # a fraction near 0: an absolute step
        else:
            values[name] = float(base[name]) * (1 + h)
        held_problem = _Problem(problem.logs, params_from_values(values, "separability"), problem.names)
        held_problem.sd_counts, held_problem.sd_ad, held_problem.ad_sigma = (
            problem.sd_counts, problem.sd_ad, problem.ad_sigma)
        col = (held_problem.residuals(x * problem.scale / held_problem.scale) - r0) / h
        norm = float(np.linalg.norm(col))
        beta, *_ = np.linalg.lstsq(jac_free, col, rcond=None)
        rest = col - jac_free @ beta
        r2 = 1.0 - float(rest @ rest) / norm ** 2 if norm > 0 else 1.0
        if norm < UNOBSERVABLE * size:
            verdict = "not observable in these logs (its effect is below the noise)"
        elif r2 > SEPARABLE_R2:
            partners = [problem.names[i] for i in np.argsort(-np.abs(beta))[:2] if abs(beta[i]) > 0.05]
            verdict = f"not separable from {', '.join(partners)}"
        else:
            verdict = (f"separable only in part (R² {r2:.2f}); held at its prior, since on the level only "
                       "the model's overrun law tells it apart (backwards, the rolling torque passes "
                       "overrun_efficiency, forwards 1/gearbox_efficiency)" if name == "gearbox_efficiency"
                       else f"separable in these logs (R² {r2:.2f}); held at its prior")
        out[name] = {"effect_vs_free": norm / size, "r2_by_free": r2,
                     "compensation": {k: float(b) for k, b in zip(problem.names, -beta)}, "verdict": verdict}
    return out


def validation_errors(params: RobotParams, m: Measurements, measured_energy_j: float | None) -> dict[str, Any]:
    """The plant with `params` on a log's voltages against what the board reported: wheel speed
    (count difference per period), current (the AD's magnitude) and energy."""
    pred = simulate(params, m)
    cpm = params.counts_per_meter
    v_meas = np.diff(m.counts, axis=0) / m.ts / cpm
    v_pred = np.diff(pred.counts, axis=0) / m.ts / cpm
    i_meas = m.current_ad / params.current_adc_counts_per_amp
    i_pred = np.abs(pred.current)
    # The board's energy: the AD's magnitude signed like the model's current, times the voltage.
    e_meas_ad = float((m.volts * i_meas * np.sign(pred.current)).sum() * m.ts)
    e_pred = float((m.volts * pred.current).sum() * m.ts)
    e_meas = measured_energy_j if measured_energy_j is not None else e_meas_ad
    travel_meas = float(m.counts[-1].mean() / cpm)
    travel_pred = float(pred.counts[-1].mean() / cpm)
    return {
        "periods": m.n,
        "speed_rms_error_mps": float(np.sqrt(np.mean((v_meas - v_pred) ** 2))),
        "speed_rms_mps": float(np.sqrt(np.mean(v_meas ** 2))),
        "current_rms_error_a": float(np.sqrt(np.mean((i_meas - i_pred) ** 2))),
        "current_rms_a": float(np.sqrt(np.mean(i_meas ** 2))),
        "energy_measured_j": e_meas,
        "energy_predicted_j": e_pred,
        "energy_error_pct": 100.0 * (e_pred - e_meas) / e_meas if e_meas else None,
        "final_distance_measured_m": travel_meas,
        "final_distance_predicted_m": travel_pred,
    }
