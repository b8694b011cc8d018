"""The firmware core on the host, driving a PMS5005 board over its own protocol: `x80hil deploy`.

The board (Dr Robot's firmware, or plant_emulator/board.py) streams sensor packets every 50 ms;
on each motor packet this shell steps the firmware core (built for that period) on the board's
encoder positions and current ADs, converts the voltages to PWM with the motor battery voltage
the board reports, and sends one all-channel PWM command. It is a thin shell: the control law is
`FirmwareCore`'s, the bytes are hil/pms5005/codec.py's.

Start-up: ACK (Dr Robot's driver opens a link this way), control mode PWM and enable on both
wheel channels. Shutdown (normal end, Ctrl-C, any exception, link loss): neutral PWM and suspend
on both channels. Link loss: LINK_LOSS_PERIODS sensor periods without a motor packet.

Everything is logged: every chunk of bytes either way with its time (`RawLog`), and one
`StepLog` row per control step, from which the runner builds the run record and `replay`
re-runs the core.

Experiments: `identification_schedule` is the open-loop excitation of `x80hil deploy
--experiment identify` (pure: period index to voltage), and `ScheduleController` plays it as the
core's controller, so that it runs through the same loop, limits, log and shutdown as any
controller (and the core's estimator sees the voltage it applies).
"""
from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

from hil.errors import RunFailed
from hil.pms5005 import codec
from hil.pms5005.link import Link

from .config import MODE_VOLTAGE
from .core import FirmwareCore
from .encoder import counter_delta
from .fixedpoint import from_q, to_q

LINK_LOSS_PERIODS = 10          # 0.5 s at 20 Hz: the driver's own 2 s is too long for a robot


EXPERIMENTS = ("identify",)
IDENTIFY_MIN_DURATION_S = 6.5          # the rest and one direction's phases
IDENTIFY_DEFAULT_VOLTAGE = 6.0         # V: about 0.45 m/s with the assumed X80 set
# One direction of the identification cycle, in seconds at a fraction of the amplitude: a low
# and a high step (two steady speeds separate viscous damping from rolling resistance, the
# rises give the inertia), 0 V (the H-bridge shorts the motor: braking by the back-emf and the
# road load, to a near standstill in about 0.3 s), a PRBS between 30 % and 100 % (bits of
# IDENTIFY_BIT_S, around the mechanical time constant of about 0.13 s: the dynamics at many
# frequencies, never through standstill), and 0 V again. The next direction mirrors it, so the
# robot ends near where it started (about 1.5 m out at 6 V with the assumed X80 set). The 0 V
# phases are short: standing still tells nothing and costs the fit its finest plant steps.
IDENTIFY_STEPS = ((0.4, 1.5), (1.0, 1.5), (0.0, 0.4))
IDENTIFY_PRBS = (16, 0.3, 1.0)          # bits, low and high level
IDENTIFY_BIT_S = 0.15
IDENTIFY_COAST_S = 0.4
IDENTIFY_REST_S = 0.5                   # at rest first: the current AD's zero, the start at rest


def identification_schedule(ts: float, duration: float, amplitude: float, seed: int = 0) -> list[float]:
    """The armature voltage per period, the same for both wheels (the robot drives straight), for
    `duration` seconds at period `ts`: at rest, then the cycle of IDENTIFY_STEPS, PRBS and coast
    forwards and backwards, repeated (each repetition with the next PRBS bits), and at rest for
    the last IDENTIFY_REST_S. |V| <= amplitude throughout. The PRBS is a 7-bit maximal-length
    LFSR (x^7 + x^6 + 1) started from state seed % 127 + 1: deterministic, no random source."""
    n = round(duration / ts)
    rest = [0.0] * round(IDENTIFY_REST_S / ts)
    out = list(rest)
    state = seed % 127 + 1
    bits, low, high = IDENTIFY_PRBS
    bit_len = max(1, round(IDENTIFY_BIT_S / ts))
    direction = 1.0
    while len(out) < n:
        for fraction, seconds in IDENTIFY_STEPS:
            out += [direction * fraction * amplitude] * round(seconds / ts)
        for _ in range(bits):
            bit = ((state >> 6) ^ (state >> 5)) & 1
            state = ((state << 1) | bit) & 0x7F
            out += [direction * (high if bit else low) * amplitude] * bit_len
        out += [0.0] * round(IDENTIFY_COAST_S / ts)
        direction = -direction
    out = out[:n]
    out[max(0, n - len(rest)):] = rest[:n]
    return out


class ScheduleController:
    """A firmware `Controller` that plays a voltage schedule, one entry per period (both motors
    alike), then 0 V. The core calls it for motor 0 then motor 1 each step."""
    mode = MODE_VOLTAGE

    def __init__(self, volts: Sequence[float]):
        self.schedule_q = [to_q(v) for v in volts]
        self.k = 0

    def update(self, motor: int, speed_q: int, current_q: int, distance_counts: int, periods: int = 1) -> int:
        i = self.k + periods - 1                  # this step's period: lost ones are skipped, not delayed
        u = self.schedule_q[i] if i < len(self.schedule_q) else 0
        if motor == 1:
            self.k = i + 1
        return u


