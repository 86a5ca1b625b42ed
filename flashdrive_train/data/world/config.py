"""The synthetic world's knobs: road scenarios, the driver model, traffic, and the clip's shape."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

from .render import DEFAULT_CAMERAS, CameraSpec, RenderConfig

# Speeds the driver model and the CoC share (m/s). Below STOPPED_SPEED a car counts as standing
# (no brake-lamp anticipation, a "stopped" lead, an ego that waits rather than stops); the CoC's
# speed words split at SLOW_SPEED and HIGH_SPEED.
STOPPED_SPEED = 0.5
SLOW_SPEED = 7.0
HIGH_SPEED = 15.0

# A signal's stop line lies this far before its crosswalk, and cars yield to a crossing pedestrian
# this far before any crosswalk; a crosswalk counts as ahead until the front bumper is
# CROSSWALK_PASSED_M past that point.
CROSSWALK_SETBACK_M = 1.0
CROSSWALK_PASSED_M = -1.0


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
        name="urban",
        weight=0.45,
        speed_limit=(10.0, 14.0),
        num_lanes=2,
        light_spacing=(90.0, 170.0),
        crossing_spacing=(50.0, 120.0),
        crosswalk_at_light_prob=0.7,
        traffic_gap=(18.0, 60.0),
        straight_length=(40.0, 140.0),
        curve_length=(25.0, 70.0),
        curve_curvature=(1 / 80, 1 / 45),
        props="buildings",
    ),
    ScenarioSpec(
        name="arterial",
        weight=0.35,
        speed_limit=(14.0, 19.0),
        num_lanes=2,
        light_spacing=(200.0, 340.0),
        crossing_spacing=None,
        crosswalk_at_light_prob=0.3,
        traffic_gap=(22.0, 75.0),
        straight_length=(50.0, 180.0),
        curve_length=(40.0, 110.0),
        curve_curvature=(1 / 200, 1 / 90),
        props="trees",
    ),
    # no signals: lead braking, lane changes, long gentle curves at speed
    ScenarioSpec(
        name="highway",
        weight=0.20,
        speed_limit=(20.0, 24.0),
        num_lanes=3,
        light_spacing=None,
        crossing_spacing=None,
        crosswalk_at_light_prob=0.0,
        traffic_gap=(30.0, 100.0),
        straight_length=(60.0, 220.0),
        curve_length=(80.0, 200.0),
        curve_curvature=(1 / 400, 1 / 200),
        props="trees",
    ),
)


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
    # random speed events for cars outside the ego's starting lane too; off, they cruise (and brake only
    # for their own leads): at 64 px a lit lamp one lane over is 1-2 px from the lead's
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
    # every car drawn in the ego's lane ahead is "the car ahead" (the ego reacts to its brake lamps as
    # far: DriverConfig.attention_range_m), so the CoC never splits on a distance 64 px cannot show
    lead_mention_m: float = 120.0
    queue_mention_m: float = 45.0  # a light is "queued" when the car ahead is this close, before its line
    pedestrian_mention_m: float = 70.0
    near_m: float = 20.0
    light_start_m: float = 60.0  # a green light this close starts a slow ego
    just_changed_s: float = 0.35  # a colour change counts as "just" while the oldest frame still shows it
    curve_preview_m: tuple[float, float] = (5.0, 80.0)
    # below every scenario's curve curvature (highway: 1/400 and up), so a curve is mentioned whenever
    # one lies within the preview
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
