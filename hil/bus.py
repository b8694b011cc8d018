"""Bus configuration and the loopback bus server.

Bus options are spelled as python-can spells them (`-i/--interface`, `-c/--channel`,
`--bus-kwargs JSON`), so `python -m can.logger`, `can.viewer` and `cantools monitor` point at the
same bus as the project's commands. Default: python-can-remote's server on 127.0.0.1 over a
`virtual` channel, which `BusServer` starts on a free port and stops (the build machines have no
SocketCAN). Never `udp_multicast`: its packets leave through the default network interface.
"""
from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field

import can

LOOPBACK = "127.0.0.1"
FORBIDDEN_INTERFACES = {"udp_multicast": "its packets leave through the default network interface"}


class BusConfigError(ValueError):
    """Bad bus options: the message names the option."""


@dataclass(frozen=True)
class BusConfig:
    interface: str
    channel: str
    kwargs: dict = field(default_factory=dict)

    def cli_args(self) -> list[str]:
        """The same bus as command-line options for a child process."""
        args = ["-i", self.interface, "-c", self.channel]
        if self.kwargs:
            args += ["--bus-kwargs", json.dumps(self.kwargs)]
        return args

    def open(self, can_filters=None) -> can.BusABC:
        return open_bus(self, can_filters)


def add_bus_args(p, required: bool = False) -> None:
    p.add_argument("-i", "--interface", required=required, default=None,
                   help="python-can interface (default: a python-can-remote server the runner "
                        "starts on 127.0.0.1; e.g. socketcan)")
    p.add_argument("-c", "--channel", required=required, default=None,
                   help="python-can channel (e.g. vcan0, or ws://127.0.0.1:PORT/ for remote)")
    p.add_argument("--bus-kwargs", default=None, metavar="JSON",
                   help='extra can.Bus keyword arguments as a JSON object, e.g. \'{"fd": false}\'')


def parse_bus_kwargs(text: str | None) -> dict:
    if text is None or text == "":
        return {}
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise BusConfigError(f"--bus-kwargs: not valid JSON ({exc.msg} at column {exc.colno})") from None
    if not isinstance(doc, dict):
        raise BusConfigError("--bus-kwargs: expected a JSON object of can.Bus keyword arguments")
    for key in ("interface", "channel", "bustype"):
        if key in doc:
            raise BusConfigError(f"--bus-kwargs: give {key!r} as -i/-c, not in the JSON")
    return doc


def check_interface(interface: str) -> None:
    if interface in FORBIDDEN_INTERFACES:
        raise BusConfigError(f"interface {interface!r} is not allowed: {FORBIDDEN_INTERFACES[interface]}")
    if interface not in can.VALID_INTERFACES:
        raise BusConfigError(f"unknown python-can interface {interface!r}")


def config_from_args(args, need_channel: bool = True) -> BusConfig | None:
    """The bus of -i/-c/--bus-kwargs; None when no interface was given (the runner's default)."""
    kwargs = parse_bus_kwargs(getattr(args, "bus_kwargs", None))
    if args.interface is None:
        if args.channel is not None:
            raise BusConfigError("-c/--channel given without -i/--interface")
        return None
    check_interface(args.interface)
    if need_channel and args.channel is None:
        raise BusConfigError(f"-i {args.interface} needs -c/--channel")
    return BusConfig(args.interface, args.channel, kwargs)


def open_bus(cfg: BusConfig, can_filters=None, retries: float = 0.0) -> can.BusABC:
    """can.Bus for a config. With the remote interface the filters are applied in the server
    (they travel in the bus request), which keeps unwanted frames off the websocket."""
    check_interface(cfg.interface)
    kw = dict(cfg.kwargs)
    if can_filters is not None:
        kw["can_filters"] = can_filters
    deadline = time.monotonic() + retries
    while True:
        try:
            return can.Bus(interface=cfg.interface, channel=cfg.channel, **kw)
        except (OSError, can.CanError) as exc:
            if time.monotonic() >= deadline:
                raise BusConfigError(f"cannot open bus -i {cfg.interface} -c {cfg.channel}: {exc}") from None
            time.sleep(0.05)


def shutdown_bus(bus: can.BusABC | None) -> None:
    """Close a bus, never raising (a remote bus whose server died raises on shutdown)."""
    if bus is None:
        return
    try:
        bus.shutdown()
    except Exception:  # noqa: BLE001 - closing a dead connection is not an error worth reporting
        pass


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((LOOPBACK, 0))
        return s.getsockname()[1]


