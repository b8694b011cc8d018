"""The eco controller (firmware/eco.py) and its table (tools/eco_table.py): the issue's energy and
deadline targets offline on every shipped terrain and with a physical gearbox, a lockstep HIL run
equal to the offline one, the C step bit for bit, the fixed-point table against its float source,
its size, and the refusals (a deadline no policy meets, an unclimbable terrain, a tampered table).

The bounds are computed here by the collocation alone (tools/optimum.solve_collocation at its
default mesh, about 0.4 s each), at the run's own deadline: `x80hil optimum` checks that figure
against dynamic programming and in the plant (tests/test_optimum.py); the DP is left out to keep
this file fast."""
from __future__ import annotations

import copy
import json
import shutil
import subprocess
from pathlib import Path

import can
import numpy as np
import pytest

from firmware.eco import Eco
from firmware.fixedpoint import floor_q
from firmware.image import ImageError, check_eco_table, document_sha256, load_image_files
from hil import cli
from hil.bus import wire
from hil.errors import InputError
from hil.flash import firmware_config, scenario_image
from hil.offline import run_offline
from hil.runner import HilOptions, run_hil
from hil.scenario import make_scenario
from plant_emulator.params import load_params
from plant_emulator.terrain import load_terrain
from tools import eco_table
from tools.optimum import DEFAULT_INTERVALS, Drive, Limits, full_voltage_crossing, solve_collocation, to_finish

C_DIR = Path(__file__).parent / "c"
GCC = shutil.which("gcc")


def bound(sc, deadline: float) -> float:
    drive = Drive(sc.params, sc.terrain)
    full = full_voltage_crossing(drive, sc.voltage_limit)
    return solve_collocation(drive, Limits(deadline, sc.voltage_limit), "net", DEFAULT_INTERVALS,
                             full).trajectory.energy_net_j


def to_line(rec, sc) -> tuple[float | None, float]:
    """(crossing time, net energy of both motors up to the finish line) of a run record."""
    per_period = rec.motor["p_in"].sum(axis=1) * sc.ts
    return to_finish(rec.shared["s"], rec.meta["final_s_m"], per_period, sc.terrain.length_m, sc.ts)


@pytest.fixture(scope="module")
def ditch():
    sc = make_scenario("eco")
    rec = run_offline(sc)
    return sc, rec


def test_ditch_within_3_percent_of_the_bound_and_8_percent_below_full_voltage(ditch):
    sc, rec = ditch
    crossing, energy = to_line(rec, sc)
    assert rec.meta["faults"] == []
    assert crossing is not None and crossing <= 14.0
    assert energy <= 1.03 * bound(sc, 14.0)
    ol = make_scenario("open-loop", open_loop_voltage=4.3)
    ol_crossing, ol_energy = to_line(run_offline(ol), ol)
    assert ol_crossing is not None and ol_crossing < crossing       # full voltage is faster ...
    assert energy <= 0.92 * ol_energy                               # ... and dearer
    assert rec.metrics()["max_abs_v_a"] <= 4.3
    # past the line it coasts: nothing more drawn from the battery over the rest of the window
    after = rec.shared["s"] >= sc.terrain.length_m
    assert after.any() and np.all(rec.motor["v_a"][after] == 0.0)


def test_physical_gearbox_crosses_by_14_s_within_3_percent_of_its_bound():
    sc = make_scenario("eco", overrides={"overrun_efficiency": 0.8})
    rec = run_offline(sc)
    crossing, energy = to_line(rec, sc)
    assert crossing is not None and crossing <= 14.0
    assert energy <= 1.03 * bound(sc, 14.0)


@pytest.mark.parametrize("terrain,deadline", [("ditch-steep", 20.0), ("hill", 16.0), ("slopes", 13.0)])
def test_other_terrains_by_their_deadline_within_5_percent(terrain, deadline):
    sc = make_scenario("eco", terrain=terrain, duration=deadline)
    rec = run_offline(sc)
    crossing, energy = to_line(rec, sc)
    assert rec.meta["faults"] == []
    assert crossing is not None and crossing <= deadline
    assert energy <= 1.05 * bound(sc, deadline)


