"""What the ego observes at one pose: the facts its SceneState and the event flags are read from."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .lane_change import LaneChange
from .lights import LightState


@dataclass(frozen=True)
class LeadView:
    """The car ahead in the ego's lane(s)."""

    index: int  # car index (0 is the ego, so per-car trace arrays hold it at index - 1)
    gap: float  # bumper to bumper, m
    speed: float
    accel: float
    braking: bool  # brake lamps lit


@dataclass(frozen=True)
class LightView:
    """The next stop line ahead of the ego and its signal."""

    index: int
    dist: float  # ego front bumper to the stop line, m
    state: LightState
    since: float  # seconds since its last change
    stopping: bool  # the ego decided to stop for this yellow/red phase


@dataclass(frozen=True)
class CrosswalksView:
    """Every crosswalk of the clip, seen from the ego ([p] arrays)."""

    dist: np.ndarray  # ego front bumper to the near edge of the crosswalk
    conflict: np.ndarray  # its pedestrian is crossing the ego's path
    walking: np.ndarray
    on_road: np.ndarray
    waiting: np.ndarray  # still at the kerb, and the ego is close enough for it to show
    started: np.ndarray  # when it stepped out (inf: not yet)


@dataclass(frozen=True)
class Observation:
    """What the ego observes at time t: it becomes the step's SceneState and its event flags."""

    t: float
    speed: float
    allowed_speed: float  # what the road and the ego's desired speed allow here
    lane_change: LaneChange | None
    lead: LeadView | None
    light: LightView | None  # None: no signals, or none ahead
    crosswalks: CrosswalksView | None  # None: the clip has no crosswalks
