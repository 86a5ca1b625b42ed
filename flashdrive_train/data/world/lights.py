"""Traffic lights: the one colour encoding the world, the renderer and the CoC grammar share, and
the fixed-cycle signal timing."""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np


class LightState(IntEnum):
    """A signal's colour. Integer-valued, so light states live in plain int numpy arrays."""

    GREEN = 0
    YELLOW = 1
    RED = 2

    @property
    def word(self) -> str:
        """The CoC's word for it ("green", "yellow", "red")."""
        return self.name.lower()


NO_LIGHT = -1  # in int arrays of light states: no stop line ahead


@dataclass
class Signals:
    """Every signal of a clip: stop-line position and its green / yellow / red durations."""

    s: np.ndarray
    green: np.ndarray
    yellow: float
    red: np.ndarray
    offset: np.ndarray

    def state(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Colour (``LightState`` values) and seconds since the last change of every light at time t."""
        period = self.green + self.yellow + self.red
        tau = np.mod(t + self.offset, period)
        st = np.where(
            tau < self.green,
            LightState.GREEN,
            np.where(tau < self.green + self.yellow, LightState.YELLOW, LightState.RED),
        )
        since = np.where(
            st == LightState.GREEN,
            tau,
            np.where(st == LightState.YELLOW, tau - self.green, tau - self.green - self.yellow),
        )
        return st, since
