"""eco on a robot unlike the one its table was made for: the table (and its lateness gain) from
the built-in parameters, the plant with one parameter changed. Prints each run's crossing time
and energy to the line; the deadline is 14 s, the run 15 s.

    python bench/eco_mismatch.py
"""
from __future__ import annotations

from firmware.eco import Eco
from hil.flash import firmware_config
from hil.offline import run_offline
from hil.scenario import make_scenario

CASES = (("none", {}), ("mass +5 %", {"mass": 3.5 * 1.05}), ("mass -5 %", {"mass": 3.5 * 0.95}),
         ("armature_resistance +5 %", {"armature_resistance": 4.4 * 1.05}),
         ("motor_constant -3 %", {"motor_constant": 0.02 * 0.97}),
         ("rolling_coefficient +10 %", {"rolling_coefficient": 0.05 * 1.10}),
         ("rolling_coefficient -10 %", {"rolling_coefficient": 0.05 * 0.90}))


def main() -> int:
    nominal = firmware_config(make_scenario("eco", duration=15.0, deadline=14.0))  # the built-in robot's table
    for label, overrides in CASES:
        sc = make_scenario("eco", duration=15.0, deadline=14.0, overrides=overrides or None)
        m = run_offline(sc, wrap_controller=lambda _own: Eco(nominal)).metrics()
        when = f"crosses at {m['crossing_time_s']:.2f} s" if m["crossed"] else f"not across ({m['distance_m']:.2f} m)"
        energy = "" if m["energy_to_finish_j"] is None else f", {m['energy_to_finish_j']:.2f} J to the line"
        print(f"{label:26s} {when}{energy}")
    return 0

if __name__ == "__main__":
    raise SystemExit(main())
