"""The firmware step across lost feedback: the estimators must account for the time that passed."""
import pytest

from firmware.core import FirmwareCore
from firmware.fixedpoint import from_q
from hil.scenario import make_scenario
from plant_emulator.model import S, Plant
from plant_emulator.sensors import Sensors


def run_with_losses(estimator, lose_every=None, tell_core=True, duration=6.0):
    """PID closed loop; every `lose_every`-th period the feedback is lost: the firmware does not
    step and its last command stays applied. Returns (energy, worst speed-estimate error)."""
    sc = make_scenario("pid", estimator=estimator, duration=duration)
    plant, sensors = Plant(sc.params, sc.terrain, sc.ts), Sensors(sc.params, sc.seed)
    fw = FirmwareCore(sc.firmware_config(), "pid")
    cmd, missed, worst = [0, 0], 0, 0.0
    for k in range(sc.n_steps):
        counts, adc = sensors.read(plant.x[S], plant.mean_current)
        if lose_every and k % lose_every == lose_every - 1:
            missed += 1
        else:
            cmd = list(fw.step(counts, adc, periods=missed + 1 if tell_core else 1))
            missed = 0
            if k > 50:
                worst = max(worst, abs(from_q(fw.speed_q[0]) - plant.speed / sc.params.wheel_radius))
        plant.step(from_q(cmd[0]), from_q(cmd[1]))
    return plant.energy_j, worst


@pytest.mark.parametrize("estimator", ["kalman", "difference"])
def test_lost_feedback_does_not_double_the_speed_estimate(estimator):
    base, _ = run_with_losses(estimator)
    lossy, worst = run_with_losses(estimator, lose_every=10)
    naive, naive_worst = run_with_losses(estimator, lose_every=10, tell_core=False)
    assert lossy == pytest.approx(base, rel=0.10)
    assert worst < 1.5          # wheel rad/s, against a true speed of ~4 rad/s
    # the check could fail: without the period count the estimate jumps by a whole speed
    assert naive_worst > 3.0 and abs(naive - base) > abs(lossy - base)


def test_periods_must_be_positive():
    sc = make_scenario("pid")
    with pytest.raises(ValueError, match="periods must be >= 1"):
        FirmwareCore(sc.firmware_config(), "pid").step((0, 0), (0, 0), periods=0)
