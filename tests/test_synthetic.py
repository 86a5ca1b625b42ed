"""The procedural driving world: determinism, clip layout, kinematics, rendering, CoC, difficulty."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from flashdrive_train.data.clip import Clip
from flashdrive_train.data.windows import WindowSpec, valid_t0_indices
from flashdrive_train.data.world import LightState, SyntheticWorldConfig
from flashdrive_train.data.world.build import build_world
from flashdrive_train.data.world.coc_grammar import COC_WORDS, TEMPLATES, SceneState, coc_template, coc_text
from flashdrive_train.data.world.render import BRAKE_LAMP, LIGHT_COLOURS
from flashdrive_train.data.world.trace import (
    coc_at,
    generate_clip,
    render_trace,
    scene_state_at,
    simulate,
)

CFG = SyntheticWorldConfig()
HISTORY, FUTURE = 16, 64  # a window: 16 history poses (t0-1.5 s ... t0), 64 future (t0+0.1 ... t0+6.4 s)
N_SEEDS = 24
# events a single frame shows (pull-away and lane changes need several frames or the history)
NEWEST_FRAME_EVENTS = ("light_change", "lead_brake_onset", "lead_brake_release", "pedestrian_start")


@pytest.fixture(scope="module")
def clip() -> Clip:
    return generate_clip(3, CFG)


@pytest.fixture(scope="module")
def traces():
    return [simulate(seed, CFG) for seed in range(N_SEEDS)]


def _window_t0s(n_poses: int) -> range:
    return range(HISTORY - 1, n_poses - FUTURE)


def _yaw(quat: np.ndarray) -> np.ndarray:
    return 2.0 * np.arctan2(quat[:, 2], quat[:, 3])


# ---------------------------------------------------------------------------------------------
# determinism and layout


def test_rendering_only_the_frames_windows_read(clip):
    """With a window spec the clip renders only the frames a window of that shape reads: every such
    frame equals the full render, the rest are black and outside every window."""
    spec = WindowSpec(num_frames=4, num_history_steps=HISTORY, num_future_steps=FUTURE)
    lean = generate_clip(3, CFG, spec)
    t0s = valid_t0_indices(len(clip.pose_timestamps), spec)
    read = np.zeros(len(clip.pose_timestamps), dtype=bool)
    for i0 in t0s:
        read[i0 - spec.num_frames + 1 : i0 + 1] = True
    assert 0.3 < 1 - read.mean() < 0.5  # the saving: a 20 s clip's first history poses and last 6.4 s
    for cam in clip.cameras:
        np.testing.assert_array_equal(lean.frames[cam][read], clip.frames[cam][read])
        assert not lean.frames[cam][~read].any()
    assert lean.coc == clip.coc
    np.testing.assert_array_equal(lean.xyz, clip.xyz)


def test_same_seed_same_clip(clip):
    again = generate_clip(3, CFG)
    assert again.clip_id == clip.clip_id == "synth-000003"
    np.testing.assert_array_equal(again.xyz, clip.xyz)
    np.testing.assert_array_equal(again.quat, clip.quat)
    assert again.coc == clip.coc
    for cam in clip.cameras:
        np.testing.assert_array_equal(again.frames[cam], clip.frames[cam])


def test_different_seeds_differ(clip):
    other = simulate(4, CFG)
    assert not np.allclose(other.xyz, clip.xyz)
    assert other.coc != [clip.coc[int(t)] for t in clip.pose_timestamps]
    frames = render_trace(other, CFG, np.array([0]))
    cam = "camera_front_wide_120fov"
    assert np.abs(frames[cam][0].astype(int) - clip.frames[cam][0].astype(int)).mean() > 1.0


def test_clip_layout(clip):
    n = CFG.num_poses
    assert n == 201  # 0 s ... 20 s inclusive at 10 Hz
    assert (
        clip.cameras
        == tuple(c.name for c in CFG.cameras)
        == (
            "camera_cross_left_120fov",
            "camera_front_wide_120fov",
            "camera_cross_right_120fov",
            "camera_front_tele_30fov",
        )
    )
    ts = clip.pose_timestamps
    assert ts.dtype == np.int64 and ts.shape == (n,)
    np.testing.assert_array_equal(np.diff(ts), 100_000)
    assert clip.duration_us == 20_000_000
    assert clip.xyz.shape == (n, 3) and clip.xyz.dtype == np.float64
    assert clip.quat.shape == (n, 4) and clip.quat.dtype == np.float64
    np.testing.assert_allclose(clip.xyz[0], 0.0, atol=1e-9)  # world frame = first ego frame
    np.testing.assert_allclose(clip.quat[0], [0, 0, 0, 1], atol=1e-9)
    for cam in clip.cameras:
        f = clip.frames[cam]
        assert f.dtype == np.uint8 and f.shape == (n, CFG.image_height, CFG.image_width, 3)
        np.testing.assert_array_equal(clip.frame_timestamps[cam], ts)
    assert sorted(clip.coc) == ts.tolist()
    assert all(isinstance(k, int) for k in clip.coc)


def test_config_is_respected():
    cfg = SyntheticWorldConfig(duration_s=3.0, image_height=32, image_width=48)
    c = generate_clip(11, cfg)
    assert len(c.pose_timestamps) == 31 and c.duration_us == 3_000_000
    assert c.frames["camera_front_tele_30fov"].shape == (31, 32, 48, 3)


# ---------------------------------------------------------------------------------------------
# kinematics


def test_kinematics_within_bounds(traces):
    dt = 1.0 / CFG.hz
    lo, hi = CFG.driver.accel_bounds
    scenarios = set()
    for tr in traces:
        scenarios.add(tr.scenario)
        xy = tr.xyz[:, :2]
        step = np.diff(xy, axis=0)
        speed = np.linalg.norm(step, axis=1) / dt
        assert speed.min() >= 0.0 and speed.max() <= CFG.max_speed + 1e-6
        accel = np.diff(speed) / dt
        assert accel.min() >= lo - 0.1 and accel.max() <= hi + 0.1, (tr.seed, accel.min(), accel.max())
        heading = np.arctan2(step[:, 1], step[:, 0])
        moving = (speed[1:] > 2.0) & (speed[:-1] > 2.0)
        dh = np.angle(np.exp(1j * np.diff(heading)))[moving]
        arc = 0.5 * (speed[1:] + speed[:-1])[moving] * dt
        if arc.size:
            assert np.abs(dh / arc).max() <= CFG.max_curvature, tr.seed
        assert np.isfinite(tr.xyz).all() and np.all(tr.xyz[:, 2] == 0.0)
        assert tr.lead_gap.min() > 0.0  # nobody drives into the car ahead
    assert scenarios == {s.name for s in CFG.scenarios}


def test_quaternions_unit_and_match_heading(traces):
    for tr in traces:
        np.testing.assert_allclose(np.linalg.norm(tr.quat, axis=1), 1.0, atol=1e-12)
        step = np.diff(tr.xyz[:, :2], axis=0)
        moving = np.linalg.norm(step, axis=1) > 0.1  # > 1 m/s
        mid_yaw = _yaw(tr.quat)[:-1] + 0.5 * np.diff(np.unwrap(_yaw(tr.quat)))
        err = np.angle(np.exp(1j * (np.arctan2(step[:, 1], step[:, 0]) - mid_yaw)))[moving]
        assert np.abs(err).max() < 0.02, tr.seed


# ---------------------------------------------------------------------------------------------
# rendering


def test_frames_smooth_in_time_and_differ_across_cameras(clip):
    for cam in clip.cameras:
        f = clip.frames[cam].astype(np.float32)
        consecutive = np.abs(np.diff(f, axis=0)).mean()
        distant = np.abs(f[30:] - f[:-30]).mean()  # 3 s apart
        assert consecutive < 0.3 * distant, (cam, consecutive, distant)
    cams = list(clip.cameras)
    for i in range(len(cams)):
        for j in range(i + 1, len(cams)):
            diff = np.abs(clip.frames[cams[i]].astype(np.float32) - clip.frames[cams[j]]).mean()
            assert diff > 5.0, (cams[i], cams[j], diff)


def _colour_pixels(frame: np.ndarray, colour: np.ndarray, tol: float = 40.0) -> int:
    return int((np.abs(frame.astype(np.float32) - colour).max(-1) < tol).sum())


def test_newest_frame_shows_light_change_and_brake_lamps(traces):
    """At a light change / brake-lamp onset at t0 the cue is in frame t0 and not in frame t0-0.1 s."""
    found = {"light": False, "brake": False}
    for tr in traces:
        lights = np.flatnonzero(
            tr.events["light_change"] & (tr.light_dist < 50.0) & (tr.light_colour == LightState.RED)
        )
        brakes = np.flatnonzero(tr.events["lead_brake_onset"] & (tr.lead_gap < 25.0))
        if not found["light"] and len(lights):
            i = int(lights[0])
            fr = render_trace(tr, CFG, np.array([i - 1, i]))["camera_front_tele_30fov"]
            red, yellow = LIGHT_COLOURS[LightState.RED], LIGHT_COLOURS[LightState.YELLOW]
            assert _colour_pixels(fr[1], red) > _colour_pixels(fr[0], red)
            assert _colour_pixels(fr[0], yellow) > _colour_pixels(fr[1], yellow)
            found["light"] = True
        if not found["brake"] and len(brakes):
            i = int(brakes[0])
            fr = render_trace(tr, CFG, np.array([i - 1, i]))["camera_front_tele_30fov"]
            assert _colour_pixels(fr[1], BRAKE_LAMP) >= _colour_pixels(fr[0], BRAKE_LAMP) + 2
            found["brake"] = True
        if all(found.values()):
            break
    assert all(found.values()), found


# ---------------------------------------------------------------------------------------------
# chain of causation


def test_coc_words_length_and_vocabulary(traces):
    assert len(COC_WORDS) <= 200 and len(set(COC_WORDS)) == len(COC_WORDS)
    vocab = set(COC_WORDS)
    lengths, keys = [], set()
    for tr in traces:
        for st, text in zip(tr.states, tr.coc, strict=True):
            assert text == coc_text(st)
            words = text.split()
            assert set(words) <= vocab, text
            lengths.append(len(words))
            keys.add(coc_template(st)[0])
    assert 10.0 <= np.mean(lengths) <= 22.0
    assert len(keys) >= 15  # lexical variety, each determined by the state
    assert set(keys) <= set(TEMPLATES)


def test_coc_is_deterministic_in_the_state():
    st = SceneState(speed="moderate", light=LightState.RED, light_action="stop", light_near=True)
    assert coc_text(st) == coc_text(SceneState(**st.__dict__))
    assert "red" in coc_text(st) and "stop" in coc_text(st)
    assert "braking" in coc_text(SceneState(lead="braking"))
    assert "left" in coc_text(SceneState(curve="left"))


def test_coc_lookup_by_timestamp(traces):
    tr = traces[0]
    t0 = int(tr.t_us[50])
    assert coc_at(tr, t0) == tr.coc[50] and scene_state_at(tr, t0) == tr.states[50]


def test_stop_cues_mention_the_cause_and_precede_deceleration(traces):
    """A red/yellow light the ego is braking for, or a braking lead car, is in the CoC and the ego
    decelerates within the next 4 s."""
    stop_keys = {"light_stop", "light_stop_near", "light_yellow_stop", "light_just_red", "light_queue_moving"}
    light_ok, lead_ok = [], []
    for tr in traces:
        v = tr.ego_speed
        for i in _window_t0s(len(v)):
            st, text = tr.states[i], tr.coc[i]
            slowed = v[i + 1 : i + 41].min() < v[i] - 0.5
            if v[i] < 3.0:
                continue
            key = coc_template(st)[0]
            if key in stop_keys:
                assert st.light.word in text
                light_ok.append(slowed)
            if key.startswith("lead_braking"):
                assert "braking" in text and "brake lights" in text
                lead_ok.append(slowed)
    assert len(light_ok) >= 30 and len(lead_ok) >= 100
    # lights 0.93: an ego already slow (4 m/s) and 40 m from a yellow's line coasts and brakes after
    # the 4 s horizon (seed 1)
    assert np.mean(light_ok) >= 0.93 and np.mean(lead_ok) >= 0.95


# ---------------------------------------------------------------------------------------------
# difficulty: the history alone does not tell the future


def _cv_ade(xy: np.ndarray, yaw: np.ndarray, i: int, dt: float) -> float:
    """ADE of constant-velocity extrapolation (last history step) vs the true 6.4 s future, xy, ego frame."""
    c, s = np.cos(yaw[i]), np.sin(yaw[i])
    rot = np.array([[c, s], [-s, c]])
    fut = (xy[i + 1 : i + 1 + FUTURE] - xy[i]) @ rot.T
    vel = ((xy[i] - xy[i - 1]) @ rot.T) / dt
    cv = vel[None, :] * (dt * np.arange(1, FUTURE + 1))[:, None]
    return float(np.linalg.norm(cv - fut, axis=1).mean())


def test_world_is_not_too_easy(traces):
    dt = 1.0 / CFG.hz
    ade, eventful, newest = [], [], []
    for tr in traces:
        xy, yaw = tr.xyz[:, :2], _yaw(tr.quat)
        any_event = np.zeros(len(xy), dtype=bool)
        for e in tr.events.values():
            any_event |= e
        kappa = np.abs(np.interp(tr.ego_s, tr.road.s, tr.road.curvature))
        for i in _window_t0s(len(xy)):
            ade.append(_cv_ade(xy, yaw, i, dt))
            eventful.append(
                any_event[i + 1 : i + 1 + FUTURE].any()
                or kappa[i : i + 1 + FUTURE].max() > CFG.curve_mention_curvature
            )
            newest.append(any(tr.events[k][i] for k in NEWEST_FRAME_EVENTS))
    ade = np.array(ade)
    print(
        f"CV ADE@6.4s over {len(ade)} windows: mean {ade.mean():.2f} m, median {np.median(ade):.2f} m, "
        f"p90 {np.quantile(ade, 0.9):.2f} m; windows with an event ahead {np.mean(eventful):.2f}; "
        f"with an event in the newest frame {np.mean(newest):.3f}"
    )
    assert ade.mean() > 3.0 and np.mean(ade > 5.0) > 0.3
    assert np.mean(eventful) > 0.6
    assert np.mean(newest) > 0.02  # the newest frame alone carries a change often enough


def test_only_the_ego_lanes_cars_brake_at_random():
    """Cars outside the ego's starting lane keep their cruise speed (at 64 px their lit lamps are a
    pixel from the lead's); the ego lane's cars keep their random events, and the switch brings the
    others' back."""
    dt = 1.0 / CFG.hz
    varied = {False: 0, True: 0}
    for seed in range(8):
        for events in (False, True):
            cfg = SyntheticWorldConfig(traffic={"other_lane_events": events})
            w = build_world(np.random.default_rng(seed), cfg, 200, dt)
            other = np.flatnonzero(w.car_lane[1:] != w.car_lane[0]) + 1
            changes = (np.ptp(w.v_des[:, other], axis=0) > 0) | (np.ptp(w.b_free[:, other], axis=0) > 0)
            if not events:
                assert not changes.any(), f"seed {seed}: a car outside the ego's lane changed its schedule"
            varied[events] += int(changes.sum())
            same = np.flatnonzero(w.car_lane[1:] == w.car_lane[0]) + 1
            if len(same):
                assert (np.ptp(w.v_des[:, same], axis=0) > 0).any(), (
                    f"seed {seed}: the ego lane's cars never vary"
                )
    assert varied[True] > 0


