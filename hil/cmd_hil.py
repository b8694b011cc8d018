"""`x80hil hil` and `x80hil demo`: HIL runs, the plant and the firmware as separate processes on
a CAN bus; and `x80hil plant|firmware`, the two bus processes by hand."""
from __future__ import annotations

import argparse
import multiprocessing
import signal
import threading
import time
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from functools import partial
from pathlib import Path
from typing import Any

from firmware import node as firmware_node
from plant_emulator import node as plant_node

from .bound import energy_bound
from .bus import wire
from .bus.config import BusConfig, add_bus_args, config_from_args
from .bus.node import raise_interrupt
from .cmd_offline import add_figures_arg, add_voltage_arg, faulted, run_files, run_scenario, summary_line
from .errors import InputError
from .figures import plot_overlay
from .files import Writer, check_output_folder, write_outputs
from .flash import image_refusal
from .helpformat import DefaultsHelpFormatter
from .offline import run_offline
from .options import add_run_choice, add_scenario_args, scenario_from_args
from .presets import TABLE_ROWS
from .progress import bar, say, step_callback
from .record import write_json, write_text
from .runner import LOG_FORMATS, HilOptions, HilResult, check_run, run_hil
from .scenario import Scenario
from .table import markdown, table_rows

FORMATTER = DefaultsHelpFormatter


def add_parsers(sub: Any) -> None:
    p = sub.add_parser("hil", help="HIL run of one controller or preset: plant and firmware processes over CAN",
                       formatter_class=FORMATTER,
                       description="Run one controller with the plant emulator and the firmware as "
                                   "separate processes on a CAN bus; write run.json, timeseries.csv, "
                                   "figure.png, hil.json and the frame log into --out.")
    add_run_choice(p)
    p.add_argument("--out", required=True, help="output folder (created; files replaced whole)")
    add_voltage_arg(p)
    _common_args(p)
    p.set_defaults(func=cmd_hil)

    p = sub.add_parser("demo", help="every preset as a HIL run over CAN, and the comparison table",
                       formatter_class=FORMATTER,
                       description="HIL runs of every preset (x80hil presets) on the loopback bus; "
                                   "print the comparison table and write compare.md, compare.json, "
                                   "overlay.png and one sub-folder per run.")
    p.add_argument("--out", default="x80hil-demo", help="output folder")
    p.add_argument("--jobs", type=int, default=2,
                   help="HIL runs at a time, each on its own bus server (1 with -i/-c)")
    p.add_argument("--check-offline", action="store_true",
                   help="also run each scenario offline and show both (lockstep HIL = offline)")
    _common_args(p)
    p.set_defaults(func=cmd_demo)

    for name, main, what in (("plant", plant_node.main, "the plant emulator"),
                             ("firmware", firmware_node.main, "the firmware emulator")):
        p = sub.add_parser(name, add_help=False, prefix_chars="\0",
                           help=f"{what} as a bus process (python -m {main.__module__.split('.')[0]}; "
                                "--help for its options)")
        p.add_argument("args", nargs=argparse.REMAINDER)
        p.set_defaults(func=partial(_forward, main))


def _forward(main: Any, args: argparse.Namespace) -> int:
    code: int = main(args.args)
    return code


def _common_args(p: argparse.ArgumentParser) -> None:
    add_figures_arg(p)
    p.add_argument("--clock", choices=tuple(wire.CLOCKS), default="lockstep",
                   help="lockstep (deterministic, faster than real time) or realtime (wall clock)")
    add_bus_args(p)
    p.add_argument("--log-format", choices=LOG_FORMATS, default="blf",
                   help="python-can log format of the frame log")
    add_scenario_args(p)


def _bus(args: argparse.Namespace) -> BusConfig | None:
    cfg = config_from_args(args)
    if cfg is not None and cfg.interface == "virtual":
        raise InputError("-i virtual is a bus inside one process; a HIL run's processes need a shared "
                         "bus: leave -i out (a python-can-remote server) or use -i socketcan")
    return cfg


def result_files(res: HilResult, figures: bool, prefix: str = "") -> dict[str, Writer]:
    files = {f"{prefix}{name}": w for name, w in run_files(res.record, figures).items()}
    files[f"{prefix}hil.json"] = partial(write_json, doc=res.hil)
    files[f"{prefix}{res.log_name}"] = res.write_log
    return files


def hil_line(res: HilResult) -> str:
    h = res.hil
    speed = h["speed_vs_realtime"]
    line = (f"{h['clock']}, {h['wall_time_s']:.1f} s wall ({speed:.1f}x real time), "
            f"{h['frames_total']} frames, lost {h['lost_total']}, "
            f"deadline misses {h['firmware']['deadline_misses']}")
    disturbed = {k: v for k, v in res.record.meta["disturbances"].items() if v}
    if disturbed:
        line += " | DISTURBED: " + ", ".join(f"{k.replace('_', ' ')} {v}" for k, v in disturbed.items())
    return line


