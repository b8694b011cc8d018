"""x80hil optimum (tools/optimum.py): the two methods agree, the optimal controls cross in the
fixed-step plant by the deadline for the bound's energy, no controller beats the bound, the DP
meets a closed form, the arcs meet an ODE solver, and bad input is refused with nothing written."""
import json
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from hil.cli import main
from hil.cmd_optimum import SUGGESTED_DEADLINES
from hil.offline import run_offline
from hil.scenario import make_scenario
from plant_emulator.params import load_params, params_from_values
from plant_emulator.terrain import DITCH, Terrain, load_terrain, shipped_names
from tools import optimum as opt

P = load_params()
LIMITS = opt.Limits(14.0, 4.3)
TS = 0.02


def run_cli(*argv):
    return main([str(a) for a in argv])


@pytest.fixture(scope="module")
def ditch():
    drive = opt.Drive(P, DITCH)
    full = opt.full_voltage_crossing(drive, LIMITS.voltage_limit_v)
    colloc = {o: opt.solve_collocation(drive, LIMITS, o, 500, full) for o in opt.OBJECTIVES}
    return drive, full, colloc


def energy_to_finish(rec):
    """Energy of a run record up to its crossing time, from the cumulative p_in at the period
    boundaries, interpolated at the record's own crossing time (independent of tools.optimum)."""
    m = rec.metrics()
    ts = rec.meta["ts"]
    p = rec.motor["p_in"].sum(axis=1)
    cum = np.concatenate([[0.0], np.cumsum(p * ts)])
    cum_drawn = np.concatenate([[0.0], np.cumsum(np.maximum(rec.motor["p_in"], 0).sum(axis=1) * ts)])
    t = np.arange(cum.size) * ts
    return m["crossing_time_s"], float(np.interp(m["crossing_time_s"], t, cum)), float(
        np.interp(m["crossing_time_s"], t, cum_drawn))


def test_full_voltage_is_the_plants_open_loop_crossing(ditch):
    drive, full, _ = ditch
    rec = run_offline(make_scenario("open-loop", open_loop_voltage=4.3))
    assert full.time_s == pytest.approx(rec.metrics()["crossing_time_s"], abs=2e-3)


@pytest.mark.parametrize("objective", opt.OBJECTIVES)
def test_dp_and_collocation_agree_within_1_percent(ditch, objective):
    drive, full, colloc = ditch
    dp = opt.solve_dp(drive, LIMITS, objective, 0.02, 0.002, 45, float(full.v.max()))
    e_dp, e_co = dp.trajectory.energy_j(objective), colloc[objective].trajectory.energy_j(objective)
    assert abs(e_dp - e_co) / e_co < 0.01
    # the DP's path is one the model drives: by the deadline, and its own figure from its arcs
    assert dp.trajectory.time_s <= LIMITS.deadline_s
    assert dp.dual_bound_j <= e_dp + 1e-9
    assert colloc[objective].trajectory.time_s == pytest.approx(LIMITS.deadline_s, abs=1e-6)


@pytest.mark.parametrize("objective", opt.OBJECTIVES)
def test_optimal_controls_cross_in_the_plant_by_the_deadline(ditch, objective):
    drive, full, colloc = ditch
    tr = colloc[objective].trajectory
    sim, _ = opt.confirm(P, DITCH, drive, LIMITS, objective, 500, full, tr, TS)
    assert sim.crossing_time_s <= LIMITS.deadline_s
    energy = sim.energy_net_j if objective == "net" else sim.energy_drawn_j
    # tolerance: 0.5 % (measured 0.1 %): the 20 ms hold of the voltage, the inductance, the mesh
    assert energy == pytest.approx(tr.energy_j(objective), rel=5e-3)
    # and the voltage limit held in every period
    assert np.all(np.abs(sim.volts) <= LIMITS.voltage_limit_v + 1e-6)


