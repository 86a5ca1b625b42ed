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
chain-of-causation sentence from the observable scene (``coc_grammar``).

Clip layout: ``round(duration_s * hz) + 1`` poses (201 for 20 s at 10 Hz: both ends included, so
``Clip.duration_us`` is exactly 20 s), µs timestamps from 0, one frame per camera per pose. The world
frame is the ego frame of the first pose.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from flashdrive_train.data.clip import Clip
from flashdrive_train.data.coc_grammar import COC_WORDS, SceneState, coc_text
from flashdrive_train.data.render import (
    DEFAULT_CAMERAS,
    KIND_CAR,
    KIND_PEDESTRIAN,
    KIND_PLAIN,
    KIND_SIGNAL,
    Camera,
    CameraSpec,
    FrameObjects,
    RenderConfig,
    RoadGeometry,
    render_frames,
)
from flashdrive_train.data.windows import WindowSpec, valid_t0_indices

# Bump whenever generated clips change for the same seed and config (simulation, rendering or the
# CoC grammar): prepared datasets fingerprint it, so a stale cache is never reused.
WORLD_VERSION = 7  # 4: larger light discs and brake lamps; 5: CoC subtypes substitute words instead of inserting them;
# 6: the CoC's family decisions follow visible cues (every drawn lead car is mentioned, a green light
# "starts" the ego when its history shows it slow, curves outrank a steadily followed car, every curve
# is mentioned, signal heads show only within the mention range, pedestrians are at least 3 px wide);
# 7: only cars in the ego's lane brake at random (lit lamps in other lanes were read as "the car ahead is
# braking"), a green light is "queued" behind any car within 45 m, highway curves 1/400..1/200

__all__ = [
    "WORLD_VERSION",
    "COC_WORDS",
    "DriverConfig",
    "ScenarioSpec",
    "SyntheticWorldConfig",
    "TrafficConfig",
    "WorldTrace",
    "coc_at",
    "generate_clip",
    "render_trace",
    "scene_state_at",
    "simulate",
]

GREEN, YELLOW, RED = 0, 1, 2

# ---------------------------------------------------------------------------------------------
# configuration


@dataclass
class ScenarioSpec:
    """One kind of road; a clip draws its scenario by weight, then its parameters uniformly."""

    name: str
    weight: float
    speed_limit: tuple[float, float]  # m/s, the ego's desired speed
    num_lanes: int
    light_spacing: tuple[float, float] | None  # metres between signals (None: no signals)
    crossing_spacing: tuple[float, float] | None  # metres between mid-block crosswalks
    crosswalk_at_light_prob: float
    traffic_gap: tuple[float, float]  # metres between consecutive cars in a lane
    straight_length: tuple[float, float]
    curve_length: tuple[float, float]  # constant-curvature part; ramps come on top
    curve_curvature: tuple[float, float]  # |1/m|
    props: str  # "buildings" | "trees"


DEFAULT_SCENARIOS: tuple[ScenarioSpec, ...] = (
    # signals every 90-170 m, crosswalks, sharp curves: stop-and-go
    ScenarioSpec(
        name="urban", weight=0.45, speed_limit=(10.0, 14.0), num_lanes=2, light_spacing=(90.0, 170.0),
        crossing_spacing=(50.0, 120.0), crosswalk_at_light_prob=0.7, traffic_gap=(18.0, 60.0),
        straight_length=(40.0, 140.0), curve_length=(25.0, 70.0), curve_curvature=(1 / 80, 1 / 45),
        props="buildings",
    ),
    ScenarioSpec(
        name="arterial", weight=0.35, speed_limit=(14.0, 19.0), num_lanes=2, light_spacing=(200.0, 340.0),
        crossing_spacing=None, crosswalk_at_light_prob=0.3, traffic_gap=(22.0, 75.0),
        straight_length=(50.0, 180.0), curve_length=(40.0, 110.0), curve_curvature=(1 / 200, 1 / 90),
        props="trees",
    ),
    # no signals: lead braking, lane changes, long gentle curves at speed
    ScenarioSpec(
        name="highway", weight=0.20, speed_limit=(20.0, 24.0), num_lanes=3, light_spacing=None,
        crossing_spacing=None, crosswalk_at_light_prob=0.0, traffic_gap=(30.0, 100.0),
        straight_length=(60.0, 220.0), curve_length=(80.0, 200.0), curve_curvature=(1 / 400, 1 / 200),
        props="trees",
    ),
)  # fmt: skip


@dataclass
class DriverConfig:
    """The driver model every car uses; reaction delay and lane changes are the ego's only."""

    accel_bounds: tuple[float, float] = (-6.0, 3.0)  # m/s^2, hard limits of every car
    max_jerk: float = 8.0  # m/s^3, ego
    npc_max_jerk: float = 12.0
    reaction_time_s: float = 0.4
    jerk_lag_s: float = 0.35  # the braking ramp's effective delay, allowed for when planning a stop
    speed_gain: float = 0.8  # 1/s, free-road speed controller
    max_free_accel: float = 1.8  # IDM a
    comfort_decel: float = 2.0  # IDM b, and the free-road braking limit
    time_headway_s: float = 1.3
    min_gap_m: float = 2.5
    stop_margin_m: float = 1.0  # front bumper stops this far before a stop line or crosswalk
    lat_accel_max: float = 2.0  # curve speed: v^2 * kappa <= this
    curve_preview_decel: float = 1.5  # braking assumed when slowing ahead of a curve
    yellow_stop_decel: float = 3.0  # stop on yellow if it needs at most this
    red_stop_decel: float = 5.5  # ... and on red (otherwise too late: go)
    light_visibility_m: float = 150.0
    brake_light_threshold: float = 0.6  # brake lamps on below -this (commanded)
    brake_light_anticipation: float = 1.0  # ego eases off at least this much when the lead's lamps come on
    attention_range_m: float = 120.0  # lead cars farther than this are not reacted to by anticipation
    lane_change_duration_s: float = 4.0
    lane_change_min_length_m: float = 45.0
    lane_change_min_speed: float = 8.0
    lane_change_cooldown_s: float = 6.0
    overtake_speed_deficit: float = 2.5  # pass a lead this much slower than the ego wants to go
    lane_clear_behind_m: float = 12.0
    lane_clear_ahead_m: float = 35.0


