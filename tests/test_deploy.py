"""Deployment to a PMS5005 board, end to end against the emulated board (`x80hil board`, its own
process) over a pseudo-terminal and over UDP on 127.0.0.1: the controller crosses the ditch, the
energy agrees with an offline run at the same period, the replay reproduces every command, faults
in the stream are counted, and whatever ends the deploy, the board is left suspended (its own
state, read from the board when it exits)."""
from __future__ import annotations

import json
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import serial

from hil.offline import run_offline
from hil.pms5005 import codec
from hil.scenario import preset_scenario

from conftest import wait_gone

pytestmark = pytest.mark.hil
TIME_SCALE = "5"


def x80hil(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hil.cli", *args], capture_output=True, text=True, **kw)


class Board:
    """`x80hil board --pty --udp 127.0.0.1:0` as a process; `stop()` ends it and returns its
    exit statistics (the board's own state: every channel's enable flag)."""

    def __init__(self, *extra: str):
        self.proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "board", "--pty", "--udp", "127.0.0.1:0",
                                      "--time-scale", TIME_SCALE, *extra],
                                     stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.pty = self.proc.stdout.readline().split()[1]
        self.udp = self.proc.stdout.readline().split()[1]
        self.stats = None

    def stop(self) -> dict:
        if self.stats is None:
            self.proc.send_signal(signal.SIGTERM)
            _, err = self.proc.communicate(timeout=20)
            assert self.proc.returncode == 0, err
            self.stats = json.loads(err.strip().splitlines()[-1])
        return self.stats


@pytest.fixture
def board():
    b = Board()
    try:
        yield b
    finally:
        if b.proc.poll() is None:
            b.proc.kill()
        b.proc.wait(10)


def assert_suspended(stats: dict) -> None:
    assert [c["enabled"] for c in stats["channels"][:2]] == [False, False], stats["channels"][:2]


def offline_energy(preset: str) -> float:
    return run_offline(preset_scenario(preset, ts=0.05)).metrics()["energy_j"]


@pytest.mark.timeout(180)
def test_pid_over_a_pty_crosses_agrees_with_offline_and_replays_bit_for_bit(board, tmp_path):
    out = tmp_path / "deploy"
    r = x80hil("deploy", "--port", board.pty, "--preset", "pid-50ms", "--out", str(out), "--no-figures",
               timeout=120)
    assert r.returncode == 0, r.stderr
    run = json.loads((out / "run.json").read_text())
    assert run["crossed"] and run["crossing_time_s"] < 14.0
    off = offline_energy("pid-50ms")
    assert run["energy_j"] == pytest.approx(off, rel=0.05), (run["energy_j"], off)
    settings = json.loads((out / "deploy.json").read_text())
    assert settings["stats"]["parser_frames"] > 3 * 280 - 10 and settings["failed"] is None
    rp = x80hil("replay", str(out), "--out", str(tmp_path / "replay"), "--no-figures", timeout=60)
    assert rp.returncode == 0, rp.stderr
    assert "280 commands re-computed, 280 identical" in rp.stdout
    assert_suspended(board.stop())                       # the normal end suspends the motors


@pytest.mark.timeout(180)
def test_dmc_over_udp_crosses(board, tmp_path):
    out = tmp_path / "deploy"
    r = x80hil("deploy", "--udp", board.udp, "--preset", "dmc-voltage-momentum", "--out", str(out),
               "--no-figures", timeout=120)
    assert r.returncode == 0, r.stderr
    run = json.loads((out / "run.json").read_text())
    assert run["crossed"] and run["crossing_time_s"] < 14.0
    assert_suspended(board.stop())


