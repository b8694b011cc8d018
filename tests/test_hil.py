"""HIL runs: plant and firmware as separate processes over a CAN bus (python-can-remote server on
127.0.0.1 by default, SocketCAN vcan0 where it exists)."""
from __future__ import annotations

import copy
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections import deque

import can
import cantools
import numpy as np
import pytest

from firmware.node import FirmwareShell
from hil import runner
from hil.bus import wire
from hil.bus.config import BusConfig
from hil.bus.server import port_open
from hil.flash import plant_setup, write_bundle
from hil.offline import build_core, run_offline
from hil.presets import TABLE_ROWS
from hil.record import MOTOR_COLUMNS, SHARED_COLUMNS
from hil.runner import Child, HilError, HilOptions, run_hil
from hil.scenario import make_scenario
from plant_emulator.node import PlantShell
from plant_emulator.sensors import Sensors

from conftest import VCAN, child_pids, leftovers, processes_matching, session_processes, wait_gone

pytestmark = pytest.mark.hil


def _port(res) -> int:
    return int(res.hil["bus"]["channel"].rstrip("/").rsplit(":", 1)[1])


def _assert_same_record(a, b):
    """The truth frames are float32: the record agrees to float32 precision; the time, the slope
    and (voltage mode: Q16 values) the applied voltages exactly."""
    for c in SHARED_COLUMNS:
        np.testing.assert_allclose(a.shared[c], b.shared[c], rtol=2e-7, atol=1e-9, err_msg=c)
    for c in MOTOR_COLUMNS:
        np.testing.assert_allclose(a.motor[c], b.motor[c], rtol=2e-7, atol=1e-9, err_msg=c)
    assert np.array_equal(a.shared["t"], b.shared["t"])
    assert a.meta["final_s_m"] == pytest.approx(b.meta["final_s_m"], rel=1e-7)


def _loop_frames(log_path):
    """Feedback and commands per step index, from a log."""
    enc, adc, cmd = {}, {}, {}
    with can.LogReader(str(log_path)) as reader:
        for msg in reader:
            name, sig = wire.decode(msg)
            if name == "EncoderFeedback":
                enc[sig["StepIndex"]] = (sig["CountsLeft"], sig["CountsRight"])
            elif name == "CurrentFeedback":
                adc[sig["StepIndex"]] = (sig["AdcLeft"], sig["AdcRight"])
            elif name in wire.MOTOR_CMD:
                cmd.setdefault(sig["StepIndex"], [None, None])[wire.MOTOR_CMD.index(name)] = sig["Setpoint"]
    return enc, adc, cmd


@pytest.mark.timeout(120)
@pytest.mark.parametrize("controller", ["pid", "open-loop"])
def test_lockstep_hil_equals_offline(controller, bus_server, tmp_path):
    sc = make_scenario(controller, seed=3)
    res = run_hil(sc, HilOptions(bus=bus_server.config), workdir=tmp_path)
    seen = {}

    def spy(k, fw, plant, counts, adc):
        seen[k] = (counts, adc, plant.wheel_travel)
        return fw.step(counts, adc)

    off = run_offline(sc, step=spy)
    h, o = res.record.metrics(), off.metrics()
    assert h["crossed"] == o["crossed"]
    assert h["energy_j"] == pytest.approx(o["energy_j"], rel=1e-6)      # issue: within 1 %
    _assert_same_record(res.record, off)
    # The closed loop itself is the offline one bit for bit: every sensor reading the plant
    # process sent and every setpoint the firmware process sent. The readings are also what the
    # sensors make of the offline plant's wheel travels and the record's mean currents.
    enc, adc, cmd = _loop_frames(res.log_path)
    replay = Sensors(sc.params, sc.seed)
    mean_current = (0.0, 0.0)
    for k in range(sc.n_steps):
        assert enc[k] == seen[k][0] and adc[k] == seen[k][1], k
        assert replay.read(seen[k][2], mean_current) == (enc[k], adc[k]), k
        mean_current = (off.motor["i_a"][k, 0], off.motor["i_a"][k, 1])
        assert cmd[k] == [off.motor["v_a"][k, 0], off.motor["v_a"][k, 1]], k    # voltage mode
    assert res.hil["lost_total"] == 0 and res.hil["out_of_order_total"] == 0
    assert res.hil["late_command_periods"] == 0 and res.hil["coasting_periods"] == 0
    assert res.hil["frames"]["Step"] == sc.n_steps
    assert res.hil["exit_codes"] == {"plant_emulator": 0, "firmware": 0}


