import math
from collections import Counter

import numpy as np
import pytest
import torch

from flashdrive_train.data.samplers import (
    RolloutBatchSampler,
    RolloutSample,
    eval_windows,
    held_out_split,
)
from flashdrive_train.data.windows import WindowSpec, cut_window, quat_to_matrix, valid_t0_indices
from flashdrive_train.model.config import WindowConfig
from flashdrive_train.model.presets import load_preset

SPEC = WindowSpec()
T_START = 1_700_000_000_000  # arbitrary µs epoch, far from 0 so offsets are really relative
CAMS = ["cam_a", "cam_b", "cam_c", "cam_d"]


def _yaw_quat(yaw):
    yaw = np.asarray(yaw, dtype=np.float64)
    z = np.zeros_like(yaw)
    return np.stack([z, z, np.sin(yaw / 2), np.cos(yaw / 2)], axis=-1)


def _row(n=100, xyz=None, quat=None, clip_id="clip-7"):
    """A prepared row on a 10 Hz grid; frame (i, cam c) is filled with 4*i + c to track ordering."""
    ts = T_START + np.arange(n, dtype=np.int64) * 100_000
    frames = ((4 * np.arange(n)[:, None] + np.arange(4)[None]) % 256).astype(np.uint8)
    frames = np.broadcast_to(frames[:, :, None, None, None], (n, 4, 2, 3, 3)).copy()
    return {
        "clip_id": clip_id,
        "cameras": np.array(CAMS, dtype=object),
        "frames": frames,
        "frame_timestamps": np.repeat(ts[:, None], 4, axis=1) - np.arange(4)[None] * 1000,
        "pose_timestamps": ts,
        "xyz": np.cumsum(np.full((n, 3), 0.5), axis=0) if xyz is None else xyz,
        "quat": _yaw_quat(np.linspace(0, 1, n)) if quat is None else quat,
        "coc": np.array([f"coc {i}" if i % 2 else "" for i in range(n)], dtype=object),
    }


# ---------------------------------------------------------------- windows


def test_window_spec_from_config():
    assert WindowSpec.from_config(WindowConfig()) == WindowSpec(4, 16, 64, 100_000)
    tiny = load_preset("tiny").window
    spec = WindowSpec.from_config(tiny)
    assert (spec.num_frames, spec.num_history_steps, spec.num_future_steps) == (
        tiny.num_frames,
        tiny.num_history_steps,
        tiny.num_future_steps,
    )


def test_windows_carry_each_views_camera_name_and_dataset_index():
    row = _row()
    row["cameras"] = np.array(load_preset("tiny").window.cameras, dtype=object)
    w = cut_window(row, 20, SPEC)
    assert w.cameras == (
        "camera_cross_left_120fov",
        "camera_front_wide_120fov",
        "camera_cross_right_120fov",
        "camera_front_tele_30fov",
    )
    assert w.camera_indices == (0, 1, 2, 6)  # NVIDIA's camera_indices, what Alpamayo 1.5 names in its prompt
    unknown = cut_window(_row(), 20, SPEC)
    with pytest.raises(ValueError, match="cam_a"):
        _ = unknown.camera_indices


def test_valid_t0_indices():
    assert valid_t0_indices(80, SPEC) == range(15, 16)  # 15 before, t0, 64 after
    assert len(valid_t0_indices(79, SPEC)) == 0
    assert len(valid_t0_indices(0, SPEC)) == 0
    assert valid_t0_indices(201, SPEC) == range(15, 137)
    # frames reaching further back than the history moves the first t0
    assert valid_t0_indices(100, WindowSpec(num_frames=20, num_history_steps=16)) == range(19, 36)


