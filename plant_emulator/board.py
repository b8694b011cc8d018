"""An emulated PMS5005 motor board: the plant emulator behind Dr Robot's serial/UDP protocol
(hil/pms5005/codec.py), so that a host program written for the real board (ours, `x80hil
deploy`, or Dr Robot's own driver) can drive the emulated robot unchanged.

`Pms5005Board` is the board's logic and owns the plant; `serve` is its I/O shell (a pty and/or a
UDP socket on 127.0.0.1, the board's loop and its sensor stream on the wall clock, scaled by
`time_scale`).

What the board does, and where that is sourced (x80-facts) or assumed:
- Channels: 0..5 are DC motor channels; `left_channel`/`right_channel` say which drives which
  wheel, and each channel's mounting sign says whether a positive drive turns its wheel forward
  (Dr Robot's X80 node negates the right wheel: the default here; the X80SV negates the left).
  The encoder on a channel counts that motor's own rotation, so a mirrored motor counts down when
  its wheel drives forward. Only channels 0 and 1 have encoders (2.4).
- All channels are suspended at boot (2.3); any motion command (PWM, position, velocity) enables
  its channel (2.3 says so for position and PWM; Dr Robot's ROS nodes drive the X80 with
  velocity commands alone, which only works if those enable too). MOTORENABLE [0, ch] suspends,
  [1, ch] resumes. A suspended channel drives 0 V (the H-bridge's open state is not modelled).
- PWM: 0..32767, 16383 stop, V = (pwm - 16383)/16383 * motor battery voltage (2.5).
- The board's own loops (assumed: no public source gives the firmware's law or rate): velocity
  in encoder pulses/s and position in counts, each a PID on the channel's error with the board's
  parameter semantics kp, kd, ki = ki_x100/100 (2.4; defaults kp 50, kd 5, ki_x100 0, from the SDK
  manual text), output in PWM counts offset from neutral (LOOP_GAIN_DIVISOR 1: with the default
  gains a velocity command settles at about 80 % of its value, P-only, and steadily). It runs
  at LOOP_PERIOD_S = 10 ms: a speed measured over one 10 ms period would be 7 counts at the X80's
  walking pace, too coarse, so the speed is the count difference over the last sensor period
  (50 ms), the same figure the sensor packet reports.
- Sensor packets (2.6, 2.8): motor 0x7B, custom 0x7C and standard 0x7D, back to back, every 50 ms
  (the documented default and maximum refresh, 20 Hz), from boot ("by default all sensor data
  sending is enabled"); a request DID with LEN 0 makes its packet continuous again, [n] sends n
  more, [0] stops it. Encoder position as the board reports it (16-bit field counting 0..32767),
  speed as a magnitude with the direction bit set for forward (positive) counting, current as the
  12-bit AD of the magnitude of the mean current over the sensor period (I = AD/728, with the
  plant's ADC noise; the averaging is assumed, as for the CAN plant's ADC), battery voltages as
  AD counts (motor 24*AD/4095, board and servo 9*AD/4095).
- Host silence (assumed: no source says what the board does): with no valid frame from the host
  for 2 s (Dr Robot's driver's own link-loss time, COMM_LOST_TH), every channel is suspended, so
  a host that dies leaves the robot stopped.
- System packets: a ping [0] is answered with an ACK [1]; an ACK from the host is not answered
  (Dr Robot's driver answers every board ACK with an ACK: an ACK for an ACK would never end).
- Frames with a bad CRC, a wrong destination, garbage and truncated frames are dropped and
  counted (the codec's stream parser); commands the board does not act on (servo, custom IO,
  friction compensation, sensor usage) are counted and acknowledged by nothing.
"""
from __future__ import annotations

import math
import time
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any

from hil.pms5005 import codec
from hil.pms5005.link import Link

from .model import Plant
from .params import RobotParams
from .sensors import Sensors
from .terrain import Terrain

