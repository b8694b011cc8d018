"""`x80hil identify`: the robot's motor and road-load parameters fitted to logged runs
(tools/identify.py), written as a parameter file every command accepts (`--params`); and
`x80hil identify --validate RUN --params FILE`: a held-out run predicted with them.

Logs it reads, each as what its sensors reported:
- a deploy folder (`x80hil deploy`, best `--experiment identify`): `link.log`'s motor sensor
  packets (encoder positions, current ADs), standard packets (the motor battery) and the PWM
  commands sent, with `deploy.json`'s wiring; the period is the board's 50 ms and the plant is
  stepped at the board's 10 ms loop;
- a HIL folder (`x80hil hil`): `hil.blf`'s EncoderFeedback, CurrentFeedback and voltage
  MotorCmd frames at the run's period;
- a sim folder (`x80hil sim`): `timeseries.csv`, which holds the plant's truth, not sensor
  readings: the path distance as both wheels' counts and the mean current's magnitude as the
  AD, without quantisation or noise.
The prior is the parameter set the logs were made with (a deploy folder names it in
deploy.json; for HIL and sim folders give it with --params/--set, checked against run.json's
hash). Logs made with different parameter sets, or whose separate fits disagree beyond their
uncertainty (two robots), are refused."""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import time
from pathlib import Path
from typing import Any

import can
import numpy as np

from firmware.encoder import counter_delta
from firmware.image import load_image
from hil.pms5005 import codec
from plant_emulator.board import LOOP_PERIOD_S
from plant_emulator.params import ParamsError, RobotParams, params_document, parse_overrides, parse_params
from plant_emulator.terrain import TerrainError, parse_terrain
from tools.identify import FREE, Fit, Measurements, fit, validation_errors

from .bus import wire
from .cmd_deploy import settings_scenario
from .errors import InputError
from .files import write_atomic, write_atomic_group
from .helpformat import DefaultsHelpFormatter
from .record import read_timeseries

# Two logs of one robot: their separate estimates differ by less than this many combined SEs.
AGREEMENT_SIGMAS = 5.0
UNITS_NOTE = "fitted by x80hil identify (output error on the plant model, tools/identify.py)"


def add_parsers(sub: Any) -> None:
    p = sub.add_parser("identify", help="fit motor and road-load parameters to logged runs; validate them",
                       formatter_class=DefaultsHelpFormatter,
                       description="Fit armature resistance, motor constant, rotor inertia, viscous "
                                   "damping and rolling coefficient to deploy (best: deploy "
                                   "--experiment identify), HIL or sim folders, and write a parameter "
                                   "file (--out) with those values marked 'identified' and their "
                                   "uncertainty; or, with --validate, predict held-out runs with --params "
                                   "and print the prediction errors.")
    p.add_argument("logs", nargs="*", metavar="DIR", help="run folders to fit to")
    p.add_argument("--out", default=None, help="the parameter file to write (identification)")
    p.add_argument("--validate", nargs="+", default=None, metavar="RUN",
                   help="run folders to predict with --params (validation)")
    p.add_argument("--params", default=None,
                   help="identification: the prior (none: what the logs name, or the built-in set); "
                        "validation: the parameter file to validate")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one prior parameter (repeatable)")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the fit's or validation's summary here")
    p.set_defaults(func=cmd_identify)


# -- reading logs ------------------------------------------------------------------------------------
def _sha256(*paths: Path) -> str:
    h = hashlib.sha256()
    for path in paths:
        h.update(path.read_bytes())
    return h.hexdigest()


def _json(path: Path) -> Any:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"cannot read {path}: {exc}") from None


