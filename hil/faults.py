"""The fault campaign: real-time HIL runs of PID on the ditch, each with one fault injected from
outside the code under test, and what the log says happened.

A fault is injected by signals to a process (kill, stop for a while, kill and start again), by
killing the bus server, or by the gateway process hil/injector.py, which sits between the plant's
bus and the firmware's (they then run on two python-can-remote servers). The firmware and the
plant are the ones every run uses.

Each run is judged from its CAN log and the processes' statistics:
  detected     the first period, from the injection on, in which anything says so: the plant's
               truth (a late command, coasting), a heartbeat's error bits or FAULT state, a frame the
               runner's decoder refused, or the runner failing the run;
  declared     the first of those that is a fault and not only a late period: the plant's
               watchdog, a heartbeat's error bits other than ErrLateCommand, ErrDeadlineMiss and
               ErrOverrun, a FAULT state, a refused frame, the runner failing the run;
  safe state   for the faults after which the loop cannot go on: the periods from the declaration
               until the motors are at 0 V or coasting (the plant's truth), or until the runner
               stopped everything;
  accounted    every frame one process sent was logged by the runner or received by the gateway,
               and the gateway's counts add up (received = forwarded + dropped + still held;
               logged = forwarded + duplicated + injected).
"""
from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from plant_emulator.params import load_params

from .bus import wire
from .bus.server import BusServer, stop_process
from .errors import RunFailed
from .logdecode import log_frames
from .runner import Child, HilOptions, Reaper, run_hil
from .scenario import make_scenario

DURATION_S = 2.4             # each run: 120 periods at 20 ms
AT_PERIOD = 40               # the fault from here on
FEEDBACK = ("EncoderFeedback", "CurrentFeedback")
LATE = "late command or period"
# Heartbeat bits that say a period was late, not that anything was refused or is unsafe.
TIMING_ERRORS = ("ErrLateCommand", "ErrDeadlineMiss", "ErrOverrun")


@dataclass(frozen=True)
class Fault:
    name: str
    how: str                                 # "signal", "server" or "inject"
    target: str = ""                         # signal: plant_emulator | firmware
    action: str = ""                         # signal: kill | stop | restart
    stop_ms: int = 0
    inject: tuple[str, ...] = ()             # hil.injector options
    safe_state: bool = False                 # the loop cannot go on: a safe state applies


def _catalogue() -> tuple[Fault, ...]:
    faults = [Fault("bus server killed", "server", safe_state=True)]
    for proc in ("plant_emulator", "firmware"):
        short = "plant" if proc == "plant_emulator" else "firmware"
        faults.append(Fault(f"{short} killed", "signal", proc, "kill", safe_state=True))
        faults += [Fault(f"{short} stopped {ms} ms", "signal", proc, "stop", ms, safe_state=ms >= 300)
                   for ms in (50, 300, 2000)]
        faults.append(Fault(f"{short} restarted", "signal", proc, "restart", safe_state=True))
    faults += [Fault(f"{pct} % frames dropped", "inject", inject=("--fault", "drop", "--rate", str(pct / 100)),
                     safe_state=pct >= 50) for pct in (1, 10, 50)]
    faults += [Fault(f"frames delayed {n} period{'s' if n > 1 else ''}", "inject",
                     inject=("--fault", "delay", "--delay-periods", str(n)), safe_state=n >= 3) for n in (1, 3)]
    faults += [Fault("frames duplicated", "inject", inject=("--fault", "duplicate")),
               Fault("frames reordered", "inject", inject=("--fault", "reorder")),
               Fault("forged command, stale counter", "inject", inject=("--fault", "forge-stale")),
               Fault("forged command, future StepIndex", "inject", inject=("--fault", "forge-future")),
               Fault("forged command, foreign mode", "inject", inject=("--fault", "forge-mode")),
               Fault("flood of valid-id junk", "inject", inject=("--fault", "flood-junk", "--periods", "25")),
               Fault("flood of unknown ids", "inject", inject=("--fault", "flood-unknown", "--periods", "25")),
               Fault("encoder stuck", "inject", inject=("--fault", "encoder-stuck"), safe_state=True),
               Fault("encoder jump", "inject", inject=("--fault", "encoder-jump", "--periods", "1"),
                     safe_state=True),
               Fault("ADC stuck at 0", "inject", inject=("--fault", "adc-zero"), safe_state=True),
               Fault("ADC stuck at full scale", "inject", inject=("--fault", "adc-full"), safe_state=True),
               # Added to the sensor's own noise: sqrt(1 + 99) = 10 times its standard deviation.
               Fault("ADC noise x10", "inject", safe_state=True, inject=(
                   "--fault", "adc-noise", "--adc-noise", f"{load_params().current_adc_noise * math.sqrt(99):.3f}")),
               Fault("NaN and inf in a float", "inject", inject=("--fault", "nan"))]
    return tuple(faults)


CATALOGUE = _catalogue()