@dataclass
class TrafficConfig:
    """Other cars, lights and pedestrians."""

    car_size_m: tuple[float, float, float] = (4.5, 1.8, 1.5)
    cruise_factor: tuple[float, float] = (0.7, 1.05)  # other cars' cruise speed / speed limit
    event_interval_s: tuple[float, float] = (2.0, 5.0)
    brake_event_prob: float = 0.5
    brake_decel: tuple[float, float] = (2.0, 5.0)
    brake_speed_factor: tuple[float, float] = (0.0, 0.5)
    brake_duration_s: tuple[float, float] = (1.5, 4.0)
    pull_away_prob: float = 0.25
    pull_away_accel: tuple[float, float] = (1.5, 2.8)
    pull_away_factor: tuple[float, float] = (1.15, 1.4)
    slow_factor: tuple[float, float] = (0.6, 0.85)  # the remaining events: a gentle slow-down
    slow_decel: tuple[float, float] = (0.8, 1.8)
    # random speed events for cars outside the ego's starting lane too; off: they cruise (and brake only
    # for their own leads), because a lit lamp one lane over is 1-2 px from the lead's in a 64 px frame
    # and the model read it as "the car ahead is braking"
    other_lane_events: bool = False
    # short signal cycles, so a 20 s clip sees several changes
    green_s: tuple[float, float] = (4.0, 9.0)
    yellow_s: float = 2.5
    red_s: tuple[float, float] = (3.0, 7.0)
    pedestrian_speed: tuple[float, float] = (1.3, 1.8)
    pedestrian_accept_decel: float = 1.5  # a pedestrian steps out only if every car could stop with this
    pedestrian_min_gap_m: float = 8.0  # ... and none is closer than this
    pedestrian_trigger_m: tuple[float, float] = (35.0, 75.0)  # ... once the ego is this close
    pedestrian_size_m: tuple[float, float, float] = (0.5, 0.5, 1.75)
    kerb_margin_m: float = 1.2  # where pedestrians wait, beyond the road edge


@dataclass
class SyntheticWorldConfig:
    duration_s: float = 20.0
    hz: int = 10
    sim_substeps: int = 2
    warmup_s: float = 4.0  # simulated before the clip starts, so t = 0 is mid-drive
    image_height: int = 64
    image_width: int = 64
    cameras: tuple[CameraSpec, ...] = DEFAULT_CAMERAS
    max_speed: float = 25.0
    max_curvature: float = 0.06  # 1/m, bound on the ego path (road curves + lane changes stay below)
    lane_width_m: float = 3.6
    scenarios: tuple[ScenarioSpec, ...] = DEFAULT_SCENARIOS
    # CoC: distances at which a cue is mentioned and what "near" means
    light_mention_m: float = 100.0
    # every car drawn in the ego's lane ahead is "the car ahead" (and the ego reacts to its brake lamps
    # as far: DriverConfig.attention_range_m): a cut at 45 m put a car the tele camera shows at 50 m in
    # the "road curves" sentence, and its lit brake lamps in "driving steadily", distinctions 64 px
    # cannot make
    lead_mention_m: float = 120.0
    queue_mention_m: float = 45.0  # a light is "queued" when the car ahead is this close, before its line
    pedestrian_mention_m: float = 70.0
    near_m: float = 20.0
    light_start_m: float = 60.0  # a green light this close starts a slow ego
    just_changed_s: float = 0.35  # a colour change counts as "just" while the oldest frame still shows it
    curve_preview_m: tuple[float, float] = (5.0, 80.0)
    # below every scenario's curve curvature (highway: 1/400 and up), so a curve is mentioned whenever
    # one lies within the preview; at 1/350 gentle highway curves fell on both sides of the cut
    curve_mention_curvature: float = 1 / 700
    driver: DriverConfig = field(default_factory=DriverConfig)
    traffic: TrafficConfig = field(default_factory=TrafficConfig)
    render: RenderConfig = field(default_factory=RenderConfig)

    def __post_init__(self) -> None:
        # accept plain mappings too (Hydra/YAML overrides, dataclasses.asdict round trips)
        self.cameras = tuple(c if isinstance(c, CameraSpec) else CameraSpec(**c) for c in self.cameras)
        self.scenarios = tuple(
            s if isinstance(s, ScenarioSpec) else ScenarioSpec(**s) for s in self.scenarios
        )
        for name, cls in (("driver", DriverConfig), ("traffic", TrafficConfig), ("render", RenderConfig)):
            value = getattr(self, name)
            if not isinstance(value, cls):
                setattr(self, name, cls(**{**dataclasses.asdict(cls()), **dict(value)}))

    @property
    def num_poses(self) -> int:
        return round(self.duration_s * self.hz) + 1


# ---------------------------------------------------------------------------------------------
# the trace a simulation leaves


@dataclass
class WorldTrace:
    """Everything simulated at the clip's pose rate (index i is t = i / hz)."""

    seed: int
    scenario: str
    speed_limit: float
    road: RoadGeometry
    t_us: np.ndarray  # int64 [M]
    # ego, road frame
    ego_s: np.ndarray
    ego_d: np.ndarray
    ego_xy: np.ndarray  # [M, 2]
    ego_yaw: np.ndarray
    ego_speed: np.ndarray
    ego_accel: np.ndarray
    # ego, clip frame (what the Clip stores)
    xyz: np.ndarray  # [M, 3]
    quat: np.ndarray  # [M, 4] (qx, qy, qz, qw) world-from-ego
    # other agents, road frame
    car_xy: np.ndarray  # [M, n, 2]
    car_yaw: np.ndarray  # [M, n]
    car_brake: np.ndarray  # [M, n] bool
    car_colour: np.ndarray  # [n, 3]
    ped_xy: np.ndarray  # [M, p, 2]
    light_state: np.ndarray  # [M, l] int
    light_s: np.ndarray  # [l]
    lead_gap: np.ndarray  # [M] bumper gap to the car ahead in the ego's lane(s) (inf: none)
    light_dist: np.ndarray  # [M] ego front bumper to the next stop line (inf: none)
    light_colour: np.ndarray  # [M] its colour (GREEN/YELLOW/RED, -1: none)
    static_objects: FrameObjects
    # per step: the observable scene, its CoC and which events start at that step
    states: list[SceneState]
    coc: list[str]
    events: dict[str, np.ndarray]  # name -> bool [M]