def test_bound_is_below_open_loop_and_pid_to_the_finish(ditch):
    _, _, colloc = ditch
    bound_net = colloc["net"].trajectory.energy_net_j
    bound_drawn = colloc["drawn"].trajectory.energy_drawn_j
    for sc in (make_scenario("open-loop", open_loop_voltage=4.3), make_scenario("pid")):
        rec = run_offline(sc)
        t, net, drawn = energy_to_finish(rec)
        assert t <= 14.0
        assert bound_net < net and bound_drawn < drawn
        # tools.optimum's own count to the finish line gives the same figure
        ts = rec.meta["ts"]
        _, net2 = opt.to_finish(rec.shared["s"], rec.meta["final_s_m"], rec.motor["p_in"].sum(axis=1) * ts,
                                DITCH.length_m, ts)
        assert net2 == pytest.approx(net, rel=1e-9)
    # the claim: about 9 % below open loop at 4.3 V to the finish line
    _, net_ol, _ = energy_to_finish(run_offline(make_scenario("open-loop", open_loop_voltage=4.3)))
    assert 0.08 < 1 - bound_net / net_ol < 0.11


def test_dp_on_a_flat_road_meets_the_closed_form():
    """Flat ground, inertia made negligible (mass 1000x smaller, gravity 1000x larger: the same
    road load): the speed settles at once, the energy per metre at constant speed v is
    2 V i / v with i = (road + D w)/Ka, which falls with v, so full voltage is the optimum:
    E = 2 V_lim i L / v_ss, v_ss where Ka i = g V_lim - Ra i ... solved below."""
    values = {**P.values(), "mass": P.mass / 1000, "gravity": P.gravity * 1000, "rotor_inertia": 1e-10}
    p = params_from_values(values, "light")
    flat = Terrain("flat", (2.0,), (0.0,))
    drive = opt.Drive(p, flat)
    vlim, length = 4.3, 2.0
    road = p.load_torque_terms(0.0)[0]
    # steady state: Ka i = road + D w, g V = Ra i + Ka w  ->  w = (g V - Ra road/Ka) / (Ka + Ra D/Ka)
    w = (p.armature_gain * vlim - p.armature_resistance * road / p.motor_constant) / (
        p.motor_constant + p.armature_resistance * p.viscous_damping / p.motor_constant)
    i = (road + p.viscous_damping * w) / p.motor_constant
    v = w * p.meters_per_motor_radian
    closed = 2 * vlim * i * length / v
    full = opt.full_voltage_crossing(drive, vlim)
    limits = opt.Limits(1.5 * length / v, vlim)
    dp = opt.solve_dp(drive, limits, "net", 0.02, 0.002, 45, float(full.v.max()))
    assert dp.trajectory.energy_net_j == pytest.approx(closed, rel=2e-3)
    assert dp.trajectory.time_s == pytest.approx(length / v, rel=2e-3)
    # full voltage throughout (the last arcs may ease off onto the line: the closed form is for the speed)
    assert np.mean(np.isclose(dp.trajectory.volts, vlim)) > 0.95


@pytest.mark.parametrize("j,volts", [(0, 4.3), (1, 1.0), (2, 4.3), (2, 2.0), (1, -2.0)])
def test_constant_voltage_arcs_meet_an_ode_solver(j, volts):
    drive = opt.Drive(P, DITCH)
    v_a, ds = 0.3, 0.05
    arc = opt.constant_voltage_arcs(drive, j, ds, np.array([v_a]), np.array([volts]))

    def rhs(_t, x):   # s, v, net energy, drawn energy
        pw = float(drive.power(x[1], volts))
        return [x[1], float(drive.acceleration(j, x[1], volts)), pw, max(pw, 0.0)]

    def reach(_t, x):
        return x[0] - ds
    reach.terminal = True
    sol = solve_ivp(rhs, (0, 10), [0, v_a, 0, 0], events=reach, rtol=1e-11, atol=1e-13)
    if not sol.t_events[0].size:
        assert not arc.ok[0]
        return
    assert arc.ok[0]
    _, v_end, net, drawn = sol.y_events[0][0]
    assert arc.time[0] == pytest.approx(sol.t_events[0][0], rel=1e-7)
    assert arc.v_end[0] == pytest.approx(v_end, rel=1e-6, abs=1e-9)
    assert arc.net[0] == pytest.approx(net, rel=1e-6, abs=1e-9)
    assert arc.drawn[0] == pytest.approx(drawn, rel=1e-6, abs=1e-9)


