"""The firmware image: what a board is flashed with, as files with hashes, and the loader that
checks them and builds the `FirmwareConfig`.

An image is a folder:

    manifest.json     {"format": IMAGE_FORMAT, "controller": NAME,
                       "files": {PART: {"file": NAME.json, "sha256": HEX}, ...}}
    config.json       scalings, period, limits, controller settings (CONFIG_FORMAT)
    gains.json        the DMC gain table as `x80hil gains` writes it (predictive controllers)
    terrain_map.json  the terrain as the firmware previews it (TERRAIN_MAP_FORMAT; with gains)
    kalman.json       the Kalman constants as `x80hil kalman` writes them (Kalman estimator)
    eco.json          the eco policy table as `x80hil eco-table` writes it (eco)

`image_files(documents)` serialises the documents (floats written with repr: they round-trip
exactly) and the manifest; `load_image(folder)` and `load_image_files(files)` verify every hash,
the formats and that every part was made for the same robot parameters (their params_sha256),
and build the config. The offline runner loads the very bytes the HIL firmware process reads
from disk, so both run the same artefacts. This module reads files: it is the node's, not the
pure core's. It never designs anything (no scipy, no osqp).
"""
from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from hil.errors import InputError

from .config import FirmwareConfig
from .supervisor import SupervisorLimits

IMAGE_FORMAT = "x80hil-firmware-image-1"
CONFIG_FORMAT = "x80hil-firmware-config-1"
TERRAIN_MAP_FORMAT = "x80hil-terrain-map-1"
GAINS_FORMAT, GAINS_VERSION = "x80hil-dmc-gains", 1
ECO_FORMAT, ECO_VERSION = "x80hil-eco-table", 1
KALMAN_FORMAT = "x80hil-kalman-3"       # -3: "model" says voltage or current drive
KALMAN_OLD_FORMATS = ("x80hil-kalman-2",)  # voltage-only, no "model": refused, with a reason
MANIFEST = "manifest.json"
PARTS = ("config", "gains", "terrain_map", "kalman", "eco")
# The scalar FirmwareConfig fields config.json carries (the tables travel in their own files).
CONFIG_FIELDS = tuple(f.name for f in fields(FirmwareConfig)
                      if f.name not in ("gain_table", "terrain_ends_counts", "terrain_torque", "kalman",
                                        "supervisor", "eco_table"))


class ImageError(InputError):
    """A firmware image that cannot be flashed: missing, altered, or made for other parameters."""


@dataclass(frozen=True)
class Image:
    controller: str
    config: FirmwareConfig
    sha256: dict[str, str]          # part -> sha256 of its file
    params_sha256: str              # the robot parameters every part was made for


def document_sha256(doc: Mapping[str, Any]) -> str:
    """Hash of a document's content, its own "sha256" field left out (the gain tables carry it)."""
    canonical = json.dumps({k: v for k, v in doc.items() if k != "sha256"}, sort_keys=True,
                           separators=(",", ":"))
    return hashlib.sha256(canonical.encode()).hexdigest()


def document_bytes(doc: Mapping[str, Any]) -> bytes:
    return (json.dumps(doc, indent=1, sort_keys=True, allow_nan=False) + "\n").encode()


def _check_table(doc: object, fmt: str, version: int, what: str, params_sha256: str,
                 source: str) -> dict[str, Any]:
    """A table's format, version, content hash and parameter set."""
    if not isinstance(doc, dict) or doc.get("format") != fmt:
        raise ImageError(f"{source}: not an x80hil {what}")
    if doc.get("version") != version:
        raise ImageError(f"{source}: {what} version {doc.get('version')!r}, this firmware reads "
                         f"version {version}")
    if doc.get("sha256") != document_sha256(doc):
        raise ImageError(f"{source}: content hash mismatch (the table was altered or truncated)")
    if doc.get("params_sha256") != params_sha256:
        raise ImageError(f"{source}: made for parameters {str(doc.get('params_sha256'))[:12]}..., "
                         f"not for {params_sha256[:12]}...")
    return doc


def check_gain_table(doc: object, params_sha256: str, source: str = "<table>") -> dict[str, Any]:
    """A DMC table is usable only if it is ours, intact, and made for these parameters."""
    doc = _check_table(doc, GAINS_FORMAT, GAINS_VERSION, "DMC gain table", params_sha256, source)
    if doc.get("model") not in ("voltage", "current"):
        raise ImageError(f"{source}: unknown model {doc.get('model')!r}")
    _check_fixed(doc.get("fixed"), source)
    if not isinstance(doc.get("np"), int) or len(doc["fixed"]["prefix"]) != doc["np"] + 1:
        raise ImageError(f"{source}: preview table length does not match Np")
    return doc


