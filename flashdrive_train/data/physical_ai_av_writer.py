"""A writer of the PhysicalAI-AV on-disk layout, for tests and fixtures (the project only reads it).

`write_dataset` stores `Clip`s exactly as the Hugging Face dataset `nvidia/PhysicalAI-Autonomous-Vehicles`
lays itself out, so NVIDIA's `physical_ai_av` devkit (and `physical_ai_av.read_clip`) reads the result
unchanged. The dataset declares the real rig's seven cameras (`model.cameras.CAMERAS`); each clip stores
the ones it carries, and the presence table says which (a clip without one is how the real dataset
shows a missing camera).

Layout written (chunk = index // clips_per_chunk, XXXX = chunk as 4 digits):

    features.csv                      feature, directory, chunk_path, clip_files_in_zip (JSON)
    clip_index.parquet                index clip_id (UUID); chunk, clip_is_valid, flashdrive_clip_id
    metadata/feature_presence.parquet bool per clip and feature (sensor_presence.parquet: same, legacy name)
    metadata/data_collection.parquet  country, month, hour_of_day, platform_class (placeholders)
    camera/<cam>/<cam>.chunk_XXXX.zip <uuid>.<cam>.mp4 (H.264) + <uuid>.<cam>.timestamps.parquet (µs)
    labels/egomotion/egomotion.chunk_XXXX.zip   <uuid>.egomotion.parquet
    calibration/<name>/<name>.chunk_XXXX.parquet  camera_intrinsics, sensor_extrinsics, vehicle_dimensions
    labels/flashdrive_coc/flashdrive_coc.chunk_XXXX.parquet  ours: clip_id, t0_us, coc (absent upstream)

Our clip ids become deterministic UUIDs (uuid5); the original id is kept in clip_index's extra
`flashdrive_clip_id` column, which the devkit ignores. A clip id that already is a UUID is kept as is.
"""

from __future__ import annotations

import contextlib
import io
import json
import re
import uuid
import zipfile
from collections.abc import Iterable, Sequence
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..model.cameras import CAMERAS
from .clip import Clip
from .physical_ai_av import CALIBRATIONS, COC_DIR, EGOMOTION, ID_COLUMN

# Fixed for good: changing it would rename every clip already written.
_CLIP_NAMESPACE = uuid.uuid5(uuid.NAMESPACE_DNS, "clip-id.flashdrive-train")
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)  # fixed member times keep the archives byte-reproducible


def dataset_clip_uuid(clip_id: str) -> str:
    """The UUID a clip is stored under: the id itself if it already is one, else a uuid5 of it."""
    with contextlib.suppress(ValueError):
        if str(uuid.UUID(clip_id)) == clip_id:  # canonical form only, so the mapping stays one-to-one
            return clip_id
    return str(uuid.uuid5(_CLIP_NAMESPACE, clip_id))