def test_a_green_light_is_queued_behind_any_close_car(traces):
    """At a mentioned green light, a lead car within the queue range makes it "queued" whether
    or not the car is past the stop line (64 px frames cannot show which), and only then."""
    seen = 0
    for tr in traces:
        for i, st in enumerate(tr.states):
            if st.light != LightState.GREEN:
                continue
            close = st.lead != "none" and tr.lead_gap[i] < CFG.queue_mention_m
            assert st.queued == close, (
                f"seed {tr.seed} step {i}: queued={st.queued}, lead gap {tr.lead_gap[i]:.1f} m"
            )
            seen += close and tr.lead_gap[i] > tr.light_dist[i]  # the car is past the line
    assert seen > 0  # the case the rule is for occurs


# seed -> (scenario, sha256 prefix of the clip's CoC sentences, the steps each event starts at
# (EVENT_NAMES order, ";" between kinds), last pose xy in m)
WORLD_GOLDEN = {
    0: (
        "arterial",
        "d3ed378b9ecae421",
        "74,129,175,200;4,49,82,120,189;34,72,100,142,196;160;;",
        (119.660, 45.768),
    ),
    2: ("urban", "fe7906ce4aa859b0", "23,70;32,65,69,124,131,165;5,130,141,190;80,144;83;", (69.802, 44.981)),
    4: ("highway", "f253de125e4b4266", ";;;;;1", (373.372, -165.979)),
}


