"""The plant node: `python -m plant_emulator --setup FILE -i IF -c CH`, a thin shell around
`Plant`, `Sensors` and the motor drivers. The physics is the model's; this file only moves
frames (hil/bus/x80hil.dbc via hil.bus.wire). Its input is a plant setup (plant_emulator/setup.py).

Per control period k the plant
  1. has published EncoderFeedback(k) and CurrentFeedback(k) (the sensors read at the start of k),
  2. waits for its clock: a Step(k) frame (lockstep) or the wall-clock tick t0 + (k+1)*Ts
     (realtime),
  3. applies the motor commands answering feedback k (or, if none came in time, holds the last
     valid one and flags the period late), steps the physics one period,
  4. publishes EncoderFeedback(k+1), CurrentFeedback(k+1) and then the truth group of period k
     (TruthIndex then four Truth* frames, float32) for the run record. CurrentFeedback also says
     which command each motor ran on over period k (its age: 0 on time, more when a late or lost
     command left the previous one held, 15 coasting), as a board's firmware knows its own PWM:
     the firmware's estimator takes the voltage applied, not the one it meant to apply.
After the last period it publishes a Final truth group (the state after the run) and its status
says DONE. The same calls in the same order as hil/offline.py, so with the same seed a lockstep
run computes the offline run bit for bit (its feedback and command frames are the offline run's
sensor readings and setpoints exactly; the truth frames carry the record in float32).

Commands: a frame whose rolling counter does not advance (by 1..127, modulo 256) from the last
accepted one of its motor is a repeat or stale (e.g. replayed by a third party on the bus); one
that answers feedback not yet sent (StepIndex ahead of the plant's period), or of the other mode
than the run's first command: forged. Each is counted and not applied, and none moves the
counter on.

Watchdog: no valid command (decodes within the DBC ranges, rolling counter advanced, both motors
in one mode) for 100 ms (lockstep: 5 periods of 20 ms; realtime: wall clock) and
the motors coast at 0 V, the status says COASTING with ErrWatchdog set; a valid command resumes.
Heartbeat: PlantStatus every 100 ms of wall time and on every state change.
"""
from __future__ import annotations

import argparse
import time
from typing import Any

import can

from hil.bus import wire
from hil.bus.node import node_main, node_parser
from hil.bus.shell import BusShell

from .driver import Driver, make_driver
from .model import Plant
from .observe import Sample, sample
from .sensors import Sensors
from .setup import PlantSetup, load_setup

HEARTBEAT_S = 0.1
WATCHDOG_S = 0.1
COMMAND_WAIT_S = 0.5        # lockstep: how long a Step waits for its commands (wall clock)
IDLE_TIMEOUT_S = 60.0       # no frame from the runner for this long: give up
# CurrentFeedback.AppliedAge*'s value table (hil/bus/x80hil.dbc; tests/test_layers.py ties them).
AGE_OLDER = 14              # the command applied is 14 or more periods old
COASTED = 15                # no command applied: the motor coasted


