"""HIL runs: the plant and the firmware as separate OS processes talking CAN (hil/bus/x80hil.dbc).

One run: write what the two processes load (hil/flash.py: the firmware image and the plant
setup), start python-can-remote's server on 127.0.0.1 (unless -i/-c name a bus), open the
runner's bus and record every frame (python-can Notifier -> can.Logger, .blf by default), start
`python -m plant_emulator --setup ...` and `python -m firmware --image ...` (or the host node of
a host-side controller, e.g. `python -m tools.mpc_qp`) in their own process groups, wait for both
heartbeats, send START, clock the run (lockstep: a Step frame once both commands of a period are
in; realtime: wait for the plant's wall clock), send STOP and stop everything it started, also
on Ctrl-C, on an error or when a process dies. Then read the log back with can.LogReader, decode
it through the DBC into the same RunRecord as an offline run (hil/logdecode.py).
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from .bus import wire
from .bus.config import BusConfig, open_bus, shutdown_bus
from .bus.server import BusServer, stop_process
from .controllers import CONTROLLERS
from .errors import InputError, RunFailed
from .flash import IMAGE_DIR, PLANT_SETUP, write_bundle
from .logdecode import decode_log, firmware_summary, plant_summary
from .record import FAULT_TEXT, RunRecord, fault_text
from .scenario import Scenario

STARTUP_TIMEOUT_S = 60.0      # process start-up: imports on a loaded machine
STEP_TIMEOUT_S = 10.0         # lockstep: no progress (the next step's commands) for this long fails
REALTIME_SLACK_S = 10.0       # realtime: the run's duration plus this and the run fails
LOG_FORMATS = ("blf", "asc", "log")
STDERR_TAIL_LINES = 20        # of a failed child's stderr, shown to the user


class HilError(RunFailed):
    """A HIL run that failed: the message says which process or frame and why."""


# -- recording ----------------------------------------------------------------------------------
class Recorder(can.Listener):
    """Every frame the runner sees or sends goes through here: into the log, counted per id."""

    def __init__(self, writer: can.Listener):
        self.writer: can.Listener | None = writer
        self.error: Exception | None = None
        self.lock = threading.Lock()
        self.counts: Counter[int] = Counter()

    def on_message_received(self, msg: can.Message) -> None:
        with self.lock:
            if self.writer is None:
                return
            self.writer.on_message_received(msg)
            self.counts[msg.arbitration_id] += 1

    def on_error(self, exc: Exception) -> None:
        """The bus failed under the Notifier (the server killed): kept, not a thread traceback;
        the runner's own liveness checks end the run. The pause keeps the Notifier's retries
        from spinning until then."""
        self.error = exc
        time.sleep(0.05)

    def stop(self) -> None:
        """Close the log (the Notifier's stop calls this too: idempotent)."""
        with self.lock:
            if self.writer is not None:
                self.writer.stop()
                self.writer = None


@dataclass
class Child:
    name: str
    proc: subprocess.Popen[bytes]
    stderr_path: Path
    stats_path: Path

    def tail(self, lines: int = STDERR_TAIL_LINES) -> str:
        """The end of the child's stderr (a traceback, or its one-line error)."""
        try:
            text = self.stderr_path.read_text(errors="replace").strip()
        except OSError:
            return ""
        return "\n".join(text.splitlines()[-lines:])

    def stats(self) -> dict[str, Any]:
        try:
            doc: dict[str, Any] = json.loads(self.stats_path.read_text())
            return doc
        except (OSError, ValueError):
            return {}

    def failure(self, code: int | None, where: str) -> HilError:
        tail = self.tail()
        return HilError(f"{self.name} process exited with code {code} {where}"
                        + (f"; its stderr:\n{tail}" if tail else ""))


@dataclass
class HilResult:
    record: RunRecord
    hil: dict[str, Any]
    log_path: Path | None                          # None: the log is in log_data
    counted: dict[str, int] = field(default_factory=dict)   # frames the runner counted, by name
    log_data: bytes | None = None                  # the log, when run_hil's own folder is gone

    @property
    def log_name(self) -> str:
        name: str = self.hil["log"]
        return name

    def write_log(self, path: Path) -> None:
        if self.log_path is not None:
            shutil.copyfile(self.log_path, path)
        else:
            assert self.log_data is not None
            Path(path).write_bytes(self.log_data)


@dataclass(frozen=True)
class HilOptions:
    """How one HIL run is carried out (the scenario says what runs)."""
    clock: str = "lockstep"
    bus: BusConfig | None = None                   # None: a server of the run's own (or `server`)
    log_format: str = "blf"
    server: BusServer | None = None                # a running server to use instead of a new one
    progress: Callable[[int, int], None] | None = None
    on_started: Callable[[list[Child]], None] | None = None   # for tests: the children, once started
    cancel: threading.Event | None = None          # set: the run stops (HilError) with all it started
    firmware_bus: BusConfig | None = None          # the firmware on a bus of its own (a gateway between)


def start_child(name: str, module: str, inputs: list[str], bus: BusConfig, clock: str,
                workdir: Path) -> Child:
    stderr_path = workdir / f"{name}.stderr"
    stats_path = workdir / f"{name}.stats.json"
    cmd = [sys.executable, "-m", module, *bus.cli_args(), *inputs, "--clock", clock,
           "--stats", str(stats_path)]
    with open(stderr_path, "wb") as err:
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                stderr=err, start_new_session=True)
    return Child(name, proc, stderr_path, stats_path)