def test_world_output_is_pinned_to_its_version():
    """The world for a seed is what WORLD_VERSION says: a change to the simulation or the grammar that
    moves these goldens must bump WORLD_VERSION (prepared datasets are keyed by it) and update both."""
    from flashdrive_train.data.world import WORLD_VERSION
    from flashdrive_train.data.world.scene import EVENT_NAMES

    assert WORLD_VERSION == 8
    for seed, (scenario, coc_sha, events, last_xy) in WORLD_GOLDEN.items():
        tr = simulate(seed, CFG)
        assert tr.scenario == scenario
        assert hashlib.sha256("\n".join(tr.coc).encode()).hexdigest()[:16] == coc_sha, f"seed {seed}"
        steps = ";".join(",".join(map(str, np.flatnonzero(tr.events[k]))) for k in EVENT_NAMES)
        assert steps == events, f"seed {seed}"
        np.testing.assert_allclose(tr.xyz[-1, :2], last_xy, atol=2e-3)


def test_one_light_encoding():
    """World, renderer and grammar share LightState: every state has a colour and a CoC word."""
    from flashdrive_train.data.world.coc_grammar import SLOTS

    assert set(LIGHT_COLOURS) == set(LightState)
    assert SLOTS["colour"] == ("green", "yellow", "red")
    assert [s.word for s in LightState] == list(SLOTS["colour"])
    st = SceneState(speed="moderate", light=LightState.YELLOW, light_action="go")
    assert coc_text(st) == "the traffic light ahead is yellow and late so keep going through the intersection"


