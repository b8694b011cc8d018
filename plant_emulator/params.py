"""Robot parameters: one JSON file, every value with its unit and provenance.

`load_params(path)` reads and checks a file; `parse_params(doc)` checks an already-parsed mapping.
Both raise `ParamsError` naming the offending key: a missing, unknown or non-physical value is an
error, never a silent default.
"""
from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, fields
from importlib import resources
from pathlib import Path
from typing import Any

from .jsonfile import read_json

# identified: fitted to logged runs (`x80hil identify`); such an entry also carries its
# uncertainty and the hashes of the logs it came from (extra keys, which the loader ignores).
PROVENANCES = ("sourced", "derived", "assumed", "identified")


class ParamsError(ValueError):
    """A parameter file that cannot be used; the message names the file and the key."""


@dataclass(frozen=True)
class RobotParams:
    wheel_radius: float
    track_width: float
    encoder_counts_per_rev: int
    encoder_modulus: int
    current_adc_counts_per_amp: float
    current_adc_full_scale: int
    current_adc_noise: float
    current_adc_offset: float
    armature_resistance: float
    armature_inductance: float
    motor_constant: float
    rotor_inertia: float
    viscous_damping: float
    gear_ratio: float
    gearbox_efficiency: float
    overrun_efficiency: float
    mass: float
    yaw_inertia: float
    rolling_coefficient: float
    mass_factor: float
    brush_drop_fraction: float
    battery_voltage: float
    gravity: float
    rolling_smoothing_speed: float
    source: str = "<builtin>"

    def values(self) -> dict[str, float]:
        return {f.name: getattr(self, f.name) for f in fields(self) if f.name != "source"}

    @property
    def sha256(self) -> str:
        """Hash of the values alone (not of the file's layout or notes): gain tables and run
        records name the parameter set by it."""
        canonical = json.dumps(self.values(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(canonical.encode()).hexdigest()

    # Quantities derived once, named as in the paper.
    @property
    def reflected_inertia(self) -> float:
        """The inertial term of eq 4 (Theta*m*a of eq 3) seen by one motor, as an inertia:
        Theta*m*r^2 / (2*eta*N^2). N is the gear ratio (motor/wheel), the paper's 1/i_gb."""
        return (self.mass_factor * self.mass * self.wheel_radius**2
                / (2.0 * self.gearbox_efficiency * self.gear_ratio**2))

    @property
    def effective_inertia(self) -> float:
        """J_eff per motor: rotor and wheel assembly plus the chassis reflected through the gearbox,
        as one motor sees it when both wheels accelerate alike (straight motion)."""
        return self.rotor_inertia + self.reflected_inertia

    @property
    def yaw_reflected_inertia(self) -> float:
        """The chassis' yaw inertia seen by one motor when the wheels accelerate oppositely:
        I_z*r^2 / (eta*N^2*b^2), b the track width; the inertial part divided by eta like eq 4's."""
        return (self.yaw_inertia * self.wheel_radius**2
                / (self.gearbox_efficiency * self.gear_ratio**2 * self.track_width**2))

    @property
    def armature_gain(self) -> float:
        """The share of the terminal voltage that reaches the armature: 1 - the brush drop (eq 16)."""
        return 1.0 - self.brush_drop_fraction

    @property
    def counts_per_meter(self) -> float:
        return self.encoder_counts_per_rev / (2.0 * math.pi * self.wheel_radius)

    @property
    def load_torque_scale(self) -> float:
        """G*r_d*i_gb/(2*eta_m) of eq 4: motor-side torque per unit of (f cos a + sin a)."""
        return (self.mass * self.gravity * self.wheel_radius
                / (2.0 * self.gearbox_efficiency * self.gear_ratio))

    def motor_load_torque(self, slope_rad: float, rolling_factor: float = 1.0) -> float:
        """Road load on each motor (N*m), eq 4 without its inertial term: slope plus rolling
        resistance times rolling_factor (tanh(v/v0) in the plant, 1 when moving forward)."""
        rolling, gravity = self.load_torque_terms(slope_rad)
        return self.through_gearbox(rolling * rolling_factor + gravity)

    def load_torque_terms(self, slope_rad: float) -> tuple[float, float]:
        """The rolling (at full speed) and the gravity part of eq 4's road load on a slope, as
        eq 4 writes them (divided by eta)."""
        k = self.load_torque_scale
        return k * self.rolling_coefficient * math.cos(slope_rad), k * math.sin(slope_rad)

    def through_gearbox(self, torque: float) -> float:
        """Eq 4's load as the motor sees it: where the wheel drives the motor (negative torque)
        the gearbox passes overrun_efficiency of the wheel torque instead of 1/gearbox_efficiency."""
        return torque if torque >= 0 else torque * self.gearbox_efficiency * self.overrun_efficiency

    @property
    def meters_per_motor_radian(self) -> float:
        return self.wheel_radius / self.gear_ratio


# Per key: (kind, check, what the check means). Kind int rejects 3.5 where a count is meant.
Check = Callable[[float], bool]
_POSITIVE: tuple[Check, str] = (lambda v: v > 0, "must be > 0")
_NONNEG: tuple[Check, str] = (lambda v: v >= 0, "must be >= 0")
_FRACTION: tuple[Check, str] = (lambda v: 0 < v <= 1, "must be in (0, 1]")
_SMALL_FRACTION: tuple[Check, str] = (lambda v: 0 <= v < 1, "must be in [0, 1)")
_RULES: dict[str, tuple[type, Check, str]] = {
    "wheel_radius": (float, *_POSITIVE),
    "track_width": (float, *_POSITIVE),
    "encoder_counts_per_rev": (int, *_POSITIVE),
    "encoder_modulus": (int, lambda v: v >= 256 and int(v) & (int(v) - 1) == 0, "must be a power of two >= 256"),
    "current_adc_counts_per_amp": (float, *_POSITIVE),
    "current_adc_full_scale": (int, *_POSITIVE),
    "current_adc_noise": (float, *_NONNEG),
    "current_adc_offset": (float, *_NONNEG),
    "armature_resistance": (float, *_POSITIVE),
    "armature_inductance": (float, *_POSITIVE),
    "motor_constant": (float, *_POSITIVE),
    "rotor_inertia": (float, *_POSITIVE),
    "viscous_damping": (float, *_NONNEG),
    "gear_ratio": (float, *_POSITIVE),
    "gearbox_efficiency": (float, *_FRACTION),
    "overrun_efficiency": (float, lambda v: 0 < v <= 2, "must be in (0, 2]"),
    "mass": (float, *_POSITIVE),
    "yaw_inertia": (float, *_POSITIVE),
    "rolling_coefficient": (float, lambda v: 0 <= v < 1, "must be in [0, 1)"),
    "mass_factor": (float, lambda v: v >= 1, "must be >= 1 (rotating masses add inertia)"),
    "brush_drop_fraction": (float, *_SMALL_FRACTION),
    "battery_voltage": (float, *_POSITIVE),
    "gravity": (float, *_POSITIVE),
    "rolling_smoothing_speed": (float, *_POSITIVE),
}


def parse_params(doc: object, source: str = "<memory>") -> RobotParams:
    """A parameter file's document: every key with its value, unit and provenance."""
    if not isinstance(doc, dict):
        raise ParamsError(f"{source}: expected a JSON object of parameters")
    _check_keys({k for k in doc if not k.startswith("_")}, source)
    values = {}
    for key in _RULES:
        entry = doc[key]
        if not isinstance(entry, dict) or "value" not in entry:
            raise ParamsError(f"{source}: parameter {key!r} must be an object with 'value', 'unit' and 'provenance'")
        for field in ("unit", "provenance"):
            if not isinstance(entry.get(field), str):
                raise ParamsError(f"{source}: parameter {key!r} has no {field!r}")
        if entry["provenance"] not in PROVENANCES:
            raise ParamsError(f"{source}: parameter {key!r}: provenance must be one of {', '.join(PROVENANCES)}")
        values[key] = entry["value"]
    return params_from_values(values, source)


def params_from_values(values: dict[str, object], source: str) -> RobotParams:
    """RobotParams from bare values (RobotParams.values() of another set), checked like a file."""
    _check_keys(set(values), source)
    checked: dict[str, Any] = {}
    for key, (kind, check, meaning) in _RULES.items():
        value = values[key]
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ParamsError(f"{source}: parameter {key!r} must be a number, got {value!r}")
        try:
            finite = math.isfinite(value)
            whole = kind is not int or (finite and value == int(value))
        except OverflowError:          # an integer too large for a float
            finite = whole = False
        if not finite:
            raise ParamsError(f"{source}: parameter {key!r} = {value!r} must be finite")
        if not whole:
            raise ParamsError(f"{source}: parameter {key!r} must be a whole number, got {value!r}")
        if not check(value):
            raise ParamsError(f"{source}: parameter {key!r} = {value!r} {meaning}")
        checked[key] = kind(value)
    return RobotParams(**checked, source=source)


def _check_keys(keys: set[str], source: str) -> None:
    unknown = sorted(keys - _RULES.keys())
    if unknown:
        raise ParamsError(f"{source}: unknown parameter {unknown[0]!r}")
    missing = [k for k in _RULES if k not in keys]
    if missing:
        raise ParamsError(f"{source}: missing parameter {missing[0]!r}")


def parameter_table() -> list[tuple[str, float, str, str, str]]:
    """(key, value, unit, provenance, note) of the built-in set: the keys --set accepts."""
    doc = _builtin_document()
    return [(k, doc[k]["value"], doc[k]["unit"], doc[k]["provenance"], doc[k].get("note", ""))
            for k in _RULES]


def _builtin_document() -> dict[str, Any]:
    doc: dict[str, Any] = json.loads(resources.files("plant_emulator").joinpath("data/x80.json").read_text())
    return doc


def parse_overrides(assignments: list[str]) -> dict[str, float]:
    """'key=value' strings (as given to --set) to a mapping; the values are checked on loading."""
    out = {}
    for a in assignments:
        key, sep, value = a.partition("=")
        if not sep or not key:
            raise ParamsError(f"--set {a!r}: expected KEY=VALUE")
        try:
            out[key.strip()] = float(value)
        except ValueError:
            raise ParamsError(f"--set {a!r}: {value!r} is not a number") from None
    return out


def params_document(path: str | Path | None = None,
                    overrides: dict[str, float] | None = None) -> tuple[Any, str]:
    """(document, source name) of a parameter file (None: the built-in X80 set) with `overrides`
    applied, unchecked: `load_params` checks it; a tool that writes a derived file (x80hil
    identify) starts from it, so every unit, note and provenance it does not change stays."""
    if path is None:
        source = "x80.json (built in)"
        doc = _builtin_document()
    else:
        source = str(path)
        doc = read_json(path, "parameter file", ParamsError)
    for key, value in (overrides or {}).items():
        if key not in _RULES:
            raise ParamsError(f"--set: unknown parameter {key!r}")
        if isinstance(doc, dict) and isinstance(doc.get(key), dict):
            doc[key] = {**doc[key], "value": value, "provenance": "assumed", "note": "set on the command line"}
    if overrides:
        source += " with " + ", ".join(f"{k}={v:g}" for k, v in overrides.items())
    return doc, source


def load_params(path: str | Path | None = None, overrides: dict[str, float] | None = None) -> RobotParams:
    """Load a parameter file (None: the built-in X80 set), then replace the values named in
    `overrides`; the result is checked as a whole, like a file."""
    doc, source = params_document(path, overrides)
    return parse_params(doc, source=source)
