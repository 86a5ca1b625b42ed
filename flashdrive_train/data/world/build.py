"""Building one clip's world from its seed: scenario, road, signals, crosswalks and pedestrians,
other cars and their speed schedules, roadside props. Everything here is drawn before the first
simulation step, in a fixed order (the draw order is part of the world's output)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .config import CROSSWALK_SETBACK_M, DriverConfig, ScenarioSpec, SyntheticWorldConfig, TrafficConfig
from .lights import Signals
from .render import KIND_PLAIN, KIND_SIGNAL, FrameObjects
from .road import RoadGeometry, positions_along


def curvature_profile(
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


def speed_allowed(road: RoadGeometry, d: DriverConfig, v_cap: float) -> np.ndarray:
    """Highest speed at each s from which every curve ahead can be taken: min over s' >= s of
    sqrt(v_curve(s')^2 + 2 b (s' - s)), done as a reverse running minimum."""
    v_curve = np.minimum(np.sqrt(d.lat_accel_max / np.maximum(np.abs(road.curvature), 1e-9)), v_cap)
    s = road.s
    term = v_curve**2 + 2 * d.curve_preview_decel * s
    run = np.minimum.accumulate(term[::-1])[::-1]
    return np.sqrt(np.maximum(run - 2 * d.curve_preview_decel * s, 0.0))


def pick_scenario(rng: np.random.Generator, scenarios: tuple[ScenarioSpec, ...]) -> ScenarioSpec:
    w = np.array([s.weight for s in scenarios], dtype=np.float64)
    return scenarios[int(rng.choice(len(scenarios), p=w / w.sum()))]


@dataclass
class Pedestrians:
    """One pedestrian per crosswalk, waiting at the kerb until it steps out."""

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


def speed_schedule(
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


CAR_PALETTE = np.array(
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
BUILDING_PALETTE = np.array(
    [[180, 160, 120], [140, 140, 150], [200, 190, 170], [110, 120, 140], [160, 130, 110]], dtype=np.float64
)
TRUNK = np.array([90.0, 65.0, 40.0])
CROWN = np.array([45.0, 85.0, 45.0])
POLE = np.array([70.0, 70.0, 75.0])
HOUSING = np.array([25.0, 25.0, 25.0])
PEDESTRIAN = np.array([230.0, 40.0, 210.0])


def static_objects(
    rng: np.random.Generator, road: RoadGeometry, sc: ScenarioSpec, lights: Signals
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
                col = BUILDING_PALETTE[rng.integers(len(BUILDING_PALETTE))]
                boxes.append(
                    (pos + 0.5 * length, edge + side * off, 0.0, length, width, height, col, KIND_PLAIN)
                )
                pos += length + rng.uniform(2, 10)
        else:
            for pos in positions_along(rng, s_lo, s_hi, (10.0, 28.0)):
                off = rng.uniform(3.0, 12.0)
                boxes.append((pos, edge + side * off, 0.0, 0.4, 0.4, 2.2, TRUNK, KIND_PLAIN))
                size = rng.uniform(2.5, 4.0)
                boxes.append((pos, edge + side * off, 2.0, size, size, size, CROWN, KIND_PLAIN))
    centre = 0.5 * (road.left_edge + road.right_edge)
    pole_d = road.right_edge - 1.0
    for sl in lights.s:
        sp = sl + 5.0  # beyond the stop line and the crosswalk
        boxes.append((sp, pole_d, 0.0, 0.25, 0.25, 6.0, POLE, KIND_PLAIN))
        arm_w = centre - pole_d
        boxes.append((sp, pole_d + 0.5 * arm_w, 5.8, 0.2, arm_w, 0.2, POLE, KIND_PLAIN))
    for sl in lights.s:  # two heads per signal: over the road and on the pole
        sp = sl + 5.0
        boxes.append((sp, centre, 4.6, 0.4, 0.6, 1.2, HOUSING, KIND_SIGNAL))
        boxes.append((sp, pole_d, 2.6, 0.4, 0.6, 1.2, HOUSING, KIND_SIGNAL))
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
    arr = list(zip(*boxes, strict=True))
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


@dataclass
class World:
    """Everything a clip's simulation starts from (drawn from the seed before any step runs)."""

    scenario: ScenarioSpec
    limit: float  # ego desired speed
    road: RoadGeometry
    v_allow: np.ndarray  # speed the curves ahead allow, per road sample
    lights: Signals
    peds: Pedestrians
    car_s: np.ndarray  # [n] index 0 is the ego
    car_v: np.ndarray
    car_lane: np.ndarray
    v_des: np.ndarray  # [steps, n] desired speed
    b_free: np.ndarray  # [steps, n] free-road braking limit
    a_free: np.ndarray  # [steps, n] free-road acceleration limit
    colour: np.ndarray  # [n, 3]
    static: FrameObjects