@pytest.mark.timeout(120)
@pytest.mark.parametrize("fmt", ["blf", "asc", "log"])
def test_log_opens_with_python_can_and_decodes_with_cantools(fmt, bus_server, tmp_path):
    res = run_hil(make_scenario("pid", duration=2.0), HilOptions(bus=bus_server.config, log_format=fmt),
                  workdir=tmp_path)
    assert res.log_path.suffix == f".{fmt}"
    db = cantools.database.load_file(str(wire.dbc_path()))
    counts = {}
    with can.LogReader(str(res.log_path)) as reader:
        for msg in reader:
            m = db.get_message_by_frame_id(msg.arbitration_id)
            db.decode_message(msg.arbitration_id, msg.data)
            counts[m.name] = counts.get(m.name, 0) + 1
    assert counts == res.counted                  # every frame the runner counted, nothing else
    assert res.hil["log_has_every_counted_frame"]
    # python-can's own tool reads it too.
    out = subprocess.run([sys.executable, "-m", "can.logconvert", str(res.log_path),
                          str(tmp_path / "copy.log")], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert sum(1 for _ in can.LogReader(str(tmp_path / "copy.log"))) == sum(counts.values())


@pytest.mark.wallclock
@pytest.mark.timeout(120)
def test_realtime_run_on_the_wall_clock(bus_server, tmp_path):
    sc = make_scenario("pid", duration=2.0)
    res = run_hil(sc, HilOptions(clock="realtime", bus=bus_server.config), workdir=tmp_path)
    h = res.hil
    assert h["clock"] == "realtime" and 1.9 < h["wall_time_s"] < 3.0
    fw = h["firmware"]
    assert fw["steps"] > 90 and fw["period_jitter_us"]["n"] >= 99
    assert fw["step_time_us"]["p50"] > 0 and fw["deadline_misses"] is not None
    assert h["plant"]["tick_lateness_us"]["n"] == 100
    assert h["lost_total"] == 0
    # What a loaded machine cannot change: the bookkeeping of both sides agrees, and the robot
    # drove. (How far the energy moves with late commands depends on the load: the deterministic
    # test of a lost feedback frame is test_lost_feedback_frame_keeps_the_loop_sane.)
    assert res.record.n == 100
    assert h["late_command_periods"] == h["plant"]["late_commands"]
    assert fw["steps"] + fw["missed_feedback"] <= 100
    m = res.record.metrics()
    assert np.isfinite(m["energy_j"]) and m["energy_j"] > 0 and m["distance_m"] > 0
    if h["late_command_periods"] == 0:          # every command in time: the offline run exactly
        off = run_offline(sc).metrics()
        assert m["energy_j"] == pytest.approx(off["energy_j"], rel=1e-6)


@pytest.fixture
def own_tempdir(tmp_path, monkeypatch):
    """tempfile's folder for this test: whatever run_hil leaves in it is left behind."""
    d = tmp_path / "tmp"
    d.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(d))
    return d


@pytest.mark.timeout(120)
def test_run_with_own_server_leaves_nothing_behind(own_tempdir):
    before = set(child_pids())
    res = run_hil(make_scenario("open-loop", duration=1.0))      # no workdir: its own
    assert res.record.n == 50
    assert res.log_path is None and res.log_name == "hil.blf"
    res.write_log(own_tempdir.parent / "copy.blf")                      # the log, from memory
    assert sum(1 for _ in can.LogReader(str(own_tempdir.parent / "copy.blf"))) == sum(res.counted.values())
    assert not port_open(_port(res))
    assert not wait_gone(set(child_pids()) - before)
    assert not any(own_tempdir.iterdir()), list(own_tempdir.iterdir())


