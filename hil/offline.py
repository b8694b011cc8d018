"""Offline run: plant model and firmware core in one process, in lockstep, no bus.

Each period: the sensors read the plant, the firmware core computes the commands, the plant
advances one period with them. The firmware is built from the scenario's image, loaded from the
same bytes a HIL run flashes (hil/flash.py). A bus run does the same with CAN frames in between.

Hooks for tests and studies: `wrap_controller` wraps the controller the image names (to record
what it sees), `step` replaces the call `core.step(counts, adc)` of period k (to lose feedback,
or to read the core's state).
"""
from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from firmware.config import Controller
from firmware.core import FirmwareCore
from firmware.fixedpoint import from_q
from firmware.image import load_image_files
from firmware.supervisor import FAULT_SIGNALS
from plant_emulator.driver import make_driver
from plant_emulator.model import Plant
from plant_emulator.observe import Sample, sample
from plant_emulator.sensors import Sensors

from .controllers import CONTROLLERS
from .flash import scenario_image
from .record import RunRecord
from .scenario import Scenario

StepHook = Callable[[int, FirmwareCore, Plant, tuple[int, int], tuple[int, int]], tuple[int, int]]
Progress = Callable[[int, int], None]


def run_meta(sc: Scenario) -> dict[str, Any]:
    return {
        "label": sc.label,
        "controller": sc.controller,
        "terrain": sc.terrain.to_dict(),
        "terrain_length_m": sc.terrain.length_m,
        "params": {"file": sc.params.source, "sha256": sc.params.sha256},
        "seed": sc.seed,
        "ts": sc.ts,
        "duration_s": sc.n_steps * sc.ts,
        "speed_ref_mps": sc.speed_ref,
        "voltage_limit_v": sc.voltage_limit,
        "estimator": sc.estimator,
    }


def fill_row(rec: RunRecord, k: int, smp: Sample, applied: tuple[float, float],
             mean_current: tuple[float, float]) -> None:
    """Row k from the sample at the start of period k and the applied voltages and mean currents
    over it (a bus run calls this with the values of the plant's truth frames); after the last
    row, `rec.derive` completes the record."""
    sh = rec.shared
    sh["t"][k], sh["s"][k], sh["v"][k] = smp.t, smp.s, smp.v
    sh["alpha_deg"][k], sh["xi"][k] = smp.alpha_deg, smp.xi
    rec.omega[k], rec.t_mech[k] = smp.omega, smp.t_mech
    rec.motor["v_a"][k] = applied
    rec.motor["i_a"][k] = mean_current


def build_core(sc: Scenario, wrap_controller: Callable[[Controller], Controller] | None = None) -> FirmwareCore:
    """The firmware core as the scenario's image flashes it."""
    image = load_image_files(scenario_image(sc), source=f"image of {sc.label}")
    controller = CONTROLLERS[image.controller].factory(image.config)
    if wrap_controller is not None:
        controller = wrap_controller(controller)
    return FirmwareCore(image.config, controller)


def run_offline(sc: Scenario, progress: Progress | None = None,
                wrap_controller: Callable[[Controller], Controller] | None = None,
                step: StepHook | None = None) -> RunRecord:
    plant = Plant(sc.params, sc.terrain, sc.ts)
    sensors = Sensors(sc.params, sc.seed)
    fw = build_core(sc, wrap_controller)
    driver = make_driver(fw.mode, plant, sc.voltage_limit)
    rec = RunRecord(sc.n_steps, run_meta(sc))
    clock = time.perf_counter_ns
    for k in range(sc.n_steps):
        smp = sample(plant)
        counts, adc = sensors.read(plant.wheel_travel, plant.mean_current)
        t0 = clock()
        cmd = fw.step(counts, adc) if step is None else step(k, fw, plant, counts, adc)
        rec.step_time_ns[k] = clock() - t0
        driver.step(from_q(cmd[0]), from_q(cmd[1]))
        fill_row(rec, k, smp, plant.applied, plant.mean_current)
        if progress is not None:
            progress(k + 1, sc.n_steps)
    rec.meta["final_s_m"] = plant.distance
    rec.meta["faults"] = ([] if not fw.faults else
                          [{"process": "firmware", "period": fw.fault_step, "step_index": fw.fault_step,
                            "errors": [name for bit, name in FAULT_SIGNALS if fw.faults & bit]}])
    rec.derive(sc.params.motor_constant)
    return rec