def cmd_hil(args: argparse.Namespace) -> int:
    sc = run_scenario(args)
    opts = HilOptions(clock=args.clock, bus=_bus(args), log_format=args.log_format)
    check_run(sc, opts)
    check_output_folder(args.out)
    bus_text = opts.bus.describe() if opts.bus is not None else "a python-can-remote server on 127.0.0.1"
    say(f"x80hil hil: {sc.label}, {args.clock} clock, over {bus_text}")
    old = signal.signal(signal.SIGTERM, raise_interrupt)
    try:
        with bar(sc.n_steps, f"{sc.label} HIL {args.clock}") as b:
            res = run_hil(sc, HilOptions(clock=opts.clock, bus=opts.bus, log_format=opts.log_format,
                                         progress=step_callback(b)))
        write_outputs(args.out, result_files(res, args.figures))
    finally:
        signal.signal(signal.SIGTERM, old)
    print(f"{summary_line(res.record)} | {hil_line(res)} -> {args.out}")
    return 1 if faulted(res.record) else 0


def offline_metrics(sc: Scenario) -> dict[str, Any]:
    return run_offline(sc).metrics()


def cmd_demo(args: argparse.Namespace) -> int:
    every = {name: scenario_from_args(args, preset=name) for name in TABLE_ROWS}
    refused = {name: why for name, sc in every.items() if (why := image_refusal(sc)) is not None}
    scenarios = {name: sc for name, sc in every.items() if name not in refused}
    if not scenarios:
        raise InputError(f"no preset can run in this window: {next(iter(refused.values()))}")
    bus_cfg = _bus(args)
    if args.jobs < 1:
        raise InputError(f"--jobs must be >= 1, got {args.jobs}")
    opts = HilOptions(clock=args.clock, bus=bus_cfg, log_format=args.log_format,
                      cancel=threading.Event())
    for sc in scenarios.values():
        check_run(sc, opts)
    check_output_folder(args.out)
    # Runs in parallel each need their own bus: with the default one server per run; a bus
    # named with -i/-c is shared, so one run at a time.
    jobs = 1 if bus_cfg is not None else min(args.jobs, len(scenarios))
    old = signal.signal(signal.SIGTERM, raise_interrupt)
    results: dict[str, HilResult] = {}
    t0 = time.monotonic()
    pool = multiprocessing.get_context("spawn").Pool(1) if args.check_offline else None
    executor = ThreadPoolExecutor(max_workers=jobs)
    bus_text = bus_cfg.describe() if bus_cfg is not None else "python-can-remote servers on 127.0.0.1, one per run"
    say(f"x80hil demo: {len(scenarios)} HIL runs ({args.clock}, {jobs} at a time) over {bus_text}")
    for name, why in refused.items():
        say(f"  {name}: refused: {why}")
    try:
        offline = ({name: pool.apply_async(offline_metrics, (sc,)) for name, sc in scenarios.items()}
                   if pool is not None else {})
        pending: set[Future[tuple[str, HilResult]]] = {
            executor.submit(lambda n, s: (n, run_hil(s, opts)), name, sc) for name, sc in scenarios.items()}
        with bar(len(scenarios), "demo", unit="run") as b:
            while pending:
                done, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
                for fut in done:
                    name, res = fut.result()
                    line = f"  {summary_line(res.record)} | {hil_line(res)}"
                    if name in offline:
                        off = offline[name].get(timeout=600)    # the same run without the bus
                        res.hil["offline"] = {"crossed": off["crossed"], "energy_j": off["energy_j"]}
                        line += f"; offline {off['energy_j']:.2f} J"
                    say(line)
                    results[name] = res
                    b.update(1)
        results = {name: results[name] for name in scenarios}      # in the presets' order
        bound = energy_bound(next(iter(scenarios.values())))
        rows = table_rows({name: r.record.metrics() for name, r in results.items()}, bound, refused)
        for r in rows:
            if r["label"] not in results:
                continue                   # the bound's row, a refused one
            h = results[r["label"]].hil
            r.update({"hil_clock": h["clock"], "hil_frames": h["frames_total"], "hil_lost": h["lost_total"],
                      "hil_speed_vs_realtime": h["speed_vs_realtime"]})
            if "offline" in h:
                r["offline_energy_j"], r["offline_crossed"] = h["offline"]["energy_j"], h["offline"]["crossed"]
        md = markdown(rows, f"HIL runs ({args.clock}, plant and firmware processes over CAN) on "
                            f"{args.terrain}, seed {args.seed}")
        files: dict[str, Writer] = {
            "compare.md": partial(write_text, text=md),
            "compare.json": partial(write_json, doc={"rows": rows, "clock": args.clock})}
        if args.figures:
            files["overlay.png"] = partial(plot_overlay, {k: r.record for k, r in results.items()}, bound=bound)
        for name, res in results.items():
            files.update(result_files(res, args.figures, prefix=f"{name}/"))
        write_outputs(Path(args.out), files)
    finally:
        assert opts.cancel is not None
        opts.cancel.set()                  # a failed or interrupted demo stops the other runs
        executor.shutdown(wait=True, cancel_futures=True)
        signal.signal(signal.SIGTERM, old)
        if pool is not None:
            pool.terminate()
            pool.join()
    print(md)
    say(f"{len(scenarios)} HIL runs in {time.monotonic() - t0:.1f} s -> {args.out}")
    return 1 if faulted(*(r.record for r in results.values())) else 0
