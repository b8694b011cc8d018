"""The firmware's safety supervisor (firmware/supervisor.py): each check latches its own bit after
the periods it states, drives zero output, stays quiet in fault-free runs, and a faulted run says
so in run.json, the summary line, the heartbeat and the exit code."""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from firmware.fixedpoint import to_q
from firmware.supervisor import (
    FAULT_ESTIMATOR,
    FAULT_OVERCURRENT,
    FAULT_RUNAWAY,
    FAULT_STALL,
    Supervisor,
    SupervisorLimits,
)
from hil.flash import firmware_config
from hil.offline import run_offline
from hil.runner import HilOptions, run_hil
from hil.scenario import make_scenario, preset_scenario

LIMITS = SupervisorLimits(overcurrent_adc=3890, overcurrent_periods=3, stall_fraction=0.25, stall_speed=0.2,
                          stall_periods=25, runaway_speed=18.0, innovation_counts=4.0, innovation_amps=0.035)
LIMIT_Q = to_q(12.0)
C_DIR = Path(__file__).parent / "c"


def feed(sup, periods, motor=0, speed=4.0, command=6.0, adc=500, innov_p=0.0, innov_i=0.0):
    """`periods` calls with the same readings; returns the period (1-based) of the first fault."""
    for k in range(1, periods + 1):
        if sup.check(motor, to_q(speed), to_q(command), adc, to_q(innov_p), to_q(innov_i)):
            return k
    return None


@pytest.mark.parametrize("readings, bit, after", [
    ({"adc": 3890}, FAULT_OVERCURRENT, 3),
    ({"speed": 0.1, "command": 3.0}, FAULT_STALL, 25),
    ({"speed": -18.5}, FAULT_RUNAWAY, 1),
    ({"innov_p": 300.0}, FAULT_ESTIMATOR, 1),         # running mean 300/64 = 4.7 counts > 4
    ({"innov_i": 0.1}, FAULT_ESTIMATOR, 28),          # 0.1 * (1 - (63/64)^n) > 0.035 from n = 28
])
def test_each_check_latches_its_bit_after_its_periods(readings, bit, after):
    sup = Supervisor(LIMITS, LIMIT_Q)
    assert feed(sup, 200, **readings) == after
    assert sup.faults == bit and sup.motor_faults == [bit, 0]
    # latched: healthy readings do not clear it
    feed(sup, 10)
    assert sup.faults == bit


@pytest.mark.parametrize("readings", [
    {"adc": 3889},                                    # just under the limit
    {"speed": 0.25, "command": 3.0},                  # turning, if slowly
    {"speed": 0.1, "command": 2.9},                   # under a quarter of the 12 V range
    {"speed": 17.9},
    {"innov_i": 0.03},
])
def test_readings_inside_the_limits_never_trip(readings):
    sup = Supervisor(LIMITS, LIMIT_Q)
    assert feed(sup, 500, **readings) is None and sup.faults == 0


def test_stall_judges_the_mean_speed_of_its_window():
    """A count-difference speed of a creeping wheel: 0 and one count per period (0.42 rad/s) in
    turn, mean 0.21 rad/s at 3 periods in 4, 0.105 at 1 in 4."""
    def window(pattern):
        sup = Supervisor(LIMITS, LIMIT_Q)
        for k in range(100):
            if sup.check(0, to_q(0.42 * pattern[k % len(pattern)]), to_q(12.0), 500, 0, 0):
                return k + 1
        return None
    assert window((1, 1, 1, 0)) is None
    assert window((1, 0, 0, 0)) == 25


def test_a_step_that_spans_lost_periods_counts_them():
    sup = Supervisor(LIMITS, LIMIT_Q)
    assert sup.check(0, to_q(4.0), to_q(6.0), 4000, 0, 0, periods=2) == 0
    assert sup.check(0, to_q(4.0), to_q(6.0), 4000, 0, 0, periods=1) == FAULT_OVERCURRENT   # 3 periods
    sup = Supervisor(LIMITS, LIMIT_Q)
    assert sup.check(0, 0, to_q(12.0), 500, 0, 0, periods=20) == 0
    assert sup.check(0, 0, to_q(12.0), 500, 0, 0, periods=5) == FAULT_STALL          # 25 periods at 0


