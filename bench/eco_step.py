"""Bench: the firmware eco step against the DMC step, the eco table's size, `x80hil eco-table`
and `x80hil optimum`, in one run.

    .venv/bin/python bench/eco_step.py [--terrain ditch --deadline 14] [--no-optimum]

Prints (all measured here, now):
  - the eco step's time (Python integer step, one motor), median and 90th percentile, and the
    dmc-voltage step's (Np = 400 with the terrain preview) on the same inputs: the speed,
    current and distance that motor 0 saw in an offline eco run (target: eco median < 50 us);
  - their ratio;
  - the eco table: nodes, node spacing, bytes on the board (target <= 64 KiB);
  - the wall time of `x80hil eco-table` and (unless --no-optimum) of `x80hil optimum`, each as a
    fresh process.
"""
from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from firmware.dmc import DmcVoltage
from firmware.eco import Eco
from hil.flash import firmware_config
from hil.offline import run_offline
from hil.scenario import make_scenario


class Recorder:
    def __init__(self, inner):
        self.inner, self.mode, self.rows = inner, inner.mode, []

    def update(self, motor, speed_q, current_q, distance_counts, periods=1):
        if motor == 0:
            self.rows.append((speed_q, current_q, distance_counts))
        return self.inner.update(motor, speed_q, current_q, distance_counts, periods)


def time_steps(ctl, rows, repeats: int) -> np.ndarray:
    clock = time.perf_counter_ns
    out = []
    for _ in range(repeats):
        for sp, cur, dist in rows:
            t0 = clock()
            ctl.update(0, sp, cur, dist)
            out.append(clock() - t0)
    return np.array(out) / 1000.0


def command(*args: str) -> list[str]:
    exe = Path(sys.executable).with_name("x80hil")
    return [str(exe), *args] if exe.exists() else [sys.executable, "-m", "hil.cli", *args]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--terrain", default="ditch")
    ap.add_argument("--deadline", type=float, default=14.0)
    ap.add_argument("--repeats", type=int, default=3, help="passes over the run's inputs")
    ap.add_argument("--no-optimum", action="store_true", help="skip timing x80hil optimum (about 35 s)")
    args = ap.parse_args()
    sc = make_scenario("eco", terrain=args.terrain, duration=args.deadline)
    cfg = firmware_config(sc)
    rec: list[Recorder] = []
    run_offline(sc, wrap_controller=lambda inner: rec.append(Recorder(inner)) or rec[-1])
    rows = rec[0].rows
    dmc_cfg = firmware_config(make_scenario("dmc-voltage", terrain=args.terrain, duration=args.deadline))
    eco_t = time_steps(Eco(cfg), rows, args.repeats)
    dmc_t = time_steps(DmcVoltage(dmc_cfg), rows, args.repeats)
    print(f"inputs: motor 0 of an offline eco run on {args.terrain}, {len(rows)} periods x {args.repeats}")
    print(f"eco step: median {np.median(eco_t):.2f} us, p90 {np.percentile(eco_t, 90):.2f} us (target median < 50 us)")
    print(f"dmc-voltage step (Np {dmc_cfg.gain_table['np']}, preview): median {np.median(dmc_t):.2f} us, "
          f"p90 {np.percentile(dmc_t, 90):.2f} us")
    print(f"ratio dmc / eco step medians: {np.median(dmc_t) / np.median(eco_t):.2f}x")
    t = cfg.eco_table
    f = t["fixed"]
    print(f"eco table: {len(f['volts'])} nodes every {2 ** f['node_shift']} counts "
          f"({2 ** f['node_shift'] / sc.params.counts_per_meter * 1000:.2f} mm), {t['table_bytes']} bytes "
          f"({t['table_bytes'] / 1024:.1f} KiB; target <= 64 KiB)")
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        subprocess.run(command("eco-table", "--terrain", args.terrain, "--deadline", str(args.deadline),
                               "--out", f"{tmp}/eco"), check=True, capture_output=True)
        print(f"x80hil eco-table: {time.perf_counter() - t0:.2f} s as a fresh process")
        if not args.no_optimum:
            t0 = time.perf_counter()
            subprocess.run(command("optimum", "--terrain", args.terrain, "--deadline", str(args.deadline),
                                   "--out", f"{tmp}/optimum"), check=True, capture_output=True)
            print(f"x80hil optimum: {time.perf_counter() - t0:.1f} s as a fresh process (DP and collocation, "
                  "both objectives, the plant check, the figure)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
