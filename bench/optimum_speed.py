"""How long `x80hil optimum` takes on the ditch, each method separately, against one offline 14 s
run measured in the same call.

    python bench/optimum_speed.py [--dp-levels 4] [--intervals 2000] [--terrain ditch --deadline 14]

Prints, for net and drawn energy: each DP grid's time and figure, each collocation mesh's time and
figure, the check in the fixed-step plant, and the whole command (compute_optimum, no figure), each
also as a multiple of the offline run.
"""
from __future__ import annotations

import argparse
import time

from hil.offline import run_offline
from hil.scenario import make_scenario
from plant_emulator.params import load_params
from plant_emulator.terrain import load_terrain
from tools import optimum as opt


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--terrain", default="ditch")
    ap.add_argument("--deadline", type=float, default=14.0)
    ap.add_argument("--dp-levels", type=int, default=opt.DEFAULT_DP_LEVELS)
    ap.add_argument("--intervals", type=int, default=opt.DEFAULT_INTERVALS)
    args = ap.parse_args()
    params, terrain = load_params(), load_terrain(args.terrain)
    limits = opt.Limits(args.deadline, 4.3)
    settings = opt.Settings(args.dp_levels, args.intervals)

    t0 = time.perf_counter()
    run_offline(make_scenario("pid", terrain=args.terrain))
    base = time.perf_counter() - t0
    print(f"baseline: one offline pid run, 14 s of plant: {base:.2f} s")

    drive = opt.Drive(params, terrain)
    full = opt.full_voltage_crossing(drive, limits.voltage_limit_v)
    for objective in opt.OBJECTIVES:
        print(f"{objective} energy")
        total, guess = 0.0, None
        for ds, dv, n_volts in settings.dp_grids():
            t0 = time.perf_counter()
            r = opt.solve_dp(drive, limits, objective, ds, dv, n_volts, float(full.v.max()), guess)
            dt = time.perf_counter() - t0
            total += dt
            guess = r.multiplier or None
            print(f"  DP ds {1000 * ds:5.1f} mm, {n_volts:3d} voltages: {dt:6.2f} s ({dt / base:5.1f}x), "
                  f"{r.trajectory.energy_j(objective):.4f} J, {r.solves} solves")
        print(f"  DP all grids: {total:.2f} s ({total / base:.1f}x)")
        total, best = 0.0, None
        for n in settings.meshes():
            t0 = time.perf_counter()
            start = None if best is None else best.trajectory
            c = opt.solve_collocation(drive, limits, objective, n, full, start=start)
            dt = time.perf_counter() - t0
            total += dt
            best = c
            print(f"  collocation {c.intervals:5d} intervals: {dt:6.2f} s ({dt / base:5.1f}x), "
                  f"{c.trajectory.energy_j(objective):.4f} J, {c.iterations} IPOPT iterations")
        print(f"  collocation all meshes: {total:.2f} s ({total / base:.1f}x)")
        assert best is not None
        t0 = time.perf_counter()
        sim, _ = opt.confirm(params, terrain, drive, limits, objective, settings.intervals, full, best.trajectory,
                             settings.ts)
        dt = time.perf_counter() - t0
        print(f"  plant check: {dt:.2f} s, crosses at {sim.crossing_time_s:.3f} s")
    t0 = time.perf_counter()
    opt.compute_optimum(params, terrain, limits, settings)
    dt = time.perf_counter() - t0
    print(f"whole command (no figure): {dt:.2f} s ({dt / base:.1f}x the offline run)")


if __name__ == "__main__":
    main()
