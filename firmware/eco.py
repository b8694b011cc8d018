"""`eco`: the least-energy crossing by a deadline, as an explicit policy the board looks up.

The design (and why). The energy-optimal voltage of this drive depends on where the robot is on
the terrain and how much time it has left; tools/optimum.py computes it offline for a terrain, a
deadline and the voltage limit (direct collocation on the plant's equations, about half a second).
`x80hil eco-table` (tools/eco_table.py) turns that optimum into a table indexed by encoder
distance, and the board only interpolates it:

  - V*(s): the voltage the optimum applies over the control period that starts at distance s
    (the optimum's voltage averaged over [t*(s), t*(s) + Ts], so the period's hold is built in);
  - t*(s): the time at which the optimum reaches s;
  - K(s): a gain on lateness, V per period.

Each period, with k the periods counted since the start (the board's own clock) and d the
distance in counts (the mean of both wheels):

    u = V*(d) + K(d) (k - t*(d)),   clamped to [min(V*(d), 0), V_lim];   0 V at and past the finish.

Why a table and not an online MPC: the optimum over the whole remaining path is a nonlinear
program (the rolling resistance, the gearbox's direction of power flow, the voltage limit), which
no motor board solves in 20 ms; its explicit solution along the nominal path is a few kB. Why
indexed by distance, not time: what the optimum does is tied to the terrain (easing off before the
brink of a descent and at the top of a climb, coasting onto the line), so a robot that runs a
little early or late still eases off at the right place. Why the feedback on time: distance
alone would leave the arrival time open loop (noise, the Kalman estimate, a model that is not
the robot could make it late); k - t*(d) measures, from the encoder and the period count alone, how
late the robot is against the optimum at the same distance, and where the optimum is not at the
limit (the eased parts, the final coast) more voltage brings it back. Linearised about the
optimum (dv/dt = b V - beta v + ..., de/dt = -dv/v*), the gain K = beta^2 v*/(4 b) makes that loop
critically damped (natural frequency beta/2) at every speed; within 4/beta of the arrival the
table raises it to catch up in the time left (tools/eco_table.py): computed from the robot's
parameters, never tuned per terrain. The lower clamp min(V*, 0) keeps the feedback from ever
plugging the motor (a negative voltage against forward motion draws energy to brake): when early
it coasts. Speed and current are not used: the distance and the clock are what the encoder and
the board measure exactly, so the policy does not depend on the estimator.

Fixed point (integers with C semantics, as firmware/fixedpoint.py; tests/c/eco_step.c does the
same step in C99): node spacing 2^node_shift counts; V* and K in Q16 (V, V per period), t* in
Q(t_frac) periods. Interpolation products |dV|*2^node_shift < 2^20 * 2^24, |dt| * 2^24 < 2^55, the
feedback product |K| < 2^24 times |lateness| < 2^31: all inside int64. The period counter stops
at 2^(31 - t_frac) - 1 (10485 s at 20 ms with t_frac 12), so the lateness stays an int32.
Preallocated: two counters; the step allocates nothing.

The clock counts the periods a step spans (`periods`: more than one after lost feedback), so a
lost frame does not set it behind.
"""
from __future__ import annotations

from typing import Any

from .config import MODE_VOLTAGE, FirmwareConfig
from .fixedpoint import INT32_MAX, clamp, floor_q, sat32


def _rsh(v: int, s: int) -> int:
    """Rounding arithmetic right shift: C `(v + ((int64_t)1 << (s-1))) >> s` (s > 0)."""
    return (v + (1 << (s - 1))) >> s if s > 0 else v


class EcoTableQ:
    """The integer part of an eco table, as the firmware holds it (flash constants)."""

    def __init__(self, doc: dict[str, Any]):
        f = doc["fixed"]
        self.node_shift: int = f["node_shift"]
        self.t_frac: int = f["t_frac"]
        self.finish: int = f["finish_counts"]
        self.volts: tuple[int, ...] = tuple(f["volts"])
        self.t: tuple[int, ...] = tuple(f["t"])
        self.gain: tuple[int, ...] = tuple(f["gain"])


class Eco:
    """The eco policy on each motor (both get the same command: the table and the clock are
    shared, the distance is the mean of both wheels)."""
    mode = MODE_VOLTAGE

    def __init__(self, config: FirmwareConfig):
        doc = config.eco_table
        if doc is None:
            raise ValueError("eco needs an eco table in FirmwareConfig.eco_table (x80hil eco-table)")
        if doc["ts"] != config.ts:
            raise ValueError(f"eco table was made for Ts = {doc['ts']!r} s, the loop runs at {config.ts!r} s")
        if doc["voltage_limit_v"] != config.voltage_limit:
            raise ValueError(f"eco table was made for a {doc['voltage_limit_v']!r} V limit, the config's "
                             f"is {config.voltage_limit!r} V")
        self.table = EcoTableQ(doc)
        self.vlim_q = floor_q(config.voltage_limit)       # rounded down: |V_a| never above the limit
        self.k_max = INT32_MAX >> self.table.t_frac
        self.k = [0, 0]                                   # periods since the start, per motor

    def update(self, motor: int, speed_q: int, current_q: int, distance_counts: int, periods: int = 1) -> int:
        t = self.table
        k = min(self.k[motor] + periods - 1, self.k_max)   # this sample's period, lost ones counted
        self.k[motor] = min(k + 1, self.k_max)
        d = distance_counts
        if d >= t.finish:
            return 0                                      # across: coast, spend nothing more
        if d < 0:
            d = 0
        sh = t.node_shift
        i = d >> sh
        f = d - (i << sh)
        v = t.volts[i] + _rsh((t.volts[i + 1] - t.volts[i]) * f, sh)
        t_star = t.t[i] + _rsh((t.t[i + 1] - t.t[i]) * f, sh)
        g = t.gain[i] + _rsh((t.gain[i + 1] - t.gain[i]) * f, sh)
        late = sat32((k << t.t_frac) - t_star)
        u = sat32(v + _rsh(g * late, t.t_frac))
        lo = v if v < 0 else 0
        return clamp(u, lo, self.vlim_q)
