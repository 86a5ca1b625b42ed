"""The AlpaSim driver plugin: AlpaSim-shaped inputs in, the engine's own trajectory out, one streaming
state per simulation session; AlpaSim's interface types come from a test double (tests/helpers)."""

import asyncio
import copy
import importlib
import math
import sys
import tomllib
import types
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import alpasim_api as api
from helpers.exports import write_drafter, write_overlay
from helpers.models import make_model

from flashdrive_train.data.windows import Window
from flashdrive_train.data.world.tokenizer import build_tiny_tokenizer
from flashdrive_train.inference.adaptive import AdaptiveSteps
from flashdrive_train.inference.engine import Engine, EngineConfig, Switches
from flashdrive_train.integrations.alpasim.convert import ego_history
from flashdrive_train.integrations.alpasim.driver import (
    flow_noise,
    headings_from_rotations,
    load_settings,
    model_class,
)
from flashdrive_train.integrations.alpasim.serve import session_aware
from flashdrive_train.model import Base, save_vla
from flashdrive_train.model.drafter import Drafter, drafter_config_for
from flashdrive_train.model.init import init_weights

STEP_US, HIST, FRAMES, CALLS, MAX_NEW = 100_000, 16, 4, 3, 8
ROOT = Path(__file__).resolve().parents[1]
PLUGIN = "flashdrive_train.integrations.alpasim.plugin"
SWITCHES = {"streaming": True, "speculative": True, "adaptive_steps": True, "fused": True}


def quat_of_yaw(yaw: float) -> api.Quat:
    return api.Quat(w=math.cos(yaw / 2), x=0.0, y=0.0, z=math.sin(yaw / 2))


def world_drive(seed: int, n: int):
    """A car's rig poses in AlpaSim's local frame on a curve, 20 Hz (AlpaSim's egomotion need not be on
    the model's 10 Hz grid): (timestamps, xyz [n, 3], yaw [n]) from t = 1 s on."""
    rng = np.random.default_rng(seed)
    ts = 1_000_000 + 50_000 * np.arange(n, dtype=np.int64)
    yaw = 0.7 + np.cumsum(rng.uniform(-0.03, 0.05, n))
    speed = rng.uniform(4.0, 8.0)
    step = speed * 0.05 * np.stack([np.cos(yaw), np.sin(yaw)], -1)
    xy = np.array([120.0, -35.0]) + np.cumsum(step, 0)  # away from the origin, as a map's local frame
    z = 2.0 + 0.01 * np.arange(n)
    return ts, np.column_stack([xy, z]), yaw