# ---------------------------------------------------------------------------------------------
# navigation

# seed -> sha256 prefix of everything an 8 s clip held before it had navigation (frames, timestamps,
# poses, CoC), computed with WORLD_VERSION 7's code: the navigation text draws nothing from the world
NO_NAV_CLIP_SHA = {0: "020e6ad6f454b96c", 3: "a86f921cf3137035"}
# seed -> sha256 prefix of the clip's navigation texts (20 s, the default world)
NAV_GOLDEN = {0: "9a069fc009d3a917", 2: "cf298728fe550d1a", 4: "f8074bdb2a7e2d17"}


def _clip_sha(clip: Clip) -> str:
    h = hashlib.sha256()
    h.update(clip.clip_id.encode())
    for cam in sorted(clip.frames):
        h.update(cam.encode())
        h.update(np.ascontiguousarray(clip.frames[cam]).tobytes())
        h.update(np.ascontiguousarray(clip.frame_timestamps[cam]).tobytes())
    for a in (clip.pose_timestamps, clip.xyz, clip.quat):
        h.update(np.ascontiguousarray(a).tobytes())
    h.update("\n".join(f"{t}:{c}" for t, c in sorted(clip.coc.items())).encode())
    return h.hexdigest()[:16]


def test_navigation_leaves_every_other_field_of_a_clip_as_it_was():
    """contract: a clip with navigation equals, field for field and byte for byte, the clip the world
    made before it had navigation; the new field holds one instruction per pose timestamp."""
    cfg = SyntheticWorldConfig(duration_s=8.0)
    for seed, sha in NO_NAV_CLIP_SHA.items():
        clip = generate_clip(seed, cfg)
        assert _clip_sha(clip) == sha, f"seed {seed}"
        assert sorted(clip.nav) == [int(t) for t in clip.pose_timestamps]
    for seed, sha in NAV_GOLDEN.items():
        assert hashlib.sha256("\n".join(simulate(seed, CFG).nav).encode()).hexdigest()[:16] == sha