class FaultyUdpProxy(threading.Thread):
    """Between the deploy (client) and the board: passes every datagram on, and every 20th one
    from the board gets garbage, a bad-CRC frame and a truncated frame before it."""

    def __init__(self, board_address: str):
        super().__init__(daemon=True)
        host, port = board_address.split(":")
        self.board = (host, int(port))
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.address = f"127.0.0.1:{self.sock.getsockname()[1]}"
        self.up = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.up.connect(self.board)
        self.client = None
        self.injected = 0
        self.running = True

    def run(self) -> None:
        bad = bytearray(codec.encode(codec.System(codec.SYSTEM_ACK), to_pc=True))
        bad[-3] ^= 0xFF                                              # the CRC byte
        truncated = codec.encode(codec.System(codec.SYSTEM_PING), to_pc=True)[:-4]
        n = 0
        while self.running:
            ready, _, _ = select.select([self.sock, self.up], [], [], 0.05)
            if self.sock in ready:
                data, self.client = self.sock.recvfrom(65536)
                self.up.send(data)
            if self.up in ready and self.client is not None:
                data = self.up.recv(65536)
                n += 1
                if n % 20 == 0:
                    data = b"\x00\x13\x5e\x99garbage" + bytes(bad) + truncated + data
                    self.injected += 1
                self.sock.sendto(data, self.client)

    def close(self) -> None:
        self.running = False
        self.join(2)
        self.sock.close()
        self.up.close()


@pytest.mark.timeout(180)
def test_garbage_bad_crc_and_truncated_frames_are_counted_and_the_run_goes_on(board, tmp_path):
    proxy = FaultyUdpProxy(board.udp)
    proxy.start()
    try:
        out = tmp_path / "deploy"
        r = x80hil("deploy", "--udp", proxy.address, "--preset", "pid-50ms", "--out", str(out),
                   "--no-figures", timeout=120)
    finally:
        proxy.close()
    assert r.returncode == 0, r.stderr
    stats = json.loads((out / "deploy.json").read_text())["stats"]
    assert proxy.injected > 10
    assert stats["parser_bad_crc"] == proxy.injected
    assert stats["parser_truncated"] == proxy.injected
    assert stats["parser_garbage_bytes"] >= 11 * proxy.injected
    assert json.loads((out / "run.json").read_text())["crossed"]


@pytest.mark.timeout(120)
def test_a_silent_board_ends_the_deploy_and_the_motors_are_suspended(board, tmp_path):
    out = tmp_path / "deploy"
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "deploy", "--port", board.pty, "--preset",
                             "pid-50ms", "--out", str(out), "--no-figures"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(2.0)                                     # into the run
    os.kill(board.proc.pid, signal.SIGSTOP)
    t_silent = time.monotonic()
    _, err = proc.communicate(timeout=30)
    took = time.monotonic() - t_silent
    os.kill(board.proc.pid, signal.SIGCONT)
    assert proc.returncode == 1 and "link lost" in err, err
    assert took < 0.5 + 1.5, took                       # 10 periods of 50 ms, and the exit
    settings = json.loads((out / "deploy.json").read_text())
    assert settings["failed"].startswith("link lost")
    assert 0.5 <= settings["stats"]["link_loss_after_s"] < 0.6      # suspended at the stated time
    assert settings["stats"]["shutdown_s"] < 0.05
    time.sleep(0.5)                                     # the board reads the suspend it was sent
    assert_suspended(board.stop())


@pytest.mark.timeout(120)
@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGKILL])
def test_ctrl_c_or_kill_of_the_deploy_leaves_the_board_suspended(signum, tmp_path):
    b = Board("--host-timeout", "0.5")
    try:
        proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "deploy", "--port", b.pty, "--preset",
                                 "pid-50ms", "--out", str(tmp_path / "d"), "--no-figures"],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        time.sleep(2.5)
        proc.send_signal(signum)
        proc.communicate(timeout=30)
        assert proc.returncode == (130 if signum == signal.SIGINT else -9)
        time.sleep(1.0)                                 # a killed host: the board's own timeout
        stats = b.stop()
        assert_suspended(stats)
        assert stats["host_timeouts"] == (1 if signum == signal.SIGKILL else 0)
    finally:
        if b.proc.poll() is None:
            b.proc.kill()
        assert not wait_gone([b.proc.pid])