def alpasim_inputs(seed: int, calls: int, frame_shape: tuple[int, int], cameras, session_seed: int):
    """What AlpaSim's driver sends a session on ``calls`` successive drive calls (10 Hz): the
    ``PoseAtTime`` history so far, each camera's newest 4 frames (dict in a shuffled camera order)."""
    n = 2 * (HIST - 1 + calls) + 1
    ts, xyz, yaw = world_drive(seed, n)
    poses = [
        api.PoseAtTime(api.Pose(api.Vec3(*map(float, p)), quat_of_yaw(float(a))), int(t))
        for t, p, a in zip(ts, xyz, yaw, strict=True)
    ]
    rng = np.random.default_rng(seed + 100)
    video = {c: rng.integers(0, 256, (FRAMES - 1 + calls, *frame_shape, 3), dtype=np.uint8) for c in cameras}
    order = list(reversed(cameras))
    inputs = []
    for k in range(calls):
        t0_index = 2 * (HIST - 1 + k)  # poses run to the newest frame's time
        t0 = int(ts[t0_index])
        frames_ts = [t0 - STEP_US * (FRAMES - 1 - f) for f in range(FRAMES)]
        images = {c: [api.CameraFrame(frames_ts[f], video[c][k + f]) for f in range(FRAMES)] for c in order}
        inputs.append(
            api.PredictionInput(
                camera_images=images,
                command=api.DriveCommand.STRAIGHT,
                speed=8.0,
                acceleration=0.0,
                ego_pose_history=poses[: t0_index + 1],
                inference_seed=session_seed + k,
            )
        )
    return inputs


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """A tiny base with a streaming_ft overlay and a drafter, the plugin's settings file, and the
    plugin model built by ``from_config`` as AlpaSim's driver calls it."""
    root = tmp_path_factory.mktemp("alpasim")
    model = make_model(layers=2)
    for part in (model.expert, model.action_in_proj, model.action_out_proj):
        init_weights(part)
    save_vla(model, root / "base")
    build_tiny_tokenizer(model.cfg).save(str(root / "base" / "tokenizer.json"))
    tuned = copy.deepcopy(model)
    torch.nn.init.normal_(tuned.action_out_proj.weight, std=0.02)
    write_overlay(tuned, root / "base", root / "ft")
    torch.manual_seed(1)
    drafter = Drafter(drafter_config_for(model.cfg, block_size=4)).eval()
    write_drafter(drafter, root / "base", root / "dft")
    settings = root / "flashdrive_driver.yaml"
    settings.write_text(
        f"base: {root / 'base'}\nstreaming_ft: {root / 'ft'}\ndrafter: {root / 'dft'}\ndtype: float32\n"
        f"switches: {SWITCHES}\nengine: {{max_new_tokens: {MAX_NEW}}}\n".replace("True", "true")
    )
    cameras = list(model.cfg.window.cameras)
    cfg = api.ModelConfig(model_type="flashdrive", checkpoint_path=str(settings), device="cpu")
    plugin = model_class(api).from_config(cfg, torch.device("cpu"), cameras, FRAMES, 10)
    shape = (model.cfg.window.image_height, model.cfg.window.image_width)
    return root, plugin, cameras, shape


def reference_engine(root) -> Engine:
    """The engine as eval builds a row's, independently of the plugin's builder."""
    base = Base.resolve(root / "base").check()
    return Engine.load(
        base,
        Switches(**SWITCHES),
        EngineConfig(max_new_tokens=MAX_NEW, adaptive=AdaptiveSteps(num_steps=8, reuse=(3, 4, 5, 6))),
        streaming_ft=base.check_overlay(root / "ft"),
        drafter=base.check_drafter(root / "dft"),
        dtype="float32",
    )


def engine_window(x: api.PredictionInput, cameras) -> Window:
    """The engine's window of one AlpaSim input, built here: views in the model's camera order, oldest
    frame first, t0 the newest frame, the history from ``ego_history`` (its own test below)."""
    frames = np.stack([np.stack([f.image for f in x.camera_images[c]]) for c in cameras])
    stamps = np.array([[f.timestamp_us for f in x.camera_images[c]] for c in cameras])
    t0 = int(stamps.max())
    hist_ts, hist_xyz, hist_rot = ego_history(x.ego_pose_history, t0, HIST, STEP_US)
    return Window(
        clip_id="ref",
        t0_us=t0,
        cameras=tuple(cameras),
        frames=frames,
        frame_timestamps=stamps,
        hist_timestamps=hist_ts,
        hist_xyz=hist_xyz,
        hist_rot=hist_rot,
        fut_timestamps=np.zeros(64, np.int64),
        fut_xyz=np.zeros((64, 3), np.float32),
        fut_rot=np.broadcast_to(np.eye(3, dtype=np.float32), (64, 3, 3)).copy(),
        coc="",
    )


