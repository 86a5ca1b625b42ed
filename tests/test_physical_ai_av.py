"""PhysicalAI-AV layout round trip: fake clips -> write_dataset -> NVIDIA's devkit -> read_clip.

Codec tolerance (H.264 crf 18, yuv420p, on smooth content): mean abs error < 3 levels, max < 30.
"""

from __future__ import annotations

import io
import socket
import zipfile
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import av
from scipy.spatial.transform import Rotation

from flashdrive_train.data import physical_ai_av as pai
from flashdrive_train.data.clip import Clip

FOUR = (
    "camera_cross_left_120fov",
    "camera_front_wide_120fov",
    "camera_cross_right_120fov",
    "camera_front_tele_30fov",
)
RATES = {"camera_front_wide_120fov": 30}  # the others at 10 Hz: mixed rates, like a real rig and ours
MEAN_TOL, MAX_TOL = 3.0, 30


def fake_clip(clip_id: str, seconds: float = 4.0, cameras=FOUR, seed: int = 0) -> Clip:
    """Smooth moving sinusoids per camera (distinct phase per camera and frame), poses on an arc."""
    h = w = 64
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    frames, stamps = {}, {}
    for k, cam in enumerate(cameras):
        hz = RATES.get(cam, 10)
        n = int(seconds * hz) + 1
        stamps[cam] = (1_000 + k * 700 + np.arange(n) * (1_000_000 // hz)).astype(np.int64)  # off the grid
        phase = 0.3 * np.arange(n)[:, None, None] + k + seed
        frames[cam] = np.stack(
            [
                128 + 60 * np.sin(0.10 * xx + phase),
                128 + 60 * np.cos(0.08 * yy - 0.7 * phase),
                128 + 50 * np.sin(0.05 * (xx + yy) + 0.5 * phase),
            ],
            axis=-1,
        ).astype(np.uint8)
    pose_ts = np.arange(0, int(seconds * 1e6) + 1, 50_000, dtype=np.int64)  # 20 Hz
    s = pose_ts / 1e6
    heading = 8.0 * s / 40.0  # 8 m/s on a 40 m radius
    xyz = np.stack([40 * np.sin(heading), 40 * (1 - np.cos(heading)), 0.02 * s], axis=-1)
    quat = Rotation.from_euler("z", heading[:, None]).as_quat()
    coc = {1_700_000: f"{clip_id}: slow down for the crossing pedestrian"}
    return Clip(clip_id, frames, stamps, pose_ts, xyz, quat, coc)


@pytest.fixture(autouse=True)
def no_network(monkeypatch):
    """The devkit must read local files only: any connection attempt fails the test."""

    def refuse(*args, **kwargs):
        raise AssertionError("network access attempted")

    monkeypatch.setattr(socket.socket, "connect", refuse)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> tuple[Path, dict[str, Clip]]:
    clips = {c.clip_id: c for c in (fake_clip(f"synthetic-{i:03d}", seed=i) for i in range(3))}
    root = tmp_path_factory.mktemp("pai") / "dataset"
    pai.write_dataset(clips.values(), root, clips_per_chunk=2)
    return root, clips


def _member(root: Path, rel: str, name: str) -> bytes:
    with zipfile.ZipFile(root / rel) as zf:
        return zf.read(name)


def test_layout_matches_the_dataset(dataset):
    root, clips = dataset
    uid = pai.dataset_clip_uuid("synthetic-002")
    assert uid == "9f6d9c35-27ca-5352-af44-e6a7258e9fb1"  # uuid5, fixed: stored datasets depend on it
    assert pai.dataset_clip_uuid(uid) == uid  # real clip ids stay as they are
    for rel in (
        "features.csv",
        "clip_index.parquet",
        "metadata/feature_presence.parquet",
        "metadata/sensor_presence.parquet",
        "metadata/data_collection.parquet",
        "calibration/camera_intrinsics/camera_intrinsics.chunk_0001.parquet",
        "calibration/sensor_extrinsics/sensor_extrinsics.chunk_0001.parquet",
        "calibration/vehicle_dimensions/vehicle_dimensions.chunk_0001.parquet",
    ):
        assert (root / rel).is_file(), rel
    index = pd.read_parquet(root / "clip_index.parquet")
    assert index.loc[uid, "chunk"] == 1 and index.loc[uid, pai.ID_COLUMN] == "synthetic-002"
    cam = "camera_front_wide_120fov"
    rel = f"camera/{cam}/{cam}.chunk_0001.zip"
    with zipfile.ZipFile(root / rel) as zf:
        assert sorted(zf.namelist()) == [f"{uid}.{cam}.mp4", f"{uid}.{cam}.timestamps.parquet"]
    stamps = pd.read_parquet(io.BytesIO(_member(root, rel, f"{uid}.{cam}.timestamps.parquet")))
    np.testing.assert_array_equal(stamps["timestamp"], clips["synthetic-002"].frame_timestamps[cam])
    with av.open(io.BytesIO(_member(root, rel, f"{uid}.{cam}.mp4"))) as video:
        assert video.streams.video[0].codec_context.name == "h264"
    ego = pd.read_parquet(
        io.BytesIO(_member(root, "labels/egomotion/egomotion.chunk_0001.zip", f"{uid}.egomotion.parquet"))
    )
    assert list(ego.columns) == "timestamp qx qy qz qw x y z vx vy vz ax ay az curvature".split()
    assert ego["timestamp"].dtype == np.int64
    np.testing.assert_allclose(ego["curvature"].iloc[5:-5], 1 / 40, rtol=1e-3)  # the arc's radius
    assert (root / pai.COC_DIR / "flashdrive_coc.chunk_0001.parquet").is_file()


def test_list_clips_returns_what_was_written(dataset):
    root, clips = dataset
    assert pai.list_clips(root) == list(clips)


def test_poses_round_trip_through_the_devkit(dataset):
    root, clips = dataset
    clip = pai.read_clip(root, "synthetic-001", FOUR)
    src = clips["synthetic-001"]
    assert clip.clip_id == "synthetic-001" and clip.coc == src.coc
    times = clip.pose_timestamps
    assert times[0] == 100_000 and np.all(np.diff(times) == 100_000)  # 10 Hz grid, inside every span
    at = np.searchsorted(src.pose_timestamps, times)
    assert np.array_equal(src.pose_timestamps[at], times)  # grid points are written pose times
    np.testing.assert_allclose(clip.xyz, src.xyz[at], atol=1e-9)
    dots = np.abs(np.sum(clip.quat * src.quat[at], axis=1))  # q and -q are one rotation
    np.testing.assert_allclose(dots, 1.0, atol=1e-9)
    # between written poses the devkit interpolates (spline / slerp): still on the arc
    mid = pai.read_clip(root, "synthetic-001", FOUR[:1], times_us=np.array([1_025_000, 2_975_000]))
    heading = 8.0 * mid.pose_timestamps / 1e6 / 40.0
    np.testing.assert_allclose(mid.xyz[:, 0], 40 * np.sin(heading), atol=1e-4)


def test_frames_within_codec_tolerance_in_requested_camera_order(dataset):
    root, clips = dataset
    order = (
        "camera_front_tele_30fov",
        "camera_cross_right_120fov",
        "camera_cross_left_120fov",
        "camera_front_wide_120fov",
    )
    clip = pai.read_clip(root, "synthetic-000", order)
    src = clips["synthetic-000"]
    assert clip.cameras == order
    for cam in order:
        idx = np.searchsorted(src.frame_timestamps[cam], clip.frame_timestamps[cam], side="right") - 1
        err = np.abs(clip.frames[cam].astype(int) - src.frames[cam][idx].astype(int))
        assert clip.frames[cam].shape == (len(clip.pose_timestamps), 64, 64, 3)
        assert err.mean() < MEAN_TOL and err.max() < MAX_TOL, (cam, err.mean(), err.max())
        np.testing.assert_array_equal(clip.frame_timestamps[cam], clip.pose_timestamps)


def test_frames_are_the_latest_at_or_before_each_time(dataset):
    root, clips = dataset
    src = clips["synthetic-002"]
    cam = "camera_cross_left_120fov"  # 10 Hz, frames at 1_000 + i * 100_000
    ts = src.frame_timestamps[cam]
    times = np.array([ts[3], ts[3] + 1, ts[4] - 1, ts[10] + 50_000, ts[11]], np.int64)
    want = np.array([3, 3, 3, 10, 11])
    clip = pai.read_clip(root, "synthetic-002", [cam], times_us=times)
    got = clip.frames[cam].astype(int)
    for i, j in enumerate(want):
        here = np.abs(got[i] - src.frames[cam][j]).mean()
        after = np.abs(got[i] - src.frames[cam][j + 1]).mean()
        assert here < MEAN_TOL < after, (i, here, after)


def test_devkit_reads_calibration(dataset):
    root, _ = dataset
    ds = pai.open_dataset(root)
    uid = pai.dataset_clip_uuid("synthetic-000")
    lens = ds.get_clip_feature(uid, "camera_intrinsics").camera_models["camera_front_wide_120fov"]
    edge = lens.ray2pixel(np.array([np.sin(np.pi / 3), 0.0, np.cos(np.pi / 3)]))  # 60 deg right
    np.testing.assert_allclose(edge, [64, 32], atol=1e-3)
    pose = ds.get_clip_feature(uid, "sensor_extrinsics").sensor_poses["camera_front_wide_120fov"]
    np.testing.assert_allclose(pose.rotation.apply([0, 0, 1]), [1, 0, 0], atol=1e-9)  # looks forward
    assert ds.get_clip_feature(uid, "vehicle_dimensions").wheelbase > 2


def _replace_member(archive: Path, name: str, data: bytes) -> None:
    with zipfile.ZipFile(archive) as zf:
        members = {n: zf.read(n) for n in zf.namelist()}
    members[name] = data
    with zipfile.ZipFile(archive, "w") as zf:
        for n, d in members.items():
            zf.writestr(n, d)


def _faststart(mp4: bytes, scratch: Path) -> bytes:
    """The same stream with the index (moov) first, as streamable mp4s have it."""
    with (
        av.open(io.BytesIO(mp4)) as src,
        av.open(str(scratch), "w", format="mp4", options={"movflags": "faststart"}) as dst,
    ):
        stream = dst.add_stream_from_template(src.streams.video[0])
        for packet in src.demux(src.streams.video[0]):
            if packet.dts is not None:
                packet.stream = stream
                dst.mux(packet)
    moved = scratch.read_bytes()
    assert moved.find(b"moov") < moved.find(b"mdat")
    return moved


@pytest.fixture(scope="module")
def bad_dataset(tmp_path_factory) -> Path:
    """One clip per chunk, each broken in its own way. A truncated mp4 with its index last does
    not open; one with its index first opens and fails while decoding."""
    partial = fake_clip("partial", 2.0, cameras=FOUR[:3])
    nan_xyz, nan_quat = fake_clip("nan-xyz", 2.0), fake_clip("nan-quat", 2.0)
    nan_xyz.xyz[7, 1] = np.nan
    nan_quat.quat[3] = np.inf
    clips = [
        partial,
        nan_xyz,
        nan_quat,
        fake_clip("truncated", 2.0),
        fake_clip("no-archive", 2.0),
        fake_clip("cut-stream", 2.0),
    ]
    scratch = tmp_path_factory.mktemp("pai_bad")
    root = scratch / "dataset"
    pai.write_dataset(clips, root, clips_per_chunk=1)
    cam, uid = "camera_front_wide_120fov", pai.dataset_clip_uuid("truncated")
    archive = root / f"camera/{cam}/{cam}.chunk_0003.zip"
    mp4 = _member(root, archive.relative_to(root).as_posix(), f"{uid}.{cam}.mp4")
    _replace_member(archive, f"{uid}.{cam}.mp4", mp4[: len(mp4) // 2])
    cam = "camera_cross_left_120fov"
    (root / f"camera/{cam}/{cam}.chunk_0004.zip").unlink()
    cam, uid = "camera_cross_right_120fov", pai.dataset_clip_uuid("cut-stream")
    archive = root / f"camera/{cam}/{cam}.chunk_0005.zip"
    moved = _faststart(
        _member(root, archive.relative_to(root).as_posix(), f"{uid}.{cam}.mp4"), scratch / "faststart.mp4"
    )
    _replace_member(archive, f"{uid}.{cam}.mp4", moved[: len(moved) * 3 // 4])
    return root


@pytest.mark.parametrize(
    ("clip_id", "reason", "named"),
    [
        ("partial", pai.ClipError.MISSING_CAMERA, "camera_front_tele_30fov"),
        ("no-archive", pai.ClipError.MISSING_CAMERA, "camera_cross_left_120fov"),
        ("truncated", pai.ClipError.CORRUPT_VIDEO, "camera_front_wide_120fov"),
        ("cut-stream", pai.ClipError.CORRUPT_VIDEO, "camera_cross_right_120fov"),
        ("nan-xyz", pai.ClipError.NON_FINITE_POSES, ""),
        ("nan-quat", pai.ClipError.NON_FINITE_POSES, ""),
        ("never-written", pai.ClipError.UNKNOWN_CLIP, ""),
    ],
)
def test_bad_clips_raise_clip_error(bad_dataset, clip_id, reason, named):
    with pytest.raises(pai.ClipError) as caught:
        pai.read_clip(bad_dataset, clip_id, FOUR)
    err = caught.value
    assert (err.clip_id, err.reason) == (clip_id, reason)
    assert clip_id in str(err) and named in str(err)


def test_times_outside_the_clip_raise(bad_dataset):
    with pytest.raises(pai.ClipError) as caught:
        pai.read_clip(bad_dataset, "partial", FOUR[:3], times_us=np.array([0, 5_000_000]))
    assert caught.value.reason == pai.ClipError.OUT_OF_RANGE
    # the intact cameras of a partial clip still read
    assert pai.read_clip(bad_dataset, "partial", FOUR[:3]).cameras == FOUR[:3]


def test_hugging_face_cache_layout(tmp_path):
    revision = "0123456789abcdef0123456789abcdef01234567"
    repo = tmp_path / "hub" / pai.REPO_FOLDER
    snapshot = repo / "snapshots" / revision
    pai.write_dataset([fake_clip("cached", 2.0)], snapshot)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(revision)
    for root in (tmp_path, tmp_path / "hub", repo, snapshot):
        assert pai.resolve_root(root) == snapshot
    assert pai._devkit_location(snapshot) == (tmp_path / "hub", revision)  # the real cache, no stand-in
    assert pai.list_clips(tmp_path / "hub") == ["cached"]
    assert pai.read_clip(repo, "cached", FOUR).clip_id == "cached"
    with pytest.raises(FileNotFoundError):
        pai.resolve_root(tmp_path / "nowhere")