def write_dataset(
    clips: Iterable[Clip],
    root: str | Path,
    *,
    clips_per_chunk: int = 100,
    fps: float | None = None,
    crf: int = 18,
) -> dict[str, str]:
    """Write `clips` under `root` in the PhysicalAI-AV layout; returns {clip_id: dataset UUID}.

    `fps` is the nominal rate of the constant-rate mp4s (the devkit maps frame i to pts i/fps; the
    true times live in the timestamps parquets); by default each camera's median frame spacing.
    `crf` is libx264's quality (lower is better, 18 is visually lossless). Values are stored as given;
    bad data (NaN poses, say) is caught by the reader, which is what the prepare job runs.
    Clips stream through one at a time; features.csv is written last, so an interrupted write
    leaves nothing the reader (or the devkit) would take for a dataset.
    """
    if clips_per_chunk < 1:
        raise ValueError(f"clips_per_chunk must be >= 1, got {clips_per_chunk}")
    root = Path(root)
    if (root / "features.csv").exists():
        raise FileExistsError(f"{root} already holds a dataset (features.csv)")
    root.mkdir(parents=True, exist_ok=True)

    ids: dict[str, str] = {}
    taken: set[str] = set()
    chunks: list[int] = []
    cameras_per_clip: list[tuple[str, ...]] = []
    cameras = list(CAMERAS)  # the real rig's seven, whichever a clip carries
    sink: _ChunkSink | None = None
    try:
        for i, clip in enumerate(clips):
            _check_clip(clip)
            clip_uuid = dataset_clip_uuid(clip.clip_id)
            if clip_uuid in taken:
                raise ValueError(f"duplicate clip id {clip.clip_id!r}")
            chunk = i // clips_per_chunk
            if sink is None or sink.chunk != chunk:
                if sink is not None:
                    sink.close()
                sink = _ChunkSink(root, chunk)
            sink.add(clip_uuid, clip, fps, crf)
            ids[clip.clip_id] = clip_uuid
            taken.add(clip_uuid)
            chunks.append(chunk)
            cameras_per_clip.append(clip.cameras)
    finally:
        if sink is not None:
            sink.close()
    if not ids:
        raise ValueError("no clips to write")

    uuids = pd.Index(list(ids.values()), name="clip_id")
    clip_index = pd.DataFrame(
        {"chunk": np.asarray(chunks, np.int64), "clip_is_valid": True, ID_COLUMN: list(ids)}, index=uuids
    )
    clip_index.to_parquet(root / "clip_index.parquet")
    presence = pd.DataFrame(
        {cam: [cam in have for have in cameras_per_clip] for cam in cameras}
        | {name: True for name in (EGOMOTION, *CALIBRATIONS)},
        index=uuids,
    )
    (root / "metadata").mkdir(exist_ok=True)
    presence.to_parquet(root / "metadata" / "feature_presence.parquet")
    presence.to_parquet(root / "metadata" / "sensor_presence.parquet")  # name read by devkits before 26.03
    collection = pd.DataFrame(
        {"country": "unknown", "month": 1, "hour_of_day": 12, "platform_class": "unknown"}, index=uuids
    )
    collection.to_parquet(root / "metadata" / "data_collection.parquet")
    _features_table(cameras).to_csv(root / "features.csv", index=False)  # last: marks the dataset complete
    return ids


def _features_table(cameras: Sequence[str]) -> pd.DataFrame:
    rows = [
        (
            cam,
            "camera",
            f"camera/{cam}/{cam}.chunk_{{chunk_id:04d}}.zip",
            json.dumps(
                {
                    "video": f"{{clip_id}}.{cam}.mp4",
                    "frame_timestamps": f"{{clip_id}}.{cam}.timestamps.parquet",
                }
            ),
        )
        for cam in cameras
    ]
    rows.append(
        (
            EGOMOTION,
            "labels",
            f"labels/{EGOMOTION}/{EGOMOTION}.chunk_{{chunk_id:04d}}.zip",
            json.dumps({EGOMOTION: f"{{clip_id}}.{EGOMOTION}.parquet"}),
        )
    )
    rows += [(name, "calibration", _calibration_path(name, None), None) for name in CALIBRATIONS]
    return pd.DataFrame(rows, columns=["feature", "directory", "chunk_path", "clip_files_in_zip"])


def _calibration_path(name: str, chunk: int | None) -> str:
    template = f"calibration/{name}/{name}.chunk_{{chunk_id:04d}}.parquet"
    return template if chunk is None else template.format(chunk_id=chunk)


def _check_clip(clip: Clip) -> None:
    """Shapes and orderings only: what the layout cannot represent."""

    def fail(msg: str) -> None:
        raise ValueError(f"clip {clip.clip_id}: {msg}")

    if not clip.frames or set(clip.frames) != set(clip.frame_timestamps):
        fail("frames and frame_timestamps must name the same, non-empty set of cameras")
    unknown = [c for c in clip.frames if c not in CAMERAS]
    if unknown:
        fail(f"cameras {unknown} are not among the dataset's {list(CAMERAS)}")
    for cam, frames in clip.frames.items():
        ts = np.asarray(clip.frame_timestamps[cam])
        if frames.dtype != np.uint8 or frames.ndim != 4 or frames.shape[-1] != 3:
            fail(f"{cam} frames must be uint8 [N, H, W, 3], got {frames.dtype} {frames.shape}")
        if frames.shape[1] % 2 or frames.shape[2] % 2:
            fail(f"{cam} frames need even height and width for yuv420p, got {frames.shape[1:3]}")
        if ts.shape != (len(frames),) or len(ts) < 2 or np.any(np.diff(ts) <= 0):
            fail(f"{cam} needs >= 2 strictly increasing timestamps, one per frame")
    m = len(clip.pose_timestamps)
    if clip.xyz.shape != (m, 3) or clip.quat.shape != (m, 4) or m < 2:
        fail(f"poses must be xyz [M, 3] and quat [M, 4] with M >= 2, got {clip.xyz.shape} {clip.quat.shape}")
    if np.any(np.diff(clip.pose_timestamps) <= 0):
        fail("pose timestamps must be strictly increasing")


