"""The minimum-energy crossing of a terrain by a deadline: the lower bound that `x80hil optimum`
computes, by two independent methods that check each other, and the fixed-step simulation of the
optimal controls that confirms it.

The model is the plant's (plant_emulator/model.py) running straight: both motors get the same
voltage, so the chassis is the rigid one, J_eff dw/dt = Ka i - D w - d(s, v) per motor, with d the
road torque of `RobotParams.through_gearbox` (eq 4 as the plant has it, with overrun_efficiency,
rolling resistance smoothed by tanh(v/v0)). The electrical dynamics are taken as quasi-static,
i = (g V - Ka w)/Ra with g = 1 - the brush drop: the time constant La/Ra (0.45 ms) is 2 % of a
20 ms control period. `quasi_static_error` bounds what that neglects, and the confirmation runs
the controls in the plant itself, inductance included.

Energy is both motors' electrical input 2 V i, counted from the start (at rest at s = 0) to the
finish line (s = the terrain's length, where the run record counts the run as crossed), net
(regeneration counted) or drawn (only what the battery gives: max(2 V i, 0)).

(a) `solve_dp`: dynamic programming over (distance, speed). Between two distance nodes the robot
    accelerates uniformly in time from one grid speed to another (the voltage that takes varies
    along the arc and must stay within the limit at both ends and the middle); the arc's time is
    exact and its energy is Simpson's rule in time, exact for the quadratic power of a uniform
    acceleration. Every DP path is thus a trajectory the continuous model can drive, and its
    energy approaches the optimum from above as the grid is refined. The deadline enters through
    a Lagrange multiplier on time, bisected until the path arrives by the deadline.
(b) `solve_collocation`: direct collocation (trapezoidal) in time with casadi and IPOPT, one
    phase per terrain segment (so the slope is constant within each and the NLP smooth), the
    phase durations free and their sum at most the deadline; the drawn energy as the integral of a
    slack p >= 2 V i, p >= 0.
The methods share only the model's equations (`Drive`).
"""
from __future__ import annotations

import importlib
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from types import ModuleType
from typing import Any

import numpy as np
from scipy.integrate import solve_ivp

from hil.errors import InputError
from plant_emulator.model import Plant
from plant_emulator.observe import to_finish
from plant_emulator.params import RobotParams, params_from_values
from plant_emulator.terrain import Terrain

OBJECTIVES = ("net", "drawn")
# Below this ground speed the full-voltage robot counts as stalled: it is the speed where the
# rolling-resistance smoothing (tanh(v/v0), v0 = 5 mm/s) takes over, so the model no longer
# describes climbing, only creeping.
STALL_SPEED = 0.01
DEFAULT_TS = 0.02


@dataclass(frozen=True)
class Limits:
    """What a crossing must meet: arrive at the finish line by `deadline_s` with |V| at most
    `voltage_limit_v` on both motors."""
    deadline_s: float
    voltage_limit_v: float


class Drive:
    """The straight-running drive with quasi-static armature current, per motor. Functions take a
    segment index j and work on floats, numpy arrays and casadi expressions alike (`tanh` and
    `where` say which library)."""

    def __init__(self, params: RobotParams, terrain: Terrain):
        p = params
        self.params, self.terrain = p, terrain
        self.gain, self.ra, self.ka, self.damping = (p.armature_gain, p.armature_resistance, p.motor_constant,
                                                     p.viscous_damping)
        self.j_eff = p.effective_inertia
        self.rad_per_m = 1.0 / p.meters_per_motor_radian       # motor radians per metre of travel
        self.v0 = p.rolling_smoothing_speed
        # through_gearbox's factor on a negative (overrunning) road torque
        self.overrun = p.gearbox_efficiency * p.overrun_efficiency
        self.terms = tuple(p.load_torque_terms(math.radians(a)) for a in terrain.slopes_deg)
        self.starts = (0.0, *terrain.boundaries_m)
        self.ends = (*terrain.boundaries_m, terrain.length_m)

    def road_torque(self, j: int, v: Any, tanh: Callable[[Any], Any] = np.tanh,
                    where: Callable[[Any, Any, Any], Any] = np.where) -> Any:
        """The plant's road_torque on segment j at ground speed v (through_gearbox, vectorised)."""
        rolling, gravity = self.terms[j]
        t = rolling * tanh(v / self.v0) + gravity
        return where(t >= 0, t, t * self.overrun)

    def acceleration(self, j: int, v: Any, volts: Any, tanh: Callable[[Any], Any] = np.tanh,
                     where: Callable[[Any, Any, Any], Any] = np.where) -> Any:
        """dv/dt (m/s^2) at ground speed v with both motors at `volts`."""
        w = v * self.rad_per_m
        i = (self.gain * volts - self.ka * w) / self.ra
        torque = self.ka * i - self.damping * w - self.road_torque(j, v, tanh, where)
        return torque / (self.j_eff * self.rad_per_m)

    def voltage_for(self, j: int, v: Any, accel: Any) -> Any:
        """The voltage that gives dv/dt = accel at speed v (inverse of `acceleration`)."""
        w = v * self.rad_per_m
        i = (self.j_eff * self.rad_per_m * accel + self.damping * w + self.road_torque(j, v)) / self.ka
        return (self.ra * i + self.ka * w) / self.gain

    def power(self, v: Any, volts: Any) -> Any:
        """Both motors' electrical input power (W) at speed v and voltage `volts`."""
        return 2.0 * volts * (self.gain * volts - self.ka * v * self.rad_per_m) / self.ra

    def segment_of(self, s: float) -> int:
        return self.terrain.segment_index(s)


# -- the fastest crossing: full voltage all the way ------------------------------------------------

