"""HIL timing benchmark: a 14 s real-time run at 50 Hz and a 14 s lockstep run, in one call.

    python bench/hil_speed.py [--controller pid] [--duration 14] [-i socketcan -c vcan0] [--json FILE]

Real time (targets: no deadline miss, p99 period jitter under 1 ms): the firmware process's
deadline misses, period jitter |period - Ts| between its releases (p50/p99/max), release lateness,
FirmwareCore.step time percentiles, and the plant process's own tick jitter and late commands.
Lockstep (target: at least 5x faster than real time): wall time of the run from START to the
plant's final truth frame, and simulated / wall time. Both over the same bus: by default one
python-can-remote server on 127.0.0.1 that this script starts and stops.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil.bus.config import add_bus_args, config_from_args
from hil.bus.server import BusServer
from hil.runner import HilOptions, run_hil
from hil.scenario import make_scenario


def _p(d, key="p50"):
    return float("nan") if not d else d[key]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="bench/hil_speed.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("--controller", default="pid")
    ap.add_argument("--duration", type=float, default=14.0)
    ap.add_argument("--json", default=None, help="also write the figures here")
    add_bus_args(ap)
    args = ap.parse_args(argv)
    try:
        bus_cfg = config_from_args(args)
    except ValueError as exc:
        print(f"hil_speed: error: {exc}", file=sys.stderr)
        return 2
    sc = make_scenario(args.controller, duration=args.duration)
    server = None
    try:
        with tempfile.TemporaryDirectory(prefix="hil_speed-") as tmp:
            if bus_cfg is None:
                server = BusServer().start()
            cfg = bus_cfg or server.config
            (Path(tmp) / "rt").mkdir()
            (Path(tmp) / "ls").mkdir()
            t0 = time.monotonic()
            rt = run_hil(sc, HilOptions(clock="realtime", bus=cfg), workdir=Path(tmp) / "rt")
            t1 = time.monotonic()
            ls = run_hil(sc, HilOptions(clock="lockstep", bus=cfg), workdir=Path(tmp) / "ls")
            t2 = time.monotonic()
    finally:
        if server is not None:
            server.stop()
    fw, pl = rt.hil["firmware"], rt.hil["plant"]
    jit, lat, st = fw["period_jitter_us"], fw["release_lateness_us"], fw["step_time_us"]
    speed = ls.hil["speed_vs_realtime"]
    figures = {
        "bus": f"{cfg.interface} {cfg.channel}",
        "controller": args.controller, "duration_s": args.duration, "ts_s": rt.record.meta["ts"],
        "realtime": {"deadline_misses": fw["deadline_misses"], "period_jitter_us": jit,
                     "release_lateness_us": lat, "step_time_us": st,
                     "plant_tick_jitter_us": pl["period_jitter_us"],
                     "plant_late_commands": pl["late_commands"], "lost_frames": rt.hil["lost_total"],
                     "wall_time_s": rt.hil["wall_time_s"], "total_s_incl_start_stop": t1 - t0},
        "lockstep": {"wall_time_s": ls.hil["wall_time_s"], "speed_vs_realtime": speed,
                     "total_s_incl_start_stop": t2 - t1, "frames": ls.hil["frames_total"],
                     "lost_frames": ls.hil["lost_total"]},
        "energy_j": {"realtime": rt.record.metrics()["energy_j"], "lockstep": ls.record.metrics()["energy_j"]},
    }
    ok_miss = fw["deadline_misses"] == 0
    ok_jit = jit is not None and jit["p99"] < 1000.0
    ok_speed = speed >= 5.0
    print(f"bus: {figures['bus']}; controller {args.controller}; {args.duration:g} s at "
          f"{1 / rt.record.meta['ts']:g} Hz")
    print(f"real time : deadline misses {fw['deadline_misses']} [{'ok' if ok_miss else 'MISSED'}: target 0]")
    print(f"            period jitter p50 {_p(jit):.1f} us, p99 {_p(jit, 'p99'):.1f} us, max {_p(jit, 'max'):.1f} us "
          f"[{'ok' if ok_jit else 'MISSED'}: target p99 < 1000 us]")
    print(f"            release lateness p50 {_p(lat):.1f} us, p99 {_p(lat, 'p99'):.1f} us")
    print(f"            FirmwareCore.step p50 {_p(st):.1f} us, p90 {_p(st, 'p90'):.1f} us, "
          f"p99 {_p(st, 'p99'):.1f} us, max {_p(st, 'max'):.1f} us")
    pj = pl["period_jitter_us"]
    print(f"            plant tick jitter p50 {_p(pj):.1f} us, p99 {_p(pj, 'p99'):.1f} us; "
          f"late commands {pl['late_commands']}; lost frames {rt.hil['lost_total']}")
    for who, st in (("firmware", fw), ("plant", pl)):
        sched = st.get("scheduler") or {}
        print(f"            {who} scheduling: {sched.get('policy')} on CPUs {sched.get('cpus')}"
              + (f" ({sched['refused']})" if sched.get("refused") else "") + ", 0.3 ms spin before each deadline")
    print(f"lockstep  : {args.duration:g} s simulated in {ls.hil['wall_time_s']:.2f} s wall = {speed:.1f}x "
          f"real time [{'ok' if ok_speed else 'MISSED'}: target >= 5x] "
          f"({t2 - t1:.2f} s incl. process start and stop)")
    print(f"energy    : real time {figures['energy_j']['realtime']:.3f} J, lockstep "
          f"{figures['energy_j']['lockstep']:.3f} J")
    if args.json:
        Path(args.json).write_text(json.dumps(figures, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
