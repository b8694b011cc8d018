"""Fixtures for bus tests: the python-can-remote server and the bus processes, each stopped by the
fixture that started it, and a session-end check that nothing is left behind."""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

VCAN = Path("/sys/class/net/vcan0")


def child_pids(pid: int | None = None) -> list[int]:
    """Live (non-zombie) processes whose parent is `pid` (default: this process)."""
    pid = os.getpid() if pid is None else pid
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            stat = (d / "stat").read_text()
        except OSError:
            continue
        fields = stat.rsplit(")", 1)[1].split()
        state, ppid = fields[0], int(fields[1])
        if ppid == pid and state != "Z":
            out.append(int(d.name))
    return out


def processes_matching(*words: str) -> list[int]:
    """Live processes whose command line holds every word (to find orphans of a killed runner)."""
    found = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == os.getpid():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            state = (d / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state != "Z" and all(w in cmd for w in words):
            found.append(int(d.name))
    return found


def wait_gone(pids, timeout: float = 5.0) -> list[int]:
    deadline = time.monotonic() + timeout
    alive = list(pids)
    while alive and time.monotonic() < deadline:
        alive = [p for p in alive if Path(f"/proc/{p}").exists()
                 and Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"]
        if alive:
            time.sleep(0.05)
    return alive


@pytest.fixture(scope="session", autouse=True)
def nothing_left_behind():
    """After the whole session: no child process of pytest survives."""
    yield
    left = wait_gone(child_pids(), timeout=5.0)
    assert not left, f"processes left behind by the test session: {left}"


@pytest.fixture(scope="module")
def bus_server():
    """A python-can-remote server on 127.0.0.1 (virtual channel), stopped after the module."""
    from hil.bus import BusServer, port_open
    server = BusServer().start()
    try:
        yield server
    finally:
        server.stop()
        assert not port_open(server.port), "bus server port still open"


@pytest.fixture
def bus_client(bus_server):
    """A client bus on the server, for a test playing the runner (and the plant or firmware)."""
    from hil.bus import shutdown_bus
    bus = bus_server.config.open()
    try:
        yield bus
    finally:
        shutdown_bus(bus)


@pytest.fixture
def bus_process(bus_server, tmp_path):
    """Factory: start `python -m MODULE` on the test bus; every process is stopped afterwards."""
    from hil.bus import stop_process
    started = []

    def start(module: str, *args: str) -> subprocess.Popen:
        err = open(tmp_path / f"{module}-{len(started)}.stderr", "wb")
        proc = subprocess.Popen([sys.executable, "-m", module, *bus_server.config.cli_args(), *args],
                                stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=err,
                                start_new_session=True)
        err.close()
        started.append(proc)
        return proc

    yield start
    for proc in started:
        stop_process(proc)
    assert not wait_gone([p.pid for p in started]), "bus process left behind"


def pytest_collection_modifyitems(config, items):
    if VCAN.exists():
        return
    skip = pytest.mark.skip(reason="no SocketCAN vcan0 interface here (/sys/class/net/vcan0 absent): "
                                   "sudo ip link add dev vcan0 type vcan && sudo ip link set up vcan0")
    for item in items:
        if "vcan" in item.keywords:
            item.add_marker(skip)