def read_deploy(folder: Path) -> tuple[Measurements, RobotParams, float | None]:
    settings = _json(folder / "deploy.json")
    try:
        lines = (folder / "link.log").read_text().splitlines()
        wiring = settings["wiring"]
        channels = (wiring["left_channel"], wiring["right_channel"])
        signs = (wiring["left_sign"], wiring["right_sign"])
        sc = settings_scenario(settings)
    except (OSError, KeyError, TypeError) as exc:
        raise InputError(f"{folder}: not a deploy folder ({exc})") from None
    image = load_image(folder / "image")
    if sc.params.sha256 != image.params_sha256:
        raise InputError(f"{folder}: deploy.json's parameters are not the ones its image was made for")
    modulus = sc.params.encoder_modulus
    rx, tx = codec.StreamParser(expect_rid=codec.PC_ID), codec.StreamParser(expect_rid=codec.BOARD_ID)
    packets: list[tuple[tuple[int, int], tuple[int, int]]] = []      # wheel-forward counts, ADs
    commands: dict[int, tuple[float, float]] = {}                     # packet index -> volts
    battery: float | None = None
    for line in lines:
        try:
            _, direction, hex_text = line.split(" ")
            data = bytes.fromhex(hex_text)
        except ValueError:
            raise InputError(f"{folder}/link.log: malformed line {line[:60]!r}") from None
        if direction == "tx":
            for msg in tx.feed(data):
                if (isinstance(msg, codec.AllMotorCommand) and msg.did == codec.MOTOR_PWM_CTRL_ALL
                        and packets and len(packets) - 1 not in commands and battery is not None):
                    pwm = [msg.values[ch] for ch in channels]
                    if None in pwm:
                        continue
                    v_cmd = [(int(value or 0) - codec.PWM_NEUTRAL) / codec.PWM_NEUTRAL * battery * sign
                             for value, sign in zip(pwm, signs)]
                    commands[len(packets) - 1] = (v_cmd[0], v_cmd[1])
            continue
        for msg in rx.feed(data):
            if isinstance(msg, codec.StandardSensorData):
                battery = codec.motor_battery_volts(msg.motor_battery_ad)
            elif isinstance(msg, codec.MotorSensorData):
                pos = tuple(msg.encoder_pos[ch] if sign > 0 else (-msg.encoder_pos[ch]) % modulus
                            for ch, sign in zip(channels, signs))
                packets.append(((pos[0], pos[1]), (msg.current_ad[channels[0]], msg.current_ad[channels[1]])))
    if not commands:
        raise InputError(f"{folder}: log too short: no command was sent")
    first, last = min(commands), max(commands)
    last = min(last, len(packets) - 2)                 # the packet after it reports its current
    if last <= first:
        raise InputError(f"{folder}: log too short: {len(commands)} commands")
    if len({packets[k][0] for k in range(first + 1)}) > 1:
        raise InputError(f"{folder}: the robot moved before the first command: the fit starts from rest")
    n = last - first + 1
    volts = np.zeros((n, 2))
    held = (0.0, 0.0)
    for k in range(n):              # a packet left unanswered: the board keeps the last PWM
        held = commands.get(first + k, held)
        volts[k] = held
    counts = np.zeros((n + 1, 2))
    total = [0, 0]
    for k in range(1, n + 1):
        for w in (0, 1):
            total[w] += counter_delta(packets[first + k][0][w], packets[first + k - 1][0][w], modulus)
        counts[k] = total
    ad = np.array([packets[first + k + 1][1] for k in range(n)], dtype=float)
    run = folder / "run.json"
    energy = _json(run).get("energy_j") if run.exists() else None
    # The counter truncates in its motor's own sense: a mirrored motor's wheel-forward count is the
    # travel rounded up.
    offset = (-0.5 * signs[0], -0.5 * signs[1])
    m = Measurements(str(folder), _sha256(folder / "link.log"), sc.ts, LOOP_PERIOD_S, sc.terrain, volts, counts,
                     offset, ad, sc.params.sha256,
                     {"params_sha256": sc.params.sha256, "wiring": wiring, "kind": "deploy"})
    return m, sc.params, energy


def _run_meta(folder: Path, prior: RobotParams) -> dict[str, Any]:
    meta = _json(folder / "run.json")
    sha = meta.get("params", {}).get("sha256")
    if sha != prior.sha256:
        raise InputError(f"{folder}: mixed parameter sets: the run was made with {meta.get('params', {}).get('file')} "
                         f"(sha256 {str(sha)[:12]}), not {prior.source} ({prior.sha256[:12]}); give its "
                         "parameters with --params/--set")
    return dict(meta)


def _terrain(folder: Path, meta: dict[str, Any]) -> Any:
    try:
        return parse_terrain(meta["terrain"], source=str(folder / "run.json"))
    except (KeyError, TerrainError) as exc:
        raise InputError(f"{folder}/run.json: no usable terrain ({exc})") from None


