"""The fixed-point Kalman filter (firmware/kalman.py) against its design (tools/kalman_design.py)
and filterpy's KalmanFilter, on measurement sequences from the plant emulator."""
import dataclasses
import json
import math

import numpy as np
import pytest
from filterpy.kalman import KalmanFilter

from firmware.core import FirmwareCore
from firmware.encoder import EncoderOdometry
from firmware.fixedpoint import from_q, to_q
from firmware.image import ImageError, image_files, load_image_files
from firmware.kalman import KalmanCurrentQ16, KalmanQ16
from firmware.pid import PidQ16
from firmware.supervisor import INNOVATION_SHIFT
from hil.controllers import CONTROLLERS
from hil.flash import firmware_config, firmware_documents
from hil.offline import run_offline
from hil.scenario import preset_scenario
from plant_emulator.model import W_L, Plant
from plant_emulator.params import load_params
from plant_emulator.sensors import Sensors
from plant_emulator.terrain import DITCH
from tools.kalman_design import (
    ReferenceCurrentFilter,
    ReferenceFilter,
    W,
    current_fixed_point_error_bound,
    design,
    design_current,
    fixed_point_error_bound,
    write_constants,
)

TS = 0.02
N_STEPS = 700  # the paper's 14 s


@pytest.fixture(scope="module")
def params():
    return load_params()


@pytest.fixture(scope="module")
def des(params):
    return design(params, TS)


def simulate(params, seed, profile="voltage"):
    """Seeded ditch run. profile 'voltage': a 1 s ramp to 4 V plus a 1 V sine at 0.4 Hz, open
    loop (the robot rolls down regenerating, braked by its back-emf, then climbs the 13 deg ramp
    slowly); 'pid': the
    paper's PID on the raw encoder speed (voltage steps of volts every period). Returns per period
    (raw count, adc, u_prev_q, true wheel speed at the sample, true mean current of the period
    just ended), all for the left motor."""
    plant, sensors = Plant(params, DITCH, TS), Sensors(params, seed)
    odo = EncoderOdometry(params.encoder_counts_per_rev, params.encoder_modulus, TS)
    pid = PidQ16(10.0, 0.7, 0.01, TS, -params.battery_voltage, params.battery_voltage)
    ref_q = to_q(0.35 / params.wheel_radius)
    rows, u_q = [], 0
    for k in range(N_STEPS):
        counts, adc = sensors.read(plant.wheel_travel, plant.mean_current)
        rows.append((counts[0], adc[0], u_q, plant.x[W_L] / params.gear_ratio, plant.mean_current[0]))
        speed_q = odo.update(counts[0])
        if profile == "pid":
            u_q = pid.update(ref_q, speed_q)
        else:
            t = k * TS
            u_q = to_q(4.0 * min(t, 1.0) + math.sin(2.0 * math.pi * 0.4 * t))
        plant.step(from_q(u_q), from_q(u_q))
    return rows


@pytest.fixture(scope="module", params=["voltage", "pid"])
def run(request, params):
    return request.param, simulate(params, seed=7, profile=request.param)


def run_fixed(des, rows, count_offset=0, adc_override=None):
    kf = KalmanQ16(des.constants, ts=TS)
    out = []
    for count, adc, u_q, _, _ in rows:
        raw = (count + count_offset) % des.constants["encoder_modulus"]
        w, i = kf.update(raw, adc if adc_override is None else adc_override, u_q)
        out.append((w, i, kf.negative))
    return out


def test_fixed_point_agrees_with_filterpy_within_bound(des, run):
    name, rows = run
    fixed = run_fixed(des, rows)
    ref = ReferenceFilter(des)
    floats, signs = [], []
    for count, adc, u_q, _, _ in rows:
        floats.append(ref.update(count, adc, from_q(u_q)))
        signs.append(ref.negative)
    # Both choose the same sign of |I| every period (the bound assumes it).
    assert [s for _, _, s in fixed[1:]] == signs[1:]
    # Each operand's maximum with a margin of 2 (the first-order term of the derivation).
    bound = fixed_point_error_bound(des, {k: 2.0 * v for k, v in ref.maxima.items()})
    dw = max(abs(from_q(w) - wf) for (w, _, _), (wf, _) in zip(fixed, floats))
    di = max(abs(from_q(i) - i_f) for (_, i, _), (_, i_f) in zip(fixed, floats))
    assert dw <= bound["speed"], (name, dw, bound["speed"])
    assert di <= bound["current"], (name, di, bound["current"])
    # The bound is meaningful: far below the filter's own accuracy (and the encoder's 0.42 rad/s).
    assert bound["speed"] < 0.01 * math.sqrt(des.P_post[W, W])
    # Not vacuous the other way either: the fixed point does differ from the float.
    assert dw > 0


