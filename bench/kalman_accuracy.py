"""Accuracy and cost of the fixed-point Kalman filter on a seeded 14 s ditch run.

    python bench/kalman_accuracy.py [--seed 0] [--drive pid|voltage] [--feedback raw|kalman]
    python bench/kalman_accuracy.py --drive dmc-current [--preset dmc-current-momentum] [--seed 0]

The plant emulator (Plant + Sensors) crosses the ditch under the paper's PID (on the raw encoder
speed by default, as the firmware does today; --feedback kalman closes it on the filtered speed)
or under an open-loop voltage profile (a 1 s ramp to 4 V plus a 1 V sine at 0.4 Hz). Per motor,
the raw encoder-difference odometry and the Kalman filter see the same readings. Printed:

  * wheel speed RMS error against the plant's true speed at the sampling instant: Kalman and raw;
  * current RMS error against the plant's true mean current over the period: the Kalman signed
    estimate, and the raw ADC reading (a magnitude: what the firmware has without the filter);
  * time per update call, Kalman and encoder difference, timed call by call in the same run
    (median, with the timer's own overhead subtracted), and their ratio.

--drive dmc-current runs a current-mode preset (dmc-current, or --preset dmc-current-momentum)
through the offline runner twice, closed on the current-drive filter (KalmanCurrentQ16) and on
the count difference (--estimator difference, as before the filter took current-mode drives):
speed RMS error of each estimator against the plant's truth (the filter's loop also runs a
count difference on the same readings), the supervisor's peak running innovations, and each
run's energy over the window and to the finish line.
"""
from __future__ import annotations

import argparse
import math
import statistics
import time

from firmware.encoder import EncoderOdometry
from firmware.fixedpoint import from_q, to_q
from firmware.kalman import KalmanQ16
from firmware.pid import PidQ16
from plant_emulator.model import W_L, Plant
from plant_emulator.params import load_params
from plant_emulator.sensors import Sensors
from plant_emulator.terrain import DITCH
from tools.kalman_design import design

TS = 0.02
DURATION = 14.0
SPEED_REF = 0.35


def rms(values) -> float:
    return math.sqrt(sum(v * v for v in values) / len(values))


def current_run(preset: str, seed: int, estimator: str) -> None:
    """One run of a current-mode preset closed on `estimator`; prints its errors and energy."""
    from hil.offline import run_offline
    from hil.scenario import preset_scenario

    sc = preset_scenario(preset, seed=seed, estimator=estimator)
    p = sc.params
    odo = EncoderOdometry(p.encoder_counts_per_rev, p.encoder_modulus, sc.ts)
    err_est: list[float] = []
    err_raw: list[float] = []
    peak = [0, 0]

    def step(k, core, plant, counts, adc):
        truth = plant.x[W_L] / p.gear_ratio
        raw = from_q(odo.update(counts[0]))
        out = core.step(counts, adc)
        if k > 0:
            err_est.append(from_q(core.speed_q[0]) - truth)
            err_raw.append(raw - truth)
        if core.kalman is not None:
            peak[0] = max(peak[0], *core.supervisor.innov_p)
            peak[1] = max(peak[1], *core.supervisor.innov_i)
        return out
    rec = run_offline(sc, step=step)
    m = rec.metrics()
    line = f"  closed on {estimator:10s}: its speed {rms(err_est):.4f} (max {max(map(abs, err_est)):.3f})"
    if estimator == "kalman":
        line += (f", count difference on the same readings {rms(err_raw):.4f}, ratio "
                 f"{rms(err_raw) / rms(err_est):.2f}; supervisor peaks {from_q(peak[0]):.3f} counts, "
                 f"{from_q(peak[1]):.4f} A")
    print(line)
    finish = m.get("energy_to_finish_j")
    print(f"    energy {m['energy_j']:.3f} J over {sc.duration:g} s"
          + (f", {finish:.3f} J to the finish line" if isinstance(finish, float) else "")
          + f"; crossed {m['crossed']}, faults {rec.meta['faults'] or 'none'}")