@pytest.mark.timeout(60)
def test_board_streams_from_boot_answers_a_ping_and_not_an_ack(board):
    """As a third-party driver meets it: it flushes on open, sends nothing first, and must see
    sensor packets; a ping gets an ACK, an ACK gets nothing (else two ACKers loop for ever)."""
    port = serial.Serial(board.pty, 115200, timeout=0.5)
    try:
        port.reset_input_buffer()
        parser = codec.StreamParser(expect_rid=codec.PC_ID)
        got = []
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline and len(got) < 6:
            got += parser.feed(port.read(4096))
        kinds = {type(m).__name__ for m in got}
        assert {"MotorSensorData", "CustomSensorData", "StandardSensorData"} <= kinds
        motor = next(m for m in got if isinstance(m, codec.MotorSensorData))
        assert motor.encoder_speed == (0, 0)             # suspended at boot: the robot stands
        port.write(codec.encode(codec.System(codec.SYSTEM_PING)))
        port.write(codec.encode(codec.System(codec.SYSTEM_ACK)))
        systems = []
        deadline = time.monotonic() + 2
        while time.monotonic() < deadline:
            systems += [m for m in parser.feed(port.read(4096)) if isinstance(m, codec.System)]
        assert [m.code for m in systems] == [codec.SYSTEM_ACK]
        assert parser.stats["garbage_bytes"] == 0 and parser.stats["bad_crc"] == 0
    finally:
        port.close()
    stats = board.stop()
    assert stats["pings"] == 1 and stats["acks"] == 1
    assert_suspended(stats)


def test_dry_run_prints_the_frames_and_opens_nothing():
    r = x80hil("deploy", "--dry-run", "--preset", "pid-50ms", timeout=60)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0] == "start 5e 02 01 00 ff 01 01 85 5e 0d"          # ACK, x80-facts 2.2
    assert sum(line.startswith("stop ") for line in lines) == 3        # neutral, suspend x2
    assert "5e 02 01 00 1e 02 00 00 55 5e 0d" in r.stdout                # suspend motor 0


@pytest.mark.parametrize("args, words", [
    (["deploy", "--preset", "pid-50ms"], "exactly one of --port, --udp, -i/-c (or --dry-run)"),
    (["deploy", "--dry-run", "--port", "/dev/null", "--preset", "pid-50ms"], "got --port, --dry-run"),
    (["deploy", "--port", "/nonexistent/tty", "--preset", "pid-50ms", "--out", "OUT"], "cannot open serial port"),
    (["deploy", "--udp", "localhost", "--preset", "pid-50ms", "--out", "OUT"], "expected HOST:PORT"),
    (["deploy", "--dry-run", "--preset", "mpc-qp"], "host-side yardstick"),
    (["board", "--udp", "127.0.0.2:0"], "binds 127.0.0.1 only"),   # anything but 127.0.0.1 is refused
    (["board"], "say what to serve"),
])
def test_bad_deploy_and_board_input(args, words, tmp_path):
    args = [str(tmp_path / "o") if a == "OUT" else a for a in args]
    r = x80hil(*args, timeout=60)
    assert r.returncode == 2, r.stderr
    assert words in r.stderr
    assert not (tmp_path / "o").exists()


def test_replay_refuses_a_folder_that_is_not_a_deploy(tmp_path):
    r = x80hil("replay", str(tmp_path), "--out", str(tmp_path / "r"), timeout=60)
    assert r.returncode == 2 and "not a deploy folder" in r.stderr
    assert Path(tmp_path / "r").exists() is False


@pytest.mark.timeout(120)
def test_deploy_to_a_can_board_in_real_time(bus_server, bus_process, tmp_path):
    """The same deploy with -i/-c drives a board that speaks the project's DBC: the plant node in
    real time on the loopback bus; the record comes from its truth frames in the deploy's log."""
    from hil.flash import write_bundle
    from hil.scenario import make_scenario
    write_bundle(make_scenario("pid", duration=3.0), tmp_path / "flash")
    plant = bus_process("plant_emulator", "--setup", str(tmp_path / "flash" / "plant.json"), "--clock", "realtime")
    time.sleep(1.5)                                  # the plant node is up and idle
    out = tmp_path / "deploy"
    r = x80hil("deploy", *bus_server.config.cli_args(), "--controller", "pid", "--duration", "3",
               "--out", str(out), "--no-figures", timeout=60)
    assert r.returncode == 0, r.stderr
    run = json.loads((out / "run.json").read_text())
    summary = json.loads((out / "deploy.json").read_text())
    assert 140 <= summary["firmware"]["steps"] <= 150
    # (the heartbeats' counters began before the deploy joined: only the loop's own streams count)
    for name in ("EncoderFeedback", "CurrentFeedback", "MotorCmdLeft", "MotorCmdRight"):
        assert summary["sequence"][name]["lost"] == 0, name
    off = run_offline(make_scenario("pid", duration=3.0)).metrics()
    assert run["distance_m"] == pytest.approx(off["distance_m"], rel=0.05)
    assert (out / "can.blf").stat().st_size > 1000
    assert plant.wait(10) == 0                       # the deploy's STOP ended the emulated board


