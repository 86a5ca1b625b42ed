"""The discretised scene state (and so the CoC) an observation implies, and the observable events
that start at a pose."""

from __future__ import annotations

import numpy as np

from .build import Pedestrians
from .coc_grammar import SceneState
from .config import CROSSWALK_PASSED_M, HIGH_SPEED, SLOW_SPEED, STOPPED_SPEED, SyntheticWorldConfig
from .drivers import MIN_STOP_GAP_M
from .lights import LightState
from .observation import CrosswalksView, LeadView, LightView, Observation
from .road import RoadGeometry

# Events count only within these ranges of the ego (m): a light change, a lead's brake lamps, a
# pedestrian stepping out.
LIGHT_EVENT_M = 100.0
LEAD_EVENT_M = 50.0
PEDESTRIAN_EVENT_M = 80.0
PEDESTRIAN_WAITING_M = 40.0  # a waiting pedestrian is mentioned this close

EVENT_NAMES = (
    "light_change",
    "lead_brake_onset",
    "lead_brake_release",
    "lead_pull_away",
    "pedestrian_start",
    "lane_change_start",
)


def speed_class(v: float) -> str:
    if v < STOPPED_SPEED:
        return "stopped"
    return "slow" if v < SLOW_SPEED else "moderate" if v < HIGH_SPEED else "high"


def scene_state(
    obs: Observation,
    s: float,
    road: RoadGeometry,
    v_allow: np.ndarray,
    peds: Pedestrians,
    cfg: SyntheticWorldConfig,
) -> SceneState:
    """The discretised scene at one pose (``s``: the ego's arc length, ``v_allow``: the speed the
    curves allow per road sample)."""
    v = obs.speed
    f: dict = {"speed": speed_class(v)}
    lead = obs.lead
    lead_here = lead is not None and lead.gap < cfg.lead_mention_m
    light = obs.light
    if light is not None and light.dist < cfg.light_mention_m:
        f.update(_light_facts(light, v, lead, lead_here, cfg))
    if lead_here:
        f.update(_lead_facts(lead, v, cfg))
    if obs.crosswalks is not None:
        f.update(_pedestrian_facts(obs.crosswalks, peds, cfg))
    f.update(_curve_facts(s, road, v_allow, v, cfg))
    lc = obs.lane_change
    if lc is not None:
        f.update(
            lane_change="left" if lc.lane_to > lc.lane_from else "right",
            lane_change_started=obs.t - lc.t0 < 1.0,
            lane_change_pass=bool(lc.passing),
        )
    f["speed_up"] = v < obs.allowed_speed - 2.0
    return SceneState(**f)


def _light_facts(
    light: LightView, v: float, lead: LeadView | None, lead_here: bool, cfg: SyntheticWorldConfig
) -> dict:
    """The traffic light within mention range: its colour, distance, the queue before it, the braking
    a stop needs and the ego's action."""
    f: dict = {}
    st, dist = light.state, light.dist
    f["light"] = st
    f["light_near"] = dist < cfg.near_m
    f["light_just_changed"] = light.since < cfg.just_changed_s
    # behind its line for a stop; for a green any close car ahead: past the line or not looks the same
    queue_m = cfg.queue_mention_m if st == LightState.GREEN else min(dist, cfg.queue_mention_m)
    f["queued"] = lead_here and lead.gap < queue_m
    # deceleration a stop needs (behind the queued car: about one car length and gap earlier)
    stop_at = (
        dist - cfg.driver.stop_margin_m - (cfg.traffic.car_size_m[0] + cfg.driver.min_gap_m) * f["queued"]
    )
    b_req = v * v / (2.0 * max(stop_at, MIN_STOP_GAP_M))
    f["light_brake_firm"] = b_req > cfg.driver.comfort_decel
    f["light_far"] = b_req < 0.5 * cfg.driver.comfort_decel
    if st == LightState.GREEN:
        # it starts the ego when the history shows the ego slow ("low" speed) near it: the moment
        # it turned green is not visible in a few frames
        starting = v < SLOW_SPEED and dist < cfg.light_start_m
        f["light_action"] = "start" if starting else "go"
    elif light.stopping:
        f["light_action"] = "wait" if v < STOPPED_SPEED else "stop"
    else:
        f["light_action"] = "go"
    return f


