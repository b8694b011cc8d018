"""The comparison table of several runs (compare, demo): one row per preset, beside the energy
bound (hil/bound.py) and the paper's figures, as JSON rows and as a Markdown table that fits 120
columns."""
from __future__ import annotations

from typing import Any

from .presets import PAPER, PRESETS


def table_rows(results: dict[str, dict[str, Any]], bound: dict[str, Any] | None = None,
               refused: dict[str, str] | None = None) -> list[dict[str, Any]]:
    """Rows in the presets' order; `results` maps a preset name to its run's metrics; `bound`
    (hil/bound.py) adds each run's energy to the finish line as a ratio to it, and its own row;
    `refused` names the presets that could not run here, and why."""
    refused = refused or {}
    bound_j = None if bound is None else bound.get("energy_to_finish_j")
    rows: list[dict[str, Any]] = []
    for name in (n for n in PRESETS if n in results or n in refused):
        preset = PRESETS[name]
        if name in refused:
            rows.append({"label": name, "what": preset.what, "controller": preset.controller,
                         "refused": refused[name]})
            continue
        r, pid = results[name], results.get("pid")
        paper = PAPER.get(preset.paper or "", {})
        rows.append({
            "label": name, "what": preset.what, "controller": preset.controller,
            "crossed": r["crossed"], "crossing_time_s": r["crossing_time_s"],
            "distance_m": r["distance_m"], "energy_j": r["energy_j"],
            "energy_to_finish_j": r["energy_to_finish_j"],
            "energy_to_finish_vs_bound": (r["energy_to_finish_j"] / bound_j
                                          if bound_j and r["energy_to_finish_j"] is not None else None),
            "energy_vs_pid": r["energy_j"] / pid["energy_j"] if pid and pid["energy_j"] else None,
            "avg_power_w": r["avg_power_w"], "peak_power_w": r["peak_power_w"],
            "max_abs_v_a": r["max_abs_v_a"], "speed_rms_error_mps": r["speed_rms_error_mps"],
            "paper_crossed": paper.get("crossed"), "paper_power_w": paper.get("power_w"),
            "paper_energy_j": paper.get("energy_j"),
            "paper_energy_vs_pid": (paper["energy_j"] / PAPER["pid"]["energy_j"]
                                    if paper.get("energy_j") else None),
        })
    if bound is not None:
        rows.append({"label": "bound", "what": _bound_what(bound), "controller": None,
                     "crossed": bound_j is not None, "crossing_time_s": bound.get("crossing_time_s"),
                     "distance_m": None, "energy_j": None, "energy_to_finish_j": bound_j,
                     "energy_to_finish_vs_bound": 1.0 if bound_j else None,
                     "energy_vs_pid": None,
                     "bound": {k: v for k, v in bound.items() if k != "profile"}})
    return rows


def _bound_what(bound: dict[str, Any]) -> str:
    if "error" in bound:
        return f"no bound: {bound['error']}"
    return f"least energy at ±{bound['voltage_limit_v']:g} V by {bound['deadline_s']:g} s"


def _f(x: float | None, fmt: str) -> str:
    return "–" if x is None else format(x, fmt)


def markdown(rows: list[dict[str, Any]], title: str) -> str:
    lines = [f"### {title}", "",
             "Energy of both motors, regeneration counted: to line = from the start to the finish line "
             "(the bound's measure), run = the whole run (the paper's, in which a robot that arrived early "
             "drives on); ×bound = to line over the bound; paper: the paper's figure for that controller.",
             "",
             "| run | what | crossed | time s | J to line | ×bound | J run | ×PID | peak W | paper J | paper ×PID |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["label"] == "bound":
            lines.append(f"| **bound** | {r['what']} | – | {_f(r['crossing_time_s'], '.2f')} "
                         f"| {_f(r['energy_to_finish_j'], '.2f')} | {_f(r['energy_to_finish_vs_bound'], '.3f')} "
                         f"| – | – | – | – | – |")
            continue
        if "refused" in r:
            lines.append(f"| {r['label']} | {r['what']} | refused: {r['refused']} | – | – | – | – | – | – | – | – |")
            continue
        crossed = "yes" if r["crossed"] else f"no ({r['distance_m']:.2f} m)"
        lines.append(
            f"| {r['label']} | {r['what']} | {crossed} | {_f(r['crossing_time_s'], '.2f')} "
            f"| {_f(r['energy_to_finish_j'], '.2f')} | {_f(r['energy_to_finish_vs_bound'], '.3f')} "
            f"| {r['energy_j']:.1f} | {_f(r['energy_vs_pid'], '.2f')} | {r['peak_power_w']:.1f} "
            f"| {_f(r['paper_energy_j'], '.1f')} | {_f(r['paper_energy_vs_pid'], '.2f')} |")
    return "\n".join(lines) + "\n"