def test_ego_history_is_alpamayos_rig_frame_at_t0():
    """contract: AlpaSim's local-frame poses become the ego frame at the newest frame's time: positions
    R_t0ᵀ (p - p_t0), rotations R_t0ᵀ R, x forward and y left, at t0 - k * 0.1 s, poses between grid
    times interpolated (lerp, slerp)."""
    ts, xyz, yaw = world_drive(0, 40)
    poses = [
        api.PoseAtTime(api.Pose(api.Vec3(*map(float, p)), quat_of_yaw(float(a))), int(t))
        for t, p, a in zip(ts, xyz, yaw, strict=True)
    ]
    t0 = int(ts[-1]) - 25_000  # between two poses: interpolated
    hist_ts, hxyz, hrot = ego_history(poses, t0, HIST, STEP_US)
    assert hist_ts[-1] == t0 and np.all(np.diff(hist_ts) == STEP_US)
    p32 = np.array([[p.pose.vec.x, p.pose.vec.y, p.pose.vec.z] for p in poses])
    a32 = np.array([2 * math.atan2(p.pose.quat.z, p.pose.quat.w) for p in poses])
    p = np.stack([np.interp(hist_ts, ts, p32[:, i]) for i in range(3)], -1)
    a = np.interp(hist_ts, ts, a32)
    c, s = math.cos(a[-1]), math.sin(a[-1])
    want = (p - p[-1]) @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])  # rows: R_t0ᵀ (p - p_t0)
    np.testing.assert_allclose(hxyz, want, atol=2e-5)
    np.testing.assert_allclose(hxyz[-1], 0.0, atol=0)
    assert hxyz[0, 0] < -5  # the car came from behind: x is forward
    np.testing.assert_allclose(np.arctan2(hrot[:, 1, 0], hrot[:, 0, 0]), a - a[-1], atol=1e-5)
    with pytest.raises(ValueError, match=r"spans .* the engine needs"):
        ego_history(poses[-5:], t0, HIST, STEP_US)
    poses[3].pose.quat = api.Quat()  # all zeros: no rotation
    with pytest.raises(ValueError, match=rf"non-unit quaternion at \[{ts[3]}\] us"):
        ego_history(poses, t0, HIST, STEP_US)


@pytest.mark.parametrize("v0,accel", [(0.0, -0.05), (-0.3, 0.0)], ids=["standstill", "reverse_creep"])
def test_headings_are_the_action_spaces_at_standstill_and_in_reverse(v0, accel):
    """contract: the driver's headings are the yaw of the action space's own rotations: a car at rest
    that rolls back a few millimetres, or creeps in reverse, keeps facing forward (headings near 0,
    turning by the curvature), where AlpaSim's finite differences of the waypoints turn it by pi."""
    space = make_model(layers=1).action_space
    n = space.cfg.n_waypoints
    kappa = torch.full((1, n), 0.01)
    actions = space.normalize(torch.full((1, n), accel), kappa)
    hist_xyz = torch.zeros(1, 16, 3)
    hist_rot = torch.eye(3).expand(1, 16, 3, 3)
    xyz, rot = space.action_to_traj(actions, hist_xyz, hist_rot, v0=torch.tensor([v0]))
    headings = headings_from_rotations(rot[0])
    assert headings.shape == (n,) and np.abs(headings).max() < 0.05
    assert np.all(np.diff(xyz[0, :, 0].double().numpy()) < 0)  # it does move backwards
    finite = api.BaseTrajectoryModel._compute_headings_from_trajectory(xyz[0, :, :2].double().numpy())
    assert np.abs(np.abs(finite) - math.pi).max() < 0.05  # finite differences: facing backwards