def test_deadline_option_wins_over_the_duration():
    """--deadline 13.6 on a 14 s run: the table aims for 13.6 s, the robot arrives by then, and
    a tighter deadline costs more energy than the run's own."""
    sc = make_scenario("eco", duration=14.0, deadline=13.6)
    assert sc.arrival_deadline == 13.6 and make_scenario("eco").arrival_deadline == 14.0
    assert firmware_config(sc).eco_table["deadline_s"] == 13.6
    crossing, energy = to_line(run_offline(sc), sc)
    assert crossing is not None and crossing <= 13.6
    assert energy > to_line(run_offline(make_scenario("eco")), make_scenario("eco"))[1]
    with pytest.raises(InputError, match="deadline must be a positive"):
        make_scenario("eco", deadline=-1.0)


def _loop_commands(log_path) -> dict[int, list[int]]:
    cmd: dict[int, list[int]] = {}
    with can.LogReader(str(log_path)) as reader:
        for msg in reader:
            name, sig = wire.decode(msg)
            if name in wire.MOTOR_CMD:
                cmd.setdefault(sig["StepIndex"], [0, 0])[wire.MOTOR_CMD.index(name)] = sig["Setpoint"]
    return cmd


@pytest.mark.hil
@pytest.mark.timeout(120)
def test_lockstep_hil_run_is_the_offline_run(ditch, bus_server, tmp_path):
    """Every command the firmware process sent over the bus is the offline run's, bit for bit
    (voltage mode: Q16 values, exact in the record), and so the crossing and the energy."""
    sc, off = ditch
    res = run_hil(sc, HilOptions(bus=bus_server.config), workdir=tmp_path)
    cmd = _loop_commands(res.log_path)
    assert len(cmd) == sc.n_steps
    for k in range(sc.n_steps):
        assert cmd[k] == [off.motor["v_a"][k, 0], off.motor["v_a"][k, 1]], k
    h, o = to_line(res.record, sc), to_line(off, sc)
    assert h[0] == pytest.approx(o[0], abs=1e-5) and h[1] == pytest.approx(o[1], rel=1e-6)
    assert h[0] is not None and h[0] <= 14.0
    assert res.hil["late_command_periods"] == 0 and res.hil["lost_total"] == 0


# -- the table -----------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def table():
    return firmware_config(make_scenario("eco")).eco_table


def test_fixed_point_table_is_its_float_source_rounded(table):
    f, fl = table["fixed"], table["float"]
    vlim_q = floor_q(table["voltage_limit_v"])
    volts = np.array(fl["volts"]) * 65536
    assert np.all(np.abs(np.array(f["volts"]) - np.clip(volts, -vlim_q, vlim_q)) <= 0.5)
    assert np.all(np.abs(np.array(f["t"]) - np.array(fl["t_s"]) / table["ts"] * 2 ** f["t_frac"]) <= 0.5)
    assert np.all(np.abs(np.array(f["gain"]) - np.array(fl["gain"]) * 65536) <= 0.5)
    # the nodes: every 2^node_shift counts, one past the finish line, which is the terrain's end
    spacing = 2 ** f["node_shift"] / load_params().counts_per_meter
    np.testing.assert_allclose(np.diff(fl["s_m"]), spacing, rtol=1e-12)
    assert fl["s_m"][-2] < table["terrain_length_m"] <= fl["s_m"][-1]
    assert f["finish_counts"] == round(table["terrain_length_m"] * load_params().counts_per_meter)
    # the time table is the optimum's arrival: at the finish line its aim, the deadline less the
    # margin (to the linear interpolation between the last two nodes, 35 ms apart at 8 cm/s)
    assert np.interp(table["terrain_length_m"], fl["s_m"], fl["t_s"]) == pytest.approx(table["aim_s"], abs=1e-3)
    assert table["aim_s"] == pytest.approx(14.0 - eco_table.DEADLINE_MARGIN_S)