@dataclass(frozen=True)
class Wiring:
    """Which board channel drives which wheel, and the sign that turns it forward."""
    left_channel: int = 0
    right_channel: int = 1
    left_sign: int = 1
    right_sign: int = -1

    @property
    def channels(self) -> tuple[int, int]:
        return self.left_channel, self.right_channel

    @property
    def signs(self) -> tuple[int, int]:
        return self.left_sign, self.right_sign


@dataclass(frozen=True)
class Limits:
    """What the user allows: |V| per wheel, the voltage slew, and a wheel speed above which the
    wheel's drive is cut to 0 V for that step."""
    voltage: float
    ramp_v_per_s: float | None = None
    max_speed_mps: float | None = None


@dataclass
class StepLog:
    t: float                          # host time of the motor packet, s since start
    counts: tuple[int, int]           # wheel-forward counter values, as fed to the core
    adc: tuple[int, int]
    battery_v: float
    periods: int
    command_q: tuple[int, int]        # the core's setpoints, Q16 V
    volts: tuple[float, float]        # after the limits
    pwm: tuple[int, int]              # as sent, per wheel channel
    speed_q: tuple[int, int]
    current_q: tuple[int, int]
    travel_counts: tuple[int, int]    # wheel-forward counts since the first packet


@dataclass
class RawLog:
    start: float = field(default_factory=time.monotonic)
    chunks: list[tuple[float, str, bytes]] = field(default_factory=list)

    def add(self, direction: str, data: bytes) -> None:
        self.chunks.append((time.monotonic() - self.start, direction, data))

    def lines(self) -> list[str]:
        return [f"{t:.6f} {d} {data.hex()}" for t, d, data in self.chunks]


def startup_frames(wiring: Wiring) -> list[bytes]:
    frames = [codec.encode(codec.System(codec.SYSTEM_ACK))]
    for ch in wiring.channels:
        frames.append(codec.encode(codec.ControlMode(channel=ch, mode=0)))
    for ch in wiring.channels:
        frames.append(codec.encode(codec.MotorEnable(channel=ch, enable=True)))
    return frames


def shutdown_frames(wiring: Wiring) -> list[bytes]:
    values: list[int | None] = [None] * 6
    for ch in wiring.channels:
        values[ch] = codec.PWM_NEUTRAL
    frames = [codec.encode(codec.AllMotorCommand(did=codec.MOTOR_PWM_CTRL_ALL, values=tuple(values)))]
    for ch in wiring.channels:
        frames.append(codec.encode(codec.MotorEnable(channel=ch, enable=False)))
    return frames


def pwm_command(wiring: Wiring, pwm: tuple[int, int]) -> bytes:
    values: list[int | None] = [None] * 6
    for ch, value in zip(wiring.channels, pwm):
        values[ch] = value
    return codec.encode(codec.AllMotorCommand(did=codec.MOTOR_PWM_CTRL_ALL, values=tuple(values)))