@pytest.mark.timeout(180)
def test_a_board_with_latency_and_a_filter_designed_for_it(tmp_path):
    """The board holds every command 10 ms (one loop tick); the deploy's Kalman filter is
    designed for that delay (`--command-delay 10`): dmc-voltage-momentum still crosses, within
    the tolerance of the offline run. (`python bench/board_delay.py` shows the filtered PID
    unstable when the delay is not in its model, and stable when it is.)"""
    b = Board("--command-delay", "10")
    try:
        out = tmp_path / "deploy"
        r = x80hil("deploy", "--port", b.pty, "--preset", "dmc-voltage-momentum", "--command-delay", "10",
                   "--out", str(out), "--no-figures", timeout=120)
        assert r.returncode == 0, r.stderr
        image = json.loads((out / "image" / "kalman.json").read_text())
        assert image["command_delay_s"] == 0.01 and image["coef_float"]["pv"] != 0.0
        run = json.loads((out / "run.json").read_text())
        assert run["crossed"] and run["crossing_time_s"] < 14.0
        assert run["energy_j"] == pytest.approx(offline_energy("dmc-voltage-momentum"), rel=0.05)
        assert_suspended(b.stop())
    finally:
        if b.proc.poll() is None:
            b.proc.kill()
        b.proc.wait(10)


def test_replay_refuses_to_overwrite_the_deploy_it_replays(tmp_path):
    deploy_dir = tmp_path / "dep"
    deploy_dir.mkdir()
    (deploy_dir / "deploy.json").write_text("{}")
    (deploy_dir / "link.log").write_text("")
    from hil.flash import write_bundle
    from hil.scenario import preset_scenario as ps
    write_bundle(ps("pid-50ms", ts=0.05), tmp_path / "b")
    (tmp_path / "b" / "image").rename(deploy_dir / "image")
    r = x80hil("replay", str(deploy_dir), "--out", str(deploy_dir), timeout=60)
    assert r.returncode == 2 and "would replace the deploy folder" in r.stderr
    assert sorted(p.name for p in deploy_dir.iterdir()) == ["deploy.json", "image", "link.log"]


def test_board_refuses_a_latency_finer_than_its_loop():
    r = x80hil("board", "--pty", "--command-delay", "15", timeout=60)
    assert r.returncode == 2 and "multiple of the board's 10 ms loop tick" in r.stderr


@pytest.mark.timeout(120)
def test_an_interrupted_can_deploy_still_writes_what_it_recorded(bus_server, bus_process, tmp_path):
    from hil.flash import write_bundle
    from hil.scenario import make_scenario
    write_bundle(make_scenario("pid", duration=10.0), tmp_path / "flash")
    bus_process("plant_emulator", "--setup", str(tmp_path / "flash" / "plant.json"), "--clock", "realtime")
    time.sleep(1.5)
    out = tmp_path / "deploy"
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "deploy", *bus_server.config.cli_args(),
                             "--controller", "pid", "--duration", "10", "--out", str(out), "--no-figures"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(3.0)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    summary = json.loads((out / "deploy.json").read_text())
    assert summary["failed"] == "KeyboardInterrupt" and summary["firmware"]["steps"] > 50
    assert (out / "can.blf").stat().st_size > 1000


def test_the_identification_schedule_skips_the_periods_a_step_spans():
    """A lost sensor packet: the schedule plays the entry of the period the step is in, so the
    excitation stays on time instead of sliding."""
    from firmware.deploy import ScheduleController
    from firmware.fixedpoint import from_q
    sched = ScheduleController([1.0, 2.0, 3.0, 4.0, 5.0])
    played = []
    for periods in (1, 1, 2, 1):
        played.append([from_q(sched.update(m, 0, 0, 0, periods)) for m in (0, 1)])
    assert played == [[1.0, 1.0], [2.0, 2.0], [4.0, 4.0], [5.0, 5.0]]
    assert sched.update(0, 0, 0, 0) == 0          # past its end: 0 V