def _signal_mid_run(name: str, signum: int, fraction: float):
    """run_hil's on_started and progress hooks that send `signum` to the `name` process once the
    run is `fraction` through; `seen` gets the children, and the step and time of the signal."""
    seen = {}

    def started(children):
        seen["children"] = children

    def progress(k, n):
        if k >= n * fraction and "k" not in seen:
            proc = next(c for c in seen["children"] if c.name == name).proc
            os.kill(proc.pid, signum)
            seen["k"], seen["t"] = k, time.monotonic()

    return seen, started, progress


def _assert_all_gone(children, before) -> None:
    """The run's processes, any child of this process it started and its bus server's port."""
    assert not wait_gone([c.proc.pid for c in children])
    assert not wait_gone(set(child_pids()) - before)
    args = children[0].proc.args
    assert not port_open(int(args[args.index("-c") + 1].rstrip("/").rsplit(":", 1)[1]))


@pytest.mark.timeout(120)
def test_killed_firmware_fails_the_run_and_leaves_nothing_behind(tmp_path):
    before = set(child_pids())
    seen, started, kill_firmware = _signal_mid_run("firmware", signal.SIGKILL, 0.2)
    with pytest.raises(HilError, match="firmware process exited with code -9"):
        run_hil(make_scenario("pid"), HilOptions(on_started=started, progress=kill_firmware),
                workdir=tmp_path)
    assert seen["k"] < 700
    _assert_all_gone(seen["children"], before)


@pytest.mark.wallclock
@pytest.mark.timeout(60)
def test_stalled_plant_faults_the_firmware_and_fails_the_run_fast(own_tempdir):
    """The plant stops (SIGSTOP) mid-run: the firmware goes to its stale-feedback fault and keeps
    sending zero commands, so frames keep coming but the run cannot go on. The run fails with
    the firmware's fault well within the step timeout, and everything it started is gone,
    its temporary folder too."""
    before = set(child_pids())
    seen, started, stop_plant = _signal_mid_run("plant_emulator", signal.SIGSTOP, 0.1)
    with pytest.raises(HilError, match=r"the firmware faulted \(stale feedback\) at step \d+ of 700"):
        run_hil(make_scenario("pid"), HilOptions(on_started=started, progress=stop_plant))
    took = time.monotonic() - seen["t"]
    assert took < runner.STEP_TIMEOUT_S, took          # the fault, not the timeout
    _assert_all_gone(seen["children"], before)
    assert not any(own_tempdir.iterdir()), list(own_tempdir.iterdir())


@pytest.mark.timeout(30)
def test_session_leak_check_sees_a_grandchild_and_its_port():
    """conftest's session-end check finds a bus process however deep it was started (here a
    grandchild in its own session, as a CLI run's bus server is) and the port it listens on."""
    code = ("import socket, sys, time; s = socket.socket(); s.bind(('127.0.0.1', 0)); "
            "s.listen(); print(s.getsockname()[1], flush=True); sys.stdout.close(); time.sleep(60)")
    # The middle process starts the listener in a new session and exits: an orphan, no child of ours.
    launcher = ("import subprocess, sys; p = subprocess.Popen([sys.executable, '-c', sys.argv[1], "
                "'x80hil-leakcheck'], stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, "
                "stderr=subprocess.DEVNULL, "
                "start_new_session=True); print(p.pid, p.stdout.readline().decode().strip(), flush=True)")
    out = subprocess.run([sys.executable, "-c", launcher, code], capture_output=True, text=True,
                         timeout=20)
    pid, port = map(int, out.stdout.split())
    try:
        assert pid not in child_pids()
        assert pid in session_processes()
        procs, ports = leftovers(timeout=0.2)
        assert pid in procs and "x80hil-leakcheck" in procs[pid]
        assert ports.get(pid) == [port]
    finally:
        os.kill(pid, signal.SIGKILL)
    assert not wait_gone([pid])
    assert pid not in leftovers(timeout=0.2)[0]


class _Chatter:
    """A reader that always has a frame: a process that keeps sending, the run going nowhere."""

    def __init__(self, msg):
        self.msg = msg

    def get_message(self, timeout=None):
        return self.msg


class _Proc:
    def __init__(self, rc=None):
        self.rc = rc

    def poll(self):
        return self.rc


