"""`x80hil board`, `x80hil deploy` and `x80hil replay`: the firmware core against a PMS5005
board (the real X80's, or the emulated one), and a deployment's log re-run offline.

A deploy folder holds: `image/` (what the host's firmware core was flashed with, built for the
board's 50 ms sensor period), `deploy.json` (wiring, limits, period, the link), `link.log` (every
chunk of bytes both ways with its time: `SECONDS rx|tx HEX`), and the run record (`run.json`,
`timeseries.csv`, `figure.png`) computed from what the board reported, as it would be on the
real robot: the current from its current AD (a magnitude, signed by the firmware's own current
estimate), the voltage from the PWM sent and the battery voltage it reported."""
from __future__ import annotations

import argparse
import json
import signal
import sys
import tempfile
import threading
import time
from dataclasses import replace
from functools import partial
from pathlib import Path
from typing import Any

import can
import numpy as np

from firmware.core import FirmwareCore
from firmware.deploy import (
    EXPERIMENTS,
    IDENTIFY_DEFAULT_VOLTAGE,
    IDENTIFY_MIN_DURATION_S,
    LINK_LOSS_PERIODS,
    Limits,
    Pms5005Host,
    RawLog,
    ScheduleController,
    StepLog,
    Wiring,
    deploy,
    identification_schedule,
    pwm_command,
    shutdown_frames,
    startup_frames,
)
from firmware.image import load_image, load_image_files
from firmware.node import FirmwareShell
from hil.pms5005 import codec
from hil.pms5005.link import Link, PtyBoardLink, SerialLink, UdpBoardLink, UdpClientLink
from plant_emulator.board import HOST_TIMEOUT_S, BoardSetup, Pms5005Board, serve
from plant_emulator.terrain import Terrain

from .bus import wire
from .bus.config import BusConfig, add_bus_args, config_from_args, open_bus, shutdown_bus
from .bus.node import raise_interrupt
from .cmd_offline import add_figures_arg, run_files, summary_line
from .controllers import CONTROLLERS
from .errors import InputError, RunFailed
from .files import Writer, check_output_folder, write_outputs
from .flash import scenario_image
from .helpformat import DefaultsHelpFormatter
from .logdecode import decode_log, firmware_summary
from .offline import run_meta
from .options import add_run_choice, add_scenario_args, scenario_args, scenario_from_args
from .progress import bar, step_callback
from .record import RunRecord, write_bytes, write_json, write_text
from .scenario import DEFAULT_TS, Scenario, make_scenario, preset_scenario

BOARD_PERIOD_S = 0.05           # the PMS5005's sensor stream: 20 Hz (x80-facts 2.8)
# The ground of an experiment (`--experiment identify`): level, and long enough for any run.
LEVEL = Terrain("level", (1000.0,), (0.0,))


