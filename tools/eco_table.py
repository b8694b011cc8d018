"""The eco policy table (firmware/eco.py says what the board does with it): the least-energy
crossing of a terrain by a deadline (tools/optimum.py's direct collocation, net energy), resampled
along the path at encoder-count nodes, with the lateness gain from the robot's parameters, written
as a versioned JSON document and a C header, and loaded back with every check.

Per node i at distance s_i = i * 2^node_shift counts (the smallest shift >= MIN_NODE_SHIFT whose
nodes, to one past the finish line, fit ECO_MAX_NODES):
  - t*(s_i): when the optimum reaches s_i (past the finish: on at its final speed);
  - V*(s_i): the optimum's voltage averaged over the period [t*(s_i), t*(s_i) + Ts] (16 samples);
  - K(s_i) = beta max(v*(s_i), GAIN_MIN_SPEED) / b * max(beta/4, 1/t_left) * Ts, V per period of
    lateness, with beta = (Ka^2/Ra + D)/J_eff (the speed's decay rate, 1/s), b = g Ka/(Ra J_eff N/r)
    (the acceleration per volt) and t_left the time from s_i to the optimum's arrival. Away from
    the finish, beta/4 wins: K = beta^2 v/(4 b) Ts, the lateness loop critically damped at the
    optimum's speed there. In the last 4/beta seconds (0.51 s on the X80) 1/t_left wins and the
    gain grows (up to 25 times), so that lateness left near the line is made up in the time
    left rather than on the loop's own time scale. GAIN_MIN_SPEED keeps a gain where the optimum
    starts from rest.

What it aims for: the optimum for the deadline less DEADLINE_MARGIN_S (or less half the slack
full voltage leaves, when that is smaller), so that noise and model error, which the lateness
feedback corrects only where the optimum is below the limit, do not make it late. The same
constant for every terrain; the aim and the optimum's energy for it are in the table.

Fixed point: V* and K in Q16 (V, V per period, K <= ECO_GAIN_LIMIT), t* in Q12 periods (a
deadline of at most 2^19 periods: 10485 s at 20 ms). Each value is the nearest integer of its
float (`float` in the document), V* clamped into +-floor(V_lim * 2^16). Size on the board: three
int32 arrays of the node count, `table_bytes`.
"""
from __future__ import annotations

import argparse
import json
import math
import sys
import time
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from firmware.fixedpoint import floor_q, to_q
from firmware.image import (
    ECO_FORMAT,
    ECO_GAIN_LIMIT,
    ECO_MAX_NODE_SHIFT,
    ECO_MAX_NODES,
    ECO_T_FRAC,
    ECO_VERSION,
    check_eco_table,
    document_bytes,
    document_sha256,
)
from hil.errors import InputError
from hil.files import write_atomic_group
from hil.helpformat import DefaultsHelpFormatter
from plant_emulator.jsonfile import read_json
from plant_emulator.params import ParamsError, RobotParams, load_params, parse_overrides
from plant_emulator.terrain import Terrain, TerrainError, load_terrain
from tools.optimum import (
    DEFAULT_INTERVALS,
    Drive,
    Limits,
    check_deadline,
    check_limits,
    full_voltage_crossing,
    solve_collocation,
)

DEADLINE_MARGIN_S = 0.04
GAIN_MIN_SPEED = 0.05          # m/s
MIN_NODE_SHIFT = 2             # 4 counts, 2.8 mm at the X80's wheel
DEFAULT_DEADLINE = 14.0        # the paper's run
DEFAULT_VOLTAGE_LIMIT = 4.3    # eq 13
DEFAULT_TS = 0.02


class EcoTableError(InputError):
    """Settings, a terrain or a deadline no table can be made for, or a table that cannot be used."""


def lateness_gain(params: RobotParams, v: np.ndarray, to_go: np.ndarray, ts: float) -> np.ndarray:
    """K (V per period of lateness) at the optimum's speeds v with `to_go` s left to its arrival
    (module docstring)."""
    p = params
    beta = (p.motor_constant ** 2 / p.armature_resistance + p.viscous_damping) / p.effective_inertia
    b = (p.armature_gain * p.motor_constant / p.armature_resistance
         / (p.effective_inertia / p.meters_per_motor_radian))
    rate = np.maximum(beta / 4.0, 1.0 / np.maximum(to_go, ts))
    out: np.ndarray = beta * np.maximum(v, GAIN_MIN_SPEED) / b * rate * ts
    return out


def aim(deadline_s: float, full_time_s: float) -> float:
    """The arrival the table aims for: DEADLINE_MARGIN_S early, or half the slack if less."""
    return deadline_s - min(DEADLINE_MARGIN_S, 0.5 * (deadline_s - full_time_s))