def read_hil(folder: Path, prior: RobotParams) -> tuple[Measurements, RobotParams, float | None]:
    meta = _run_meta(folder, prior)
    enc: dict[int, tuple[int, int]] = {}
    adc: dict[int, tuple[int, int]] = {}
    cmd: dict[str, dict[int, float]] = {"MotorCmdLeft": {}, "MotorCmdRight": {}}
    with can.LogReader(str(folder / "hil.blf")) as reader:
        for msg in reader:
            try:
                name, sig = wire.decode(msg)
            except wire.WireError:
                continue
            if name == "EncoderFeedback":
                enc[sig["StepIndex"]] = (sig["CountsLeft"], sig["CountsRight"])
            elif name == "CurrentFeedback":
                adc[sig["StepIndex"]] = (sig["AdcLeft"], sig["AdcRight"])
            elif name in cmd:
                if sig["Mode"] != wire.MODES["VOLTAGE"]:
                    raise InputError(f"{folder}: a current-commanded run: the applied voltage is not in its log")
                cmd[name][sig["StepIndex"]] = float(sig["Setpoint"])
    n = int(meta["duration_s"] / meta["ts"] + 0.5) - 1
    try:
        volts = np.array([[cmd["MotorCmdLeft"][k % 65536], cmd["MotorCmdRight"][k % 65536]] for k in range(n)])
        raw = [enc[k] for k in range(n + 1)]
        ad = np.array([adc[k + 1] for k in range(n)], dtype=float)
    except KeyError as exc:
        raise InputError(f"{folder}/hil.blf: the log lacks the frames of period {exc}") from None
    counts = np.zeros((n + 1, 2))
    for k in range(1, n + 1):
        counts[k] = [counts[k - 1][w] + counter_delta(raw[k][w], raw[k - 1][w], prior.encoder_modulus)
                     for w in (0, 1)]
    volts = np.clip(volts, -prior.battery_voltage, prior.battery_voltage)
    m = Measurements(str(folder), _sha256(folder / "hil.blf"), meta["ts"], meta["ts"], _terrain(folder, meta),
                     volts, counts, (-0.5, -0.5), ad, prior.sha256, {"params_sha256": prior.sha256, "kind": "hil"})
    return m, prior, meta.get("energy_j")


def read_sim(folder: Path, prior: RobotParams) -> tuple[Measurements, RobotParams, float | None]:
    meta = _run_meta(folder, prior)
    try:
        ts_data = read_timeseries(folder / "timeseries.csv")
    except (OSError, KeyError, ValueError) as exc:
        raise InputError(f"{folder}/timeseries.csv: cannot read ({exc})") from None
    s = ts_data["s"][0::2]
    volts = np.column_stack([ts_data["v_a"][0::2], ts_data["v_a"][1::2]])
    amps = np.column_stack([ts_data["i_a"][0::2], ts_data["i_a"][1::2]])
    n = len(s)
    counts = np.zeros((n + 1, 2))
    path = np.append(s, meta["final_s_m"]) * prior.counts_per_meter
    counts[:, 0] = counts[:, 1] = path - path[0]
    ad = np.abs(amps) * prior.current_adc_counts_per_amp
    m = Measurements(str(folder), _sha256(folder / "timeseries.csv"), meta["ts"], meta["ts"],
                     _terrain(folder, meta), volts, counts, (0.0, 0.0), ad, prior.sha256,
                     {"params_sha256": prior.sha256, "kind": "sim"})
    return m, prior, meta.get("energy_j")


def read_log(folder: Path, prior: RobotParams) -> tuple[Measurements, RobotParams, float | None]:
    if not folder.is_dir():
        raise InputError(f"{folder}: no such run folder")
    if (folder / "deploy.json").is_file() and (folder / "link.log").is_file():
        return read_deploy(folder)
    if (folder / "hil.blf").is_file() and (folder / "run.json").is_file():
        return read_hil(folder, prior)
    if (folder / "timeseries.csv").is_file() and (folder / "run.json").is_file():
        return read_sim(folder, prior)
    raise InputError(f"{folder}: not a run folder (no deploy.json + link.log, hil.blf or timeseries.csv)")


# -- the command ----------------------------------------------------------------------------------
def _load(path: str | None, overrides: dict[str, float]) -> tuple[RobotParams, dict[str, Any]]:
    try:
        doc, source = params_document(path, overrides)
        return parse_params(doc, source), doc
    except ParamsError as exc:
        raise InputError(str(exc)) from None