def add_parsers(sub: Any) -> None:
    p = sub.add_parser("board", help="an emulated PMS5005 board: the plant behind Dr Robot's protocol",
                       formatter_class=DefaultsHelpFormatter,
                       description="Serve an emulated X80 motor board over a pseudo-terminal (--pty; "
                                   "open its path like /dev/ttyUSB0) and/or UDP on 127.0.0.1 (--udp; "
                                   "port 0 picks one). Prints `pty PATH` and `udp HOST:PORT` first, "
                                   "then serves until SIGINT or SIGTERM.")
    p.add_argument("--pty", action="store_true", help="serve a pseudo-terminal")
    p.add_argument("--udp", default=None, metavar="127.0.0.1:PORT", help="serve UDP on this address")
    p.add_argument("--time-scale", type=float, default=1.0,
                   help="board time per wall second: physics and stream run this much faster")
    p.add_argument("--command-delay", type=float, default=0.0,
                   help="ms the board holds each host message before acting on it (emulated latency)")
    p.add_argument("--host-timeout", type=float, default=HOST_TIMEOUT_S,
                   help="seconds of board time without a host frame before every channel is suspended (0: never)")
    p.add_argument("--lockstep", action="store_true",
                   help="after each sensor packet, wait (up to 0.1 s) for the host's answer before the next "
                        "loop tick: commands never act late on a busy machine (tests); a real board never waits")
    _wiring_args(p)
    add_scenario_args(p)
    p.set_defaults(func=cmd_board)

    p = sub.add_parser("deploy", help="run a controller on a PMS5005 board (serial or UDP)",
                       formatter_class=DefaultsHelpFormatter,
                       description="Drive a Dr Robot X80 motor board (or `x80hil board`) with the "
                                   "firmware core on this host at the board's 50 ms sensor period, "
                                   "commanding PWM; record everything into --out.")
    p.add_argument("--port", help="serial device or pyserial URL (/dev/ttyUSB0, socket://, rfc2217://, loop://)")
    p.add_argument("--udp", help="the robot's WiFi module as HOST:PORT (the X80's port is 10001)")
    p.add_argument("--dry-run", action="store_true",
                   help="print the frames the start and the stop would send, and send nothing")
    add_bus_args(p)   # -i/-c: a CAN motor board that speaks hil/bus/x80hil.dbc, at its 20 ms period
    add_run_choice(p)
    # A third member of add_run_choice's required either-or group (argparse keeps the group list).
    p._mutually_exclusive_groups[-1].add_argument(
        "--experiment", choices=EXPERIMENTS,
        help="an open-loop experiment instead of a controller: identify = voltage steps, a PRBS "
             "and coasting, forwards and backwards, on level ground, at most --voltage-limit "
             f"(default {IDENTIFY_DEFAULT_VOLTAGE:g} V), for --duration (at least "
             f"{IDENTIFY_MIN_DURATION_S:g} s; 30 s or more for `x80hil identify`), with the count-"
             "difference estimator")
    p.add_argument("--out", default=None, help="output folder (needed unless --dry-run)")
    p.add_argument("--voltage-limit", type=float, default=None,
                   help="|V| per wheel (none: the controller's own limit)")
    p.add_argument("--ramp", type=float, default=None, help="voltage slew limit, V/s")
    p.add_argument("--max-speed", type=float, default=None,
                   help="wheel speed, m/s, above which that wheel's drive is cut for the step")
    p.add_argument("--command-delay", type=float, default=0.0,
                   help="ms from a sensor packet until the board applies the command it causes, as "
                        "measured; the Kalman filter is designed for it (it must be known: see README)")
    _wiring_args(p)
    add_figures_arg(p)
    add_scenario_args(p)
    p.set_defaults(func=cmd_deploy)

    p = sub.add_parser("replay", help="re-run the firmware core on a deploy log: the same commands, bit for bit",
                       formatter_class=DefaultsHelpFormatter,
                       description="Decode DIR/link.log into the run record and re-run the firmware "
                                   "core of DIR/image on the logged sensor packets; exit 1 if any "
                                   "command differs from the logged one.")
    p.add_argument("log_dir", metavar="DIR", help="a deploy folder")
    p.add_argument("--out", required=True, help="output folder for the decoded run record")
    add_figures_arg(p)
    p.set_defaults(func=cmd_replay)


def _wiring_args(p: argparse.ArgumentParser) -> None:
    d = Wiring()
    p.add_argument("--left-channel", type=int, default=d.left_channel, help="board channel of the left wheel")
    p.add_argument("--right-channel", type=int, default=d.right_channel, help="board channel of the right wheel")
    p.add_argument("--left-sign", type=int, choices=(1, -1), default=d.left_sign,
                   help="+1 if positive PWM drives the left wheel forward")
    p.add_argument("--right-sign", type=int, choices=(1, -1), default=d.right_sign,
                   help="+1 if positive PWM drives the right wheel forward (Dr Robot's X80 node: -1)")


def _wiring(args: argparse.Namespace) -> Wiring:
    w = Wiring(args.left_channel, args.right_channel, args.left_sign, args.right_sign)
    if set(w.channels) - {0, 1} or w.left_channel == w.right_channel:
        raise InputError("--left-channel and --right-channel must be 0 and 1 (the channels with encoders)")
    return w


