"""The paper's ten panels of one run, and an overlay of several runs (matplotlib, no display).
matplotlib is loaded when the first figure is drawn: commands that draw none start without it."""
from __future__ import annotations

import importlib
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from plant_emulator.terrain import parse_terrain

from .record import UNITS, RunRecord

# The paper's order (section IV): left column then right column, row by row.
PANELS = (
    ("alpha_deg", "road slope α"), ("v_a", "armature voltage V_a"),
    ("t_mech", "load torque T_mech"), ("i_a", "armature current I_a"),
    ("omega", "motor speed ω"), ("p_in", "input power P_in = V_a·I_a"),
    ("p_out", "output power P_out = T_mech·ω"), ("e_a", "back-emf E_a"),
    ("xi", "normalised acceleration ξ = (dv/dt)/g"), ("t_em", "electromagnetic torque T_em"),
)


def _pyplot() -> ModuleType:
    matplotlib = importlib.import_module("matplotlib")
    matplotlib.use("Agg")
    return importlib.import_module("matplotlib.pyplot")


def _series(rec: RunRecord, col: str) -> np.ndarray:
    return rec.shared[col] if col in rec.shared else rec.motor[col][:, 0]


def _axes(title: str, extra_rows: int = 0) -> tuple[Any, Any, list[Any]]:
    """The paper's ten panels (time on x) under `extra_rows` full-width panels."""
    plt = _pyplot()
    fig = plt.figure(figsize=(13, 13 + 2.6 * extra_rows), constrained_layout=True)
    grid = fig.add_gridspec(5 + extra_rows, 2)
    tops = [fig.add_subplot(grid[i, :]) for i in range(extra_rows)]
    axes = np.array([[fig.add_subplot(grid[extra_rows + r, c]) for c in range(2)] for r in range(5)])
    for ax in axes.flat[1:]:
        ax.sharex(axes.flat[0])
    fig.suptitle(title)
    for ax, (col, label) in zip(axes.flat, PANELS):
        ax.set_title(label, fontsize=10)
        ax.set_ylabel(UNITS[col] if UNITS[col] != "1" else "–")
        ax.grid(True, alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("time t [s]")
    for ax in tops:
        ax.grid(True, alpha=0.3)
    return fig, axes, tops


def plot_run(rec: RunRecord, path: Path) -> None:
    m = rec.metrics()
    outcome = (f"crossed at {m['crossing_time_s']:.2f} s" if m["crossed"]
               else f"not crossed, {m['distance_m']:.2f} m of {rec.meta['terrain_length_m']:.2f} m")
    fig, axes, (speed,) = _axes(f"{rec.meta['label']} on {rec.meta['terrain']['name']}: {outcome}, "
                                f"energy {m['energy_j']:.1f} J (both motors; panels show the left motor)", 1)
    t = rec.shared["t"]
    for ax, (col, _) in zip(axes.flat, PANELS):
        ax.plot(t, _series(rec, col), lw=1.0)
    speed.plot(t, rec.shared["v"], lw=1.0, label="ground speed v")
    speed.axhline(rec.meta["speed_ref_mps"], color="k", ls="--", lw=0.8,
                  label=f"setpoint {rec.meta['speed_ref_mps']:g} m/s")
    speed.set_title("ground speed against its setpoint", fontsize=10)
    speed.set_ylabel("m/s")
    speed.set_xlabel("time t [s]")
    speed.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    fig.savefig(path, dpi=90, bbox_inches="tight")
    _pyplot().close(fig)


# Runs that coincide (full voltage reached by several controllers) stay distinguishable: each run
# its own colour, dash pattern and width, drawn widest first.
_STYLES = ("-", "--", "-.", ":")


def plot_overlay(records: dict[str, RunRecord], path: Path, bound: dict[str, Any] | None = None) -> None:
    """Several runs: against distance, the terrain, ground speed and cumulative energy (with the
    energy bound's optimum, hil/bound.py, when given); against time, the paper's ten panels."""
    fig, axes, (height, speed, energy) = _axes("Controllers compared (time panels: left motor)", 3)
    first = next(iter(records.values()))
    terrain = parse_terrain(first.meta["terrain"])
    grid = np.linspace(0.0, terrain.length_m, 400)
    height.fill_between(grid, [terrain.height_m(x) for x in grid], min(terrain.height_m(x) for x in grid),
                        color="0.85")
    height.plot(grid, [terrain.height_m(x) for x in grid], color="0.3", lw=1.2)
    height.set_title(f"terrain {terrain.name}: height against distance", fontsize=10)
    height.set_ylabel("m")
    speed.set_title("ground speed against distance", fontsize=10)
    speed.set_ylabel("m/s")
    energy.set_title("energy of both motors against distance (regeneration counted)", fontsize=10)
    energy.set_ylabel("J")
    energy.set_xlabel("distance s [m]")
    n = len(records)
    for i, (label, rec) in enumerate(records.items()):
        style = {"lw": 2.6 - 1.6 * i / max(1, n - 1), "ls": _STYLES[i % len(_STYLES)], "color": f"C{i % 10}",
                 "label": label, "zorder": 2 + i}
        s, t = rec.shared["s"], rec.shared["t"]
        speed.plot(s, rec.shared["v"], **style)
        # The energy at the start of each period (0 at the start) and after the last one.
        spent = np.concatenate(([0.0], np.cumsum(rec.motor["p_in"].sum(axis=1)) * rec.meta["ts"]))
        energy.plot(np.append(s, rec.meta["final_s_m"]), spent, **style)
        for ax, (col, _) in zip(axes.flat, PANELS):
            ax.plot(t, _series(rec, col), **{**style, "label": None})
    if bound is not None and "profile" in bound:
        prof = bound["profile"]
        kw = {"color": "k", "lw": 1.0, "ls": (0, (1, 1)), "zorder": 20,
              "label": f"bound ({bound['energy_to_finish_j']:.2f} J to the line)"}
        speed.plot(prof["s_m"], prof["v_mps"], **kw)
        energy.plot(prof["s_m"], prof["energy_j"], **kw)
    for ax in (height, speed, energy):
        ax.set_xlim(0.0, terrain.length_m * 1.02)
        ax.axvline(terrain.length_m, color="0.5", lw=0.8)
    speed.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), title="run")
    fig.savefig(path, dpi=90, bbox_inches="tight")
    _pyplot().close(fig)
