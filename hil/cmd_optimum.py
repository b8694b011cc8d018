"""`x80hil optimum`: the least energy that crosses a terrain by a deadline within a voltage limit
(tools/optimum.py), by dynamic programming and by direct collocation, checked in the fixed-step
plant; optimum.json and figure.png."""
from __future__ import annotations

import argparse
import importlib
import math
from functools import partial
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from plant_emulator.params import ParamsError, load_params, parse_overrides
from plant_emulator.terrain import TerrainError, load_terrain, shipped_names
from tools.optimum import DEFAULT_DP_LEVELS, DEFAULT_INTERVALS, Limits, Optimum, Settings, compute_optimum

from .errors import InputError
from .files import Writer, check_output_folder, write_outputs
from .helpformat import DefaultsHelpFormatter
from .progress import bar
from .record import write_json
from .scenario import DEFAULT_DURATION, DEFAULT_TS, PREDICTIVE_VOLTAGE_LIMIT

FORMATTER = DefaultsHelpFormatter
# Deadlines that leave slack on the shipped terrains at 4.3 V with the built-in parameters (full
# voltage all the way crosses the ditch in 13.33 s, ditch-steep 18.29 s, hill 13.92 s, slopes 11.29 s).
SUGGESTED_DEADLINES = {"ditch": 14.0, "ditch-steep": 20.0, "hill": 16.0, "slopes": 13.0}


def add_parsers(sub: Any) -> None:
    names = ", ".join(f"{n} (deadline {SUGGESTED_DEADLINES[n]:g} s)" if n in SUGGESTED_DEADLINES else n
                      for n in shipped_names())
    p = sub.add_parser(
        "optimum", help="the least energy that crosses a terrain by a deadline: the bound every controller is held to",
        formatter_class=FORMATTER,
        description="The minimum-energy crossing of a terrain by a deadline with |V_a| within a limit on both "
                    "motors, on the plant's equations (electrical dynamics quasi-static), counted from rest to "
                    "the finish line, for net energy (regeneration counted) and drawn energy. Two methods "
                    "check each other: dynamic programming over (distance, speed) on refined grids, and "
                    "direct collocation with casadi and IPOPT on refined meshes. The optimal voltages, "
                    f"sampled at Ts, are then run in the fixed-step plant. Terrains by name: {names}. "
                    "Writes optimum.json and figure.png (voltage, speed and power against distance) into --out.")
    p.add_argument("--terrain", default="ditch",
                   help=f"terrain name ({', '.join(shipped_names())}) or a JSON terrain file")
    p.add_argument("--params", default=None,
                   help="robot parameter file (none: the built-in X80 set; x80hil params lists it)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one robot parameter, e.g. --set overrun_efficiency=0.8 (repeatable)")
    p.add_argument("--deadline", type=float, default=DEFAULT_DURATION, help="arrive at the finish line by this time, s")
    p.add_argument("--voltage-limit", type=float, default=PREDICTIVE_VOLTAGE_LIMIT,
                   help="|V_a| at most this on both motors, V")
    p.add_argument("--ts", type=float, default=DEFAULT_TS, help="control period of the check in the plant, s")
    p.add_argument("--dp-levels", type=int, default=DEFAULT_DP_LEVELS,
                   help="DP grids, from ds 40 mm halving (each level about 3x the time of the one before)")
    p.add_argument("--intervals", type=int, default=DEFAULT_INTERVALS,
                   help="collocation intervals of the finest mesh (three coarser meshes, each half, are solved too)")
    p.add_argument("--no-figures", dest="figures", action="store_false", help="write no figure.png")
    p.add_argument("--out", required=True, help="output folder (created; files replaced whole)")
    p.set_defaults(func=cmd_optimum)


def _inputs(args: argparse.Namespace) -> tuple[Any, Any, Limits, Settings]:
    try:
        params = load_params(args.params, parse_overrides(list(args.set or [])) or None)
        terrain = load_terrain(args.terrain)
    except (ParamsError, TerrainError) as exc:
        raise InputError(str(exc)) from None
    if not 1 <= args.dp_levels <= 6:
        raise InputError(f"--dp-levels must be 1 to 6, got {args.dp_levels}")
    if not 40 <= args.intervals <= 20000:
        raise InputError(f"--intervals must be 40 to 20000, got {args.intervals}")
    if not (math.isfinite(args.ts) and 0 < args.ts <= 1.0):
        raise InputError(f"--ts must be in (0, 1] s, got {args.ts}")
    return params, terrain, Limits(args.deadline, args.voltage_limit), Settings(args.dp_levels, args.intervals, args.ts)