def build_world(rng: np.random.Generator, cfg: SyntheticWorldConfig, n_steps: int, dt: float) -> World:
    """Draw a clip's world for ``n_steps`` simulation steps of ``dt`` seconds."""
    dcfg, tcfg = cfg.driver, cfg.traffic
    sc = pick_scenario(rng, cfg.scenarios)
    limit = float(rng.uniform(*sc.speed_limit))
    v_cap = cfg.max_speed - 0.5
    reach = cfg.max_speed * (cfg.warmup_s + cfg.duration_s)  # the ego cannot get farther than this
    s_grid, kappa = curvature_profile(rng, sc, -150.0, reach + 400.0)

    light_s = np.zeros(0)
    if sc.light_spacing:
        light_s = positions_along(rng, 30.0, reach + 300.0, sc.light_spacing)
    nl = len(light_s)
    green = rng.uniform(*tcfg.green_s, nl)
    red = rng.uniform(*tcfg.red_s, nl)
    lights = Signals(
        light_s, green, tcfg.yellow_s, red, rng.uniform(0, 1, nl) * (green + tcfg.yellow_s + red)
    )

    # crosswalks: (s, signal index or -1 for mid-block)
    cw = [
        (sl + CROSSWALK_SETBACK_M, i)
        for i, sl in enumerate(light_s)
        if rng.random() < sc.crosswalk_at_light_prob
    ]
    if sc.crossing_spacing is not None:
        mid = positions_along(rng, 40.0, reach + 300.0, sc.crossing_spacing)
        cw += [(m, -1) for m in mid if np.all(np.abs(m - light_s) > 25.0)]
    cw.sort()
    cw_s = np.array([c[0] for c in cw], dtype=np.float64)
    road = RoadGeometry.from_curvature(s_grid, kappa, sc.num_lanes, cfg.lane_width_m, light_s, cw_s)

    npx = len(cw_s)
    direction = rng.choice((-1.0, 1.0), npx)
    d_right, d_left = road.right_edge - tcfg.kerb_margin_m, road.left_edge + tcfg.kerb_margin_m
    peds = Pedestrians(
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
        for pos in positions_along(rng, -80.0, 380.0, sc.traffic_gap):
            if lane == ego_lane and -15.0 < pos < 15.0:
                continue
            car_s.append(pos)
            car_lane.append(lane)
    n = len(car_s)
    s = np.array(car_s)
    lane_of = np.array(car_lane)
    v_allow = speed_allowed(road, dcfg, v_cap)
    cruise = np.minimum(
        limit * rng.uniform(*tcfg.cruise_factor, n) + 0.8 * lane_of, v_cap
    )  # faster on the left
    v = np.minimum(cruise, np.interp(s, road.s, v_allow))
    v[0] = limit * rng.uniform(0.5, 1.0)
    v_des, b_free, a_free = np.empty((n_steps, n)), np.empty((n_steps, n)), np.empty((n_steps, n))
    v_des[:, 0], b_free[:, 0], a_free[:, 0] = limit, dcfg.comfort_decel, dcfg.max_free_accel
    for j in range(1, n):
        if lane_of[j] == ego_lane or tcfg.other_lane_events:
            v_des[:, j], b_free[:, j], a_free[:, j] = speed_schedule(
                rng, n_steps, dt, cruise[j], tcfg, dcfg, v_cap
            )
        else:
            v_des[:, j], b_free[:, j], a_free[:, j] = cruise[j], dcfg.comfort_decel, dcfg.max_free_accel
    colour = CAR_PALETTE[rng.integers(len(CAR_PALETTE), size=n)]
    static = static_objects(rng, road, sc, lights)
    return World(sc, limit, road, v_allow, lights, peds, s, v, lane_of, v_des, b_free, a_free, colour, static)
