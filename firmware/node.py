"""The firmware node: `python -m firmware --image DIR -i IF -c CH`, the firmware core on a CAN bus.

It loads a firmware image (firmware/image.py: config, gain table, terrain map, Kalman constants,
each checked against its hash), builds the core and runs `FirmwareShell`: feedback frames in,
`FirmwareCore.step`, command frames out. The core stays pure (no I/O, no clock); the shell owns
the bus, the clock and the statistics.

Clocks:
  lockstep  the loop is driven by the plant's feedback: when EncoderFeedback(k) and
            CurrentFeedback(k) are both in, the core steps once and MotorCmdLeft/Right answer k.
  realtime  a fixed-rate loop at Ts on the wall clock, released at t0 + Ts/2 + k*Ts (t0: the START
            frame), half a period after the plant samples, so a command is due at the plant's
            next tick: its deadline is release + Ts/2. Each release steps the core with the newest
            complete feedback; a release that finishes after its deadline (or is skipped) is a
            deadline miss. Period jitter is measured between releases.
Stale feedback (no fresh feedback for 100 ms in real time, 1 s of wall time in lockstep): the
shell stops driving, sends zero setpoints and its status says FAULT with ErrStaleFeedback, latched
until the run ends. A fault of the core's safety supervisor (firmware/supervisor.py) latches too:
the status says FAULT with the supervisor's Err* bits, and the loop goes on answering each
feedback with the zero setpoints the core now returns (the motors are held at 0 V).
"""
from __future__ import annotations

import argparse
import time
from typing import Any

import can

from hil.bus import wire
from hil.bus.node import node_main, node_parser
from hil.bus.shell import BusShell
from hil.errors import InputError

from .config import ControllerFactory
from .controllers import FIRMWARE_CONTROLLERS
from .core import FirmwareCore
from .image import Image, load_image
from .supervisor import FAULT_SIGNALS

HEARTBEAT_S = 0.1
# CurrentFeedback.AppliedAge*'s value table (hil/bus/x80hil.dbc; tests/test_layers.py ties them).
AGE_OLDER = 14          # the command applied is 14 or more periods old: which one is not known
COASTED = 15            # no command applied: the motor coasted
STALE_REALTIME_S = 0.1
STALE_LOCKSTEP_S = 1.0
IDLE_TIMEOUT_S = 60.0


