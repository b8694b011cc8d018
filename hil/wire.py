"""The wire: frames of hil/x80hil.dbc, encoded and decoded only through cantools.

The DBC is package data (`importlib.resources`), loaded once. `encode(name, **signals)` builds a
`can.Message` with cantools' strict checks (every signal given, each within its DBC range);
`decode(msg)` returns (message name, signals) with the same range checks applied to what came in,
and raises `WireError` for an unknown frame, a wrong length or an out-of-range value, so a shell
can count a bad frame instead of acting on it.

Fixed-point setpoints travel as the firmware's Q16.16 integer (the DBC factor is exactly 2**-16),
so `q_to_phys`/`phys_to_q` round-trip bit for bit. Truth signals are IEEE float32, two per frame
(the time as an exact offset from StepIndex*Ts): the feedback and command frames carry the closed
loop exactly, the truth frames carry the record to float32 precision.
"""
from __future__ import annotations

from functools import lru_cache
from importlib import resources

import can
import cantools

DBC_NAME = "x80hil.dbc"

# Enumerations of the DBC's VAL_ tables, as ints for the shells.
CMD_NOP, CMD_START, CMD_STOP = 0, 1, 2
CLOCK_LOCKSTEP, CLOCK_REALTIME = 0, 1
CLOCKS = {"lockstep": CLOCK_LOCKSTEP, "realtime": CLOCK_REALTIME}
PLANT_IDLE, PLANT_RUNNING, PLANT_COASTING, PLANT_DONE, PLANT_FAULT = range(5)
FW_IDLE, FW_RUNNING, FW_FAULT, FW_DONE = range(4)

MOTOR_CMD = ("MotorCmdLeft", "MotorCmdRight")
# Truth groups: message -> ((signal, record field), ...). TimeOffset is t - StepIndex*Ts.
TRUTH_VALUES = {
    "TruthIndex": (("TMech", "t_mech"),),
    "TruthTimeDistance": (("TimeOffset", "t_offset"), ("Distance", "s")),
    "TruthOmegaXi": (("Omega", "omega"), ("Xi", "xi")),
    "TruthVoltage": (("Left", "va_l"), ("Right", "va_r")),
    "TruthCurrent": (("Left", "ia_l"), ("Right", "ia_r")),
}
TRUTH_FIELDS = tuple(key for pairs in TRUTH_VALUES.values() for _, key in pairs)
TRUTH_STEP_LIMIT = 1 << 24          # TruthIndex.StepIndex is 24 bits
Q16 = 1 << 16


class WireError(ValueError):
    """A frame that is not one of ours, or one that fails the DBC's checks."""


def dbc_path():
    """A path-like to the packaged DBC (for cantools' command-line tools and the C generator)."""
    return resources.files("hil").joinpath(DBC_NAME)


@lru_cache(maxsize=1)
def database() -> cantools.database.can.Database:
    text = dbc_path().read_text()
    return cantools.database.load_string(text, database_format="dbc", strict=True)


@lru_cache(maxsize=None)
def message(name: str):
    return database().get_message_by_name(name)


def frame_id(name: str) -> int:
    return message(name).frame_id


@lru_cache(maxsize=None)
def _by_id(arbitration_id: int):
    try:
        return database().get_message_by_frame_id(arbitration_id)
    except KeyError:
        return None


def encode(name: str, timestamp: float = 0.0, **signals) -> can.Message:
    """A frame of message `name` with exactly these signals (cantools strict: each in range)."""
    m = message(name)
    try:
        data = m.encode(signals, strict=True)
    except (cantools.database.EncodeError, KeyError, ValueError, TypeError) as exc:
        raise WireError(f"cannot encode {name}: {exc}") from None
    return can.Message(arbitration_id=m.frame_id, is_extended_id=False, data=data,
                       timestamp=timestamp)


def decode(msg: can.Message) -> tuple[str, dict]:
    """(message name, {signal: value}) of a frame; choices as plain ints. Raises WireError."""
    if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
        raise WireError(f"not an x80hil frame: id 0x{msg.arbitration_id:x} "
                        f"(error/remote/extended)")
    m = _by_id(msg.arbitration_id)
    if m is None:
        raise WireError(f"unknown frame id 0x{msg.arbitration_id:03x}")
    if len(msg.data) != m.length:
        raise WireError(f"{m.name}: {len(msg.data)} data bytes, the DBC says {m.length}")
    try:
        values = m.decode(bytes(msg.data), decode_choices=False, allow_truncated=False,
                          allow_excess=False)
        m.assert_signals_encodable(values, scaling=True)   # the DBC ranges, applied to input
    except (cantools.database.DecodeError, cantools.database.EncodeError, ValueError) as exc:
        raise WireError(f"{m.name}: {exc}") from None
    return m.name, values


def name_of(msg: can.Message) -> str | None:
    return None if msg.is_extended_id else name_of_id(msg.arbitration_id)


def name_of_id(arbitration_id: int) -> str | None:
    """Message name of a standard frame id, None if it is not in the DBC."""
    m = _by_id(arbitration_id)
    return None if m is None else m.name


def q_to_phys(q: int) -> float:
    return q / Q16


def phys_to_q(x: float) -> int:
    q = x * Q16
    if q != int(q):
        raise WireError(f"setpoint {x!r} is not a Q16.16 value")
    return int(q)


def filters(*names: str) -> list[dict]:
    """python-can `can_filters` passing exactly these messages (standard ids)."""
    return [{"can_id": frame_id(n), "can_mask": 0x7FF, "extended": False} for n in names]
