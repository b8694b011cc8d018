"""Hostile peers and process faults that used to pass silently (issue 11's findings 1, 2, 5 and
part of 8): a third client on the bus replaying stale counters, a real-time run whose firmware
faulted, --out onto an earlier run's folder, and SIGTERM's exit code."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import can
import pytest

from hil.bus import wire
from hil.cmd_offline import faulted, summary_line
from hil.offline import run_offline
from hil.runner import HilError, HilOptions, run_hil
from hil.scenario import make_scenario

from conftest import processes_matching, wait_gone

pytestmark = pytest.mark.hil


class StaleReplayer(threading.Thread):
    """A third python-can client on the run's bus: after every motor command it sees, it sends
    a copy with the previous rolling counter, the same StepIndex and -12 V."""

    def __init__(self, config):
        super().__init__(daemon=True)
        self.bus = config.open()
        self.sent = 0
        self.running = True

    def run(self) -> None:
        while self.running:
            msg = self.bus.recv(0.05)
            if msg is None or wire.name_of(msg) not in wire.MOTOR_CMD:
                continue
            name, sig = wire.decode(msg)
            self.bus.send(wire.encode(name, **{**sig, "Counter": (sig["Counter"] - 1) % 256, "Setpoint": -12.0}))
            self.sent += 1

    def stop(self) -> None:
        self.running = False
        self.join(2)
        self.bus.shutdown()


@pytest.mark.timeout(120)
def test_stale_counters_from_a_third_client_are_refused_and_lockstep_stays_offline(bus_server, tmp_path):
    sc = make_scenario("pid", duration=4.0)
    hostile = StaleReplayer(bus_server.config)
    hostile.start()
    try:
        res = run_hil(sc, HilOptions(bus=bus_server.config), workdir=tmp_path)
    finally:
        hostile.stop()
    assert hostile.sent > 300
    assert res.hil["plant"]["stale_commands"] > 300
    assert res.record.metrics()["energy_j"] == pytest.approx(run_offline(sc).metrics()["energy_j"], rel=1e-6)


def _resume(pid: int) -> None:
    try:
        os.kill(pid, signal.SIGCONT)
    except ProcessLookupError:                  # the failed run already stopped it
        pass


@pytest.mark.timeout(120)
@pytest.mark.wallclock
def test_a_real_time_run_whose_firmware_faulted_says_so(tmp_path):
    """The plant stopped for 300 ms: the firmware latches its stale-feedback fault, holds the
    motors at 0 V, and the run's record and summary line say it faulted (the CLI exits 1 on
    that, test_supervisor.py) instead of ending as the result of a coasting robot."""
    seen = {}

    def started(children):
        seen["plant"] = next(c for c in children if c.name == "plant_emulator").proc

    def progress(k, n):
        if k >= 100 and "stopped" not in seen:
            os.kill(seen["plant"].pid, signal.SIGSTOP)
            seen["stopped"] = True
            threading.Timer(0.3, _resume, (seen["plant"].pid,)).start()

    res = run_hil(make_scenario("pid"), HilOptions(clock="realtime", on_started=started, progress=progress),
                  workdir=tmp_path)
    (fault,) = res.record.meta["faults"]
    assert fault["process"] == "firmware" and "ErrStaleFeedback" in fault["errors"] and fault["period"] >= 100
    assert faulted(res.record) and "FAULTED: firmware stale feedback" in summary_line(res.record)
    assert not res.record.metrics()["crossed"]


def _sim(out, *extra):
    return subprocess.run([sys.executable, "-m", "hil.cli", "sim", "--controller", "open-loop", "--duration", "0.2",
                           "--no-figures", "--out", str(out), *extra], capture_output=True, text=True, timeout=60)


def test_out_onto_an_earlier_run_replaces_it_whole_and_refuses_a_foreign_folder(tmp_path):
    out = tmp_path / "run"
    assert _sim(out).returncode == 0
    (out / "hil.blf").write_bytes(b"an earlier HIL run's log")
    assert _sim(out).returncode == 0
    assert sorted(p.name for p in out.iterdir()) == ["run.json", "timeseries.csv"]
    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    r = _sim(foreign)
    assert r.returncode == 2 and "not empty and holds no x80hil output" in r.stderr
    assert [p.name for p in foreign.iterdir()] == ["notes.txt"]
    r = subprocess.run([sys.executable, "-m", "hil.cli", "sim", "--controller", "pid", "--out", "."],
                       capture_output=True, text=True, timeout=60, cwd=tmp_path)
    assert r.returncode == 2 and "is the current folder" in r.stderr
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]    # no temporary left


@pytest.mark.timeout(60)
def test_sigterm_exits_143_and_stops_everything(tmp_path):
    tmp = tmp_path / "t"
    tmp.mkdir()
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "hil", "--controller", "pid", "--clock", "realtime",
                             "--out", str(tmp_path / "o")], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env={**os.environ, "TMPDIR": str(tmp)})
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and len(processes_matching(str(tmp), "-m")) < 2:
        time.sleep(0.1)
    time.sleep(1.0)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=20)
    assert proc.returncode == 143 and "terminated" in err, err
    assert not wait_gone(processes_matching(str(tmp)))
    assert not (tmp_path / "o").exists() and not any(tmp.iterdir())


def test_a_run_folder_is_recognised_by_its_record(tmp_path):
    """What --out may replace: a folder with an x80hil record at its top."""
    from hil.files import OUTPUT_MARKERS, check_output_folder
    for marker in OUTPUT_MARKERS:
        d = tmp_path / marker.replace(".", "_")
        d.mkdir()
        (d / marker).write_text(json.dumps({}))
        (d / "other").write_text("x")
        check_output_folder(d)                   # no error: replaceable


@pytest.mark.timeout(180)
@pytest.mark.parametrize("after_s", [0.6, 1.0, 1.5, 4.0])
def test_kill_9_of_the_runner_leaves_nothing_within_2_s(after_s, tmp_path):
    """Issue 11's finding 3: SIGKILL of `x80hil hil` while it starts its children, while they
    start, and mid-run. The run's reaper kills the bus server, the plant and the firmware, and
    removes the scratch folder."""
    tmp = tmp_path / "t"
    tmp.mkdir()
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "hil", "--controller", "pid", "--clock", "realtime",
                             "--out", str(tmp_path / "o")], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            env={**os.environ, "TMPDIR": str(tmp)})
    time.sleep(after_s)
    proc.kill()
    proc.wait(10)
    t_kill = time.monotonic()
    left = wait_gone(processes_matching(str(tmp)) + processes_matching("can_remote", f"x80hil-{proc.pid}-"),
                     timeout=2.0)
    assert not left, [open(f"/proc/{p}/cmdline").read() for p in left]
    while any(tmp.iterdir()) and time.monotonic() - t_kill < 2.0:
        time.sleep(0.05)
    assert not any(tmp.iterdir()), list(tmp.iterdir())


@pytest.mark.timeout(60)
def test_killing_the_bus_server_fails_the_run_in_one_line_per_process(tmp_path):
    """Issue 11, finding 8: killing the bus server used to print a traceback from each node."""
    from hil.bus.server import BusServer
    server = BusServer().start()
    killed = {}

    def progress(k, n):
        if k >= 100 and not killed:
            os.killpg(server.proc.pid, signal.SIGKILL)
            killed["k"] = k
    try:
        with pytest.raises(HilError, match="the bus server exited|process exited with code 1"):
            run_hil(make_scenario("pid"), HilOptions(bus=server.config, server=server, progress=progress),
                    workdir=tmp_path)
    finally:
        server.stop()
    for name in ("plant_emulator", "firmware"):
        err = (tmp_path / f"{name}.stderr").read_text()
        assert "Traceback" not in err and "Exception ignored" not in err, err


@pytest.mark.timeout(60)
def test_a_flood_of_rejected_frames_is_reported_with_the_result(bus_server, tmp_path):
    """Issue 11, finding 4: a run under a flood either holds its result or says it did not; here
    every rejected frame is counted in run.json's disturbances and the summary line says so."""
    from hil.cmd_hil import hil_line
    flood = bus_server.config.open()
    sent = 0

    def progress(k, n):
        nonlocal sent
        if k == 50:
            for _ in range(2000):
                flood.send(can.Message(arbitration_id=wire.frame_id("MotorCmdLeft"), data=b"\x01\x02\x03",
                                       is_extended_id=False))
                sent += 1
            flood.send(can.Message(arbitration_id=0x7FF, data=b"\x00", is_extended_id=False))
    try:
        res = run_hil(make_scenario("pid", duration=2.0), HilOptions(clock="realtime", bus=bus_server.config,
                                                                     progress=progress), workdir=tmp_path)
    finally:
        flood.shutdown()
    assert sent == 2000
    disturbances = res.record.meta["disturbances"]
    assert disturbances["rejected_commands"] == 2000
    assert "DISTURBED" in hil_line(res) and "rejected commands 2000" in hil_line(res)
    assert json.loads(json.dumps(res.record.run_json()))["disturbances"]["rejected_commands"] == 2000
    # finding 8: the log holds every frame the runner counted, the foreign ones included
    assert res.hil["frames_counted_by_runner"]["0x7ff"] == 1 and res.hil["log_has_every_counted_frame"]


@pytest.mark.timeout(60)
def test_a_foreign_stop_frame_is_reported_as_such(bus_server, tmp_path):
    """Finding 8: a STOP from a third client ends the processes with exit 0; the run says who
    stopped it, not that the plant exited."""
    peer = bus_server.config.open()

    def progress(k, n):
        if k >= 20:
            peer.send(wire.encode("HilControl", Command=wire.CMD_STOP, Clock=wire.CLOCK_LOCKSTEP, Counter=7))
    try:
        with pytest.raises(HilError, match="a HilControl STOP frame from another sender on the bus"):
            run_hil(make_scenario("pid", duration=2.0), HilOptions(bus=bus_server.config, progress=progress),
                    workdir=tmp_path)
    finally:
        peer.shutdown()
