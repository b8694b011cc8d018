"""The wire: frames of hil/bus/x80hil.dbc, encoded and decoded only through cantools.

The DBC is package data (`importlib.resources`), loaded once. `encode(name, **signals)` builds a
`can.Message` with cantools' strict checks (every signal given, each within its DBC range);
`decode(msg)` returns (message name, signals) with the same range checks applied to what came in,
and raises `WireError` for an unknown frame, a wrong length or an out-of-range value, so a shell
can count a bad frame instead of acting on it.

Fixed-point setpoints travel as the firmware's Q16.16 integer (the DBC factor is exactly 2**-16),
so `q_to_phys`/`phys_to_q` round-trip bit for bit. Truth signals are IEEE float32, two per
frame (the time as an exact offset from StepIndex*Ts): the feedback and command frames carry the
closed loop exactly, the truth frames carry the record to float32 precision.

The enumerations (commands, clocks, modes, states) and the error bits are read from the DBC's
value tables and signal names, not retyped. The pure cores cannot import this module, so their
own copies (firmware.config.MODE_*, plant_emulator.driver.*_MODE) are tied to the DBC by a test.
"""
from __future__ import annotations

import math
from functools import cache, lru_cache
from importlib import resources
from importlib.abc import Traversable
from typing import Any

import can
import cantools
from cantools.database.can import Database, Message

from ..errors import InputError

DBC_NAME = "x80hil.dbc"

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


class WireError(InputError):
    """A frame that is not one of ours, or one that fails the DBC's checks."""


def dbc_path() -> Traversable:
    """A path-like to the packaged DBC (for cantools' command-line tools and the C generator)."""
    return resources.files("hil.bus").joinpath(DBC_NAME)


@lru_cache(maxsize=1)
def database() -> Database:
    text = dbc_path().read_text()
    db = cantools.database.load_string(text, database_format="dbc", strict=True)
    assert isinstance(db, Database)
    return db


def choices(message_name: str, signal_name: str) -> dict[str, int]:
    """A signal's value table as {NAME: value}, e.g. choices("HilControl", "Command")["START"]."""
    sig = database().get_message_by_name(message_name).get_signal_by_name(signal_name)
    return {str(name): int(value) for value, name in (sig.choices or {}).items()}


def error_signals(message_name: str) -> tuple[str, ...]:
    """The Err* bits of a status message, in DBC order."""
    return tuple(s.name for s in database().get_message_by_name(message_name).signals
                 if s.name.startswith("Err"))


# The DBC's enumerations, as the shells use them.
CMD = choices("HilControl", "Command")
CMD_NOP, CMD_START, CMD_STOP = CMD["NOP"], CMD["START"], CMD["STOP"]
CLOCKS = {name.lower(): value for name, value in choices("HilControl", "Clock").items()}
CLOCK_LOCKSTEP, CLOCK_REALTIME = CLOCKS["lockstep"], CLOCKS["realtime"]
MODES = choices("MotorCmdLeft", "Mode")
PLANT_STATE = choices("PlantStatus", "State")
PLANT_IDLE, PLANT_RUNNING, PLANT_COASTING, PLANT_DONE, PLANT_FAULT = (
    PLANT_STATE[k] for k in ("IDLE", "RUNNING", "COASTING", "DONE", "FAULT"))
FW_STATE = choices("FirmwareStatus", "State")
FW_IDLE, FW_RUNNING, FW_FAULT, FW_DONE = (FW_STATE[k] for k in ("IDLE", "RUNNING", "FAULT", "DONE"))


@cache
def message(name: str) -> Message:
    return database().get_message_by_name(name)


def frame_id(name: str) -> int:
    return message(name).frame_id


@cache
def _by_id(arbitration_id: int) -> Message | None:
    try:
        return database().get_message_by_frame_id(arbitration_id)
    except KeyError:
        return None


def encode(name: str, timestamp: float = 0.0, **signals: Any) -> can.Message:
    """A frame of message `name` with exactly these signals (cantools strict: each in range)."""
    m = message(name)
    try:
        data = m.encode(signals, strict=True)
    except (cantools.database.EncodeError, KeyError, ValueError, TypeError) as exc:
        raise WireError(f"cannot encode {name}: {exc}") from None
    return can.Message(arbitration_id=m.frame_id, is_extended_id=False, data=data,
                       timestamp=timestamp)


def decode(msg: can.Message) -> tuple[str, dict[str, Any]]:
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
        if not isinstance(values, dict):    # a container frame's list (decode() refuses those)
            raise cantools.database.DecodeError("not a frame of signals")
        m.assert_signals_encodable(values, scaling=True)   # the DBC ranges, applied to input
    except (cantools.database.DecodeError, cantools.database.EncodeError, ValueError) as exc:
        raise WireError(f"{m.name}: {exc}") from None
    for key, v in values.items():
        # A float32 NaN passes every range check (comparisons with NaN are false).
        if isinstance(v, float) and not math.isfinite(v):
            raise WireError(f"{m.name}: {key} is {v}")
    return m.name, dict(values)


def name_of(msg: can.Message) -> str | None:
    return None if msg.is_extended_id else name_of_id(msg.arbitration_id)


def id_key(arbitration_id: int) -> str:
    """How frame counts are keyed: the message name, or the id in hex for a frame not in the DBC."""
    return name_of_id(arbitration_id) or f"0x{arbitration_id:03x}"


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


def filters(*names: str) -> list[dict[str, Any]]:
    """python-can `can_filters` passing exactly these messages (standard ids)."""
    return [{"can_id": frame_id(n), "can_mask": 0x7FF, "extended": False} for n in names]