# -- board ----------------------------------------------------------------------------------------
def cmd_board(args: argparse.Namespace) -> int:
    if not args.pty and args.udp is None:
        raise InputError("say what to serve: --pty and/or --udp 127.0.0.1:PORT")
    if not args.time_scale > 0:
        raise InputError(f"--time-scale must be > 0, got {args.time_scale}")
    if not 0 <= args.command_delay <= 1000 or args.command_delay % 10:
        raise InputError(f"--command-delay must be a multiple of the board's 10 ms loop tick in "
                         f"[0, 1000] ms, got {args.command_delay}")
    sc = make_scenario("open-loop", **scenario_args(args))
    w = _wiring(args)
    board = Pms5005Board(BoardSetup(sc.params, sc.terrain, sc.seed, *w.channels, *w.signs))
    links: list[Link] = []
    try:
        if args.pty:
            pty = PtyBoardLink()
            links.append(pty)
            print(f"pty {pty.path}", flush=True)
        if args.udp is not None:
            udp = UdpBoardLink(args.udp)
            links.append(udp)
            print(f"udp {udp.address}", flush=True)
        stop = threading.Event()
        for signum in (signal.SIGINT, signal.SIGTERM):
            signal.signal(signum, lambda *_: stop.set())
        stats = serve(board, links, args.time_scale, stop.is_set, host_timeout=args.host_timeout,
                      command_delay=args.command_delay / 1000, wait_for_host=0.1 if args.lockstep else 0.0)
    finally:
        for link in links:
            link.close()
    print(json.dumps(stats), file=sys.stderr)
    return 0


# -- deploy -----------------------------------------------------------------------------------------
def experiment_scenario(kw: dict[str, Any]) -> Scenario:
    """The scenario an experiment deploys (the image of open loop, whose controller the schedule
    replaces; on level ground): from the scenario settings, as deploy.json keeps them. Its
    estimator is the count difference: the Kalman filter's model is what the experiment is to
    identify, and on a robot unlike the prior its innovations would trip the supervisor's
    estimator check (the other checks stay)."""
    kw = {k: v for k, v in kw.items() if k not in ("terrain", "estimator")}
    return replace(make_scenario("open-loop", **kw, estimator="difference", label="identify"), terrain=LEVEL)


def experiment_schedule(sc: Scenario, amplitude: float) -> list[float]:
    return identification_schedule(sc.ts, sc.duration, amplitude, sc.seed)


def deploy_scenario(args: argparse.Namespace, ts: float) -> Scenario:
    if getattr(args, "experiment", None) is not None:
        if args.terrain != "ditch":
            raise InputError("--experiment identify runs on level ground: leave --terrain out")
        sc = experiment_scenario({**scenario_args(args), "ts": ts, "command_delay": args.command_delay / 1000})
        if sc.duration < IDENTIFY_MIN_DURATION_S:
            raise InputError(f"--duration {sc.duration:g} s is too short for --experiment identify "
                             f"(at least {IDENTIFY_MIN_DURATION_S:g} s)")
        return sc
    sc = scenario_from_args(args, ts=ts, command_delay=args.command_delay / 1000)
    if CONTROLLERS[sc.controller].node_module != "firmware":
        raise InputError(f"{sc.controller} is a host-side yardstick, not firmware: deploy runs firmware controllers")
    return sc