GAIN_LIMIT = 1 << 30            # |gain_q| of every array (tools/gains.py: GAIN_BITS)
INT32 = (-(1 << 31), (1 << 31) - 1)


def _check_fixed(fixed: object, source: str) -> None:
    """The integer tables within the ranges the firmware's overflow analysis assumes (the
    table's hash only says it was not altered by accident)."""
    def ints(name: str, values: object, limit: int) -> None:
        flat = values if isinstance(values, list) else [values]
        for v in flat:
            if isinstance(v, list):
                ints(name, v, limit)
            elif isinstance(v, bool) or not isinstance(v, int) or abs(v) > limit:
                raise ImageError(f"{source}: fixed-point {name} value {v!r} is outside +-{limit}")
    if not isinstance(fixed, dict):
        raise ImageError(f"{source}: no fixed-point tables")
    try:
        for name in ("a", "b", "e", "kx", "kw", "prefix", "ilim"):
            ints(name, fixed[name], GAIN_LIMIT)
        for name in ("inv_b", "gear_q", "bias_q"):
            ints(name, fixed[name], INT32[1])
        shifts = fixed["shifts"]
        if not isinstance(shifts, dict):
            raise ImageError(f"{source}: fixed-point shifts missing")
        for name, v in shifts.items():
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v <= 62:
                raise ImageError(f"{source}: shift {name} = {v!r} is outside 0..62")
        if fixed["omega_index"] not in (0, 1) or not 0 < fixed["bias_q"] <= 1 << 16:
            raise ImageError(f"{source}: omega_index or bias filter out of range")
    except KeyError as exc:
        raise ImageError(f"{source}: fixed-point table {exc} missing") from None


# The eco table's limits (tools/eco_table.py makes tables inside them; firmware/eco.py's overflow
# analysis assumes them): nodes, the node spacing's shift, the time format, the gain.
ECO_MAX_NODES = 4096
ECO_MAX_NODE_SHIFT = 24
ECO_T_FRAC = 12
ECO_GAIN_LIMIT = 1 << 24            # Q16 V per period: 256 V per period of lateness


def check_eco_table(doc: object, params_sha256: str, source: str = "<eco table>") -> dict[str, Any]:
    """An eco table is usable only if it is ours, intact, made for these parameters, and its
    integers lie where firmware/eco.py's overflow analysis assumes (the hash only says it was not
    altered by accident; a table altered with its hash recomputed is caught by these ranges)."""
    doc = _check_table(doc, ECO_FORMAT, ECO_VERSION, "eco table", params_sha256, source)
    for key in ("ts", "voltage_limit_v"):
        v = doc.get(key)
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v > 0):
            raise ImageError(f"{source}: {key} = {v!r} is not a positive number")
    f = doc.get("fixed")
    if not isinstance(f, dict):
        raise ImageError(f"{source}: no fixed-point tables")

    def whole(name: str, v: object, lo: int, hi: int) -> int:
        if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
            raise ImageError(f"{source}: fixed-point {name} = {v!r} is outside {lo}..{hi}")
        return v

    try:
        shift = whole("node_shift", f["node_shift"], 0, ECO_MAX_NODE_SHIFT)
        whole("t_frac", f["t_frac"], ECO_T_FRAC, ECO_T_FRAC)
        arrays = {name: f[name] for name in ("volts", "t", "gain")}
        finish = f["finish_counts"]
    except KeyError as exc:
        raise ImageError(f"{source}: fixed-point table {exc} missing") from None
    lengths = {len(a) if isinstance(a, list) else -1 for a in arrays.values()}
    n = lengths.pop()
    if lengths or not 2 <= n <= ECO_MAX_NODES:
        raise ImageError(f"{source}: volts, t and gain must be lists of one length, 2..{ECO_MAX_NODES}")
    vlim = math.floor(doc["voltage_limit_v"] * 65536)
    whole("finish_counts", finish, 1, (n - 1) << shift)
    previous = 0
    for i in range(n):
        whole(f"volts[{i}]", arrays["volts"][i], -vlim, vlim)
        whole(f"gain[{i}]", arrays["gain"][i], 0, ECO_GAIN_LIMIT)
        # arrival times from 0, never decreasing along the path, an int32
        previous = whole(f"t[{i}]", arrays["t"][i], previous, INT32[1])
    return doc


