"""Firmware DMC controllers: C header and C step bit for bit against the Python step on a recorded
input sequence, the constraints, offset-free tracking, and offline runs on the ditch."""
from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from firmware.config import MODE_CURRENT, MODE_VOLTAGE
from firmware.controllers import FIRMWARE_CONTROLLERS
from firmware.dmc import DmcCurrent, DmcVoltage, floor_q
from hil.flash import firmware_config
from hil.offline import run_offline
from hil.scenario import make_scenario
from plant_emulator import driver
from plant_emulator.driver import make_driver
from plant_emulator.model import Plant
from tools import gains

C_DIR = Path(__file__).parent / "c"
GCC = shutil.which("gcc")


def test_modes_agree_with_core():
    assert (DmcVoltage.mode, DmcCurrent.mode) == (MODE_VOLTAGE, MODE_CURRENT)
    assert (driver.VOLTAGE_MODE, driver.CURRENT_MODE) == (MODE_VOLTAGE, MODE_CURRENT)
    assert FIRMWARE_CONTROLLERS["dmc-voltage"] is DmcVoltage and FIRMWARE_CONTROLLERS["dmc-current"] is DmcCurrent


class Recorder:
    """Wraps a controller in an offline run and records motor 0's inputs and outputs."""

    def __init__(self, inner):
        self.inner, self.mode, self.rows = inner, inner.mode, []

    def update(self, motor, speed_q, current_q, distance_counts, periods=1):
        u = self.inner.update(motor, speed_q, current_q, distance_counts, periods)
        if motor == 0:
            self.rows.append((speed_q, current_q, distance_counts, u))
        return u


def recorded_run(controller: str, **options):
    """An offline run with the controller wrapped in a Recorder."""
    sc = make_scenario(controller, **options)
    recorders = []

    def wrap(inner):
        recorders.append(Recorder(inner))
        return recorders[-1]
    record = run_offline(sc, wrap_controller=wrap)
    return sc, firmware_config(sc), recorders[0].rows, record


@pytest.mark.skipif(GCC is None, reason="gcc not installed")
@pytest.mark.parametrize("controller,options", [
    ("dmc-voltage", {}), ("dmc-current", {}),
    ("dmc-current", {"speed_ref": 0.6, "controller_options": {"w_omega": 0.01, "bias_filter": 1.0}}),
])
def test_c_step_matches_python_bit_for_bit(tmp_path, controller, options):
    sc, cfg, rows, _ = recorded_run(controller, **options)
    doc = cfg.gain_table
    gains.write_table(doc, tmp_path / "t.json", tmp_path / "t.h")
    exe = tmp_path / "dmc_step"
    subprocess.run([GCC, "-std=c99", "-Wall", "-Wextra", "-Werror", "-O2",
                    f'-DDMC_HEADER="{tmp_path / "t.h"}"', str(C_DIR / "dmc_step.c"), "-o", str(exe)],
                   check=True, capture_output=True, text=True)
    fresh = FIRMWARE_CONTROLLERS[controller](cfg)     # the Python step, replayed from a clean state
    lines = [str(len(fresh.taus)), " ".join(map(str, fresh.taus)), " ".join(map(str, fresh.ends)),
             f"{fresh.ref[0]} {fresh.ref[1]} {fresh.vlim_q} {fresh.inv_step_q}", str(len(rows))]
    lines += [f"{s} {c} {d}" for s, c, d, _ in rows]
    out = subprocess.run([str(exe)], input="\n".join(lines) + "\n", capture_output=True, text=True, check=True)
    c_cmds = [int(v) for v in out.stdout.split()]
    py_cmds = [fresh.update(0, s, c, d) for s, c, d, _ in rows]
    assert py_cmds == [u for *_, u in rows]        # the replay is the run's own sequence
    assert len(c_cmds) == len(rows) == sc.n_steps
    assert c_cmds == py_cmds
    assert len(set(py_cmds)) > 50                  # a sequence that exercises the law, not a constant