def cmd_deploy(args: argparse.Namespace, link: Link | None = None) -> int:
    """`link`: a board link already open (tests: plant_emulator.board.InProcessLink) instead of
    --port or --udp."""
    bus_cfg = config_from_args(args)
    links = [name for name, given in (("--port", args.port), ("--udp", args.udp), ("--dry-run", args.dry_run),
                                      ("-i/-c", bus_cfg)) if given]
    if len(links) != (0 if link is not None else 1):
        raise InputError("say where the board is: exactly one of --port, --udp, -i/-c (or --dry-run)"
                         + (f"; got {', '.join(links)}" if links else ""))
    if bus_cfg is not None:
        if args.experiment is not None:
            raise InputError("--experiment runs on a PMS5005 board (--port or --udp)")
        return deploy_can(args, bus_cfg)
    sc = deploy_scenario(args, BOARD_PERIOD_S)
    wiring = _wiring(args)
    if args.dry_run:
        for frame in startup_frames(wiring):
            print(f"start {frame.hex(' ')}")
        neutral = pwm_command(wiring, (codec.PWM_NEUTRAL, codec.PWM_NEUTRAL))
        print(f"step  {neutral.hex(' ')}  (one per motor packet; neutral shown)")
        for frame in shutdown_frames(wiring):
            print(f"stop  {frame.hex(' ')}")
        return 0
    if args.out is None:
        raise InputError("--out is needed (unless --dry-run)")
    check_output_folder(args.out)
    limit = sc.voltage_limit if args.voltage_limit is None else args.voltage_limit
    if args.experiment is not None and args.voltage_limit is None:
        limit = min(IDENTIFY_DEFAULT_VOLTAGE, sc.params.battery_voltage)
    if not 0 < limit <= sc.params.battery_voltage:
        raise InputError(f"--voltage-limit must be in (0, {sc.params.battery_voltage:g}] V, got {limit}")
    limits = Limits(limit, args.ramp, args.max_speed)
    image = scenario_image(sc)
    loaded = load_image_files(image, source=f"image of {sc.label}")
    experiment = None
    if args.experiment is not None:
        experiment = {"name": args.experiment, "amplitude_v": limit}
        controller: Any = ScheduleController(experiment_schedule(sc, limit))
    else:
        controller = CONTROLLERS[loaded.controller].factory(loaded.config)
    core = FirmwareCore(loaded.config, controller)
    host = Pms5005Host(core, wiring, limits)
    if link is None:
        link = SerialLink(args.port) if args.port else UdpClientLink(args.udp)
    log = RawLog()
    stats: dict[str, Any] = {}
    failed: BaseException | None = None
    old = signal.signal(signal.SIGTERM, raise_interrupt)
    try:
        with bar(round(sc.duration / sc.ts), f"{sc.label} on the board") as b:
            deploy(host, link, sc.duration, log, stats, progress=step_callback(b))
    except BaseException as exc:  # noqa: BLE001 - recorded in deploy.json, then raised again
        failed = exc
    finally:
        signal.signal(signal.SIGTERM, old)
        link.close()
        # Whatever happened, what was recorded is written (a partial run is still evidence).
        settings = {"link": args.port or (f"udp {args.udp}" if args.udp else type(link).__name__),
                    "ts": sc.ts, "controller": sc.controller,
                    "preset": args.preset, "experiment": experiment,
                    "scenario": {**scenario_args(args), **({"terrain": LEVEL.name} if experiment else {})},
                    "label": sc.label, "wiring": vars(wiring), "limits": vars(limits),
                    "link_loss_periods": LINK_LOSS_PERIODS, "stats": stats,
                    "failed": None if failed is None else (str(failed) or type(failed).__name__)}
        files: dict[str, Writer] = {f"image/{name}": partial(write_bytes, data=data) for name, data in image.items()}
        files["deploy.json"] = partial(write_json, doc=settings)
        files["link.log"] = partial(write_text, text="\n".join(log.lines()) + "\n")
        record = deploy_record(sc, host.steps, wiring) if len(host.steps) > 1 else None
        if record is not None:
            files.update(run_files(record, args.figures))
        write_outputs(args.out, files)
    if failed is not None:
        raise failed
    head = (f"{summary_line(record)} (from the board's reports)" if record is not None
            else f"{sc.label}: {len(host.steps)} step, too short for a run record")
    print(f"{head} | "
          f"{len(host.steps)} steps, {stats.get('parser_frames', 0)} frames in, "
          f"{stats.get('parser_garbage_bytes', 0)} garbage bytes -> {args.out}")
    return 0


