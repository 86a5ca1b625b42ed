"""The driver model every car follows, and the simulation step loop.

A speed controller towards the desired speed (capped by the curve ahead), IDM car following,
stopping at the stop line for red (and for yellow when the stop is comfortable), yielding to
pedestrians on the crosswalk. The ego alone reacts with a delay, eases off for the lead's brake
lamps and changes lanes to pass slow cars.
"""

from __future__ import annotations

import math
from collections import deque
from enum import IntEnum

import numpy as np

from .build import World
from .config import CROSSWALK_PASSED_M, CROSSWALK_SETBACK_M, STOPPED_SPEED, DriverConfig, SyntheticWorldConfig
from .lane_change import LaneChange
from .lights import LightState
from .observation import CrosswalksView, LeadView, LightView, Observation

MIN_STOP_GAP_M = 0.05  # floor on the distance left to stop in, so the deceleration stays finite
# A waiting pedestrian shows (and is mentioned) from this far before the distance that triggers it.
PEDESTRIAN_SHOWS_M = 20.0


class StopDecision(IntEnum):
    """A car's decision for the current yellow/red phase of a signal (reset on green)."""

    UNDECIDED = 0
    STOP = 1
    GO = 2


def idm(v: np.ndarray, gap: np.ndarray, v_obs: np.ndarray, d: DriverConfig) -> np.ndarray:
    """IDM interaction term towards an obstacle moving at v_obs, gap metres ahead."""
    s_star = d.min_gap_m + np.maximum(
        0.0, v * d.time_headway_s + v * (v - v_obs) / (2.0 * math.sqrt(d.max_free_accel * d.comfort_decel))
    )
    return d.max_free_accel * (1.0 - (s_star / np.maximum(gap, 0.1)) ** 2)


def stop_decel(v: np.ndarray, dist: np.ndarray, lag: np.ndarray, d: DriverConfig) -> np.ndarray:
    """Deceleration that stops a car at speed v ``dist`` metres ahead less the stop margin, when its
    command takes effect ``lag`` seconds late."""
    return v * v / (2.0 * np.maximum(dist - d.stop_margin_m - v * lag, MIN_STOP_GAP_M))


def stop_accel(v: np.ndarray, dist: np.ndarray, lag: np.ndarray, d: DriverConfig) -> np.ndarray:
    """Acceleration to stop ``dist`` metres ahead (less the stop margin) the way drivers do: no
    constraint while the needed deceleration b is small, then braking that blends in between
    b = b_comf/2 and b_comf and is exactly b beyond (a constant-deceleration stop, unlike IDM's
    late hard braking), and holding once at the stop point. ``lag`` (s) is how late the command
    takes effect (reaction delay, jerk ramp): the distance covered meanwhile is not available."""
    g = np.maximum(dist - d.stop_margin_m - v * lag, 0.0)
    b = stop_decel(v, dist, lag, d)
    x = b / d.comfort_decel
    a = np.where(
        x >= 1.0,
        -b,
        np.where(x >= 0.5, -b * (x - 0.5) / 0.5, d.max_free_accel * np.clip((0.5 - x) / 0.25, 0.0, 1.0)),
    )
    return np.where(g < 0.3, -d.comfort_decel, a)