def test_window_shapes_and_time_offsets():
    row = _row(120)
    w = cut_window(row, 40, SPEC)
    t0 = T_START + 40 * 100_000
    assert w.clip_id == "clip-7" and w.t0_us == t0 and w.cameras == tuple(CAMS)
    assert w.frames.shape == (4, 4, 2, 3, 3) and w.frames.dtype == np.uint8
    assert w.frame_timestamps.shape == (4, 4) and w.frame_timestamps.dtype == np.int64
    assert w.hist_xyz.shape == (16, 3) and w.hist_rot.shape == (16, 3, 3)
    assert w.fut_xyz.shape == (64, 3) and w.fut_rot.shape == (64, 3, 3)
    for a in (w.hist_xyz, w.hist_rot, w.fut_xyz, w.fut_rot):
        assert a.dtype == np.float32
    np.testing.assert_array_equal(w.hist_timestamps - t0, np.arange(-1_500_000, 1, 100_000))
    np.testing.assert_array_equal(w.fut_timestamps - t0, np.arange(100_000, 6_400_001, 100_000))
    # frames t0-0.3 … t0, oldest first, view-major (camera offsets of the synthetic row: -1000 c µs)
    offsets = np.arange(-300_000, 1, 100_000)[None] - 1000 * np.arange(4)[:, None]
    np.testing.assert_array_equal(w.frame_timestamps - t0, offsets)
    expect = (4 * np.arange(37, 41)[None] + np.arange(4)[:, None]).astype(np.uint8)  # [cam, frame]
    np.testing.assert_array_equal(w.frames[:, :, 0, 0, 0], expect)
    assert w.coc == "" and cut_window(row, 41, SPEC).coc == "coc 41"


def test_neighbouring_windows_share_three_frames():
    row = _row(120)
    a, b = cut_window(row, 30, SPEC), cut_window(row, 31, SPEC)
    np.testing.assert_array_equal(a.frames[:, 1:], b.frames[:, :3])
    assert not np.array_equal(a.frames[:, 0], b.frames[:, 3])


def test_t0_pose_is_origin_and_identity():
    rng = np.random.default_rng(0)
    row = _row(100, xyz=rng.normal(size=(100, 3)) * 100, quat=rng.normal(size=(100, 4)))
    w = cut_window(row, 20, SPEC)
    np.testing.assert_allclose(w.hist_xyz[-1], 0, atol=1e-6)
    np.testing.assert_allclose(w.hist_rot[-1], np.eye(3), atol=1e-6)


def test_ego_frame_pure_translation():
    n = 100
    xyz = np.array([1000.0, -50.0, 3.0]) + np.arange(n)[:, None] * np.array([1.0, 0.0, 0.0])
    quat = np.tile([0.0, 0.0, 0.0, 1.0], (n, 1))
    w = cut_window(_row(n, xyz=xyz, quat=quat), 20, SPEC)
    np.testing.assert_allclose(w.fut_xyz[:, 0], np.arange(1, 65), atol=1e-5)
    np.testing.assert_allclose(w.hist_xyz[:, 0], np.arange(-15, 1), atol=1e-5)
    np.testing.assert_allclose(w.fut_xyz[:, 1:], 0, atol=1e-6)
    np.testing.assert_allclose(w.fut_rot, np.broadcast_to(np.eye(3), (64, 3, 3)), atol=1e-6)


