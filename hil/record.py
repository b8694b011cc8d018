"""The run record: one row per control step and motor, the metrics computed from it, and the
files a run writes (run.json, timeseries.csv, figure.png).

Offline and bus runs both fill a `RunRecord`, so their metrics come from the same code.

Row k describes the control period [t_k, t_k + Ts). Sampled at t_k: s, v, alpha_deg, omega, e_a,
t_mech, p_out = t_mech*omega, xi. Means over the period: v_a (held by the H-bridge), i_a (the
charge through the armature divided by Ts), p_in = v_a*i_a and t_em = Ka*i_a. So sum(p_in)*Ts is
the electrical energy exactly, not a sampled approximation.
"""
from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

import numpy as np

from plant_emulator.observe import to_finish

SHARED_COLUMNS = ("t", "s", "v", "alpha_deg", "xi")
MOTOR_COLUMNS = ("v_a", "t_mech", "i_a", "omega", "p_in", "p_out", "e_a", "t_em")
CSV_COLUMNS = ("t", "motor", "s", "v", "alpha_deg", "v_a", "t_mech", "i_a", "omega", "p_in",
               "p_out", "e_a", "xi", "t_em")
UNITS = {"t": "s", "s": "m", "v": "m/s", "alpha_deg": "deg", "xi": "1", "v_a": "V", "t_mech": "N*m",
         "i_a": "A", "omega": "rad/s", "p_in": "W", "p_out": "W", "e_a": "V", "t_em": "N*m"}


# The firmware's error bits (hil/bus/x80hil.dbc FirmwareStatus) as a run's `faults` say them.
FAULT_TEXT = {"ErrStaleFeedback": "stale feedback", "ErrBadFeedback": "bad feedback",
              "ErrDeadlineMiss": "deadline miss", "ErrOverCurrent": "over-current", "ErrStall": "stall",
              "ErrRunaway": "runaway", "ErrEstimator": "estimator divergence"}


def fault_text(errors: list[str]) -> str:
    return ", ".join(FAULT_TEXT.get(e, e) for e in errors) or "no reason given"


class RunRecord:
    """Preallocated arrays for n steps; `meta` carries what the run was."""

    def __init__(self, n_steps: int, meta: dict[str, Any]):
        self.n = n_steps
        self.meta = dict(meta)
        self.shared = {c: np.zeros(n_steps) for c in SHARED_COLUMNS}
        self.motor = {c: np.zeros((n_steps, 2)) for c in MOTOR_COLUMNS}
        # Filled per step: the shared columns, omega and t_mech (one chassis: the same for both
        # motors), v_a and i_a; `derive` computes the rest at the end, for every row at once.
        self.omega = np.zeros(n_steps)
        self.t_mech = np.zeros(n_steps)
        self.step_time_ns = np.zeros(n_steps, dtype=np.int64)
        self.saturated = np.zeros((n_steps, 2), dtype=bool)

    def derive(self, ka: float) -> None:
        """The columns that follow from the filled ones (ka: the motor constant)."""
        mo = self.motor
        mo["omega"][:] = self.omega[:, None]
        mo["t_mech"][:] = self.t_mech[:, None]
        mo["e_a"][:] = ka * mo["omega"]
        mo["p_out"][:] = mo["t_mech"] * mo["omega"]
        mo["p_in"][:] = mo["v_a"] * mo["i_a"]
        mo["t_em"][:] = ka * mo["i_a"]
        # At the limit within two Q16 steps: the firmware rounds its limits down (floor_q).
        self.saturated[:] = np.abs(mo["v_a"]) >= self.meta["voltage_limit_v"] - 2.0 ** -15

    # -- metrics -----------------------------------------------------------------------------
    def metrics(self) -> dict[str, Any]:
        m = self.meta
        ts, n = m["ts"], self.n
        t, s, v = self.shared["t"], self.shared["s"], self.shared["v"]
        p_total = self.motor["p_in"].sum(axis=1)
        length = m["terrain_length_m"]
        # s is sampled at the start of each period; the final position is the record's last s
        # advanced by the last period, which the runner passes as distance_m.
        drawn = np.maximum(self.motor["p_in"], 0.0).sum(axis=1)
        crossing, energy_to_finish = to_finish(s, m["final_s_m"], p_total * ts, length, ts, t)
        _, drawn_to_finish = to_finish(s, m["final_s_m"], drawn * ts, length, ts, t)
        energy = float(p_total.sum() * ts)
        return {
            "crossed": crossing is not None,
            "crossing_time_s": crossing,
            "distance_m": float(m["final_s_m"]),
            "energy_j": energy,
            "energy_drawn_j": float(drawn.sum() * ts),
            # From the start to the finish line (None: not crossed); energy_j counts the whole
            # window, in which a robot that arrived early drives on.
            "energy_to_finish_j": energy_to_finish if crossing is not None else None,
            "energy_drawn_to_finish_j": drawn_to_finish if crossing is not None else None,
            "avg_power_w": energy / (n * ts),
            "peak_power_w": float(p_total.max()),
            "speed_rms_error_mps": float(np.sqrt(np.mean((v - m["speed_ref_mps"]) ** 2))),
            "peak_current_a": float(np.abs(self.motor["i_a"]).max()),
            "max_abs_v_a": float(np.abs(self.motor["v_a"]).max()),
            "voltage_saturated_fraction": float(self.saturated.mean()),
            "step_time_us_median": float(np.median(self.step_time_ns) / 1000.0),
        }

    def run_json(self) -> dict[str, Any]:
        return {**self.meta, **self.metrics()}

    # -- files -------------------------------------------------------------------------------
    def write_csv(self, path: Path) -> None:
        cols = {**{c: self.shared[c] for c in SHARED_COLUMNS}}
        with open(path, "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(CSV_COLUMNS)
            for k in range(self.n):
                for mtr in (0, 1):
                    w.writerow([mtr if c == "motor" else
                                repr(float(cols[c][k] if c in cols else self.motor[c][k, mtr]))
                                for c in CSV_COLUMNS])


def read_timeseries(path: str | Path) -> dict[str, np.ndarray]:
    """Read a timeseries.csv back: every column as an array over rows (both motors interleaved)."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    return {c: np.array([float(r[c]) for r in rows]) for c in CSV_COLUMNS}


def write_text(path: Path, text: str) -> None:
    path.write_text(text)


def write_bytes(path: Path, data: bytes) -> None:
    path.write_bytes(data)


def write_json(path: Path, doc: dict[str, Any]) -> None:
    with open(path, "w") as fh:
        json.dump(doc, fh, indent=2, allow_nan=False, default=_jsonable)
        fh.write("\n")


def _jsonable(x: object) -> Any:
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")