def node_shift(finish_counts: int) -> int:
    shift = MIN_NODE_SHIFT
    while (finish_counts >> shift) + 2 > ECO_MAX_NODES:
        shift += 1
    if shift > ECO_MAX_NODE_SHIFT:
        raise EcoTableError(f"a path of {finish_counts} counts is too long for {ECO_MAX_NODES} table nodes")
    return shift


def make_table(params: RobotParams, terrain: Terrain, deadline_s: float, voltage_limit_v: float = DEFAULT_VOLTAGE_LIMIT,
               ts: float = DEFAULT_TS, intervals: int = DEFAULT_INTERVALS) -> dict[str, Any]:
    """The table document (floats written with repr round-trip exactly). InputError for a
    terrain the robot cannot climb at the limit, or a deadline that full voltage misses."""
    if not (isinstance(ts, (int, float)) and math.isfinite(ts) and ts > 0):
        raise EcoTableError(f"Ts must be > 0 s, got {ts!r}")
    check_limits(params, Limits(deadline_s, voltage_limit_v))
    if deadline_s / ts >= 1 << (31 - ECO_T_FRAC):
        raise EcoTableError(f"deadline {deadline_s:g} s is {deadline_s / ts:.0f} periods; the table holds "
                            f"at most {1 << (31 - ECO_T_FRAC)}")
    drive = Drive(params, terrain)
    full = full_voltage_crossing(drive, voltage_limit_v)      # InputError where it stalls
    check_deadline(full, Limits(deadline_s, voltage_limit_v), terrain)
    target = aim(deadline_s, full.time_s)
    c = solve_collocation(drive, Limits(target, voltage_limit_v), "net", intervals, full)
    tr = c.trajectory
    counts_per_m = params.counts_per_meter
    length = terrain.length_m
    finish = int(round(length * counts_per_m))
    shift = node_shift(finish)
    n = (finish >> shift) + 2                      # the last node at or past the finish line
    s_nodes = np.arange(n) * (1 << shift) / counts_per_m
    s_tr = np.maximum.accumulate(tr.s)
    t_nodes = np.interp(s_nodes, s_tr, tr.t)
    v_nodes = np.interp(s_nodes, s_tr, tr.v)
    past = s_nodes > s_tr[-1]
    v_end = max(float(tr.v[-1]), GAIN_MIN_SPEED)
    t_nodes[past] = tr.t[-1] + (s_nodes[past] - s_tr[-1]) / v_end
    sub = (np.arange(16) + 0.5) / 16
    volts = tr.voltage_at((t_nodes[:, None] + ts * sub[None, :]).ravel()).reshape(n, 16).mean(axis=1)
    volts = np.clip(volts, -voltage_limit_v, voltage_limit_v)
    gain = lateness_gain(params, v_nodes, tr.t[-1] - t_nodes, ts)
    vlim_q = floor_q(voltage_limit_v)
    gain_q = [to_q(float(g)) for g in gain]
    fixed = {
        "node_shift": shift, "t_frac": ECO_T_FRAC, "finish_counts": finish,
        "volts": [max(-vlim_q, min(vlim_q, to_q(float(v)))) for v in volts],
        "t": [to_q(float(t) / ts, ECO_T_FRAC) for t in t_nodes],
        "gain": gain_q,
    }
    if max(gain_q) > ECO_GAIN_LIMIT:
        raise EcoTableError(f"lateness gain {max(gain):g} V per period is beyond the table's format")
    doc: dict[str, Any] = {
        "format": ECO_FORMAT, "version": ECO_VERSION,
        "params_sha256": params.sha256, "params_source": params.source,
        "terrain": terrain.to_dict(), "terrain_length_m": length,
        "deadline_s": deadline_s, "aim_s": target, "voltage_limit_v": voltage_limit_v, "ts": ts,
        "source": {"method": "direct collocation (casadi/IPOPT), net energy", "intervals": c.intervals,
                   "ipopt_iterations": c.iterations, "energy_net_j": tr.energy_net_j, "time_s": tr.time_s,
                   "full_voltage_time_s": full.time_s},
        "units": {"s_m": "m", "t_s": "s", "volts": "V", "gain": "V per period of lateness",
                  "fixed.volts": "Q16 V", "fixed.t": f"Q{ECO_T_FRAC} periods", "fixed.gain": "Q16 V per period",
                  "fixed.node_shift": "nodes every 2^node_shift encoder counts"},
        "float": {"s_m": s_nodes.tolist(), "t_s": t_nodes.tolist(), "v_mps": v_nodes.tolist(),
                  "volts": volts.tolist(), "gain": gain.tolist()},
        "fixed": fixed,
        "table_bytes": table_bytes(n),
    }
    doc["sha256"] = document_sha256(doc)
    return check_eco_table(doc, params.sha256)


def table_bytes(nodes: int) -> int:
    """What the table takes in the board's flash: three int32 arrays (V*, t*, K)."""
    return 3 * 4 * nodes


