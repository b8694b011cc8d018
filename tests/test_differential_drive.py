"""The yaw degree of freedom: the two wheels may turn at different speeds.

The reference here is independent of plant_emulator.model: the equations of the model's docstring
written out again from the parameters (no call to the model's matrices or torques), integrated
with scipy's RK45 at a tight tolerance.
"""
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm

from hil.offline import run_offline
from hil.scenario import make_scenario
from plant_emulator.model import DriveModel, Plant
from plant_emulator.params import load_params
from plant_emulator.terrain import DITCH, Terrain

P = load_params()
TS = 0.02
LEVEL = Terrain("level", (1000.0,), (0.0,))


def road_torque(p, v, slope_rad):
    """Eq 4's road load on one motor without the inertial term, at its wheel's speed v; where
    the torque is negative (the wheel drives the motor) it passes eta*overrun_efficiency."""
    k = p.mass * p.gravity * p.wheel_radius / (2 * p.gearbox_efficiency * p.gear_ratio)
    t = k * (p.rolling_coefficient * math.cos(slope_rad) * math.tanh(v / p.rolling_smoothing_speed)
             + math.sin(slope_rad))
    return t if t >= 0 else t * p.gearbox_efficiency * p.overrun_efficiency


def inertia_matrix(p):
    n, r, eta, b = p.gear_ratio, p.wheel_radius, p.gearbox_efficiency, p.track_width
    a = p.mass_factor * p.mass * r**2 / (4 * eta * n**2)
    c = p.yaw_inertia * r**2 / (eta * n**2 * b**2)
    j = p.rotor_inertia
    return np.array([[j + a + c, a - c], [a - c, j + a + c]])


def rhs(p, slope_rad=0.0):
    """y = [i_l, i_r, w_l, w_r, s_l, s_r, q_l, q_r]; f(t, y, v_l, v_r)."""
    m = inertia_matrix(p)
    g = 1 - p.brush_drop_fraction
    ra, la, ka, dv = p.armature_resistance, p.armature_inductance, p.motor_constant, p.viscous_damping
    m_per_rad = p.wheel_radius / p.gear_ratio

    def f(_t, y, v_l, v_r):
        i = y[0:2]
        w = y[2:4]
        d = [road_torque(p, w[0] * m_per_rad, slope_rad), road_torque(p, w[1] * m_per_rad, slope_rad)]
        di = (g * np.array([v_l, v_r]) - ra * i - ka * w) / la
        dw = np.linalg.solve(m, ka * i - dv * w - np.array(d))
        return np.concatenate([di, dw, w * m_per_rad, i])
    return f


def reference(volts, p=P, slope_rad=0.0):
    """Wheel travels (n+1, 2) and energy of the voltage pairs, each held for TS, from rest."""
    f = rhs(p, slope_rad)
    y = np.zeros(8)
    travel = [y[4:6].copy()]
    energy = 0.0
    for v_l, v_r in volts:
        y[6:8] = 0.0
        sol = solve_ivp(f, (0.0, TS), y, args=(v_l, v_r), method="RK45", rtol=1e-9, atol=1e-12)
        assert sol.success
        y = sol.y[:, -1]
        energy += v_l * y[6] + v_r * y[7]
        travel.append(y[4:6].copy())
    return np.array(travel), energy


def run_plant(volts, terrain=LEVEL):
    plant = Plant(P, terrain, TS)
    travel, heading = [plant.wheel_travel], [plant.heading]
    for v_l, v_r in volts:
        plant.step(v_l, v_r)
        travel.append(plant.wheel_travel)
        heading.append(plant.heading)
    return plant, np.array(travel), np.array(heading)


def steady_wheel_speed(volts, p=P):
    """Analytic steady state of one motor on the level (v > 0), as in test_plant.steady_speed."""
    d = p.load_torque_scale * p.rolling_coefficient
    ka, ra = p.motor_constant, p.armature_resistance
    w = (ka * (1 - p.brush_drop_fraction) * volts - ra * d) / (ka * ka + ra * p.viscous_damping)
    return w * p.meters_per_motor_radian


