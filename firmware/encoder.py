"""Wheel speed and travelled distance from the board's modular quadrature counter."""
from __future__ import annotations

import math

from .fixedpoint import to_q


class EncoderOdometry:
    """Unwraps a counter that counts modulo `modulus` and turns count increments into wheel speed
    (rad/s, Q16) and distance (counts since start, an unbounded int; int32 on the board covers
    1.5e6 m). One instance per wheel, allocated at start-up."""

    def __init__(self, counts_per_rev: int, modulus: int, ts: float):
        self.modulus = modulus
        self.half = modulus // 2
        # rad/s per count-per-period, Q16: speed_q16 = delta * this (exact integer multiply).
        self.speed_per_count_q16 = to_q(2.0 * math.pi / (counts_per_rev * ts))
        self.last = None
        self.total = 0
        self.delta = 0

    def update(self, raw_count: int) -> int:
        """Feed the counter as read this period; return the wheel speed in Q16 rad/s."""
        if self.last is None:
            self.delta = 0
        else:
            # Signed difference modulo the counter: correct while |delta| < modulus/2 per period.
            self.delta = (raw_count - self.last + self.half) % self.modulus - self.half
        self.last = raw_count
        self.total += self.delta
        return self.delta * self.speed_per_count_q16