class _ChunkSink:
    """Everything of one chunk: its zip archives (opened on first use) and its calibration rows."""

    def __init__(self, root: Path, chunk: int) -> None:
        self.root, self.chunk = root, chunk
        self.zips: dict[str, zipfile.ZipFile] = {}
        self.intrinsics: list[dict[str, Any]] = []
        self.extrinsics: list[dict[str, Any]] = []
        self.dimensions: list[dict[str, Any]] = []
        self.coc: list[dict[str, Any]] = []

    def _zip(self, feature: str, directory: str) -> zipfile.ZipFile:
        if feature not in self.zips:
            path = self.root / directory / feature / f"{feature}.chunk_{self.chunk:04d}.zip"
            path.parent.mkdir(parents=True, exist_ok=True)
            self.zips[feature] = zipfile.ZipFile(path, "w", zipfile.ZIP_STORED)
        return self.zips[feature]

    def _put(self, feature: str, directory: str, name: str, data: bytes) -> None:
        self._zip(feature, directory).writestr(zipfile.ZipInfo(name, _ZIP_TIME), data)

    def add(self, clip_uuid: str, clip: Clip, fps: float | None, crf: int) -> None:
        for cam in clip.cameras:
            frames, ts = clip.frames[cam], np.asarray(clip.frame_timestamps[cam], np.int64)
            rate = fps if fps is not None else round(1e6 / float(np.median(np.diff(ts))))
            self._put(cam, "camera", f"{clip_uuid}.{cam}.mp4", encode_mp4(frames, rate, crf=crf))
            self._put(cam, "camera", f"{clip_uuid}.{cam}.timestamps.parquet", _parquet({"timestamp": ts}))
            self.intrinsics.append({"clip_id": clip_uuid, "camera_name": cam} | _intrinsics(cam, frames))
            self.extrinsics.append({"clip_id": clip_uuid, "sensor_name": cam} | _extrinsics(cam))
        self._put(EGOMOTION, "labels", f"{clip_uuid}.{EGOMOTION}.parquet", _parquet(_egomotion_columns(clip)))
        self.dimensions.append({"clip_id": clip_uuid} | _VEHICLE)
        self.coc += [{"clip_id": clip_uuid, "t0_us": int(t0), "coc": c} for t0, c in sorted(clip.coc.items())]

    def close(self) -> None:
        for archive in self.zips.values():
            archive.close()
        tables = {
            "camera_intrinsics": (self.intrinsics, ["clip_id", "camera_name"]),
            "sensor_extrinsics": (self.extrinsics, ["clip_id", "sensor_name"]),
            "vehicle_dimensions": (self.dimensions, ["clip_id"]),
        }
        for name, (rows, index) in tables.items():
            path = self.root / _calibration_path(name, self.chunk)
            path.parent.mkdir(parents=True, exist_ok=True)
            pd.DataFrame(rows).set_index(index).to_parquet(path)
        if self.coc:
            path = self.root / COC_DIR / f"flashdrive_coc.chunk_{self.chunk:04d}.parquet"
            path.parent.mkdir(parents=True, exist_ok=True)
            pd.DataFrame(self.coc).astype({"t0_us": np.int64}).to_parquet(path, index=False)


def encode_mp4(frames: np.ndarray, fps: float, *, crf: int = 18) -> bytes:
    """Constant-rate H.264 (libx264, yuv420p) mp4 of uint8 RGB frames [N, H, W, 3], 1 s GOP."""
    import av  # PyAV, installed with the devkit

    rate = Fraction(fps).limit_denominator(1001)
    buf = io.BytesIO()
    with av.open(buf, "w", format="mp4") as out:
        stream = out.add_stream("libx264", rate=rate)
        stream.width, stream.height, stream.pix_fmt = frames.shape[2], frames.shape[1], "yuv420p"
        # One thread: x264's output depends on its thread count, and the bytes should be reproducible.
        stream.options = {"crf": str(crf), "g": str(max(1, round(rate))), "threads": "1"}
        for frame in frames:
            image = av.VideoFrame.from_ndarray(np.ascontiguousarray(frame), format="rgb24")
            for packet in stream.encode(image):
                out.mux(packet)
        for packet in stream.encode():
            out.mux(packet)
    return buf.getvalue()