def test_an_interrupted_condition_starts_counting_again():
    sup = Supervisor(LIMITS, LIMIT_Q)
    for _ in range(10):
        assert feed(sup, 2, adc=4000) is None
        feed(sup, 1)
        assert feed(sup, 24, speed=0.0, command=12.0) is None
        feed(sup, 1, speed=0.0, command=0.0)
    assert feed(sup, 3, adc=4000) == 3


def test_a_zero_limit_disables_its_check():
    off = SupervisorLimits(0, 3, 0.0, 0.2, 25, 0.0, 0.0, 0.0)
    sup = Supervisor(off, LIMIT_Q)
    assert feed(sup, 100, speed=0.0, command=12.0, adc=4095, innov_p=1e3, innov_i=3.0) is None


@pytest.mark.parametrize("preset, overrides", [("pid", {}), ("open-loop", {}), ("dmc-voltage", {}),
                                               ("open-loop-4.3v", {"overrun_efficiency": 0.8})])
def test_fault_free_runs_stay_well_inside_the_limits(preset, overrides):
    """The image's limits against what the fault-free runs do: at most a third of each."""
    sc = preset_scenario(preset, overrides=overrides, seed=3)
    peak = {"p": 0, "i": 0}

    def step(k, core, plant, counts, adc):
        out = core.step(counts, adc)
        peak["p"] = max(peak["p"], *core.supervisor.innov_p)
        peak["i"] = max(peak["i"], *core.supervisor.innov_i)
        return out
    rec = run_offline(sc, step=step)
    lim = firmware_config(sc).supervisor
    assert rec.meta["faults"] == [] and rec.metrics()["crossed"] == (preset in ("pid", "open-loop-4.3v"))
    assert peak["p"] < to_q(lim.innovation_counts) / 3 and peak["i"] < to_q(lim.innovation_amps) / 3
    assert np.abs(rec.omega).max() / sc.params.gear_ratio < lim.runaway_speed / 1.5


def sensor_fault(kind, at):
    """A step hook that breaks one sensor of both motors from period `at` on (the offline
    counterpart of the fault campaign's injector); records the first zero command after it."""
    state = {"stuck": None, "zero_at": None, "fault_at": None}
    rng = np.random.default_rng(7)

    def step(k, core, plant, counts, adc):
        if k >= at:
            if kind == "encoder stuck":
                state["stuck"] = state["stuck"] or counts
                counts = state["stuck"]
            elif kind == "encoder jump":
                counts = tuple((c + 1000) % 32768 for c in counts)
            elif kind == "adc 0":
                adc = (0, 0)
            elif kind == "adc full scale":
                adc = (4095, 4095)
            elif kind == "adc noise x10":
                adc = tuple(int(np.clip(a + rng.normal(0, 3.0 * np.sqrt(99)), 0, 4095)) for a in adc)
        out = core.step(counts, adc)
        if core.faults and state["fault_at"] is None:
            state["fault_at"] = k
        if k >= at and out == (0, 0) and state["zero_at"] is None:
            state["zero_at"] = k
        return out
    return step, state


@pytest.mark.parametrize("kind, error, within", [
    ("encoder stuck", "ErrEstimator", 10), ("encoder jump", "ErrEstimator", 1),
    ("adc 0", "ErrEstimator", 10), ("adc full scale", "ErrOverCurrent", 3),
    ("adc noise x10", "ErrEstimator", 100)])
def test_a_broken_sensor_is_caught_and_the_output_is_zero_from_that_period(kind, error, within):
    step, state = sensor_fault(kind, at=300)
    rec = run_offline(make_scenario("pid", duration=10.0), step=step)
    (fault,) = rec.meta["faults"]
    assert fault["errors"] == [error]
    assert 300 <= state["fault_at"] < 300 + within
    assert state["zero_at"] == state["fault_at"] == fault["period"]      # zero from the very period
    assert np.all(rec.motor["v_a"][state["fault_at"]:] == 0.0)


# Brakes dragging: a rolling coefficient of 0.9 on a 10 kg robot holds more (88 N) than the two
# motors' stall force at 12 V (51 N), so the wheels creep at a few mm/s whatever PID commands.
BRAKED = ("--set", "rolling_coefficient=0.9", "--set", "mass=10")