def test_navigation_is_true_to_the_road(traces):
    """Each instruction names the road's next bend the way it turns: 'Turn'/'Bear' <side> in <d>m
    with the bend <d> m (rounded to 10) ahead, 'Follow the road <side>' inside it, 'Continue
    straight' with no bend within the look-ahead; its words are the tokenizer's."""
    from flashdrive_train.data.world.navigation import LOOKAHEAD_M, NAV_WORDS, bends

    seen = set()
    for tr in traces:
        b = [x for x in bends(tr.road) if abs(x[2]) >= np.radians(15)]
        for s, text in zip(tr.ego_s, tr.nav, strict=True):
            words = text.split()
            assert set(words) <= set(NAV_WORDS) | set(COC_WORDS), text
            nxt = next((x for x in b if x[1] > s), None)
            if words[0] == "Continue":
                assert nxt is None or nxt[0] - s > LOOKAHEAD_M, (tr.seed, s, text)
                seen.add("straight")
                continue
            side = "left" if nxt[2] > 0 else "right"
            if words[0] == "Follow":
                assert nxt[0] <= s and words[-1] == side
            else:
                dist = float(words[-1].removesuffix("m"))
                ahead = nxt[0] - s
                assert words[1] == side and (abs(ahead - dist) <= 5 + 1e-9 or (dist == 10 and ahead < 10))
                assert (words[0] == "Turn") == (abs(nxt[2]) >= np.radians(60))
            seen.add(f"{words[0]} {side}")
    assert {"straight", "Follow left", "Follow right", "Bear left", "Bear right", "Turn right"} <= seen
