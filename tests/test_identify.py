"""Identification (issue 9): the experiment deployed against the emulated board (over a pty with
the real commands, and in process through the same deploy loop), the fit recovering three true
parameter sets made with --set within 5 % (or its own 95 % interval, itself under 10 %), the
identified file as every command's --params, the controllers rebuilt from it driving the true
robot across the ditch within 3 % of the energy of those built from the true parameters, the
validation of a held-out ditch run, and bad data refused with nothing written."""
from __future__ import annotations

import hashlib
import json
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from firmware.deploy import IDENTIFY_BIT_S, identification_schedule
from hil.cli import build_parser, main
from hil.cmd_deploy import LEVEL, cmd_deploy
from hil.offline import build_core, run_offline
from hil.scenario import preset_scenario
from plant_emulator.board import BoardSetup, InProcessLink, Pms5005Board
from plant_emulator.params import RobotParams, load_params
from plant_emulator.terrain import DITCH
from tools.identify import FREE

TRUE_SETS = {
    "A": {"armature_resistance": 5.2, "motor_constant": 0.024, "rotor_inertia": 7e-6,
          "viscous_damping": 2e-6, "rolling_coefficient": 0.07},
    "B": {"armature_resistance": 3.6, "motor_constant": 0.017, "rotor_inertia": 3.5e-6,
          "viscous_damping": 0.5e-6, "rolling_coefficient": 0.035},
    "C": {"armature_resistance": 4.8, "motor_constant": 0.021, "rotor_inertia": 6e-6,
          "viscous_damping": 1.5e-6, "rolling_coefficient": 0.06},
}
DURATION = "30"


def set_args(values: dict[str, float]) -> list[str]:
    return [a for k, v in values.items() for a in ("--set", f"{k}={v!r}")]


def x80hil(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], capture_output=True, text=True, **kw)


def deploy_in_process(true: RobotParams, out: Path, *args: str, board_cls=Pms5005Board, terrain=LEVEL,
                      seed: int = 1) -> None:
    """`x80hil deploy ARGS --out OUT` against an emulated board with the true parameters, in this
    process (the board's InProcessLink instead of a pty: the same deploy loop, tick for tick)."""
    board = board_cls(BoardSetup(true, terrain, seed))
    parsed = build_parser().parse_args(["deploy", *args, "--out", str(out), "--no-figures"])
    assert cmd_deploy(parsed, link=InProcessLink(board)) == 0


def identify(*args: str, capsys=None) -> tuple[int, str]:
    code = main(["identify", *args])
    err = capsys.readouterr().err if capsys is not None else ""
    return code, err


def assert_recovered(doc: dict, true: dict[str, float]) -> None:
    for key in FREE:
        entry = doc[key]
        est, (lo, hi) = entry["value"], entry["ci95"]
        assert entry["provenance"] == "identified", key
        assert (hi - lo) / 2 < 0.10 * est, (key, entry)                   # the interval under 10 %
        assert abs(est - true[key]) <= max(0.05 * true[key], (hi - lo) / 2), (key, est, true[key], lo, hi)


@pytest.fixture(scope="module")
def fitted(tmp_path_factory) -> dict[str, tuple[Path, Path]]:
    """Sets B and C: the experiment in process, then `x80hil identify` (in process): (deploy
    folder, identified file) per set."""
    out = {}
    for name in ("B", "C"):
        tmp = tmp_path_factory.mktemp(name)
        true = load_params(None, TRUE_SETS[name])
        deploy_in_process(true, tmp / "dep", "--experiment", "identify", "--duration", DURATION)
        assert main(["identify", str(tmp / "dep"), "--out", str(tmp / "params.json")]) == 0
        out[name] = (tmp / "dep", tmp / "params.json")
    return out


# -- the experiment ----------------------------------------------------------------------------------
def test_schedule_is_bounded_both_ways_with_rest_steps_and_prbs():
    ts, amp = 0.05, 5.0
    v = np.array(identification_schedule(ts, 30.0, amp, seed=3))
    assert len(v) == 600 and np.abs(v).max() == pytest.approx(amp)
    assert v.max() == pytest.approx(amp) and v.min() == pytest.approx(-amp)       # both directions
    assert np.all(v[:10] == 0) and np.all(v[-10:] == 0)                            # starts and ends at rest
    assert (v == 0).mean() > 0.1                                                   # 0 V phases in between
    levels = {round(abs(x) / amp, 6) for x in v if x}
    assert {0.3, 0.4, 1.0} <= levels
    # the PRBS: level changes on its bit grid, more than a few of them, and a different seed gives others
    bit = round(IDENTIFY_BIT_S / ts)
    assert sum(1 for a, b in zip(v[:-1], v[1:]) if a != b) > 30
    assert identification_schedule(ts, 30.0, amp, seed=3) == list(v)
    assert identification_schedule(ts, 30.0, amp, seed=4) != list(v) and bit == 3


