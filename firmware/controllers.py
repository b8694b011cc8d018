"""The firmware's controllers by name: open loop and PID here, the DMC laws in firmware/dmc.py,
the eco policy in firmware/eco.py.
Host-side controllers (tools/mpc_qp.py) are not firmware; the runner's registry
(hil/controllers.py) adds them explicitly."""
from __future__ import annotations

from .config import MODE_VOLTAGE, Controller, ControllerFactory, FirmwareConfig
from .dmc import DmcCurrent, DmcVoltage
from .eco import Eco
from .fixedpoint import clamp, floor_q, to_q
from .pid import PidQ16


class OpenLoop:
    """Constant armature voltage: the paper's open-loop case."""
    mode = MODE_VOLTAGE

    def __init__(self, config: FirmwareConfig):
        lim = floor_q(config.voltage_limit)
        self.u_q = clamp(to_q(config.open_loop_voltage), -lim, lim)

    def update(self, motor: int, speed_q: int, current_q: int, distance_counts: int, periods: int = 1) -> int:
        return self.u_q


class PidSpeed:
    """The paper's PID speed loop on each wheel, setpoint the constant reference speed."""
    mode = MODE_VOLTAGE

    def __init__(self, config: FirmwareConfig):
        lim = config.voltage_limit
        self.ref_q = to_q(config.speed_ref / config.wheel_radius)
        self.loops = tuple(PidQ16(config.pid_kp, config.pid_ki, config.pid_kd, config.ts, -lim, lim)
                           for _ in range(2))

    def update(self, motor: int, speed_q: int, current_q: int, distance_counts: int, periods: int = 1) -> int:
        return self.loops[motor].update(self.ref_q, speed_q)


FIRMWARE_CONTROLLERS: dict[str, ControllerFactory] = {
    "open-loop": OpenLoop, "pid": PidSpeed, "dmc-voltage": DmcVoltage, "dmc-current": DmcCurrent,
    "eco": Eco}


def make_controller(name: str, config: FirmwareConfig) -> Controller:
    if name not in FIRMWARE_CONTROLLERS:
        raise ValueError(f"unknown firmware controller {name!r}; choose from {', '.join(FIRMWARE_CONTROLLERS)}")
    return FIRMWARE_CONTROLLERS[name](config)