LOOP_PERIOD_S = 0.01           # the board's own control loop (assumed, see the docstring)
SENSOR_PERIOD_S = 0.05         # 20 Hz, the documented default
LOOP_GAIN_DIVISOR = 1          # PWM counts per unit of the board PID's output (assumed)
DEFAULT_PID = (50, 5, 0)       # kp, kd, ki_x100 (x80-facts 1, the SDK manual's defaults)
BOARD_VOLTAGE = 9.0            # the board supply the standard packet reports (assumed: full)
HOST_TIMEOUT_S = 2.0           # no host frame for this long: suspend (assumed, see the docstring)
PWM_MODE, POSITION_MODE, VELOCITY_MODE = 0, 1, 2   # x80-facts 2.4, sub 14


@dataclass
class Channel:
    enabled: bool = False
    mode: int = PWM_MODE
    target: int = codec.PWM_NEUTRAL        # PWM counts, counts, or pulses/s by mode
    pid: dict[int, tuple[int, int, int]] = field(
        default_factory=lambda: {POSITION_MODE: DEFAULT_PID, VELOCITY_MODE: DEFAULT_PID})
    integral: float = 0.0
    last_error: float = 0.0
    pwm: int = codec.PWM_NEUTRAL           # what the channel applies now


@dataclass(frozen=True)
class BoardSetup:
    params: RobotParams
    terrain: Terrain
    seed: int = 0
    left_channel: int = 0
    right_channel: int = 1
    left_sign: int = 1
    right_sign: int = -1