@pytest.mark.wallclock
@pytest.mark.timeout(30)
@pytest.mark.parametrize("case", ["stuck-commands", "faulted", "realtime", "dead-process"])
def test_runner_loops_end_while_frames_keep_coming(case, tmp_path):
    """The runner's checks (timeout, liveness) run on every pass, not only when the bus is quiet."""
    frame = {
        "stuck-commands": wire.encode("MotorCmdLeft", Setpoint=0.0, Mode=0, Counter=3, StepIndex=3),
        "faulted": wire.encode("FirmwareStatus", State=wire.FW_FAULT, Counter=1, DeadlineMisses=0,
                               StepTimeUs=0, StepIndex=3, ErrStaleFeedback=1, ErrDeadlineMiss=0,
                               ErrBadFeedback=0, ErrOverCurrent=0, ErrStall=0, ErrRunaway=0, ErrEstimator=0),
        "realtime": wire.encode("TruthIndex", StepIndex=0, Coasting=0, Final=0, LateCommand=0,
                                Counter=0, TMech=0.0),
        "dead-process": wire.encode("PlantStatus", State=wire.PLANT_RUNNING, Counter=0, StepIndex=0,
                                    WatchdogTrips=0, ErrWatchdog=0, ErrBadCommand=0, ErrOverrun=0,
                                    ErrLateCommand=0),
    }[case]
    reader = _Chatter(frame)
    children = [Child("firmware", _Proc(1 if case == "dead-process" else None), tmp_path / "e",
                      tmp_path / "s")]
    sent = []
    expect = {"stuck-commands": r"no motor commands for step 0 within 0\.3 s",
              "faulted": r"the firmware faulted \(stale feedback\) at step 0 of 10",
              "realtime": r"the real-time run did not finish within 0\.5 s",
              "dead-process": r"firmware process exited with code 1 at step 0 of 10"}[case]
    t0 = time.monotonic()
    with pytest.raises(HilError, match=expect):
        if case == "realtime":
            runner._wait_realtime(reader, children, 10, 0.02, None, None, slack=0.3)
        else:
            runner._clock_lockstep(reader, lambda name, **sig: sent.append(name), children, 10,
                                    None, None, step_timeout=0.3)
    assert time.monotonic() - t0 < 5.0
    assert sent == []


class _LoopBus:
    """One end of an in-process bus: what the other end sends arrives here, in order."""

    def __init__(self):
        self.inbox, self.peer = deque(), None

    def send(self, msg):
        self.peer.inbox.append(msg)

    def recv(self, timeout=None):
        return self.inbox.popleft() if self.inbox else None


def _shells_in_lockstep(sc, drop=()):
    """The plant's and the firmware's shells in this process, in lockstep, every frame through an
    in-process bus pair (the bus run without processes: deterministic). The feedback frames of
    the periods in `drop` never reach the firmware. Returns (energy in J, the firmware's speed
    estimates and commands (Q16) by the step index it stepped on, its statistics)."""
    pbus, fbus = _LoopBus(), _LoopBus()
    pbus.peer, fbus.peer = fbus, pbus
    plant, fw = PlantShell(plant_setup(sc), pbus, "lockstep"), FirmwareShell(build_core(sc), fbus, "lockstep")
    feedback = {wire.frame_id("EncoderFeedback"), wire.frame_id("CurrentFeedback")}
    plant.start()
    fw.start()
    energy, speed, cmds = 0.0, {}, {}
    for _ in range(sc.n_steps):
        while (msg := fbus.recv()) is not None:
            if msg.arbitration_id in feedback and wire.decode(msg)[1]["StepIndex"] in drop:
                continue
            fw.handle(msg)
        k = fw.ready()
        if k is not None:
            fw.control(k)
            speed[k], cmds[k] = tuple(fw.core.speed_q), tuple(fw.core.command_q)
        while (msg := pbus.recv()) is not None:
            plant.handle(msg)
        plant.advance()
        p = plant.plant
        energy += sum(v * i for v, i in zip(p.applied, p.mean_current)) * sc.ts
    return energy, speed, cmds, fw.stats


