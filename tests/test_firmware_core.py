"""The firmware step across lost feedback: the estimators must account for the time that passed."""
import pytest

from firmware.config import MAX_PERIODS
from firmware.controllers import make_controller
from firmware.core import FirmwareCore
from firmware.fixedpoint import div_trunc, from_q, rem_trunc, wrap_counter
from firmware.supervisor import FAULT_ESTIMATOR
from hil.flash import firmware_config
from hil.offline import run_offline
from hil.scenario import make_scenario


def run_with_losses(estimator, lose_every=None, tell_core=True, duration=6.0):
    """PID closed loop; every `lose_every`-th period the feedback is lost: the firmware does not
    step and its last command stays applied. Returns (energy, worst speed-estimate error, the
    supervisor's fault bits)."""
    sc = make_scenario("pid", estimator=estimator, duration=duration)
    state = {"cmd": (0, 0), "missed": 0, "worst": 0.0, "faults": 0}

    def step(k, core, plant, counts, adc):
        if lose_every and k % lose_every == lose_every - 1:
            state["missed"] += 1
        else:
            state["cmd"] = core.step(counts, adc, periods=state["missed"] + 1 if tell_core else 1)
            state["missed"] = 0
            state["faults"] = core.faults
            if k > 50 and not core.faults:
                err = abs(from_q(core.speed_q[0]) - plant.speed / sc.params.wheel_radius)
                state["worst"] = max(state["worst"], err)
        return state["cmd"]
    rec = run_offline(sc, step=step)
    return rec.metrics()["energy_j"], state["worst"], state["faults"]


@pytest.mark.parametrize("estimator", ["kalman", "difference"])
def test_lost_feedback_does_not_double_the_speed_estimate(estimator):
    base, _, _ = run_with_losses(estimator)
    lossy, worst, faults = run_with_losses(estimator, lose_every=10)
    naive, naive_worst, naive_faults = run_with_losses(estimator, lose_every=10, tell_core=False)
    assert lossy == pytest.approx(base, rel=0.10) and faults == 0
    assert worst < 1.5          # wheel rad/s, against a true speed of ~4 rad/s
    # the check could fail: without the period count the estimate jumps by a whole speed, or
    # (the Kalman filter) its innovations grow until the supervisor stops the motors
    if estimator == "kalman":
        assert naive_faults == FAULT_ESTIMATOR
    else:
        assert naive_worst > 3.0 and abs(naive - base) > abs(lossy - base)


def test_periods_must_be_positive():
    cfg = firmware_config(make_scenario("pid"))
    with pytest.raises(ValueError, match="periods must be >= 1"):
        FirmwareCore(cfg, make_controller("pid", cfg)).step((0, 0), (0, 0), periods=0)


def test_a_gap_longer_than_max_periods_restarts_the_filter_in_bounded_time():
    """The step replays at most MAX_PERIODS lost periods: a longer gap restarts the estimators
    (speed 0 for a step) instead of looping for as long as the gap was."""
    cfg = firmware_config(make_scenario("pid"))
    core = FirmwareCore(cfg, make_controller("pid", cfg))
    core.step((100, 100), (50, 50))
    core.step((110, 110), (50, 50))
    calls = []
    inner = core.kalman[0].update
    core.kalman[0].update = lambda *a: calls.append(a) or inner(*a)
    core.step((5000, 5000), (50, 50), periods=10_000)
    assert core.restarts == 1 and len(calls) == 1
    assert core.speed_q[0] == 0                     # restarted: initialised from this reading
    calls.clear()
    core.step((5010, 5010), (50, 50), periods=MAX_PERIODS)
    assert len(calls) == MAX_PERIODS and core.restarts == 1


@pytest.mark.parametrize("a, b", [(7, 2), (-7, 2), (7, -2), (-7, -2), (0, 3), (-1, 4), (2**40 + 1, -3)])
def test_integer_helpers_are_cs_operators(a, b):
    """C99: a / b truncates towards zero and a == b * (a / b) + a % b (not Python's floor)."""
    q = int(a / b) if abs(a) < 2**52 else -((2**40 + 1) // 3)
    assert div_trunc(a, b) == q
    assert b * div_trunc(a, b) + rem_trunc(a, b) == a
    assert abs(rem_trunc(a, b)) < abs(b) and (rem_trunc(a, b) == 0 or (rem_trunc(a, b) < 0) == (a < 0))
    assert 0 <= wrap_counter(a, 32768) < 32768 and (wrap_counter(a, 32768) - a) % 32768 == 0


def test_step_returns_an_immutable_pair():
    cfg = firmware_config(make_scenario("pid"))
    core = FirmwareCore(cfg, make_controller("pid", cfg))
    first = core.step((0, 0), (0, 0))
    copy = list(first)
    assert isinstance(first, tuple) and len(first) == 2
    core.step((60, 60), (0, 0))                 # far above the setpoint: the command turns round
    assert tuple(core.command_q) != tuple(copy)
    assert list(first) == copy                  # what the caller holds is not the core's buffer