def cmd_identify(args: argparse.Namespace) -> int:
    try:
        overrides = parse_overrides(list(args.set or []))
    except ParamsError as exc:
        raise InputError(str(exc)) from None
    if args.validate is not None:
        if args.logs or args.out:
            raise InputError("--validate predicts runs with --params: give no DIR and no --out")
        if args.params is None:
            raise InputError("--validate needs --params FILE (the identified parameters)")
        if args.json is not None and (Path(args.json).is_dir() or not Path(args.json).absolute().parent.is_dir()):
            raise InputError(f"--json {args.json}: must be a file in an existing folder")
        return validate(args, overrides)
    if not args.logs or args.out is None:
        raise InputError("say what to fit and where to write it: x80hil identify DIR... --out params.json")
    out = Path(args.out)
    for option, path in (("--out", out), ("--json", None if args.json is None else Path(args.json))):
        if path is not None and (path.is_dir() or not path.absolute().parent.is_dir()):
            raise InputError(f"{option} {path}: must be a file in an existing folder")
    given, given_doc = _load(args.params, overrides)
    logs: list[Measurements] = []
    priors: list[RobotParams] = []
    for folder in args.logs:
        m, prior, _ = read_log(Path(folder), given)
        logs.append(m)
        priors.append(prior)
    prior = priors[0]
    for m, p in zip(logs, priors):
        if p.sha256 != prior.sha256 or m.setup.get("wiring") != logs[0].setup.get("wiring"):
            raise InputError(f"mixed parameter sets: {m.name} was made with {p.source}, {logs[0].name} with "
                             f"{prior.source} (or another wiring); fit logs of one setup together")
    if (args.params is not None or overrides) and given.sha256 != prior.sha256:
        raise InputError(f"mixed parameter sets: the logs were made with {prior.source}, not {given.source}")
    doc = given_doc if (args.params is not None or overrides) else _prior_document(logs[0], prior)
    t0 = time.perf_counter()
    result = fit(logs, prior)
    result.seconds = time.perf_counter() - t0
    if len(logs) > 1:
        _check_agreement(logs, prior, result)
    identified = identified_document(doc, result, logs)
    try:
        parse_params(identified, str(out))            # what every command will load
    except ParamsError as exc:
        raise InputError(f"the fit gave an unusable parameter set: {exc}") from None
    summary = identified["_identification"]
    text = json.dumps(identified, indent=2, allow_nan=False) + "\n"
    files: dict[Path, str] = {out: text}
    if args.json:
        files[Path(args.json)] = json.dumps(summary, indent=2, allow_nan=False) + "\n"
    write_atomic_group(files)                       # both or neither
    print(report(result, logs))
    print(f"-> {out}")
    return 0


def _prior_document(m: Measurements, prior: RobotParams) -> dict[str, Any]:
    """The prior's document: a deploy's from its deploy.json settings, else the built-in file."""
    settings = _json(Path(m.name) / "deploy.json") if m.setup.get("kind") == "deploy" else {}
    scenario = settings.get("scenario", {})
    doc, _ = params_document(scenario.get("params"), scenario.get("overrides"))
    out: dict[str, Any] = dict(doc)
    return out


def _check_agreement(logs: list[Measurements], prior: RobotParams, joint: Fit) -> None:
    """Logs of one robot: each log's own fit must agree with the others' within their errors."""
    separate = [fit([m], prior) for m in logs]
    for name in FREE:
        for i in range(1, len(logs)):
            a, b = separate[0], separate[i]
            diff = abs(a.estimate[name] - b.estimate[name])
            se = math.hypot(a.standard_error[name], b.standard_error[name])
            if diff > AGREEMENT_SIGMAS * se and diff > 0.02 * abs(joint.estimate[name]):
                raise InputError(
                    f"mixed parameter sets: {name} is {a.estimate[name]:.4g} ± {a.standard_error[name]:.2g} in "
                    f"{logs[0].name} but {b.estimate[name]:.4g} ± {b.standard_error[name]:.2g} in {logs[i].name}: "
                    "logs from different robots or setups; fit them separately")