def test_table_size_within_64_kib(table):
    n = len(table["fixed"]["volts"])
    assert table["table_bytes"] == 3 * 4 * n <= 64 * 1024
    # the longest shipped path too, and a long terrain file gets coarser nodes, not a bigger table
    steep = firmware_config(make_scenario("eco", terrain="ditch-steep", duration=20.0)).eco_table
    assert steep["table_bytes"] <= 64 * 1024
    assert eco_table.node_shift(30 * 1407) > eco_table.MIN_NODE_SHIFT
    assert (30 * 1407 >> eco_table.node_shift(30 * 1407)) + 2 <= eco_table.ECO_MAX_NODES


def test_step_against_a_float_reference(table):
    """The integer step against the same law in floats (the document's float arrays, linear
    interpolation in distance), on distances and periods across the path: within the
    quantisation of the table and the rounding of each shift."""
    cfg = firmware_config(make_scenario("eco"))
    fl = table["float"]
    counts_per_m = load_params().counts_per_meter
    rng = np.random.default_rng(1)
    finish = table["fixed"]["finish_counts"]
    worst = 0.0
    for _ in range(300):
        d = int(rng.integers(0, finish))
        t_star = np.interp(d / counts_per_m, fl["s_m"], fl["t_s"])
        k = max(0, int(round(t_star / table["ts"] + rng.normal(0, 8))))
        ctl = Eco(cfg)
        ctl.k[0] = k
        u = ctl.update(0, 0, 0, d) / 65536
        s = d / counts_per_m
        v = np.interp(s, fl["s_m"], fl["volts"])
        g = np.interp(s, fl["s_m"], fl["gain"])
        ref = min(max(v + g * (k - t_star / table["ts"]), min(v, 0.0)), table["voltage_limit_v"])
        worst = max(worst, abs(u - ref))
    assert worst < 2e-3                                      # V
    ctl = Eco(cfg)
    assert ctl.update(0, 0, 0, finish) == 0 and ctl.update(1, 0, 0, finish + 500) == 0
    ctl.k[0] = 10 ** 6                                       # hopelessly late: the limit, never more
    assert ctl.update(0, 0, 0, finish // 2) == floor_q(4.3)


@pytest.mark.skipif(GCC is None, reason="gcc not installed")
def test_c_step_matches_python_bit_for_bit(ditch, tmp_path):
    sc, _ = ditch
    cfg = firmware_config(sc)
    distances = []

    class Recorder(Eco):
        def update(self, motor, speed_q, current_q, distance_counts, periods=1):
            if motor == 0:
                distances.append(distance_counts)
            return super().update(motor, speed_q, current_q, distance_counts, periods)

    run_offline(make_scenario("eco", duration=15.0, deadline=14.0), wrap_controller=lambda inner: Recorder(cfg))
    # a late robot and one that rolls back before the start, too
    distances += [cfg.eco_table["fixed"]["finish_counts"] - 3] * 50 + [-20, 0, 5]
    eco_table.write_table(cfg.eco_table, tmp_path / "t.json", tmp_path / "t.h")
    exe = tmp_path / "eco_step"
    subprocess.run([GCC, "-std=c99", "-Wall", "-Wextra", "-Werror", "-O2", f'-DECO_HEADER="{tmp_path / "t.h"}"',
                    str(C_DIR / "eco_step.c"), "-o", str(exe)], check=True, capture_output=True, text=True)
    out = subprocess.run([str(exe)], input="\n".join(map(str, [len(distances), *distances])) + "\n",
                         capture_output=True, text=True, check=True)
    fresh = Eco(cfg)
    py = [fresh.update(0, 0, 0, d) for d in distances]
    assert [int(v) for v in out.stdout.split()] == py
    assert len(set(py)) > 100                      # a sequence that exercises the law


# -- the command and the refusals ----------------------------------------------------------------

def test_eco_table_command_writes_json_and_header(tmp_path, capsys):
    assert cli.main(["eco-table", "--terrain", "hill", "--deadline", "16", "--out", str(tmp_path / "hill")]) == 0
    doc = eco_table.load_table(tmp_path / "hill.json", load_params())
    assert doc["terrain"]["name"] == "hill" and doc["deadline_s"] == 16.0
    header = (tmp_path / "hill.h").read_text()
    assert f"#define ECO_NODES {len(doc['fixed']['volts'])}" in header
    assert json.loads(capsys.readouterr().out)["table_bytes"] == doc["table_bytes"]


def test_a_deadline_no_policy_meets_is_refused(capsys):
    with pytest.raises(InputError, match=r"no policy within 4.3 V crosses 'ditch' by the deadline 13 s.*13\.33 s"):
        firmware_config(make_scenario("eco", deadline=13.0))
    assert cli.main(["sim", "--controller", "eco", "--deadline", "13", "--out", "/nonexistent/x"]) == 2
    assert "no policy within 4.3 V" in capsys.readouterr().err


def test_an_unclimbable_terrain_is_refused(tmp_path):
    wall = tmp_path / "wall.json"
    wall.write_text(json.dumps({"name": "wall", "segments": [{"length_m": 0.5, "slope_deg": 0.0},
                                                             {"length_m": 1.0, "slope_deg": 30.0}]}))
    with pytest.raises(InputError, match="'wall' cannot be climbed at the voltage limit 4.3 V"):
        eco_table.make_table(load_params(), load_terrain(str(wall)), 30.0)


def test_a_tampered_table_is_refused(table):
    params_sha = load_params().sha256
    assert check_eco_table(copy.deepcopy(table), params_sha) == table
    altered = copy.deepcopy(table)
    altered["fixed"]["volts"][100] += 1
    with pytest.raises(ImageError, match="content hash mismatch"):
        check_eco_table(altered, params_sha)
    # altered with its hash recomputed: the ranges catch what the firmware's analysis excludes
    for key, index, value, what in (("volts", 5, floor_q(4.3) + 1, "volts"), ("t", 200, 0, "t"),
                                    ("gain", 3, -1, "gain")):
        forged = copy.deepcopy(table)
        forged["fixed"][key][index] = value
        forged["sha256"] = document_sha256(forged)
        with pytest.raises(ImageError, match=rf"fixed-point {what}\[{index}\]"):
            check_eco_table(forged, params_sha)
    short = copy.deepcopy(table)
    short["fixed"]["gain"].pop()
    short["sha256"] = document_sha256(short)
    with pytest.raises(ImageError, match="one length"):
        check_eco_table(short, params_sha)
    with pytest.raises(ImageError, match="made for parameters"):
        check_eco_table(table, "0" * 64)
    # in an image: eco.json altered after flashing is refused by the manifest's hash
    files = dict(scenario_image(make_scenario("eco")))
    files["eco.json"] = files["eco.json"].replace(b'"node_shift": 2', b'"node_shift": 3')
    with pytest.raises(ImageError, match="eco.json: sha256"):
        load_image_files(files)


def test_lost_feedback_does_not_set_the_clock_behind():
    """Every 10th feedback lost: the core tells the controller how many periods a step spans, and
    eco's clock counts them, so it still arrives by the deadline. The counterfactual, an eco
    that counts calls (the periods withheld from it), looks early by a tenth of the run, eases
    off and arrives late, or not at all."""
    class CountsCalls:
        def __init__(self, inner):
            self.inner, self.mode = inner, inner.mode

        def update(self, motor, speed_q, current_q, distance_counts, periods=1):
            return self.inner.update(motor, speed_q, current_q, distance_counts)

    def lossy(wrap):
        state = {"cmd": (0, 0), "missed": 0}

        def step(k, core, plant, counts, adc):
            if k % 10 == 9:
                state["missed"] += 1
            else:
                state["cmd"] = core.step(counts, adc, periods=state["missed"] + 1)
                state["missed"] = 0
            return state["cmd"]
        rec = run_offline(make_scenario("eco", duration=15.0, deadline=14.0), step=step, wrap_controller=wrap)
        return rec.metrics()
    m, naive = lossy(None), lossy(CountsCalls)
    assert m["crossed"] and m["crossing_time_s"] <= 14.0
    assert not naive["crossed"] or naive["crossing_time_s"] > 14.5      # 4.22 m of 4.3 at 15 s