@pytest.mark.timeout(120)
@pytest.mark.parametrize("estimator, energy_rel", [("kalman", 0.02), ("difference", 0.1)])
def test_lost_feedback_frame_keeps_the_loop_sane(estimator, energy_rel):
    """One period's feedback never reaches the firmware: the next step spans two periods
    (FirmwareCore.step(..., periods=2)), so the speed estimate and the commands stay those of the
    undisturbed run, not a doubled speed and a PID braking at the rail for it. (Stepped as one
    period, the speed estimate is off by about half (Kalman) or doubled (difference), the command
    goes to the rail and the Kalman run's energy is 24 % off.)"""
    sc = make_scenario("pid", estimator=estimator, duration=6.0)
    lost = 150                                          # 3 s in: at the setpoint
    e0, speed0, cmd0, st0 = _shells_in_lockstep(sc)
    assert e0 == pytest.approx(run_offline(sc).metrics()["energy_j"], rel=1e-9)   # = offline
    assert st0["missed_feedback"] == 0
    e1, speed1, cmd1, st1 = _shells_in_lockstep(sc, drop={lost})
    assert st1["missed_feedback"] == 1 and st1["steps"] == sc.n_steps - 1
    assert lost not in speed1
    limit_q = round(sc.voltage_limit * 65536)
    for m in (0, 1):        # the first step after the gap: the plant has not diverged much yet
        assert speed1[lost + 1][m] == pytest.approx(speed0[lost + 1][m], rel=0.15), m
        assert abs(cmd1[lost + 1][m] - cmd0[lost + 1][m]) <= 0.15 * limit_q, m
    # The PID on the raw count difference chatters between the rails (the speed is quantised to
    # 11 % of the setpoint per count), so its energy moves by a few % with any one change.
    assert e1 == pytest.approx(e0, rel=energy_rel)


class Tap:
    """The test's side of the bus: every decoded frame kept in order, waits on predicates."""

    def __init__(self, bus):
        self.bus, self.frames = bus, []

    def wait(self, pred, timeout):
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            msg = self.bus.recv(0.05)
            if msg is None:
                continue
            try:
                name, sig = wire.decode(msg)
            except wire.WireError:
                continue
            self.frames.append((name, sig))
            if pred(name, sig):
                return name, sig
        raise AssertionError("timed out waiting for a frame")

    def truth(self) -> dict:
        groups, cur = {}, None
        for name, sig in self.frames:
            if name == "TruthIndex":
                cur = groups.setdefault(sig["StepIndex"], dict(sig))
            if name in wire.TRUTH_VALUES and cur is not None:
                for s, key in wire.TRUTH_VALUES[name]:
                    cur[key] = sig[s]
        return groups


def _send(bus, name, **sig):
    bus.send(wire.encode(name, **sig))


def _flash(folder, controller, **kw):
    """What `x80hil flash` writes: the bundle's folder (image/, plant.json)."""
    write_bundle(make_scenario(controller, **kw), folder / "flash")
    return folder / "flash"


@pytest.mark.timeout(60)
@pytest.mark.parametrize("failure", ["silent", "stuck"])
def test_watchdog_lockstep_plant_coasts_when_commands_stop(failure, bus_client, bus_process, tmp_path):
    """silent: no more command frames; stuck: the same frame again and again (counter frozen)."""
    proc = bus_process("plant_emulator", "--setup", str(_flash(tmp_path, "open-loop") / "plant.json"),
                       "--clock", "lockstep", "--command-wait", "0.02")
    tap = Tap(bus_client)
    tap.wait(lambda n, s: n == "PlantStatus" and s["State"] == wire.PLANT_IDLE, 30)
    _send(bus_client, "HilControl", Command=wire.CMD_START, Clock=wire.CLOCK_LOCKSTEP, Counter=0)
    for k in range(20):
        tap.wait(lambda n, s, k=k: n == "CurrentFeedback" and s["StepIndex"] == k, 5)
        if k < 8 or failure == "stuck":         # a firmware for 8 periods, then it fails
            for _, name in enumerate(wire.MOTOR_CMD):
                _send(bus_client, name, Setpoint=3.0, Mode=0, Counter=min(k, 7), StepIndex=min(k, 7))
        _send(bus_client, "Step", StepIndex=k, Counter=k)
    tap.wait(lambda n, s: n == "TruthCurrent" and tap.truth().get(19, {}).get("ia_r") is not None, 10)
    groups = tap.truth()
    _send(bus_client, "HilControl", Command=wire.CMD_STOP, Clock=0, Counter=1)
    va = [groups[k]["va_l"] for k in range(20)]
    coast = [groups[k]["Coasting"] for k in range(20)]
    # The last command came with period 7 (t = 140 ms); 100 ms later, at period 12, it coasts.
    assert va[:12] == [3.0] * 12 and coast[:12] == [0] * 12
    assert va[12:] == [0.0] * 8 and coast[12:] == [1] * 8
    assert [groups[k]["LateCommand"] for k in range(8, 20)] == [1] * 12
    assert proc.wait(10) == 0