def _guarded(fn: Callable[..., Any], *args: Any, **kw: Any) -> None:
    try:
        fn(*args, **kw)
    except Exception as exc:  # noqa: BLE001 - cleanup goes on; say what failed
        print(f"x80hil: cleanup: {getattr(fn, '__qualname__', fn)}: {exc}", file=sys.stderr)


def _check_alive(children: list[Child], where: str) -> None:
    for c in children:
        rc = c.proc.poll()
        if rc is not None:
            raise c.failure(rc, where)


def check_run(sc: Scenario, opts: HilOptions) -> None:
    """Bad input fails before anything starts."""
    if opts.clock not in wire.CLOCKS:
        raise InputError(f"unknown clock {opts.clock!r}; choose from {', '.join(wire.CLOCKS)}")
    if opts.log_format not in LOG_FORMATS:
        raise InputError(f"unknown log format {opts.log_format!r}; choose from {', '.join(LOG_FORMATS)}")
    if sc.n_steps >= wire.TRUTH_STEP_LIMIT:
        raise InputError(f"duration {sc.duration:g} s is too long for the wire "
                         f"(at most {wire.TRUTH_STEP_LIMIT - 1} periods)")


class Reaper:
    """`python -m hil.reaper`, told the process group of every process the run starts: if this
    process dies however it dies (SIGKILL included), the reaper kills them and removes the
    run's scratch folder; `release` when the run ended normally."""

    def __init__(self, remove: Path | None):
        cmd = [sys.executable, "-m", "hil.reaper", *(["--remove", str(remove)] if remove else [])]
        self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL, start_new_session=True, text=True)

    def watch(self, proc: subprocess.Popen[bytes] | None) -> None:
        if proc is not None and self.proc.stdin is not None:
            self.proc.stdin.write(f"pgid {proc.pid}\n")
            self.proc.stdin.flush()

    def forget(self, proc: subprocess.Popen[bytes] | None) -> None:
        """A group that was stopped and reaped: its id may be reused, never kill it later."""
        if proc is not None and self.proc.stdin is not None:
            try:
                self.proc.stdin.write(f"forget {proc.pid}\n")
                self.proc.stdin.flush()
            except OSError:
                pass

    def release(self) -> None:
        if self.proc.stdin is not None:
            try:
                self.proc.stdin.write("release\n")
                self.proc.stdin.close()
            except OSError:
                pass
        try:
            self.proc.wait(5.0)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def run_hil(sc: Scenario, opts: HilOptions = HilOptions(), workdir: str | Path | None = None) -> HilResult:
    """One HIL run. The bundle, the log and the processes' scratch files go to `workdir`; when
    None, to a temporary folder that is removed before this returns or raises (the log is then
    in the result's `log_data`, `log_path` None), or by the run's reaper if this process is
    killed."""
    check_run(sc, opts)
    if workdir is not None:
        reaper = Reaper(None)
        try:
            return _run_in(Path(workdir), sc, opts, reaper)
        finally:
            reaper.release()
    work = Path(tempfile.mkdtemp(prefix="x80hil-"))
    reaper = Reaper(work)
    try:
        res = _run_in(work, sc, opts, reaper)
        assert res.log_path is not None
        res.log_data, res.log_path = res.log_path.read_bytes(), None
        return res
    finally:
        shutil.rmtree(work, ignore_errors=True)
        reaper.release()


