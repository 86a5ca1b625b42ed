"""A clip's simulation end to end: run the world, keep its trace at the pose rate (ego, agents,
scene states, CoC, events), and render the trace into a ``Clip``."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from flashdrive_train.data.clip import Clip
from flashdrive_train.data.windows import WindowSpec, valid_t0_indices

from .build import PEDESTRIAN, World, build_world
from .coc_grammar import SceneState, coc_text
from .config import SyntheticWorldConfig
from .drivers import Simulation
from .lights import NO_LIGHT
from .navigation import nav_texts
from .render import KIND_CAR, KIND_PEDESTRIAN, KIND_SIGNAL, Camera, FrameObjects, render_frames
from .road import RoadGeometry
from .scene import detect_events, scene_state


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
    light_colour: np.ndarray  # [M] its colour (LightState values, NO_LIGHT: none)
    static_objects: FrameObjects
    # per step: the observable scene, its CoC and which events start at that step
    states: list[SceneState]
    coc: list[str]
    events: dict[str, np.ndarray]  # name -> bool [M]
    nav: list[str] = field(default_factory=list)  # per step: the route's next instruction (navigation)


def simulate(seed: int, cfg: SyntheticWorldConfig | None = None) -> WorldTrace:
    """Simulate one clip's world (no rendering): ego and agents, scene states and CoC per pose."""
    cfg = cfg or SyntheticWorldConfig()
    rng = np.random.default_rng(seed)
    sub = cfg.sim_substeps
    dt = 1.0 / (cfg.hz * sub)
    n_warm = round(cfg.warmup_s * cfg.hz) * sub
    n_steps = n_warm + (cfg.num_poses - 1) * sub + 1
    world = build_world(rng, cfg, n_steps, dt)
    sim = Simulation(world, cfg, dt)
    rec: dict[str, list] = {
        k: [] for k in ("s", "d", "dprime", "v", "car_s", "car_d", "brake", "ped_d", "light", "observed")
    }
    t_begin = -n_warm * dt  # the clip starts at t = 0, mid-drive
    for k in range(n_steps):
        pose = k >= n_warm and (k - n_warm) % sub == 0
        sim.step(k, t_begin + k * dt, rec if pose else None)
    return finish_trace(seed, cfg, world, rec)


def finish_trace(seed: int, cfg: SyntheticWorldConfig, world: World, rec: dict) -> WorldTrace:
    """The trace from the per-pose records of a simulation."""
    road, peds, lights = world.road, world.peds, world.lights
    m = cfg.num_poses
    t_us = np.arange(m, dtype=np.int64) * round(1e6 / cfg.hz)
    es, ed, edp = np.array(rec["s"]), np.array(rec["d"]), np.array(rec["dprime"])
    ev_ = np.array(rec["v"])
    c, th, kap = road.sample(es)
    ego_xy = c + ed[:, None] * np.stack([-np.sin(th), np.cos(th)], -1)
    ego_yaw = th + np.arctan2(edp, 1.0 - kap * ed)
    if "heading" in rec:  # an ego steered from outside (flashdrive_train.sim): its heading, any direction
        steered = np.array(rec["heading"], dtype=np.float64)
        ego_yaw = np.where(np.isnan(steered), ego_yaw, steered)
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
    observed = rec["observed"]
    states = [
        scene_state(o, float(si), road, world.v_allow, peds, cfg) for o, si in zip(observed, es, strict=True)
    ]
    coc = [coc_text(st) for st in states]
    events = detect_events(observed, car_brake, states)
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
        nav=nav_texts(road, es),
        lead_gap=np.array([o.lead.gap if o.lead is not None else np.inf for o in observed]),
        light_dist=np.array([o.light.dist if o.light is not None else np.inf for o in observed]),
        light_colour=np.array([int(o.light.state) if o.light is not None else NO_LIGHT for o in observed]),
    )


def scene_state_at(trace: WorldTrace, t0_us: int) -> SceneState:
    """The observable scene state at pose timestamp t0_us."""
    return trace.states[int(np.searchsorted(trace.t_us, t0_us))]


def coc_at(trace: WorldTrace, t0_us: int) -> str:
    """The chain-of-causation text at pose timestamp t0_us (from the scene state at t0)."""
    return coc_text(scene_state_at(trace, t0_us))


def frame_objects(trace: WorldTrace, i: int, cfg: SyntheticWorldConfig) -> FrameObjects:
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
        colour=np.concatenate([st.colour, trace.car_colour, np.tile(PEDESTRIAN, (npd, 1))]),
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
        [frame_objects(trace, int(i), cfg) for i in idx],
        cfg.render,
    )
    return {c.name: f for c, f in zip(cfg.cameras, frames, strict=True)}


def generate_clip(seed: int, cfg: SyntheticWorldConfig | None = None, spec: WindowSpec | None = None) -> Clip:
    """One synthetic clip: 4 cameras at 10 Hz, ego poses, a CoC and a navigation instruction per pose
    timestamp.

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
        coc={int(t): text for t, text in zip(trace.t_us, trace.coc, strict=True)},
        nav={int(t): text for t, text in zip(trace.t_us, trace.nav, strict=True)},
    )