@pytest.mark.wallclock
@pytest.mark.timeout(60)
def test_watchdog_realtime_and_status_says_so(bus_client, bus_process, tmp_path):
    bus_process("plant_emulator", "--setup", str(_flash(tmp_path, "open-loop", duration=3.0) / "plant.json"),
                "--clock", "realtime")
    tap = Tap(bus_client)
    tap.wait(lambda n, s: n == "PlantStatus" and s["State"] == wire.PLANT_IDLE, 30)
    _send(bus_client, "HilControl", Command=wire.CMD_START, Clock=wire.CLOCK_REALTIME, Counter=0)
    t_end = time.monotonic() + 0.5
    k = 0
    while time.monotonic() < t_end:             # answer every feedback for 0.5 s
        _, sig = tap.wait(lambda n, s: n == "CurrentFeedback", 2)
        k = sig["StepIndex"]
        for name in wire.MOTOR_CMD:
            _send(bus_client, name, Setpoint=2.0, Mode=0, Counter=k & 0xFF, StepIndex=k)
    t_last = time.monotonic()
    _, st = tap.wait(lambda n, s: n == "PlantStatus" and s["State"] == wire.PLANT_COASTING, 2)
    dt = time.monotonic() - t_last
    assert st["ErrWatchdog"] == 1 and st["WatchdogTrips"] == 1
    assert 0.1 <= dt < 0.3, dt                  # 100 ms of silence, then the next period coasts
    _send(bus_client, "HilControl", Command=wire.CMD_STOP, Clock=1, Counter=1)


@pytest.mark.wallclock
@pytest.mark.timeout(60)
def test_firmware_stops_driving_on_stale_feedback(bus_client, bus_process, tmp_path):
    # The count difference: the Kalman filter's supervisor would (rightly) fault on this made-up
    # feedback (12 V and 10 ADC counts), before the feedback goes stale.
    bus_process("firmware", "--image", str(_flash(tmp_path, "pid", estimator="difference") / "image"),
                "--clock", "lockstep",
                "--stale", "0.3")
    tap = Tap(bus_client)
    tap.wait(lambda n, s: n == "FirmwareStatus" and s["State"] == wire.FW_IDLE, 30)
    _send(bus_client, "HilControl", Command=wire.CMD_START, Clock=wire.CLOCK_LOCKSTEP, Counter=0)
    for k in range(5):
        _send(bus_client, "EncoderFeedback", CountsLeft=k, CountsRight=k, StepIndex=k)
        _send(bus_client, "CurrentFeedback", AdcLeft=10, AdcRight=10, StepIndex=k, AppliedAgeLeft=0,
              AppliedAgeRight=0)
        _, cmd = tap.wait(lambda n, s, k=k: n == "MotorCmdRight" and s["StepIndex"] == k, 5)
        assert cmd["Setpoint"] != 0.0            # PID drives
    t0 = time.monotonic()
    _, st = tap.wait(lambda n, s: n == "FirmwareStatus" and s["State"] == wire.FW_FAULT, 3)
    assert st["ErrStaleFeedback"] == 1 and time.monotonic() - t0 >= 0.2
    _, cmd = tap.wait(lambda n, s: n == "MotorCmdLeft", 2)
    assert cmd["Setpoint"] == 0.0
    _send(bus_client, "HilControl", Command=wire.CMD_STOP, Clock=0, Counter=1)