@dataclass(frozen=True)
class FullVoltage:
    """The crossing at full voltage: no policy within the limit is faster (the acceleration rises
    with the voltage at every state, so full voltage gives the highest speed at every distance)."""
    time_s: float
    s: np.ndarray                # distance samples, m
    v: np.ndarray                # speed at them, m/s
    t: np.ndarray                # time at them, s
    segment_times: tuple[float, ...]


def full_voltage_crossing(drive: Drive, voltage_limit: float) -> FullVoltage:
    """Integrate the quasi-static drive at full voltage from rest; InputError where it stalls."""
    terrain = drive.terrain
    y = np.array([0.0, 0.0])
    t0 = 0.0
    ss, vs, ts, seg_times = [np.zeros(1)], [np.zeros(1)], [np.zeros(1)], []
    for j in range(len(terrain.lengths_m)):
        end = drive.ends[j]

        def rhs(_t: float, x: np.ndarray, j: int = j) -> list[float]:
            return [x[1], float(drive.acceleration(j, x[1], voltage_limit))]

        def arrive(_t: float, x: np.ndarray, end: float = end) -> float:
            return float(x[0] - end)

        def stall(_t: float, x: np.ndarray) -> float:
            return float(x[1] - STALL_SPEED)

        arrive.terminal = True          # type: ignore[attr-defined]
        stall.terminal = True           # type: ignore[attr-defined]
        stall.direction = -1            # type: ignore[attr-defined]
        # no segment takes longer than crawling its length at the stall speed
        t_max = t0 + terrain.lengths_m[j] / STALL_SPEED + 10.0
        sol = solve_ivp(rhs, (t0, t_max), y, events=(arrive, stall), rtol=1e-9, atol=1e-12, max_step=0.01)
        if sol.t_events[1].size or not sol.t_events[0].size:
            s_stop = float(sol.y[0, -1])
            raise InputError(
                f"terrain {terrain.name!r} cannot be climbed at the voltage limit {voltage_limit:g} V: at full "
                f"voltage the robot stalls (below {STALL_SPEED * 100:g} cm/s) at s = {s_stop:.2f} m, on segment "
                f"{j} ({terrain.slopes_deg[j]:g} deg, {drive.starts[j]:g}-{end:g} m)")
        t_end, y = float(sol.t_events[0][0]), sol.y_events[0][0].copy()
        y[0] = end
        s_j = sol.y[0, 1:].copy()
        s_j[-1] = end                   # the last sample is the event's
        ss.append(s_j)
        vs.append(sol.y[1, 1:])
        ts.append(sol.t[1:])
        seg_times.append(t_end - t0)
        t0 = t_end
    return FullVoltage(t0, np.concatenate(ss), np.concatenate(vs), np.concatenate(ts), tuple(seg_times))


# -- (a) dynamic programming over (distance, speed) ------------------------------------------------

@dataclass(frozen=True)
class Trajectory:
    """An optimal crossing at its nodes: distance, speed, time, voltage and both motors' power."""
    s: np.ndarray
    v: np.ndarray
    t: np.ndarray
    volts: np.ndarray
    power_w: np.ndarray
    energy_net_j: float
    energy_drawn_j: float
    held: bool                  # volts[k] is held from node k to k+1 (DP); else linear between nodes

    @property
    def time_s(self) -> float:
        return float(self.t[-1])

    def energy_j(self, objective: str) -> float:
        return self.energy_net_j if objective == "net" else self.energy_drawn_j

    def voltage_at(self, t: np.ndarray) -> np.ndarray:
        """The voltage at times t (the last held after the end)."""
        if self.held:
            out: np.ndarray = self.volts[np.clip(np.searchsorted(self.t, t, side="right") - 1, 0, self.t.size - 1)]
            return out
        return np.asarray(np.interp(t, self.t, self.volts))


@dataclass(frozen=True)
class DpResult:
    ds: float
    dv: float
    n_volts: int
    trajectory: Trajectory
    multiplier: float           # the Lagrange multiplier on time, J/s (0: the deadline does not bind)
    dual_bound_j: float         # E + multiplier*(T - deadline): no path on this grid does better
    solves: int




@dataclass(frozen=True)
class Arcs:
    """Arcs of constant voltage over a distance ds from speed v_a: where they end, how long they
    take and what they cost (both motors), broadcast over v_a and the voltages; `ok` is False
    where the robot stops before ds."""
    v_end: np.ndarray
    time: np.ndarray
    net: np.ndarray
    drawn: np.ndarray
    ok: np.ndarray