def test_experiment_over_a_pty_recovers_set_a_and_writes_a_usable_file(tmp_path):
    """The real commands: `x80hil board --pty` with set A, `x80hil deploy --experiment identify
    --port PTY`, `x80hil identify DIR --out FILE`."""
    level = tmp_path / "level.json"
    level.write_text(json.dumps(LEVEL.to_dict()))
    true = TRUE_SETS["A"]
    board = subprocess.Popen([sys.executable, "-m", "hil.cli", "board", "--pty", "--time-scale", "5",
                              "--lockstep", "--terrain", str(level), "--seed", "7", *set_args(true)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        pty = board.stdout.readline().split()[1]
        dep = tmp_path / "dep"
        r = x80hil("deploy", "--experiment", "identify", "--port", pty, "--duration", DURATION,
                   "--out", str(dep), "--no-figures", timeout=120)
        assert r.returncode == 0, r.stderr
    finally:
        board.send_signal(signal.SIGTERM)
        board.communicate(timeout=20)
    settings = json.loads((dep / "deploy.json").read_text())
    assert settings["experiment"] == {"name": "identify", "amplitude_v": 6.0} and settings["failed"] is None
    out = tmp_path / "params.json"
    r = x80hil("identify", str(dep), "--out", str(out), timeout=120)
    assert r.returncode == 0, r.stderr
    doc = json.loads(out.read_text())
    assert_recovered(doc, true)
    link_sha = hashlib.sha256((dep / "link.log").read_bytes()).hexdigest()
    assert doc["rotor_inertia"]["identified_from"] == [link_sha]
    assert doc["_identification"]["logs"][0]["sha256"] == link_sha
    # the rest keep their provenance; the unseparable ones say so
    builtin = json.loads((Path(__file__).parents[1] / "plant_emulator/data/x80.json").read_text())
    for key in ("wheel_radius", "mass", "gear_ratio", "brush_drop_fraction", "current_adc_noise"):
        assert doc[key]["provenance"] == builtin[key]["provenance"] and doc[key]["value"] == builtin[key]["value"]
    for key in ("gear_ratio", "mass", "brush_drop_fraction"):
        assert "not separable" in doc[key]["identification"], key
        assert doc["_identification"]["held"][key]["r2_by_free"] > 0.999
    corr = np.array(doc["_identification"]["correlation"]["matrix"])
    assert np.allclose(np.diag(corr), 1.0) and np.allclose(corr, corr.T)
    # every command takes it: a sim run and the Kalman design
    r = x80hil("sim", "--controller", "pid", "--params", str(out), "--duration", "1", "--out",
               str(tmp_path / "sim"), "--no-figures", timeout=120)
    assert r.returncode == 0, r.stderr
    assert json.loads((tmp_path / "sim" / "run.json").read_text())["params"]["sha256"] == load_params(out).sha256


@pytest.mark.parametrize("name", ["B", "C"])
def test_in_process_experiment_recovers_the_true_set(fitted, name):
    assert_recovered(json.loads(fitted[name][1].read_text()), TRUE_SETS[name])


def test_the_experiment_replays_bit_for_bit(fitted, tmp_path):
    r = x80hil("replay", str(fitted["B"][0]), "--out", str(tmp_path / "r"), "--no-figures", timeout=60)
    assert r.returncode == 0 and "600 commands re-computed, 600 identical" in r.stdout, r.stdout + r.stderr


# -- what the identified file is good for -----------------------------------------------------------
@pytest.mark.parametrize("preset", ["pid", "dmc-voltage-momentum"])
def test_controllers_rebuilt_from_the_identified_file_cross_on_the_true_robot_within_3_percent(fitted, preset):
    """The plant has the true parameters; the firmware (gain table, Kalman filter) is built once from
    the identified file and once from the true parameters; the ditch energies agree within 3 %."""
    true_sc = preset_scenario(preset, overrides=TRUE_SETS["B"])
    ident_core = build_core(preset_scenario(preset, params=str(fitted["B"][1])))
    with_identified = run_offline(true_sc, step=lambda k, fw, plant, counts, adc: ident_core.step(counts, adc))
    with_true = run_offline(true_sc).metrics()
    m = with_identified.metrics()
    assert m["crossed"] and with_true["crossed"]
    assert m["energy_j"] == pytest.approx(with_true["energy_j"], rel=0.03), (m["energy_j"], with_true["energy_j"])
    # and the identified file predicts the true ditch run as a plant too
    pred = run_offline(preset_scenario(preset, params=str(fitted["B"][1]))).metrics()
    assert pred["energy_j"] == pytest.approx(with_true["energy_j"], rel=0.03)


def test_validate_predicts_a_held_out_ditch_run(fitted, tmp_path, capsys):
    """A pid-50ms ditch run on the robot of set B, predicted with the identified file and with the
    prior the run was made with (the built-in set)."""
    dep = tmp_path / "ditch"
    deploy_in_process(load_params(None, TRUE_SETS["B"]), dep, "--preset", "pid-50ms", terrain=DITCH, seed=5)
    capsys.readouterr()
    report = tmp_path / "v.json"
    assert main(["identify", "--validate", str(dep), "--params", str(fitted["B"][1]), "--json", str(report)]) == 0
    printed = capsys.readouterr().out
    assert "speed RMS error" in printed and "energy" in printed
    row = json.loads(report.read_text())["validation"][0]
    ours, prior = row["errors"], row["with_the_runs_own_params"]
    measured = json.loads((dep / "run.json").read_text())["energy_j"]
    assert ours["energy_measured_j"] == pytest.approx(measured)
    assert abs(ours["energy_error_pct"]) < 5                       # the AD's sign accounting: README, +1.8 %
    assert ours["speed_rms_error_mps"] < 0.02 < prior["speed_rms_error_mps"]
    assert ours["current_rms_error_a"] < 0.02 < prior["current_rms_error_a"]
    assert ours["final_distance_predicted_m"] == pytest.approx(ours["final_distance_measured_m"], abs=0.02)


# -- bad data -------------------------------------------------------------------------------------------
class StuckEncoderBoard(Pms5005Board):
    """A board whose left encoder has stopped counting (a broken wire)."""

    def encoder_counts(self, ch: int) -> int:
        return 0 if ch == 0 else super().encoder_counts(ch)


@pytest.mark.parametrize("case, words", [
    ("short", "log too short"),
    ("constant", "no excitation"),
    ("saturated", "saturated current"),
    ("stuck", "encoder stuck: the left wheel"),
    ("other-prior", "mixed parameter sets"),
])
def test_bad_data_is_refused_and_nothing_is_written(case, words, fitted, tmp_path, capsys):
    prior = load_params()
    dep = tmp_path / "dep"
    logs = [str(dep)]
    if case == "short":
        deploy_in_process(prior, dep, "--experiment", "identify", "--duration", "7")
    elif case == "constant":
        deploy_in_process(prior, dep, "--controller", "open-loop", "--duration", "20")
    elif case == "saturated":                      # a low-resistance motor at 12 V: over the AD's 5.6 A
        deploy_in_process(load_params(None, {"armature_resistance": 1.0}), dep, "--experiment", "identify",
                          "--duration", "12", "--voltage-limit", "12")
    elif case == "stuck":
        deploy_in_process(prior, dep, "--experiment", "identify", "--duration", "12", board_cls=StuckEncoderBoard)
    else:                                          # a log made with another prior, beside set B's
        deploy_in_process(prior, dep, "--experiment", "identify", "--duration", "12", "--set", "mass=4.0")
        logs.append(str(fitted["B"][0]))
    out = tmp_path / "params.json"
    code, err = identify(*logs, "--out", str(out), capsys=capsys)
    assert code == 2 and words in err, err
    assert len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_logs_of_two_different_robots_are_refused(fitted, tmp_path, capsys):
    """Sets B and C were deployed with the same prior: only their data say they are two robots."""
    out = tmp_path / "params.json"
    code, err = identify(str(fitted["B"][0]), str(fitted["C"][0]), "--out", str(out), capsys=capsys)
    assert code == 2 and "mixed parameter sets" in err and "different robots" in err, err
    assert not out.exists()


def test_bad_command_lines(tmp_path, capsys):
    assert identify("--out", str(tmp_path / "p.json"), capsys=capsys)[0] == 2
    code, err = identify(str(tmp_path), "--out", str(tmp_path / "p.json"), capsys=capsys)
    assert code == 2 and "not a run folder" in err
    code, err = identify("--validate", str(tmp_path), capsys=capsys)
    assert code == 2 and "--validate needs --params" in err


def test_an_unwritable_json_summary_is_refused_before_the_fit(tmp_path):
    """--json into a folder that does not exist: one line, exit 2, before any log is read or
    any file written (it used to be a traceback after the fit)."""
    out = tmp_path / "p.json"
    p = subprocess.run([sys.executable, "-m", "hil.cli", "identify", str(tmp_path), "--out", str(out),
                        "--json", str(tmp_path / "missing" / "s.json")], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "--json" in p.stderr and "Traceback" not in p.stderr
    assert not out.exists()