class Simulation:
    """The step loop. All cars are updated together (vectorised over cars); index 0 is the ego."""

    def __init__(self, world: World, cfg: SyntheticWorldConfig, dt: float):
        self.w, self.cfg, self.d, self.dt = world, cfg, cfg.driver, dt
        self.s, self.v, self.lane_of = world.car_s.copy(), world.car_v.copy(), world.car_lane.copy()
        n, nl = len(self.s), len(world.lights.s)
        self.n, self.nl, self.npx = n, nl, len(world.peds.s)
        self.rows = np.arange(n)
        self.length = cfg.traffic.car_size_m[0]
        self.jerk = np.full(n, self.d.npc_max_jerk)
        self.jerk[0] = self.d.max_jerk
        # how late a command takes effect: everyone's jerk-limited ramp, plus the ego's reaction delay
        self.lag = np.full(n, self.d.jerk_lag_s)
        self.lag[0] += self.d.reaction_time_s
        self.a_app = np.zeros(n)
        self.decision = np.full((n, nl), StopDecision.UNDECIDED, dtype=np.int8)
        self.delay = deque([0.0] * max(round(self.d.reaction_time_s / dt), 1))
        self.ego_lane = int(self.lane_of[0])
        self.lc: LaneChange | None = None
        self.last_lc_end = -np.inf

    # ---- world state at t

    def _signals(self, t: float) -> None:
        if not self.nl:
            return
        self.lstate, self.lsince = self.w.lights.state(t)
        self.decision[:, self.lstate == LightState.GREEN] = StopDecision.UNDECIDED  # decided per phase

    def _pedestrians(self, t: float) -> None:
        if not self.npx:
            return
        p, tc = self.w.peds, self.cfg.traffic
        self.ego_dist = p.s - self.front[0]
        waiting = ~np.isfinite(p.started) & (self.ego_dist < p.trigger)
        if self.nl:  # at a signal, pedestrians walk while the cars have red
            waiting &= (p.light < 0) | (self.lstate[np.maximum(p.light, 0)] == LightState.RED)
        v = self.v
        for c in np.flatnonzero(waiting):  # gap acceptance: step out only if every car can stop gently
            dist = p.s[c] - self.front
            b_need = stop_decel(v, dist, self.lag, self.d)
            close = (dist > -self.length) & (v > STOPPED_SPEED)
            if not np.any(close & ((dist < tc.pedestrian_min_gap_m) | (b_need > tc.pedestrian_accept_decel))):
                p.started[c] = t
        self.ped_d = p.lateral(t)
        self.walking = np.isfinite(p.started) & (np.abs(self.ped_d - p.d_end) > 1e-6)

    def _geometry(self) -> None:
        """Lateral positions and lane occupancy (a lane-changing ego occupies both lanes)."""
        road, lc = self.w.road, self.lc
        if lc is not None:
            self.d_ego, self.dprime = lc.lateral(self.s[0])
        else:
            self.d_ego, self.dprime = float(road.lane_center(self.ego_lane)), 0.0
        self.lane_of[0] = self.ego_lane if lc is None else lc.lane_to
        self.d_all = self.lane_of * road.lane_width * 1.0
        self.d_all[0] = self.d_ego
        self.occ = np.zeros((self.n, road.num_lanes), dtype=bool)
        self.occ[self.rows, self.lane_of] = True
        if lc is not None:
            self.occ[0, lc.lane_from] = True

    # ---- constraints on each car's acceleration

    def _follow(self) -> np.ndarray:
        s, v = self.s, self.v
        ahead = s[None, :] - s[:, None]
        share = (self.occ[:, None, :] & self.occ[None, :, :]).any(-1)
        mask = (ahead > 0) & share
        np.fill_diagonal(mask, False)
        gap = np.where(mask, ahead - self.length, np.inf)
        self.lead = np.argmin(gap, axis=1)
        self.lead_gap = gap[self.rows, self.lead]
        self.has_lead = np.isfinite(self.lead_gap)
        return np.where(
            self.has_lead, idm(v, np.where(self.has_lead, self.lead_gap, 1e3), v[self.lead], self.d), np.inf
        )

    def _stop_lines(self) -> np.ndarray:
        if not self.nl:
            return np.full(self.n, np.inf)
        d, v, rows = self.d, self.v, self.rows
        light_s = self.w.lights.s
        li = np.searchsorted(light_s, self.front)
        has = li < self.nl
        li = np.minimum(li, self.nl - 1)
        self.li = li
        self.ldist = np.where(has, light_s[li] - self.front, np.inf)
        st = self.lstate[li]
        visible = self.ldist < d.light_visibility_m
        # decide once per yellow/red phase: stop if it needs no more than the limit, else go through
        need = visible & (st != LightState.GREEN) & (self.decision[rows, li] == StopDecision.UNDECIDED)
        if need.any():
            b_req = stop_decel(v, self.ldist, self.lag, d)
            ok = np.where(st == LightState.YELLOW, b_req <= d.yellow_stop_decel, b_req <= d.red_stop_decel)
            self.decision[rows[need], li[need]] = np.where(ok[need], StopDecision.STOP, StopDecision.GO)
        stopping = visible & (st != LightState.GREEN) & (self.decision[rows, li] == StopDecision.STOP)
        return np.where(stopping, stop_accel(v, self.ldist, self.lag, d), np.inf)

    def _crosswalks(self) -> np.ndarray:
        self.ped_conflict = np.zeros((self.n, max(self.npx, 1)), dtype=bool)
        if not self.npx:
            return np.full(self.n, np.inf)
        road, p, v, d = self.w.road, self.w.peds, self.v, self.d
        width, margin = road.lane_width, self.cfg.traffic.kerb_margin_m
        centres = np.arange(road.num_lanes) * width
        d_hi = np.where(self.occ, centres + 0.5 * width, -np.inf).max(1)  # lateral span each car occupies
        d_lo = np.where(self.occ, centres - 0.5 * width, np.inf).min(1)
        ped = self.ped_d[None, :]
        not_passed = np.where(p.direction[None, :] > 0, ped < d_hi[:, None] + 0.8, ped > d_lo[:, None] - 0.8)
        # from the moment it steps off the kerb (drivers yield to intent, not only to presence)
        self.on_road = (self.ped_d > road.right_edge - margin - 0.1) & (
            self.ped_d < road.left_edge + margin + 0.1
        )
        cdist = p.s[None, :] - CROSSWALK_SETBACK_M - self.front[:, None]
        b_req = stop_decel(v[:, None], cdist, self.lag[:, None], d)
        self.ped_conflict = (self.walking & self.on_road)[None, :] & not_passed & (cdist > CROSSWALK_PASSED_M)
        yielding = self.ped_conflict & (b_req <= -d.accel_bounds[0])  # too late to stop: go
        return np.where(yielding, stop_accel(v[:, None], cdist, self.lag[:, None], d), np.inf).min(1)

    def _command(self, k: int) -> np.ndarray:
        """Each car's commanded acceleration: the tightest of free road, car ahead, stop line and
        crosswalk; sets the brake lamps and the ego's anticipation of the lead's lamps."""
        d, v = self.d, self.v
        a_cmd = np.minimum(np.minimum(self._follow(), self._stop_lines()), self._crosswalks())
        self.v0 = np.minimum(self.w.v_des[k], np.interp(self.s, self.w.road.s, self.w.v_allow))
        a_free = np.clip(d.speed_gain * (self.v0 - v), -self.w.b_free[k], self.w.a_free[k])
        a_lo, a_hi = d.accel_bounds
        a_cmd = np.clip(np.minimum(a_cmd, a_free), a_lo, a_hi)
        self.brake = (a_cmd < -d.brake_light_threshold) | ((v < 0.3) & (a_cmd < 0.05))
        lead = self.lead[0]
        if (
            self.has_lead[0]
            and self.lead_gap[0] < d.attention_range_m
            and self.brake[lead]
            and v[lead] > STOPPED_SPEED
        ):
            a_cmd[0] = max(min(a_cmd[0], -d.brake_light_anticipation), a_lo)
        return a_cmd

    def _maybe_change_lane(self, t: float) -> None:
        """Start a lane change now (a manoeuvre, not a reflex: no reaction delay)."""
        d, v = self.d, self.v
        if (
            self.lc is not None
            or t - self.last_lc_end < d.lane_change_cooldown_s
            or v[0] < d.lane_change_min_speed
        ):
            return
        if (self.nl and self.ldist[0] <= 80.0) or (self.npx and self.ped_conflict[0].any()):
            return  # not near an intersection or a crossing pedestrian
        road = self.w.road
        v_want = min(self.w.limit, float(np.interp(self.s[0], road.s, self.w.v_allow)))
        target = lane_change_target(
            self.s,
            v,
            self.lane_of,
            self.ego_lane,
            road.num_lanes,
            self.has_lead[0],
            self.lead_gap[0],
            v[self.lead[0]],
            v_want,
            d,
        )
        if target is not None:
            to, passing = target
            self.lc = LaneChange(
                self.ego_lane,
                to,
                float(self.s[0]),
                self.d_ego,
                (to - self.ego_lane) * road.lane_width,
                max(v[0] * d.lane_change_duration_s, d.lane_change_min_length_m),
                t,
                passing,
            )

    # ---- recording and integration

    def _observe(self, t: float) -> Observation:
        """What the ego observes at t (becomes its SceneState and the event flags)."""
        lead, v = self.lead[0], self.v
        light = crosswalks = None
        if self.nl and self.ldist[0] < np.inf:
            li = self.li[0]
            light = LightView(
                index=int(li),
                dist=float(self.ldist[0]),
                state=LightState(int(self.lstate[li])),
                since=float(self.lsince[li]),
                stopping=bool(self.decision[0, li] == StopDecision.STOP),
            )
        if self.npx:
            p = self.w.peds
            crosswalks = CrosswalksView(
                dist=p.s - CROSSWALK_SETBACK_M - self.front[0],
                conflict=self.ped_conflict[0].copy(),
                walking=self.walking.copy(),
                on_road=self.on_road.copy(),
                waiting=~np.isfinite(p.started) & (self.ego_dist < p.trigger + PEDESTRIAN_SHOWS_M),
                started=p.started.copy(),
            )
        return Observation(
            t=t,
            speed=v[0],
            allowed_speed=float(self.v0[0]),
            lane_change=self.lc,
            lead=LeadView(
                index=int(lead),
                gap=float(self.lead_gap[0]),
                speed=float(v[lead]),
                accel=float(self.a_app[lead]),
                braking=bool(self.brake[lead]),
            )
            if self.has_lead[0]
            else None,
            light=light,
            crosswalks=crosswalks,
        )

    def _integrate(self, a_cmd: np.ndarray, t: float) -> None:
        """Reaction delay (ego), jerk limit, speed limits, and the Frenet advance of s."""
        d, dt, v = self.d, self.dt, self.v
        self.delay.append(float(a_cmd[0]))
        a_target = a_cmd.copy()
        a_target[0] = self.delay.popleft()
        a = self.a_app + np.clip(a_target - self.a_app, -self.jerk * dt, self.jerk * dt)
        a = np.where((v <= 1e-9) & (a < 0), 0.0, np.clip(a, *d.accel_bounds))  # standing still: no pull back
        v_new = np.clip(v + a * dt, 0.0, self.cfg.max_speed)
        kap = np.interp(self.s, self.w.road.s, self.w.road.curvature)
        # ground speed v -> ds/dt: off-centre lanes are longer or shorter, a lane change adds its slope
        metric = 1.0 - kap * self.d_all
        metric[0] = math.hypot(1.0 - kap[0] * self.d_ego, self.dprime)
        self.s = self.s + 0.5 * (v + v_new) * dt / metric
        self.a_app = (v_new - v) / dt
        self.v = v_new
        if self.lc is not None and self.s[0] - self.lc.s0 >= self.lc.length:
            self.ego_lane, self.lc, self.last_lc_end = self.lc.lane_to, None, t

    def step(self, k: int, t: float, record: dict[str, list] | None) -> None:
        self._signals(t)
        self.front = self.s + 0.5 * self.length
        self._pedestrians(t)
        self._geometry()
        a_cmd = self._command(k)
        self._maybe_change_lane(t)
        if record is not None:  # the state at t, before integrating
            for key, value in (
                ("s", self.s[0]),
                ("d", self.d_ego),
                ("dprime", self.dprime),
                ("car_s", self.s[1:].copy()),
                ("car_d", self.d_all[1:].copy()),
                ("brake", self.brake[1:].copy()),
                ("ped_d", self.ped_d.copy() if self.npx else np.zeros(0)),
                ("light", self.lstate.copy() if self.nl else np.zeros(0, dtype=np.int64)),
                ("v", self.v[0]),
                ("observed", self._observe(t)),
            ):
                record[key].append(value)
        self._integrate(a_cmd, t)