class Pms5005Board:
    """The board's logic: `receive` acts on a host message and returns reply frames; `tick`
    advances the board's loop and the plant by LOOP_PERIOD_S; `sensor_frames` is what the board
    streams now (call it every SENSOR_PERIOD_S)."""

    def __init__(self, setup: BoardSetup):
        self.setup = setup
        p = setup.params
        self.plant = Plant(p, setup.terrain, LOOP_PERIOD_S)
        self.sensors = Sensors(p, setup.seed)
        self.channels = [Channel() for _ in range(6)]
        self.wheel_of = {setup.left_channel: 0, setup.right_channel: 1}
        self.sign = {setup.left_channel: setup.left_sign, setup.right_channel: setup.right_sign}
        self.counts_per_meter = p.counts_per_meter
        self.modulus = p.encoder_modulus
        window = round(SENSOR_PERIOD_S / LOOP_PERIOD_S)
        # Encoder counts (unwrapped, the channel's own sense) over the last sensor period.
        self.history: dict[int, deque[int]] = {ch: deque([0] * (window + 1), maxlen=window + 1)
                                               for ch in self.wheel_of}
        self.adc = [0] * 6
        self._current_sum = [0.0, 0.0]      # per wheel, over the sensor period so far
        self._current_n = 0
        # Per packet kind: None = continuous, n > 0 = n more packets, 0 = stopped.
        self.stream: dict[int, int | None] = {codec.GET_MOTOR_SENSOR_DATA: None,
                                              codec.GET_CUSTOM_SENSOR_DATA: None,
                                              codec.GET_STANDARD_SENSOR_DATA: None}
        self.stats = {"commands": 0, "ignored": 0, "pings": 0, "acks": 0, "ticks": 0, "packets": 0,
                      "host_timeouts": 0}

    # -- sensors ------------------------------------------------------------------------------
    def encoder_counts(self, ch: int) -> int:
        """The channel's encoder, unwrapped, counting its motor's rotation."""
        travel = self.plant.wheel_travel[self.wheel_of[ch]]
        return math.floor(self.sign[ch] * travel * self.counts_per_meter)

    def speed_pps(self, ch: int) -> int:
        """Signed pulses/s over the last sensor period."""
        h = self.history[ch]
        return round((h[-1] - h[0]) / SENSOR_PERIOD_S)

    # -- host messages ------------------------------------------------------------------------
    def receive(self, msg: Any) -> list[bytes]:
        if isinstance(msg, codec.System):
            if msg.code == codec.SYSTEM_PING:
                self.stats["pings"] += 1
                return [codec.encode(codec.System(codec.SYSTEM_ACK), to_pc=True)]
            self.stats["acks"] += msg.code == codec.SYSTEM_ACK
            return []
        if isinstance(msg, codec.SensorRequest):
            for did in self._request_dids(msg.did):
                self.stream[did] = None if msg.count is None else msg.count
            return []
        self.stats["commands"] += 1
        if isinstance(msg, codec.MotorCommand) and msg.did in MOTION_MODES:
            self._command(msg.channel, MOTION_MODES[msg.did], msg.value)
        elif isinstance(msg, codec.AllMotorCommand) and msg.did in MOTION_MODES:
            for ch, value in enumerate(msg.values):
                if value is not None:
                    self._command(ch, MOTION_MODES[msg.did], value)
        elif isinstance(msg, codec.MotorEnable):
            if msg.channel < 6:                 # 6..11 are the servo channels
                state = self.channels[msg.channel]
                state.enabled = msg.enable
                state.integral = state.last_error = 0.0
        elif isinstance(msg, codec.PidSetting):
            mode = POSITION_MODE if msg.loop == "position" else VELOCITY_MODE
            self.channels[msg.channel].pid[mode] = (msg.kp, msg.kd, msg.ki_x100)
        elif isinstance(msg, codec.ControlMode):
            self.channels[msg.channel].mode = msg.mode
        else:
            self.stats["ignored"] += 1
        return []

    @staticmethod
    def _request_dids(did: int) -> Iterable[int]:
        if did == codec.GET_ALL_SENSOR_DATA:
            return (codec.GET_MOTOR_SENSOR_DATA, codec.GET_CUSTOM_SENSOR_DATA, codec.GET_STANDARD_SENSOR_DATA)
        return (did,)

    def suspend_all(self) -> None:
        if any(c.enabled for c in self.channels):
            self.stats["host_timeouts"] += 1
        for c in self.channels:
            c.enabled = False

    def _command(self, channel: int, mode: int, value: int) -> None:
        ch = self.channels[channel]
        if ch.mode != mode or not ch.enabled:
            ch.integral = ch.last_error = 0.0
        ch.mode, ch.target, ch.enabled = mode, value, True

    # -- the loop -------------------------------------------------------------------------------
    def _output(self, index: int, ch: Channel) -> int:
        """The PWM the channel applies this loop period."""
        if not ch.enabled:
            return codec.PWM_NEUTRAL
        if ch.mode == PWM_MODE:
            return min(max(ch.target, 0), codec.PWM_MAX)
        if index not in self.history:
            return codec.PWM_NEUTRAL          # closed loops need an encoder (channels 0 and 1)
        # Position as the board's 16-bit counter reads it (no wrap-around logic: a target is
        # reached the way the counter runs).
        measured = self.speed_pps(index) if ch.mode == VELOCITY_MODE else self.history[index][-1] % self.modulus
        kp, kd, ki_x100 = ch.pid[ch.mode]
        error = float(ch.target - measured)
        ch.integral += error * LOOP_PERIOD_S
        out = (kp * error + kd * (error - ch.last_error) + ki_x100 / 100.0 * ch.integral) / LOOP_GAIN_DIVISOR
        ch.last_error = error
        return min(max(round(codec.PWM_NEUTRAL + out), 0), codec.PWM_MAX)

    def tick(self) -> None:
        volts = [0.0, 0.0]
        battery = self.setup.params.battery_voltage
        for index, ch in enumerate(self.channels):
            ch.pwm = self._output(index, ch)
            if index in self.wheel_of:
                v = (ch.pwm - codec.PWM_NEUTRAL) / codec.PWM_NEUTRAL * battery
                volts[self.wheel_of[index]] = self.sign[index] * v
        self.plant.step(volts[0], volts[1])
        for m in (0, 1):
            self._current_sum[m] += self.plant.mean_current[m]
        self._current_n += 1
        for index in self.wheel_of:
            self.history[index].append(self.encoder_counts(index))
        self.stats["ticks"] += 1

    def _sample_adc(self) -> None:
        """The current ADs: the mean current over the sensor period, as the CAN plant's ADC
        (assumed: how the real board samples is not known)."""
        n = max(self._current_n, 1)
        adc = self.sensors.current_adc((self._current_sum[0] / n, self._current_sum[1] / n))
        for index, wheel in self.wheel_of.items():
            self.adc[index] = adc[wheel]
        self._current_sum = [0.0, 0.0]
        self._current_n = 0

    # -- the stream ---------------------------------------------------------------------------
    def _due(self, did: int) -> bool:
        left = self.stream[did]
        if left is None:
            return True
        if left > 0:
            self.stream[did] = left - 1
            return True
        return False

    def sensor_frames(self) -> bytes:
        self._sample_adc()
        out = b""
        if self._due(codec.GET_MOTOR_SENSOR_DATA):
            out += codec.encode(self.motor_packet(), to_pc=True)
        if self._due(codec.GET_CUSTOM_SENSOR_DATA):
            out += codec.encode(codec.CustomSensorData(ad=(0,) * 8, digital_in=0), to_pc=True)
        if self._due(codec.GET_STANDARD_SENSOR_DATA):
            out += codec.encode(self.standard_packet(), to_pc=True)
        self.stats["packets"] += bool(out)
        return out

    def motor_packet(self) -> Any:
        pos, speed, direction = [0, 0], [0, 0], 0
        for enc, ch in enumerate(sorted(self.wheel_of)):
            pos[enc] = self.history[ch][-1] % self.modulus
            pps = self.speed_pps(ch)
            speed[enc] = min(abs(pps), 0xFFFF)
            direction |= (pps >= 0) << enc
        return codec.MotorSensorData(pot_ad=(0,) * 6, current_ad=tuple(self.adc),
                                     encoder_pos=(pos[0], pos[1]), encoder_speed=(speed[0], speed[1]),
                                     direction=direction)

    def standard_packet(self) -> Any:
        p = self.setup.params
        return codec.StandardSensorData.with_batteries(
            board=codec.volts_to_ad(BOARD_VOLTAGE, 9.0), motor=codec.volts_to_ad(p.battery_voltage, 24.0),
            servo=codec.volts_to_ad(BOARD_VOLTAGE, 9.0))


