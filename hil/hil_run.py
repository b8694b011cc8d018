"""HIL runs: the plant and the firmware as separate OS processes talking CAN (hil/x80hil.dbc).

`x80hil hil --controller C [--clock lockstep|realtime] [-i IF -c CH --bus-kwargs JSON] --out DIR`
`x80hil demo [--out DIR]`: every controller of hil.compare.ENTRIES as a HIL run, and the table.

One run: start python-can-remote's server on 127.0.0.1 (unless -i/-c name a bus), open the
runner's bus and record every frame (python-can Notifier -> can.Logger, .blf by default), start
`python -m plant_emulator` and `python -m firmware` in their own process groups, wait for both
heartbeats, send START, clock the run (lockstep: a Step frame once both commands of a period are
in; realtime: wait for the plant's wall clock), send STOP and stop everything it started, also
on Ctrl-C, on an error or when a process dies. Then read the log back with can.LogReader, decode
it through the DBC into the same RunRecord as an offline run (hil.offline.fill_row) and write
run.json, timeseries.csv, figure.png, hil.json and the log, all or nothing.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path

import can
import numpy as np

from firmware.core import CONTROLLERS
from plant_emulator.observe import Sample

from . import compare as cmp
from . import wire
from .bus import (BusConfig, BusConfigError, BusServer, add_bus_args, config_from_args, open_bus,
                  raise_interrupt, shutdown_bus, stop_process)
from .options import RunSpec, add_scenario_args, run_spec_from_args
from .offline import fill_row, run_meta, run_offline
from .record import RunRecord, write_json, write_outputs

STARTUP_TIMEOUT_S = 60.0      # process start-up: imports on a loaded machine
STEP_TIMEOUT_S = 10.0         # lockstep: no progress (the next step's commands) for this long fails
REALTIME_SLACK_S = 10.0       # realtime: the run's duration plus this and the run fails
LOG_FORMATS = ("blf", "asc", "log")

# Which field of each message numbers it, and modulo what (lost / out-of-order counting).
SEQUENCE = {
    "HilControl": ("Counter", 256), "Step": ("Counter", 256),
    "MotorCmdLeft": ("Counter", 256), "MotorCmdRight": ("Counter", 256),
    "EncoderFeedback": ("StepIndex", 2**32), "CurrentFeedback": ("StepIndex", 2**32),
    "TruthIndex": ("Counter", 32),
    "PlantStatus": ("Counter", 256), "FirmwareStatus": ("Counter", 256),
}


class HilError(RuntimeError):
    """A HIL run that failed: the message says which process or frame and why."""


# -- recording ----------------------------------------------------------------------------------
class Recorder(can.Listener):
    """Every frame the runner sees or sends goes through here: into the log, counted per id."""

    def __init__(self, writer: can.Listener):
        self.writer = writer
        self.lock = threading.Lock()
        self.counts: Counter = Counter()

    def on_message_received(self, msg: can.Message) -> None:
        with self.lock:
            if self.writer is None:
                return
            self.writer.on_message_received(msg)
            self.counts[msg.arbitration_id] += 1

    def stop(self) -> None:
        """Close the log (the Notifier's stop calls this too: idempotent)."""
        with self.lock:
            if self.writer is not None:
                self.writer.stop()
                self.writer = None


@dataclass
class Child:
    name: str
    proc: subprocess.Popen
    stderr_path: Path
    stats_path: Path

    def tail(self, n: int = 600) -> str:
        try:
            return self.stderr_path.read_text(errors="replace")[-n:].strip()
        except OSError:
            return ""

    def stats(self) -> dict:
        try:
            return json.loads(self.stats_path.read_text())
        except (OSError, ValueError):
            return {}


@dataclass
class HilResult:
    record: RunRecord
    hil: dict
    log_path: Path | None                          # None: the log is in log_data
    counted: dict = field(default_factory=dict)    # frames the runner counted, by message name
    log_data: bytes | None = None                  # the log, when run_hil's own folder is gone

    @property
    def log_name(self) -> str:
        return self.hil["log"]

    def write_log(self, path) -> None:
        if self.log_path is not None:
            shutil.copyfile(self.log_path, path)
        else:
            Path(path).write_bytes(self.log_data)


def start_child(module: str, spec: RunSpec, bus: BusConfig, clock: str, workdir: Path,
                extra=()) -> Child:
    stderr_path = workdir / f"{module}.stderr"
    stats_path = workdir / f"{module}.stats.json"
    cmd = [sys.executable, "-m", module, *bus.cli_args(), *spec.cli_args(), "--clock", clock,
           "--stats", str(stats_path), *extra]
    with open(stderr_path, "wb") as err:
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                stderr=err, start_new_session=True)
    return Child(module, proc, stderr_path, stats_path)


