"""Bench: the identification fit's wall time for a 60 s experiment log.

    python bench/identify_speed.py [--duration 60]

The experiment (`x80hil deploy --experiment identify`) against the emulated board with a true
parameter set unlike the prior (set B of tests/test_identify.py), in process (the board's
InProcessLink); then the fit of tools/identify.py on that log, timed; and, as the baseline
measured in the same run, one simulation of the plant on the log's voltages (the fit's unit of
work). Prints the fit's time, its number of simulations and the ratio to one simulation, and
the errors against the true values.
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from hil.cli import build_parser
from hil.cmd_deploy import LEVEL, cmd_deploy
from hil.cmd_identify import read_log
from plant_emulator.board import BoardSetup, InProcessLink, Pms5005Board
from plant_emulator.params import load_params
from tools.identify import fit, simulate

TRUE = {"armature_resistance": 3.6, "motor_constant": 0.017, "rotor_inertia": 3.5e-6,
        "viscous_damping": 0.5e-6, "rolling_coefficient": 0.035}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", default="60")
    args = ap.parse_args()
    true = load_params(None, TRUE)
    with tempfile.TemporaryDirectory() as tmp:
        board = Pms5005Board(BoardSetup(true, LEVEL, 1))
        parsed = build_parser().parse_args(["deploy", "--experiment", "identify", "--duration", args.duration,
                                            "--out", f"{tmp}/dep", "--no-figures"])
        cmd_deploy(parsed, link=InProcessLink(board))
        m, prior, _ = read_log(Path(tmp) / "dep", load_params())
    t0 = time.perf_counter()
    simulate(prior, m)
    one = time.perf_counter() - t0
    t0 = time.perf_counter()
    result = fit([m], prior)
    took = time.perf_counter() - t0
    print(f"{m.n} periods ({m.n * m.ts:.0f} s at {1 / m.ts:.0f} Hz): fit {took:.2f} s, {result.iterations} "
          f"simulations; one simulation {one * 1000:.0f} ms; the fit = {took / one:.0f} simulations' time")
    values = true.values()
    for key, est in result.estimate.items():
        lo, hi = result.ci95[key]
        print(f"  {key:22s} {100 * (est - values[key]) / values[key]:+6.2f} % of the true value, "
              f"95 % interval ±{50 * (hi - lo) / est:.2f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