def _run_in(work: Path, sc: Scenario, opts: HilOptions, reaper: Reaper) -> HilResult:
    clock, cancel = opts.clock, opts.cancel
    bundle = work / "flash"
    write_bundle(sc, bundle)
    log_path = work / f"hil.{opts.log_format}"
    server, own_server = opts.server, None
    bus = notifier = None
    recorder: Recorder | None = None
    children: list[Child] = []
    faults: list[dict[str, Any]] = []
    t_run = t_done = 0.0
    try:
        bus_cfg = opts.bus
        if bus_cfg is None:
            if server is None:
                server = own_server = BusServer().start(on_spawn=reaper.watch)
            bus_cfg = server.config
        bus = open_bus(bus_cfg)
        recorder = Recorder(can.Logger(str(log_path)))
        reader = can.BufferedReader()
        notifier = can.Notifier(bus, [recorder, reader], timeout=0.05)
        rec_ = recorder

        def send(name: str, **signals: Any) -> None:
            msg = wire.encode(name, **signals)
            msg.timestamp = time.time()
            bus.send(msg)
            rec_.on_message_received(msg)      # our own frames are not echoed: log them

        for name, module, inputs, child_bus in (
                ("plant_emulator", "plant_emulator", ["--setup", str(bundle / PLANT_SETUP)], bus_cfg),
                ("firmware", CONTROLLERS[sc.controller].node_module, ["--image", str(bundle / IMAGE_DIR)],
                 opts.firmware_bus or bus_cfg)):
            children.append(start_child(name, module, inputs, child_bus, clock, work))
            reaper.watch(children[-1].proc)
        if opts.on_started is not None:
            opts.on_started(children)
        # Both heartbeats.
        seen: set[str] = set()
        both = {"plant", "firmware"}
        hb_ids = {wire.frame_id("PlantStatus"): "plant", wire.frame_id("FirmwareStatus"): "firmware"}
        deadline = time.monotonic() + STARTUP_TIMEOUT_S
        while seen != both:
            msg = _next_frame(reader, children, server, cancel, "before its first heartbeat")
            if msg is not None and msg.arbitration_id in hb_ids:
                seen.add(hb_ids[msg.arbitration_id])
            if seen != both and time.monotonic() > deadline:
                missing = ", ".join(sorted(both - seen))
                raise HilError(f"no heartbeat from {missing} within {STARTUP_TIMEOUT_S:g} s")
        t_run = time.monotonic()
        send("HilControl", Command=wire.CMD_START, Clock=wire.CLOCKS[clock], Counter=0)
        n = sc.n_steps
        if clock == "lockstep":
            _clock_lockstep(reader, send, children, n, opts.progress, server, cancel, faults=faults)
        else:
            _wait_realtime(reader, children, n, sc.ts, opts.progress, server, cancel, faults=faults)
        t_done = time.monotonic()
        send("HilControl", Command=wire.CMD_STOP, Clock=wire.CLOCKS[clock], Counter=1)
        codes: dict[str, int | None] = {}
        for c in children:
            try:
                codes[c.name] = c.proc.wait(10.0)
            except subprocess.TimeoutExpired:
                codes[c.name] = stop_process(c.proc)
        for c in children:
            if codes[c.name] != 0:
                raise c.failure(codes[c.name], "after the run")
        time.sleep(0.05)                            # the processes' last heartbeats
    finally:
        # Every step guarded: a failure in one must not leave the others' processes running.
        for c in children:
            _guarded(stop_process, c.proc)
            reaper.forget(c.proc)
        if notifier is not None:
            _guarded(notifier.stop, timeout=2.0)
        if recorder is not None:
            _guarded(recorder.stop)
        shutdown_bus(bus)
        if own_server is not None:
            _guarded(own_server.stop)
            reaper.forget(own_server.proc)
    counted = {wire.id_key(i): c for i, c in sorted(recorder.counts.items())}
    stats = {c.name: c.stats() for c in children}
    rec, logdoc = decode_log(log_path, sc, stats.get("firmware", {}))
    plant_stats, fw_stats = stats.get("plant_emulator", {}), stats.get("firmware", {})
    rec.meta.update({"transport": "can", "clock": clock,
                     "bus": {"interface": bus_cfg.interface, "channel": bus_cfg.channel},
                     # What disturbed the closed loop: a run with any of these is not the clean run
                     # its scenario describes (the summary line says so).
                     "disturbances": {"late_command_periods": logdoc["late_command_periods"],
                                      "coasting_periods": logdoc["coasting_periods"],
                                      "deadline_misses": fw_stats.get("deadline_misses"),
                                      "missed_feedback": fw_stats.get("missed_feedback"),
                                      "rejected_commands": sum(plant_stats.get(key, 0) for key in (
                                          "bad_commands", "stale_commands", "future_commands",
                                          "foreign_mode_commands")),
                                      "rejected_feedback": fw_stats.get("bad_feedback")},
                     "faults": faults})
    sup = fw_stats.get("supervisor_fault")
    for f in faults:
        if sup is not None:
            f["step_index"] = sup["step_index"]    # the period the supervisor latched at
    wall = t_done - t_run
    hil = {
        "clock": clock,
        "bus": {"interface": bus_cfg.interface, "channel": bus_cfg.channel, "kwargs": bus_cfg.kwargs},
        "log": log_path.name,
        "wall_time_s": wall,
        "sim_time_s": n * sc.ts,
        "speed_vs_realtime": n * sc.ts / wall if wall > 0 else None,
        **logdoc,
        "frames_counted_by_runner": counted,
        # Every frame, foreign and undecodable ones included (the log holds what the bus carried).
        "log_has_every_counted_frame": logdoc.pop("frames_by_id") == counted,
        "firmware": firmware_summary(stats.get("firmware", {}), sc.ts),
        "plant": plant_summary(stats.get("plant_emulator", {}), sc.ts),
        "image_sha256": stats.get("firmware", {}).get("image_sha256"),
        "exit_codes": codes,
    }
    return HilResult(rec, hil, log_path, counted)