def _guarded(fn, *args, **kw) -> None:
    try:
        fn(*args, **kw)
    except Exception as exc:  # noqa: BLE001 - cleanup goes on; say what failed
        print(f"x80hil: cleanup: {getattr(fn, '__qualname__', fn)}: {exc}", file=sys.stderr)


def _check_alive(children, where: str) -> None:
    for c in children:
        rc = c.proc.poll()
        if rc is not None:
            tail = c.tail()
            raise HilError(f"{c.name} process exited with code {rc} {where}"
                           + (f": {tail.splitlines()[-1]}" if tail else ""))


def run_hil(spec: RunSpec, clock: str = "lockstep", bus_cfg: BusConfig | None = None,
            log_format: str = "blf", progress=None, server: BusServer | None = None,
            workdir: str | Path | None = None, on_started=None,
            cancel: threading.Event | None = None) -> HilResult:
    """One HIL run. The log and the processes' scratch files go to `workdir`; when None, to a
    temporary folder that is removed before this returns or raises (the log is then in the
    result's `log_data`, `log_path` None). `on_started(children)` is for tests; a set `cancel`
    event stops the run (HilError) and everything it started."""
    if clock not in wire.CLOCKS:
        raise ValueError(f"unknown clock {clock!r}; choose from {', '.join(wire.CLOCKS)}")
    if log_format not in LOG_FORMATS:
        raise ValueError(f"unknown log format {log_format!r}; choose from {', '.join(LOG_FORMATS)}")
    sc = spec.scenario()                               # bad input fails before anything starts
    if sc.n_steps < 1:
        raise ValueError(f"duration {sc.duration:g} s is shorter than one control period "
                         f"({sc.ts:g} s)")
    if sc.n_steps >= wire.TRUTH_STEP_LIMIT:
        raise ValueError(f"duration {sc.duration:g} s is too long for the wire "
                         f"(at most {wire.TRUTH_STEP_LIMIT - 1} periods)")
    wire.database()
    if workdir is not None:
        return _run_in(Path(workdir), spec, sc, clock, bus_cfg, log_format, progress, server,
                       on_started, cancel)
    work = Path(tempfile.mkdtemp(prefix="x80hil-"))
    try:
        res = _run_in(work, spec, sc, clock, bus_cfg, log_format, progress, server, on_started,
                      cancel)
        res.log_data, res.log_path = res.log_path.read_bytes(), None
        return res
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _run_in(work: Path, spec: RunSpec, sc, clock, bus_cfg, log_format, progress, server,
            on_started, cancel) -> HilResult:
    log_path = work / f"hil.{log_format}"
    own_server = None
    bus = notifier = recorder = None
    children: list[Child] = []
    t_run = None
    try:
        if bus_cfg is None:
            if server is None:
                server = own_server = BusServer().start()
            bus_cfg = server.config
        bus = open_bus(bus_cfg)
        recorder = Recorder(can.Logger(str(log_path)))
        reader = can.BufferedReader()
        notifier = can.Notifier(bus, [recorder, reader], timeout=0.05)

        def send(name: str, **signals) -> None:
            msg = wire.encode(name, **signals)
            msg.timestamp = time.time()
            bus.send(msg)
            recorder.on_message_received(msg)      # our own frames are not echoed: log them

        children = [start_child("plant_emulator", spec, bus_cfg, clock, work),
                    start_child("firmware", spec, bus_cfg, clock, work)]
        if on_started is not None:
            on_started(children)
        # Both heartbeats.
        seen, both = set(), {"plant", "firmware"}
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
            _clock_lockstep(reader, send, children, n, progress, server, cancel)
        else:
            _wait_realtime(reader, children, n, sc.ts, progress, server, cancel)
        t_done = time.monotonic()
        send("HilControl", Command=wire.CMD_STOP, Clock=wire.CLOCKS[clock], Counter=1)
        codes = {}
        for c in children:
            try:
                codes[c.name] = c.proc.wait(10.0)
            except subprocess.TimeoutExpired:
                codes[c.name] = stop_process(c.proc)
        bad = {k: v for k, v in codes.items() if v != 0}
        if bad:
            name = next(iter(bad))
            tail = next(c for c in children if c.name == name).tail()
            raise HilError(f"{name} process exited with code {bad[name]} after the run"
                           + (f": {tail.splitlines()[-1]}" if tail else ""))
        time.sleep(0.05)                            # the processes' last heartbeats
    finally:
        # Every step guarded: a failure in one must not leave the others' processes running.
        for c in children:
            _guarded(stop_process, c.proc)
        if notifier is not None:
            _guarded(notifier.stop, timeout=2.0)
        if recorder is not None:
            _guarded(recorder.stop)
        shutdown_bus(bus)
        if own_server is not None:
            _guarded(own_server.stop)
    counted = {(wire.name_of_id(i) or f"0x{i:03x}"): c
               for i, c in sorted(recorder.counts.items())}
    stats = {c.name: c.stats() for c in children}
    rec, logdoc = decode_log(log_path, sc, stats.get("firmware", {}))
    rec.meta.update({"transport": "can", "clock": clock,
                     "bus": {"interface": bus_cfg.interface, "channel": bus_cfg.channel}})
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
        "log_has_every_counted_frame": logdoc["frames"] == counted,
        "firmware": firmware_summary(stats.get("firmware", {}), sc.ts),
        "plant": plant_summary(stats.get("plant_emulator", {}), sc.ts),
        "exit_codes": codes,
    }
    return HilResult(rec, hil, log_path, counted)


