"""Energy to the finish line in every run record, and the energy bound as the comparison tables'
yardstick (hil/bound.py, hil/table.py): issue 10, item 4."""
from __future__ import annotations

import json

import numpy as np
import pytest

from firmware.fixedpoint import from_q, to_q
from hil.bound import energy_bound
from hil.cli import main as run_cli
from hil.figures import plot_overlay
from hil.offline import run_offline
from hil.scenario import make_scenario
from tools import optimum


def test_energy_to_the_finish_line_agrees_with_the_plants_own_integral():
    """The record's figure (per-period V*I means, interpolated at the crossing) against the
    plant's exact charge-based energy over the same voltages (tools/optimum.simulate)."""
    sc = make_scenario("open-loop", open_loop_voltage=4.3)
    m = run_offline(sc).metrics()
    volts = from_q(to_q(4.3))                       # the firmware's Q16 open-loop voltage
    sim = optimum.simulate(sc.params, sc.terrain, np.full(sc.n_steps, volts), sc.ts)
    assert m["crossing_time_s"] == pytest.approx(sim.crossing_time_s, abs=1e-9)
    assert m["energy_to_finish_j"] == pytest.approx(sim.energy_net_j, rel=1e-9)
    assert m["energy_drawn_to_finish_j"] == pytest.approx(sim.energy_drawn_j, rel=1e-9)
    # it arrived 0.67 s early and drove on: the window counts more
    assert m["energy_j"] - m["energy_to_finish_j"] > 0.3


def test_a_run_that_does_not_cross_has_no_energy_to_the_finish():
    m = run_offline(make_scenario("open-loop", duration=2.0)).metrics()
    assert not m["crossed"] and m["energy_to_finish_j"] is None and m["energy_drawn_to_finish_j"] is None


def test_the_bound_agrees_with_dynamic_programming_and_an_impossible_deadline_says_why():
    """The table's bound (collocation) against the other method on its coarsest grid: every DP
    path is one the model drives, so it lies above, and within its grid's 2 %."""
    sc = make_scenario("pid")
    b = energy_bound(sc)
    drive = optimum.Drive(sc.params, sc.terrain)
    full = optimum.full_voltage_crossing(drive, 4.3)
    ds, dv, n_volts = optimum.Settings().dp_grids()[0]
    dp = optimum.solve_dp(drive, optimum.Limits(deadline_s=14.0, voltage_limit_v=4.3), "net", ds, dv, n_volts,
                          float(full.v.max())).trajectory
    assert b["energy_to_finish_j"] < dp.energy_net_j < 1.02 * b["energy_to_finish_j"]
    assert dp.time_s <= 14.0 + 1e-6
    assert b["crossing_time_s"] <= 14.0 + 1e-6 and b["profile"]["energy_j"][-1] == pytest.approx(
        b["energy_to_finish_j"], rel=1e-6)
    short = energy_bound(make_scenario("pid", duration=10.0))
    assert "energy_to_finish_j" not in short and "13.33 s" in short["error"]


@pytest.mark.timeout(180)
def test_compare_has_the_bound_row_and_no_run_beats_it(tmp_path):
    out = tmp_path / "c"
    assert run_cli(["compare", "--out", str(out), "--no-figures"]) == 0
    rows = {r["label"]: r for r in json.loads((out / "compare.json").read_text())["rows"]}
    bound = rows.pop("bound")
    assert bound["energy_to_finish_j"] == pytest.approx(10.45, abs=0.01) and bound["crossing_time_s"] <= 14.0 + 1e-6
    crossed = [r for r in rows.values() if r["crossed"]]
    assert len(crossed) >= 5
    for r in crossed:
        assert r["energy_to_finish_vs_bound"] == pytest.approx(r["energy_to_finish_j"] / bound["energy_to_finish_j"])
        assert r["energy_to_finish_vs_bound"] > 1.0 - 1e-3, r["label"]     # the bound holds to about 0.1 %
    md = (out / "compare.md").read_text()
    assert "| **bound** |" in md and "J to line" in md and "×bound" in md
    assert all(len(line) <= 140 for line in md.splitlines() if line.startswith("|"))


def test_the_overlay_draws_the_distance_panels_and_the_bound(tmp_path):
    recs = {c: run_offline(make_scenario(c, duration=3.0)) for c in ("pid", "open-loop")}
    plot_overlay(recs, tmp_path / "overlay.png", bound=energy_bound(make_scenario("pid")))
    assert (tmp_path / "overlay.png").stat().st_size > 50_000