def test_voltage_limit_and_omega_positive_are_enforced():
    sc = make_scenario("dmc-voltage", speed_ref=0.35)
    cfg = firmware_config(sc)
    ctl = DmcVoltage(cfg)
    lim = floor_q(sc.voltage_limit)
    # From rest with the robot far below the setpoint: the law asks for more than the limit.
    u = ctl.update(0, 0, 0, 0)
    assert u == lim
    # A reference below zero (never set by the config, forced here) makes the unconstrained law
    # drive omega negative; the bound keeps the next predicted speed >= 0 instead.
    for model_cls, name in ((DmcVoltage, "dmc-voltage"), (DmcCurrent, "dmc-current")):
        c = firmware_config(make_scenario(name, speed_ref=0.35))
        ctl = model_cls(c)
        t = ctl.table
        ctl.ref[t.w] = -200 * 65536
        ctl.x[0][t.w] = 20 * 65536
        speed_q = (20 * 65536) // 50          # measured = model: no bias
        u = ctl.update(0, speed_q, 0, 0)
        lo, hi = ctl._bounds(ctl.x[0], ctl.bias[0])
        assert lo < u <= hi or name == "dmc-voltage" and -lim < u   # not the MV range that held it
        omega_next = ctl.x[0][t.w] + ctl.bias[0][t.w]
        assert -65536 // 100 < omega_next < 65536   # 0 <= omega_next < 1 rad/s, to 0.01 rad/s


def test_offset_free_under_unmeasured_voltage_drop():
    """Closed loop on the table's own discrete model with an extra unmeasured 0.3 V drop (like
    V_brush) and a 10 % heavier load than previewed: with the output correction the speed settles
    where it does without them, up to the small trade-off the u weight itself makes (eq 6
    penalises u, so compensating needs u that costs); without the correction it settles ~15 rad/s
    lower."""
    sc = make_scenario("dmc-voltage", speed_ref=0.2)
    cfg = firmware_config(sc)
    f = cfg.gain_table["float"]
    a, b, e = (np.array(f[k]) for k in ("a", "b", "e"))
    gear = cfg.gain_table["gear_ratio"]
    level_tau = cfg.terrain_torque[0]

    def settle(v_drop, load_factor, correct=True):
        ctl = DmcVoltage(cfg)
        if not correct:
            ctl.table.bias_q = 0          # the output-bias filter switched off
        x = np.zeros(2)
        for _ in range(600):
            speed_q = int(round(x[0] / gear * 65536))
            cur_q = int(round(abs(x[1]) * 65536))
            u = ctl.update(0, speed_q, cur_q, 10)
            v = u / 65536 - v_drop
            x = a @ x + b * v + e * level_tau * load_factor
        return x[0]

    nominal, disturbed = settle(0.0, 1.0), settle(0.3, 1.1)
    uncorrected = settle(0.3, 1.1, correct=False)
    assert nominal > 100                                  # it does drive (0.2 m/s = 117 rad/s)
    assert nominal - uncorrected > 5                      # the disturbance matters without correction
    assert abs(disturbed - nominal) < 0.02 * (nominal - uncorrected)
    assert abs(disturbed - nominal) < 0.2                 # rad/s, of 116


@pytest.mark.parametrize("controller", ["dmc-voltage", "dmc-current"])
def test_paper_settings_on_the_ditch_stay_within_4_3_volts(controller):
    rec = run_offline(make_scenario(controller))
    m = rec.metrics()
    assert m["max_abs_v_a"] <= 4.3
    assert m["distance_m"] > 3.0                          # down the ramp and onto the uphill


@pytest.mark.parametrize("controller", ["dmc-voltage", "dmc-current"])
def test_momentum_tuning_crosses_within_4_3_volts(controller):
    rec = run_offline(make_scenario(controller, speed_ref=0.85))
    m = rec.metrics()
    assert m["crossed"] and m["crossing_time_s"] < 14.0
    assert m["max_abs_v_a"] <= 4.3


def test_current_driver_tracks_within_its_voltage_limit():
    """The inner PI loop (1 kHz sub-steps) follows a current step in a few ms, never applies more
    than its limit, and the recorded effective voltage carries the period's energy exactly."""
    sc = make_scenario("dmc-current")
    plant = Plant(sc.params, sc.terrain, sc.ts)
    drv = make_driver(MODE_CURRENT, plant, 4.3)
    assert plant.h_fine <= 1e-3
    for k in range(40):
        sp = 0.3 if k < 20 else -0.2
        e0 = plant.energy_j
        drv.step(sp, sp)
        assert abs(plant.applied[0]) <= 4.3
        if k not in (0, 20):   # one current sign over the period: energy = V_eff * I_mean * Ts
            assert plant.applied[0] * plant.mean_current[0] * 2 * sc.ts == pytest.approx(plant.energy_j - e0, rel=1e-9)
            assert plant.mean_current[0] == pytest.approx(sp, rel=0.03)
    # A current the 4.3 V cannot drive: the loop saturates at the limit instead.
    drv.step(5.0, 5.0)
    assert plant.applied[0] == pytest.approx(4.3, abs=1e-9)
    assert plant.mean_current[0] < 1.0