def constant_voltage_arcs(drive: Drive, j: int, ds: float, v_a: np.ndarray, volts: np.ndarray) -> Arcs:
    """Closed form on segment j, moving forward: with the rolling resistance saturated
    (tanh(v/v0) = 1, true to 4e-9 above 10 v0 = 5 cm/s, which a robot from rest passes within
    20 ms) the drive is linear, dv/dt = alpha(V) - beta v, so
        v(t) = v_inf + (v_a - v_inf) exp(-beta t),  s(t) = v_inf t + (v_a - v_inf)(1 - exp(-beta t))/beta,
    the time to cover ds is found by Newton's method on the monotone s(t), and the energy is exact:
    2 V/Ra (g V t - Ka N/r s) over any part of the arc. Drawn energy counts the part where
    v < g V/(Ka N/r) (the current positive) for V > 0, and all of it for V <= 0 (V i >= 0 then)."""
    d = drive
    beta = (d.ka * d.ka / d.ra + d.damping) / d.j_eff
    road = float(d.road_torque(j, np.array(np.inf)))
    scale = d.j_eff * d.rad_per_m
    v_a, volts = np.broadcast_arrays(np.asarray(v_a, dtype=float), np.asarray(volts, dtype=float))
    v_inf = (d.ka * d.gain * volts / d.ra - road) / scale / beta

    def dist(t: np.ndarray) -> np.ndarray:
        out: np.ndarray = v_inf * t + (v_a - v_inf) * -np.expm1(-beta * t) / beta
        return out

    with np.errstate(divide="ignore", invalid="ignore"):
        # where v_inf <= 0 the robot stops at t_stop, having covered dist(t_stop)
        t_stop = np.where(v_inf < 0, np.log((v_a - v_inf) / -v_inf) / beta, np.inf)
        reach = np.where(v_inf < 0, dist(np.where(np.isfinite(t_stop), t_stop, 0.0)), np.inf)
        ok = (v_inf > 0) | ((v_a > 0) & (reach >= ds))
        t_hi = np.where(v_inf > 0, ds / np.maximum(v_inf, 1e-300) + 1.0 / beta, np.where(ok, t_stop, 1.0))
    # Newton on s(t) = ds (s' = v > 0), kept inside a shrinking bracket, bisecting where a step leaves it
    lo, hi = np.zeros_like(t_hi), t_hi
    t = np.where(ok, np.minimum(ds / np.maximum(v_a, 1e-3), 0.5 * t_hi), 0.0)
    for _ in range(60):
        f = dist(t) - ds
        lo, hi = np.where(f < 0, t, lo), np.where(f < 0, hi, t)
        if not np.any(ok & (np.abs(f) > 1e-10 * ds)):
            break
        speed = v_inf + (v_a - v_inf) * np.exp(-beta * t)
        with np.errstate(divide="ignore", invalid="ignore"):
            step = t - f / speed
        t = np.where((step > lo) & (step < hi), step, 0.5 * (lo + hi))
    v_end = v_inf + (v_a - v_inf) * np.exp(-beta * t)
    k = d.ka * d.rad_per_m

    def energy(time: np.ndarray, distance: float | np.ndarray) -> np.ndarray:
        out: np.ndarray = 2.0 * volts / d.ra * (d.gain * volts * time - k * distance)
        return out

    net = energy(t, ds)
    # drawn: the speed v_z where the current changes sign, and the part of the arc below it
    v_z = d.gain * volts / k
    with np.errstate(divide="ignore", invalid="ignore"):
        t_z = np.clip(-np.log((v_z - v_inf) / (v_a - v_inf)) / beta, 0.0, t)
    t_z = np.where(np.isfinite(t_z), t_z, 0.0)
    s_z = dist(t_z)
    up = v_a < v_z                       # starts drawing: the drawn part is [0, t_z] (or all if it ends below)
    ends_below = v_end <= v_z
    drawn = np.where(volts <= 0, net,
                     np.where(up & ends_below, net,
                              np.where(up, energy(t_z, s_z),
                                       np.where(ends_below, energy(t - t_z, ds - s_z), 0.0))))
    return Arcs(v_end, t, net, np.maximum(drawn, 0.0), ok)


