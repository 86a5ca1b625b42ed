"""PhysicalAI-AV layout round trip: fake clips -> physical_ai_av_writer -> NVIDIA's devkit -> read_clip.

The fixtures carry the real rig's seven cameras; the reader is asked for the four Alpamayo reads.
Codec tolerance (H.264 crf 18, yuv420p, on smooth content): mean abs error < 3 levels, max < 30.
"""

from __future__ import annotations

import io
import socket
import zipfile
from pathlib import Path

import av
import numpy as np
import pandas as pd
import pytest
from helpers.pai import faststart, member, replace_member, smooth_clip, truncate_video

from flashdrive_train.data import physical_ai_av as pai
from flashdrive_train.data import physical_ai_av_writer as writer
from flashdrive_train.data.clip import Clip
from flashdrive_train.model.cameras import CAMERAS, camera_indices

FOUR = (
    "camera_cross_left_120fov",
    "camera_front_wide_120fov",
    "camera_cross_right_120fov",
    "camera_front_tele_30fov",
)
MEAN_TOL, MAX_TOL = 3.0, 30


def fake_clip(clip_id: str, seconds: float = 4.0, cameras=CAMERAS, seed: int = 0) -> Clip:
    return smooth_clip(clip_id, seconds, cameras, seed)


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
    writer.write_dataset(clips.values(), root, clips_per_chunk=2)
    return root, clips


_member = member


def test_layout_matches_the_dataset(dataset):
    root, clips = dataset
    uid = writer.dataset_clip_uuid("synthetic-002")
    assert uid == "9f6d9c35-27ca-5352-af44-e6a7258e9fb1"  # uuid5, fixed: stored datasets depend on it
    assert writer.dataset_clip_uuid(uid) == uid  # real clip ids stay as they are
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
    uid = writer.dataset_clip_uuid("synthetic-000")
    lens = ds.get_clip_feature(uid, "camera_intrinsics").camera_models["camera_front_wide_120fov"]
    edge = lens.ray2pixel(np.array([np.sin(np.pi / 3), 0.0, np.cos(np.pi / 3)]))  # 60 deg right
    np.testing.assert_allclose(edge, [64, 32], atol=1e-3)
    pose = ds.get_clip_feature(uid, "sensor_extrinsics").sensor_poses["camera_front_wide_120fov"]
    np.testing.assert_allclose(pose.rotation.apply([0, 0, 1]), [1, 0, 0], atol=1e-9)  # looks forward
    assert ds.get_clip_feature(uid, "vehicle_dimensions").wheelbase > 2


_replace_member, _faststart = replace_member, faststart


@pytest.fixture(scope="module")
def bad_dataset(tmp_path_factory) -> Path:
    """One clip per chunk, each broken in its own way. A truncated mp4 with its index last does
    not open; one with its index first opens and fails while decoding."""
    partial = fake_clip("partial", 2.0, cameras=[c for c in CAMERAS if c != FOUR[3]])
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
    writer.write_dataset(clips, root, clips_per_chunk=1)
    truncate_video(root, "truncated", "camera_front_wide_120fov", 3)
    cam = "camera_cross_left_120fov"
    (root / f"camera/{cam}/{cam}.chunk_0004.zip").unlink()
    cam, uid = "camera_cross_right_120fov", writer.dataset_clip_uuid("cut-stream")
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
    writer.write_dataset([fake_clip("cached", 2.0)], snapshot)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(revision)
    for root in (tmp_path, tmp_path / "hub", repo, snapshot):
        assert pai.resolve_root(root) == snapshot
    assert pai._devkit_location(snapshot) == (tmp_path / "hub", revision)  # the real cache, no stand-in
    assert pai.list_clips(tmp_path / "hub") == ["cached"]
    assert pai.read_clip(repo, "cached", FOUR).clip_id == "cached"
    with pytest.raises(FileNotFoundError):
        pai.resolve_root(tmp_path / "nowhere")


