"""`x80hil faults` (hil/faults.py, hil/injector.py): faults injected from outside the code under
test, detected, a safe state where one applies, every frame accounted for. A sample of the
catalogue here (the whole one takes about two minutes: `x80hil faults --out runs/faults`)."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from hil.faults import CATALOGUE

from conftest import processes_matching

SAMPLE = ("plant stopped 300 ms", "firmware stopped 300 ms", "10 % frames dropped", "frames delayed 1 period",
          "frames reordered", "forged command, future StepIndex", "encoder jump", "ADC stuck at full scale",
          "NaN and inf in a float")


def test_the_catalogue_has_every_fault_the_issue_lists():
    names = {f.name for f in CATALOGUE}
    for proc in ("plant", "firmware"):
        assert {f"{proc} killed", f"{proc} restarted"} | {f"{proc} stopped {ms} ms" for ms in (50, 300, 2000)} <= names
    assert {"bus server killed", "1 % frames dropped", "10 % frames dropped", "50 % frames dropped",
            "frames delayed 1 period", "frames delayed 3 periods", "frames duplicated", "frames reordered",
            "forged command, stale counter", "forged command, future StepIndex", "forged command, foreign mode",
            "flood of valid-id junk", "flood of unknown ids", "encoder stuck", "encoder jump", "ADC stuck at 0",
            "ADC stuck at full scale", "ADC noise x10", "NaN and inf in a float"} <= names
    assert set(SAMPLE) <= names


@pytest.mark.hil
@pytest.mark.wallclock
@pytest.mark.timeout(240)
def test_a_sample_of_the_campaign_detects_each_fault_and_accounts_for_every_frame(tmp_path):
    out = tmp_path / "faults"
    args = [a for name in SAMPLE for a in ("--only", name)]
    p = subprocess.run([sys.executable, "-m", "hil.cli", "faults", *args, "--out", str(out)],
                       capture_output=True, text=True, timeout=230)
    rows = {r["fault"]: r for r in json.loads((out / "faults.json").read_text())["rows"]}
    assert set(rows) == set(SAMPLE), p.stderr
    for name, r in rows.items():
        assert r["detected"] and r["detected_after_periods"] is not None, (name, r)
        assert r["frames_accounted"].startswith("yes"), (name, r)
        if "safe_state" in r:
            assert r["safe_state_after_periods"] is not None and r["safe_state_after_periods"] <= 2, (name, r)
    # finding 9: late and lost commands leave the previous one applied, the plant says so, and the
    # firmware's filter follows: no fault is declared on an intact robot, only late periods
    for name in ("10 % frames dropped", "frames delayed 1 period"):
        assert rows[name]["declared_after_periods"] is None, rows[name]
    assert rows["encoder jump"]["declared_by"] == "firmware: ErrEstimator"
    assert rows["ADC stuck at full scale"]["declared_by"] == "firmware: ErrOverCurrent"
    assert "refused a frame (TruthCurrent)" in rows["NaN and inf in a float"]["declared_by"]
    assert p.returncode == 0, p.stderr
    assert "| fault | detected |" in (out / "faults.md").read_text()
    assert not processes_matching("hil.injector", "can_remote", str(tmp_path))


def test_an_unknown_fault_name_is_one_line_and_writes_nothing(tmp_path):
    p = subprocess.run([sys.executable, "-m", "hil.cli", "faults", "--only", "gremlins", "--out", str(tmp_path / "o")],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "no fault of that name" in p.stderr and not (tmp_path / "o").exists()