def test_plugin_predict_equals_the_engine_per_session(served):
    """contract: predict on AlpaSim-shaped inputs (cameras in any dict order, 20 Hz local-frame poses)
    returns, over successive calls of two interleaved sessions batched as AlpaSim's worker batches
    them, exactly the trajectory and CoC of the engine stepping each session's windows alone (its
    streaming state kept per session); a session ended, or fed frames that do not follow its last
    call's, starts over with a full prefill."""
    root, plugin, cameras, shape = served
    sessions = {
        "a": alpasim_inputs(1, CALLS, shape, cameras, session_seed=10),
        "b": alpasim_inputs(2, CALLS, shape, cameras, session_seed=50),
    }
    got = {s: [] for s in sessions}
    for k in range(CALLS):
        with plugin.sessions(["a", "b"]):
            out = plugin.predict_batch([sessions["a"][k], sessions["b"][k]])
        got["a"].append(out[0])
        got["b"].append(out[1])
    assert plugin.driver.sessions == ["a", "b"]

    ref = reference_engine(root)
    for s, inputs in sessions.items():
        ref.reset()
        for k, x in enumerate(inputs):
            step = ref.step(engine_window(x, cameras), flow_noise(x.inference_seed, 1, ref.model.n_waypoints))
            pred = got[s][k]
            assert isinstance(pred, api.ModelPrediction) and pred.trajectory_xy.shape == (64, 2)
            np.testing.assert_array_equal(pred.trajectory_xy, step.xyz[0, :, :2].double().numpy())
            assert step.rot.shape == (1, 64, 3, 3)
            np.testing.assert_array_equal(pred.headings, headings_from_rotations(step.rot[0]))
            assert pred.reasoning_text == ref.builder.prompts.tok.decode(step.coc)
    assert (
        ref.session().steps == CALLS
    )  # the reference streamed too: the plugin's later calls were streaming steps

    plugin.end_session("a")
    assert plugin.driver.sessions == ["b"]
    with plugin.sessions(["a"]):
        (again,) = plugin.predict_batch([sessions["a"][1]])  # a new session "a": a full prefill
    ref.reset()
    x = sessions["a"][1]
    first = ref.step(engine_window(x, cameras), flow_noise(x.inference_seed, 1, 64))
    np.testing.assert_array_equal(again.trajectory_xy, first.xyz[0, :, :2].double().numpy())
    assert not np.array_equal(again.trajectory_xy, got["a"][1].trajectory_xy)  # not the streamed one
    with plugin.sessions(["b"]):  # frames that do not follow b's last call: a full prefill, not a stale cache
        (back,) = plugin.predict_batch([sessions["b"][0]])
    np.testing.assert_array_equal(back.trajectory_xy, got["b"][0].trajectory_xy)


def test_bad_alpasim_inputs_are_named(served):
    """contract: a streaming engine called without AlpaSim's session id, a wrong frame count or a
    short pose history is AlpaSim's ModelInputValidationError naming what was expected; wrong cameras
    are refused at load."""
    root, plugin, cameras, shape = served
    x = alpasim_inputs(3, 1, shape, cameras, session_seed=0)[0]
    with pytest.raises(api.ModelInputValidationError, match="session id.*serve"):
        plugin.predict(x)
    short = copy.copy(x)
    short.camera_images = {c: f[1:] for c, f in x.camera_images.items()}
    with pytest.raises(api.ModelInputValidationError, match="3 frames; the engine's model takes 4"):
        with plugin.sessions(["z"]):
            plugin.predict_batch([short])
    stale = copy.copy(x)
    stale.ego_pose_history = x.ego_pose_history[-3:]
    with pytest.raises(api.ModelInputValidationError, match="ego_pose_history spans"):
        with plugin.sessions(["z"]):
            plugin.predict_batch([stale])
    with pytest.raises(ValueError, match="use_cameras=.*takes the cameras"):
        type(plugin)(plugin.driver, cameras[:2], FRAMES)
    bad = root / "bad.yaml"
    bad.write_text(f"base: {root / 'base'}\nswitches: {{streaming: true}}\n")
    with pytest.raises(ValueError, match="bad.yaml: switches.streaming=true needs streaming_ft"):
        load_settings(bad)
    bad.write_text(f"base: {root / 'base'}\nengin: {{}}\n")
    with pytest.raises(ValueError, match="bad.yaml: .*engin"):
        load_settings(bad)


def test_plugin_module_subclasses_alpasims_own_base(monkeypatch):
    """contract: the entry-point module takes BaseTrajectoryModel and ModelPrediction from
    ``alpasim_driver.models.base`` (here the double, injected), and the package imports without it."""
    assert "alpasim_driver" not in sys.modules  # flashdrive_train and these tests imported without it
    pkg, models = types.ModuleType("alpasim_driver"), types.ModuleType("alpasim_driver.models")
    models.base = api
    monkeypatch.setitem(sys.modules, "alpasim_driver", pkg)
    monkeypatch.setitem(sys.modules, "alpasim_driver.models", models)
    monkeypatch.setitem(sys.modules, "alpasim_driver.models.base", api)
    assert PLUGIN not in sys.modules
    entry = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["entry-points"]["alpasim.models"]
    module, name = entry["flashdrive"].split(":")  # what AlpaSim's registry loads for model_type: flashdrive
    assert module == PLUGIN
    try:
        plugin = importlib.import_module(module)
        assert getattr(plugin, name) is plugin.FlashDriveModel
        assert issubclass(plugin.FlashDriveModel, api.BaseTrajectoryModel)
        assert not plugin.FlashDriveModel.__abstractmethods__
    finally:
        sys.modules.pop(PLUGIN, None)  # built over the double: no later import may find it
        vars(sys.modules[PLUGIN.rsplit(".", 1)[0]]).pop("plugin", None)