def current_drive(preset: str, seed: int) -> None:
    """The current-mode preset closed on the filter and on the count difference."""
    print(f"{preset} on the ditch, seed {seed}: speed RMS error against the plant (rad/s, left motor)")
    for estimator in ("kalman", "difference"):
        current_run(preset, seed, estimator)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--drive", choices=("pid", "voltage", "dmc-current"), default="pid")
    ap.add_argument("--preset", choices=("dmc-current", "dmc-current-momentum"), default="dmc-current",
                    help="with --drive dmc-current")
    ap.add_argument("--feedback", choices=("raw", "kalman"), default="raw",
                    help="speed the PID acts on (with --drive pid)")
    args = ap.parse_args()
    if args.drive == "dmc-current":
        current_drive(args.preset, args.seed)
        return

    params = load_params()
    des = design(params, TS)
    plant, sensors = Plant(params, DITCH, TS), Sensors(params, args.seed)
    odo = [EncoderOdometry(params.encoder_counts_per_rev, params.encoder_modulus, TS) for _ in range(2)]
    kal = [KalmanQ16(des.constants, ts=TS) for _ in range(2)]
    lim = params.battery_voltage
    pids = [PidQ16(10.0, 0.7, 0.01, TS, -lim, lim) for _ in range(2)]
    ref_q = to_q(SPEED_REF / params.wheel_radius)
    clock = time.perf_counter_ns
    n = int(round(DURATION / TS))
    u_q = [0, 0]
    t_kal, t_odo, t_nil = [], [], []
    err_kal, err_raw, err_i, err_mag = [], [], [], []
    for k in range(n):
        counts, adc = sensors.read(plant.wheel_travel, plant.mean_current)
        w_true = plant.x[W_L] / params.gear_ratio     # the left motor's
        i_true = plant.mean_current
        new_u = [0, 0]
        for m in (0, 1):
            t0 = clock()
            t1 = clock()
            speed_raw_q = odo[m].update(counts[m])
            t2 = clock()
            speed_kal_q, current_q = kal[m].update(counts[m], adc[m], u_q[m])
            t3 = clock()
            t_nil.append(t1 - t0)
            t_odo.append(t2 - t1)
            t_kal.append(t3 - t2)
            if k > 0 and m == 0:
                err_raw.append(from_q(speed_raw_q) - w_true)
                err_kal.append(from_q(speed_kal_q) - w_true)
                err_i.append(from_q(current_q) - i_true[m])
                err_mag.append(adc[m] / params.current_adc_counts_per_amp - i_true[m])
            if args.drive == "pid":
                fb = speed_kal_q if args.feedback == "kalman" else speed_raw_q
                new_u[m] = pids[m].update(ref_q, fb)
            else:
                t = k * TS
                new_u[m] = to_q(4.0 * min(t, 1.0) + math.sin(2.0 * math.pi * 0.4 * t))
        u_q = new_u
        plant.step(from_q(u_q[0]), from_q(u_q[1]))

    nil = statistics.median(t_nil)
    med_kal = statistics.median(t_kal) - nil
    med_odo = statistics.median(t_odo) - nil
    drive = f"PID on the {args.feedback} speed" if args.drive == "pid" else "open-loop voltage profile"
    print(f"ditch, {DURATION:g} s, Ts {TS} s, seed {args.seed}, {drive}; final s {plant.distance:.3f} m "
          f"of {DITCH.length_m:.1f} m, energy {plant.energy_j:.2f} J")
    print(f"wheel speed RMS error (rad/s), {len(err_kal)} samples, left motor:")
    print(f"  Kalman                 {rms(err_kal):.4f}   (max {max(map(abs, err_kal)):.4f})")
    print(f"  raw encoder difference {rms(err_raw):.4f}   (max {max(map(abs, err_raw)):.4f}; "
          f"resolution {2 * math.pi / (params.encoder_counts_per_rev * TS):.4f})")
    print(f"  ratio raw/Kalman       {rms(err_raw) / rms(err_kal):.1f}")
    print("current RMS error against the true mean current (A):")
    print(f"  Kalman, signed         {rms(err_i):.4f}")
    print(f"  raw ADC magnitude      {rms(err_mag):.4f}   (ADC noise alone "
          f"{math.sqrt(params.current_adc_noise ** 2 + 1 / 12) / params.current_adc_counts_per_amp:.4f})")
    print(f"update time per call (median of {len(t_kal)}, timer overhead {nil:.0f} ns subtracted):")
    print(f"  Kalman                 {med_kal / 1000:.2f} us   (p99 "
          f"{(sorted(t_kal)[int(0.99 * len(t_kal))] - nil) / 1000:.2f} us)")
    print(f"  encoder difference     {med_odo / 1000:.2f} us")
    print(f"  ratio                  {med_kal / med_odo:.1f}")


if __name__ == "__main__":
    main()
