"""DMC controllers from a precomputed gain table (tools/gains.py makes it): `dmc-voltage`
(manipulated V_a, eq 11) and `dmc-current` (manipulated I_a, eqs 15-24; the plant's driver
closes the current loop).

Integer Q16.16 arithmetic as firmware/fixedpoint.py, all state preallocated at construction, no
I/O. tests/c/dmc_step.c does the same step in C99, bit for bit. Per motor and period:
  1. measured outputs, motor side: omega = speed_q * gear ratio (speed_q is WHEEL rad/s, from the
     firmware core's estimator, Kalman filter or count difference). The voltage model also uses
     the current, signed, from the same estimator.
  2. offset-free by DMC's output correction: an internal model x runs on the applied moves and the
     previewed torque (an independent model, so sensor noise does not enter through kx), and the
     bias b = y_meas - x, filtered b += bias_gain*(y_meas - x - b), shifts every prediction over
     the horizon (eq 11's unmeasured V_brush and any model mismatch end up in b). The current
     model's S_a is not measured: its bias stays 0 (its weight is 0 by default anyway).
  3. preview: the road torque per segment from the map (segment ends in encoder counts, torque
     per motor), positions distance + i * (counts per period at the preview speed, by default
     the speed setpoint). The map is piecewise constant, so sum_i kd[i] d_{k+i} =
     sum_j tau_j (P[i1_j] - P[i0_j]) with P the table's prefix sums: a few operations per segment.
  4. u = kx.x + kw.(w - b) + preview, then constraints by clamping the first move:
     voltage: -V_lim <= V_a <= V_lim; current: the current range that V_lim can drive at the
     present speed, I = (g V - Ka omega)/Ra (quasi-static); both: omega > 0 at the next sample,
     u >= -(A_w.x + E_w d_0 + b_w) / B_w (the omega row of the model; 1/B_w is in the table).
     Where both cannot hold, the MV range wins: the bridge cannot do more.
  5. the internal model advances with the clamped move.

Formats (tools/gains.py chooses the shifts): x, b, w, u Q16 in int32; each gain array g_q with
its own shift, |g_q| <= 2^30, torques |tau_q| <= 2^27; products are formed in int64 and shifted
once with rounding (`rsh`), so no product exceeds 2^61 and no sum (2 terms, or <= 16 preview
segments of <= 2^58) leaves int64. The model state saturates at int32 (S_a of the current model
would take hours at 4.3 V to get there; it has weight 0 and no effect on u by default).
"""
from __future__ import annotations

from typing import Any

from .config import MODE_CURRENT, MODE_VOLTAGE, FirmwareConfig
from .fixedpoint import INT32_MAX, clamp, floor_q, sat32, to_q


def rsh(v: int, s: int) -> int:
    """Rounding arithmetic right shift of an int64: C `(v + ((int64_t)1 << (s-1))) >> s`."""
    return (v + (1 << (s - 1))) >> s if s > 0 else v


class DmcTableQ:
    """The integer part of a gain table, as the firmware holds it (flash constants)."""

    def __init__(self, doc: dict[str, Any]):
        f = doc["fixed"]
        self.model: str = doc["model"]
        self.np: int = doc["np"]
        self.sh: dict[str, int] = dict(f["shifts"])
        self.w: int = f["omega_index"]
        self.a: tuple[tuple[int, ...], ...] = tuple(tuple(r) for r in f["a"])
        self.b: tuple[int, ...] = tuple(f["b"])
        self.e: tuple[int, ...] = tuple(f["e"])
        self.kx: tuple[int, ...] = tuple(f["kx"])
        self.kw: tuple[int, ...] = tuple(f["kw"])
        self.prefix: tuple[int, ...] = tuple(f["prefix"])
        self.inv_b: int = f["inv_b"]
        self.ilim: tuple[int, ...] = tuple(f["ilim"])
        self.gear_q: int = f["gear_q"]
        self.bias_q: int = f["bias_q"]


def preview_q(t: DmcTableQ, ends: tuple[int, ...], taus: tuple[int, ...], dist: int,
              inv_step_q: int) -> tuple[int, int]:
    """(sum_i kd[i] d_{k+i} in Q16, torque of the present segment in the table's torque format).
    Step i of the horizon is in segment j when ends[j-1] <= dist + i*step < ends[j]; the number of
    steps before position e is ceil((e - dist)/step), from the Q16 reciprocal of the step."""
    acc = 0
    i0 = 0
    d0: int | None = None
    np_ = t.np
    for j in range(len(taus)):
        if j < len(ends):
            ahead = ends[j] - dist
            if ahead <= 0:
                continue            # segment already passed
            i1 = (ahead * inv_step_q + 0xFFFF) >> 16
            if i1 > np_:
                i1 = np_
        else:
            i1 = np_
        if d0 is None:
            d0 = taus[j]
        acc += taus[j] * (t.prefix[i1] - t.prefix[i0])
        i0 = i1
        if i1 == np_:
            break
    if d0 is None:      # no segment at or ahead of dist: taus needs one entry more than ends
        raise ValueError("terrain map: need one torque per segment and one end per inner boundary")
    return rsh(acc, t.sh["p"] + t.sh["tau"] - 16), d0