def _check_cancel(cancel: threading.Event | None) -> None:
    if cancel is not None and cancel.is_set():
        raise HilError("run cancelled")


def _next_frame(reader: can.BufferedReader, children: list[Child], server: BusServer | None,
                cancel: threading.Event | None, where: str) -> can.Message | None:
    """One pass of a runner loop: the cancel event, both processes and the bus server are checked
    on every pass (a process can keep sending while the run makes no progress), then the next
    frame, or None after 50 ms."""
    _check_cancel(cancel)
    _check_alive(children, where)
    if server is not None and not server.alive():
        raise HilError("the bus server exited")
    msg = reader.get_message(0.05)
    if msg is not None and msg.arbitration_id == _CONTROL_ID:
        # The runner's own frames are not echoed back: this one came from another sender.
        try:
            command = wire.decode(msg)[1]["Command"]
        except wire.WireError:
            command = None
        if command == wire.CMD_STOP:
            raise HilError(f"a HilControl STOP frame from another sender on the bus stopped the run {where}")
    return msg


_CONTROL_ID = wire.frame_id("HilControl")


def _truth_index(msg: can.Message | None, truth_id: int) -> dict[str, Any] | None:
    """The signals of a TruthIndex frame (`Final` set: the plant's run is over); None for any
    other frame or one that does not decode."""
    if msg is None or msg.arbitration_id != truth_id:
        return None
    try:
        return wire.decode(msg)[1]
    except wire.WireError:
        return None


def _firmware_fault(msg: can.Message | None, status_id: int) -> list[str] | None:
    """The error bits (FAULT_TEXT's keys) of a FirmwareStatus frame saying FAULT; else None."""
    if msg is None or msg.arbitration_id != status_id:
        return None
    try:
        _, sig = wire.decode(msg)
    except wire.WireError:
        return None
    if sig["State"] != wire.FW_FAULT:
        return None
    return [key for key in FAULT_TEXT if sig.get(key)]