def _x80hil(*args, **kw):
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], capture_output=True, text=True, **kw)


@pytest.mark.timeout(120)
def test_cli_hil_writes_every_file(tmp_path):
    out = tmp_path / "run"
    r = _x80hil("hil", "--controller", "open-loop", "--duration", "2", "--no-figures", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in out.iterdir()) == ["hil.blf", "hil.json", "run.json", "timeseries.csv"]
    h = json.loads((out / "hil.json").read_text())
    assert h["frames"]["MotorCmdLeft"] == 100 and h["lost_total"] == 0
    run = json.loads((out / "run.json").read_text())
    assert run["transport"] == "can" and run["clock"] == "lockstep"


@pytest.mark.timeout(60)
@pytest.mark.parametrize("args, words", [
    (["hil", "--controller", "nope"], "unknown controller"),
    (["hil", "--controller", "pid", "--bus-kwargs", "{bad"], "--bus-kwargs: not valid JSON"),
    (["hil", "--controller", "pid", "--bus-kwargs", "[1]"], "--bus-kwargs: expected a JSON object"),
    (["hil", "--controller", "pid", "-i", "udp_multicast", "-c", "239.0.0.1"], "not allowed"),
    (["hil", "--controller", "pid", "-c", "vcan0"], "without -i"),
    (["hil", "--controller", "pid", "-i", "virtual", "-c", "x"], "inside one process"),
    (["hil", "--controller", "pid", "--clock", "realtime", "-i", "nosuchbus", "-c", "x"],
     "unknown python-can interface"),
    (["hil", "--controller", "pid", "--out", "/dev/null/out"], "is not a folder"),
    (["hil", "--controller", "pid", "--duration", "0.001"], "duration"),
    (["demo", "--terrain", "/nonexistent.json"], "terrain"),
])
def test_bad_input_one_line_no_output(args, words, tmp_path):
    if "--out" not in args:
        args = args + ["--out", str(tmp_path / "out")]
    before = set(child_pids())
    r = _x80hil(*args)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], r.stderr
    assert not any(tmp_path.iterdir())          # no output, not even a temporary folder
    assert set(child_pids()) <= before


@pytest.mark.timeout(60)
def test_ctrl_c_stops_everything(tmp_path):
    # The run's temporary folder is under tmp_path: its processes name it on their command line.
    tmp = tmp_path / "t"
    tmp.mkdir()
    marker = str(tmp)
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "hil", "--controller", "pid",
                             "--clock", "realtime", "--out", str(tmp_path / "o")],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "TMPDIR": marker})
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and len(processes_matching(marker, "-m")) < 2:   # plant, firmware
        time.sleep(0.1)
    time.sleep(1.5)                              # into the run
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=20)
    assert proc.returncode == 130, err
    assert "interrupted" in err
    assert not wait_gone(processes_matching(marker))
    assert not wait_gone(processes_matching("can_remote", f"x80hil-{proc.pid}-"))
    assert not (tmp_path / "o").exists()
    assert not any(tmp.iterdir()), list(tmp.iterdir())     # its temporary folder is gone too


@pytest.mark.vcan
@pytest.mark.timeout(120)
def test_lockstep_on_vcan_equals_offline(tmp_path):
    assert VCAN.exists()
    sc = make_scenario("pid", seed=1)
    res = run_hil(sc, HilOptions(bus=BusConfig("socketcan", "vcan0")), workdir=tmp_path)
    _assert_same_record(res.record, run_offline(sc))


