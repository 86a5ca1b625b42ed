"""The ego's lane change: the manoeuvre the driver model starts and an observation reports."""

from __future__ import annotations

from dataclasses import dataclass


def smoothstep5(u: float) -> tuple[float, float]:
    """Quintic 0->1 with zero slope and curvature at both ends, and its derivative."""
    u = min(max(u, 0.0), 1.0)
    return u**3 * (10 - 15 * u + 6 * u * u), 30 * u * u * (1 - u) ** 2


@dataclass
class LaneChange:
    """The ego's manoeuvre: a quintic lateral profile over arc length (heading independent of speed)."""

    lane_from: int
    lane_to: int
    s0: float
    d0: float
    delta: float
    length: float
    t0: float
    passing: bool

    def lateral(self, s: float) -> tuple[float, float]:
        """(d, dd/ds) at arc length s."""
        q, dq = smoothstep5((s - self.s0) / self.length)
        return self.d0 + self.delta * q, self.delta * dq / self.length