def run_fault(fault: Fault, work: Path) -> dict[str, Any]:
    """One run with `fault`; its table row."""
    work.mkdir(parents=True, exist_ok=True)
    sc = make_scenario("pid", duration=DURATION_S)
    # The campaign's own processes (servers, gateway, restarted nodes) die with it, however it
    # dies, as a run's do (hil/reaper.py); the run's own are its runner's.
    reaper = Reaper(None)
    plant_server = BusServer()
    fw_server = injector = None
    started: dict[str, Child] = {}
    restarted: list[subprocess.Popen[bytes]] = []
    timers: list[threading.Timer] = []
    fired = threading.Event()
    error = None
    try:
        plant_server.start(on_spawn=reaper.watch)
        if fault.how == "inject":
            fw_server = BusServer().start(on_spawn=reaper.watch)
            with open(work / "injector.stderr", "wb") as err:
                injector = subprocess.Popen(
                    [sys.executable, "-m", "hil.injector", "--plant-bus", plant_server.url, "--firmware-bus",
                     fw_server.url, "--at", str(AT_PERIOD), "--ts", str(sc.ts),
                     "--stats", str(work / "injector.json"), *fault.inject],
                    stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=err, start_new_session=True)
            reaper.watch(injector)
            assert injector.stdout is not None
            if injector.stdout.readline().strip() != b"ready":      # its buses are open
                raise RunFailed(f"the fault injector did not start: {(work / 'injector.stderr').read_text()}")

        def on_started(children: list[Child]) -> None:
            started.update({c.name: c for c in children})

        def progress(k: int, n: int) -> None:
            if k < AT_PERIOD or fired.is_set() or fault.how == "inject":
                return
            fired.set()
            if fault.how == "server":
                assert plant_server.proc is not None       # started, or start() raised
                os.killpg(plant_server.proc.pid, signal.SIGKILL)
                return
            proc = started[fault.target].proc
            if fault.action in ("kill", "restart"):
                os.killpg(proc.pid, signal.SIGKILL)
                if fault.action == "restart":
                    restarted.append(_restart(started[fault.target], work))
                    reaper.watch(restarted[-1])
            else:
                os.killpg(proc.pid, signal.SIGSTOP)
                t = threading.Timer(fault.stop_ms / 1000, _cont, (proc.pid,))
                timers.append(t)
                t.start()

        opts = HilOptions(clock="realtime", server=plant_server, on_started=on_started, progress=progress,
                          firmware_bus=fw_server.config if fw_server is not None else None)
        try:
            run_hil(sc, opts, workdir=work / "run")
        except RunFailed as exc:
            error = str(exc).splitlines()[0].split("; its stderr")[0]
    finally:
        for t in timers:
            t.join()
        restarted_idle = [_alive_after(p) for p in restarted]
        for p in restarted:
            stop_process(p)
        stop_process(injector)
        if fw_server is not None:
            fw_server.stop()
        plant_server.stop()             # a server that never started stops as a no-op
        reaper.release()
    return judge(fault, work, error, restarted_idle)


def _cont(pid: int) -> None:
    try:
        os.killpg(pid, signal.SIGCONT)
    except ProcessLookupError:
        pass


def _restart(child: Child, work: Path) -> subprocess.Popen[bytes]:
    """The same command again (without its statistics file): a board reset. It boots IDLE and
    waits for a START that never comes."""
    cmd = [str(a) for a in child.proc.args]        # type: ignore[union-attr]  # start_child's list
    i = cmd.index("--stats")
    del cmd[i:i + 2]
    with open(work / f"{child.name}.restarted.stderr", "wb") as err:
        return subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err,
                                start_new_session=True)


def _alive_after(proc: subprocess.Popen[bytes], seconds: float = 0.5) -> bool:
    time.sleep(seconds)
    return proc.poll() is None


# -- judging a run from its log -------------------------------------------------------------------
def _log_events(log: Path) -> tuple[list[tuple[int, str]], dict[int, tuple[float, float, bool]], Counter[str]]:
    """(period, what) of every flag in the log, the truth per period (va_l, va_r, coasting),
    and the frames per id."""
    events: list[tuple[int, str]] = []
    truth: dict[int, tuple[float, float, bool]] = {}
    frames: Counter[str] = Counter()
    period = 0
    coasting = late = False
    if not log.exists():
        return events, truth, frames
    for msg, decoded in log_frames(log):
        frames[wire.id_key(msg.arbitration_id)] += 1
        if isinstance(decoded, str):
            events.append((period, f"runner refused a frame ({decoded})"))
            continue
        name, sig = decoded
        if name == "TruthIndex" and not sig["Final"]:
            period = sig["StepIndex"]
            coasting, late = bool(sig["Coasting"]), bool(sig["LateCommand"])
            if late:
                events.append((period, LATE))
            if coasting:
                events.append((period, "plant: coasting (watchdog)"))
        elif name == "TruthVoltage":
            truth[period] = (sig["Left"], sig["Right"], coasting)
        elif name in ("PlantStatus", "FirmwareStatus"):
            # A status frame comes before the truth of the period it was sent in.
            who = "plant" if name == "PlantStatus" else "firmware"
            errs = [k for k, v in sig.items() if k.startswith("Err") and v]
            if errs:
                timing = all(e in TIMING_ERRORS for e in errs)
                events.append((period + 1, LATE if timing else f"{who}: {', '.join(errs)}"))
            elif name == "FirmwareStatus" and sig["State"] == wire.FW_FAULT:
                events.append((period + 1, "firmware: FAULT"))
    return events, truth, frames