def test_cli_writes_the_bound_and_the_figure(tmp_path):
    out = tmp_path / "opt"
    assert run_cli("optimum", "--dp-levels", 2, "--intervals", 400, "--out", out) == 0
    doc = json.loads((out / "optimum.json").read_text())
    assert (out / "figure.png").stat().st_size > 10_000
    assert doc["params"]["sha256"] == P.sha256 and doc["terrain"] == DITCH.to_dict()
    for name in opt.OBJECTIVES:
        o = doc["objectives"][name]
        assert abs(o["dp_finest_over_bound"]) < 0.01
        assert o["plant_check"]["crossing_time_s"] <= 14.0
        assert 0 < o["saving_vs_full_voltage"] < 0.2
        grids = [g["energy_j"] for g in o["dp"]["grids"]]
        assert grids[1] < grids[0]            # refining the grid lowers the DP's figure
    assert doc["net_energy_j"] == doc["objectives"]["net"]["bound_j"]


def test_shipped_terrains_are_climbable_by_their_deadlines():
    assert set(shipped_names()) >= {"ditch", "ditch-steep", "hill", "slopes"}
    for name in shipped_names():
        terrain = load_terrain(name)
        deadline = SUGGESTED_DEADLINES[name]
        full = opt.full_voltage_crossing(opt.Drive(P, terrain), 4.3)
        rec = run_offline(make_scenario("open-loop", terrain=name, open_loop_voltage=4.3, duration=deadline))
        m = rec.metrics()
        assert m["crossed"] and m["crossing_time_s"] == pytest.approx(full.time_s, abs=5e-3)
        assert full.time_s < 0.96 * deadline         # the deadline leaves slack


def test_a_shipped_terrain_bound_crosses_in_the_plant(tmp_path):
    out = tmp_path / "hill"
    assert run_cli("optimum", "--terrain", "hill", "--deadline", 16, "--dp-levels", 1, "--intervals", 1000,
                   "--no-figures", "--out", out) == 0
    doc = json.loads((out / "optimum.json").read_text())
    assert doc["objectives"]["net"]["plant_check"]["crossing_time_s"] <= 16.0
    assert doc["net_energy_j"] < doc["full_voltage"]["energy_net_j"]


def test_bad_input_exits_2_and_writes_nothing(tmp_path, capsys):
    steep = tmp_path / "wall.json"
    steep.write_text(json.dumps({"segments": [{"length_m": 1.0, "slope_deg": 0.0},
                                              {"length_m": 0.5, "slope_deg": 35.0}]}))
    cases = [
        (["--deadline", 12], "13.33 s"),                    # faster than full voltage all the way
        (["--terrain", steep], "stalls"),
        (["--terrain", steep], "segment 1"),
        (["--voltage-limit", 0], "--voltage-limit"),
        (["--voltage-limit", 13], "--voltage-limit"),
        (["--deadline", -1], "--deadline"),
        (["--deadline", "nan"], "--deadline"),
        (["--dp-levels", 0], "--dp-levels"),
        (["--terrain", "moon"], "moon"),
        (["--set", "mass=-1"], "mass"),
    ]
    for i, (argv, words) in enumerate(cases):
        out = tmp_path / f"out{i}"
        assert run_cli("optimum", *argv, "--out", out) == 2
        err = capsys.readouterr().err
        assert words in err and err.count("\n") == 1, err
        assert not out.exists()
    with pytest.raises(SystemExit) as exc:        # argparse: not a number
        run_cli("optimum", "--deadline", "soon", "--out", tmp_path / "x")
    assert exc.value.code == 2 and not (tmp_path / "x").exists()


def test_the_wall_stall_is_located():
    wall = Terrain("wall", (1.0, 0.5), (0.0, 35.0))
    with pytest.raises(opt.InputError) as exc:
        opt.full_voltage_crossing(opt.Drive(P, wall), 4.3)
    s = float(str(exc.value).split("s = ")[1].split(" m")[0])
    assert 1.0 <= s < 1.5 and not math.isnan(s)
