"""`x80hil sim` and `x80hil compare`: offline runs and the comparison table."""
from __future__ import annotations

import argparse
import sys
from functools import partial
from pathlib import Path

from firmware.core import CONTROLLERS

from . import compare as cmp
from .offline import run_offline
from .record import RunRecord, write_json, write_outputs
from .options import add_scenario_args, run_spec_from_args


def plot_run(rec, path) -> None:
    """matplotlib loads only when a figure is drawn: `x80hil gains` starts without it."""
    from .figures import plot_run as draw   # noqa: PLC0415
    draw(rec, path)


def plot_overlay(records, path) -> None:
    from .figures import plot_overlay as draw   # noqa: PLC0415
    draw(records, path)


def add_parsers(sub) -> None:
    p = sub.add_parser("sim", help="offline run of one controller (plant and firmware in one process)",
                       description="Run one controller offline in lockstep and write run.json, "
                                   "timeseries.csv and figure.png into --out.")
    p.add_argument("--controller", required=True, help=f"one of: {', '.join(CONTROLLERS)}")
    p.add_argument("--out", required=True, help="output folder (created; files replaced whole)")
    p.add_argument("--voltage", type=float, default=None, help="open-loop voltage in V (default 3)")
    add_scenario_args(p)
    p.set_defaults(func=cmd_sim)

    p = sub.add_parser("compare", help="offline runs of every controller and the comparison table",
                       description="Run every controller offline on the same scenario; print and "
                                   "write compare.md, compare.json and overlay.png, one sub-folder per run.")
    p.add_argument("--out", required=True, help="output folder")
    add_scenario_args(p)
    p.set_defaults(func=cmd_compare)


def scenario_from_args(args, controller: str, **options):
    """The scenario of the command line; a compare entry's own options win (named tunings)."""
    return run_spec_from_args(args, controller, options).scenario()


def run_files(rec: RunRecord) -> dict:
    return {"run.json": partial(write_json, doc=rec.run_json()),
            "timeseries.csv": rec.write_csv,
            "figure.png": partial(plot_run, rec)}


def cmd_sim(args) -> int:
    if args.voltage is not None and args.controller != "open-loop":
        raise ValueError("--voltage sets the open-loop voltage; it does not apply to " + args.controller)
    sc = scenario_from_args(args, args.controller,
                            **({} if args.voltage is None else {"open_loop_voltage": args.voltage}))
    rec = run_offline(sc)
    write_outputs(args.out, run_files(rec))
    m = rec.metrics()
    print(f"{sc.controller}: crossed={m['crossed']} time={m['crossing_time_s']} "
          f"distance={m['distance_m']:.3f} m energy={m['energy_j']:.2f} J -> {args.out}")
    return 0


def cmd_compare(args) -> int:
    out = Path(args.out)
    entries = [e for e in cmp.ENTRIES if e.controller in CONTROLLERS]
    records, results = {}, {}
    for i, e in enumerate(entries, 1):
        sc = scenario_from_args(args, e.controller, **e.options)
        print(f"[{i}/{len(entries)}] {e.label} ...", file=sys.stderr, flush=True)
        rec = run_offline(sc)
        records[e.label], results[e.label] = rec, rec.metrics()
    rows = cmp.table_rows(results, entries)
    md = cmp.markdown(rows, f"Offline runs on {args.terrain}, seed {args.seed}")
    files = {"compare.md": lambda p: p.write_text(md),
             "compare.json": partial(write_json, doc={"rows": rows}),
             "overlay.png": partial(plot_overlay, records)}
    for label, rec in records.items():
        files.update({f"{label}/{name}": w for name, w in run_files(rec).items()})
    write_outputs(out, files)
    print(md)
    return 0
