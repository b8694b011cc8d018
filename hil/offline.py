"""Offline run: plant model and firmware core in one process, in lockstep, no bus.

Each period: the sensors read the plant, the firmware core computes the commands, the plant
advances one period with them. A bus run does the same with CAN frames in between.
"""
from __future__ import annotations

import time

from firmware.core import FirmwareCore
from firmware.fixedpoint import from_q
from plant_emulator.driver import make_driver
from plant_emulator.model import S, Plant
from plant_emulator.observe import Sample, sample
from plant_emulator.sensors import Sensors

from .record import RunRecord
from .scenario import Scenario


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


def fill_row(rec: RunRecord, k: int, smp: Sample, applied, mean_current) -> None:
    """Row k from the sample at the start of period k and the applied voltages and mean currents
    over it (a bus run calls this with the values of the plant's truth frames); after the last
    row, `rec.derive` completes the record."""
    sh = rec.shared
    sh["t"][k], sh["s"][k], sh["v"][k] = smp.t, smp.s, smp.v
    sh["alpha_deg"][k], sh["xi"][k] = smp.alpha_deg, smp.xi
    rec.omega[k], rec.t_mech[k] = smp.omega, smp.t_mech
    rec.motor["v_a"][k] = applied
    rec.motor["i_a"][k] = mean_current


def run_offline(sc: Scenario, progress=None) -> RunRecord:
    plant = Plant(sc.params, sc.terrain, sc.ts)
    sensors = Sensors(sc.params, sc.seed)
    fw = FirmwareCore(sc.firmware_config(), sc.controller)
    driver = make_driver(fw.mode, plant, sc.voltage_limit)
    rec = RunRecord(sc.n_steps, run_meta(sc))
    clock = time.perf_counter_ns
    for k in range(sc.n_steps):
        smp = sample(plant)
        counts, adc = sensors.read(plant.x[S], plant.mean_current)
        t0 = clock()
        cmd = fw.step(counts, adc)
        rec.step_time_ns[k] = clock() - t0
        driver.step(from_q(cmd[0]), from_q(cmd[1]))
        fill_row(rec, k, smp, plant.applied, plant.mean_current)
        if progress is not None:
            progress(k + 1, sc.n_steps)
    rec.meta["final_s_m"] = plant.x[S]
    rec.derive(sc.params.motor_constant)
    return rec