def identified_document(prior_doc: dict[str, Any], result: Fit, logs: list[Measurements]) -> dict[str, Any]:
    hashes = [m.sha256 for m in logs]
    doc: dict[str, Any] = json.loads(json.dumps(prior_doc))
    for name in result.free:
        entry = doc[name]
        lo, hi = result.ci95[name]
        doc[name] = {"value": result.estimate[name], "unit": entry["unit"], "provenance": "identified",
                     "note": f"{UNITS_NOTE}; 95 % interval [{lo:.6g}, {hi:.6g}]",
                     "standard_error": result.standard_error[name], "ci95": [lo, hi],
                     "identified_from": hashes,
                     "prior": {"value": entry["value"], "provenance": entry["provenance"],
                               "note": entry.get("note", "")}}
    for name, sep in result.separability.items():
        doc[name] = {**doc[name], "identification": f"held at its prior: {sep['verdict']}"}
    doc["_identification"] = {
        "method": "output-error least squares (scipy.optimize.least_squares) of plant_emulator.model.Plant "
                  "on the logged voltages; sensors: counter quantisation, clipped noisy magnitude AD",
        "logs": [{"folder": m.name, "sha256": m.sha256, "periods": m.n, "ts": m.ts} for m in logs],
        "free": list(result.free),
        "estimate": result.estimate, "standard_error": result.standard_error,
        "ci95": {k: list(v) for k, v in result.ci95.items()},
        "correlation": {"names": list(result.free), "matrix": result.correlation},
        "residuals": result.residuals,
        "held": result.separability,
        "current_noise_ad": result.current_noise_ad,
        "simulations": result.iterations,
        "fit_seconds": result.seconds,
    }
    return doc


def report(result: Fit, logs: list[Measurements]) -> str:
    lines = [f"identified from {len(logs)} log(s), {sum(m.n for m in logs)} periods, "
             f"{result.iterations} simulations, {result.seconds:.1f} s:"]
    prior = result.prior.values()
    for name in result.free:
        est, se = result.estimate[name], result.standard_error[name]
        lo, hi = result.ci95[name]
        rel = 100 * 1.96 * se / abs(est) if est else math.inf
        lines.append(f"  {name:22s} {est:11.5g}  SE {se:9.3g}  95 % [{lo:.5g}, {hi:.5g}] (±{rel:.1f} %)"
                     f"  prior {prior[name]:.5g}")
    pairs = [f"{a}/{b} {result.correlation[i][j]:+.2f}" for i, a in enumerate(result.free)
             for j, b in enumerate(result.free) if j > i and abs(result.correlation[i][j]) > 0.5]
    lines.append("  correlation above 0.5: " + ("; ".join(pairs) or "none"))
    for name, res in result.residuals.items():
        parts = ", ".join(f"{k} {v['rms']:.3g}" for k, v in res.items())
        lines.append(f"  residual RMS {Path(name).name}: {parts}")
    lines.append(f"  current AD noise: {result.current_noise_ad:.2f} counts SD")
    for name, sep in result.separability.items():
        r2 = "" if "R²" in sep["verdict"] else f" (R² {sep['r2_by_free']:.5f})"
        lines.append(f"  held {name}: {sep['verdict']}{r2}")
    return "\n".join(lines)


def validate(args: argparse.Namespace, overrides: dict[str, float]) -> int:
    params, _ = _load(args.params, overrides)
    rows = []
    for folder in args.validate:
        # The prior check is the log's own: read it against the parameters it was made with.
        path = Path(folder)
        if (path / "deploy.json").is_file():
            m, made_with, energy = read_log(path, params)
        else:
            made_with = _made_with(path)
            m, _, energy = read_log(path, made_with)
        ours = validation_errors(params, m, energy)
        theirs = validation_errors(made_with, m, energy)
        rows.append({"run": folder, "params": params.source, "errors": ours,
                     "with_the_runs_own_params": theirs})
        print(f"{folder}: {m.n} periods")
        for label, e in ((args.params, ours), (f"its own ({made_with.source})", theirs)):
            pct = e["energy_error_pct"]
            print(f"  {label}: speed RMS error {e['speed_rms_error_mps']:.4f} m/s (of {e['speed_rms_mps']:.3f}), "
                  f"current RMS error {e['current_rms_error_a']:.4f} A (of {e['current_rms_a']:.3f}), energy "
                  f"{e['energy_predicted_j']:.2f} J predicted vs {e['energy_measured_j']:.2f} J measured "
                  f"({'n/a' if pct is None else f'{pct:+.1f} %'}), distance {e['final_distance_predicted_m']:.3f} "
                  f"vs {e['final_distance_measured_m']:.3f} m")
    if args.json:
        write_atomic(args.json, json.dumps({"validation": rows}, indent=2, allow_nan=False) + "\n")
    return 0


def _made_with(folder: Path) -> RobotParams:
    """The built-in set for a HIL or sim folder (its run.json holds only the set's hash)."""
    params, _ = _load(None, {})
    return params
