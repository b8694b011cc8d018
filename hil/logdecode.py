"""A HIL run's frame log back into a run record: read it with can.LogReader, decode every frame
through the DBC, rebuild the plant's truth groups into the same RunRecord an offline run fills
(hil.offline.fill_row), and count lost, out-of-order and duplicate frames per numbered stream.
Also the statistics summaries of the two processes."""
from __future__ import annotations

from collections import Counter
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

import can
import numpy as np

from plant_emulator.observe import Sample

from .bus import wire
from .errors import RunFailed
from .offline import fill_row, run_meta
from .record import RunRecord
from .scenario import Scenario

# Which field of each message numbers it, and modulo what (lost / out-of-order counting).
SEQUENCE = {
    "HilControl": ("Counter", 256), "Step": ("Counter", 256),
    "MotorCmdLeft": ("Counter", 256), "MotorCmdRight": ("Counter", 256),
    "EncoderFeedback": ("StepIndex", 2**32), "CurrentFeedback": ("StepIndex", 2**32),
    "TruthIndex": ("Counter", 32),
    "PlantStatus": ("Counter", 256), "FirmwareStatus": ("Counter", 256),
}


def sequence_stats(values: list[int], modulus: int) -> dict[str, int]:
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


def log_frames(path: Path) -> Iterator[tuple[can.Message, tuple[str, dict[str, Any]] | str]]:
    """Every frame of a log with what it decodes to through the DBC, or, for one that does not,
    the reason's first word (the message name, or "unknown frame id ...")."""
    with can.LogReader(str(path)) as reader:
        for msg in reader:
            try:
                yield msg, wire.decode(msg)
            except wire.WireError as exc:
                yield msg, str(exc).split(":")[0]


def read_log(path: Path) -> tuple[dict[str, int], dict[str, list[int]], list[dict[str, Any]],
                                  dict[str, int], list[float], dict[str, int]]:
    """(frames per message, sequence numbers per message, truth groups, bad frames, Step frame
    timestamps, every frame per id as wire.id_key names it) of a log."""
    frames: Counter[str] = Counter()
    by_id: Counter[str] = Counter()
    seqs: dict[str, list[int]] = {k: [] for k in SEQUENCE}
    step_times: list[float] = []
    groups: list[dict[str, Any]] = []
    current: dict[str, Any] | None = None
    bad: Counter[str] = Counter()
    truth_fields = wire.TRUTH_VALUES
    for msg, decoded in log_frames(path):
        by_id[wire.id_key(msg.arbitration_id)] += 1
        if isinstance(decoded, str):
            bad[decoded] += 1
            continue
        name, sig = decoded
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
    return dict(frames), seqs, groups, dict(bad), step_times, dict(by_id)


def record_from_truth(sc: Scenario, groups: list[dict[str, Any]]) -> tuple[RunRecord, dict[str, Any]]:
    """The run record of a bus run: one row per period from the plant's truth groups, filled by
    the offline runner's own row code."""
    keys = wire.TRUTH_FIELDS
    rows: dict[int, dict[str, Any]] = {}
    final = None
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
        raise RunFailed(f"the log lacks the plant's truth for {len(missing)} of {n} periods "
                       f"(first: period {missing[0]})")
    if final is None:
        raise RunFailed("the log lacks the plant's final truth frame")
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


def decode_log(path: Path, sc: Scenario, fw_stats: dict[str, Any]) -> tuple[RunRecord, dict[str, Any]]:
    frames, seqs, groups, bad, step_times, by_id = read_log(path)
    rec, info = record_from_truth(sc, groups)
    idx, times = fw_stats.get("step_index", []), fw_stats.get("step_time_ns", [])
    for k, ns in zip(idx, times):
        if 0 <= k < rec.n:
            rec.step_time_ns[k] = ns
    sequence = {name: sequence_stats(v, SEQUENCE[name][1]) for name, v in seqs.items() if v}
    return rec, {"frames": frames, "frames_total": sum(frames.values()), "bad_frames": bad,
                 "frames_by_id": by_id,
                 "sequence": sequence,
                 "lost_total": sum(s["lost"] for s in sequence.values()),
                 # lockstep: wall time per period, from the log's Step frame timestamps
                 "step_frame_interval_us": percentiles_us([d * 1e9 for d in np.diff(step_times)])
                 if len(step_times) > 1 else None,
                 "out_of_order_total": sum(s["out_of_order"] for s in sequence.values()),
                 **info}


def percentiles_us(values_ns: Sequence[float], absolute: bool = False) -> dict[str, float] | None:
    if not values_ns:
        return None
    a = np.asarray(values_ns, dtype=float) / 1000.0
    if absolute:
        a = np.abs(a)
    return {"p50": float(np.percentile(a, 50)), "p90": float(np.percentile(a, 90)),
            "p99": float(np.percentile(a, 99)), "max": float(a.max()), "n": int(a.size)}


def firmware_summary(st: dict[str, Any], ts: float) -> dict[str, Any]:
    period = st.get("period_ns", [])
    return {
        "deadline_misses": st.get("deadline_misses"), "stale_faults": st.get("stale_faults"),
        "bad_feedback": st.get("bad_feedback"), "missed_feedback": st.get("missed_feedback"),
        "steps": st.get("steps"),
        "step_time_us": percentiles_us(st.get("step_time_ns", [])),
        "period_jitter_us": percentiles_us([p - ts * 1e9 for p in period], absolute=True),
        "release_lateness_us": percentiles_us(st.get("release_lateness_ns", [])),
        "exit_code": st.get("exit_code"),
        "packages": st.get("packages"),
        "scheduler": st.get("scheduler"),
        "held_commands_learned": st.get("held_commands_learned"),
    }


def plant_summary(st: dict[str, Any], ts: float) -> dict[str, Any]:
    late = st.get("tick_lateness_ns", [])
    return {k: st.get(k) for k in ("late_commands", "coast_periods", "watchdog_trips", "bad_commands",
                                   "bad_frames", "repeated_commands", "stale_commands", "out_of_order_steps",
                                   "future_commands", "foreign_mode_commands", "overruns",
                                   "exit_code", "scheduler")} | {
        "tick_lateness_us": percentiles_us(late),
        "period_jitter_us": percentiles_us(list(np.diff(late)) if len(late) > 1 else [], absolute=True),
    }
