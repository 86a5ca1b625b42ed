"""The synthetic world's navigation instruction per pose: what a route planner tells the driver next,
as the short imperatives of NVIDIA's Alpamayo 1.5 navigation examples ("Turn left in 11m",
``notebooks/nav_demo_samples.json``; "Continue straight", ``nav_utils.swap_direction``).

The route is the clip's road: the ego follows its centreline, so the next bend of the centreline
within ``LOOKAHEAD_M`` is the next manoeuvre. A bend is a stretch of non-zero curvature (a clothoid
ramp, the arc, the ramp out); it is named by the heading it turns through: "Turn" from ``TURN_RAD``,
"Bear" from ``BEND_MIN_RAD``, gentler ones are no manoeuvre. Ahead of a bend the instruction gives its
distance from the ego, rounded to ``ROUND_M`` (at least ``ROUND_M``); inside one it says to follow the
road. The text is a function of the road and the ego's arc length alone: it draws nothing from the
world's random streams, so every other field of a clip is what it is without navigation.
"""

from __future__ import annotations

import math

import numpy as np

from .road import RoadGeometry

LOOKAHEAD_M = 100.0
ROUND_M = 10
BEND_MIN_RAD = math.radians(15.0)
TURN_RAD = math.radians(60.0)

# every word the instructions use, as the tiny tokenizer splits them (its vocabulary adds these)
NAV_WORDS: tuple[str, ...] = (
    "Turn",
    "Bear",
    "Follow",
    "Continue",
    "straight",
    *(f"{d}m" for d in range(ROUND_M, int(LOOKAHEAD_M) + ROUND_M, ROUND_M)),
)


def bends(road: RoadGeometry) -> list[tuple[float, float, float]]:
    """(s where it starts, s where it ends, heading turned, radians, > 0 to the left) of each stretch of
    the centreline curving one way (curvature of one sign: an S-bend is two bends), in road order."""
    side = np.sign(np.where(np.abs(road.curvature) > 1e-9, road.curvature, 0.0)).astype(np.int8)
    change = np.flatnonzero(np.diff(side)) + 1
    starts = np.concatenate([[0], change])
    ends = np.concatenate([change, [len(side)]])
    s, out = road.s, []
    for a, b in zip(starts, ends, strict=True):
        if side[a] != 0:
            last = min(int(b), len(s) - 1)
            out.append((float(s[a]), float(s[last]), float(road.heading[last] - road.heading[a])))
    return out


def instruction(bends_: list[tuple[float, float, float]], s: float) -> str:
    """The instruction for an ego at arc length ``s``, given the road's ``bends``."""
    for start, end, turn in bends_:
        if end <= s or abs(turn) < BEND_MIN_RAD:
            continue
        side = "left" if turn > 0 else "right"
        if start <= s:
            return f"Follow the road {side}"
        dist = start - s
        if dist > LOOKAHEAD_M:
            break
        verb = "Turn" if abs(turn) >= TURN_RAD else "Bear"
        return f"{verb} {side} in {max(ROUND_M, int(round(dist / ROUND_M)) * ROUND_M)}m"
    return "Continue straight"


def nav_texts(road: RoadGeometry, ego_s: np.ndarray) -> list[str]:
    """The instruction at every pose of a clip (the ego's arc lengths ``ego_s``)."""
    b = bends(road)
    return [instruction(b, float(s)) for s in ego_s]
