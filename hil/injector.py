"""The fault injector: `python -m hil.injector --plant-bus URL --firmware-bus URL --fault KIND`, a
gateway process between the plant's bus and the firmware's bus that forwards every frame both
ways and injects one fault from a given control period on. `x80hil faults` (hil/faults.py) runs
it; the firmware and the plant are unchanged and do not know it is there.

Faults (FAULTS), from period `--at` (the first EncoderFeedback with StepIndex >= at) for
`--periods` periods (0: to the end):
  drop       each loop frame (EncoderFeedback, CurrentFeedback one way, MotorCmd* the other) lost
             with probability --rate (a seeded generator: the same frames each run)
  delay      loop frames held --delay-periods control periods before they are forwarded
  duplicate  every loop frame forwarded twice
  reorder    each loop message's frames forwarded in swapped pairs (period k+1's before k's)
  forge-stale, forge-future, forge-mode
             after each MotorCmd, a forged copy to the plant: the counter one behind (a replay),
             the StepIndex one ahead, or the other command mode, with -12 V
  flood-junk, flood-unknown
             --flood-rate frames/s (default 7700: a 1 Mbit/s CAN bus full of 8-byte frames) to
             the plant's bus, 3-byte frames on MotorCmdLeft's id or 8-byte frames on an id not
             in the DBC
  encoder-stuck, encoder-jump, adc-zero, adc-full, adc-noise
             the feedback to the firmware altered: the counters frozen, advanced by 1000
             counts, the ADC at 0 or at full scale, or noise added (--adc-noise; the campaign adds
             sqrt(99) times the sensor's own, for ten times its standard deviation)
  nan        a truth frame with a NaN after each real one, to the runner
Every frame is counted (received, forwarded, dropped, duplicated, injected, per direction and
message) and --stats writes the counts, so the campaign can account for each frame.
"""
from __future__ import annotations

import argparse
import heapq
import json
import math
import os
import random
import signal
import struct
import sys
import threading
import time
from collections import Counter
from typing import Any

import can

from .bus import wire
from .bus.config import BusConfig, open_bus, shutdown_bus
from .bus.node import raise_interrupt
from .errors import InputError
from .files import write_atomic
from .helpformat import DefaultsHelpFormatter

LOOP_TO_FIRMWARE = ("EncoderFeedback", "CurrentFeedback")
LOOP_TO_PLANT = tuple(wire.MOTOR_CMD)
FAULTS = ("none", "drop", "delay", "duplicate", "reorder", "forge-stale", "forge-future", "forge-mode",
          "flood-junk", "flood-unknown", "encoder-stuck", "encoder-jump", "adc-zero", "adc-full", "adc-noise",
          "nan")
UNKNOWN_ID = 0x7F0
IDLE_TIMEOUT_S = 120.0