class FirmwareShell(BusShell):
    role = "firmware"
    status_message = "FirmwareStatus"
    idle_state, fault_state = wire.FW_IDLE, wire.FW_FAULT
    active_states = (wire.FW_RUNNING, wire.FW_FAULT)
    cleared_errors = ("ErrDeadlineMiss", "ErrBadFeedback")   # ErrStaleFeedback: latched
    inputs = ("EncoderFeedback", "CurrentFeedback")
    bad_input_stat, bad_input_err = "bad_feedback", "ErrBadFeedback"

    def __init__(self, core: FirmwareCore, bus: can.BusABC, clock: str = "lockstep",
                 stale_s: float | None = None, heartbeat_s: float = HEARTBEAT_S,
                 idle_timeout: float = IDLE_TIMEOUT_S, autostart: bool = False):
        super().__init__(bus, clock, heartbeat_s, idle_timeout, autostart)
        self.core = core
        self.ts = core.config.ts
        self.stale_s = stale_s if stale_s is not None else (
            STALE_REALTIME_S if clock == "realtime" else STALE_LOCKSTEP_S)
        # (step index, (left, right)) of the newest encoder and current feedback
        self.enc: tuple[int, tuple[int, int]] | None = None
        self.cur: tuple[int, tuple[int, int]] | None = None
        self.last_used = -1                  # step index of the feedback last stepped on
        self.last_feedback_time = 0.0
        self.counters = [0, 0]
        # The commands sent for the last 16 steps, by step index mod 16: (step index, setpoints);
        # the plant's feedback says which of them each motor ran on (applied_age).
        self.sent_cmds: list[tuple[int, tuple[int, int]]] = [(-1, (0, 0))] * 16
        self.applied_age = (0, 0)
        self.last_step_us = 0
        self.stats: dict[str, Any] = {"deadline_misses": 0, "stale_faults": 0, "supervisor_fault": None,
                      "stale_feedback_frames": 0, "held_commands_learned": 0,
                      "bad_feedback": 0, "bad_frames": 0,
                      "missed_feedback": 0, "steps": 0, "step_time_ns": [], "step_index": [],
                      "release_lateness_ns": [], "period_ns": []}
        self._next_zero = 0.0
        self._t0 = 0.0

    # -- frames out ---------------------------------------------------------------------------
    def status_signals(self) -> dict[str, int]:
        return {"DeadlineMisses": min(self.stats["deadline_misses"], 4095),
                "StepTimeUs": min(self.last_step_us, 65535),
                "StepIndex": max(self.last_used, 0) & 0xFFFF}

    def send_commands(self, setpoints_q: tuple[int, int], step_index: int) -> None:
        mode = self.core.mode
        for m, name in enumerate(wire.MOTOR_CMD):
            self.send(name, Setpoint=wire.q_to_phys(setpoints_q[m]), Mode=mode,
                      Counter=self.counters[m], StepIndex=step_index & 0xFFFF)
            self.counters[m] = (self.counters[m] + 1) & 0xFF

    # -- frames in ----------------------------------------------------------------------------
    def handle(self, msg: can.Message) -> tuple[str, dict[str, Any]] | None:
        frame = self.decode(msg)
        if frame is None:
            return None
        name, sig = frame
        if name in ("EncoderFeedback", "CurrentFeedback"):
            newest = self.enc if name == "EncoderFeedback" else self.cur
            if newest is not None and sig["StepIndex"] <= newest[0]:
                # A repeat or an older period's frame after a newer one: not the sensor's news.
                self.stats["stale_feedback_frames"] += 1
                self.err["ErrBadFeedback"] = 1
            elif name == "EncoderFeedback":
                self.enc = (sig["StepIndex"], (sig["CountsLeft"], sig["CountsRight"]))
            else:
                self.cur = (sig["StepIndex"], (sig["AdcLeft"], sig["AdcRight"]))
                self.applied_age = (sig["AppliedAgeLeft"], sig["AppliedAgeRight"])
        elif name == "HilControl":
            self.runner_control(sig)
        elif name == "PlantStatus":
            if sig["State"] == wire.PLANT_DONE and self.state == wire.FW_RUNNING:
                self.set_state(wire.FW_DONE)
                self._stop = self._stop or self.stop_when_done
        return frame

    def idle_error(self, quiet_s: float) -> str | None:
        if self.state == wire.FW_IDLE and quiet_s > self.idle_timeout:
            return f"no START within {self.idle_timeout:g} s"
        return None

    # -- the control step -------------------------------------------------------------------------
    def ready(self) -> int | None:
        """Step index of complete feedback newer than the last one used, else None."""
        if self.enc is None or self.cur is None or self.enc[0] != self.cur[0]:
            return None
        k = self.enc[0]
        return k if k > self.last_used else None

    def control(self, k: int) -> None:
        """Step the core on feedback k. `periods`: control periods since the feedback last
        stepped on (>= 1: ready() offers only newer feedback); more than one when feedback went
        missing, so the core's estimators divide the count difference by the true time."""
        assert self.enc is not None and self.cur is not None
        periods = k - self.last_used
        applied = self.applied(k)
        t0 = time.perf_counter_ns()
        cmd = self.core.step(self.enc[1], self.cur[1], periods=periods, applied=applied)
        dt = time.perf_counter_ns() - t0
        self.send_commands(cmd, k)
        self.sent_cmds[k & 15] = (k, cmd)
        if self.core.faults and self.stats["supervisor_fault"] is None:
            errors = [name for bit, name in FAULT_SIGNALS if self.core.faults & bit]
            self.stats["supervisor_fault"] = {"step_index": k, "errors": errors}
            for name in errors:
                self.err[name] = 1
            self.set_state(wire.FW_FAULT)
        self.stats["missed_feedback"] += periods - 1
        self.last_used = k
        self.last_feedback_time = time.monotonic()
        self.last_step_us = dt // 1000
        self.stats["steps"] += 1
        self.stats["step_time_ns"].append(dt)
        self.stats["step_index"].append(k)

    def applied(self, k: int) -> tuple[int, int] | None:
        """What each motor ran on over period k-1, by the plant's AppliedAge: the command sent for
        step k-1-age, 0 for a coasting motor; None (the core assumes its last command) when a
        command is one this shell did not send (its feedback was lost) or there is nothing yet."""
        if k == 0:
            return None
        out = []
        for age in self.applied_age:
            if age == COASTED:
                out.append(0)
                continue
            step, cmd = self.sent_cmds[(k - 1 - age) & 15]
            if age >= AGE_OLDER or step != k - 1 - age:
                return None
            out.append(cmd[len(out)])
        if (out[0], out[1]) != (self.core.command_q[0], self.core.command_q[1]):
            self.stats["held_commands_learned"] += 1
        return out[0], out[1]

    @property
    def stale(self) -> bool:
        """The latched stale-feedback fault: nothing to answer, the shell sends zeros itself."""
        return bool(self.err["ErrStaleFeedback"])

    def check_stale(self) -> bool:
        if self.stale:
            return True
        if time.monotonic() - self.last_feedback_time > self.stale_s:
            self.stats["stale_faults"] += 1
            self.err["ErrStaleFeedback"] = 1
            self.set_state(wire.FW_FAULT)
            return True
        return False

    def start(self) -> None:
        self.set_state(wire.FW_RUNNING)
        self._t0 = time.monotonic()
        self.last_feedback_time = self._t0

    # -- the clocks (BusShell.run calls them while running or faulted) ---------------------------
    def stop_driving(self) -> None:
        """Zero setpoints to both motors, now."""
        self.send_commands((0, 0), max(self.last_used, 0))

    def lockstep(self) -> None:
        while not self._stop and self.state in self.active_states:
            self.poll(0.02)
            if self.stale:
                if time.monotonic() >= self._next_zero:
                    self.stop_driving()
                    self._next_zero = time.monotonic() + self.ts
                continue
            k = self.ready()
            if k is not None:
                self.control(k)
            elif self.check_stale():
                self._next_zero = 0.0

    def realtime(self) -> None:
        ts = self.ts
        j = 0
        last_release = None
        while not self._stop and self.state in self.active_states:
            release = self._t0 + ts / 2 + j * ts
            self.wait_until(release)
            if self._stop or self.state not in self.active_states:
                return
            woke = time.monotonic()
            self.stats["release_lateness_ns"].append(int((woke - release) * 1e9))
            if last_release is not None:
                self.stats["period_ns"].append(int((woke - last_release) * 1e9))
            last_release = woke
            self.drain()     # what arrived up to the release
            if self.check_stale():
                self.stop_driving()
            else:
                k = self.ready()
                if k is not None:
                    self.control(k)
            done = time.monotonic()
            if done > release + ts / 2:
                self.stats["deadline_misses"] += 1
                self.err["ErrDeadlineMiss"] = 1
            # Skip releases that already passed (each one is a miss).
            nxt = j + 1
            behind = int((done - (self._t0 + ts / 2)) // ts) + 1
            if behind > nxt:
                self.stats["deadline_misses"] += behind - nxt
                self.err["ErrDeadlineMiss"] = 1
                nxt = behind
            j = nxt


# -- the process ----------------------------------------------------------------------------------
def build_parser(prog: str = "python -m firmware") -> argparse.ArgumentParser:
    p = node_parser(
        prog,
        "X80 motor-board firmware emulator on a CAN bus: loads a firmware image (x80hil flash "
        "writes one), reads encoder and current feedback, runs the fixed-point controller, sends "
        "motor commands (hil/bus/x80hil.dbc).",
        clock_help="lockstep: one step per feedback; realtime: fixed-rate loop at Ts")
    p.add_argument("--image", required=True, metavar="DIR",
                   help="firmware image folder: manifest.json, config.json, and the tables it names")
    p.add_argument("--stale", type=float, default=None,
                   help="seconds without fresh feedback before a fault (none: 0.1 realtime, 1 lockstep)")
    return p


def main(argv: list[str] | None = None, controllers: dict[str, ControllerFactory] | None = None,
         prog: str = "python -m firmware") -> int:
    """`controllers`: the names this process can run (default: the firmware's own); a host-side
    node (tools/mpc_qp.py) passes its own."""
    table = FIRMWARE_CONTROLLERS if controllers is None else controllers

    def load(args: argparse.Namespace) -> Image:
        image = load_image(args.image)
        if image.controller not in table:
            raise InputError(f"{args.image}: controller {image.controller!r} is not one this "
                             f"process runs ({', '.join(table)})")
        return image

    def run(args: argparse.Namespace, bus: can.BusABC, image: Image) -> dict[str, Any]:
        core = FirmwareCore(image.config, table[image.controller](image.config))
        shell = FirmwareShell(core, bus, clock=args.clock, stale_s=args.stale, autostart=args.autostart)
        stats = shell.run()
        stats["image_sha256"] = image.sha256
        stats["estimator_restarts"] = core.restarts
        return stats

    return node_main(prog, build_parser(prog), load, run, argv,
                     filters=("HilControl", "EncoderFeedback", "CurrentFeedback", "PlantStatus"))