class DpGrid:
    """The DP's stages for one grid: distance step ds (each segment split evenly into steps of at
    most ds, so the slope changes only at nodes), speed step dv from 0 to just above the
    full-voltage profile's highest speed (no policy goes faster), and n_volts voltage levels
    across [-V_lim, V_lim]. Each stage holds one voltage level; the cost-to-go is interpolated
    linearly in speed between grid nodes. The path is then followed forward from rest with its
    own (off-grid) speeds, so it is a trajectory the model really drives."""

    def __init__(self, drive: Drive, limits: Limits, ds: float, dv: float, n_volts: int, v_max: float):
        self.drive, self.limits, self.ds, self.dv, self.n_volts = drive, limits, ds, dv, n_volts
        self.v = np.arange(int(math.ceil(1.02 * v_max / dv)) + 2) * dv
        vlim = limits.voltage_limit_v
        self.volts = np.linspace(-vlim, vlim, n_volts)
        steps = [max(1, int(math.ceil(length / ds - 1e-9))) for length in drive.terrain.lengths_m]
        self.stage_segment = np.repeat(np.arange(len(steps)), steps)
        self.step_m = [length / n for length, n in zip(drive.terrain.lengths_m, steps)]
        self.node_s = np.concatenate([[0.0], *[drive.starts[j] + self.step_m[j] * np.arange(1, n + 1)
                                               for j, n in enumerate(steps)]])
        self.node_s[-1] = drive.terrain.length_m
        self.arcs = [constant_voltage_arcs(drive, j, self.step_m[j], self.v[:, None], self.volts[None, :])
                     for j in range(len(steps))]
        # linear interpolation of the cost-to-go at each arc's end speed
        self.interp = [self._weights(a.v_end, a.ok) for a in self.arcs]

    def _weights(self, v_end: np.ndarray, ok: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        x = v_end / self.dv
        lo = np.clip(np.floor(x).astype(np.int64), 0, self.v.size - 2)
        frac = x - lo
        valid = ok & (v_end >= 0) & (v_end <= self.v[-1])
        return lo, np.where(valid, frac, 0.0), valid

    def _interp(self, cost: np.ndarray, lo: np.ndarray, frac: np.ndarray, valid: np.ndarray) -> np.ndarray:
        out: np.ndarray = np.where(valid, cost[lo] * (1.0 - frac) + cost[lo + 1] * frac, np.inf)
        return out

    def solve(self, objective: str, multiplier: float) -> Trajectory | None:
        """The path of least energy + multiplier*time (None: none reaches the finish)."""
        n_stages = self.stage_segment.size
        cost_to_go = np.empty((n_stages + 1, self.v.size))
        cost_to_go[-1] = 0.0                       # at the finish line, any speed
        stage_cost = [np.where(a.ok, getattr(a, objective) + multiplier * a.time, np.inf) for a in self.arcs]
        for k in range(n_stages - 1, -1, -1):
            j = self.stage_segment[k]
            q = stage_cost[j] + self._interp(cost_to_go[k + 1], *self.interp[j])
            cost_to_go[k] = q.min(axis=1)
        if not math.isfinite(cost_to_go[0, 0]):
            return None
        return self._forward(objective, multiplier, cost_to_go)

    def _forward(self, objective: str, multiplier: float, cost_to_go: np.ndarray) -> Trajectory:
        """Follow the policy from rest. At each node the voltage is chosen on the arcs of the two
        grid speeds either side, interpolated; the arc taken is then computed exactly from the
        path's own speed (all the voltages are tried if that one would stop the robot short)."""
        n_stages = self.stage_segment.size
        v = np.zeros(n_stages + 1)
        t = np.zeros(n_stages + 1)
        volts = np.zeros(n_stages + 1)
        net = drawn = 0.0
        for k in range(n_stages):
            j = self.stage_segment[k]
            g = self.arcs[j]
            i = min(int(v[k] / self.dv), self.v.size - 2)
            f = v[k] / self.dv - i
            ok = g.ok[i] & g.ok[i + 1]
            v_end = (1.0 - f) * g.v_end[i] + f * g.v_end[i + 1]
            q = (np.where(ok, (1.0 - f) * (getattr(g, objective)[i] + multiplier * g.time[i])
                          + f * (getattr(g, objective)[i + 1] + multiplier * g.time[i + 1]), np.inf)
                 + self._interp(cost_to_go[k + 1], *self._weights(v_end, ok)))
            choice = self.volts[int(q.argmin())]
            a = constant_voltage_arcs(self.drive, j, self.step_m[j], np.array([v[k]]), np.array([choice]))
            if not a.ok[0]:
                a = constant_voltage_arcs(self.drive, j, self.step_m[j], np.array([v[k]]), self.volts)
                q = (np.where(a.ok, getattr(a, objective) + multiplier * a.time, np.inf)
                     + self._interp(cost_to_go[k + 1], *self._weights(a.v_end, a.ok)))
                best = int(q.argmin())
                a = Arcs(*(np.array([getattr(a, x)[best]]) for x in ("v_end", "time", "net", "drawn", "ok")))
                choice = self.volts[best]
            v[k + 1], t[k + 1], volts[k] = a.v_end[0], t[k] + a.time[0], choice
            net += float(a.net[0])
            drawn += float(a.drawn[0])
        volts[-1] = volts[-2]
        return Trajectory(self.node_s.copy(), v, t, volts, self.drive.power(v, volts), net, drawn, held=True)


def solve_dp(drive: Drive, limits: Limits, objective: str, ds: float, dv: float, n_volts: int, v_max: float,
             multiplier_guess: float | None = None) -> DpResult:
    """The least-energy path on one grid that arrives by the deadline. The deadline enters as a
    multiplier on time, bisected (from a bracket around `multiplier_guess`, a coarser grid's,
    when given) to 1e-4: the result is the path of the smallest multiplier found that arrives in
    time, with the Lagrangian dual bound E + multiplier*(T - deadline) of the grid's optimum (no
    path of this grid's kind does better)."""
    g = DpGrid(drive, limits, ds, dv, n_volts, v_max)
    deadline = limits.deadline_s
    solves = 0

    def arrives(multiplier: float) -> Trajectory | None:
        nonlocal solves
        solves += 1
        tr = g.solve(objective, multiplier)
        return tr if tr is not None and tr.time_s <= deadline else None

    best = arrives(0.0)
    if best is not None:
        return DpResult(ds, dv, n_volts, best, 0.0, best.energy_j(objective), solves)
    lo, hi = 0.0, 1.0
    if multiplier_guess:
        lo, hi = multiplier_guess / 1.5, multiplier_guess * 1.5
        if arrives(lo) is not None:
            lo = 0.0
    while best is None:
        best = arrives(hi)
        if best is None:
            if hi > 1e6:
                raise InputError(f"the deadline {deadline:g} s cannot be met on the DP grid (ds {ds:g} m, "
                                 f"dv {dv:g} m/s, {n_volts} voltages); refine the grid")
            lo, hi = hi, 4.0 * hi
    while hi - lo > 1e-4 * hi:
        mid = 0.5 * (lo + hi)
        tr = arrives(mid)
        if tr is not None:
            hi, best = mid, tr
        else:
            lo = mid
    energy = best.energy_j(objective)
    return DpResult(ds, dv, n_volts, best, hi, energy + hi * (best.time_s - deadline), solves)


# -- (b) direct collocation with casadi and IPOPT --------------------------------------------------

def _casadi() -> ModuleType:
    """casadi, loaded on first use: only the collocation needs it, and it is the optional
    `optimum` extra (as OSQP is for mpc-qp)."""
    try:
        return importlib.import_module("casadi")
    except ImportError:
        raise InputError("x80hil optimum's collocation needs casadi: pip install -e '.[optimum]'") from None


@dataclass(frozen=True)
class CollocationResult:
    intervals: int
    trajectory: Trajectory
    iterations: int
    status: str


def solve_collocation(drive: Drive, limits: Limits, objective: str, intervals: int,
                      guess: FullVoltage, min_speed: float = 0.0, start: Trajectory | None = None) -> CollocationResult:
    """`_collocate` from `start` (a coarser mesh's answer) when given, and from the full-voltage
    crossing if that fails (IPOPT's restoration can declare a good start infeasible)."""
    if start is not None:
        try:
            return _collocate(drive, limits, objective, intervals, guess, min_speed, start)
        except InputError:
            pass
    return _collocate(drive, limits, objective, intervals, guess, min_speed, None)


def _collocate(drive: Drive, limits: Limits, objective: str, intervals: int, guess: FullVoltage,
               min_speed: float, start: Trajectory | None) -> CollocationResult:
    """Trapezoidal collocation in time, one phase per segment with its duration free (so the
    slope within each is constant and the NLP smooth), the intervals shared out by the
    full-voltage crossing's segment times; states s and v and the voltage at the nodes (linear
    between). The deadline is the sum of the phase durations. Started from the full-voltage
    crossing (feasible whenever the deadline is), not from the DP's answer. `min_speed` > 0 keeps
    the speed above it after the start (for `confirm`)."""
    ca = _casadi()
    terrain = drive.terrain
    n_seg = len(terrain.lengths_m)
    share = np.array(guess.segment_times) / guess.time_s
    per = np.maximum(4, np.round(share * intervals).astype(int))
    n = int(per.sum())
    opti = ca.Opti()
    s, v, u = opti.variable(n + 1), opti.variable(n + 1), opti.variable(n + 1)
    durations = opti.variable(n_seg)
    vlim = limits.voltage_limit_v
    tanh, where = ca.tanh, ca.if_else
    power = drive.power(v, u)
    energy = 0
    if objective == "drawn":
        drawn = opti.variable(n + 1)
        opti.subject_to(drawn >= power)
        opti.subject_to(drawn >= 0)
        rate = drawn
    else:
        rate = power
    first = 0
    for j in range(n_seg):
        k = np.arange(first, first + per[j])
        h = durations[j] / per[j]
        a0 = drive.acceleration(j, v[k], u[k], tanh, where)
        a1 = drive.acceleration(j, v[k + 1], u[k + 1], tanh, where)
        opti.subject_to(s[k + 1] - s[k] == h / 2 * (v[k] + v[k + 1]))
        opti.subject_to(v[k + 1] - v[k] == h / 2 * (a0 + a1))
        energy = energy + h / 2 * ca.sum1(rate[k] + rate[k + 1])
        opti.subject_to(s[first + per[j]] == drive.ends[j])
        first += per[j]
    opti.subject_to(s[0] == 0)
    opti.subject_to(v[0] == 0)
    opti.subject_to(opti.bounded(-vlim, u, vlim))
    opti.subject_to(v >= 0)
    if min_speed > 0:
        opti.subject_to(v[1:] >= min_speed)
    opti.subject_to(durations >= 1e-3)
    opti.subject_to(ca.sum1(durations) <= limits.deadline_s)
    opti.minimize(energy)
    # the start: the full-voltage crossing (or `start`), node times spread evenly within each segment
    if start is None:
        t_src, s_src, v_src, u_src = guess.t, guess.s, guess.v, np.full(guess.t.size, vlim)
    else:
        t_src, s_src, v_src, u_src = start.t, start.s, start.v, start.volts
    seg_times = np.diff(np.interp([0.0, *drive.ends], s_src, t_src))
    t_guess = np.concatenate([[0.0], *[np.cumsum(np.full(per[j], seg_times[j] / per[j])) + seg_times[:j].sum()
                                        for j in range(n_seg)]])
    v0, u0 = np.interp(t_guess, t_src, v_src), np.interp(t_guess, t_src, u_src)
    opti.set_initial(s, np.interp(t_guess, t_src, s_src))
    opti.set_initial(v, v0)
    opti.set_initial(u, u0)
    opti.set_initial(durations, seg_times)
    if objective == "drawn":
        opti.set_initial(drawn, np.maximum(drive.power(v0, u0), 0.0))
    opti.solver("ipopt", {"print_time": False}, {"print_level": 0, "sb": "yes", "tol": 1e-10,
                                                  "max_iter": 3000})
    try:
        sol = opti.solve()
        status = "Solve_Succeeded"
    except RuntimeError as exc:
        raise InputError(f"IPOPT found no optimal crossing ({exc}); the deadline or the terrain leaves no "
                         "feasible policy") from None
    stats = opti.stats()
    dur = np.atleast_1d(sol.value(durations))
    t_nodes = np.concatenate([[0.0], np.cumsum(np.repeat(dur / per, per))])
    sv, vv, uv = (np.asarray(sol.value(x)).ravel() for x in (s, v, u))
    p = drive.power(vv, uv)
    h_int = np.diff(t_nodes)
    net = float(np.sum(h_int / 2 * (p[:-1] + p[1:])))
    pp = np.maximum(p, 0.0)
    drawn_j = float(np.sum(h_int / 2 * (pp[:-1] + pp[1:])))
    tr = Trajectory(sv, vv, t_nodes, uv, p, net, drawn_j, held=False)
    return CollocationResult(n, tr, int(stats.get("iter_count", -1)), status)


# -- the check in the fixed-step plant -------------------------------------------------------------

@dataclass(frozen=True)
class Simulation:
    """Controls run in the fixed-step plant (plant_emulator.model.Plant), both motors alike."""
    crossing_time_s: float | None
    energy_net_j: float          # to the finish line
    energy_drawn_j: float
    final_s_m: float
    volts: np.ndarray            # the voltage of each period


def period_voltages(tr: Trajectory, ts: float, n: int) -> np.ndarray:
    """The trajectory's voltage as a sequence at period ts: each period's mean (8 samples)."""
    t = ts * (np.arange(n)[:, None] + (np.arange(8)[None, :] + 0.5) / 8)
    out: np.ndarray = tr.voltage_at(t.ravel()).reshape(n, 8).mean(axis=1)
    return out


def simulate(params: RobotParams, terrain: Terrain, volts: np.ndarray, ts: float) -> Simulation:
    """Run the voltage sequence (the last value held, for at most 10 s more) in the fixed-step
    plant until it crosses; the energies are counted to the finish line."""
    plant = Plant(params, terrain, ts)
    n_max = volts.size + int(round(10.0 / ts))
    s, net, drawn = np.zeros(n_max), np.zeros(n_max), np.zeros(n_max)
    length = terrain.length_m
    k = 0
    while k < n_max:
        s[k] = plant.distance
        u = float(volts[min(k, volts.size - 1)])
        e0 = plant.energy_j
        plant.step(u, u)
        net[k] = plant.energy_j - e0
        drawn[k] = sum(max(va * ia, 0.0) for va, ia in zip(plant.applied, plant.mean_current)) * ts
        k += 1
        if plant.distance >= length:
            break
    crossing, e_net = to_finish(s[:k], plant.distance, net[:k], length, ts)
    _, e_drawn = to_finish(s[:k], plant.distance, drawn[:k], length, ts)
    return Simulation(crossing, e_net, e_drawn, plant.distance, volts[:k])


def quasi_static_error(params: RobotParams, terrain: Terrain, volts: np.ndarray, ts: float) -> dict[str, Any]:
    """What the quasi-static current neglects, for one voltage sequence: estimated to first order
    in tau = La/Ra (each voltage step dV of a period at V makes the current lag its quasi-static
    value by g dV/Ra for a time tau, which moves 2 g |V dV| tau/Ra of energy, both motors), and
    measured: the plant with its inductance against the plant with La/1000, the same sequence,
    each to its own finish line. Where the optimum crawls over a crest (the hill), the slightly
    different torque timing can leave one of the two stalled on it: the measurement is then None
    (the sequence played by the clock is a knife edge there, not the inductance's doing)."""
    fast = params_from_values({**params.values(), "armature_inductance": params.armature_inductance * 1e-3},
                              source=f"{params.source} with La/1000")
    a, b = simulate(params, terrain, volts, ts), simulate(fast, terrain, volts, ts)
    tau = params.armature_inductance / params.armature_resistance
    dv = np.diff(np.concatenate([[0.0], volts]))
    estimate = float(np.sum(2.0 * params.armature_gain * np.abs(volts * dv) * tau / params.armature_resistance))
    both = a.crossing_time_s is not None and b.crossing_time_s is not None
    return {"tau_s": tau,
            "first_order_estimate_j": estimate,
            "measured_net_j": a.energy_net_j - b.energy_net_j if both else None,
            "measured_drawn_j": a.energy_drawn_j - b.energy_drawn_j if both else None,
            "measured_crossing_s": (a.crossing_time_s or 0.0) - (b.crossing_time_s or 0.0) if both else None}


# -- the whole computation -------------------------------------------------------------------------

# The DP's grid levels: the distance step halves from level to level (it dominates the DP's error:
# at ds 5 mm halving the speed step changes the ditch's figure by < 0.01 %), the voltage levels
# double with it; the speed step stays 2 mm/s.
DP_DS0, DP_DV, DP_VOLTS0 = 0.04, 0.002, 23
DEFAULT_DP_LEVELS = 4
DEFAULT_INTERVALS = 2000
COLLOCATION_LEVELS = 4          # the finest mesh and three coarser, each half the one above


@dataclass(frozen=True)
class Settings:
    dp_levels: int = DEFAULT_DP_LEVELS
    intervals: int = DEFAULT_INTERVALS
    ts: float = DEFAULT_TS

    def dp_grids(self) -> list[tuple[float, float, int]]:
        return [(DP_DS0 / 2 ** k, DP_DV, (DP_VOLTS0 - 1) * 2 ** k + 1) for k in range(self.dp_levels)]

    def meshes(self) -> list[int]:
        return sorted({max(20, self.intervals // 2 ** k) for k in range(COLLOCATION_LEVELS)})


@dataclass
class Optimum:
    """The result: `doc` is optimum.json; the trajectories are for the figure."""
    doc: dict[str, Any]
    best: dict[str, Trajectory] = field(default_factory=dict)        # collocation, finest mesh
    full: FullVoltage | None = None
    full_power: np.ndarray = field(default_factory=lambda: np.zeros(0))   # at full's samples, W


def extrapolate(values: Sequence[float]) -> dict[str, float | None]:
    """Richardson extrapolation of a sequence refined by halving: the order from the last three
    (clamped to [0.5, 4]; 1 with only two), the limit, and the last correction (an error estimate)."""
    if len(values) < 2:
        return {"order": None, "value_j": values[-1] if values else None, "correction_j": None}
    d1 = values[-2] - values[-1]
    order = 1.0
    if len(values) >= 3:
        d0 = values[-3] - values[-2]
        if d0 * d1 > 0:
            order = min(4.0, max(0.5, math.log2(d0 / d1)))
    corr = d1 / (2.0 ** order - 1.0)
    return {"order": order, "value_j": values[-1] - corr, "correction_j": -corr}


def _segment_energies(drive: Drive, t: np.ndarray, s: np.ndarray, p: np.ndarray) -> list[dict[str, float]]:
    """Per terrain segment: time and net energy (trapezoid in time) of a trajectory sampled densely."""
    out = []
    for j in range(len(drive.terrain.lengths_m)):
        lo, hi = drive.starts[j], drive.ends[j]
        grid = np.linspace(np.interp(lo, s, t), np.interp(hi, s, t), 2001)
        pj = np.interp(grid, t, p)
        out.append({"time_s": float(grid[-1] - grid[0]), "energy_net_j": float(np.trapezoid(pj, grid)),
                    "energy_drawn_j": float(np.trapezoid(np.maximum(pj, 0.0), grid))})
    return out


def check_limits(params: RobotParams, limits: Limits) -> None:
    d, v = limits.deadline_s, limits.voltage_limit_v
    if not (math.isfinite(d) and d > 0):
        raise InputError(f"--deadline must be a positive number of seconds, got {d}")
    if not (math.isfinite(v) and 0 < v <= params.battery_voltage):
        raise InputError(f"--voltage-limit must be in (0, {params.battery_voltage:g}] V (the battery), got {v}")


# The speed the confirmation's controls keep above when the optimum's own ones fail in the plant.
CONFIRM_MIN_SPEED = 0.03


def confirm(params: RobotParams, terrain: Terrain, drive: Drive, limits: Limits, objective: str, intervals: int,
            guess: FullVoltage, tr: Trajectory, ts: float) -> tuple[Simulation, dict[str, float]]:
    """The optimal controls, sampled at ts, run in the fixed-step plant. The optimum can reach a
    crest or the finish line at almost no speed (its kinetic energy spent exactly), a knife edge
    for controls played by the clock: played in the plant they can stall just short or arrive a
    little late. Then a policy a little inside the optimum is run instead: the optimum for a
    deadline 1 ms plus the lateness before the policy's own arrival, or, where it stalls or is more than 2 % late,
    with the speed kept above CONFIRM_MIN_SPEED (doubled each time). Its energy is above the
    bound, and the gap is reported.
    Returns (the run, what was changed)."""
    changed = {"deadline_shortened_by_s": 0.0, "min_speed_mps": 0.0}
    for _ in range(8):
        n = int(math.ceil((limits.deadline_s - changed["deadline_shortened_by_s"]) / ts)) + 1
        sim = simulate(params, terrain, period_voltages(tr, ts, n), ts)
        if sim.crossing_time_s is not None and sim.crossing_time_s <= limits.deadline_s:
            return sim, changed
        late = (sim.crossing_time_s or math.inf) - limits.deadline_s
        if late < 0.02 * limits.deadline_s:
            # aim earlier than the policy's own arrival (the deadline may not bind it) by the lateness
            aim = min(limits.deadline_s - changed["deadline_shortened_by_s"], tr.time_s) - late - 1e-3
            changed["deadline_shortened_by_s"] = limits.deadline_s - aim
        else:       # stalled, or far too late: a crawl the clock cannot play; keep faster
            changed["min_speed_mps"] = 2 * changed["min_speed_mps"] or CONFIRM_MIN_SPEED
        deadline = limits.deadline_s - changed["deadline_shortened_by_s"]
        if deadline < guess.time_s:
            break
        tr = solve_collocation(drive, replace(limits, deadline_s=deadline), objective, intervals, guess,
                               min_speed=changed["min_speed_mps"], start=tr).trajectory
    raise InputError(f"the optimal controls, run in the plant at Ts {ts:g} s, do not cross by the deadline "
                     f"{limits.deadline_s:g} s (too little slack for a {ts:g} s period, or too coarse a mesh: "
                     "--intervals)")


def trust(objective: str, o: dict[str, Any]) -> str:
    """Why the bound holds and how tight it is, in one paragraph from the figures."""
    bound = o["bound_j"]
    dp = [g["energy_j"] for g in o["dp"]["grids"]]
    co = [m["energy_j"] for m in o["collocation"]["meshes"]]
    co_corr = o["collocation"]["extrapolated"]["correction_j"] or 0.0
    pc, qs = o["plant_check"], o["quasi_static_error"]
    pc_e = pc["energy_net_j"] if objective == "net" else pc["energy_drawn_j"]
    measured = ("not comparable (one of the two stalls on a crest)" if qs["measured_net_j"] is None
                else f"measured {qs['measured_net_j']:+.4f} J net, {qs['measured_drawn_j']:+.4f} J drawn")
    changed = ("" if not (pc["min_speed_mps"] or pc["deadline_shortened_by_s"]) else
               f" (the optimum's own controls stall or arrive late when played by the clock, so the policy "
               f"run keeps above {pc['min_speed_mps']:g} m/s and aims {pc['deadline_shortened_by_s']:.3f} s early)")
    return (f"Bound {bound:.4f} J: direct collocation at its finest mesh, converged to {abs(co_corr):.4f} J "
            f"(meshes {', '.join(f'{e:.4f}' for e in co)} J). The DP, whose every path is a trajectory the model "
            f"drives (so each grid's figure lies above the optimum), falls with the grid "
            f"({', '.join(f'{e:.4f}' for e in dp)} J) and extrapolates to "
            f"{bound * (1 + o['dp_extrapolated_over_bound']):.4f} J, "
            f"{100 * o['dp_extrapolated_over_bound']:+.2f} % from the bound. Quasi-static current: first-order "
            f"estimate {qs['first_order_estimate_j']:.4f} J, {measured}. In the fixed-step plant at Ts "
            f"{pc['ts']:g} s{changed}: crosses at {pc['crossing_time_s']:.3f} s for {pc_e:.4f} J, "
            f"{100 * pc['over_bound']:+.2f} % from the bound: the bound is reached by a policy of held "
            f"voltages, so it is tight to about that figure.")


def check_deadline(full: FullVoltage, limits: Limits, terrain: Terrain) -> None:
    """InputError when even full voltage all the way misses the deadline."""
    if limits.deadline_s < full.time_s:
        raise InputError(f"no policy within {limits.voltage_limit_v:g} V crosses {terrain.name!r} by the "
                         f"deadline {limits.deadline_s:g} s: the fastest crossing, full voltage all the way, "
                         f"takes {full.time_s:.2f} s")


def least_energy(params: RobotParams, terrain: Terrain, limits: Limits,
                 intervals: int = DEFAULT_INTERVALS) -> tuple[FullVoltage, CollocationResult]:
    """The net-energy optimum by collocation alone (about half a second; `compute_optimum` adds
    the DP check and the plant's), with full voltage's crossing. InputError where full voltage
    stalls on the terrain or misses the deadline."""
    drive = Drive(params, terrain)
    full = full_voltage_crossing(drive, limits.voltage_limit_v)
    check_deadline(full, limits, terrain)
    return full, solve_collocation(drive, limits, "net", intervals, full)


def compute_optimum(params: RobotParams, terrain: Terrain, limits: Limits, settings: Settings = Settings(),
                    progress: Callable[[str], None] | None = None) -> Optimum:
    """The bound for net and drawn energy by both methods, their refinement studies, and the
    check in the fixed-step plant. InputError: limits out of range, a terrain the robot cannot
    climb at the voltage limit, a deadline faster than full voltage all the way."""
    say = progress or (lambda _line: None)
    check_limits(params, limits)
    drive = Drive(params, terrain)
    full = full_voltage_crossing(drive, limits.voltage_limit_v)
    check_deadline(full, limits, terrain)
    ts = settings.ts
    full_sim = simulate(params, terrain, np.full(int(math.ceil(full.time_s / ts)) + 1, limits.voltage_limit_v), ts)
    v_max = float(full.v.max())
    opt = Optimum({}, full=full)
    objectives: dict[str, Any] = {}
    for objective in OBJECTIVES:
        dp_rows, guess_m = [], None
        for ds, dv, n_volts in settings.dp_grids():
            say(f"{objective} energy: DP at ds {ds:g} m, dv {dv:g} m/s, {n_volts} voltages")
            r = solve_dp(drive, limits, objective, ds, dv, n_volts, v_max, guess_m)
            guess_m = r.multiplier or None
            dp_rows.append({"ds_m": ds, "dv_mps": dv, "voltages": n_volts, "energy_j": r.trajectory.energy_j(objective),
                            "dual_bound_j": r.dual_bound_j, "time_s": r.trajectory.time_s,
                            "time_multiplier_j_per_s": r.multiplier, "solves": r.solves})
        co_rows, best = [], None
        for n in settings.meshes():
            say(f"{objective} energy: collocation, {n} intervals")
            c = solve_collocation(drive, limits, objective, n, full, start=None if best is None else best.trajectory)
            best = c
            co_rows.append({"intervals": c.intervals, "energy_j": c.trajectory.energy_j(objective),
                            "time_s": c.trajectory.time_s, "ipopt_iterations": c.iterations})
        assert best is not None
        opt.best[objective] = best.trajectory
        dp_ext = extrapolate([row["energy_j"] for row in dp_rows])
        co_ext = extrapolate([row["energy_j"] for row in co_rows])
        # The bound is the collocation's figure at its finest mesh (converged to its extrapolation's
        # correction); the DP checks it: its paths are trajectories the model drives, so each grid's
        # figure lies above the optimum and falls towards it as the grid is refined.
        bound = co_rows[-1]["energy_j"]
        dp_value = dp_ext["value_j"] if dp_ext["value_j"] is not None else dp_rows[-1]["energy_j"]
        say(f"{objective} energy: the optimal controls in the fixed-step plant")
        sim, changed = confirm(params, terrain, drive, limits, objective, settings.intervals, full, best.trajectory,
                               ts)
        qs = quasi_static_error(params, terrain, sim.volts, ts)
        sim_energy = sim.energy_net_j if objective == "net" else sim.energy_drawn_j
        full_energy = full_sim.energy_net_j if objective == "net" else full_sim.energy_drawn_j
        objectives[objective] = {
            "bound_j": bound,
            "dp": {"grids": dp_rows, "extrapolated": dp_ext},
            "collocation": {"meshes": co_rows, "extrapolated": co_ext},
            "dp_extrapolated_over_bound": dp_value / bound - 1.0,
            "dp_finest_over_bound": dp_rows[-1]["energy_j"] / bound - 1.0,
            "plant_check": {"crossing_time_s": sim.crossing_time_s, "energy_net_j": sim.energy_net_j,
                            "energy_drawn_j": sim.energy_drawn_j, "over_bound": sim_energy / bound - 1.0,
                            **changed, "ts": ts},
            "quasi_static_error": qs,
            "full_voltage_to_finish_j": full_energy,
            "saving_vs_full_voltage": 1.0 - bound / full_energy,
            "segments": _segment_energies(drive, best.trajectory.t, best.trajectory.s, best.trajectory.power_w),
        }
    for name, o in objectives.items():
        o["trust"] = trust(name, o)
    fv_power = drive.power(full.v, limits.voltage_limit_v)
    opt.full_power = fv_power
    opt.doc = {
        "terrain": terrain.to_dict(),
        "terrain_length_m": terrain.length_m,
        "params": {"file": params.source, "sha256": params.sha256},
        "deadline_s": limits.deadline_s,
        "voltage_limit_v": limits.voltage_limit_v,
        "energy": "both motors' electrical input from rest at s = 0 to the finish line (s = the terrain's "
                  "length, where the run record counts the run as crossed); net counts regeneration, drawn "
                  "counts max(V i, 0)",
        "net_energy_j": objectives["net"]["bound_j"],
        "drawn_energy_j": objectives["drawn"]["bound_j"],
        "full_voltage": {"time_s": full.time_s, "plant_crossing_time_s": full_sim.crossing_time_s,
                         "energy_net_j": full_sim.energy_net_j, "energy_drawn_j": full_sim.energy_drawn_j,
                         "segments": _segment_energies(drive, full.t, full.s, fv_power)},
        "objectives": objectives,
        "settings": {"dp_levels": settings.dp_levels, "intervals": settings.intervals, "ts": ts},
    }
    return opt