def image_files(controller: str, documents: Mapping[str, Mapping[str, Any]]) -> dict[str, bytes]:
    """The image's files (name -> bytes): one per document part, and the manifest."""
    unknown = set(documents) - set(PARTS)
    if unknown or "config" not in documents:
        raise ImageError(f"image parts must include 'config' and be among {', '.join(PARTS)}, "
                         f"got {', '.join(sorted(documents))}")
    files = {f"{part}.json": document_bytes(doc) for part, doc in documents.items()}
    manifest = {"format": IMAGE_FORMAT, "controller": controller,
                "files": {part: {"file": f"{part}.json",
                                 "sha256": hashlib.sha256(files[f"{part}.json"]).hexdigest()}
                          for part in documents}}
    files[MANIFEST] = document_bytes(manifest)
    return files


def load_image(folder: str | Path) -> Image:
    """Read and check an image folder (ImageError naming the file for anything wrong)."""
    folder = Path(folder)
    if not (folder / MANIFEST).is_file():
        raise ImageError(f"{folder}: not a firmware image (no {MANIFEST})")
    files = {}
    for path in folder.iterdir():
        if path.suffix == ".json" and path.is_file():
            try:
                files[path.name] = path.read_bytes()
            except OSError as exc:
                raise ImageError(f"cannot read {path}: {exc.strerror}") from None
    return load_image_files(files, source=str(folder))


def _parse(data: bytes, source: str) -> Any:
    try:
        return json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ImageError(f"{source}: not valid JSON ({exc})") from None


def load_image_files(files: Mapping[str, bytes], source: str = "<image>") -> Image:
    """Check an image given as its files' bytes and build the config."""
    if MANIFEST not in files:
        raise ImageError(f"{source}: no {MANIFEST}")
    manifest = _parse(files[MANIFEST], f"{source}/{MANIFEST}")
    if not isinstance(manifest, dict) or manifest.get("format") != IMAGE_FORMAT:
        raise ImageError(f"{source}/{MANIFEST}: not an x80hil firmware image manifest ({IMAGE_FORMAT})")
    entries = manifest.get("files")
    controller = manifest.get("controller")
    if not isinstance(entries, dict) or "config" not in entries or not isinstance(controller, str):
        raise ImageError(f"{source}/{MANIFEST}: needs 'controller' and a 'files' entry for 'config'")
    docs: dict[str, Any] = {}
    hashes: dict[str, str] = {}
    for part, entry in entries.items():
        if part not in PARTS or not isinstance(entry, dict):
            raise ImageError(f"{source}/{MANIFEST}: unknown part {part!r}")
        name = entry.get("file")
        if not isinstance(name, str) or name not in files:
            raise ImageError(f"{source}: {part} file {name!r} is missing")
        digest = hashlib.sha256(files[name]).hexdigest()
        if digest != entry.get("sha256"):
            raise ImageError(f"{source}/{name}: sha256 {digest[:12]}... does not match the manifest's "
                             f"{str(entry.get('sha256'))[:12]}... (altered or truncated)")
        docs[part] = _parse(files[name], f"{source}/{name}")
        hashes[part] = digest
    config = config_from_documents(docs, source)
    return Image(controller, config, hashes, str(docs["config"]["params_sha256"]))


def _part(docs: Mapping[str, Any], part: str, fmt: str, what: str, params_sha: str | None,
          source: str) -> dict[str, Any]:
    """An image part that is the document it says it is, made for these parameters."""
    doc = docs[part]
    if not isinstance(doc, dict) or doc.get("format") != fmt:
        raise ImageError(f"{source}/{part}.json: not {what} ({fmt})")
    if params_sha is not None and doc.get("params_sha256") != params_sha:
        raise ImageError(f"{source}/{part}.json: made for other robot parameters")
    return doc


# config.json's fields that are whole numbers; the others are finite numbers (dmc_preview_speed
# may be null: the speed setpoint).
_INT_FIELDS = ("counts_per_rev", "encoder_modulus")


def _check_config(cfg: dict[str, Any], source: str) -> None:
    missing = [k for k in (*CONFIG_FIELDS, "params_sha256") if k not in cfg]
    if missing:
        raise ImageError(f"{source}/config.json: missing {missing[0]!r}")
    for key in CONFIG_FIELDS:
        v = cfg[key]
        if key == "dmc_preview_speed" and v is None:
            continue
        kind = int if key in _INT_FIELDS else (int, float)
        if isinstance(v, bool) or not isinstance(v, kind) or not math.isfinite(v):
            raise ImageError(f"{source}/config.json: {key} = {v!r} is not a "
                             f"{'whole' if key in _INT_FIELDS else 'finite'} number")