def test_served_driver_hands_session_ids_to_the_model():
    """contract: the wrapped AlpaSim service runs each batch inside model.sessions(its jobs' session
    ids) and ends the model's session when AlpaSim closes it."""
    seen = []

    class Model:
        def __init__(self):
            self.ids, self.ended = None, []

        @property
        def sessions(self):
            model = self

            class Ctx:
                def __init__(self, ids):
                    self.ids = ids

                def __enter__(self):
                    model.ids = self.ids

                def __exit__(self, *exc):
                    model.ids = None

            return Ctx

        def predict_batch(self, inputs):
            seen.append(list(self.ids))
            return inputs

        def end_session(self, uuid):
            self.ended.append(uuid)

    class Service:  # AlpaSim's EgoDriverService, as far as the wrapper touches it (main.py)
        def __init__(self):
            self._model, self.closed = Model(), []

        def _run_batch(self, batch):
            return self._model.predict_batch([j.session_id for j in batch])

        async def close_session(self, request, context):
            self.closed.append(request.session_uuid)

    service = session_aware(Service)()
    job = types.SimpleNamespace
    assert service._run_batch([job(session_id="s1"), job(session_id="s2")]) == ["s1", "s2"]
    assert seen == [["s1", "s2"]] and service._model.ids is None
    asyncio.run(service.close_session(types.SimpleNamespace(session_uuid="s1"), None))
    assert service.closed == ["s1"] and service._model.ended == ["s1"]


def test_sessions_keep_static_caches_from_one_pool(served):
    """Every session streams into static buffers allocated before its first forward (CUDA graphs
    replay over them), and a session started after one ended takes over the ended one's buffers."""
    root, plugin, cameras, shape = served
    engine = plugin.driver.engine
    inputs = {s: alpasim_inputs(7 + i, 2, shape, cameras, session_seed=90 + i) for i, s in enumerate("pq")}
    for k in range(2):
        with plugin.sessions(["p", "q"]):
            plugin.predict_batch([inputs["p"][k], inputs["q"][k]])
    states = {s: engine.session(s).state for s in "pq"}
    assert all(st.static and st.pool is engine._pool for st in states.values())
    held = {s: [t.data_ptr() for t in states[s].cache.keys] for s in "pq"}
    assert held["p"] != held["q"]  # live sessions never share a cache
    plugin.end_session("p")
    assert "p" not in engine.sessions and len(engine._pool) >= 1
    with plugin.sessions(["r"]):
        plugin.predict_batch([inputs["p"][0]])
    assert [t.data_ptr() for t in engine.session("r").state.cache.keys] == held["p"]
    plugin.end_session("q")
    plugin.end_session("r")


def test_a_guidance_row_is_refused_as_alpasim_gives_no_navigation():
    """AlpaSim's Alpamayo wrappers pass no navigation text (the route command is encoded as None), so
    a guidance row has no route span to guide with: refused at start, before any weight is read."""
    from flashdrive_train.integrations.alpasim.driver import DriverSettings, build_engine

    settings = DriverSettings(
        base="/nonexistent", backbone=None, dtype=None, streaming_ft=None, drafter=None,
        switches={"guidance": True}, num_samples=1,
    )  # fmt: skip
    with pytest.raises(ValueError, match=r"switches.guidance=true: AlpaSim gives Alpamayo no navigation"):
        build_engine(settings, "cpu")