def cmd_optimum(args: argparse.Namespace) -> int:
    params, terrain, limits, settings = _inputs(args)
    check_output_folder(args.out)
    steps = 2 * (settings.dp_levels + len(settings.meshes()) + 1)
    with bar(steps, "optimum", unit="solve") as b:
        def progress(line: str) -> None:
            b.set_postfix_str(line, refresh=False)
            b.update(1)
        opt = compute_optimum(params, terrain, limits, settings, progress)
    files: dict[str, Writer] = {"optimum.json": partial(write_json, doc=opt.doc)}
    if args.figures:
        files["figure.png"] = partial(plot_optimum, opt)
    write_outputs(Path(args.out), files)
    print("\n".join(summary(opt.doc)) + f"\n-> {args.out}")
    return 0


def summary(doc: dict[str, Any]) -> list[str]:
    fv = doc["full_voltage"]
    lines = [f"{doc['terrain']['name']} by {doc['deadline_s']:g} s within {doc['voltage_limit_v']:g} V, "
             f"parameters {doc['params']['file']} "
             f"(full voltage all the way: {fv['time_s']:.2f} s, to the finish {fv['energy_net_j']:.3f} J net, "
             f"{fv['energy_drawn_j']:.3f} J drawn)"]
    for name, o in doc["objectives"].items():
        pc = o["plant_check"]
        dp = o["dp"]["grids"][-1]
        lines.append(f"  {name:5s} bound {o['bound_j']:.3f} J ({-100 * o['saving_vs_full_voltage']:+.1f} % vs full "
                     f"voltage); DP {dp['energy_j']:.3f} J at ds {1000 * dp['ds_m']:g} mm, extrapolated "
                     f"{100 * o['dp_extrapolated_over_bound']:+.2f} %; in the plant {pc['crossing_time_s']:.2f} s, "
                     f"{pc['energy_net_j' if name == 'net' else 'energy_drawn_j']:.3f} J "
                     f"({100 * pc['over_bound']:+.2f} %)")
    return lines


def _pyplot() -> ModuleType:
    matplotlib = importlib.import_module("matplotlib")
    matplotlib.use("Agg")
    return importlib.import_module("matplotlib.pyplot")


def plot_optimum(opt: Optimum, path: Path) -> None:
    """Terrain height, voltage, speed and both motors' power against distance: the net and the
    drawn optimum, and full voltage all the way for reference."""
    plt = _pyplot()
    doc = opt.doc
    fig, axes = plt.subplots(4, 1, figsize=(10, 11), sharex=True, constrained_layout=True)
    fig.suptitle(f"Least-energy crossing of {doc['terrain']['name']} by {doc['deadline_s']:g} s, "
                 f"|V| ≤ {doc['voltage_limit_v']:g} V: net {doc['net_energy_j']:.2f} J, drawn "
                 f"{doc['drawn_energy_j']:.2f} J (full voltage {doc['full_voltage']['energy_net_j']:.2f} J net, "
                 f"{doc['full_voltage']['energy_drawn_j']:.2f} J drawn, to the finish line)", fontsize=10)
    starts = np.cumsum([0.0] + [seg["length_m"] for seg in doc["terrain"]["segments"]])
    heights = np.cumsum([0.0] + [seg["length_m"] * math.sin(math.radians(seg["slope_deg"]))
                                 for seg in doc["terrain"]["segments"]])
    axes[0].plot(starts, heights, color="0.3")
    axes[0].set_ylabel("height [m]")
    full = opt.full
    styles = {"net": ("C0", "-"), "drawn": ("C1", "--")}
    for name, tr in opt.best.items():
        color, ls = styles[name]
        label = f"least {name} energy ({doc['objectives'][name]['bound_j']:.2f} J)"
        axes[1].plot(tr.s, tr.volts, color=color, ls=ls, label=label)
        axes[2].plot(tr.s, tr.v, color=color, ls=ls)
        axes[3].plot(tr.s, tr.power_w, color=color, ls=ls)
    if full is not None:
        vlim = doc["voltage_limit_v"]
        axes[1].plot(full.s, np.full(full.s.size, vlim), color="0.5", lw=0.8, label="full voltage")
        axes[2].plot(full.s, full.v, color="0.5", lw=0.8)
        axes[3].plot(full.s, opt.full_power, color="0.5", lw=0.8)
    for ax, label in zip(axes[1:], ("voltage V_a [V]", "ground speed v [m/s]", "input power, both motors [W]")):
        ax.set_ylabel(label)
    for ax in axes:
        ax.grid(True, alpha=0.3)
        for b in starts[1:-1]:
            ax.axvline(b, color="0.8", lw=0.6)
    axes[-1].set_xlabel("distance s [m]")
    fig.legend(loc="outside lower center", ncol=3, fontsize=9)
    fig.savefig(path, dpi=90)
    plt.close(fig)