@pytest.mark.timeout(300)
def test_demo_prints_the_table_of_every_controller(tmp_path):
    labels = list(TABLE_ROWS)
    out = tmp_path / "demo"
    r = _x80hil("demo", "--duration", "1", "--check-offline", "--no-figures", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "HIL runs (lockstep" in r.stdout
    rows = json.loads((out / "compare.json").read_text())["rows"]
    # in 1 s no policy crosses: eco refuses to make its table and the bound says why
    refused = {row["label"] for row in rows if "refused" in row}
    assert refused == {"eco"} and "| eco | " in r.stdout and "refused: no policy" in r.stdout
    for label in labels:
        assert f"| {label} |" in r.stdout
        for name in ("run.json", "timeseries.csv", "hil.json", "hil.blf"):
            assert (out / label / name).is_file() == (label not in refused)
    assert rows[-1]["label"] == "bound" and "error" in rows[-1]["bound"]
    for row in rows[:-1]:  # lockstep over the bus = offline
        if row["label"] in refused:
            continue
        assert row["energy_j"] == pytest.approx(row["offline_energy_j"], rel=1e-6)
        assert row["crossed"] == row["offline_crossed"]
    assert (out / "compare.md").is_file() and not list(out.rglob("*.png"))   # --no-figures


@pytest.mark.timeout(30)
def test_drain_goes_on_past_a_bad_frame():
    """The real-time firmware drains its inbox at each release; a frame that does not decode is
    counted and skipped, and the feedback behind it is still taken."""
    sc = make_scenario("pid")
    bus, peer = _LoopBus(), _LoopBus()
    bus.peer, peer.peer = peer, bus
    fw = FirmwareShell(build_core(sc), bus, "realtime")
    bad = wire.encode("EncoderFeedback", CountsLeft=1, CountsRight=1, StepIndex=0)
    bad.data = bad.data[:3]                                  # truncated: does not decode
    bus.inbox.extend([bad, wire.encode("EncoderFeedback", CountsLeft=5, CountsRight=6, StepIndex=7),
                      wire.encode("CurrentFeedback", AdcLeft=10, AdcRight=11, StepIndex=7, AppliedAgeLeft=0,
                                  AppliedAgeRight=0)])
    fw.drain()
    assert fw.stats["bad_frames"] == 1 and fw.stats["bad_feedback"] == 1
    assert fw.enc == (7, (5, 6)) and fw.cur == (7, (10, 11)) and fw.ready() == 7


def _feedback(k, counts, adc, ages):
    return [wire.encode("EncoderFeedback", CountsLeft=counts[0], CountsRight=counts[1], StepIndex=k),
            wire.encode("CurrentFeedback", AdcLeft=adc[0], AdcRight=adc[1], StepIndex=k,
                        AppliedAgeLeft=ages[0], AppliedAgeRight=ages[1])]


@pytest.mark.timeout(30)
def test_the_estimator_takes_the_command_the_plant_applied():
    """Issue 11, finding 9: CurrentFeedback's AppliedAge says which command each motor ran on; a
    late command left the previous one applied (age 1), a coasting motor 0 V (15). The core's
    filter is then fed that voltage: the same state as a core that had sent it."""
    sc = make_scenario("pid", estimator="kalman", duration=0.5)
    readings = []
    run_offline(sc, step=lambda k, core, plant, counts, adc: (readings.append((counts, adc)),
                                                              core.step(counts, adc))[1])
    bus, peer = _LoopBus(), _LoopBus()
    bus.peer, peer.peer = peer, bus
    fw = FirmwareShell(build_core(sc), bus, "lockstep")
    for k in range(12):                               # PID from rest: large, changing commands
        bus.inbox.extend(_feedback(k, *readings[k], (0, 0)))
        fw.drain()
        fw.control(fw.ready())
    sent = {k: fw.sent_cmds[k & 15][1] for k in range(12)}
    assert sent[10] != sent[11] and not fw.core.faults
    # Period 11: the left motor still ran on step 10's command (late), the right one coasted.
    bus.inbox.extend(_feedback(12, *readings[12], (1, 15)))
    fw.drain()
    assert fw.applied(12) == (sent[10][0], 0)
    twin, naive = copy.deepcopy(fw.core), copy.deepcopy(fw.core)
    twin.command_q = [sent[10][0], 0]                # as if it had sent exactly that
    out = fw.core.step(fw.enc[1], fw.cur[1], applied=fw.applied(12))
    assert out == twin.step(fw.enc[1], fw.cur[1])
    assert fw.core.speed_q == twin.speed_q and fw.core.current_q == twin.current_q
    naive.step(fw.enc[1], fw.cur[1])                 # believing its own step-11 command applied
    assert naive.current_q != fw.core.current_q
    # an age that points at a step this shell never answered: unknown, the core keeps its own
    assert fw.applied(40) is None and fw.stats["held_commands_learned"] >= 1
