"""The board's sensors as the firmware sees them: quadrature encoder counters and current ADCs.

Encoders: the wheel angle (rolling without slip, so s / r) quantised to whole counts and wrapped
modulo the counter size. Current: the ADC reads the armature current magnitude (the board's
H-bridge reports an unsigned current-mirror output; I = AD/728), plus offset and Gaussian noise,
rounded and clipped to the 12-bit range. Every random draw comes from one seeded generator.
"""
from __future__ import annotations

import math

import numpy as np

from .params import RobotParams


class Sensors:
    def __init__(self, params: RobotParams, seed: int):
        self.p = params
        self.counts_per_rad = params.encoder_counts_per_rev / (2.0 * math.pi)
        self.rng = np.random.default_rng(seed)
        self._noise = []          # unit normals drawn in blocks (one draw per step is slow)

    def encoder(self, s: float) -> int:
        theta = s / self.p.wheel_radius
        return math.floor(theta * self.counts_per_rad) % self.p.encoder_modulus

    def current_adc(self, currents: tuple[float, float]) -> tuple[int, int]:
        p = self.p
        if len(self._noise) < 2:
            self._noise = self.rng.standard_normal(1024).tolist()[::-1]
        out = []
        for i in currents:
            ad = round(abs(i) * p.current_adc_counts_per_amp + p.current_adc_offset
                       + self._noise.pop() * p.current_adc_noise)
            out.append(min(max(ad, 0), p.current_adc_full_scale))
        return out[0], out[1]

    def read(self, s: float, currents: tuple[float, float]) -> tuple[tuple[int, int], tuple[int, int]]:
        """(encoder counts, current ADC readings) per motor."""
        c = self.encoder(s)
        return (c, c), self.current_adc(currents)