def _check_cancel(cancel) -> None:
    if cancel is not None and cancel.is_set():
        raise HilError("run cancelled")


def _next_frame(reader, children, server, cancel, where: str):
    """One pass of a runner loop: the cancel event, both processes and the bus server are checked
    on every pass (a process can keep sending while the run makes no progress), then the next
    frame, or None after 50 ms."""
    _check_cancel(cancel)
    _check_alive(children, where)
    if server is not None and not server.alive():
        raise HilError("the bus server exited")
    return reader.get_message(0.05)


def _truth_index(msg, truth_id: int) -> dict | None:
    """The signals of a TruthIndex frame (`Final` set: the plant's run is over); None for any
    other frame or one that does not decode."""
    if msg is None or msg.arbitration_id != truth_id:
        return None
    try:
        return wire.decode(msg)[1]
    except wire.WireError:
        return None


def _firmware_fault(msg, status_id: int) -> str | None:
    """Why, when `msg` is a FirmwareStatus frame saying FAULT; else None."""
    if msg is None or msg.arbitration_id != status_id:
        return None
    try:
        _, sig = wire.decode(msg)
    except wire.WireError:
        return None
    if sig["State"] != wire.FW_FAULT:
        return None
    why = [text for key, text in (("ErrStaleFeedback", "stale feedback"),
                                  ("ErrBadFeedback", "bad feedback"),
                                  ("ErrDeadlineMiss", "deadline miss")) if sig.get(key)]
    return ", ".join(why) or "no reason given"


def _clock_lockstep(reader, send, children, n, progress, server, cancel=None,
                    step_timeout: float | None = None) -> None:
    """Send Step(k) once both commands answering feedback k are in; return on the plant's final
    truth frame. Fails when the firmware faults (a faulted firmware never answers again) or
    nothing progresses for `step_timeout` seconds, whatever frames keep coming."""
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
        if i is not None and k < n:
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
        fault = _firmware_fault(msg, status_id)
        if fault is not None:
            raise HilError(f"the firmware faulted ({fault}) at step {k} of {n}")
        if now - last > step_timeout:
            what = (f"no motor commands for step {k}" if k < n
                    else "no final truth frame from the plant after the last step")
            raise HilError(f"{what} within {step_timeout:g} s")