def judge(fault: Fault, work: Path, error: str | None, restarted_alive: list[bool]) -> dict[str, Any]:
    events, truth, logged = _log_events(work / "run" / "hil.blf")
    last = max(truth) if truth else AT_PERIOD
    after = [(p, what) for p, what in events if p >= AT_PERIOD]
    if error is not None:
        after.append((last, f"runner: {error}"))
    detected_at, by = after[0] if after else (None, "")
    declared = [(p, what) for p, what in after if what != LATE]
    declared_at, declared_by = declared[0] if declared else (None, "")
    row: dict[str, Any] = {"fault": fault.name, "injected_at_period": AT_PERIOD,
                           "detected": detected_at is not None,
                           "detected_after_periods": None if detected_at is None else detected_at - AT_PERIOD,
                           "detected_by": by,
                           "declared_after_periods": None if declared_at is None else declared_at - AT_PERIOD,
                           "declared_by": declared_by,
                           "outcome": f"failed: {error}" if error else "completed"}
    if fault.safe_state:
        safe_at = next((p for p in sorted(truth) if declared_at is not None and p >= declared_at
                        and (truth[p][2] or (truth[p][0] == 0.0 and truth[p][1] == 0.0))), None)
        if safe_at is not None and declared_at is not None:
            row["safe_state_after_periods"] = safe_at - declared_at
            row["safe_state"] = "coasting" if truth[safe_at][2] else "0 V"
        elif error is not None:
            row["safe_state_after_periods"] = 0
            row["safe_state"] = "stopped by the runner"
        else:
            row["safe_state_after_periods"], row["safe_state"] = None, "not reached"
    if fault.action == "restart":
        row["restarted_stayed_idle"] = all(restarted_alive)
    row["frames_accounted"] = account(work, logged)
    return row


def _stats(path: Path) -> dict[str, Any] | None:
    try:
        doc: dict[str, Any] = json.loads(path.read_text())
        return doc
    except (OSError, ValueError):
        return None


def account(work: Path, logged: Counter[str]) -> str:
    """'yes', or what does not add up; 'n/a' parts for a process that was killed (no counts)."""
    plant = _stats(work / "run" / "plant_emulator.stats.json")
    fw = _stats(work / "run" / "firmware.stats.json")
    inj = _stats(work / "injector.json")
    problems: list[str] = []
    missing = [name for name, doc in (("plant", plant), ("firmware", fw)) if not doc or "frames_sent" not in doc]
    if plant and "frames_sent" in plant:
        for name, n in plant["frames_sent"].items():
            forged = 0 if inj is None else inj["injected"].get(f"to_plant:{name}", 0)
            if logged[name] != n + forged:
                problems.append(f"{name}: plant sent {n}, gateway injected {forged}, log {logged[name]}")
            if inj is not None and name in FEEDBACK and inj["received"].get(f"to_firmware:{name}", 0) != n:
                problems.append(f"{name}: plant sent {n}, gateway got {inj['received'].get(f'to_firmware:{name}', 0)}")
    if fw and "frames_sent" in fw:
        for name, n in fw["frames_sent"].items():
            if inj is None:
                if logged[name] != n:
                    problems.append(f"{name}: firmware sent {n}, log {logged[name]}")
                continue
            c = {k: inj[k].get(f"to_plant:{name}", 0) for k in ("received", "forwarded", "dropped",
                                                                 "duplicated", "injected", "held")}
            if c["received"] != n:
                problems.append(f"{name}: firmware sent {n}, gateway got {c['received']}")
            if c["received"] != c["forwarded"] + c["dropped"] + c["held"]:
                problems.append(f"{name}: gateway received {c['received']}, passed on {c['forwarded']}, "
                                f"dropped {c['dropped']}, still held {c['held']}")
            if logged[name] != c["forwarded"] + c["duplicated"] + c["injected"]:
                problems.append(f"{name}: log {logged[name]}, gateway sent "
                                f"{c['forwarded'] + c['duplicated'] + c['injected']}")
    if problems:
        return "no: " + "; ".join(problems[:3])
    return "yes" + (f" (no counts from {' and '.join(missing)}: the run failed)" if missing else "")


def run_campaign(out: Path, faults: tuple[Fault, ...] = CATALOGUE,
                 progress: Callable[[dict[str, Any]], None] | None = None) -> list[dict[str, Any]]:
    rows = []
    for i, fault in enumerate(faults):
        row = run_fault(fault, out / f"{i:02d}-{fault.name.replace(' ', '-').replace('%', 'pct')}")
        rows.append(row)
        if progress is not None:
            progress(row)
    return rows