def lane_change_target(
    s: np.ndarray,
    v: np.ndarray,
    lane_of: np.ndarray,
    ego_lane: int,
    lanes: int,
    has_lead: bool,
    lead_gap: float,
    lead_v: float,
    v_want: float,
    d: DriverConfig,
) -> tuple[int, bool] | None:
    """(target lane, passing?) if the ego should start a lane change now, else None."""
    rel = s[1:] - s[0]

    def clear(lane: int, ahead: float) -> bool:
        in_lane = lane_of[1:] == lane
        blocked = in_lane & (rel > -d.lane_clear_behind_m) & (rel < ahead)
        closing = in_lane & (rel <= -d.lane_clear_behind_m) & (rel > -45.0) & (v[1:] > v[0] + 0.5)
        return not (blocked.any() or closing.any())

    def leader_ok(lane: int) -> bool:
        ahead = (lane_of[1:] == lane) & (rel > 0) & (rel < 70.0)
        return not np.any(ahead & (v[1:] < v_want - 1.0))

    slow_lead = has_lead and lead_gap < 50.0 and lead_v < v_want - d.overtake_speed_deficit
    if (
        slow_lead
        and ego_lane + 1 < lanes
        and clear(ego_lane + 1, d.lane_clear_ahead_m)
        and leader_ok(ego_lane + 1)
    ):
        return ego_lane + 1, True
    if ego_lane > 0 and clear(ego_lane - 1, d.lane_clear_ahead_m + 15.0) and leader_ok(ego_lane - 1):
        return ego_lane - 1, False
    return None