def law_q(t: DmcTableQ, x: list[int], wb: list[int], preview: int) -> int:
    """The unconstrained first move in Q16: kx.x + kw.(w - b) + preview (one rounding per sum)."""
    ux = rsh(t.kx[0] * x[0] + t.kx[1] * x[1], t.sh["kx"])
    uw = rsh(t.kw[0] * wb[0] + t.kw[1] * wb[1], t.sh["kw"])
    return sat32(ux + uw + preview)


class _Dmc:
    model = ""

    def __init__(self, config: FirmwareConfig):
        doc = config.gain_table
        if doc is None:
            raise ValueError(f"{type(self).__name__} needs a gain table in FirmwareConfig.gain_table")
        if doc["model"] != self.model:
            raise ValueError(f"gain table is for the {doc['model']} model, controller needs {self.model}")
        if doc["ts"] != config.ts:
            raise ValueError(f"gain table was made for Ts = {doc['ts']!r} s, the loop runs at {config.ts!r} s")
        if config.speed_ref <= 0 and not config.dmc_preview_speed:
            raise ValueError("DMC preview needs a speed: speed_ref or dmc_preview_speed must be > 0")
        t = self.table = DmcTableQ(doc)
        if len(config.terrain_torque) != len(config.terrain_ends_counts) + 1:
            raise ValueError("terrain map: need one torque per segment and one end per inner boundary")
        self.ends = tuple(int(e) for e in config.terrain_ends_counts)
        self.taus = tuple(to_q(v, t.sh["tau"]) for v in config.terrain_torque)
        counts_per_m = config.counts_per_meter
        v_prev = config.dmc_preview_speed or config.speed_ref
        self.inv_step_q = min(to_q(1.0 / (v_prev * config.ts * counts_per_m)), INT32_MAX)
        omega_ref = config.speed_ref / config.wheel_radius * doc["gear_ratio"]
        self.ref = [0, 0]
        self.ref[t.w] = to_q(omega_ref)
        self.vlim_q = floor_q(config.voltage_limit)   # rounded down: |V_a| never above the limit
        # Per motor, preallocated: internal model state, output bias, scratch for w - b.
        self.x = [[0, 0], [0, 0]]
        self.bias = [[0, 0], [0, 0]]
        self.wb = [0, 0]

    def _bounds(self, x: list[int], bias: list[int]) -> tuple[int, int]:
        raise NotImplementedError

    def update(self, motor: int, speed_q: int, current_q: int, distance_counts: int, periods: int = 1) -> int:
        t, x, b, wb = self.table, self.x[motor], self.bias[motor], self.wb
        sh, w = t.sh, t.w
        # 1-2: measured outputs and the filtered output bias.
        omega = sat32(rsh(speed_q * t.gear_q, 16))
        b[w] = sat32(b[w] + rsh(t.bias_q * sat32(omega - x[w] - b[w]), 16))
        if w == 0:      # voltage model: the (signed) current is output 1
            b[1] = sat32(b[1] + rsh(t.bias_q * sat32(current_q - x[1] - b[1]), 16))
        # 3-4: preview, law, constraints.
        pv, d0 = preview_q(t, self.ends, self.taus, distance_counts, self.inv_step_q)
        wb[0] = sat32(self.ref[0] - b[0])
        wb[1] = sat32(self.ref[1] - b[1])
        u = law_q(t, x, wb, pv)
        ed = t.e[w] * d0
        free_w = sat32(rsh(t.a[w][0] * x[0] + t.a[w][1] * x[1], sh["a"]) + rsh(ed, sh["e"] + sh["tau"] - 16) + b[w])
        u_min_w = sat32(-rsh(free_w * t.inv_b, sh["inv_b"]))
        lo, hi = self._bounds(x, b)
        if u_min_w > lo:
            lo = u_min_w
        u = clamp(u, lo, hi) if lo <= hi else hi
        # 5: the internal model takes the applied move.
        e_shift = sh["e"] + sh["tau"] - 16
        x0 = rsh(t.a[0][0] * x[0] + t.a[0][1] * x[1], sh["a"]) + rsh(t.b[0] * u, sh["b"]) + rsh(t.e[0] * d0, e_shift)
        x1 = rsh(t.a[1][0] * x[0] + t.a[1][1] * x[1], sh["a"]) + rsh(t.b[1] * u, sh["b"]) + rsh(t.e[1] * d0, e_shift)
        x[0], x[1] = sat32(x0), sat32(x1)
        return u


class DmcVoltage(_Dmc):
    """DMC with the armature voltage as manipulated variable (paper's MPC-V)."""
    mode = MODE_VOLTAGE
    model = "voltage"

    def _bounds(self, x: list[int], b: list[int]) -> tuple[int, int]:
        return -self.vlim_q, self.vlim_q


class DmcCurrent(_Dmc):
    """DMC with the armature current as manipulated variable (paper's MPC-I); the setpoint is a
    current (Q16 A) that the driver's inner PI loop tracks."""
    mode = MODE_CURRENT
    model = "current"

    def _bounds(self, x: list[int], b: list[int]) -> tuple[int, int]:
        t = self.table
        omega = sat32(x[1] + b[1])
        gv = rsh(t.ilim[0] * self.vlim_q, t.sh["ilim"])        # g*V_lim/Ra
        kw = rsh(t.ilim[1] * omega, t.sh["ilim"])               # Ka*omega/Ra
        return sat32(-gv - kw), sat32(gv - kw)
