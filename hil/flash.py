"""What a run flashes: the firmware image (config, gain table, terrain map, Kalman constants) and
the plant setup, built from a scenario by the design tools, and written as files with hashes.

The offline runner loads the image from the same bytes (`image_files`) that a HIL run writes
for the firmware process, so both run exactly these artefacts."""
from __future__ import annotations

import math
from functools import lru_cache, partial
from pathlib import Path
from typing import Any

from firmware.config import FirmwareConfig
from firmware.image import CONFIG_FORMAT, document_bytes, image_files, load_image_files
from plant_emulator.params import RobotParams
from plant_emulator.setup import PlantSetup, setup_document
from tools.eco_table import cached_table as eco_table
from tools.gains import check_table, make_table, settings_from_options, terrain_map
from tools.kalman_design import design as design_kalman
from tools.kalman_design import design_current as design_kalman_current

from .errors import InputError
from .files import write_outputs
from .record import write_bytes
from .scenario import Scenario

IMAGE_DIR = "image"
PLANT_SETUP = "plant.json"


@lru_cache(maxsize=8)
def kalman_constants(params: RobotParams, ts: float, command_delay: float = 0.0, model: str = "voltage",
                     voltage_limit: float | None = None) -> dict[str, Any]:
    """The filter's fixed-point constants for these parameters (designed once per set): the
    voltage-commanded drive's model, or ("current") the current-commanded drive's, whose inner
    loop is limited to `voltage_limit`."""
    if model == "current":
        return design_kalman_current(params, ts, voltage_limit=voltage_limit, command_delay=command_delay).constants
    return design_kalman(params, ts, command_delay=command_delay).constants


def firmware_documents(sc: Scenario) -> dict[str, dict[str, Any]]:
    """The image's documents for a scenario, each made by its design tool."""
    p = sc.params
    options = dict(sc.controller_options)
    docs: dict[str, dict[str, Any]] = {"config": {
        "format": CONFIG_FORMAT, "controller": sc.controller, "params_sha256": p.sha256,
        "ts": sc.ts, "counts_per_rev": p.encoder_counts_per_rev, "encoder_modulus": p.encoder_modulus,
        "wheel_radius": p.wheel_radius, "adc_counts_per_amp": p.current_adc_counts_per_amp,
        "voltage_limit": sc.voltage_limit, "speed_ref": sc.speed_ref,
        "open_loop_voltage": sc.open_loop_voltage,
        **dict(zip(("pid_kp", "pid_ki", "pid_kd"), sc.pid_gains)),
        "current_limit": p.current_adc_full_scale / p.current_adc_counts_per_amp,
        "dmc_preview_speed": options.get("preview_speed"),
        "supervisor": supervisor_limits(sc)}}
    if sc.table == "gains":
        docs["gains"] = check_table(make_table(p, settings_from_options(sc.controller, sc.ts, options)), p)
        docs["terrain_map"] = terrain_map(p, sc.terrain)
    elif sc.table == "eco":
        docs["eco"] = eco_table(p, sc.terrain, sc.arrival_deadline, sc.voltage_limit, sc.ts)
    if sc.estimator == "kalman":
        model = docs["gains"]["model"] if "gains" in docs else "voltage"   # the table's model: the drive's mode
        docs["kalman"] = kalman_constants(p, sc.ts, sc.command_delay, model,
                                          sc.voltage_limit if model == "current" else None)
    return docs


def supervisor_limits(sc: Scenario) -> dict[str, Any]:
    """The safety supervisor's limits (firmware/supervisor.py) for a scenario's robot: margins
    over what the robot does in any fault-free run of the presets, far inside what the faults
    of `x80hil faults` produce (README, Reliability)."""
    p = sc.params
    no_load_wheel = p.battery_voltage / p.motor_constant / p.gear_ratio    # rad/s at full battery
    return {
        "overcurrent_adc": math.floor(0.95 * p.current_adc_full_scale), "overcurrent_periods": 3,
        # A quarter of the command range that does not turn the wheel by 0.2 rad/s (1.7 cm/s at
        # the X80's wheel) in half a second.
        "stall_fraction": 0.25,
        "stall_speed": 0.2, "stall_periods": max(1, round(0.5 / sc.ts)),
        "runaway_speed": 1.5 * no_load_wheel,
        # The filter's innovations, averaged over 64 periods: at most 0.33 counts and 0.012 A in
        # the presets' runs (x80hil faults' ADC noise x10: about 1.1 counts, 0.08 A).
        "innovation_counts": 4.0, "innovation_amps": 0.04}


def scenario_image(sc: Scenario) -> dict[str, bytes]:
    """The firmware image of a scenario, as its files' bytes."""
    return image_files(sc.controller, firmware_documents(sc))


def image_refusal(sc: Scenario) -> str | None:
    """Why a scenario's image cannot be made (eco with a window no policy crosses in, say), or
    None: compare and demo show such a row as refused instead of failing every other row."""
    try:
        scenario_image(sc)
    except InputError as exc:
        return str(exc)
    return None


def plant_setup(sc: Scenario) -> PlantSetup:
    return PlantSetup(sc.params, sc.terrain, sc.seed, sc.ts, sc.n_steps, sc.voltage_limit)


def bundle_files(sc: Scenario) -> dict[str, bytes]:
    """Everything a HIL run's two processes load: image/* for the firmware, plant.json."""
    files = {f"{IMAGE_DIR}/{name}": data for name, data in scenario_image(sc).items()}
    files[PLANT_SETUP] = document_bytes(setup_document(plant_setup(sc)))
    return files


def write_bundle(sc: Scenario, folder: Path) -> None:
    """The bundle into `folder` (all or nothing)."""
    write_outputs(folder, {name: partial(write_bytes, data=data) for name, data in bundle_files(sc).items()})


def firmware_config(sc: Scenario) -> FirmwareConfig:
    """The FirmwareConfig the scenario's image flashes (for tests, benches and studies)."""
    return load_image_files(scenario_image(sc), source=f"image of {sc.label}").config