def test_ego_frame_pure_rotation():
    # At t0 the car is at (10, 5, 0) facing world +y (yaw 90°). One step later it is 1 m further along
    # world +y and faces world -x (yaw 180°): in the ego frame, 1 m straight ahead and turned 90° left.
    n, i0 = 100, 20
    xyz = np.zeros((n, 3))
    yaw = np.zeros(n)
    xyz[i0], yaw[i0] = (10.0, 5.0, 0.0), np.pi / 2
    xyz[i0 + 1], yaw[i0 + 1] = (10.0, 6.0, 0.0), np.pi
    xyz[i0 - 1], yaw[i0 - 1] = (12.0, 5.0, 0.0), np.pi / 2  # 2 m to the car's right (world +x)
    w = cut_window(_row(n, xyz=xyz, quat=_yaw_quat(yaw)), i0, SPEC)
    np.testing.assert_allclose(w.fut_xyz[0], [1.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(w.fut_rot[0], [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-6)
    np.testing.assert_allclose(w.hist_xyz[-2], [0.0, -2.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(w.hist_rot[-2], np.eye(3), atol=1e-6)


def test_quat_to_matrix_hand_values():
    s = math.sqrt(0.5)
    cases = {
        (0, 0, 0, 1): np.eye(3),
        (0, 0, s, s): [[0, -1, 0], [1, 0, 0], [0, 0, 1]],  # 90° about z
        (1, 0, 0, 0): [[1, 0, 0], [0, -1, 0], [0, 0, -1]],  # 180° about x
        (0.5, 0.5, 0.5, 0.5): [[0, 0, 1], [1, 0, 0], [0, 1, 0]],  # 120° about (1,1,1): x→y→z→x
        (0, 0, 3, 3): [[0, -1, 0], [1, 0, 0], [0, 0, 1]],  # not unit: normalised first
    }
    for q, r in cases.items():
        np.testing.assert_allclose(quat_to_matrix(np.array(q, dtype=float)), r, atol=1e-12)
    rot = quat_to_matrix(np.random.default_rng(1).normal(size=(50, 4)))
    np.testing.assert_allclose(rot @ rot.swapaxes(-1, -2), np.broadcast_to(np.eye(3), (50, 3, 3)), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-12)


@pytest.mark.parametrize(
    "field, index, value", [("xyz", 25, np.nan), ("quat", 90, np.inf), ("quat", 15, 0.0)]
)
def test_non_finite_pose_raises_naming_clip(field, index, value):
    row = _row(120, clip_id="clip-bad")
    row[field][index] = value
    t0 = T_START + 30 * 100_000
    with pytest.raises(ValueError, match=rf"clip-bad.*t0={t0}.*non-finite pose at indices \[{index}\]"):
        cut_window(row, 30, SPEC)
    cut_window(row, index + 16 if index < 30 else 15, SPEC)  # windows not touching it are fine


def test_grid_gap_and_bad_i0_raise():
    row = _row(120)
    row["pose_timestamps"][50:] += 1
    with pytest.raises(ValueError, match="clip-7.*grid step 100001 us at index 49"):
        cut_window(row, 40, SPEC)
    with pytest.raises(ValueError, match="i0=14 has no full window"):
        cut_window(_row(120), 14, SPEC)
    with pytest.raises(ValueError, match="i0=56 has no full window"):
        cut_window(_row(120), 56, SPEC)


def test_cut_window_from_hf_dataset_row():
    datasets = pytest.importorskip("datasets")
    row = _row(90)
    columns = {k: [v.tolist() if isinstance(v, np.ndarray) else v] for k, v in row.items()}
    ds = datasets.Dataset.from_dict(columns)
    w = cut_window(ds.with_format("numpy")[0], 20, SPEC)
    ref = cut_window(row, 20, SPEC)
    assert w.clip_id == ref.clip_id and w.cameras == ref.cameras and w.coc == ref.coc
    for name in ("frames", "frame_timestamps", "hist_timestamps", "fut_timestamps"):
        np.testing.assert_array_equal(getattr(w, name), getattr(ref, name))
    for name in ("hist_xyz", "hist_rot", "fut_xyz", "fut_rot"):
        np.testing.assert_allclose(getattr(w, name), getattr(ref, name), atol=1e-4)  # float32 storage


# ---------------------------------------------------------------- samplers

POSES = [120, 90, 201, 79, 81, 150, 100, 140]  # 79 poses: no window at all
N_WINDOWS = [len(valid_t0_indices(n, SPEC)) for n in POSES]


def _all(sampler, epoch=0):
    sampler.set_epoch(epoch)
    return list(sampler)


@pytest.mark.parametrize("l_range", [(1, 1), (1, 8), (3, 3), (2, 17)])
def test_sampler_samples_in_range_one_L_per_batch(l_range):
    s = RolloutBatchSampler(POSES, SPEC, batch_size=3, l_range=l_range, seed=5, drop_last=False)
    for epoch in range(3):
        for batch in _all(s, epoch):
            assert len({x.L for x in batch}) == 1
            for x in batch:
                assert isinstance(x, RolloutSample) and l_range[0] <= x.L <= l_range[1]
                valid = valid_t0_indices(POSES[x.clip_index], SPEC)
                assert x.i0s[0] in valid and x.i0s[-1] in valid and len(x.i0s) == x.L
                assert x.clip_index != 3


def test_sampler_L_covers_range_and_clamps_to_short_clips():
    s = RolloutBatchSampler(POSES, SPEC, batch_size=2, l_range=(1, 5), seed=0)
    assert {b[0].L for b in _all(s)} == {1, 2, 3, 4, 5}
    # clip 0 has 2 windows: any batch holding it uses L <= 2, and clips under lo windows are left out
    s = RolloutBatchSampler([81, 300, 300], SPEC, batch_size=2, l_range=(1, 8), seed=0)
    batches = _all(s)
    assert all(b[0].L <= 2 for b in batches if any(x.clip_index == 0 for x in b))
    assert max(b[0].L for b in batches) > 2
    s = RolloutBatchSampler([81, 300], SPEC, batch_size=1, l_range=(3, 4))
    assert {x.clip_index for b in _all(s) for x in b} == {1}


def test_sampler_per_clip_cap_and_full_coverage():
    s = RolloutBatchSampler(POSES, SPEC, batch_size=4, per_clip_cap=5, seed=1, drop_last=False)
    counts = Counter(x.clip_index for b in _all(s) for x in b)
    assert counts == {c: min(5, n) for c, n in enumerate(N_WINDOWS) if n}
    # no cap and L = 1: an epoch is every valid window exactly once
    s = RolloutBatchSampler(POSES, SPEC, batch_size=7, seed=1, drop_last=False)
    seen = sorted((x.clip_index, x.start_i0) for b in _all(s) for x in b)
    assert seen == [(c, i) for c, n in enumerate(POSES) for i in valid_t0_indices(n, SPEC)]


def test_sampler_deterministic_per_seed_and_epoch():
    def make(seed):
        return RolloutBatchSampler(POSES, SPEC, batch_size=4, l_range=(1, 6), per_clip_cap=10, seed=seed)

    assert _all(make(3), 2) == _all(make(3), 2)
    assert _all(make(3), 0) != _all(make(3), 1)
    assert _all(make(3), 0) != _all(make(4), 0)
    s = RolloutBatchSampler(POSES, SPEC, batch_size=4, shuffle=False)
    assert [x.clip_index for b in _all(s) for x in b] == sorted(x.clip_index for b in _all(s) for x in b)


@pytest.mark.parametrize("world_size", [2, 3])
@pytest.mark.parametrize("drop_last", [True, False])
def test_sampler_ranks_disjoint_equal_batches(world_size, drop_last):
    kw = dict(batch_size=5, l_range=(1, 4), per_clip_cap=12, seed=9, world_size=world_size)
    kw["drop_last"] = drop_last
    ranks = [RolloutBatchSampler(POSES, SPEC, rank=r, **kw) for r in range(world_size)]
    per_rank = [_all(s, 1) for s in ranks]
    assert len({len(b) for b in per_rank}) == 1 and len(per_rank[0]) == len(ranks[0])
    epoch = ranks[0].epoch_batches(1)
    got = [tuple(b) for p in per_rank for b in p]
    if drop_last:
        assert len(set(got)) == len(got)  # no batch (hence no sample) on two ranks
        assert all(len(b) == 5 for b in got)
        assert set(got) <= {tuple(b) for b in epoch}
    else:
        assert {tuple(b) for b in epoch} == set(got)  # everything seen; repeats only as padding
        assert len(got) - len(epoch) < world_size


def test_sampler_pads_when_fewer_batches_than_ranks():
    ranks = [RolloutBatchSampler([82], SPEC, 4, world_size=3, rank=r, drop_last=False) for r in range(3)]
    assert [len(_all(s)) for s in ranks] == [1, 1, 1] == [len(s) for s in ranks]
    assert _all(ranks[0]) == _all(ranks[2])


@pytest.mark.parametrize("batch_size", [1, 4, 7])
@pytest.mark.parametrize("world_size", [1, 2, 3])
@pytest.mark.parametrize("drop_last", [True, False])
def test_sampler_len_exact(batch_size, world_size, drop_last):
    for rank in range(world_size):
        s = RolloutBatchSampler(
            POSES,
            SPEC,
            batch_size,
            (1, 3),
            per_clip_cap=9,
            rank=rank,
            world_size=world_size,
            drop_last=drop_last,
        )
        assert len(_all(s, 0)) == len(_all(s, 4)) == len(s)


def test_sampler_resume_yields_exactly_the_rest():
    kw = dict(batch_size=3, l_range=(1, 4), per_clip_cap=8, seed=2, rank=1, world_size=2)
    s = RolloutBatchSampler(POSES, SPEC, **kw)
    s.set_epoch(3)
    full = list(s)
    it = iter(s)
    head = [next(it) for _ in range(4)]
    state = s.state_dict()
    assert state == {"epoch": 3, "batches_yielded": 4}

    r = RolloutBatchSampler(POSES, SPEC, **kw)
    r.load_state_dict(state)
    r.set_epoch(3)  # what the trainer calls at the start of the resumed epoch
    rest = list(r)
    assert head + rest == full
    assert r.state_dict() == {"epoch": 3, "batches_yielded": len(full)}
    assert _all(r, 4) == _all(s, 4)  # the next epoch is whole again


def test_sampler_as_dataloader_batch_sampler():
    class Rollouts(torch.utils.data.Dataset):
        def __getitem__(self, sample):
            return torch.tensor(list(sample))

    s = RolloutBatchSampler(POSES, SPEC, batch_size=4, l_range=(2, 3), per_clip_cap=3)
    batches = list(torch.utils.data.DataLoader(Rollouts(), batch_sampler=s))
    assert len(batches) == len(s)
    assert all(b.shape == (4, 3) and len(set(b[:, 2].tolist())) == 1 for b in batches)


def test_sampler_rejects_impossible_setups():
    with pytest.raises(ValueError, match="no batch"):
        RolloutBatchSampler([79, 80], SPEC, batch_size=2)
    with pytest.raises(ValueError, match="l_range"):
        RolloutBatchSampler(POSES, SPEC, batch_size=2, l_range=(3, 2))
    with pytest.raises(ValueError, match="rank"):
        RolloutBatchSampler(POSES, SPEC, batch_size=2, rank=2, world_size=2)


def test_eval_windows():
    out = eval_windows(POSES, SPEC, stride=10, max_per_clip=4)
    assert out == eval_windows(POSES, SPEC, stride=10, max_per_clip=4)
    counts = Counter(c for c, _ in out)
    assert counts == {c: min(4, math.ceil(n / 10)) for c, n in enumerate(N_WINDOWS) if n}
    assert all(i0 in valid_t0_indices(POSES[c], SPEC) for c, i0 in out)
    assert [i0 for c, i0 in out if c == 2] == [15, 55, 95, 135]  # spread over the clip, ends kept
    assert eval_windows(POSES, SPEC, clip_indices=[4, 0]) == [(4, 15), (4, 16), (0, 15)] + [
        (0, i) for i in range(16, 56)
    ]


def test_eval_windows_with_history_keeps_t0s_that_have_that_many_before_them():
    assert eval_windows(POSES, SPEC, clip_indices=[4, 0], history=3) == [(0, i) for i in range(18, 56)]
    out = eval_windows(POSES, SPEC, stride=10, max_per_clip=4, history=3)
    assert out and all(i0 - 3 in valid_t0_indices(POSES[c], SPEC) for c, i0 in out)
    assert [i0 for c, i0 in out if c == 2][0] == 18


def test_held_out_split_stable_and_nonempty():
    ids = [f"clip-{i:04d}" for i in range(300)]
    train, val = held_out_split(ids, 0.1, seed=0)
    assert sorted(train + val) == list(range(300)) and not set(train) & set(val)
    assert 15 <= len(val) <= 45
    assert held_out_split(ids, 0.1, seed=0) == (train, val)
    more_train, more_val = held_out_split(ids + [f"new-{i}" for i in range(100)], 0.1, seed=0)
    assert [i for i in more_val if i < 300] == val and [i for i in more_train if i < 300] == train
    assert held_out_split(ids, 0.1, seed=1)[1] != val
    for n in (2, 3):
        tr, va = held_out_split(ids[:n], 0.01)
        assert len(va) == 1 and len(tr) == n - 1
    tr, va = held_out_split(ids[:2], 0.99)
    assert len(va) == 1 and len(tr) == 1
    assert held_out_split(ids[:5], 0.0) == ([0, 1, 2, 3, 4], [])
    tr, va = held_out_split(ids[:1], 0.5)
    assert sorted(tr + va) == [0]