def test_design_gain_is_filterpy_steady_state(des):
    """Iterating filterpy's own predict/update from a vague prior converges to the design's gain
    and covariance (the Riccati solution)."""
    kf = KalmanFilter(dim_x=5, dim_z=2)
    kf.F, kf.H, kf.Q, kf.R = des.F, des.H, des.Q, des.R
    kf.P = np.eye(5) * 100.0
    for _ in range(2000):
        kf.predict()
        kf.update(np.zeros((2, 1)))
    np.testing.assert_allclose(kf.K, des.K, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(kf.P, des.P_post, rtol=1e-6, atol=1e-12)
    assert max(abs(np.linalg.eigvals(des.closed_loop))) < 1.0


def rms(values):
    return math.sqrt(sum(v * v for v in values) / len(values))


def test_filtered_speed_beats_raw_encoder_difference(des, run, params):
    name, rows = run
    fixed = run_fixed(des, rows)
    odo = EncoderOdometry(params.encoder_counts_per_rev, params.encoder_modulus, TS)
    raw = [from_q(odo.update(r[0])) for r in rows]
    truth = [r[3] for r in rows]
    e_kal = rms([from_q(w) - t for (w, _, _), t in zip(fixed[1:], truth[1:])])
    e_raw = rms([r - t for r, t in zip(raw[1:], truth[1:])])
    assert e_kal < e_raw, (name, e_kal, e_raw)
    # The signed current: the ADC gives only |I|, the filter finds the sign (the downhill
    # regenerates, I < 0), so it is far closer to the truth than the magnitude is.
    mean_i = [r[4] for r in rows]
    e_i = rms([from_q(i) - t for (_, i, _), t in zip(fixed[1:], mean_i[1:])])
    e_mag = rms([r[1] / params.current_adc_counts_per_amp - t for r, t in zip(rows[1:], mean_i[1:])])
    assert min(mean_i) < -0.5          # the run does regenerate
    assert e_i < e_mag, (name, e_i, e_mag)
    # ... and within a few ADC noise levels overall (zero crossings and load steps included).
    assert e_i < 3.0 * math.sqrt(des.R[1, 1])


def test_current_sign_right_wherever_the_current_is_clear(des, run):
    """No mirror lock-in: wherever the true current is clearly away from zero (twice the
    encoder-sign threshold), the filter has chosen its sign right; and the run does exercise
    both signs, including the zero crossings at the downhill entry and exit."""
    _, rows = run
    fixed = run_fixed(des, rows)
    clear = [(neg, r[4]) for (_, _, neg), r in zip(fixed[1:], rows[1:]) if abs(r[4]) > 2 * des.sign_threshold]
    assert sum(i < 0 for _, i in clear) > 50 and sum(i > 0 for _, i in clear) > 50
    wrong = [i for neg, i in clear if neg != (i < 0)]
    assert not wrong, wrong


def test_encoder_only_when_adc_clipped(des, run, params):
    """A reading at full scale carries no current information: the filter then uses the
    encoder alone, and still beats the raw difference."""
    name, rows = run
    fixed = run_fixed(des, rows, adc_override=params.current_adc_full_scale)
    odo = EncoderOdometry(params.encoder_counts_per_rev, params.encoder_modulus, TS)
    raw = [from_q(odo.update(r[0])) for r in rows]
    truth = [r[3] for r in rows]
    assert rms([from_q(w) - t for (w, _, _), t in zip(fixed[1:], truth[1:])]) < \
        rms([r - t for r, t in zip(raw[1:], truth[1:])])


def test_counter_wrap_is_invisible(des, run):
    """Only count differences enter: a counter that starts just below the wrap gives the very
    same estimates, bit for bit."""
    _, rows = run
    modulus = des.constants["encoder_modulus"]
    offset = modulus - rows[0][0] - 5     # wraps 5 counts into the run
    assert run_fixed(des, rows, count_offset=offset) == run_fixed(des, rows)


def test_start_in_motion_converges(des, run):
    """A firmware restart mid-run (the filter believes the robot at rest, it is rolling at
    speed, possibly regenerating) converges within a few periods, and to the right sign."""
    _, rows = run
    start = max(range(len(rows)), key=lambda k: rows[k][3])     # the fastest moment
    assert rows[start][3] > 3.0
    kf = KalmanQ16(des.constants, ts=TS)
    errors = []
    for count, adc, u_q, w_true, i_true in rows[start:start + 30]:
        w, i = kf.update(count, adc, u_q)
        errors.append((abs(from_q(w) - w_true), abs(from_q(i) - i_true)))
    assert errors[1][0] > 1.0                        # it did start wrong
    assert max(e for e, _ in errors[10:]) < 0.2      # rad/s: within the raw difference's half-count
    assert max(e for _, e in errors[10:]) < 0.03     # A


def test_first_sample_initialises():
    kf = KalmanQ16(design(load_params(), TS).constants)
    assert kf.update(12345, 900, to_q(3.0)) == (0, 0)
    assert kf.total == 0
    # No motion, no voltage, no current: it stays at rest.
    for _ in range(50):
        w, i = kf.update(12345, 0, 0)
    assert abs(from_q(w)) < 1e-3 and abs(from_q(i)) < 1e-3


def test_constants_round_trip_through_json(des, run, tmp_path):
    _, rows = run
    path = tmp_path / "kalman.json"
    write_constants(des, path)
    loaded = json.loads(path.read_text())
    assert loaded == des.constants
    kf = KalmanQ16(loaded)
    assert [kf.update(r[0], r[1], r[2]) for r in rows] == [(w, i) for w, i, _ in run_fixed(des, rows)]


@pytest.mark.parametrize("kwargs, word", [
    ({"ts": 0.0}, "ts"), ({"ts": -0.02}, "ts"), ({"ts": float("nan")}, "ts"),
    ({"load_noise": 0.0}, "load_noise"), ({"load_noise": -1.0}, "load_noise"),
    ({"speed_noise": 0.0}, "speed_noise"), ({"encoder_var": -1 / 12}, "encoder_var"),
    ({"adc_noise_counts": 0.0}, "adc_noise"), ({"sign_sigmas": 0.0}, "sign_sigmas"),
    ({"load_noise": "big"}, "load_noise"),
])
def test_bad_design_input_raises(params, kwargs, word):
    with pytest.raises(ValueError, match=word):
        design(params, **kwargs)


def test_bad_constants_raise(des):
    with pytest.raises(ValueError, match="format"):
        KalmanQ16({"format": "something else"})
    broken = json.loads(json.dumps(des.constants))
    del broken["coef_q24"]["k1i"]
    with pytest.raises(ValueError, match="k1i"):
        KalmanQ16(broken)
    with pytest.raises(ValueError, match="Ts"):
        KalmanQ16(des.constants, ts=0.01)


def test_cli_writes_constants(tmp_path, capsys):
    from tools.kalman_design import main
    out = tmp_path / "k.json"
    assert main(["--out", str(out)]) == 0
    assert json.loads(out.read_text())["format"] == "x80hil-kalman-3"   # -3: the "model" field
    assert main(["--ts", "0", "--out", str(tmp_path / "bad.json")]) == 2
    assert "ts" in capsys.readouterr().err
    assert not (tmp_path / "bad.json").exists()


# ---- the current-commanded drive's filter (KalmanCurrentQ16, design_current) ------------------



def current_run(preset, seed):
    """A closed-loop offline run of a current-mode preset with the image's filter in the loop:
    per period the left motor's (raw count, adc, applied current setpoint Q16, true wheel speed
    at the sample, true mean current), the core's speed and current, and the supervisor's peak
    running means of |innovation| over both motors."""
    sc = preset_scenario(preset, seed=seed)
    rows, est, peak = [], [], {"p": 0, "i": 0}

    def step(k, core, plant, counts, adc):
        rows.append((counts[0], adc[0], core.command_q[0], plant.x[W_L] / sc.params.gear_ratio,
                     plant.mean_current[0]))
        out = core.step(counts, adc)
        est.append((from_q(core.speed_q[0]), from_q(core.current_q[0])))
        peak["p"] = max(peak["p"], *core.supervisor.innov_p)
        peak["i"] = max(peak["i"], *core.supervisor.innov_i)
        return out
    rec = run_offline(sc, step=step)
    return sc, rows, est, peak, rec


@pytest.fixture(scope="module", params=["dmc-current", "dmc-current-momentum"])
def crun(request):
    return current_run(request.param, seed=3)


def test_current_mode_runs_with_the_filter(crun):
    sc, *_ = crun
    core = FirmwareCore(firmware_config(sc), CONTROLLERS[sc.controller].factory(firmware_config(sc)))
    assert core.kalman is not None and all(isinstance(kf, KalmanCurrentQ16) for kf in core.kalman)


def test_current_filter_agrees_with_filterpy_within_bound(crun):
    sc, rows, est, _, _ = crun
    des = design_current(sc.params, sc.ts, voltage_limit=sc.voltage_limit)
    assert des.constants == firmware_config(sc).kalman          # the image's own constants
    kf, ref = KalmanCurrentQ16(des.constants, ts=sc.ts), ReferenceCurrentFilter(des)
    fixed, floats, signs, modes = [], [], [], []
    for count, adc, u_q, _, _ in rows:
        fixed.append(kf.update(count, adc, u_q))
        signs.append(kf.negative)
        modes.append(kf.fast > 0 or (kf.innovation_p > kf.gate or kf.innovation_p < -kf.gate))
        floats.append(ref.update(count, adc, from_q(u_q)))
    # The very filter the core ran.
    assert [(from_q(w), from_q(i)) for w, i in fixed] == est
    assert ref.negative is signs[-1] and all(a < kf.full_scale for _, a, *_ in rows)
    assert sum(ref.modes) > 0 and sum(ref.modes) < len(ref.modes) / 4   # both gains exercised
    bound = current_fixed_point_error_bound(des, {k: 2.0 * v for k, v in ref.maxima.items()}, ref.modes)
    dw = max(abs(from_q(w) - wf) for (w, _), (wf, _) in zip(fixed, floats))
    di = max(abs(from_q(i) - i_f) for (_, i), (_, i_f) in zip(fixed, floats))
    assert 0 < dw <= bound["speed"] and di <= bound["current"], (dw, bound)
    assert bound["speed"] < 0.01 * math.sqrt(des.P_post[1, 1])


def test_current_design_gains_are_filterpy_steady_state(params):
    """filterpy's own predict/update from a vague prior converges to both design gains."""
    des = design_current(params, TS, voltage_limit=4.3)
    fast = design_current(params, TS, voltage_limit=4.3, load_noise=des.constants["noise"]["step_load_noise_a"])
    for d, gain in ((des, des.K), (fast, des.K_fast)):
        kf = KalmanFilter(dim_x=3, dim_z=1)
        kf.F, kf.H, kf.Q, kf.R = d.F, d.H, d.Q, d.R
        kf.P = np.eye(3) * 100.0
        for _ in range(3000):
            kf.predict()
            kf.update(np.zeros((1, 1)))
        np.testing.assert_allclose(kf.K, gain, rtol=1e-6, atol=1e-9)
    # The input matrix is the mechanics' ZOH: a constant current from rest on no load gives
    # the closed form w = b*I*(1 - exp(-a t))/a.
    p = params
    j = p.effective_inertia
    a, b = p.viscous_damping / j, p.motor_constant / (j * p.gear_ratio)
    assert des.G[1, 0] == pytest.approx(b * (1 - math.exp(-a * TS)) / a, rel=1e-9)
    assert des.F[1, 2] == pytest.approx(-des.G[1, 0], rel=1e-12)


def test_current_estimate_beats_count_difference_against_the_plant(crun):
    sc, rows, est, _, _ = crun
    p = sc.params
    odo = EncoderOdometry(p.encoder_counts_per_rev, p.encoder_modulus, sc.ts)
    raw = [from_q(odo.update(r[0])) for r in rows]
    e_kal = rms([w - r[3] for (w, _), r in zip(est[1:], rows[1:])])
    e_raw = rms([w - r[3] for w, r in zip(raw[1:], rows[1:])])
    assert e_kal < 0.6 * e_raw, (e_kal, e_raw)
    # The current is the signed ADC reading: within its noise of the truth, the sign included
    # (the run regenerates on the downhill), but for a period or two where the load steps while
    # the loop sits at its voltage limit (the downhill's entry: the limit's current at the lagging
    # speed estimate still has the command's sign).
    assert min(r[4] for r in rows) < -0.5
    sigma = math.sqrt(p.current_adc_noise ** 2 + 1 / 12) / p.current_adc_counts_per_amp
    errors = sorted(abs(i - r[4]) for (_, i), r in zip(est[1:], rows[1:]))
    assert errors[len(errors) // 2] < sigma and errors[-3] < 4 * sigma, errors[-3:]
    assert rms(errors) < 3 * sigma


def test_current_runs_stay_well_inside_the_supervisor_limits(crun):
    sc, _, _, peak, rec = crun
    lim = firmware_config(sc).supervisor
    assert rec.meta["faults"] == []
    assert 0 < peak["p"] < to_q(lim.innovation_counts) / 3
    assert 0 < peak["i"] < to_q(lim.innovation_amps) / 3


def test_a_dead_current_adc_trips_the_current_filter(crun):
    """The current innovation is meaningful: an ADC stuck at 0 from period 300 trips the
    estimator check (the running mean reaches the limit within a few 2^INNOVATION_SHIFT)."""
    sc, *_ = crun
    hit = {}

    def step(k, core, plant, counts, adc):
        out = core.step(counts, adc if k < 300 else (0, 0))
        if core.faults and "k" not in hit:
            hit["k"] = k
        return out
    rec = run_offline(sc, step=step)
    assert rec.meta["faults"][0]["errors"] == ["ErrEstimator"]
    assert 300 <= hit["k"] < 300 + 3 * (1 << INNOVATION_SHIFT)


def test_current_counter_wrap_is_invisible(crun):
    sc, rows, _, _, _ = crun
    const = firmware_config(sc).kalman

    def run(offset):
        kf = KalmanCurrentQ16(const, ts=sc.ts)
        return [kf.update((c + offset) % const["encoder_modulus"], a, u) for c, a, u, _, _ in rows]
    assert run(const["encoder_modulus"] - rows[0][0] - 5) == run(0)


def test_image_refuses_tampered_or_mismatched_kalman_constants():
    sc = preset_scenario("dmc-current")
    docs = firmware_documents(sc)
    files = image_files(sc.controller, docs)
    assert load_image_files(files).config.kalman["model"] == "current"
    tampered = dict(files)
    tampered["kalman.json"] = files["kalman.json"].replace(b'"step_hold": 5', b'"step_hold": 6')
    with pytest.raises(ImageError, match="sha256"):
        load_image_files(tampered)

    def with_kalman(doc):
        return load_image_files(image_files(sc.controller, {**docs, "kalman": doc}))
    with pytest.raises(ImageError, match="gain table commands the current"):
        with_kalman(design(sc.params, sc.ts).constants)
    with pytest.raises(ImageError, match="inner-loop limit"):
        with_kalman(design_current(sc.params, sc.ts, voltage_limit=6.0).constants)
    with pytest.raises(ImageError, match="predates"):
        with_kalman({**design(sc.params, sc.ts).constants, "format": "x80hil-kalman-2"})
    with pytest.raises(ImageError, match="unknown model"):
        with_kalman({**docs["kalman"], "model": "hydraulic"})
    other = design_current(load_params(None, {"mass": 3.0}), sc.ts, voltage_limit=sc.voltage_limit)
    with pytest.raises(ImageError, match="other robot parameters"):
        with_kalman(other.constants)
    # A voltage controller's image with the current model's constants: no gain table to compare
    # with, the inner-loop limit differs (the battery's); and the core refuses them anyway.
    pid = preset_scenario("pid")
    with pytest.raises(ImageError, match="inner-loop limit of 4.3 V, the config's is 12.0 V"):
        load_image_files(image_files("pid", {**firmware_documents(pid), "kalman": docs["kalman"]}))
    cfg = dataclasses.replace(firmware_config(pid), kalman=docs["kalman"])
    with pytest.raises(ValueError, match="'current' model; this controller commands the voltage"):
        FirmwareCore(cfg, CONTROLLERS["pid"].factory(cfg))
    with pytest.raises(ValueError, match="model"):
        KalmanCurrentQ16(design(sc.params, sc.ts).constants)


def test_cli_writes_current_constants(tmp_path):
    from tools.kalman_design import main
    out = tmp_path / "k.json"
    assert main(["--model", "current", "--voltage-limit", "4.3", "--out", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["model"] == "current" and doc["voltage_limit"] == 4.3
    assert doc == design_current(load_params(), TS, voltage_limit=4.3).constants