class PlantShell(BusShell):
    role = "plant"
    status_message = "PlantStatus"
    idle_state, fault_state = wire.PLANT_IDLE, wire.PLANT_FAULT
    active_states = (wire.PLANT_RUNNING, wire.PLANT_COASTING)
    cleared_errors = ("ErrBadCommand", "ErrOverrun", "ErrLateCommand")   # ErrWatchdog: while coasting
    inputs = tuple(wire.MOTOR_CMD)
    bad_input_stat, bad_input_err = "bad_commands", "ErrBadCommand"

    def __init__(self, setup: PlantSetup, bus: can.BusABC, clock: str = "lockstep",
                 command_wait: float = COMMAND_WAIT_S, watchdog_s: float = WATCHDOG_S,
                 heartbeat_s: float = HEARTBEAT_S, idle_timeout: float = IDLE_TIMEOUT_S,
                 autostart: bool = False):
        super().__init__(bus, clock, heartbeat_s, idle_timeout, autostart)
        self.setup = setup
        self.ts = setup.ts
        self.n = setup.n_steps
        self.plant = Plant(setup.params, setup.terrain, setup.ts)
        self.sensors = Sensors(setup.params, setup.seed)
        self.drivers: dict[int, Driver] = {}
        self.command_wait = command_wait
        self.watchdog_s = watchdog_s
        self.watchdog_steps = max(1, round(watchdog_s / setup.ts))
        # Latest valid command per motor: (mode, setpoint Q16, step index low 16 bits).
        self.cmd: list[tuple[int, int, int] | None] = [None, None]
        self.last_counter: list[int | None] = [None, None]
        self.mode: int | None = None        # the drive's mode, from the run's first valid command
        # Per motor, the age in periods of the command applied over the last period (COASTED: none).
        self.applied_age = [COASTED, COASTED]
        self.last_valid_step = -10**9       # plant step at which a valid command last arrived
        self.last_valid_time = float("-inf")
        self.k = 0
        self._t0 = 0.0
        self.stats: dict[str, Any] = {"late_commands": 0, "coast_periods": 0, "watchdog_trips": 0, "bad_commands": 0,
                                      "bad_frames": 0, "repeated_commands": 0,
                                      "stale_commands": 0, "future_commands": 0, "foreign_mode_commands": 0,
                                      "out_of_order_steps": 0, "overruns": 0,
                                      "tick_lateness_ns": []}
        self._truth_counter = 0
        self._coasting = False

    # -- frames out ---------------------------------------------------------------------------
    def status_signals(self) -> dict[str, int]:
        return {"StepIndex": self.k, "WatchdogTrips": min(self.stats["watchdog_trips"], 65535)}

    def publish_feedback(self) -> None:
        counts, adc = self.sensors.read(self.plant.wheel_travel, self.plant.mean_current)
        self.send("EncoderFeedback", CountsLeft=counts[0], CountsRight=counts[1], StepIndex=self.k)
        self.send("CurrentFeedback", AdcLeft=adc[0], AdcRight=adc[1], StepIndex=self.k,
                  AppliedAgeLeft=self.applied_age[0], AppliedAgeRight=self.applied_age[1])

    def publish_truth(self, k: int, smp: Sample, final: bool, late: bool) -> None:
        p = self.plant
        applied = (0.0, 0.0) if final else p.applied
        current = (0.0, 0.0) if final else p.mean_current
        self.send("TruthIndex", StepIndex=k, Coasting=int(self._coasting and not final),
                  Final=int(final), LateCommand=int(late), Counter=self._truth_counter,
                  TMech=smp.t_mech)
        self._truth_counter = (self._truth_counter + 1) & 0x1F
        self.send("TruthTimeDistance", TimeOffset=smp.t - k * self.ts, Distance=smp.s)
        self.send("TruthOmegaXi", Omega=smp.omega, Xi=smp.xi)
        self.send("TruthVoltage", Left=applied[0], Right=applied[1])
        self.send("TruthCurrent", Left=current[0], Right=current[1])

    # -- frames in ----------------------------------------------------------------------------
    def handle(self, msg: can.Message) -> tuple[str, dict[str, Any]] | None:
        """Decode and act on one frame; returns what it was (None for a bad frame)."""
        frame = self.decode(msg)
        if frame is None:
            return None
        name, sig = frame
        if name in wire.MOTOR_CMD:
            m = wire.MOTOR_CMD.index(name)
            ahead = (sig["StepIndex"] - self.k) % 65536
            if self.state in self.active_states and 0 < ahead < 32768:
                # It answers feedback not yet sent: forged (its counter would shadow the real one).
                self.stats["future_commands"] += 1
                self.err["ErrBadCommand"] = 1
                return name, sig
            if self.mode is not None and sig["Mode"] != self.mode:
                # The drive's mode is set by the run's first command; a frame of the other mode is
                # not the firmware's.
                self.stats["foreign_mode_commands"] += 1
                self.err["ErrBadCommand"] = 1
                return name, sig
            last = self.last_counter[m]
            advance = None if last is None else (sig["Counter"] - last) % 256
            if advance == 0:
                # A repeated frame (a stuck sender, a duplicating gateway) does not feed the watchdog.
                self.stats["repeated_commands"] += 1
                self.err["ErrBadCommand"] = 1
                return name, sig
            if advance is not None and advance >= 128:
                # The counter ran back: a stale or forged frame (a third party replaying an old
                # counter); neither applied nor fed to the watchdog.
                self.stats["stale_commands"] += 1
                self.err["ErrBadCommand"] = 1
                return name, sig
            self.last_counter[m] = sig["Counter"]
            self.mode = sig["Mode"] if self.state in self.active_states else self.mode
            self.cmd[m] = (sig["Mode"], wire.phys_to_q(sig["Setpoint"]), sig["StepIndex"])
            c0, c1 = self.cmd
            if c0 is not None and c1 is not None and c0[0] == c1[0] and c0[2] == c1[2]:
                # A complete pair (both motors, one mode, one step) feeds the watchdog.
                self.last_valid_step = self.k
                self.last_valid_time = time.monotonic()
        elif name == "HilControl":
            self.runner_control(sig)
        elif name == "Step":
            self._last_runner_frame = time.monotonic()
        return name, sig

    def idle_error(self, quiet_s: float) -> str | None:
        if self.clock == "lockstep" and quiet_s > self.idle_timeout:
            return f"no frame from the runner for {self.idle_timeout:g} s"
        return None

    # -- the period -----------------------------------------------------------------------------
    def _fresh(self, k: int) -> bool:
        tag = k & 0xFFFF
        c0, c1 = self.cmd
        return c0 is not None and c1 is not None and c0[2] == tag == c1[2] and c0[0] == c1[0]

    def _watchdog_expired(self) -> bool:
        if self.clock == "lockstep":
            return self.k - self.last_valid_step >= self.watchdog_steps
        return time.monotonic() - self.last_valid_time > self.watchdog_s

    def advance(self) -> None:
        """Step period k with the commands that answer feedback k (or the held ones)."""
        k = self.k
        late = not self._fresh(k)
        if late:
            self.stats["late_commands"] += 1
            self.err["ErrLateCommand"] = 1
        c0, c1 = self.cmd
        smp = sample(self.plant)
        if c0 is None or c1 is None or self._watchdog_expired():
            if not self._coasting:
                self.stats["watchdog_trips"] += 1
            self._coasting = True
            self.err["ErrWatchdog"] = 1
            self.stats["coast_periods"] += 1
            self.plant.step(0.0, 0.0)
            self.set_state(wire.PLANT_COASTING)
            self.applied_age = [COASTED, COASTED]
        else:
            if self._coasting:
                self._coasting = False
                self.err["ErrWatchdog"] = 0
                self.set_state(wire.PLANT_RUNNING)
            mode = c0[0]
            drv = self.drivers.get(mode)
            if drv is None:
                drv = self.drivers[mode] = make_driver(mode, self.plant, self.setup.driver_voltage_limit)
            drv.step(wire.q_to_phys(c0[1]), wire.q_to_phys(c1[1]))
            # How old each applied command is: the next feedback tells the firmware.
            self.applied_age = [min((k - c[2]) % 65536, AGE_OLDER) for c in (c0, c1)]
        self.k = k + 1
        # Feedback first: it is on the loop's critical path, the truth is for the record only.
        if self.k < self.n:
            self.publish_feedback()
        self.publish_truth(k, smp, final=False, late=late)
        if self.k >= self.n:
            self.publish_truth(self.k, sample(self.plant), final=True, late=False)
            self.set_state(wire.PLANT_DONE)

    def start(self) -> None:
        self.set_state(wire.PLANT_RUNNING)
        self.last_valid_step = 0              # the watchdog starts with the run
        self.last_valid_time = time.monotonic()
        self._t0 = time.monotonic()
        self.publish_feedback()

    # -- the clocks (BusShell.run calls them while running or coasting) -------------------------
    def lockstep(self) -> None:
        while not self._stop:
            got = self.poll(0.05)
            if got is None or got[0] != "Step":
                continue
            idx = got[1]["StepIndex"]
            if idx != self.k:
                self.stats["out_of_order_steps"] += 1
                continue
            # The runner sends Step(k) once it saw both commands: they are normally here already.
            deadline = time.monotonic() + self.command_wait
            while not self._fresh(self.k) and not self._stop:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    break
                self.poll(min(remaining, 0.05))
            self.advance()
            return

    def realtime(self) -> None:
        due = self._t0 + (self.k + 1) * self.ts
        self.wait_until(due)
        if self._stop:
            return
        lateness = time.monotonic() - due
        self.stats["tick_lateness_ns"].append(int(lateness * 1e9))
        if lateness > self.ts:
            self.stats["overruns"] += 1
            self.err["ErrOverrun"] = 1
        self.advance()



# -- the process ----------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    p = node_parser(
        "python -m plant_emulator",
        "X80 plant emulator on a CAN bus: publishes encoder, current, status and truth frames "
        "(hil/bus/x80hil.dbc), applies motor commands, watchdog 100 ms.",
        clock_help="lockstep: one period per Step frame; realtime: one period per Ts of wall time")
    p.add_argument("--setup", required=True, metavar="FILE",
                   help="plant setup (JSON): robot parameters, terrain, seed, period, run length")
    p.add_argument("--command-wait", type=float, default=COMMAND_WAIT_S,
                   help="lockstep: seconds a Step waits for its commands")
    return p


def main(argv: list[str] | None = None) -> int:
    def load(args: argparse.Namespace) -> PlantSetup:
        return load_setup(args.setup)

    def run(args: argparse.Namespace, bus: can.BusABC, setup: PlantSetup) -> dict[str, Any]:
        shell = PlantShell(setup, bus, clock=args.clock, command_wait=args.command_wait,
                           autostart=args.autostart)
        return shell.run()

    return node_main("python -m plant_emulator", build_parser(), load, run, argv,
                     filters=("HilControl", "Step", "MotorCmdLeft", "MotorCmdRight", "FirmwareStatus"))
