"""Bench: how a deployed controller's energy depends on when the board applies its command.

    python bench/board_delay.py [--delays 0 10 20] [--presets pid-50ms dmc-voltage-momentum]

The emulated PMS5005 board (plant_emulator/board.py) and the deploy host (firmware/deploy.py)
in one process, no link: every motor packet goes to the host, and its PWM command reaches the
board DELAY ms of board time later (in whole 10 ms board loop ticks). Prints the plant's energy
and distance for a 14 s ditch run per preset and delay, and, for pid-50ms, the same with the
Kalman filter instead of the count difference: with a model that assumes no delay, with the
true delay in its model (tools/kalman_design.py's command_delay), and with a model fixed at
10 ms. A real board's latency (serial transmission, USB, its own loop) is not known; this says
how much it matters.
"""
from __future__ import annotations

import argparse
from dataclasses import replace

from firmware.core import FirmwareCore
from firmware.deploy import Limits, Pms5005Host, Wiring, startup_frames
from firmware.image import load_image_files
from firmware.supervisor import FAULT_SIGNALS
from hil.controllers import CONTROLLERS
from hil.flash import scenario_image
from hil.pms5005 import codec
from hil.scenario import Scenario, preset_scenario
from plant_emulator.board import LOOP_PERIOD_S, SENSOR_PERIOD_S, BoardSetup, Pms5005Board


def run(sc: Scenario, delay_ticks: int) -> tuple[float, float, str]:
    image = load_image_files(scenario_image(sc))
    core = FirmwareCore(image.config, CONTROLLERS[sc.controller].factory(image.config))
    wiring = Wiring()
    host = Pms5005Host(core, wiring, Limits(sc.voltage_limit))
    board = Pms5005Board(BoardSetup(sc.params, sc.terrain, sc.seed, *wiring.channels, *wiring.signs))
    to_board, to_host = codec.StreamParser(codec.BOARD_ID), codec.StreamParser(codec.PC_ID)
    for frame in startup_frames(wiring):
        for msg in to_board.feed(frame):
            board.receive(msg)
    ticks = round(SENSOR_PERIOD_S / LOOP_PERIOD_S)
    pending: bytes | None = None
    for k in range(sc.n_steps + 1):
        for j in range(ticks):
            if j == delay_ticks and pending is not None:
                for msg in to_board.feed(pending):
                    board.receive(msg)
                pending = None
            board.tick()
        for msg in to_host.feed(board.sensor_frames()):
            if isinstance(msg, codec.StandardSensorData):
                host.on_standard_packet(msg)
            elif isinstance(msg, codec.MotorSensorData):
                pending = host.on_motor_packet(msg, k * sc.ts)
    faults = [name for bit, name in FAULT_SIGNALS if core.faults & bit]
    why = f"; supervisor fault {', '.join(faults)} at step {core.fault_step}" if faults else ""
    return board.plant.energy_j, board.plant.distance, why


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--delays", type=int, nargs="+", default=[0, 10, 20], help="command delays, ms")
    ap.add_argument("--presets", nargs="+", default=["pid-50ms", "dmc-voltage-momentum"])
    args = ap.parse_args()
    # (preset, estimator or None for the preset's own, the Kalman model's delay in ms: a number,
    # or None for the true delay)
    cases = [(p, None, 0.0) for p in args.presets] + [
        ("pid-50ms", "kalman", 0.0), ("pid-50ms", "kalman", None), ("pid-50ms", "kalman", 10.0)]
    for preset, estimator, model_ms in cases:
        for delay in args.delays:
            sc = preset_scenario(preset, ts=SENSOR_PERIOD_S)
            if estimator is not None:               # a preset's own estimator wins over keywords
                sc = replace(sc, estimator=estimator, command_delay=(delay if model_ms is None else model_ms) / 1000)
            energy, distance, why = run(sc, round(delay / 1000 / LOOP_PERIOD_S))
            model = f"model delay {sc.command_delay * 1000:3.0f} ms" if sc.estimator == "kalman" else ""
            print(f"{preset:22s} {sc.estimator:10s} {model:18s} command delay {delay:3d} ms: {energy:7.2f} J, "
                  f"{distance:.2f} m of {sc.terrain.length_m:.1f} m{why}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