def test_inertia_matrix_reduces_to_j_eff_for_equal_wheel_accelerations():
    m = DriveModel(P, LEVEL).inertia
    assert np.array(m) == pytest.approx(inertia_matrix(P), rel=1e-14)
    assert m[0][0] + m[0][1] == pytest.approx(P.effective_inertia, rel=1e-14)


def test_turning_in_place_on_level_ground():
    """-V/+V: the robot spins counter-clockwise at the rate the independent integration gives,
    at steady state 2 v/b with v each wheel's straight-line steady speed, and does not move."""
    volts = [(-3.0, 3.0)] * 150                  # 3 s, many mechanical time constants
    plant, travel, heading = run_plant(volts)
    ref_travel, ref_energy = reference(volts)
    ref_heading = (ref_travel[:, 1] - ref_travel[:, 0]) / P.track_width
    # Of 4.3 rad: 1.1e-4 rad (16 um of wheel travel), all from the start, where the plant holds
    # the friction of rest over each 1 ms sub-step while it turns on.
    assert np.abs(heading - ref_heading).max() < 3e-4
    assert abs(plant.distance) < 1e-9
    v_l, v_r = plant.wheel_speeds
    v = steady_wheel_speed(3.0)
    assert v_r == pytest.approx(v, rel=1e-4) and v_l == pytest.approx(-v, rel=1e-4)
    rate = (heading[-1] - heading[-2]) / TS
    assert rate == pytest.approx(2 * v / P.track_width, rel=1e-4)
    assert (ref_heading[-1] - ref_heading[-2]) / TS == pytest.approx(rate, rel=1e-6)
    assert plant.energy_j == pytest.approx(ref_energy, rel=1e-3)     # 1.2e-4, from the start too


def test_unequal_voltages_on_the_level_agree_with_the_independent_integration():
    """One wheel driven steadily with a ripple, the other swept through reverse: the friction of
    each wheel turns at its own standstill, so the fine sub-steps are judged per wheel."""
    t = np.arange(250) * TS                      # 5 s
    volts = np.column_stack([3.0 + np.sin(2 * np.pi * 0.5 * t), 2.5 * np.cos(2 * np.pi * 0.3 * t)])
    volts = [(float(a), float(b)) for a, b in volts]
    plant, travel, heading = run_plant(volts)
    ref_travel, ref_energy = reference(volts)
    assert np.abs(travel - ref_travel).max() < 1e-3
    assert plant.energy_j == pytest.approx(ref_energy, rel=1e-3)
    assert abs(plant.heading) > 1.0              # it did turn (several rad)


def coupled_zoh(p, h):
    """The rigid chassis of before: one shaft speed, J_eff, states [i, w, s, q], inputs [V, d]."""
    j_eff = p.rotor_inertia + p.mass_factor * p.mass * p.wheel_radius**2 / (
        2 * p.gearbox_efficiency * p.gear_ratio**2)
    ra, la, ka, dv = p.armature_resistance, p.armature_inductance, p.motor_constant, p.viscous_damping
    block = np.zeros((6, 6))
    block[0, :2], block[0, 4] = (-ra / la, -ka / la), (1 - p.brush_drop_fraction) / la
    block[1, :2], block[1, 5] = (ka / j_eff, -dv / j_eff), -1 / j_eff
    block[2, 1] = p.wheel_radius / p.gear_ratio
    block[3, 0] = 1.0
    return expm(block * h)


