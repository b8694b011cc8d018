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


def record_row(rec: RunRecord, k: int, smp: Sample, plant: Plant) -> None:
    """Row k: the sample taken at the start of period k and the plant's means over it."""
    fill_row(rec, k, smp, plant.applied, plant.mean_current, plant.params.motor_constant)


def fill_row(rec: RunRecord, k: int, smp: Sample, applied, mean_current, ka: float) -> None:
    """Row k from a sample and the applied voltages and mean currents over period k (a bus run
    calls this with the values of the plant's truth frames)."""
    sh, mo = rec.shared, rec.motor
    sh["t"][k], sh["s"][k], sh["v"][k] = smp.t, smp.s, smp.v
    sh["alpha_deg"][k], sh["xi"][k] = smp.alpha_deg, smp.xi
    # At the limit within two Q16 steps: the firmware rounds its limits down (fixedpoint.floor_q).
    limit = rec.meta["voltage_limit_v"] - 2.0 ** -15
    for m in (0, 1):
        va, ia = applied[m], mean_current[m]
        mo["omega"][k, m] = smp.omega
        mo["e_a"][k, m] = ka * smp.omega
        mo["t_mech"][k, m] = smp.t_mech
        mo["p_out"][k, m] = smp.t_mech * smp.omega
        mo["v_a"][k, m] = va
        mo["i_a"][k, m] = ia
        mo["p_in"][k, m] = va * ia
        mo["t_em"][k, m] = ka * ia
        rec.saturated[k, m] = abs(va) >= limit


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
        record_row(rec, k, smp, plant)
        if progress is not None:
            progress(k + 1, sc.n_steps)
    rec.meta["final_s_m"] = plant.x[S]
    return rec
