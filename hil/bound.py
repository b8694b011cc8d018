"""The comparison tables' yardstick: the least net energy that crosses a scenario's terrain by its
deadline with |V_a| at most the predictive controllers' limit, counted to the finish line.

tools/optimum.py's direct collocation at its finest default mesh (about half a second); `x80hil
optimum` computes the same figure and checks it against dynamic programming and in the plant."""
from __future__ import annotations

from typing import Any

import numpy as np

from tools.optimum import DEFAULT_INTERVALS, Limits, least_energy

from .errors import InputError
from .scenario import PREDICTIVE_VOLTAGE_LIMIT, Scenario


def energy_bound(sc: Scenario, deadline_s: float | None = None) -> dict[str, Any]:
    """The bound for `sc`'s robot and terrain by `deadline_s` (default: the scenario's arrival
    deadline, `--deadline` or the run's duration, as eco's). A terrain or deadline no policy
    meets gives {"error": why} instead: the table says so."""
    limits = Limits(deadline_s=sc.arrival_deadline if deadline_s is None else deadline_s,
                    voltage_limit_v=min(PREDICTIVE_VOLTAGE_LIMIT, sc.params.battery_voltage))
    doc: dict[str, Any] = {"deadline_s": limits.deadline_s, "voltage_limit_v": limits.voltage_limit_v,
                           "method": f"direct collocation (casadi/IPOPT), {DEFAULT_INTERVALS} intervals"}
    try:
        _, c = least_energy(sc.params, sc.terrain, limits)
    except InputError as exc:
        return {**doc, "error": str(exc)}
    tr = c.trajectory
    energy = np.concatenate(([0.0], np.cumsum(0.5 * (tr.power_w[1:] + tr.power_w[:-1]) * np.diff(tr.t))))
    return {**doc, "energy_to_finish_j": tr.energy_j("net"), "crossing_time_s": tr.time_s,
            # For the figures: distance, speed and cumulative energy along the optimum.
            "profile": {"s_m": tr.s.tolist(), "v_mps": tr.v.tolist(), "energy_j": energy.tolist()}}