@pytest.mark.parametrize("slope", [0.0, 13.0, -47.0])
def test_equal_voltages_step_as_the_rigid_chassis(slope):
    """From a symmetric state, one coarse period with equal voltages is the old coupled model's
    exact ZOH step (written out here), to rounding; left and right stay equal bit for bit."""
    plant = Plant(P, Terrain("slope", (1000.0,), (slope,)), TS, s0=10.0)
    i0, w0 = 0.4, 150.0
    plant.x[0:4] = [i0, i0, w0, w0]
    assert not plant._needs_fine_step()
    v = 4.0
    d = road_torque(P, w0 * P.meters_per_motor_radian, math.radians(slope))
    e = coupled_zoh(P, TS)
    i1, w1, ds, dq = e[:4] @ np.array([i0, w0, 0.0, 0.0, v, d])
    plant.step(v, v)
    assert plant.x[0:4] == pytest.approx([i1, i1, w1, w1], rel=1e-12)
    assert plant.wheel_travel == pytest.approx((10.0 + ds, 10.0 + ds), rel=1e-14)
    assert plant.energy_j == pytest.approx(2 * v * dq, rel=1e-12)
    assert plant.x[0] == plant.x[1] and plant.x[2] == plant.x[3] and plant.heading == 0.0


def test_equal_voltages_derivatives_are_the_rigid_chassis():
    j_eff = P.effective_inertia
    model = DriveModel(P, DITCH)
    rng = np.random.default_rng(0)
    for _ in range(20):
        i, w, s = rng.uniform(-1, 1), rng.uniform(-300, 300), rng.uniform(0, 4.3)
        v = rng.uniform(-12, 12)
        dx = model.derivatives([i, i, w, w, s, s, 0.0, 0.0], v, v)
        d = road_torque(P, w * P.meters_per_motor_radian, math.radians(DITCH.slope_deg(s)))
        domega = (P.motor_constant * i - P.viscous_damping * w - d) / j_eff
        assert dx[2] == pytest.approx(domega, rel=1e-12, abs=1e-9) and dx[2] == dx[3]
        domega_mean, t_mech = model.load_terms([i, i, w, w, s, s, 0.0, 0.0])
        assert domega_mean == pytest.approx(domega, rel=1e-12, abs=1e-9)
        assert t_mech[0] == t_mech[1] == pytest.approx(P.reflected_inertia * domega + d, rel=1e-12, abs=1e-15)


# Whole closed-loop ditch runs whose two motors get equal voltages, as the rigid-chassis model
# (commit c3db7c8, before the yaw degree of freedom) computed them, with
#   rec = run_offline(make_scenario(controller, seed=0, overrides=overrides))
#   rec.metrics()["energy_j"], rec.meta["final_s_m"]
# current_adc_noise = 0 makes the two motors' readings, and so their commands, equal (with the
# default noise the estimators, and so the voltages, differ between motors; those runs change).
RIGID_CHASSIS_RUNS = [
    ("pid", {"current_adc_noise": 0.0}, 45.18644698753679, 4.643089379425397),
    ("dmc-voltage", {"current_adc_noise": 0.0}, 45.841113724341334, 3.7157344379089974),
    ("dmc-current", None, 45.921905890587134, 3.701704728909936),
    ("open-loop", None, 5.682049079534932, 3.1628293508082974),
]


@pytest.mark.parametrize("controller, overrides, energy_j, final_s_m", RIGID_CHASSIS_RUNS)
def test_straight_runs_keep_their_results(controller, overrides, energy_j, final_s_m):
    headings = []

    def spy(k, fw, plant, counts, adc):
        headings.append(plant.heading)
        assert counts[0] == counts[1]
        return fw.step(counts, adc)

    # dmc-current's pin predates its Kalman filter (it ran on the count difference then, and
    # still does here): the rigid model's figures are what this test keeps.
    extra = {"estimator": "difference"} if controller == "dmc-current" else {}
    rec = run_offline(make_scenario(controller, seed=0, overrides=overrides, **extra), step=spy)
    assert rec.metrics()["energy_j"] == pytest.approx(energy_j, rel=1e-9)
    assert rec.meta["final_s_m"] == pytest.approx(final_s_m, rel=1e-9)
    assert set(headings) == {0.0}
