"""`x80hil sim` and `x80hil compare`: offline runs (plant and firmware in one process) and the
comparison table of every preset."""
from __future__ import annotations

import argparse
from functools import partial
from pathlib import Path
from typing import Any

from .bound import energy_bound
from .errors import InputError
from .figures import plot_overlay, plot_run
from .files import Writer, check_output_folder, write_outputs
from .flash import image_refusal
from .helpformat import DefaultsHelpFormatter
from .offline import run_offline
from .options import add_run_choice, add_scenario_args, scenario_from_args
from .presets import PRESETS, TABLE_ROWS
from .progress import bar, say, step_callback
from .record import RunRecord, fault_text, write_json, write_text
from .scenario import Scenario
from .table import markdown, table_rows

FORMATTER = DefaultsHelpFormatter


def add_parsers(sub: Any) -> None:
    p = sub.add_parser("sim", help="offline run of one controller or preset (plant and firmware in one process)",
                       formatter_class=FORMATTER,
                       description="Run one controller offline in lockstep and write run.json, "
                                   "timeseries.csv and figure.png into --out.")
    add_run_choice(p)
    p.add_argument("--out", required=True, help="output folder (created; files replaced whole)")
    add_voltage_arg(p)
    add_figures_arg(p)
    add_scenario_args(p)
    p.set_defaults(func=cmd_sim)

    p = sub.add_parser("compare", help="offline runs of every preset and the comparison table",
                       formatter_class=FORMATTER,
                       description="Run every preset (x80hil presets) offline on the same scenario; "
                                   "print and write compare.md, compare.json and overlay.png, one "
                                   "sub-folder per run.")
    p.add_argument("--out", required=True, help="output folder")
    add_figures_arg(p)
    add_scenario_args(p)
    p.set_defaults(func=cmd_compare)


def add_figures_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-figures", dest="figures", action="store_false",
                   help="write no PNG figures (matplotlib takes about half a second per figure)")


def add_voltage_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--voltage", type=float, default=None,
                   help="open-loop voltage, V (open-loop only; none: 3 V, or the preset's)")


def run_scenario(args: argparse.Namespace) -> Scenario:
    """The scenario of sim/hil/flash, with --voltage for open loop only."""
    extra = {}
    if args.voltage is not None:
        controller = args.controller or PRESETS[args.preset].controller
        if controller != "open-loop":
            raise InputError(f"--voltage sets the open-loop voltage; it does not apply to {controller}")
        extra["open_loop_voltage"] = args.voltage
    return scenario_from_args(args, **extra)


def run_files(rec: RunRecord, figures: bool = True) -> dict[str, Writer]:
    files: dict[str, Writer] = {"run.json": partial(write_json, doc=rec.run_json()),
                                "timeseries.csv": rec.write_csv}
    if figures:
        files["figure.png"] = partial(plot_run, rec)
    return files


def summary_line(rec: RunRecord) -> str:
    m = rec.metrics()
    crossed = (f"crossed at {m['crossing_time_s']:.2f} s" if m["crossed"]
               else f"not crossed ({m['distance_m']:.2f} m)")
    line = (f"{rec.meta['label']}: {crossed}, {m['energy_j']:.1f} J "
            f"(drawn {m['energy_drawn_j']:.1f} J), peak {m['peak_power_w']:.1f} W")
    for f in rec.meta.get("faults", []):
        at = f.get("step_index", f["period"])
        line += (f" | FAULTED: {f['process']} {fault_text(f['errors'])} at period {at} "
                 f"({at * rec.meta['ts']:.2f} s)")
    return line


def faulted(*records: RunRecord) -> bool:
    """A run whose firmware faulted: the command exits 1 once its outputs are written."""
    return any(rec.meta.get("faults") for rec in records)


def cmd_sim(args: argparse.Namespace) -> int:
    sc = run_scenario(args)
    check_output_folder(args.out)
    with bar(sc.n_steps, f"{sc.label} offline") as b:
        rec = run_offline(sc, progress=step_callback(b))
    write_outputs(args.out, run_files(rec, args.figures))
    print(f"{summary_line(rec)} -> {args.out}")
    return 1 if faulted(rec) else 0


def cmd_compare(args: argparse.Namespace) -> int:
    check_output_folder(args.out)
    records: dict[str, RunRecord] = {}
    scenarios = {name: scenario_from_args(args, preset=name) for name in TABLE_ROWS}
    refused = {name: why for name, sc in scenarios.items() if (why := image_refusal(sc)) is not None}
    with bar(len(TABLE_ROWS), "compare", unit="run") as b:
        for name, sc in scenarios.items():
            if name in refused:
                say(f"  {name}: refused: {refused[name]}")
            else:
                records[name] = run_offline(sc)
                say(f"  {summary_line(records[name])}")
            b.update(1)
    bound = energy_bound(scenarios[TABLE_ROWS[0]])
    rows = table_rows({name: rec.metrics() for name, rec in records.items()}, bound, refused)
    md = markdown(rows, f"Offline runs on {args.terrain}, seed {args.seed}")
    files: dict[str, Writer] = {
        "compare.md": partial(write_text, text=md),
        "compare.json": partial(write_json, doc={"rows": rows})}
    if args.figures:
        files["overlay.png"] = partial(plot_overlay, records, bound=bound)
    for label, rec in records.items():
        files.update({f"{label}/{name}": w for name, w in run_files(rec, args.figures).items()})
    write_outputs(Path(args.out), files)
    print(md)
    return 1 if faulted(*records.values()) else 0