def _clock_lockstep(reader: Any, send: Callable[..., None], children: list[Child], n: int,
                    progress: Callable[[int, int], None] | None, server: BusServer | None,
                    cancel: threading.Event | None = None, step_timeout: float | None = None,
                    faults: list[dict[str, Any]] | None = None) -> None:
    """Send Step(k) once both commands answering feedback k are in; return on the plant's final
    truth frame. A firmware fault is appended to `faults`; the run goes on while the faulted
    firmware still answers (its supervisor holds the motors at 0 V) and fails when it cannot
    (stale feedback) or nothing progresses for `step_timeout` seconds, whatever frames keep
    coming."""
    faults = [] if faults is None else faults
    step_timeout = STEP_TIMEOUT_S if step_timeout is None else step_timeout
    cmd_ids = {wire.frame_id(nm): i for i, nm in enumerate(wire.MOTOR_CMD)}
    truth_id, status_id = wire.frame_id("TruthIndex"), wire.frame_id("FirmwareStatus")
    k, have = 0, [False, False]
    last = time.monotonic()
    every = max(1, n // 20)
    while True:
        msg = _next_frame(reader, children, server, cancel, f"at step {k} of {n}")
        now = time.monotonic()
        i = None if msg is None else cmd_ids.get(msg.arbitration_id)
        if i is not None and msg is not None and k < n:
            try:
                _, sig = wire.decode(msg)
            except wire.WireError:
                sig = None
            if sig is not None and sig["StepIndex"] == k & 0xFFFF:
                have[i] = True
                if have[0] and have[1]:
                    send("Step", StepIndex=k, Counter=k & 0xFF)
                    k += 1
                    have = [False, False]
                    last = now
                    if progress is not None and (k % every == 0 or k == n):
                        progress(k, n)
        truth = _truth_index(msg, truth_id)
        if truth is not None and truth["Final"]:
            return
        errors = _firmware_fault(msg, status_id)
        if errors is not None:
            if not faults:
                faults.append({"process": "firmware", "errors": errors, "period": k})
            if "ErrStaleFeedback" in errors or not errors:
                # Nothing answers the plant's feedback any more (also after a supervisor fault,
                # whose zero commands had kept the run going): the run cannot go on.
                raise HilError(f"the firmware faulted ({fault_text(errors)}) at step {k} of {n}")
        if now - last > step_timeout:
            what = (f"no motor commands for step {k}" if k < n
                    else "no final truth frame from the plant after the last step")
            raise HilError(f"{what} within {step_timeout:g} s")


def _wait_realtime(reader: Any, children: list[Child], n: int, ts: float,
                   progress: Callable[[int, int], None] | None, server: BusServer | None,
                   cancel: threading.Event | None = None, slack: float | None = None,
                   faults: list[dict[str, Any]] | None = None) -> None:
    """Wait for the plant's final truth frame, at most the run's duration plus `slack` seconds.
    A firmware fault (its latched stale-feedback fault, or its supervisor's) is appended to
    `faults`: the run goes on with the motors at 0 V or coasting, and its record says it faulted."""
    faults = [] if faults is None else faults
    slack = REALTIME_SLACK_S if slack is None else slack
    truth_id, status_id = wire.frame_id("TruthIndex"), wire.frame_id("FirmwareStatus")
    deadline = time.monotonic() + n * ts + slack
    every = max(1, n // 20)
    k = 0
    while True:
        msg = _next_frame(reader, children, server, cancel, "during the run")
        truth = _truth_index(msg, truth_id)
        if truth is not None:
            if truth["Final"]:
                return
            k = truth["StepIndex"] + 1
            if progress is not None and k % every == 0:
                progress(k, n)
        errors = _firmware_fault(msg, status_id)
        if errors is not None and not faults:
            faults.append({"process": "firmware", "errors": errors, "period": k})
        if time.monotonic() > deadline:
            raise HilError(f"the real-time run did not finish within {n * ts + slack:g} s")