@pytest.mark.parametrize("estimator", ["kalman", "difference"])
def test_a_stalled_robot_faults_and_the_cli_exits_1_with_its_record(estimator, tmp_path):
    out = tmp_path / "run"
    p = subprocess.run([sys.executable, "-m", "hil.cli", "sim", "--controller", "pid", *BRAKED,
                        "--estimator", estimator, "--duration", "3", "--no-figures", "--out", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 1, p.stderr
    run = json.loads((out / "run.json").read_text())
    (fault,) = run["faults"]
    assert fault["errors"] == ["ErrStall"] and "FAULTED: firmware stall at period" in p.stdout
    assert 25 <= fault["period"] < 50        # the first or second window of 25 periods


@pytest.mark.hil
@pytest.mark.timeout(120)
def test_a_supervisor_fault_reaches_the_heartbeat_and_the_hil_record(bus_server, tmp_path):
    """The braked robot over the bus, lockstep: the firmware's status carries ErrStall, the
    faulted firmware goes on answering with 0 V, and the record equals the offline one."""
    sc = make_scenario("pid", duration=2.0, overrides={"rolling_coefficient": 0.9, "mass": 10.0})
    res = run_hil(sc, HilOptions(server=bus_server), workdir=tmp_path / "hil")
    off = run_offline(sc)
    (fault,) = res.record.meta["faults"]
    assert fault["errors"] == ["ErrStall"] and fault["step_index"] == off.meta["faults"][0]["period"]
    assert np.array_equal(res.record.motor["v_a"], off.motor["v_a"])
    assert res.record.metrics()["energy_j"] == pytest.approx(off.metrics()["energy_j"], rel=1e-6)


@pytest.mark.skipif(shutil.which("gcc") is None, reason="gcc not installed")
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_the_supervisor_transcribes_to_c_bit_for_bit(seed, tmp_path):
    """tests/c/supervisor_step.c against Supervisor.check on sequences that cross every limit
    at random moments (and sit just under them the rest of the time)."""
    exe = tmp_path / "supervisor"
    subprocess.run(["gcc", "-std=c99", "-Wall", "-Wextra", "-Werror", "-O2", str(C_DIR / "supervisor_step.c"),
                    "-o", str(exe)], check=True, capture_output=True, text=True)
    rng = np.random.default_rng(seed)
    sup = Supervisor(LIMITS, LIMIT_Q)
    calls, py = [], []
    for k in range(3000):
        m = k % 2
        phase = (k // 200) % 5               # a different condition near its limit in each stretch
        speed = to_q(float(rng.normal(0.1 if phase == 1 else 4.0, 0.3 if phase == 1 else 8.0)))
        command = to_q(float(rng.uniform(6.0, 12.0) if phase == 1 else rng.uniform(-12.0, 12.0)))
        adc = int(rng.integers(3800, 4096)) if phase == 0 else int(rng.integers(0, 4096))
        ep = to_q(float(rng.normal(0.0, 6.0 if phase == 3 else 1.0)))
        ei = to_q(float(rng.normal(0.0, 0.06 if phase == 4 else 0.01)))
        periods = int(rng.choice([1, 1, 1, 2, 3]))         # lost feedback in between, now and then
        calls.append((m, speed, command, adc, ep, ei, periods))
        py.append((sup.check(m, speed, command, adc, ep, ei, periods), sup.innov_p[m], sup.innov_i[m]))
        if k % 600 == 599:
            sup = Supervisor(LIMITS, LIMIT_Q)   # start again: every check gets its chance to latch
            calls.append(None)
    # the C program has no reset: run it once per stretch between resets
    c_out, chunk = [], []
    for call in [*calls, None]:
        if call is not None:
            chunk.append(call)
            continue
        if not chunk:
            continue
        head = [sup.limits.overcurrent_adc, sup.limits.overcurrent_periods, LIMIT_Q, to_q(LIMITS.stall_fraction),
                sup.stall_speed_q, sup.limits.stall_periods, sup.runaway_q, sup.innov_p_limit_q,
                sup.innov_i_limit_q, len(chunk)]
        text = " ".join(map(str, head)) + "\n" + "\n".join(" ".join(map(str, c)) for c in chunk) + "\n"
        out = subprocess.run([str(exe)], input=text, capture_output=True, text=True, check=True)
        c_out += [tuple(int(x) for x in line.split()) for line in out.stdout.splitlines()]
        chunk = []
    assert c_out == py                         # bits and the running means, every call
    assert {b for bits, _, _ in py for b in (1, 2, 4, 8) if bits & b} == {1, 2, 4, 8}    # every check latched