MOTION_MODES = {codec.MOTOR_PWM_CTRL: PWM_MODE, codec.MOTOR_PWM_CTRL_ALL: PWM_MODE,
                codec.MOTOR_POSITION_CTRL: POSITION_MODE, codec.MOTOR_POSITION_CTRL_ALL: POSITION_MODE,
                codec.MOTOR_VELOCITY_CTRL: VELOCITY_MODE, codec.MOTOR_VELOCITY_CTRL_ALL: VELOCITY_MODE}


class InProcessLink:
    """The board in this process behind a host's `Link`, with no clock: what `serve` does over a
    pty, tick for tick (a host message acts before the next loop tick, the stream goes out after
    every SENSOR_PERIOD_S of ticks), the board advancing only when the host waits for data. For
    tests and benches that run a whole deployment in one process, faster than any time scale."""

    def __init__(self, board: Pms5005Board):
        self.board = board
        self.parser = codec.StreamParser(expect_rid=codec.BOARD_ID)
        self.replies = b""
        self.per_packet = round(SENSOR_PERIOD_S / LOOP_PERIOD_S)

    def send(self, data: bytes) -> None:
        for msg in self.parser.feed(data):
            for reply in self.board.receive(msg):
                self.replies += reply

    def recv(self, timeout: float) -> bytes:
        if self.replies:
            out, self.replies = self.replies, b""
            return out
        for _ in range(self.per_packet):
            self.board.tick()
        return self.board.sensor_frames()

    def close(self) -> None:
        pass