class Injector:
    def __init__(self, plant_bus: can.BusABC, firmware_bus: can.BusABC, fault: str, at: int, periods: int,
                 rate: float, delay_s: float, flood_rate: float, adc_noise: float, seed: int):
        self.buses = {"to_firmware": firmware_bus, "to_plant": plant_bus}
        self.fault, self.at, self.periods = fault, at, periods
        self.rate, self.delay_s, self.flood_rate, self.adc_noise = rate, delay_s, flood_rate, adc_noise
        # One generator per direction: which frames are lost must not depend on how the two
        # pump threads interleave.
        self.rng = {d: random.Random(f"{seed}:{d}") for d in self.buses}
        self.locks = {d: threading.Lock() for d in self.buses}
        self.counts: dict[str, Counter[str]] = {k: Counter() for k in (
            "received", "forwarded", "dropped", "duplicated", "injected")}
        self.counts_lock = threading.Lock()
        self.period = -1                  # the newest feedback StepIndex seen
        self.first_period: int | None = None   # the period the fault was first applied in
        self.stop = threading.Event()
        self.held: dict[str, list[tuple[float, int, can.Message]]] = {d: [] for d in self.buses}
        self.pair: dict[str, can.Message | None] = {}     # reorder: the frame held, per message
        self.stuck: tuple[int, int] | None = None
        self._seq = 0

    # -- bookkeeping -----------------------------------------------------------------------------
    def count(self, what: str, direction: str, msg: can.Message, n: int = 1) -> None:
        with self.counts_lock:
            self.counts[what][f"{direction}:{wire.id_key(msg.arbitration_id)}"] += n

    def active(self) -> bool:
        if self.period < self.at:
            return False
        if self.first_period is None:
            self.first_period = self.period
        return self.periods == 0 or self.period < self.at + self.periods

    def send(self, direction: str, msg: can.Message, what: str = "forwarded") -> None:
        with self.locks[direction]:
            self.buses[direction].send(msg)
        self.count(what, direction, msg)

    # -- one direction ---------------------------------------------------------------------------
    def pump(self, source: can.BusABC, direction: str) -> None:
        loop = LOOP_TO_FIRMWARE if direction == "to_firmware" else LOOP_TO_PLANT
        while not self.stop.is_set():
            timeout = 0.02
            if self.held[direction]:
                timeout = max(0.0, min(timeout, self.held[direction][0][0] - time.monotonic()))
            msg = source.recv(timeout)
            self.release(direction)
            if msg is None:
                continue
            self.count("received", direction, msg)
            name = wire.name_of(msg)
            if name == "EncoderFeedback":
                try:
                    self.period = max(self.period, wire.decode(msg)[1]["StepIndex"])
                except wire.WireError:
                    pass
            if name in loop and self.active():
                self.loop_frame(direction, name, msg)
            elif name in loop and (parked := self.pair.pop(name, None)) is not None:
                # The reorder window has closed: the frame held for a swap goes first.
                self.send(direction, parked)
                self.send(direction, msg)
            else:
                self.send(direction, msg)
                if name == "TruthCurrent" and self.fault == "nan" and self.active():
                    self.send("to_plant", self.nan_truth(), "injected")    # the runner is on the plant's bus

    def loop_frame(self, direction: str, name: str, msg: can.Message) -> None:
        f = self.fault
        if f == "drop" and self.rng[direction].random() < self.rate:
            self.count("dropped", direction, msg)
        elif f == "delay":
            self._seq += 1
            heapq.heappush(self.held[direction], (time.monotonic() + self.delay_s, self._seq, msg))
        elif f == "duplicate":
            self.send(direction, msg)
            self.send(direction, msg, "duplicated")
        elif f == "reorder":
            first = self.pair.get(name)
            if first is None:
                self.pair[name] = msg
            else:
                self.pair[name] = None
                self.send(direction, msg)
                self.send(direction, first)
        elif f.startswith("forge-") and direction == "to_plant":
            self.send(direction, msg)
            self.send(direction, self.forged(name, msg), "injected")
        elif direction == "to_firmware" and f in ("encoder-stuck", "encoder-jump", "adc-zero", "adc-full",
                                                  "adc-noise"):
            self.send(direction, self.altered(name, msg), "forwarded")
        else:
            self.send(direction, msg)

    def release(self, direction: str) -> None:
        """Forward the delayed frames that are due."""
        held = self.held[direction]
        now = time.monotonic()
        while held and held[0][0] <= now:
            self.send(direction, heapq.heappop(held)[2])

    # -- what is injected --------------------------------------------------------------------------
    def forged(self, name: str, msg: can.Message) -> can.Message:
        _, sig = wire.decode(msg)
        sig["Setpoint"] = -12.0
        if self.fault == "forge-stale":
            sig["Counter"] = (sig["Counter"] - 1) % 256
        elif self.fault == "forge-future":
            sig["StepIndex"] = (sig["StepIndex"] + 1) & 0xFFFF
            sig["Counter"] = (sig["Counter"] + 1) % 256
        else:
            sig["Mode"] = 1 - sig["Mode"]
            sig["Counter"] = (sig["Counter"] + 1) % 256
        return wire.encode(name, **sig)

    def altered(self, name: str, msg: can.Message) -> can.Message:
        _, sig = wire.decode(msg)
        f = self.fault
        if name == "EncoderFeedback":
            counts = (sig["CountsLeft"], sig["CountsRight"])
            if f == "encoder-stuck":
                self.stuck = self.stuck or counts
                counts = self.stuck
            elif f == "encoder-jump":
                counts = ((counts[0] + 1000) % 32768, (counts[1] + 1000) % 32768)
            sig["CountsLeft"], sig["CountsRight"] = counts
        elif name == "CurrentFeedback":
            full = wire.message(name).get_signal_by_name("AdcLeft").maximum
            for key in ("AdcLeft", "AdcRight"):
                if f == "adc-zero":
                    sig[key] = 0
                elif f == "adc-full":
                    sig[key] = full
                elif f == "adc-noise":
                    noise = self.rng["to_firmware"].gauss(0.0, self.adc_noise)
                    sig[key] = int(min(full, max(0, round(sig[key] + noise))))
        return wire.encode(name, **sig)

    def nan_truth(self) -> can.Message:
        m = wire.message("TruthCurrent")
        return can.Message(arbitration_id=m.frame_id, is_extended_id=False,
                           data=struct.pack("<ff", math.nan, math.inf))

    def flood(self) -> None:
        """The flood faults: frames at `flood_rate` per second to the plant's bus while active."""
        junk = can.Message(arbitration_id=wire.frame_id("MotorCmdLeft"), is_extended_id=False, data=b"\x01\x02\x03")
        unknown = can.Message(arbitration_id=UNKNOWN_ID, is_extended_id=False, data=bytes(8))
        frame = junk if self.fault == "flood-junk" else unknown
        gap = 1.0 / self.flood_rate
        next_t = time.monotonic()
        while not self.stop.is_set():
            if not self.active():
                time.sleep(0.002)
                next_t = time.monotonic()
                continue
            self.send("to_plant", frame, "injected")
            next_t += gap
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)

    def held_at_stop(self) -> dict[str, int]:
        """Frames still delayed or waiting for their swap when the run ended, per direction:message."""
        held: Counter[str] = Counter()
        for direction, queue in self.held.items():
            for _, _, msg in queue:
                held[f"{direction}:{wire.id_key(msg.arbitration_id)}"] += 1
        for name, parked in self.pair.items():
            if parked is not None:
                direction = "to_firmware" if name in LOOP_TO_FIRMWARE else "to_plant"
                held[f"{direction}:{name}"] += 1
        return dict(held)

    def stats(self) -> dict[str, Any]:
        with self.counts_lock:
            doc: dict[str, Any] = {k: dict(v) for k, v in self.counts.items()}
        doc["held"] = self.held_at_stop()
        doc.update({"fault": self.fault, "at": self.at, "first_period": self.first_period,
                    "last_period": self.period})
        return doc


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m hil.injector", formatter_class=DefaultsHelpFormatter,
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--plant-bus", required=True, metavar="URL", help="the plant's bus (python-can-remote ws:// URL)")
    p.add_argument("--firmware-bus", required=True, metavar="URL", help="the firmware's bus")
    p.add_argument("--fault", required=True, choices=FAULTS, help="what to inject")
    p.add_argument("--at", type=int, default=0, help="first control period of the fault")
    p.add_argument("--periods", type=int, default=0, help="how many periods (0: to the end of the run)")
    p.add_argument("--rate", type=float, default=0.1, help="drop: the probability of losing a loop frame")
    p.add_argument("--delay-periods", type=float, default=1.0, help="delay: control periods")
    p.add_argument("--ts", type=float, default=0.02, help="the control period, s")
    p.add_argument("--flood-rate", type=float, default=7700.0, help="flood: frames per second")
    p.add_argument("--adc-noise", type=float, default=29.85,
                   help="adc-noise: std of the added noise, ADC counts (29.85: the X80's 3 counts times sqrt(99))")
    p.add_argument("--seed", type=int, default=0, help="drop: the generator's seed")
    p.add_argument("--stats", default=None, help="write the frame counts here (JSON) on exit")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if not 0.0 <= args.rate <= 1.0 or args.flood_rate <= 0 or args.delay_periods < 0:
        print("python -m hil.injector: error: --rate in [0, 1], --flood-rate > 0, --delay-periods >= 0",
              file=sys.stderr)
        return 2
    signal.signal(signal.SIGTERM, raise_interrupt)
    buses: list[can.BusABC] = []
    inj = None
    parent = os.getppid()
    try:
        for url in (args.plant_bus, args.firmware_bus):
            buses.append(open_bus(BusConfig("remote", url, {}), retries=5.0))
        inj = Injector(buses[0], buses[1], args.fault, args.at, args.periods, args.rate,
                       args.delay_periods * args.ts, args.flood_rate, args.adc_noise, args.seed)
        threads = [threading.Thread(target=inj.pump, args=(buses[0], "to_firmware"), daemon=True),
                   threading.Thread(target=inj.pump, args=(buses[1], "to_plant"), daemon=True)]
        if args.fault.startswith("flood-"):
            threads.append(threading.Thread(target=inj.flood, daemon=True))
        for t in threads:
            t.start()
        print("ready", flush=True)           # both buses open: the campaign starts the run
        started = time.monotonic()
        # Until SIGTERM, the parent's death or the idle timeout; a pump that died ends it too.
        while all(t.is_alive() for t in threads):
            if os.getppid() != parent or time.monotonic() - started > IDLE_TIMEOUT_S:
                break
            time.sleep(0.05)
    except KeyboardInterrupt:
        pass
    except InputError as exc:
        print(f"python -m hil.injector: error: {exc}", file=sys.stderr)
        return 2
    finally:
        if inj is not None:
            inj.stop.set()
            time.sleep(0.05)
        for bus in buses:
            shutdown_bus(bus)
        if inj is not None and args.stats:
            write_atomic(args.stats, json.dumps(inj.stats()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