def deploy_record(sc: Scenario, steps: list[StepLog], wiring: Wiring) -> RunRecord:
    """The run record of a deployment from what the board reported. Row k is the period after
    motor packet k: the voltage the PWM of step k applies, and the current the board measured
    over it, which packet k+1 reports; so there is one row fewer than steps."""
    p = sc.params
    n = len(steps) - 1
    rec = RunRecord(n, {**run_meta(sc), "transport": "pms5005"})
    g, r, gear = p.gravity, p.wheel_radius, p.gear_ratio
    v_prev = 0.0
    per_count = 1.0 / p.counts_per_meter
    elapsed = 0                          # board periods since the first step (lost ones counted)
    for k in range(n):
        s0, s1 = steps[k], steps[k + 1]
        dist = sum(s0.travel_counts) / 2 * per_count
        wheel = np.array(s0.speed_q) / 65536.0                 # wheel rad/s, the firmware's estimate
        v = float(wheel.mean() * r)
        slope = sc.terrain.slope_deg(dist)
        # Board time, in sensor periods (the host's own clock runs faster against a board
        # emulated faster than real time; `link.log` keeps it). A step after lost packets
        # starts later by the periods it spans; the record's rows stay one per step, each
        # row's voltage held for Ts, so energy over lost periods is not counted.
        elapsed += s0.periods if k else 0
        rec.shared["t"][k], rec.shared["s"][k], rec.shared["v"][k] = elapsed * sc.ts, dist, v
        rec.shared["alpha_deg"][k] = slope
        rec.shared["xi"][k] = (v - v_prev) / sc.ts / g if k else 0.0
        rec.omega[k] = float(wheel.mean() * gear)
        rec.t_mech[k] = p.motor_load_torque(np.radians(slope))
        volts = [(pwm - codec.PWM_NEUTRAL) / codec.PWM_NEUTRAL * s0.battery_v * sign
                 for pwm, sign in zip(s0.pwm, wiring.signs)]
        amps = [codec.motor_current_amps(ad) * (-1.0 if cq < 0 else 1.0)
                for ad, cq in zip(s1.adc, s1.current_q)]
        rec.motor["v_a"][k] = volts
        rec.motor["i_a"][k] = amps
        v_prev = v
    rec.meta["final_s_m"] = sum(steps[n].travel_counts) / 2 * per_count
    rec.derive(p.motor_constant)
    return rec


def settings_scenario(settings: dict[str, Any]) -> Scenario:
    """The scenario a deploy ran, from its deploy.json (an experiment's, a preset's or a
    controller's)."""
    kw = {**settings["scenario"], "ts": settings["ts"]}
    if settings.get("experiment") is not None:
        return experiment_scenario(kw)
    if settings["preset"]:
        return preset_scenario(settings["preset"], **kw)
    return make_scenario(settings["controller"], **kw)


# -- replay -----------------------------------------------------------------------------------------
def cmd_replay(args: argparse.Namespace) -> int:
    folder = Path(args.log_dir)
    try:
        settings = json.loads((folder / "deploy.json").read_text())
        lines = (folder / "link.log").read_text().splitlines()
    except (OSError, ValueError) as exc:
        raise InputError(f"{folder}: not a deploy folder ({exc})") from None
    image = load_image(folder / "image")
    out = Path(args.out).resolve()
    if out == folder.resolve() or folder.resolve().is_relative_to(out):
        raise InputError(f"--out {args.out} would replace the deploy folder {folder} it replays")
    if image.controller not in CONTROLLERS:
        raise InputError(f"{folder}/image: unknown controller {image.controller!r}")
    check_output_folder(args.out)
    sc = settings_scenario(settings)
    experiment = settings.get("experiment")
    if experiment is not None:
        controller: Any = ScheduleController(experiment_schedule(sc, experiment["amplitude_v"]))
    else:
        controller = CONTROLLERS[image.controller].factory(image.config)
    core = FirmwareCore(image.config, controller)
    wiring = Wiring(**settings["wiring"])
    host = Pms5005Host(core, wiring, Limits(**settings["limits"]))
    rx, tx = codec.StreamParser(expect_rid=codec.PC_ID), codec.StreamParser(expect_rid=codec.BOARD_ID)
    replayed: list[bytes] = []
    logged: list[Any] = []
    for line in lines:
        t_text, direction, hex_text = line.split(" ")
        data = bytes.fromhex(hex_text)
        if direction == "tx":
            logged += [m for m in tx.feed(data) if isinstance(m, codec.AllMotorCommand)]
            continue
        for msg in rx.feed(data):
            if isinstance(msg, codec.StandardSensorData):
                host.on_standard_packet(msg)
            elif isinstance(msg, codec.MotorSensorData):
                frame = host.on_motor_packet(msg, float(t_text))
                if frame is not None:
                    replayed.append(frame)
    logged_frames = [codec.encode(m) for m in logged][:len(replayed)]   # the stop's neutral last
    same = sum(a == b for a, b in zip(replayed, logged_frames))
    if sc.params.sha256 != image.params_sha256:
        raise InputError(f"{folder}: the robot parameters the deploy named ({sc.params.source}) are not "
                         "the ones its image was made for")
    if len(host.steps) > 1:
        write_outputs(args.out, run_files(deploy_record(sc, host.steps, wiring), args.figures))
    print(f"replay: {len(replayed)} commands re-computed, {same} identical to the logged ones -> {args.out}")
    if same != len(replayed) or len(replayed) == 0:
        raise RunFailed(f"replay differs from the log: {len(replayed) - same} of {len(replayed)} commands")
    return 0