# ---------------------------------------------------------------------------------------------
# world generation


def _pick_scenario(rng: np.random.Generator, scenarios: tuple[ScenarioSpec, ...]) -> ScenarioSpec:
    w = np.array([s.weight for s in scenarios], dtype=np.float64)
    return scenarios[int(rng.choice(len(scenarios), p=w / w.sum()))]


def _make_road(
    rng: np.random.Generator,
    sc: ScenarioSpec,
    s_begin: float,
    s_end: float,
    ds: float = 0.5,
    ramp_m: float = 25.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Centreline curvature profile: straights, then curves entered and left along linear
    curvature ramps (clothoids), so heading and curvature stay continuous."""
    s = np.arange(s_begin, s_end + ds, ds)
    kappa = np.zeros_like(s)
    pos = 0.0 + rng.uniform(0.3, 1.0) * sc.straight_length[0]  # the ego starts on a straight
    while pos < s_end:
        length = rng.uniform(*sc.curve_length)
        k = rng.uniform(*sc.curve_curvature) * rng.choice((-1.0, 1.0))
        knots = np.array([pos, pos + ramp_m, pos + ramp_m + length, pos + 2 * ramp_m + length])
        kappa += np.interp(s, knots, [0.0, k, k, 0.0], left=0.0, right=0.0)
        pos = knots[-1] + rng.uniform(*sc.straight_length)
    return s, kappa


def _road_geometry(
    s: np.ndarray,
    kappa: np.ndarray,
    num_lanes: int,
    lane_width: float,
    stop_lines: np.ndarray,
    crosswalks: np.ndarray,
) -> RoadGeometry:
    ds = float(s[1] - s[0])
    i0 = int(np.argmin(np.abs(s)))  # heading and position are zero at s = 0
    heading = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * ds)])
    heading -= heading[i0]
    step = np.stack([np.cos(heading), np.sin(heading)], -1)
    xy = np.concatenate([[[0.0, 0.0]], np.cumsum(0.5 * (step[1:] + step[:-1]) * ds, axis=0)])
    xy -= xy[i0]
    return RoadGeometry(
        float(s[0]),
        ds,
        xy,
        heading,
        kappa,
        num_lanes,
        lane_width,
        np.asarray(stop_lines, dtype=np.float64),
        np.asarray(crosswalks, dtype=np.float64),
    )


def _speed_allowed(road: RoadGeometry, d: DriverConfig, v_cap: float) -> np.ndarray:
    """Highest speed at each s from which every curve ahead can be taken: min over s' >= s of
    sqrt(v_curve(s')^2 + 2 b (s' - s)), done as a reverse running minimum."""
    v_curve = np.minimum(np.sqrt(d.lat_accel_max / np.maximum(np.abs(road.curvature), 1e-9)), v_cap)
    s = road.s
    term = v_curve**2 + 2 * d.curve_preview_decel * s
    run = np.minimum.accumulate(term[::-1])[::-1]
    return np.sqrt(np.maximum(run - 2 * d.curve_preview_decel * s, 0.0))


def _positions(rng: np.random.Generator, lo: float, hi: float, spacing: tuple[float, float]) -> np.ndarray:
    out, pos = [], lo + rng.uniform(0.0, spacing[1])
    while pos < hi:
        out.append(pos)
        pos += rng.uniform(*spacing)
    return np.array(out, dtype=np.float64)


@dataclass
class _Lights:
    s: np.ndarray
    green: np.ndarray
    yellow: float
    red: np.ndarray
    offset: np.ndarray

    def state(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """Colour and seconds since the last change of every light at time t."""
        period = self.green + self.yellow + self.red
        tau = np.mod(t + self.offset, period)
        st = np.where(tau < self.green, GREEN, np.where(tau < self.green + self.yellow, YELLOW, RED))
        since = np.where(
            st == GREEN, tau, np.where(st == YELLOW, tau - self.green, tau - self.green - self.yellow)
        )
        return st, since


@dataclass
class _Pedestrians:
    s: np.ndarray  # crosswalk start
    direction: np.ndarray  # +1 walks to the left (starts on the right), -1 the other way
    speed: np.ndarray
    trigger: np.ndarray  # steps out once the ego's front is this close to the crosswalk
    light: np.ndarray  # signal guarding the crosswalk (-1: none); pedestrians there go on red only
    d_start: np.ndarray
    d_end: np.ndarray
    started: np.ndarray  # time it stepped out (inf: still waiting)

    def lateral(self, t: float) -> np.ndarray:
        walked = np.clip(t - self.started, 0.0, None) * self.speed
        walked = np.where(np.isfinite(self.started), walked, 0.0)
        span = np.abs(self.d_end - self.d_start)
        return self.d_start + self.direction * np.minimum(walked, span)


def _make_schedule(
    rng: np.random.Generator,
    n_steps: int,
    dt: float,
    cruise: float,
    tc: TrafficConfig,
    d: DriverConfig,
    v_cap: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Another car's desired speed and free-road braking/acceleration limits at every step."""
    v_des = np.full(n_steps, cruise)
    b = np.full(n_steps, d.comfort_decel)
    a = np.full(n_steps, d.max_free_accel)
    t = rng.uniform(0.0, tc.event_interval_s[1])
    t_end = n_steps * dt
    while t < t_end:
        k0 = int(t / dt)
        r = rng.random()
        if r < tc.brake_event_prob:
            dur = rng.uniform(*tc.brake_duration_s)
            k1 = int((t + dur) / dt)
            v_des[k0:k1] = cruise * rng.uniform(*tc.brake_speed_factor)
            b[k0:k1] = rng.uniform(*tc.brake_decel)
            t += dur
        elif r < tc.brake_event_prob + tc.pull_away_prob:
            cruise = min(cruise * rng.uniform(*tc.pull_away_factor), v_cap)
            v_des[k0:] = cruise
            a[k0:] = rng.uniform(*tc.pull_away_accel)
        else:
            cruise = cruise * rng.uniform(*tc.slow_factor)
            v_des[k0:] = cruise
            b[k0:] = rng.uniform(*tc.slow_decel)
            a[k0:] = d.max_free_accel
        t += rng.uniform(*tc.event_interval_s)
    return v_des, b, a


_CAR_PALETTE = np.array(
    [
        [40, 80, 200],
        [225, 225, 225],
        [150, 155, 165],
        [35, 35, 40],
        [30, 120, 130],
        [120, 85, 55],
        [70, 110, 180],
    ],
    dtype=np.float64,
)
_BUILDING_PALETTE = np.array(
    [[180, 160, 120], [140, 140, 150], [200, 190, 170], [110, 120, 140], [160, 130, 110]], dtype=np.float64
)
_TRUNK = np.array([90.0, 65.0, 40.0])
_CROWN = np.array([45.0, 85.0, 45.0])
_POLE = np.array([70.0, 70.0, 75.0])
_HOUSING = np.array([25.0, 25.0, 25.0])
_PEDESTRIAN = np.array([230.0, 40.0, 210.0])


def _static_objects(
    rng: np.random.Generator, road: RoadGeometry, sc: ScenarioSpec, lights: _Lights
) -> FrameObjects:
    """Roadside props (buildings or trees) and the signal poles, arms and heads (heads last)."""
    boxes: list[tuple] = []  # (s, d, z0, length, width, height, colour, kind)
    s_lo, s_hi = road.s[0], road.s[-1]
    for side in (-1.0, 1.0):
        edge = road.left_edge if side > 0 else road.right_edge
        if sc.props == "buildings":
            pos = s_lo + rng.uniform(0, 10)
            while pos < s_hi:
                length, width, height = rng.uniform(8, 16), rng.uniform(6, 10), rng.uniform(5, 14)
                off = rng.uniform(3.0, 7.0) + 0.5 * width
                col = _BUILDING_PALETTE[rng.integers(len(_BUILDING_PALETTE))]
                boxes.append(
                    (pos + 0.5 * length, edge + side * off, 0.0, length, width, height, col, KIND_PLAIN)
                )
                pos += length + rng.uniform(2, 10)
        else:
            for pos in _positions(rng, s_lo, s_hi, (10.0, 28.0)):
                off = rng.uniform(3.0, 12.0)
                boxes.append((pos, edge + side * off, 0.0, 0.4, 0.4, 2.2, _TRUNK, KIND_PLAIN))
                size = rng.uniform(2.5, 4.0)
                boxes.append((pos, edge + side * off, 2.0, size, size, size, _CROWN, KIND_PLAIN))
    centre = 0.5 * (road.left_edge + road.right_edge)
    pole_d = road.right_edge - 1.0
    for sl in lights.s:
        sp = sl + 5.0  # beyond the stop line and the crosswalk
        boxes.append((sp, pole_d, 0.0, 0.25, 0.25, 6.0, _POLE, KIND_PLAIN))
        arm_w = centre - pole_d
        boxes.append((sp, pole_d + 0.5 * arm_w, 5.8, 0.2, arm_w, 0.2, _POLE, KIND_PLAIN))
    for sl in lights.s:  # two heads per signal: over the road and on the pole
        sp = sl + 5.0
        boxes.append((sp, centre, 4.6, 0.4, 0.6, 1.2, _HOUSING, KIND_SIGNAL))
        boxes.append((sp, pole_d, 2.6, 0.4, 0.6, 1.2, _HOUSING, KIND_SIGNAL))
    if not boxes:
        return FrameObjects(
            np.zeros((0, 2)),
            np.zeros(0),
            np.zeros((0, 3)),
            np.zeros(0),
            np.zeros((0, 3)),
            np.zeros(0, dtype=np.int64),
            np.zeros(0, dtype=np.int64),
        )
    arr = list(zip(*boxes))
    s_arr, d_arr = np.array(arr[0]), np.array(arr[1])
    _, th, _ = road.sample(s_arr)
    return FrameObjects(
        xy=road.to_xy(s_arr, d_arr),
        z0=np.array(arr[2]),
        size=np.stack([arr[3], arr[4], arr[5]], -1).astype(float),
        yaw=th,
        colour=np.stack(arr[6]),
        kind=np.array(arr[7], dtype=np.int64),
        state=np.zeros(len(boxes), dtype=np.int64),
    )


# ---------------------------------------------------------------------------------------------
# driver model


def _idm(v: np.ndarray, gap: np.ndarray, v_obs: np.ndarray, d: DriverConfig) -> np.ndarray:
    """IDM interaction term towards an obstacle moving at v_obs, gap metres ahead."""
    s_star = d.min_gap_m + np.maximum(
        0.0, v * d.time_headway_s + v * (v - v_obs) / (2.0 * math.sqrt(d.max_free_accel * d.comfort_decel))
    )
    return d.max_free_accel * (1.0 - (s_star / np.maximum(gap, 0.1)) ** 2)


def _stop_accel(v: np.ndarray, dist: np.ndarray, lag: np.ndarray, d: DriverConfig) -> np.ndarray:
    """Acceleration to stop ``dist`` metres ahead (less the stop margin) the way drivers do: no
    constraint while the needed deceleration b is small, then braking that blends in between
    b = b_comf/2 and b_comf and is exactly b beyond (a constant-deceleration stop, unlike IDM's
    late hard braking), and holding once at the stop point. ``lag`` (s) is how late the command
    takes effect (reaction delay, jerk ramp): the distance covered meanwhile is not available."""
    g = np.maximum(dist - d.stop_margin_m - v * lag, 0.0)
    b = v * v / (2.0 * np.maximum(g, 0.05))
    x = b / d.comfort_decel
    a = np.where(
        x >= 1.0,
        -b,
        np.where(x >= 0.5, -b * (x - 0.5) / 0.5, d.max_free_accel * np.clip((0.5 - x) / 0.25, 0.0, 1.0)),
    )
    return np.where(g < 0.3, -d.comfort_decel, a)


def _smoothstep5(u: float) -> tuple[float, float]:
    """Quintic 0->1 with zero slope and curvature at both ends, and its derivative."""
    u = min(max(u, 0.0), 1.0)
    return u**3 * (10 - 15 * u + 6 * u * u), 30 * u * u * (1 - u) ** 2


@dataclass
class _World:
    """Everything a clip's simulation starts from (drawn from the seed before any step runs)."""

    scenario: ScenarioSpec
    limit: float  # ego desired speed
    road: RoadGeometry
    v_allow: np.ndarray  # speed the curves ahead allow, per road sample
    lights: _Lights
    peds: _Pedestrians
    car_s: np.ndarray  # [n] index 0 is the ego
    car_v: np.ndarray
    car_lane: np.ndarray
    v_des: np.ndarray  # [steps, n] desired speed
    b_free: np.ndarray  # [steps, n] free-road braking limit
    a_free: np.ndarray  # [steps, n] free-road acceleration limit
    colour: np.ndarray  # [n, 3]
    static: FrameObjects


def _build_world(rng: np.random.Generator, cfg: SyntheticWorldConfig, n_steps: int, dt: float) -> _World:
    dcfg, tcfg = cfg.driver, cfg.traffic
    sc = _pick_scenario(rng, cfg.scenarios)
    limit = float(rng.uniform(*sc.speed_limit))
    v_cap = cfg.max_speed - 0.5
    reach = cfg.max_speed * (cfg.warmup_s + cfg.duration_s)  # the ego cannot get farther than this
    s_grid, kappa = _make_road(rng, sc, -150.0, reach + 400.0)

    light_s = _positions(rng, 30.0, reach + 300.0, sc.light_spacing) if sc.light_spacing else np.zeros(0)
    nl = len(light_s)
    green = rng.uniform(*tcfg.green_s, nl)
    red = rng.uniform(*tcfg.red_s, nl)
    lights = _Lights(
        light_s, green, tcfg.yellow_s, red, rng.uniform(0, 1, nl) * (green + tcfg.yellow_s + red)
    )

    # crosswalks: (s, signal index or -1 for mid-block)
    cw = [(sl + 1.0, i) for i, sl in enumerate(light_s) if rng.random() < sc.crosswalk_at_light_prob]
    if sc.crossing_spacing is not None:
        mid = _positions(rng, 40.0, reach + 300.0, sc.crossing_spacing)
        cw += [(m, -1) for m in mid if np.all(np.abs(m - light_s) > 25.0)]
    cw.sort()
    cw_s = np.array([c[0] for c in cw], dtype=np.float64)
    road = _road_geometry(s_grid, kappa, sc.num_lanes, cfg.lane_width_m, light_s, cw_s)

    npx = len(cw_s)
    direction = rng.choice((-1.0, 1.0), npx)
    d_right, d_left = road.right_edge - tcfg.kerb_margin_m, road.left_edge + tcfg.kerb_margin_m
    peds = _Pedestrians(
        s=cw_s,
        direction=direction,
        speed=rng.uniform(*tcfg.pedestrian_speed, npx),
        # triggered by the ego's approach, so most crossings are seen (and yielded to) by the ego
        trigger=rng.uniform(*tcfg.pedestrian_trigger_m, npx),
        light=np.array([c[1] for c in cw], dtype=np.int64),
        d_start=np.where(direction > 0, d_right, d_left),
        d_end=np.where(direction > 0, d_left, d_right),
        started=np.full(npx, np.inf),
    )

    ego_lane = int(rng.integers(sc.num_lanes))
    car_s, car_lane = [0.0], [ego_lane]
    for lane in range(sc.num_lanes):
        for pos in _positions(rng, -80.0, 380.0, sc.traffic_gap):
            if lane == ego_lane and -15.0 < pos < 15.0:
                continue
            car_s.append(pos)
            car_lane.append(lane)
    n = len(car_s)
    s = np.array(car_s)
    lane_of = np.array(car_lane)
    v_allow = _speed_allowed(road, dcfg, v_cap)
    cruise = np.minimum(
        limit * rng.uniform(*tcfg.cruise_factor, n) + 0.8 * lane_of, v_cap
    )  # faster on the left
    v = np.minimum(cruise, np.interp(s, road.s, v_allow))
    v[0] = limit * rng.uniform(0.5, 1.0)
    v_des, b_free, a_free = np.empty((n_steps, n)), np.empty((n_steps, n)), np.empty((n_steps, n))
    v_des[:, 0], b_free[:, 0], a_free[:, 0] = limit, dcfg.comfort_decel, dcfg.max_free_accel
    for j in range(1, n):
        if lane_of[j] == ego_lane or tcfg.other_lane_events:
            v_des[:, j], b_free[:, j], a_free[:, j] = _make_schedule(rng, n_steps, dt, cruise[j], tcfg, dcfg, v_cap)
        else:
            v_des[:, j], b_free[:, j], a_free[:, j] = cruise[j], dcfg.comfort_decel, dcfg.max_free_accel
    colour = _CAR_PALETTE[rng.integers(len(_CAR_PALETTE), size=n)]
    static = _static_objects(rng, road, sc, lights)
    return _World(
        sc, limit, road, v_allow, lights, peds, s, v, lane_of, v_des, b_free, a_free, colour, static
    )


@dataclass
class _LaneChange:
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
        q, dq = _smoothstep5((s - self.s0) / self.length)
        return self.d0 + self.delta * q, self.delta * dq / self.length


class _Simulation:
    """The step loop. All cars are updated together (vectorised over cars); index 0 is the ego."""

    def __init__(self, world: _World, cfg: SyntheticWorldConfig, dt: float):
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
        self.decision = np.zeros((n, nl), dtype=np.int8)  # 0 undecided, 1 stop, 2 go (reset on green)
        self.was_stopping = np.zeros((n, nl), dtype=bool)  # stopping for it when it last turned green
        self.delay = deque([0.0] * max(round(self.d.reaction_time_s / dt), 1))
        self.ego_lane = int(self.lane_of[0])
        self.lc: _LaneChange | None = None
        self.last_lc_end = -np.inf

    # ---- world state at t

    def _signals(self, t: float) -> None:
        if not self.nl:
            return
        self.lstate, self.lsince = self.w.lights.state(t)
        # a green light clears the stop decisions; remember who was stopping for it (they restart)
        green = self.lstate == GREEN
        self.was_stopping[:, green] |= self.decision[:, green] == 1
        self.was_stopping[:, ~green] = False
        self.decision[:, green] = 0

    def _pedestrians(self, t: float) -> None:
        if not self.npx:
            return
        p, tc = self.w.peds, self.cfg.traffic
        self.ego_dist = p.s - self.front[0]
        waiting = ~np.isfinite(p.started) & (self.ego_dist < p.trigger)
        if self.nl:  # at a signal, pedestrians walk while the cars have red
            waiting &= (p.light < 0) | (self.lstate[np.maximum(p.light, 0)] == RED)
        v = self.v
        for c in np.flatnonzero(waiting):  # gap acceptance: step out only if every car can stop gently
            dist = p.s[c] - self.front
            b_need = v**2 / (2.0 * np.maximum(dist - self.d.stop_margin_m - v * self.lag, 0.05))
            close = (dist > -self.length) & (v > 0.5)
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
            self.has_lead, _idm(v, np.where(self.has_lead, self.lead_gap, 1e3), v[self.lead], self.d), np.inf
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
        need = visible & (st != GREEN) & (self.decision[rows, li] == 0)
        if need.any():
            b_req = v**2 / (2.0 * np.maximum(self.ldist - d.stop_margin_m - v * self.lag, 0.05))
            ok = np.where(st == YELLOW, b_req <= d.yellow_stop_decel, b_req <= d.red_stop_decel)
            self.decision[rows[need], li[need]] = np.where(ok[need], 1, 2)
        stopping = visible & (st != GREEN) & (self.decision[rows, li] == 1)
        return np.where(stopping, _stop_accel(v, self.ldist, self.lag, d), np.inf)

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
        cdist = p.s[None, :] - 1.0 - self.front[:, None]
        b_req = v[:, None] ** 2 / (2.0 * np.maximum(cdist - d.stop_margin_m - (v * self.lag)[:, None], 0.05))
        self.ped_conflict = (self.walking & self.on_road)[None, :] & not_passed & (cdist > -1.0)
        yielding = self.ped_conflict & (b_req <= -d.accel_bounds[0])  # too late to stop: go
        return np.where(yielding, _stop_accel(v[:, None], cdist, self.lag[:, None], d), np.inf).min(1)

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
        if self.has_lead[0] and self.lead_gap[0] < d.attention_range_m and self.brake[lead] and v[lead] > 0.5:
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
        target = _lane_change_target(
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
            self.lc = _LaneChange(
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

    def _raw(self, t: float) -> dict:
        """What the ego observes at t (becomes its SceneState and the event flags)."""
        lead, v = self.lead[0], self.v
        lc = self.lc
        raw = {
            "t": t,
            "v": v[0],
            "v0": float(self.v0[0]),
            "lc": None
            if lc is None
            else {"from": lc.lane_from, "to": lc.lane_to, "t0": lc.t0, "pass": lc.passing},
            "lead": int(lead) if self.has_lead[0] else -1,
            "lead_gap": float(self.lead_gap[0]),
            "lead_v": float(v[lead]),
            "lead_a": float(self.a_app[lead]),
            "lead_brake": bool(self.brake[lead]),
        }
        if self.nl:
            li = self.li[0]
            raw.update(
                light=int(li) if self.ldist[0] < np.inf else -1,
                ldist=float(self.ldist[0]),
                lstate=int(self.lstate[li]),
                lsince=float(self.lsince[li]),
                ldecision=int(self.decision[0, li]),
                lwas_stopping=bool(self.was_stopping[0, li]),
            )
        if self.npx:
            p = self.w.peds
            raw.update(
                ped_cdist=p.s - 1.0 - self.front[0],
                ped_conflict=self.ped_conflict[0].copy(),
                ped_walking=self.walking.copy(),
                ped_on_road=self.on_road.copy(),
                ped_waiting=~np.isfinite(p.started) & (self.ego_dist < p.trigger + 20.0),
                ped_started=p.started.copy(),
            )
        return raw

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
                ("raw", self._raw(t)),
            ):
                record[key].append(value)
        self._integrate(a_cmd, t)


def simulate(seed: int, cfg: SyntheticWorldConfig | None = None) -> WorldTrace:
    """Simulate one clip's world (no rendering): ego and agents, scene states and CoC per pose."""
    cfg = cfg or SyntheticWorldConfig()
    rng = np.random.default_rng(seed)
    sub = cfg.sim_substeps
    dt = 1.0 / (cfg.hz * sub)
    n_warm = round(cfg.warmup_s * cfg.hz) * sub
    n_steps = n_warm + (cfg.num_poses - 1) * sub + 1
    world = _build_world(rng, cfg, n_steps, dt)
    sim = _Simulation(world, cfg, dt)
    rec: dict[str, list] = {
        k: [] for k in ("s", "d", "dprime", "v", "car_s", "car_d", "brake", "ped_d", "light", "raw")
    }
    t_begin = -n_warm * dt  # the clip starts at t = 0, mid-drive
    for k in range(n_steps):
        pose = k >= n_warm and (k - n_warm) % sub == 0
        sim.step(k, t_begin + k * dt, rec if pose else None)
    return _finish_trace(seed, cfg, world, rec)


def _lane_change_target(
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


# ---------------------------------------------------------------------------------------------
# scene states and events


SLOW_SPEED = 7.0  # m/s: below it the CoC says "low speed"


def _speed_class(v: float) -> str:
    return "stopped" if v < 0.5 else "slow" if v < SLOW_SPEED else "moderate" if v < 15.0 else "high"


def _scene_state(
    raw: dict,
    s: float,
    road: RoadGeometry,
    v_allow: np.ndarray,
    peds: _Pedestrians,
    cfg: SyntheticWorldConfig,
) -> SceneState:
    v = raw["v"]
    f: dict = {"speed": _speed_class(v)}
    lead_here = raw["lead"] >= 0 and raw["lead_gap"] < cfg.lead_mention_m
    # light
    if raw.get("light", -1) >= 0 and raw["ldist"] < cfg.light_mention_m:
        st, dist = raw["lstate"], raw["ldist"]
        f["light"] = ("green", "yellow", "red")[st]
        f["light_near"] = dist < cfg.near_m
        f["light_just_changed"] = raw["lsince"] < cfg.just_changed_s
        # behind its line for a stop; for a green any close car ahead: past the line or not looks the same
        queue_m = cfg.queue_mention_m if st == GREEN else min(dist, cfg.queue_mention_m)
        f["queued"] = lead_here and raw["lead_gap"] < queue_m
        # deceleration a stop needs (behind the queued car: about one car length and gap earlier)
        stop_at = (
            dist - cfg.driver.stop_margin_m - (cfg.traffic.car_size_m[0] + cfg.driver.min_gap_m) * f["queued"]
        )
        b_req = v * v / (2.0 * max(stop_at, 0.05))
        f["light_brake_firm"] = b_req > cfg.driver.comfort_decel
        f["light_far"] = b_req < 0.5 * cfg.driver.comfort_decel
        if st == GREEN:
            # it starts the ego when the history shows the ego slow ("low" speed) near it; "it turned
            # green within the last 3 s" was invisible in 0.3 s of frames and split the same scene
            # between the light's sentence and the lead car's
            starting = v < SLOW_SPEED and dist < cfg.light_start_m
            f["light_action"] = "start" if starting else "go"
        elif raw["ldecision"] == 1:
            f["light_action"] = "wait" if v < 0.5 else "stop"
        else:
            f["light_action"] = "go"
    # lead
    if lead_here:
        gap, lv = raw["lead_gap"], raw["lead_v"]
        f["lead_near"] = gap < cfg.near_m
        if raw["lead_brake"] and lv >= 0.5:
            f["lead"] = "braking"
        elif lv < 0.5:
            f["lead"] = "stopped"
        elif raw["lead_a"] > 0.3 and lv > v + 0.5:  # accelerating and already opening the gap
            f["lead"] = "pulling_away"
        elif v - lv > 1.5:
            f["lead"] = "closing"
        else:
            f["lead"] = "following"
    # pedestrian: the nearest crosswalk ahead with someone at it
    if "ped_cdist" in raw:
        cd = raw["ped_cdist"]
        near = (cd > -1.0) & (cd < cfg.pedestrian_mention_m)
        for c in np.flatnonzero(near)[np.argsort(cd[near])]:
            side = "right" if peds.direction[c] > 0 else "left"
            if raw["ped_conflict"][c]:
                f.update(
                    pedestrian="crossing", pedestrian_side=side, pedestrian_near=bool(cd[c] < cfg.near_m)
                )
            elif raw["ped_walking"][c] and raw["ped_on_road"][c]:
                f.update(pedestrian="cleared", pedestrian_side=side)
            elif raw["ped_waiting"][c] and cd[c] < 40.0:
                f.update(pedestrian="waiting", pedestrian_side=side)
            else:
                continue
            break
    # road shape
    lo, hi = cfg.curve_preview_m
    ks = np.interp(s + np.arange(lo, hi, 2.5), road.s, road.curvature)
    kmax = ks[np.argmax(np.abs(ks))]
    k_here = float(np.interp(s, road.s, road.curvature))
    thr = cfg.curve_mention_curvature
    if abs(k_here) > thr:
        f.update(curve="left" if k_here > 0 else "right", in_curve=True)
    elif abs(kmax) > thr:
        v_ahead = np.interp(s + np.arange(0.0, hi, 2.5), road.s, v_allow).min()
        f.update(curve="left" if kmax > 0 else "right", curve_slow=bool(v_ahead < v - 1.0))
    # lane change
    lc = raw["lc"]
    if lc is not None:
        f.update(
            lane_change="left" if lc["to"] > lc["from"] else "right",
            lane_change_started=raw["t"] - lc["t0"] < 1.0,
            lane_change_pass=bool(lc["pass"]),
        )
    f["speed_up"] = v < raw["v0"] - 2.0
    return SceneState(**f)


def _events(trace_raw: list[dict], car_brake: np.ndarray, states: list[SceneState]) -> dict[str, np.ndarray]:
    """Per pose: which observable events start at that step (compared with the step before)."""
    m = len(trace_raw)
    ev = {
        k: np.zeros(m, dtype=bool)
        for k in (
            "light_change",
            "lead_brake_onset",
            "lead_brake_release",
            "lead_pull_away",
            "pedestrian_start",
            "lane_change_start",
        )
    }
    for i in range(1, m):
        r, p = trace_raw[i], trace_raw[i - 1]
        if (
            r.get("light", -1) >= 0
            and r.get("light") == p.get("light")
            and r["lstate"] != p["lstate"]
            and r["ldist"] < 100.0
        ):
            ev["light_change"][i] = True
        j = r["lead"]
        if j >= 0 and j == p["lead"] and r["lead_gap"] < 50.0:
            if car_brake[i, j - 1] and not car_brake[i - 1, j - 1]:
                ev["lead_brake_onset"][i] = True
            if car_brake[i - 1, j - 1] and not car_brake[i, j - 1] and r["lead_v"] > 0.5:
                ev["lead_brake_release"][i] = True
            if states[i].lead == "pulling_away" and states[i - 1].lead != "pulling_away":
                ev["lead_pull_away"][i] = True
        if "ped_started" in r:
            near = (r["ped_cdist"] > -1.0) & (r["ped_cdist"] < 80.0)
            if np.any(near & np.isfinite(r["ped_started"]) & ~np.isfinite(p["ped_started"])):
                ev["pedestrian_start"][i] = True
        if r["lc"] is not None and (p["lc"] is None or p["lc"]["t0"] != r["lc"]["t0"]):
            ev["lane_change_start"][i] = True
    return ev


def _finish_trace(seed: int, cfg: SyntheticWorldConfig, world: _World, rec: dict) -> WorldTrace:
    road, peds, lights = world.road, world.peds, world.lights
    m = cfg.num_poses
    t_us = np.arange(m, dtype=np.int64) * round(1e6 / cfg.hz)
    es, ed, edp = np.array(rec["s"]), np.array(rec["d"]), np.array(rec["dprime"])
    ev_ = np.array(rec["v"])
    c, th, kap = road.sample(es)
    ego_xy = c + ed[:, None] * np.stack([-np.sin(th), np.cos(th)], -1)
    ego_yaw = th + np.arctan2(edp, 1.0 - kap * ed)
    accel = np.gradient(ev_, 1.0 / cfg.hz)
    # clip frame: the first pose's ego frame
    yaw0 = ego_yaw[0]
    rot = np.array([[math.cos(yaw0), math.sin(yaw0)], [-math.sin(yaw0), math.cos(yaw0)]])
    local = (ego_xy - ego_xy[0]) @ rot.T
    yaw_local = np.unwrap(ego_yaw - yaw0)
    xyz = np.concatenate([local, np.zeros((m, 1))], -1)
    quat = np.stack([np.zeros(m), np.zeros(m), np.sin(0.5 * yaw_local), np.cos(0.5 * yaw_local)], -1)

    car_s, car_d = np.array(rec["car_s"]), np.array(rec["car_d"])
    car_xy = road.to_xy(car_s, car_d)
    _, car_yaw, _ = road.sample(car_s)
    car_brake = np.array(rec["brake"])
    ped_d = np.array(rec["ped_d"]).reshape(m, len(peds.s))
    ped_xy = road.to_xy(np.broadcast_to(peds.s + 1.5, ped_d.shape), ped_d)
    states = [_scene_state(r, float(si), road, world.v_allow, peds, cfg) for r, si in zip(rec["raw"], es)]
    coc = [coc_text(st) for st in states]
    events = _events(rec["raw"], car_brake, states)
    return WorldTrace(
        seed=seed,
        scenario=world.scenario.name,
        speed_limit=world.limit,
        road=road,
        t_us=t_us,
        ego_s=es,
        ego_d=ed,
        ego_xy=ego_xy,
        ego_yaw=ego_yaw,
        ego_speed=ev_,
        ego_accel=accel,
        xyz=xyz,
        quat=quat,
        car_xy=car_xy,
        car_yaw=car_yaw,
        car_brake=car_brake,
        car_colour=world.colour[1:],
        ped_xy=ped_xy,
        light_state=np.array(rec["light"]).reshape(m, len(lights.s)),
        light_s=lights.s,
        static_objects=world.static,
        states=states,
        coc=coc,
        events=events,
        lead_gap=np.array([r["lead_gap"] if r["lead"] >= 0 else np.inf for r in rec["raw"]]),
        light_dist=np.array([r["ldist"] if r.get("light", -1) >= 0 else np.inf for r in rec["raw"]]),
        light_colour=np.array([r["lstate"] if r.get("light", -1) >= 0 else -1 for r in rec["raw"]]),
    )


# ---------------------------------------------------------------------------------------------
# public helpers


def scene_state_at(trace: WorldTrace, t0_us: int) -> SceneState:
    """The observable scene state at pose timestamp t0_us."""
    return trace.states[int(np.searchsorted(trace.t_us, t0_us))]


def coc_at(trace: WorldTrace, t0_us: int) -> str:
    """The chain-of-causation text at pose timestamp t0_us (from the scene state at t0)."""
    return coc_text(scene_state_at(trace, t0_us))


def _frame_objects(trace: WorldTrace, i: int, cfg: SyntheticWorldConfig) -> FrameObjects:
    """Static props and signals (with the light colours at step i), cars and pedestrians."""
    st = trace.static_objects
    state = st.state.copy()
    heads = np.flatnonzero(st.kind == KIND_SIGNAL)
    if len(heads):
        state[heads] = np.repeat(trace.light_state[i], 2)  # two heads per signal, in signal order
    ncar = trace.car_xy.shape[1]
    npd = trace.ped_xy.shape[1]
    car_size = np.tile(np.array(cfg.traffic.car_size_m), (ncar, 1))
    ped_size = np.tile(np.array(cfg.traffic.pedestrian_size_m), (npd, 1))
    obj = FrameObjects(
        xy=np.concatenate([st.xy, trace.car_xy[i], trace.ped_xy[i]]),
        z0=np.concatenate([st.z0, np.zeros(ncar + npd)]),
        size=np.concatenate([st.size, car_size, ped_size]),
        yaw=np.concatenate([st.yaw, trace.car_yaw[i], np.zeros(npd)]),
        colour=np.concatenate([st.colour, trace.car_colour, np.tile(_PEDESTRIAN, (npd, 1))]),
        kind=np.concatenate([st.kind, np.full(ncar, KIND_CAR), np.full(npd, KIND_PEDESTRIAN)]),
        state=np.concatenate([state, trace.car_brake[i].astype(np.int64), np.zeros(npd, dtype=np.int64)]),
    )
    dist = np.hypot(*(obj.xy - trace.ego_xy[i]).T)
    keep = dist < cfg.render.max_object_distance_m + 0.5 * obj.size[:, 0]
    # a signal head shows only within the CoC's mention range: with heads clamped to a 4 px disc, a
    # light at 90 m (mentioned) and one at 130 m (not) look alike, and the CoC's first words split on it
    keep &= (obj.kind != KIND_SIGNAL) | (dist < cfg.light_mention_m)
    return FrameObjects(
        *(getattr(obj, f)[keep] for f in ("xy", "z0", "size", "yaw", "colour", "kind", "state"))
    )


def render_trace(
    trace: WorldTrace, cfg: SyntheticWorldConfig | None = None, steps: np.ndarray | None = None
) -> dict[str, np.ndarray]:
    """Camera name -> uint8 [T, H, W, 3] frames at the given pose indices (default: all)."""
    cfg = cfg or SyntheticWorldConfig()
    idx = np.arange(len(trace.t_us)) if steps is None else np.asarray(steps)
    cams = [Camera(c, cfg.image_height, cfg.image_width, cfg.render) for c in cfg.cameras]
    frames = render_frames(
        trace.road,
        cams,
        trace.ego_xy[idx],
        trace.ego_yaw[idx],
        trace.ego_s[idx],
        [_frame_objects(trace, int(i), cfg) for i in idx],
        cfg.render,
    )
    return {c.name: f for c, f in zip(cfg.cameras, frames)}


def generate_clip(seed: int, cfg: SyntheticWorldConfig | None = None, spec: WindowSpec | None = None) -> Clip:
    """One synthetic clip: 4 cameras at 10 Hz, ego poses and a CoC per pose timestamp.

    ``spec``: render only the frames some window of that shape reads; the others (the first poses of
    the history and the last 6.4 s of future, about 40% of a 20 s clip) stay black.
    """
    cfg = cfg or SyntheticWorldConfig()
    trace = simulate(seed, cfg)
    if spec is None:
        frames = render_trace(trace, cfg)
    else:
        t0s = valid_t0_indices(len(trace.t_us), spec)
        steps = np.arange(max(t0s.start - spec.num_frames + 1, 0), t0s.stop) if len(t0s) else np.arange(0)
        seen = render_trace(trace, cfg, steps)
        frames = {}
        for name, f in seen.items():
            frames[name] = np.zeros((len(trace.t_us), *f.shape[1:]), dtype=f.dtype)
            frames[name][steps] = f
    return Clip(
        clip_id=f"synth-{seed:06d}",
        frames=frames,
        frame_timestamps={name: trace.t_us.copy() for name in frames},
        pose_timestamps=trace.t_us.copy(),
        xyz=trace.xyz,
        quat=trace.quat,
        coc={int(t): text for t, text in zip(trace.t_us, trace.coc)},
    )