def port_open(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.settimeout(0.2)
        return s.connect_ex((LOOPBACK, port)) == 0


def stop_process(proc: subprocess.Popen | None, timeout: float = 3.0) -> int | None:
    """Stop a child started in its own process group: SIGTERM to the group, then SIGKILL.
    Returns the exit code."""
    if proc is None:
        return None
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
            os.killpg(proc.pid, signal.SIGCONT)    # a stopped process acts on the TERM at once
        except ProcessLookupError:
            pass
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait(timeout)
    else:
        # The leader is gone; make sure nothing else of its group survives.
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
    return proc.returncode


class BusServer:
    """python-can-remote's server (`python -m can_remote -i virtual -c NAME -H 127.0.0.1 -p PORT`)
    in its own process group; a context manager. `config` is the clients' bus."""

    def __init__(self, channel: str | None = None, startup_timeout: float = 15.0):
        self.channel = channel or f"x80hil-{os.getpid()}-{time.monotonic_ns() % 10**9}"
        self.startup_timeout = startup_timeout
        self.proc: subprocess.Popen | None = None
        self.port: int | None = None
        self._log = None

    @property
    def url(self) -> str:
        return f"ws://{LOOPBACK}:{self.port}/"

    @property
    def config(self) -> BusConfig:
        return BusConfig("remote", self.url, {})

    def start(self) -> "BusServer":
        self._log = tempfile.TemporaryFile()
        for _attempt in range(5):
            self.port = free_port()
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "can_remote", "-i", "virtual", "-c", self.channel,
                 "-H", LOOPBACK, "-p", str(self.port)],
                stdin=subprocess.DEVNULL, stdout=self._log, stderr=self._log,
                start_new_session=True)
            deadline = time.monotonic() + self.startup_timeout
            while time.monotonic() < deadline:
                if self.proc.poll() is not None:
                    break                     # port taken in between: try another
                if port_open(self.port):
                    return self
                time.sleep(0.02)
            stop_process(self.proc)
        self.stop()
        raise RuntimeError(f"python-can-remote server did not start: {self.log_tail()}")

    def log_tail(self, n: int = 400) -> str:
        if self._log is None:
            return ""
        self._log.seek(0)
        return self._log.read().decode(errors="replace")[-n:].strip()

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self) -> None:
        stop_process(self.proc)
        if self._log is not None:
            self._log.close()
            self._log = None

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()


# -- the bus processes' command line -------------------------------------------------------
def add_run_spec_args(p) -> None:
    """--controller, the scenario options and --options: what a bus process is started with."""
    from .options import add_scenario_args   # noqa: PLC0415
    p.add_argument("--controller", required=True, help="firmware controller (firmware.core.CONTROLLERS)")
    add_scenario_args(p)
    p.add_argument("--options", default=None, metavar="JSON",
                   help="further Scenario fields as a JSON object, e.g. '{\"open_loop_voltage\": 3.5}'")


def process_parser(prog: str, description: str, clock_help: str):
    """The bus processes' common command line: the bus (required), the run spec, --clock,
    --autostart and --stats; the caller adds its own options."""
    import argparse   # noqa: PLC0415

    from hil import wire   # noqa: PLC0415
    p = argparse.ArgumentParser(prog=prog, description=description)
    add_bus_args(p, required=True)
    add_run_spec_args(p)
    p.add_argument("--clock", choices=tuple(wire.CLOCKS), default="lockstep", help=clock_help)
    p.add_argument("--autostart", action="store_true", help="start at once instead of on a START frame")
    p.add_argument("--stats", default=None, help="write run statistics (JSON) here on exit")
    return p


def raise_interrupt(signum, frame):
    """A signal handler (SIGTERM) that unwinds like Ctrl-C, so `finally` blocks clean up."""
    raise KeyboardInterrupt


def proc_main(prog: str, parser, run, argv=None, filters=()) -> int:
    """Common `main` of the bus processes: parse, build the scenario, open the bus (server-side
    filters on a remote bus), call `run(args, bus, scenario) -> stats`, write --stats, close.
    Exit 0 done, 1 run failed, 2 bad input, 130/143 interrupted/terminated."""
    from hil import wire   # noqa: PLC0415
    from hil.options import run_spec_from_args   # noqa: PLC0415
    args = parser.parse_args(argv)
    try:
        sc = run_spec_from_args(args).scenario()
        cfg = config_from_args(args)
        if cfg is None:
            raise BusConfigError("needs -i/--interface and -c/--channel")
    except ValueError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return 2
    signal.signal(signal.SIGTERM, raise_interrupt)
    bus = None
    stats = {}
    code = 0
    try:
        bus = open_bus(cfg, wire.filters(*filters) if filters else None, retries=5.0)
        stats = run(args, bus, sc) or {}
    except KeyboardInterrupt:
        code = 143
    except BusConfigError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        code = 2
    except Exception as exc:  # noqa: BLE001 - one line on stderr, non-zero exit
        print(f"{prog}: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        code = 1
    finally:
        signal.signal(signal.SIGTERM, signal.SIG_DFL)
        shutdown_bus(bus)
    if getattr(args, "stats", None):
        stats["exit_code"] = code
        try:
            tmp = f"{args.stats}.tmp"
            with open(tmp, "w") as fh:
                json.dump(stats, fh)
            os.replace(tmp, args.stats)
        except OSError as exc:
            print(f"{prog}: error: cannot write --stats: {exc}", file=sys.stderr)
            code = code or 1
    return code