class Pms5005Host:
    """The core, the wiring, the limits and the bookkeeping of one deployment. `on_motor_packet`
    is the whole control step (no I/O: it returns the frame to send), so that `replay` runs the
    very same code on a logged stream."""

    def __init__(self, core: FirmwareCore, wiring: Wiring, limits: Limits):
        cfg = core.config
        self.core, self.wiring, self.limits = core, wiring, limits
        self.ts = cfg.ts
        self.modulus = cfg.encoder_modulus
        self.battery_v: float | None = None
        self.last_t: float | None = None
        self.volts = (0.0, 0.0)
        self.steps: list[StepLog] = []
        self.totals = [0, 0]              # wheel-forward counts since the first packet
        self._last_counts: tuple[int, int] | None = None
        self.meters_per_count = 1.0 / cfg.counts_per_meter
        self.wheel_radius = cfg.wheel_radius

    def on_standard_packet(self, msg: codec.StandardSensorData) -> None:
        self.battery_v = codec.motor_battery_volts(msg.motor_battery_ad)

    def wheel_counts(self, msg: codec.MotorSensorData) -> tuple[int, int]:
        """The encoder positions as wheel-forward counts (a mirrored motor counts backwards).
        The board's encoder index is the channel (encoders exist on channels 0 and 1)."""
        out = []
        for ch, sign in zip(self.wiring.channels, self.wiring.signs):
            pos = msg.encoder_pos[ch]
            out.append(pos if sign > 0 else (-pos) % self.modulus)
        return out[0], out[1]

    def on_motor_packet(self, msg: codec.MotorSensorData, t: float) -> bytes | None:
        """One control step on a motor packet received at host time t; the command frame to send
        (None until the board has reported its battery voltage)."""
        if self.battery_v is None or self.battery_v <= 0:
            return None
        counts = self.wheel_counts(msg)
        adc = (msg.current_ad[self.wiring.left_channel], msg.current_ad[self.wiring.right_channel])
        # Periods since the last packet, from the host's clock: a packet counts as lost only
        # when the gap reaches 1.75 periods, so that one arriving late (USB, WiFi jitter) and
        # the next early still count one each; round() would call a 26 ms lateness a loss.
        periods = 1 if self.last_t is None else max(1, int((t - self.last_t) / self.ts + 0.25))
        self.last_t = t
        if self._last_counts is not None:
            for m in (0, 1):
                self.totals[m] += counter_delta(counts[m], self._last_counts[m], self.modulus)
        self._last_counts = counts
        cmd = self.core.step(counts, adc, periods)
        volts = self._limit(cmd)
        pwm = tuple(min(max(codec.PWM_NEUTRAL + round(sign * v / self.battery_v * codec.PWM_NEUTRAL), 0),
                        codec.PWM_MAX) for v, sign in zip(volts, self.wiring.signs))
        self.steps.append(StepLog(t, counts, adc, self.battery_v, periods, cmd, volts,
                                  (pwm[0], pwm[1]), (self.core.speed_q[0], self.core.speed_q[1]),
                                  (self.core.current_q[0], self.core.current_q[1]),
                                  (self.totals[0], self.totals[1])))
        return pwm_command(self.wiring, (pwm[0], pwm[1]))

    def _limit(self, cmd: tuple[int, int]) -> tuple[float, float]:
        lim = self.limits
        out = []
        for m in (0, 1):
            v = min(max(from_q(cmd[m]), -lim.voltage), lim.voltage)
            if lim.ramp_v_per_s is not None:
                step = lim.ramp_v_per_s * self.ts
                v = min(max(v, self.volts[m] - step), self.volts[m] + step)
            speed = abs(from_q(self.core.speed_q[m]) * self.wheel_radius)
            if lim.max_speed_mps is not None and speed > lim.max_speed_mps:
                v = 0.0
            out.append(v)
        self.volts = (out[0], out[1])
        return self.volts

    @property
    def distance_m(self) -> float:
        return (self.totals[0] + self.totals[1]) / 2 * self.meters_per_count


def deploy(host: Pms5005Host, link: Link, duration: float, log: RawLog, stats: dict[str, float | int],
           stop: Callable[[], bool] = lambda: False,
           progress: Callable[[int, int], None] | None = None) -> None:
    """Start the board, run the loop for `duration` seconds of board stream (duration / Ts motor
    packets), and always shut it down. RunFailed on link loss (after the shutdown). `stats`
    gets the parser's counts and the shutdown's timing, also when the run fails."""
    parser = codec.StreamParser(expect_rid=codec.PC_ID)

    def send(data: bytes) -> None:
        log.add("tx", data)
        link.send(data)

    n_steps = round(duration / host.ts)
    loss_s = LINK_LOSS_PERIODS * host.ts
    try:
        for frame in startup_frames(host.wiring):
            send(frame)
        last_packet = last_step = time.monotonic()
        while len(host.steps) < n_steps and not stop():
            try:
                data = link.recv(0.005)
            except OSError as exc:              # an unplugged adapter: pyserial's SerialException
                raise RunFailed(f"link lost: {exc}; motors suspended") from None
            now = time.monotonic()
            if data:
                log.add("rx", data)
                for msg in parser.feed(data):
                    if isinstance(msg, codec.StandardSensorData):
                        host.on_standard_packet(msg)
                    elif isinstance(msg, codec.MotorSensorData):
                        last_packet = now
                        command = host.on_motor_packet(msg, now - log.start)
                        if command is not None:
                            last_step = now
                            send(command)
                            if progress is not None:
                                progress(len(host.steps), n_steps)
                    elif isinstance(msg, codec.System) and msg.code in (codec.SYSTEM_ACK, codec.SYSTEM_URGENT,
                                                                         codec.SYSTEM_SKIP):
                        send(codec.encode(codec.System(codec.SYSTEM_ACK)))   # as Dr Robot's driver
            if now - last_packet > loss_s:
                stats["link_loss_after_s"] = now - last_packet
                raise RunFailed(f"link lost: no motor sensor packet for {loss_s:.2f} s "
                                f"({LINK_LOSS_PERIODS} periods); motors suspended")
            if now - last_step > loss_s:            # packets, but never a step: no battery voltage
                raise RunFailed(f"the board reported no motor battery voltage (no standard sensor "
                                f"packet) for {loss_s:.2f} s; motors suspended")
    finally:
        t_stop = time.monotonic()
        for frame in shutdown_frames(host.wiring):
            try:
                send(frame)
            except OSError:
                pass
        stats["shutdown_s"] = time.monotonic() - t_stop
        stats.update({f"parser_{k}": v for k, v in parser.stats.items()})