def test_all_seven_cameras_written_of_which_four_are_read(dataset):
    root, clips = dataset
    features = pd.read_csv(root / "features.csv")
    assert list(features["feature"][features["directory"] == "camera"]) == list(CAMERAS)
    assert len(CAMERAS) == 7 and "camera_rear_tele_30fov" in CAMERAS
    presence = pd.read_parquet(root / "metadata" / "feature_presence.parquet")
    assert presence[list(CAMERAS)].to_numpy().all()
    uid = writer.dataset_clip_uuid("synthetic-000")
    for cam in CAMERAS:
        with zipfile.ZipFile(root / f"camera/{cam}/{cam}.chunk_0000.zip") as zf:
            assert f"{uid}.{cam}.mp4" in zf.namelist(), cam
    ds = pai.open_dataset(root)
    assert set(CAMERAS) <= ds.features.CAMERA.ALL
    rear = ds.get_clip_feature(uid, "camera_rear_tele_30fov")  # the devkit reads the ones we do not use
    written = clips["synthetic-000"].frame_timestamps["camera_rear_tele_30fov"]
    np.testing.assert_array_equal(rear.timestamps, written)
    rear.close()
    assert pai.read_clip(root, "synthetic-000", FOUR).cameras == FOUR


def test_camera_indices_are_nvidias():
    # NVlabs/alpamayo1.5 load_physical_aiavdataset.py camera_name_to_index
    assert camera_indices(FOUR) == (0, 1, 2, 6)
    assert camera_indices(CAMERAS) == tuple(range(7))
    with pytest.raises(ValueError, match="not PhysicalAI-AV cameras.*camera_front_wide_120fov"):
        camera_indices(["camera_front_wide_120fov", "cam_a"])


def test_writer_refuses_cameras_the_dataset_does_not_have(tmp_path):
    clip = fake_clip("odd", 2.0, cameras=("camera_front_wide_120fov", "camera_roof_360fov"))
    with pytest.raises(ValueError, match="camera_roof_360fov"):
        writer.write_dataset([clip], tmp_path / "ds")


def test_a_dataset_without_the_models_cameras_is_refused_naming_the_file(tmp_path):
    from flashdrive_train.data.sources import PhysicalAIAVSource

    no_tele = [c for c in CAMERAS if c != "camera_front_tele_30fov"]
    root = tmp_path / "no_tele"
    writer.write_dataset([fake_clip(f"c{i}", 2.0, cameras=no_tele, seed=i) for i in range(2)], root)
    with pytest.raises(ValueError, match=r"feature_presence\.parquet.*camera_front_tele_30fov"):
        PhysicalAIAVSource(root, FOUR)
    PhysicalAIAVSource(root, FOUR[:3])  # the cameras it has are fine
    features = pd.read_csv(root / "features.csv")
    features[features["feature"] != "camera_front_tele_30fov"].to_csv(root / "features.csv", index=False)
    with pytest.raises(ValueError, match=r"features\.csv: no feature \['camera_front_tele_30fov'\]"):
        pai.check_cameras(root, FOUR)


def test_unknown_clip_ids_are_refused(dataset):
    from flashdrive_train.data.sources import PhysicalAIAVSource

    root, _ = dataset
    with pytest.raises(ValueError, match=r"data\.clip_ids: \['nope'\] not in .*clip_index\.parquet"):
        PhysicalAIAVSource(root, FOUR, clip_ids=["synthetic-000", "nope"])
    uid = writer.dataset_clip_uuid("synthetic-001")
    mixed = [uid, "synthetic-000"]  # the dataset's UUID or our id
    assert PhysicalAIAVSource(root, FOUR, clip_ids=mixed).clip_ids() == mixed


def test_stand_in_cache_is_private(dataset):
    root, _ = dataset
    cache_dir, revision = pai._devkit_location(root.resolve())
    assert cache_dir.stat().st_mode & 0o777 == 0o700 and cache_dir.parent == Path(pai.tempfile.gettempdir())
    link = cache_dir / pai.REPO_FOLDER / "snapshots" / revision
    assert link.is_symlink() and link.resolve() == root.resolve()