@lru_cache(maxsize=16)
def cached_table(params: RobotParams, terrain: Terrain, deadline_s: float, voltage_limit_v: float,
                 ts: float) -> dict[str, Any]:
    """make_table, once per set of inputs (a run's image is built more than once)."""
    return make_table(params, terrain, deadline_s, voltage_limit_v, ts)


def load_table(path: str | Path, params: RobotParams) -> dict[str, Any]:
    return check_eco_table(read_json(path, "eco table", EcoTableError), params.sha256, str(path))


def _c_array(name: str, values: list[int], per_line: int = 10) -> str:
    lines = [", ".join(str(v) for v in values[i:i + per_line]) for i in range(0, len(values), per_line)]
    return f"static const int32_t {name}[{len(values)}] = {{\n    " + ",\n    ".join(lines) + "\n};\n"


def c_header(doc: dict[str, Any]) -> str:
    f = doc["fixed"]
    n = len(f["volts"])
    return "\n".join([
        f"/* Generated by `x80hil eco-table`: the eco policy for terrain {doc['terrain']['name']!r}, deadline "
        f"{doc['deadline_s']!r} s (aim {doc['aim_s']!r} s),",
        f" * |V_a| <= {doc['voltage_limit_v']!r} V, Ts {doc['ts']!r} s; {n} nodes every 2^ECO_NODE_SHIFT counts, "
        f"{table_bytes(n)} bytes.",
        f" * Parameters sha256 {doc['params_sha256']}; table sha256 {doc['sha256']}.",
        f" * ECO_VOLTS, ECO_GAIN Q16 (V, V per period); ECO_T Q{f['t_frac']} periods. Do not edit. */",
        "#ifndef X80_ECO_H", "#define X80_ECO_H", "", "#include <stdint.h>", "",
        f"#define ECO_NODES {n}", f"#define ECO_NODE_SHIFT {f['node_shift']}", f"#define ECO_T_FRAC {f['t_frac']}",
        f"#define ECO_FINISH_COUNTS {f['finish_counts']}", f"#define ECO_VLIM_Q {floor_q(doc['voltage_limit_v'])}",
        "", _c_array("ECO_VOLTS", f["volts"]), _c_array("ECO_T", f["t"]), _c_array("ECO_GAIN", f["gain"]),
        "#endif /* X80_ECO_H */", ""])


def write_table(doc: dict[str, Any], json_path: Path, header_path: Path) -> None:
    """Both files or neither."""
    write_atomic_group({json_path: document_bytes(doc), header_path: c_header(doc)})


# -- command --------------------------------------------------------------------------------
def add_parsers(sub: Any) -> None:
    p = sub.add_parser("eco-table", help="generate the eco policy table (JSON + C header)",
                       formatter_class=DefaultsHelpFormatter,
                       description="Compute the least-energy crossing of a terrain by a deadline and write it "
                                   "as the eco controller's table: OUT.json and OUT.h (both or neither). "
                                   "A run of --controller eco makes its own from the run's terrain, "
                                   "parameters and deadline.")
    p.add_argument("--terrain", default="ditch", help="a shipped terrain name or a JSON terrain file")
    p.add_argument("--deadline", type=float, default=DEFAULT_DEADLINE, help="arrive at the finish line by, s")
    p.add_argument("--voltage-limit", type=float, default=DEFAULT_VOLTAGE_LIMIT, help="|V_a| at most, V")
    p.add_argument("--ts", type=float, default=DEFAULT_TS, help="control period, s")
    p.add_argument("--params", default=None, help="robot parameter file (none: the built-in X80 set)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one robot parameter (repeatable)")
    p.add_argument("--out", required=True, help="output path without suffix: writes OUT.json and OUT.h")
    p.set_defaults(func=cmd_eco_table)


def cmd_eco_table(args: argparse.Namespace) -> int:
    t0 = time.perf_counter()
    try:
        params = load_params(args.params, parse_overrides(list(args.set)) or None)
        terrain = load_terrain(args.terrain)
    except (ParamsError, TerrainError) as exc:
        raise EcoTableError(str(exc)) from None
    out = Path(args.out)
    if not out.resolve().parent.is_dir():
        raise EcoTableError(f"cannot write {out}.json: folder {out.resolve().parent} does not exist")
    doc = make_table(params, terrain, args.deadline, args.voltage_limit, args.ts)
    jpath, hpath = out.with_name(out.name + ".json"), out.with_name(out.name + ".h")
    write_table(doc, jpath, hpath)
    src = doc["source"]
    print(json.dumps({"terrain": terrain.name, "deadline_s": doc["deadline_s"], "aim_s": doc["aim_s"],
                      "optimum_energy_net_j": round(src["energy_net_j"], 4), "nodes": len(doc["fixed"]["volts"]),
                      "table_bytes": doc["table_bytes"]}))
    print(f"eco-table: {terrain.name}, deadline {args.deadline:g} s -> {jpath}, {hpath} "
          f"({time.perf_counter() - t0:.2f} s)", file=sys.stderr)
    return 0
