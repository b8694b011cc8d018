"""What the two bus processes' shells share (plant_emulator/node.py, firmware/node.py):
frames out, the status heartbeat, the state, the runner's START/STOP, the poll loop with its
guards and the main loop. A subclass names its status message and states, says what its status
frame carries besides State/Counter/Err*, handles its own frames and runs its clock."""
from __future__ import annotations

import os
import time
from collections import Counter
from typing import Any

import can
from can_remote.websocket import WebsocketClosed

from ..errors import InputError, RunFailed
from . import wire

# What a bus raises when its connection is gone (the loopback server killed, say).
BUS_GONE = (can.CanError, OSError, WebsocketClosed)


SPIN_S = 0.0003     # real time: the last 0.3 ms before a period's deadline are spun, not slept


class BusShell:
    role = "process"            # in messages: "this plant runs lockstep"
    status_message = ""         # the heartbeat's message name
    idle_state = fault_state = 0
    active_states: tuple[int, ...] = ()   # states in which the clock loop runs
    cleared_errors: tuple[str, ...] = ()  # Err* flags that hold for one heartbeat only
    # The frames this process acts on: one that does not decode counts as a bad input too.
    inputs: tuple[str, ...] = ()
    bad_input_stat, bad_input_err = "", ""

    def __init__(self, bus: can.BusABC, clock: str, heartbeat_s: float, idle_timeout: float,
                 autostart: bool):
        if clock not in wire.CLOCKS:
            raise InputError(f"unknown clock {clock!r}; choose from {', '.join(wire.CLOCKS)}")
        self.bus, self.clock = bus, clock
        self.heartbeat_s, self.idle_timeout, self.autostart = heartbeat_s, idle_timeout, autostart
        self.state = self.idle_state
        # The status frame's error bits, as the DBC names them.
        self.err: dict[str, int] = dict.fromkeys(wire.error_signals(self.status_message), 0)
        self.stats: dict[str, Any] = {}
        self.sent: Counter[str] = Counter()     # frames sent, by message (the fault campaign's accounting)
        self._input_ids = frozenset(wire.frame_id(name) for name in self.inputs)
        self._hb_counter = 0
        self._next_hb = 0.0
        self._stop = False
        self._parent = os.getppid()
        self._last_runner_frame = time.monotonic()
        # Without a runner (a deployment): how long to run, and whether to end when the peer
        # says it is done.
        self.run_for: float | None = None
        self.stop_when_done = False
        self._started_at = time.monotonic()

    # -- what a subclass says -----------------------------------------------------------------
    def status_signals(self) -> dict[str, int]:
        """The status frame's signals besides State, Counter and the Err* flags."""
        return {}

    def handle(self, msg: can.Message) -> tuple[str, dict[str, Any]] | None:
        """Decode and act on one frame; returns what it was (None for a bad frame)."""
        raise NotImplementedError

    def start(self) -> None:
        raise NotImplementedError

    def lockstep(self) -> None:
        raise NotImplementedError

    def realtime(self) -> None:
        raise NotImplementedError

    def idle_error(self, quiet_s: float) -> str | None:
        """Why to give up after `quiet_s` seconds without a frame from the runner (None: go on)."""
        return None

    # -- frames out ---------------------------------------------------------------------------
    def send(self, name: str, **signals: Any) -> None:
        try:
            self.bus.send(wire.encode(name, **signals))
        except BUS_GONE as exc:
            raise RunFailed(f"the bus is gone ({type(exc).__name__}: {exc})") from None
        self.sent[name] += 1

    def receive(self, timeout: float) -> can.Message | None:
        try:
            return self.bus.recv(timeout)
        except BUS_GONE as exc:
            raise RunFailed(f"the bus is gone ({type(exc).__name__}: {exc})") from None

    def heartbeat(self, force: bool = False) -> None:
        now = time.monotonic()
        if not force and now < self._next_hb:
            return
        self._next_hb = now + self.heartbeat_s
        self.send(self.status_message, State=self.state, Counter=self._hb_counter,
                  **self.status_signals(), **self.err)
        self._hb_counter = (self._hb_counter + 1) & 0xFF
        for key in self.cleared_errors:
            self.err[key] = 0

    def set_state(self, state: int) -> None:
        if state != self.state:
            self.state = state
            self.heartbeat(force=True)

    # -- frames in ----------------------------------------------------------------------------
    def decode(self, msg: can.Message) -> tuple[str, dict[str, Any]] | None:
        """(name, signals) of a frame; None for one that does not decode, counted in bad_frames,
        and as a bad input (its statistic and Err flag) when it has an input's id."""
        try:
            return wire.decode(msg)
        except wire.WireError:
            self.stats["bad_frames"] += 1
            if msg.arbitration_id in self._input_ids:
                self.stats[self.bad_input_stat] += 1
                self.err[self.bad_input_err] = 1
            return None

    def runner_control(self, sig: dict[str, Any]) -> None:
        """A HilControl frame: STOP ends the run loop, START (for this clock) starts the run."""
        self._last_runner_frame = time.monotonic()
        if sig["Command"] == wire.CMD_STOP:
            self._stop = True
        elif sig["Command"] == wire.CMD_START and self.state == self.idle_state:
            if sig["Clock"] != wire.CLOCKS[self.clock]:
                self.set_state(self.fault_state)
                raise RunFailed(f"START for another clock ({sig['Clock']}); "
                                   f"this {self.role} runs {self.clock}")
            self.start()

    def poll(self, timeout: float) -> tuple[str, dict[str, Any]] | None:
        """Receive one frame (or time out) and handle it, keeping the heartbeat and the guards
        going: the guards run on every pass, also while frames keep coming."""
        self.heartbeat()
        msg = self.receive(timeout)
        got = None if msg is None else self.handle(msg)
        self.guards()
        return got

    def wait_until(self, deadline: float) -> None:
        """Handle frames until `deadline` (time.monotonic), or a stop: asleep in `recv`, then
        spinning over the last SPIN_S, since a sleep wakes late by the scheduler's latency and a
        spin does not."""
        while not self._stop:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                return
            if remaining < SPIN_S:
                while time.monotonic() < deadline:
                    pass
                return
            self.poll(remaining - SPIN_S)

    def drain(self) -> None:
        """Handle every frame already received, without waiting (bad frames included: they are
        counted and skipped, and the draining goes on)."""
        self.heartbeat()
        while (msg := self.receive(0.0)) is not None:
            self.handle(msg)
        self.guards()

    def guards(self) -> None:
        if os.getppid() != self._parent:
            raise RunFailed("parent process exited")
        if self.run_for is not None and time.monotonic() - self._started_at > self.run_for:
            self._stop = True
        why = self.idle_error(time.monotonic() - self._last_runner_frame)
        if why is not None:
            raise RunFailed(why)

    # -- the main loop --------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        self._started_at = time.monotonic()
        self.heartbeat(force=True)
        if self.autostart:
            self.start()
        clocked = self.lockstep if self.clock == "lockstep" else self.realtime
        while not self._stop:
            if self.state in self.active_states:
                clocked()
            else:
                self.poll(0.02)
        self.heartbeat(force=True)
        self.stats["frames_sent"] = dict(self.sent)
        return self.stats