# -- the I/O shell ------------------------------------------------------------------------------
def serve(board: Pms5005Board, links: list[Link], time_scale: float = 1.0,
          stop: Callable[[], bool] = lambda: False, duration: float | None = None,
          host_timeout: float = HOST_TIMEOUT_S, command_delay: float = 0.0,
          wait_for_host: float = 0.0) -> dict[str, Any]:
    """Run the board on the wall clock until `stop()` (or `duration` seconds of board time):
    its loop every LOOP_PERIOD_S / time_scale, its stream every SENSOR_PERIOD_S / time_scale, and
    whatever arrives on any link parsed and acted on in between. Replies go back on the link the
    message came from; the stream goes to every link (a UDP link only once a datagram named its
    peer). With no valid frame from a host for `host_timeout` seconds of board time (0: never),
    every channel is suspended. `command_delay` (board seconds, in whole loop ticks) holds each
    host message that long before the board acts on it: a link's and a board's latency, which a
    real PMS5005 has and no source states. `wait_for_host` (wall seconds, 0: never): after each
    sensor packet, hold the clock until a host message arrives (or that long): a lockstep board
    for tests on a busy machine, where a host answering late would have its command act ticks
    late; a real board never waits."""
    parsers = [codec.StreamParser(expect_rid=codec.BOARD_ID) for _ in links]
    loop_dt = LOOP_PERIOD_S / time_scale
    per_packet = round(SENSOR_PERIOD_S / LOOP_PERIOD_S)
    t0 = time.monotonic()
    k = 0
    last_host = 0                      # loop count of the last valid host frame
    delay_ticks = round(command_delay / LOOP_PERIOD_S)
    held: deque[tuple[int, Any, Link]] = deque()   # (loop count due, message, its link)
    while not stop() and (duration is None or k * LOOP_PERIOD_S < duration):
        due = t0 + (k + 1) * loop_dt
        while True:
            remaining = due - time.monotonic()
            for link, parser in zip(links, parsers):
                data = link.recv(max(0.0, min(remaining, loop_dt)) / len(links))
                if data:
                    for msg in parser.feed(data):
                        last_host = k
                        held.append((k + delay_ticks, msg, link))
            if time.monotonic() >= due:
                break
        while held and held[0][0] <= k:
            _, msg, link = held.popleft()
            for reply in board.receive(msg):
                link.send(reply)
        if host_timeout > 0 and (k - last_host) * LOOP_PERIOD_S > host_timeout:
            board.suspend_all()
        board.tick()
        k += 1
        if k % per_packet == 0:
            frames = board.sensor_frames()
            if frames:
                for link in links:
                    link.send(frames)
            # Behind the wall clock (a busy machine, a high time scale), the next ticks would run
            # back to back before the host could answer this packet, and its command would act
            # ticks late; a real board's loop does not stall, so slip the clock instead: the host
            # gets one loop period from the packet, as on time.
            if wait_for_host > 0 and frames:
                deadline = time.monotonic() + wait_for_host
                answered = False
                while not answered and time.monotonic() < deadline and not stop():
                    for link, parser in zip(links, parsers):
                        for msg in parser.feed(link.recv(0.001 / len(links))):
                            last_host = k
                            held.append((k + delay_ticks, msg, link))
                            answered = True
            behind = time.monotonic() - (t0 + k * loop_dt)
            if behind > 0:
                t0 += behind
    stats: dict[str, Any] = dict(board.stats)
    stats["channels"] = [{"enabled": c.enabled, "mode": c.mode, "pwm": c.pwm} for c in board.channels]
    for i, parser in enumerate(parsers):
        stats[f"link{i}"] = dict(parser.stats)
    return stats
