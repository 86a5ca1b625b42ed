"""A procedural driving world: the embedded default clip source, deterministic by seed.

One clip = one road (straights and clothoid-ramped curves, 2-3 lanes) with traffic lights, crosswalks,
other cars and pedestrians, simulated for ``warmup_s + duration_s`` and rendered from four pinhole
cameras. Every car follows the same driver model: a speed controller towards its desired speed
(capped by the curve ahead), IDM car following, stopping at the stop line for red and for yellow when
it can stop comfortably, and yielding to pedestrians on the crosswalk. Other cars change their
desired speed at random (brake, slow down, pull away) and show brake lamps while braking; the ego
also overtakes slow cars and moves back when the lane is clear, and reacts with a delay.

The reaction delay is what makes the cameras matter: a light that turns yellow, a brake lamp that
comes on or a lead car that pulls away at t0 changes the ego's next seconds but is not in its history
yet, and for an event at t0 only the newest frame shows it. Each 0.1 s step also gets a
chain-of-causation sentence from the observable scene (``coc_grammar``) and a navigation instruction
from the road ahead (``navigation``).

Clip layout: ``round(duration_s * hz) + 1`` poses (201 for 20 s at 10 Hz: both ends included, so
``Clip.duration_us`` is exactly 20 s), µs timestamps from 0, one frame per camera per pose. The world
frame is the ego frame of the first pose.

Modules: ``config`` (the knobs), ``road`` (centreline and lanes), ``lights`` (``LightState``, signal
timing), ``build`` (a clip's world drawn from its seed: curvature, markings, cars, the speed curves
allow), ``drivers`` (driver model and step loop), ``lane_change`` (the ego's manoeuvre),
``observation`` (what the ego observes per pose), ``scene`` (scene states, events), ``coc_grammar``
(scene state -> CoC text), ``navigation`` (road ahead -> navigation text), ``render`` (the pinhole
renderer), ``trace`` (simulate, render, ``generate_clip``), ``tokenizer`` (the tiny stand-in's
tokenizer over the world's CoC and navigation words).
"""

from __future__ import annotations

from .coc_grammar import COC_WORDS, SceneState, coc_text
from .config import DriverConfig, ScenarioSpec, SyntheticWorldConfig, TrafficConfig
from .lights import LightState
from .navigation import NAV_WORDS, nav_texts
from .road import RoadGeometry

# Bump whenever generated clips change for the same seed and config (simulation, rendering, the
# CoC grammar or the navigation text): prepared datasets fingerprint it, so a stale cache is never reused.
WORLD_VERSION = 8

__all__ = [
    "COC_WORDS",
    "NAV_WORDS",
    "WORLD_VERSION",
    "DriverConfig",
    "LightState",
    "RoadGeometry",
    "ScenarioSpec",
    "SceneState",
    "SyntheticWorldConfig",
    "TrafficConfig",
    "WorldTrace",
    "coc_at",
    "coc_text",
    "generate_clip",
    "nav_texts",
    "render_trace",
    "scene_state_at",
    "simulate",
]

# ``trace`` (and through it the window spec and the model config, torch included) is imported on first
# use: the config knobs above stay light, for the config tree that declares them (flashdrive_train.paths)
_TRACE = ("WorldTrace", "coc_at", "generate_clip", "render_trace", "scene_state_at", "simulate")


def __getattr__(name: str):
    if name in _TRACE:
        from . import trace

        return getattr(trace, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
