"""Named runs: every row that `compare` and `demo` print is a preset that `sim`, `hil`, `flash`
and `deploy` accept by name (`--preset NAME`; `x80hil presets` lists them), and so are the
tunings for the PMS5005 board's 50 ms period."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

# The paper (section IV): power and energy per controller on the ditch. It does not say whether
# its W figure is the peak or a typical level, nor whether the energy is per motor or both.
PAPER: dict[str, dict[str, Any]] = {
    "open-loop": {"crossed": False, "power_w": None, "energy_j": None},
    "pid": {"crossed": True, "power_w": 7.0, "energy_j": 45.0},
    "dmc-voltage": {"crossed": True, "power_w": 3.0, "energy_j": 16.5},
    "dmc-current": {"crossed": True, "power_w": 2.7, "energy_j": 21.0},
}


@dataclass(frozen=True)
class Preset:
    name: str                  # row name and output sub-folder
    controller: str
    what: str                  # what the row is, for the table
    options: dict[str, Any] = field(default_factory=dict)   # Scenario fields it sets
    paper: str | None = None   # key into PAPER for the paper's figures


# The predictive controllers (issue 3): the paper's settings (Np = Nc = 400, Ts = 0.02 s, weights
# 1 / 0.1 / 0.1, |V_a| <= 4.3 V, speed setpoint as PID's), mpc-qp as the constrained yardstick
# of the voltage law, and one named tuning of each kind that crosses with the least energy found:
# a speed setpoint of 0.85 m/s, just above the 0.84 m/s the robot reaches on the downhill at
# 4.3 V, so the controllers never brake the downhill's momentum away. A search over setpoint and
# weights: energy falls with the setpoint (0.35 m/s 46 J, 0.6 no crossing, 0.7 17 J, 0.8 13 J,
# >= 0.84 12.1 J); lower speed or higher current weights never helped (0.8 m/s: 13.1 J at speed
# weight 0.1, 16.2 J at 0.001), and above 0.84 m/s the law is saturated, so weights do not matter.
MOMENTUM = {"speed_ref": 0.85}
_TABLE = (
    Preset("open-loop", "open-loop", "open loop at 3 V", paper="open-loop"),
    Preset("pid", "pid", "PID 10/0.7/0.01, 0.35 m/s", paper="pid"),
    # Full voltage throughout: the yardstick for the predictive tunings below, which end up there.
    Preset("open-loop-4.3v", "open-loop", "open loop at 4.3 V", {"open_loop_voltage": 4.3}),
    Preset("dmc-voltage", "dmc-voltage", "DMC on V_a, paper settings", paper="dmc-voltage"),
    Preset("dmc-current", "dmc-current", "DMC on I_a, paper settings", paper="dmc-current"),
    Preset("mpc-qp", "mpc-qp", "OSQP MPC, paper settings", paper="dmc-voltage"),
    Preset("dmc-voltage-momentum", "dmc-voltage", "dmc-voltage at 0.85 m/s", dict(MOMENTUM)),
    # the current law bounds I by the voltage it needs at the estimated speed: a slower bias
    # filter (0.05: less encoder noise in that speed) lets it sit at 4.3 V more closely (12.4 J,
    # not 12.7)
    Preset("dmc-current-momentum", "dmc-current", "dmc-current at 0.85 m/s",
           dict(MOMENTUM, controller_options={"bias_filter": 0.05})),
    Preset("mpc-qp-momentum", "mpc-qp", "mpc-qp at 0.85 m/s", dict(MOMENTUM)),
    # The least-energy crossing by the deadline (the run's duration): firmware/eco.py.
    Preset("eco", "eco", "eco: least energy by the deadline, terrain preview"),
)
# For the PMS5005 board's 50 ms sensor period (x80hil deploy). The paper's gains, tuned for 20 ms,
# chatter between the rails at 50 ms (offline at Ts 0.05: 496 J); Kp 3 and no D term are stable
# there. On the count difference, not the Kalman filter: the filtered PID goes unstable when the
# board applies a command 10 ms later than the filter's model says (705 J with no delay in the
# model, 482 J with 10 ms in it and none on the board), while the count-difference PID barely
# moves (40.0 -> 41.8 J): `python bench/board_delay.py`.
_BOARD = (
    Preset("pid-50ms", "pid", "PID 3/0.7/0 on counts, 0.35 m/s, Ts 50 ms",
           {"pid_gains": (3.0, 0.7, 0.0), "estimator": "difference"}),
)
PRESETS: dict[str, Preset] = {p.name: p for p in (*_TABLE, *_BOARD)}
TABLE_ROWS = tuple(p.name for p in _TABLE)     # the rows of compare and demo, in order
