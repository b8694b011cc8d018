"""Every controller on the same scenario, side by side with the paper's figures."""
from __future__ import annotations

from dataclasses import dataclass, field

# The paper (section IV): power and energy per controller on the ditch. It does not say whether
# its W figure is the peak or a typical level, nor whether the energy is per motor or both.
PAPER = {
    "open-loop": {"crossed": False, "power_w": None, "energy_j": None},
    "pid": {"crossed": True, "power_w": 7.0, "energy_j": 45.0},
    "dmc-voltage": {"crossed": True, "power_w": 3.0, "energy_j": 16.5},
    "dmc-current": {"crossed": True, "power_w": 2.7, "energy_j": 21.0},
}


@dataclass(frozen=True)
class CompareEntry:
    label: str                 # row name and output sub-folder
    controller: str            # firmware controller
    options: dict = field(default_factory=dict)   # Scenario overrides
    paper: str | None = None   # key into PAPER for the paper's figures


ENTRIES = [
    CompareEntry("open-loop", "open-loop", paper="open-loop"),
    CompareEntry("pid", "pid", paper="pid"),
    # Full voltage throughout: the yardstick for the predictive tunings below, which end up there.
    CompareEntry("open-loop-4.3v", "open-loop", {"open_loop_voltage": 4.3}),
]

# The predictive controllers (issue 3): the paper's settings (Np = Nc = 400, Ts = 0.02 s, weights
# 1 / 0.1 / 0.1, |V_a| <= 4.3 V, speed setpoint as PID's), mpc-qp as the constrained yardstick
# of the voltage law, and one named tuning of each kind that crosses with the least energy found:
# a speed setpoint of 0.85 m/s, just above the 0.84 m/s the robot reaches on the downhill at
# 4.3 V, so the controllers never brake the downhill's momentum away. A search over setpoint and
# weights: energy falls with the setpoint (0.35 m/s 46 J, 0.6 no crossing, 0.7 17 J, 0.8 13 J,
# >= 0.84 12.1 J); lower speed or higher current weights never helped (0.8 m/s: 13.1 J at speed
# weight 0.1, 16.2 J at 0.001), and above 0.84 m/s the law is saturated, so weights do not matter.
MOMENTUM = {"speed_ref": 0.85}
ENTRIES += [
    CompareEntry("dmc-voltage", "dmc-voltage", paper="dmc-voltage"),
    CompareEntry("dmc-current", "dmc-current", paper="dmc-current"),
    CompareEntry("mpc-qp", "mpc-qp", paper="dmc-voltage"),
    CompareEntry("dmc-voltage-momentum", "dmc-voltage", dict(MOMENTUM)),
    # the current law bounds I by the voltage it needs at the estimated speed: a slower bias
    # filter (less encoder noise in that speed) lets it sit at 4.3 V more closely (12.4 J, not 12.7)
    CompareEntry("dmc-current-momentum", "dmc-current", dict(MOMENTUM, controller_options={"bias_filter": 0.05})),
    CompareEntry("mpc-qp-momentum", "mpc-qp", dict(MOMENTUM)),
]


def table_rows(results: dict[str, dict], entries) -> list[dict]:
    pid = results.get("pid")
    rows = []
    for e in entries:
        r = results[e.label]
        paper = PAPER.get(e.paper or "", {})
        rows.append({
            "label": e.label, "controller": e.controller, "crossed": r["crossed"],
            "crossing_time_s": r["crossing_time_s"], "energy_j": r["energy_j"],
            "energy_vs_pid": r["energy_j"] / pid["energy_j"] if pid and pid["energy_j"] else None,
            "avg_power_w": r["avg_power_w"], "peak_power_w": r["peak_power_w"],
            "max_abs_v_a": r["max_abs_v_a"], "speed_rms_error_mps": r["speed_rms_error_mps"],
            "paper_crossed": paper.get("crossed"), "paper_power_w": paper.get("power_w"),
            "paper_energy_j": paper.get("energy_j"),
            "paper_energy_vs_pid": (paper["energy_j"] / PAPER["pid"]["energy_j"]
                                    if paper.get("energy_j") else None),
        })
    return rows


def _f(x, fmt):
    return "–" if x is None else format(x, fmt)


def markdown(rows: list[dict], title: str) -> str:
    head = ("| run | crossed | time s | energy J | ×PID | avg W | peak W | max abs V_a | v RMS err m/s "
            "| paper crossed | paper W | paper J | paper ×PID |")
    lines = [f"### {title}", "", head, "|" + "---|" * 13]
    for r in rows:
        lines.append(
            f"| {r['label']} | {'yes' if r['crossed'] else 'no'} | {_f(r['crossing_time_s'], '.2f')} "
            f"| {r['energy_j']:.1f} | {_f(r['energy_vs_pid'], '.2f')} | {r['avg_power_w']:.2f} "
            f"| {r['peak_power_w']:.1f} | {r['max_abs_v_a']:.2f} | {r['speed_rms_error_mps']:.3f} "
            f"| {_f(r['paper_crossed'] and 'yes' or (r['paper_crossed'] is False and 'no' or None), 's')} "
            f"| {_f(r['paper_power_w'], '.1f')} | {_f(r['paper_energy_j'], '.1f')} "
            f"| {_f(r['paper_energy_vs_pid'], '.2f')} |")
    return "\n".join(lines) + "\n"
