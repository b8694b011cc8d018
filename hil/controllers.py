"""Every controller a run can use, by name, and the process that runs it on the bus.

The firmware's own controllers (firmware/controllers.py) run in the firmware node; host-side
controllers (tools/) are registered here explicitly against the firmware's `Controller`
protocol and run in a host node of their own, so that the firmware process never loads a
solver."""
from __future__ import annotations

import importlib.util
from dataclasses import dataclass

from firmware.config import ControllerFactory
from firmware.controllers import FIRMWARE_CONTROLLERS
from tools.mpc_qp import MpcQp


@dataclass(frozen=True)
class ControllerEntry:
    factory: ControllerFactory
    node_module: str          # `python -m MODULE` runs it in a HIL run
    predictive: bool          # the predictive controllers' voltage limit, and a table
    requires: tuple[str, str] | None = None   # (module, the extra that installs it)
    table: str = "gains"      # a predictive controller's: the DMC gain table and terrain map, or "eco"

    def missing(self) -> str | None:
        """What to install when the controller's optional dependency is absent, else None."""
        if self.requires is None or importlib.util.find_spec(self.requires[0]) is not None:
            return None
        return f"pip install -e '.[{self.requires[1]}]' ({self.requires[0]})"


CONTROLLERS: dict[str, ControllerEntry] = {
    **{name: ControllerEntry(factory, "firmware", name.startswith("dmc-") or name == "eco",
                             table="eco" if name == "eco" else "gains")
       for name, factory in FIRMWARE_CONTROLLERS.items()},
    "mpc-qp": ControllerEntry(MpcQp, "tools.mpc_qp", True, requires=("osqp", "mpc")),
}
