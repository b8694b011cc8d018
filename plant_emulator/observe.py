"""What the run record shows of the plant (the paper's ten panels), computed from its state, and
where a run crossed the finish line.

Shared by the offline runner and the plant process (which sends these as its truth frames), so
both paths record the same quantities the same way.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .model import W_L, W_R, Plant


class Sample(NamedTuple):
    """Sampled at the start of a control period. The record has one column per quantity, so the
    per-motor ones are the means over the two motors (in a straight run both motors are alike)."""
    t: float
    s: float           # path distance, the mean of the wheel travels, m
    v: float           # ground speed, the mean of the wheel speeds, m/s
    alpha_deg: float
    xi: float          # (1/g) dv/dt
    omega: float       # mean motor shaft speed, rad/s
    t_mech: float      # mean load torque on a motor incl. the inertial term of eq 4, N*m


def sample(plant: Plant) -> Sample:
    x, model, p = plant.x, plant.model, plant.params
    domega, (t_left, t_right) = model.load_terms(x)
    s = plant.distance
    return Sample(plant.t, s, plant.speed, plant.terrain.slopes_deg[model.segment(s)],
                  domega * model.m_per_rad / p.gravity, 0.5 * (x[W_L] + x[W_R]), 0.5 * (t_left + t_right))


def to_finish(s: np.ndarray, s_final: float, per_period: np.ndarray, length: float,
              ts: float, t: np.ndarray | None = None) -> tuple[float | None, float]:
    """(crossing time, the sum of per_period up to it) of a run sampled at the start of each
    period (s, and s_final after the last; t the start times, when not k*ts): the crossing is
    interpolated within its period, and that period's share counted pro rata. Not crossed:
    (None, the whole sum). The run record's
    crossing time and energies to the finish line (hil/record.py) and the energy bound's
    (tools/optimum.py) are this one function."""
    s_all = np.append(np.asarray(s, dtype=float), s_final)
    over = np.nonzero(s_all >= length)[0]
    if not over.size:
        return None, float(np.sum(per_period))
    k = int(over[0])
    if k == 0:
        return 0.0, 0.0
    frac = (length - s_all[k - 1]) / (s_all[k] - s_all[k - 1])
    start = (k - 1) * ts if t is None else float(t[k - 1])
    return float(start + frac * ts), float(np.sum(per_period[:k - 1]) + frac * per_period[k - 1])