def _parquet(columns: dict[str, np.ndarray]) -> bytes:
    buf = io.BytesIO()
    pd.DataFrame(columns).to_parquet(buf, index=False)
    return buf.getvalue()


def _egomotion_columns(clip: Clip) -> dict[str, np.ndarray]:
    """The egomotion parquet's columns; velocity, acceleration (world frame, like the poses) and
    curvature (yaw rate / speed) are finite differences of the poses, since a Clip carries only poses."""
    from scipy.spatial.transform import Rotation

    ts = np.asarray(clip.pose_timestamps, np.int64)
    t_s = (ts - ts[0]) / 1e6
    xyz, quat = np.asarray(clip.xyz, np.float64), np.asarray(clip.quat, np.float64)
    vel = np.gradient(xyz, t_s, axis=0)
    acc = np.gradient(vel, t_s, axis=0)
    with np.errstate(all="ignore"):  # NaN poses are written as given; the reader rejects them
        try:
            yaw = np.unwrap(Rotation.from_quat(quat).as_euler("ZYX")[:, 0])
            yaw_rate = np.gradient(yaw, t_s)
        except ValueError:  # non-finite or zero quaternions
            yaw_rate = np.full(len(ts), np.nan)
        speed = np.linalg.norm(vel[:, :2], axis=1)
        curvature = np.where(speed > 0.1, yaw_rate / np.maximum(speed, 0.1), 0.0)
    cols = {"timestamp": ts}
    cols |= {k: quat[:, i] for i, k in enumerate(("qx", "qy", "qz", "qw"))}
    cols |= {k: xyz[:, i] for i, k in enumerate(("x", "y", "z"))}
    cols |= {k: vel[:, i] for i, k in enumerate(("vx", "vy", "vz"))}
    cols |= {k: acc[:, i] for i, k in enumerate(("ax", "ay", "az"))}
    return cols | {"curvature": curvature}


# Plausible calibration (a Hyperion-like sedan, rig origin at the rear axle, x forward, y left, z up):
# camera -> (yaw in degrees, mount position in metres).
_MOUNTS = {
    "camera_front_wide_120fov": (0.0, (1.8, 0.0, 1.5)),
    "camera_front_tele_30fov": (0.0, (1.8, 0.1, 1.5)),
    "camera_cross_left_120fov": (75.0, (2.6, 0.9, 0.9)),
    "camera_cross_right_120fov": (-75.0, (2.6, -0.9, 0.9)),
    "camera_rear_left_70fov": (140.0, (2.0, 1.0, 1.0)),
    "camera_rear_right_70fov": (-140.0, (2.0, -1.0, 1.0)),
    "camera_rear_tele_30fov": (180.0, (-1.0, 0.0, 1.5)),
}
_VEHICLE = {
    "length": 4.9,
    "width": 1.95,
    "height": 1.5,
    "rear_axle_to_bbox_center": 1.4,
    "wheelbase": 2.95,
    "track_width": 1.65,
}


def _intrinsics(cam: str, frames: np.ndarray) -> dict[str, float]:
    """An ideal f-theta lens whose field of view (from the camera's name) spans the image width."""
    height, width = frames.shape[1:3]
    fov = float(m.group(1)) if (m := re.search(r"_(\d+)fov$", cam)) else 120.0
    f = (width / 2) / np.deg2rad(fov / 2)  # pixels per radian
    row = {"width": width, "height": height, "cx": width / 2, "cy": height / 2}
    row |= {f"fw_poly_{i}": c for i, c in enumerate((0.0, f, 0.0, 0.0, 0.0))}  # angle -> radius
    return row | {f"bw_poly_{i}": c for i, c in enumerate((0.0, 1 / f, 0.0, 0.0, 0.0))}  # radius -> angle


def _extrinsics(cam: str) -> dict[str, float]:
    """Rig-from-camera pose; the camera frame is x right, y down, z along the optical axis."""
    from scipy.spatial.transform import Rotation

    yaw_deg, (x, y, z) = _MOUNTS.get(cam, (0.0, (1.5, 0.0, 1.5)))
    yaw = np.deg2rad(yaw_deg)
    axes = np.array([[np.sin(yaw), -np.cos(yaw), 0.0], [0.0, 0.0, -1.0], [np.cos(yaw), np.sin(yaw), 0.0]])
    qx, qy, qz, qw = Rotation.from_matrix(axes.T).as_quat()
    return {"qx": qx, "qy": qy, "qz": qz, "qw": qw, "x": x, "y": y, "z": z}
