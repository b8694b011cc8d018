"""`x80hil faults`: the fault campaign (hil/faults.py) and its table."""
from __future__ import annotations

import argparse
import shutil
import tempfile
from functools import partial
from pathlib import Path
from typing import Any

from .errors import InputError
from .faults import CATALOGUE, run_campaign
from .files import check_output_folder, write_outputs
from .helpformat import DefaultsHelpFormatter
from .progress import bar, say
from .record import write_json, write_text


def add_parsers(sub: Any) -> None:
    names = ", ".join(f.name for f in CATALOGUE)
    p = sub.add_parser("faults", help="fault campaign: real-time HIL runs, each with one injected fault",
                       formatter_class=DefaultsHelpFormatter,
                       description="Run PID on the ditch in real time once per fault, each fault injected "
                                   "from outside the code under test (signals to a process, the bus server "
                                   "killed, or the gateway `python -m hil.injector` between the plant's and "
                                   "the firmware's buses), and print what was detected, when, whether the "
                                   "motors reached a safe state and whether every frame is accounted for. "
                                   f"Writes faults.md and faults.json into --out. The faults: {names}.")
    p.add_argument("--out", required=True, help="output folder (created; files replaced whole)")
    p.add_argument("--only", action="append", default=None, metavar="TEXT",
                   help="run only the faults whose name contains TEXT (repeatable)")
    p.add_argument("--keep-logs", action="store_true",
                   help="keep each run's CAN log and statistics under --out/runs/")
    p.set_defaults(func=cmd_faults)


COLUMNS = ("fault", "detected", "declared", "safe state", "outcome", "frames accounted")


def table(rows: list[dict[str, Any]]) -> str:
    def periods(v: int | None) -> str:
        return "–" if v is None else f"after {v}"
    lines = ["| " + " | ".join(COLUMNS) + " |", "|" + "---|" * len(COLUMNS)]
    for r in rows:
        detected = f"yes, {periods(r['detected_after_periods'])} ({r['detected_by']})" if r["detected"] else "NO"
        declared = (f"{periods(r['declared_after_periods'])} ({r['declared_by']})"
                    if r["declared_after_periods"] is not None else "–")
        if "safe_state" in r:
            after = r["safe_state_after_periods"]
            safe = f"{r['safe_state']}, {after} periods after" if after is not None else r["safe_state"]
        else:
            safe = "n/a"
        outcome = r["outcome"] + (", the restarted process stayed IDLE" if r.get("restarted_stayed_idle") else "")
        lines.append("| " + " | ".join((r["fault"], detected, declared, safe, outcome,
                                          r["frames_accounted"])).replace("\n", " ") + " |")
    return "\n".join(lines)


def cmd_faults(args: argparse.Namespace) -> int:
    faults = CATALOGUE if not args.only else tuple(
        f for f in CATALOGUE if any(t in f.name for t in args.only))
    if not faults:
        raise InputError(f"--only {args.only}: no fault of that name")
    check_output_folder(args.out)
    scratch = Path(tempfile.mkdtemp(prefix="x80hil-faults-"))
    try:
        with bar(len(faults), "faults", unit="run") as b:
            def done(row: dict[str, Any]) -> None:
                say(f"  {row['fault']}: detected {row['detected']}, {row['outcome']}")
                b.update(1)
            rows = run_campaign(scratch, faults, progress=done)
        md = f"Fault campaign: PID on the ditch, real time, fault from period {rows[0]['injected_at_period']}\n\n"
        md += table(rows) + "\n"
        files = {"faults.md": partial(write_text, text=md), "faults.json": partial(write_json, doc={"rows": rows})}
        if args.keep_logs:
            files.update({f"runs/{p.relative_to(scratch)}": partial(_copy, p)
                          for p in scratch.rglob("*") if p.is_file()})
        write_outputs(Path(args.out), files)
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    print(md)
    missed = [r["fault"] for r in rows if not r["detected"] or not r["frames_accounted"].startswith("yes")
              or ("safe_state" in r and (r["safe_state_after_periods"] is None or r["safe_state_after_periods"] > 2))]
    if missed:
        say(f"x80hil faults: {len(missed)} row(s) short of the promise: {', '.join(missed)}")
        return 1
    return 0


def _copy(src: Path, dest: Path) -> None:
    shutil.copyfile(src, dest)
