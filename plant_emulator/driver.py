"""Motor drivers between a firmware command and the H-bridge terminals.

A driver advances the plant by one control period given the firmware's two setpoints: the
voltage driver holds them as terminal voltages; a current-commanded driver (with the DMC
controllers) runs an inner current loop at a faster rate.
"""
from __future__ import annotations

from .model import Plant


class VoltageDriver:
    """Setpoints are armature voltages (V), applied for the whole period (the H-bridge clamps them
    to the battery voltage)."""

    def __init__(self, plant: Plant):
        self.plant = plant

    def step(self, sp_left: float, sp_right: float) -> None:
        self.plant.step(sp_left, sp_right)
