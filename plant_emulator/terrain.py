"""Terrain along the robot's straight path: a list of segments (length along the ground, slope).
`load_terrain` takes a name (the paper's ditch, or a terrain file shipped in data/terrains/) or a
JSON file's path.

Distance s is measured along the ground from the start of the first segment. Before the start the
first slope continues, past the end the last one does, so a robot that rolls back or drives on
still has ground under it.
"""
from __future__ import annotations

import bisect
import json
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

from .jsonfile import read_json

# A path longer than this is a typo: 1000 km (the encoder's 32-bit distance covers 1.5e6 m).
MAX_LENGTH_M = 1.0e6


class TerrainError(ValueError):
    """A terrain description that cannot be used; the message names what is wrong."""


@dataclass(frozen=True)
class Terrain:
    name: str
    lengths_m: tuple[float, ...]
    slopes_deg: tuple[float, ...]

    def __post_init__(self) -> None:
        # Derived attributes, set below with object.__setattr__ (not dataclass fields).
        self._starts: tuple[float, ...]
        self._heights: tuple[float, ...]
        self._slopes_rad: tuple[float, ...]
        if not self.lengths_m:
            raise TerrainError(f"terrain {self.name!r}: no segments")
        if len(self.lengths_m) != len(self.slopes_deg):
            raise TerrainError(f"terrain {self.name!r}: lengths and slopes differ in number")
        for i, (length, slope) in enumerate(zip(self.lengths_m, self.slopes_deg)):
            if not (math.isfinite(length) and length > 0):
                raise TerrainError(f"terrain {self.name!r}: segment {i} length {length!r} must be > 0 m")
            if not (math.isfinite(slope) and abs(slope) < 90):
                raise TerrainError(f"terrain {self.name!r}: segment {i} slope {slope!r} must be within (-90, 90) deg")
        starts = [0.0]
        for length in self.lengths_m:
            starts.append(starts[-1] + length)
        if not starts[-1] <= MAX_LENGTH_M:
            raise TerrainError(f"terrain {self.name!r}: {starts[-1]:g} m in all; at most {MAX_LENGTH_M:g} m")
        heights = [0.0]
        for length, slope in zip(self.lengths_m, self.slopes_deg):
            heights.append(heights[-1] + length * math.sin(math.radians(slope)))
        object.__setattr__(self, "_starts", tuple(starts))
        object.__setattr__(self, "_heights", tuple(heights))
        object.__setattr__(self, "_slopes_rad", tuple(math.radians(a) for a in self.slopes_deg))

    @property
    def length_m(self) -> float:
        return self._starts[-1]

    @property
    def boundaries_m(self) -> tuple[float, ...]:
        """Distances where the slope changes (the inner segment boundaries)."""
        return self._starts[1:-1]

    def segment_index(self, s: float) -> int:
        return min(max(bisect.bisect_right(self._starts, s) - 1, 0), len(self.lengths_m) - 1)

    def slope_deg(self, s: float) -> float:
        return self.slopes_deg[self.segment_index(s)]

    def height_m(self, s: float) -> float:
        i = self.segment_index(s)
        return self._heights[i] + (s - self._starts[i]) * math.sin(self._slopes_rad[i])

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name,
                "segments": [{"length_m": length, "slope_deg": a}
                             for length, a in zip(self.lengths_m, self.slopes_deg)]}


# The paper's ditch (section III): 1.2 m level, 1.5 m downhill at -47 deg, 1.1 m uphill at +13 deg,
# 0.5 m level.
DITCH = Terrain("ditch", (1.2, 1.5, 1.1, 0.5), (0.0, -47.0, 13.0, 0.0))
BUILTIN = {"ditch": DITCH}
# More terrains by name: the terrain files shipped in plant_emulator/data/terrains/NAME.json.
_SHIPPED = resources.files("plant_emulator").joinpath("data/terrains")


def shipped_names() -> tuple[str, ...]:
    """The names --terrain accepts: the ditch, then the shipped terrain files."""
    files = sorted(f.name[:-5] for f in _SHIPPED.iterdir() if f.name.endswith(".json")) if _SHIPPED.is_dir() else []
    return (*BUILTIN, *files)


def parse_terrain(doc: object, source: str = "<memory>") -> Terrain:
    if not isinstance(doc, dict) or not isinstance(doc.get("segments"), list):
        raise TerrainError(f"{source}: expected an object with a 'segments' list")
    if not doc["segments"]:
        raise TerrainError(f"{source}: 'segments' is empty")
    lengths, slopes = [], []
    for i, seg in enumerate(doc["segments"]):
        if not isinstance(seg, dict) or set(seg) != {"length_m", "slope_deg"}:
            raise TerrainError(f"{source}: segment {i} must be an object with exactly 'length_m' and 'slope_deg'")
        for key in ("length_m", "slope_deg"):
            if isinstance(seg[key], bool) or not isinstance(seg[key], (int, float)):
                raise TerrainError(f"{source}: segment {i} {key} must be a number, got {seg[key]!r}")
        try:
            lengths.append(float(seg["length_m"]))
            slopes.append(float(seg["slope_deg"]))
        except OverflowError:
            raise TerrainError(f"{source}: segment {i}: a number too large for a float") from None
    name = doc.get("name", Path(source).stem)
    try:
        return Terrain(str(name), tuple(lengths), tuple(slopes))
    except TerrainError as exc:
        raise TerrainError(f"{source}: {exc}") from None


def load_terrain(spec: str) -> Terrain:
    """A built-in terrain by name ('ditch', or a shipped file's name) or a JSON terrain file by path."""
    if spec in BUILTIN:
        return BUILTIN[spec]
    if spec in shipped_names():
        shipped = _SHIPPED.joinpath(f"{spec}.json")
        return parse_terrain(json.loads(shipped.read_text()), source=f"{spec} (built in)")
    path = Path(spec)
    if not path.exists():
        raise TerrainError(f"unknown terrain {spec!r}: not a built-in ({', '.join(shipped_names())}) and no such file")
    return parse_terrain(read_json(path, "terrain file", TerrainError), source=str(path))