# -- a CAN board --------------------------------------------------------------------------------------
def deploy_can(args: argparse.Namespace, bus_cfg: BusConfig) -> int:
    """The firmware node's shell in this process, on the real-time clock, against a motor board
    on a CAN bus that speaks the project's DBC (the plant node, or a board built to it). Every
    frame is logged (`can.blf`, through a second bus connection); with the emulated board's truth
    frames in the log, the run record comes from them as in a HIL run."""
    if bus_cfg.interface == "virtual":
        raise InputError("-i virtual is a bus inside one process; the board is another process")
    if args.out is None:
        raise InputError("--out is needed")
    sc = deploy_scenario(args, DEFAULT_TS)
    check_output_folder(args.out)
    image = scenario_image(sc)
    loaded = load_image_files(image, source=f"image of {sc.label}")
    core = FirmwareCore(loaded.config, CONTROLLERS[loaded.controller].factory(loaded.config))
    with tempfile.TemporaryDirectory(prefix="x80hil-deploy-") as tmp:
        log_path = Path(tmp) / "can.blf"
        bus = tap = notifier = None
        shell: FirmwareShell | None = None
        failed: BaseException | None = None
        old = signal.signal(signal.SIGTERM, raise_interrupt)
        try:
            bus = open_bus(bus_cfg, wire.filters("EncoderFeedback", "CurrentFeedback", "PlantStatus"), retries=2.0)
            tap = open_bus(bus_cfg, retries=2.0)
            notifier = can.Notifier(tap, [can.Logger(str(log_path))], timeout=0.05)
            shell = FirmwareShell(core, bus, clock="realtime", autostart=True)
            shell.run_for, shell.stop_when_done = sc.duration + 1.0, True
            # The DBC's run control: the emulated board starts its clock on START and ends on
            # STOP; a board that runs on its own ignores both.
            shell.send("HilControl", Command=wire.CMD_START, Clock=wire.CLOCK_REALTIME, Counter=0)
            try:
                shell.run()
            finally:
                shell.stop_driving()                  # and the board's own watchdog coasts 100 ms later
                shell.send("HilControl", Command=wire.CMD_STOP, Clock=wire.CLOCK_REALTIME, Counter=1)
        except BaseException as exc:       # a run that started is recorded first, then raised again
            if shell is None:
                raise
            failed = exc
        finally:
            signal.signal(signal.SIGTERM, old)
            if notifier is not None:
                time.sleep(0.3)                # the log's connection is a second client: let it catch up
                notifier.stop(timeout=2.0)
            shutdown_bus(tap)
            shutdown_bus(bus)
        assert shell is not None
        stats = shell.stats
        files: dict[str, Writer] = {f"image/{name}": partial(write_bytes, data=data) for name, data in image.items()}
        files["can.blf"] = partial(write_bytes, data=log_path.read_bytes())
        fw = firmware_summary(stats, sc.ts)
        summary: dict[str, Any] = {"bus": {"interface": bus_cfg.interface, "channel": bus_cfg.channel},
                                   "firmware": fw, "controller": sc.controller, "label": sc.label,
                                   "failed": None if failed is None else (str(failed) or type(failed).__name__)}
        rec: RunRecord | None = None
        try:
            rec, logdoc = decode_log(log_path, sc, stats)
        except RunFailed as exc:               # a board without truth frames, or a cut-short run
            summary["record"] = str(exc)
        else:
            summary.update({k: logdoc[k] for k in ("frames", "sequence", "lost_total", "bad_frames")})
            files.update(run_files(rec, args.figures))
        files["deploy.json"] = partial(write_json, doc=summary)
        write_outputs(args.out, files)     # what was recorded is written, a partial run too
    if failed is not None:
        raise failed
    head = summary_line(rec) if rec is not None else f"{sc.label}: {summary['record']}"
    print(f"{head} | CAN {bus_cfg.describe()}, {fw['steps']} steps, deadline misses {fw['deadline_misses']} "
          f"-> {args.out}")
    return 0