def _lead_facts(lead: LeadView, v: float, cfg: SyntheticWorldConfig) -> dict:
    """The car ahead within mention range: near or not, and what it does against the ego."""
    gap, lv = lead.gap, lead.speed
    f: dict = {"lead_near": gap < cfg.near_m}
    if lead.braking and lv >= STOPPED_SPEED:
        f["lead"] = "braking"
    elif lv < STOPPED_SPEED:
        f["lead"] = "stopped"
    elif lead.accel > 0.3 and lv > v + 0.5:  # accelerating and already opening the gap
        f["lead"] = "pulling_away"
    elif v - lv > 1.5:
        f["lead"] = "closing"
    else:
        f["lead"] = "following"
    return f


def _pedestrian_facts(cw: CrosswalksView, peds: Pedestrians, cfg: SyntheticWorldConfig) -> dict:
    """The nearest crosswalk ahead with someone at it: crossing, cleared or waiting, and from where."""
    cd = cw.dist
    near = (cd > CROSSWALK_PASSED_M) & (cd < cfg.pedestrian_mention_m)
    for c in np.flatnonzero(near)[np.argsort(cd[near])]:
        side = "right" if peds.direction[c] > 0 else "left"
        if cw.conflict[c]:
            return {
                "pedestrian": "crossing",
                "pedestrian_side": side,
                "pedestrian_near": bool(cd[c] < cfg.near_m),
            }
        if cw.walking[c] and cw.on_road[c]:
            return {"pedestrian": "cleared", "pedestrian_side": side}
        if cw.waiting[c] and cd[c] < PEDESTRIAN_WAITING_M:
            return {"pedestrian": "waiting", "pedestrian_side": side}
    return {}


def _curve_facts(
    s: float, road: RoadGeometry, v_allow: np.ndarray, v: float, cfg: SyntheticWorldConfig
) -> dict:
    """The road's shape: in a curve, or one ahead within the preview and whether it slows the ego."""
    lo, hi = cfg.curve_preview_m
    ks = np.interp(s + np.arange(lo, hi, 2.5), road.s, road.curvature)
    kmax = ks[np.argmax(np.abs(ks))]
    k_here = float(np.interp(s, road.s, road.curvature))
    thr = cfg.curve_mention_curvature
    if abs(k_here) > thr:
        return {"curve": "left" if k_here > 0 else "right", "in_curve": True}
    if abs(kmax) > thr:
        v_ahead = np.interp(s + np.arange(0.0, hi, 2.5), road.s, v_allow).min()
        return {"curve": "left" if kmax > 0 else "right", "curve_slow": bool(v_ahead < v - 1.0)}
    return {}


def detect_events(
    observed: list[Observation], car_brake: np.ndarray, states: list[SceneState]
) -> dict[str, np.ndarray]:
    """Per pose: which observable events start at that step (compared with the step before)."""
    m = len(observed)
    ev = {k: np.zeros(m, dtype=bool) for k in EVENT_NAMES}
    for i in range(1, m):
        r, p = observed[i], observed[i - 1]
        if (
            r.light is not None
            and p.light is not None
            and r.light.index == p.light.index
            and r.light.state != p.light.state
            and r.light.dist < LIGHT_EVENT_M
        ):
            ev["light_change"][i] = True
        if (
            r.lead is not None
            and p.lead is not None
            and r.lead.index == p.lead.index
            and r.lead.gap < LEAD_EVENT_M
        ):
            j = r.lead.index
            if car_brake[i, j - 1] and not car_brake[i - 1, j - 1]:
                ev["lead_brake_onset"][i] = True
            if car_brake[i - 1, j - 1] and not car_brake[i, j - 1] and r.lead.speed > STOPPED_SPEED:
                ev["lead_brake_release"][i] = True
            if states[i].lead == "pulling_away" and states[i - 1].lead != "pulling_away":
                ev["lead_pull_away"][i] = True
        if r.crosswalks is not None:
            cw, before = r.crosswalks, p.crosswalks
            near = (cw.dist > CROSSWALK_PASSED_M) & (cw.dist < PEDESTRIAN_EVENT_M)
            if np.any(near & np.isfinite(cw.started) & ~np.isfinite(before.started)):
                ev["pedestrian_start"][i] = True
        lc, lc_before = r.lane_change, p.lane_change
        if lc is not None and (lc_before is None or lc_before.t0 != lc.t0):
            ev["lane_change_start"][i] = True
    return ev