def config_from_documents(docs: Mapping[str, Any], source: str = "<image>") -> FirmwareConfig:
    """The FirmwareConfig of an image's documents, each checked against the config's params."""
    cfg = _part(docs, "config", CONFIG_FORMAT, "an x80hil firmware config", None, source)
    _check_config(cfg, source)
    params_sha = cfg["params_sha256"]
    tables: dict[str, Any] = {}
    if "gains" in docs:
        tables["gain_table"] = check_gain_table(docs["gains"], params_sha, f"{source}/gains.json")
        if "terrain_map" not in docs:
            raise ImageError(f"{source}: a gain table needs its terrain_map")
    if "terrain_map" in docs:
        tm = _part(docs, "terrain_map", TERRAIN_MAP_FORMAT, "an x80hil terrain map", params_sha, source)
        tables["terrain_ends_counts"] = tuple(int(e) for e in tm["ends_counts"])
        tables["terrain_torque"] = tuple(float(t) for t in tm["torque_nm"])
    if "eco" in docs:
        tables["eco_table"] = check_eco_table(docs["eco"], params_sha, f"{source}/eco.json")
        for key, field_name in (("ts", "ts"), ("voltage_limit_v", "voltage_limit")):
            if docs["eco"][key] != cfg[field_name]:
                raise ImageError(f"{source}/eco.json: made for {key} {docs['eco'][key]!r}, the config's "
                                 f"{field_name} is {cfg[field_name]!r}")
    if "kalman" in docs:
        tables["kalman"] = _check_kalman(docs, cfg, params_sha, source)
    return FirmwareConfig(**{key: cfg[key] for key in CONFIG_FIELDS},
                          supervisor=_supervisor_limits(cfg.get("supervisor"), source), **tables)


def _check_kalman(docs: Mapping[str, Any], cfg: dict[str, Any], params_sha: str, source: str) -> dict[str, Any]:
    """kalman.json: the current format, made for these parameters, of a model the drive runs
    (the gain table's, when there is one: a DMC's table says whether it commands voltage or
    current) and, for the current model, for the inner loop's voltage limit the config sets."""
    doc = docs["kalman"]
    name = f"{source}/kalman.json"
    if isinstance(doc, dict) and doc.get("format") in KALMAN_OLD_FORMATS:
        raise ImageError(f"{name}: format {doc['format']!r} predates the current-drive model (the "
                         f"firmware reads {KALMAN_FORMAT!r}); make the image again")
    doc = _part(docs, "kalman", KALMAN_FORMAT, "x80hil Kalman constants", params_sha, source)
    model = doc.get("model")
    if model not in ("voltage", "current"):
        raise ImageError(f"{name}: unknown model {model!r} (voltage or current)")
    gains = docs.get("gains")
    if isinstance(gains, dict) and gains.get("model") != model:
        raise ImageError(f"{name}: the {model} model's constants, but the gain table commands "
                         f"the {gains.get('model')}")
    if model == "current" and doc.get("voltage_limit") != cfg["voltage_limit"]:
        raise ImageError(f"{name}: designed for an inner-loop limit of {doc.get('voltage_limit')!r} V, "
                         f"the config's is {cfg['voltage_limit']!r} V")
    return doc


def _supervisor_limits(doc: object, source: str) -> SupervisorLimits | None:
    """config.json's "supervisor" (absent or null: none), every limit a finite number >= 0."""
    if doc is None:
        return None
    names = [f.name for f in fields(SupervisorLimits)]
    if not isinstance(doc, dict) or sorted(doc) != sorted(names):
        raise ImageError(f"{source}/config.json: supervisor must be an object with exactly "
                         f"{', '.join(names)}")
    for key, v in doc.items():
        whole = key in _SUPERVISOR_INT_FIELDS
        kind = int if whole else (int, float)
        if isinstance(v, bool) or not isinstance(v, kind) or not math.isfinite(v) or v < 0 or v > 1e6:
            raise ImageError(f"{source}/config.json: supervisor.{key} = {v!r} is not a "
                             f"{'whole' if whole else 'finite'} number in [0, 1e6]")
    return SupervisorLimits(**doc)


_SUPERVISOR_INT_FIELDS = ("overcurrent_adc", "overcurrent_periods", "stall_periods")