def _wait_realtime(reader, children, n, ts, progress, server, cancel=None,
                   slack: float | None = None) -> None:
    """Wait for the plant's final truth frame, at most the run's duration plus `slack` seconds."""
    slack = REALTIME_SLACK_S if slack is None else slack
    truth_id = wire.frame_id("TruthIndex")
    deadline = time.monotonic() + n * ts + slack
    every = max(1, n // 20)
    while True:
        truth = _truth_index(_next_frame(reader, children, server, cancel, "during the run"), truth_id)
        if truth is not None:
            if truth["Final"]:
                return
            if progress is not None and (truth["StepIndex"] + 1) % every == 0:
                progress(truth["StepIndex"] + 1, n)
        if time.monotonic() > deadline:
            raise HilError(f"the real-time run did not finish within {n * ts + slack:g} s")


# -- the log back into a run record -----------------------------------------------------------------
def sequence_stats(values, modulus: int) -> dict:
    """Lost, out-of-order and duplicate frames of a numbered stream (numbering starts at 0)."""
    lost = ooo = dup = 0
    prev = -1
    half = modulus // 2
    for v in values:
        d = (v - prev) % modulus
        if d == 1:
            prev = v
        elif d == 0:
            dup += 1
        elif d < half:
            lost += d - 1
            prev = v
        else:
            ooo += 1
    return {"lost": lost, "out_of_order": ooo, "duplicates": dup}


def read_log(path) -> tuple[dict, dict, list, dict]:
    """(frames per message, sequence numbers per message, truth groups, bad frames, Step frame
    timestamps) of a log."""
    frames: Counter = Counter()
    seqs: dict[str, list] = {k: [] for k in SEQUENCE}
    step_times = []
    groups, current = [], None
    bad: Counter = Counter()
    truth_fields = wire.TRUTH_VALUES
    with can.LogReader(str(path)) as reader:
        for msg in reader:
            try:
                name, sig = wire.decode(msg)
            except wire.WireError as exc:
                bad[str(exc).split(":")[0]] += 1
                continue
            frames[name] += 1
            if name in SEQUENCE:
                seqs[name].append(sig[SEQUENCE[name][0]])
            if name == "Step":
                step_times.append(msg.timestamp)
            if name == "TruthIndex":
                current = {"k": sig["StepIndex"], "final": bool(sig["Final"]),
                           "late": bool(sig["LateCommand"]), "coasting": bool(sig["Coasting"])}
                groups.append(current)
            if name in truth_fields and current is not None:
                for signal_name, key in truth_fields[name]:
                    current[key] = sig[signal_name]
    return dict(frames), seqs, groups, dict(bad), step_times


def record_from_truth(sc, groups) -> tuple[RunRecord, dict]:
    """The run record of a bus run: one row per period from the plant's truth groups, filled by
    the offline runner's own row code."""
    keys = wire.TRUTH_FIELDS
    rows, final = {}, None
    incomplete = 0
    for g in groups:
        if any(key not in g for key in keys):
            incomplete += 1
            continue
        if g["final"]:
            final = g
        else:
            rows[g["k"]] = g
    n = sc.n_steps
    missing = [k for k in range(n) if k not in rows]
    if missing:
        raise HilError(f"the log lacks the plant's truth for {len(missing)} of {n} periods "
                       f"(first: period {missing[0]})")
    if final is None:
        raise HilError("the log lacks the plant's final truth frame")
    rec = RunRecord(n, run_meta(sc))
    m_per_rad, ka, terrain = sc.params.meters_per_motor_radian, sc.params.motor_constant, sc.terrain
    for k in range(n):
        g = rows[k]
        smp = Sample(k * sc.ts + g["t_offset"], g["s"], g["omega"] * m_per_rad, terrain.slope_deg(g["s"]), g["xi"],
                     g["omega"], g["t_mech"])
        fill_row(rec, k, smp, (g["va_l"], g["va_r"]), (g["ia_l"], g["ia_r"]))
    rec.derive(ka)
    rec.meta["final_s_m"] = final["s"]
    rec.meta["truth_precision"] = "float32"
    info = {"late_command_periods": sum(rows[k]["late"] for k in range(n)),
            "coasting_periods": sum(rows[k]["coasting"] for k in range(n)),
            "incomplete_truth_groups": incomplete}
    return rec, info


def decode_log(path, sc, fw_stats: dict) -> tuple[RunRecord, dict]:
    frames, seqs, groups, bad, step_times = read_log(path)
    rec, info = record_from_truth(sc, groups)
    idx, times = fw_stats.get("step_index", []), fw_stats.get("step_time_ns", [])
    for k, ns in zip(idx, times):
        if 0 <= k < rec.n:
            rec.step_time_ns[k] = ns
    sequence = {name: sequence_stats(v, SEQUENCE[name][1]) for name, v in seqs.items() if v}
    return rec, {"frames": frames, "frames_total": sum(frames.values()), "bad_frames": bad,
                 "sequence": sequence,
                 "lost_total": sum(s["lost"] for s in sequence.values()),
                 # lockstep: wall time per period, from the log's Step frame timestamps
                 "step_frame_interval_us": percentiles_us([d * 1e9 for d in np.diff(step_times)])
                 if len(step_times) > 1 else None,
                 "out_of_order_total": sum(s["out_of_order"] for s in sequence.values()),
                 **info}


def percentiles_us(values_ns, absolute: bool = False) -> dict | None:
    if not values_ns:
        return None
    a = np.asarray(values_ns, dtype=float) / 1000.0
    if absolute:
        a = np.abs(a)
    return {"p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)),
            "p99": float(np.percentile(a, 99)), "max": float(a.max()), "n": int(a.size)}


def firmware_summary(st: dict, ts: float) -> dict:
    period = st.get("period_ns", [])
    return {
        "deadline_misses": st.get("deadline_misses"), "stale_faults": st.get("stale_faults"),
        "bad_feedback": st.get("bad_feedback"), "missed_feedback": st.get("missed_feedback"),
        "steps": st.get("steps"),
        "step_time_us": percentiles_us(st.get("step_time_ns", [])),
        "period_jitter_us": percentiles_us([p - ts * 1e9 for p in period], absolute=True),
        "release_lateness_us": percentiles_us(st.get("release_lateness_ns", [])),
        "exit_code": st.get("exit_code"),
    }


def plant_summary(st: dict, ts: float) -> dict:
    late = st.get("tick_lateness_ns", [])
    return {k: st.get(k) for k in ("late_commands", "coast_periods", "watchdog_trips", "bad_commands",
                                   "bad_frames", "repeated_commands", "out_of_order_steps", "overruns", "exit_code")} | {
        "tick_lateness_us": percentiles_us(late),
        "period_jitter_us": percentiles_us(list(np.diff(late)) if len(late) > 1 else [], absolute=True),
    }


# -- command line ----------------------------------------------------------------------------------
def add_parsers(sub) -> None:
    p = sub.add_parser("hil", help="HIL run of one controller: plant and firmware processes over CAN",
                       description="Run one controller with the plant emulator and the firmware as "
                                   "separate processes on a CAN bus; write run.json, timeseries.csv, "
                                   "figure.png, hil.json and the frame log into --out.")
    p.add_argument("--controller", required=True, help=f"one of: {', '.join(CONTROLLERS)}")
    p.add_argument("--out", required=True, help="output folder (created; files replaced whole)")
    _common_args(p)
    p.add_argument("--voltage", type=float, default=None, help="open-loop voltage in V (default 3)")
    p.set_defaults(func=cmd_hil)

    p = sub.add_parser("demo", help="every controller as a HIL run over CAN, and the comparison table",
                       description="HIL runs of every controller (lockstep by default) on one bus; "
                                   "print the comparison table and write compare.md, compare.json, "
                                   "overlay.png and one sub-folder per run.")
    p.add_argument("--out", default="x80hil-demo", help="output folder (default x80hil-demo)")
    p.add_argument("--jobs", type=int, default=2,
                   help="HIL runs at a time, each on its own bus server (default 2; 1 with -i/-c)")
    p.add_argument("--check-offline", action="store_true",
                   help="also run each scenario offline and show both (lockstep HIL = offline)")
    _common_args(p)
    p.set_defaults(func=cmd_demo)
    _add_process_parsers(sub)


def _forward(module: str):
    def run(args) -> int:
        import importlib   # noqa: PLC0415
        return importlib.import_module(f"{module}.__main__").main(args.args)
    return run


def _add_process_parsers(sub) -> None:
    for name, module, what in (("plant", "plant_emulator", "the plant emulator"),
                               ("firmware", "firmware", "the firmware emulator")):
        p = sub.add_parser(name, add_help=False, prefix_chars="\0",
                           help=f"{what} as a bus process (python -m {module}; --help for its options)")
        p.add_argument("args", nargs=argparse.REMAINDER)
        p.set_defaults(func=_forward(module))


def _common_args(p) -> None:
    p.add_argument("--clock", choices=tuple(wire.CLOCKS), default="lockstep",
                   help="lockstep (deterministic, faster than real time) or realtime (wall clock)")
    add_bus_args(p)
    p.add_argument("--log-format", choices=LOG_FORMATS, default="blf",
                   help="python-can log format of the frame log (default blf)")
    add_scenario_args(p)


def _spec(args, controller: str, options: dict | None = None) -> RunSpec:
    spec = run_spec_from_args(args, controller, options or {})
    spec.scenario()     # validate now: a bad terrain or parameter file is one line, before any run
    return spec


def _bus(args) -> BusConfig | None:
    try:
        cfg = config_from_args(args)
    except BusConfigError as exc:
        raise ValueError(str(exc)) from None
    if cfg is not None and cfg.interface == "virtual":
        raise ValueError("-i virtual is a bus inside one process; a HIL run's processes need a shared "
                         "bus: leave -i out (a python-can-remote server) or use -i socketcan")
    return cfg


def _check_out(out) -> None:
    write_outputs(out, {})      # the same checks as the final write, and nothing written


def result_files(res: HilResult, prefix: str = "") -> dict:
    from .commands import run_files   # noqa: PLC0415 - matplotlib only when writing
    files = {f"{prefix}{name}": w for name, w in run_files(res.record).items()}
    files[f"{prefix}hil.json"] = partial(write_json, doc=res.hil)
    files[f"{prefix}{res.log_name}"] = res.write_log
    return files


def _progress(label: str):
    """Progress on stderr: a live step counter on a terminal, nothing in a log file."""
    if not sys.stderr.isatty():
        return None
    t0 = time.monotonic()

    def show(k, n):
        print(f"\r  {label}: step {k}/{n} ({time.monotonic() - t0:.1f} s)", end="", file=sys.stderr,
              flush=True)
    return show


def _end_progress() -> None:
    if sys.stderr.isatty():
        print("\r\033[K", end="", file=sys.stderr, flush=True)


def cmd_hil(args) -> int:
    spec = _spec(args, args.controller, {} if args.voltage is None else {"open_loop_voltage": args.voltage})
    bus_cfg = _bus(args)
    _check_out(args.out)
    old = signal.signal(signal.SIGTERM, raise_interrupt)
    bus_text = (f"-i {bus_cfg.interface} -c {bus_cfg.channel}" if bus_cfg is not None
                else "a python-can-remote server on 127.0.0.1")
    print(f"x80hil hil: {spec.controller}, {args.clock} clock, over {bus_text}", file=sys.stderr,
          flush=True)
    try:
        res = run_hil(spec, args.clock, bus_cfg, args.log_format,
                      progress=_progress(f"{args.controller} HIL {args.clock}"))
        _end_progress()
        write_outputs(args.out, result_files(res))
    except RuntimeError as exc:   # HilError, or the bus server not starting
        _end_progress()
        raise ValueError(str(exc)) from None
    finally:
        signal.signal(signal.SIGTERM, old)
    m, h = res.record.metrics(), res.hil
    print(f"{spec.controller}: crossed={m['crossed']} time={m['crossing_time_s']} "
          f"distance={m['distance_m']:.3f} m energy={m['energy_j']:.2f} J | {h['clock']} "
          f"{h['wall_time_s']:.2f} s wall ({h['speed_vs_realtime']:.1f}x real time), "
          f"{h['frames_total']} frames, lost {h['lost_total']}, "
          f"deadline misses {h['firmware']['deadline_misses']} -> {args.out}")
    return 0


def offline_metrics(spec: RunSpec) -> dict:
    return run_offline(spec.scenario()).metrics()


def cmd_demo(args) -> int:
    from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait   # noqa: PLC0415

    from .commands import plot_overlay   # noqa: PLC0415
    entries = [e for e in cmp.ENTRIES if e.controller in CONTROLLERS]
    specs = [(_spec(args, e.controller, e.options), e) for e in entries]
    bus_cfg = _bus(args)
    if args.jobs < 1:
        raise ValueError(f"--jobs must be >= 1, got {args.jobs}")
    # Runs in parallel each need their own bus: with the default one server per run; a bus
    # named with -i/-c is shared, so one run at a time.
    jobs = 1 if bus_cfg is not None else min(args.jobs, len(specs))
    _check_out(args.out)
    old = signal.signal(signal.SIGTERM, raise_interrupt)
    work = Path(tempfile.mkdtemp(prefix="x80hil-demo-"))
    cancel = threading.Event()
    records, results, hils = {}, {}, {}
    t0 = time.monotonic()
    pool = multiprocessing.get_context("spawn").Pool(1) if args.check_offline else None
    executor = ThreadPoolExecutor(max_workers=jobs)
    bus_text = (f"-i {bus_cfg.interface} -c {bus_cfg.channel}" if bus_cfg is not None
                else "python-can-remote servers on 127.0.0.1, one per run")
    print(f"x80hil demo: {len(specs)} HIL runs ({args.clock}, {jobs} at a time) over {bus_text}",
          file=sys.stderr, flush=True)

    def one(i, spec, e):
        sub = work / e.label
        sub.mkdir()
        t1 = time.monotonic()
        res = run_hil(spec, args.clock, bus_cfg, args.log_format, workdir=sub, cancel=cancel)
        return i, e, res, time.monotonic() - t1

    try:
        offline = ({e.label: pool.apply_async(offline_metrics, (spec,)) for spec, e in specs}
                   if pool is not None else {})
        pending = {executor.submit(one, i, spec, e) for i, (spec, e) in enumerate(specs, 1)}
        done_n = 0
        while pending:
            done, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
            for fut in done:
                i, e, res, wall = fut.result()
                done_n += 1
                m, h = res.record.metrics(), res.hil
                line = (f"  [{done_n}/{len(specs)}] {e.label}: crossed={'yes' if m['crossed'] else 'no'} "
                        f"energy={m['energy_j']:.2f} J, {h['frames_total']} frames, lost {h['lost_total']}, "
                        f"{wall:.1f} s ({h['speed_vs_realtime']:.1f}x real time)")
                if e.label in offline:
                    off = offline[e.label].get(timeout=600)    # the same run without the bus
                    h["offline"] = {"crossed": off["crossed"], "energy_j": off["energy_j"]}
                    line += (f"; offline {off['energy_j']:.2f} J, "
                             f"crossed={'yes' if off['crossed'] else 'no'}")
                print(line, file=sys.stderr, flush=True)
                records[e.label], results[e.label], hils[e.label] = res, m, h
        rows = cmp.table_rows(results, entries)
        for r in rows:
            h = hils[r["label"]]
            r.update({"hil_clock": h["clock"], "hil_frames": h["frames_total"], "hil_lost": h["lost_total"],
                      "hil_speed_vs_realtime": h["speed_vs_realtime"]})
            if "offline" in h:
                r["offline_energy_j"], r["offline_crossed"] = h["offline"]["energy_j"], h["offline"]["crossed"]
        title = (f"HIL runs ({args.clock}, plant and firmware processes over CAN) on {args.terrain}, "
                 f"seed {args.seed}")
        md = cmp.markdown(rows, title)
        files = {"compare.md": lambda p: p.write_text(md),
                 "compare.json": partial(write_json, doc={"rows": rows, "clock": args.clock}),
                 "overlay.png": partial(plot_overlay, {k: r.record for k, r in records.items()})}
        for e in entries:
            files.update(result_files(records[e.label], prefix=f"{e.label}/"))
        write_outputs(args.out, files)
    except RuntimeError as exc:   # HilError, or a bus server not starting
        raise ValueError(str(exc)) from None
    finally:
        cancel.set()                       # a failed or interrupted demo stops the other runs
        executor.shutdown(wait=True, cancel_futures=True)
        signal.signal(signal.SIGTERM, old)
        if pool is not None:
            _guarded(pool.terminate)
            _guarded(pool.join)
        shutil.rmtree(work, ignore_errors=True)
    print(md)
    print(f"{len(specs)} HIL runs in {time.monotonic() - t0:.1f} s -> {args.out}", file=sys.stderr)
    return 0
