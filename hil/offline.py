"""Offline run: plant model and firmware core in one process, in lockstep, no bus.

Each period: the sensors read the plant, the firmware core computes the commands, the plant
advances one period with them. A bus run does the same with CAN frames in between.
"""
from __future__ import annotations

import math
import time

from firmware.core import MODE_VOLTAGE, FirmwareCore
from firmware.fixedpoint import from_q
from plant_emulator.driver import VoltageDriver
from plant_emulator.model import OMEGA, S, Plant
from plant_emulator.sensors import Sensors

from .record import RunRecord
from .scenario import Scenario


def make_driver(mode: int, plant: Plant):
    if mode == MODE_VOLTAGE:
        return VoltageDriver(plant)
    raise ValueError(f"no motor driver for firmware mode {mode}")


def run_meta(sc: Scenario) -> dict:
    return {
        "controller": sc.controller,
        "terrain": sc.terrain.to_dict(),
        "terrain_length_m": sc.terrain.length_m,
        "params": {"file": sc.params.source, "sha256": sc.params.sha256},
        "seed": sc.seed,
        "ts": sc.ts,
        "duration_s": sc.n_steps * sc.ts,
        "speed_ref_mps": sc.speed_ref,
        "voltage_limit_v": sc.voltage_limit,
    }


def record_sample(rec: RunRecord, k: int, plant: Plant) -> None:
    """Fill row k from the plant after it advanced through period k."""
    x, model, p = plant.x, plant.model, plant.params
    # sampled quantities were stored before the step; here the period means
    for mtr in (0, 1):
        va, ia = plant.applied[mtr], plant.mean_current[mtr]
        rec.motor["v_a"][k, mtr] = va
        rec.motor["i_a"][k, mtr] = ia
        rec.motor["p_in"][k, mtr] = va * ia
        rec.motor["t_em"][k, mtr] = p.motor_constant * ia
        rec.saturated[k, mtr] = abs(va) >= rec.meta["voltage_limit_v"] - 1e-9


def record_state(rec: RunRecord, k: int, plant: Plant) -> None:
    """Sampled quantities at the start of period k."""
    x, model, p = plant.x, plant.model, plant.params
    domega, t_mech = model.load_terms(x, 0.0, 0.0)   # voltages do not enter domega/dt directly
    v = plant.speed
    rec.shared["t"][k] = plant.t
    rec.shared["s"][k] = x[S]
    rec.shared["v"][k] = v
    rec.shared["alpha_deg"][k] = plant.terrain.slope_deg(x[S])
    rec.shared["xi"][k] = domega * model.m_per_rad / p.gravity
    for mtr in (0, 1):
        rec.motor["omega"][k, mtr] = x[OMEGA]
        rec.motor["e_a"][k, mtr] = p.motor_constant * x[OMEGA]
        rec.motor["t_mech"][k, mtr] = t_mech
        rec.motor["p_out"][k, mtr] = t_mech * x[OMEGA]


def run_offline(sc: Scenario, progress=None) -> RunRecord:
    plant = Plant(sc.params, sc.terrain, sc.ts)
    sensors = Sensors(sc.params, sc.seed)
    fw = FirmwareCore(sc.firmware_config(), sc.controller)
    driver = make_driver(fw.mode, plant)
    rec = RunRecord(sc.n_steps, run_meta(sc))
    clock = time.perf_counter_ns
    for k in range(sc.n_steps):
        record_state(rec, k, plant)
        counts, adc = sensors.read(plant.x[S], plant.mean_current)
        t0 = clock()
        cmd = fw.step(counts, adc)
        rec.step_time_ns[k] = clock() - t0
        driver.step(from_q(cmd[0]), from_q(cmd[1]))
        record_sample(rec, k, plant)
        if progress is not None:
            progress(k + 1, sc.n_steps)
    rec.meta["final_s_m"] = plant.x[S]
    return rec
