"""The PhysicalAI-AV on-disk layout, both ways.

`write_dataset` stores `Clip`s exactly as the Hugging Face dataset `nvidia/PhysicalAI-Autonomous-Vehicles`
lays itself out, so NVIDIA's `physical_ai_av` devkit reads the result unchanged; `read_clip` and
`list_clips` read a local copy (plain folder or Hugging Face cache) through that devkit, fully offline.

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
import hashlib
import io
import json
import os
import re
import tempfile
import threading
import uuid
import zipfile
from collections.abc import Iterable, Sequence
from fractions import Fraction
from functools import lru_cache
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pandas as pd

from flashdrive_train.data.clip import Clip, ClipError

if TYPE_CHECKING:  # the devkit is imported lazily so that the writer works without it
    from physical_ai_av import PhysicalAIAVDatasetInterface

REPO_ID = "nvidia/PhysicalAI-Autonomous-Vehicles"
REPO_FOLDER = "datasets--nvidia--PhysicalAI-Autonomous-Vehicles"  # its folder in a Hugging Face cache
CAMERAS = (
    "camera_cross_left_120fov",
    "camera_front_wide_120fov",
    "camera_cross_right_120fov",
    "camera_rear_left_70fov",
    "camera_rear_tele_30fov",
    "camera_rear_right_70fov",
    "camera_front_tele_30fov",
)
EGOMOTION = "egomotion"
CALIBRATIONS = ("camera_intrinsics", "sensor_extrinsics", "vehicle_dimensions")
ID_COLUMN = "flashdrive_clip_id"
COC_DIR = "labels/flashdrive_coc"
GRID_US = 100_000  # default read grid: 10 Hz

# Fixed for good: changing it would rename every clip already written.
_CLIP_NAMESPACE = uuid.uuid5(uuid.NAMESPACE_DNS, "clip-id.flashdrive-train")
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)  # fixed member times keep the archives byte-reproducible


def dataset_clip_uuid(clip_id: str) -> str:
    """The UUID a clip is stored under: the id itself if it already is one, else a uuid5 of it."""
    with contextlib.suppress(ValueError):
        if str(uuid.UUID(clip_id)) == clip_id:  # canonical form only, so the mapping stays one-to-one
            return clip_id
    return str(uuid.uuid5(_CLIP_NAMESPACE, clip_id))


# ----------------------------------------------------------------------------------------------
# Writer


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
    cameras = list(CAMERAS)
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
            cameras += [c for c in clip.cameras if c not in cameras]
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


# ----------------------------------------------------------------------------------------------
# Reader (through NVIDIA's devkit)


def resolve_root(root: str | Path) -> Path:
    """The folder holding features.csv: `root` itself, or the snapshot it names in a Hugging Face
    cache (a hub cache dir, an HF_HOME holding hub/, or the datasets--nvidia--… folder). Of several
    snapshots, the one refs/main points at."""
    root = Path(root).expanduser()
    if (root / "features.csv").is_file():
        return root
    for repo in (root / REPO_FOLDER, root / "hub" / REPO_FOLDER, root):
        snapshots = repo / "snapshots"
        if not snapshots.is_dir():
            continue
        ref = repo / "refs" / "main"
        if ref.is_file() and (snapshots / ref.read_text().strip() / "features.csv").is_file():
            return snapshots / ref.read_text().strip()
        found = sorted(p for p in snapshots.iterdir() if (p / "features.csv").is_file())
        if len(found) == 1:
            return found[0]
        if found:
            raise ValueError(f"{repo} has several snapshots and no refs/main; pass one of {found}")
    raise FileNotFoundError(f"no PhysicalAI-AV dataset (features.csv) at or under {root}")


def open_dataset(root: str | Path) -> PhysicalAIAVDatasetInterface:
    """The devkit's dataset interface on a local copy, cached per folder (and per index file state)."""
    snapshot = resolve_root(root).resolve()
    files = (snapshot / "features.csv", snapshot / "clip_index.parquet")
    return _open_snapshot(str(snapshot), tuple((p.stat().st_mtime_ns, p.stat().st_size) for p in files))


@lru_cache(maxsize=4)
def _open_snapshot(snapshot: str, stamp: tuple) -> PhysicalAIAVDatasetInterface:
    from physical_ai_av import PhysicalAIAVDatasetInterface

    cache_dir, revision = _devkit_location(Path(snapshot))
    with _hub_offline():
        return PhysicalAIAVDatasetInterface(revision, cache_dir=cache_dir, token=False)


def _devkit_location(snapshot: Path) -> tuple[Path, str]:
    """(cache_dir, revision) under which the devkit finds `snapshot` as cached files.

    The devkit only ever reads through huggingface_hub's cache lookup (local_dir is where it would
    download to, not where it looks), so a plain folder gets a stand-in cache: one symlink
    <tmp>/flashdrive_train_pai/datasets--nvidia--…/snapshots/<sha1 of the path> -> the folder."""
    if snapshot.parent.name == "snapshots" and snapshot.parent.parent.name == REPO_FOLDER:
        return snapshot.parent.parent.parent, snapshot.name
    revision = hashlib.sha1(str(snapshot).encode()).hexdigest()  # 40 hex: read as a commit hash
    uid = getattr(os, "getuid", lambda: 0)()
    cache_dir = Path(tempfile.gettempdir()) / f"flashdrive_train_pai_{uid}"
    link = cache_dir / REPO_FOLDER / "snapshots" / revision
    if not (link.is_symlink() and Path(os.readlink(link)) == snapshot):
        link.parent.mkdir(parents=True, exist_ok=True)
        tmp = link.with_name(f"{revision}.{os.getpid()}.{threading.get_ident()}")
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(snapshot, target_is_directory=True)
        os.replace(tmp, link)  # atomic, so concurrent readers never see a half-made link
    return cache_dir, revision


_OFFLINE_LOCK = threading.Lock()


@contextlib.contextmanager
def _hub_offline():
    """huggingface_hub's offline switch, on while the devkit initialises.

    Without it the devkit asks the Hub for files it does not find cached (e.g. splits/default.parquet,
    which older dataset revisions lack); offline, it reads cached files only and fails loudly. The
    switch is a module constant read at import from HF_HUB_OFFLINE, hence set here rather than in
    the environment; the interface remembers it, so later reads stay offline too."""
    import huggingface_hub.constants as hub_constants

    with _OFFLINE_LOCK:
        saved = hub_constants.HF_HUB_OFFLINE
        hub_constants.HF_HUB_OFFLINE = True
        try:
            yield
        finally:
            hub_constants.HF_HUB_OFFLINE = saved


def list_clips(root: str | Path, *, valid_only: bool = True) -> list[str]:
    """Clip ids in clip_index order: our ids for datasets we wrote, the UUIDs for the real one."""
    index = open_dataset(root).clip_index
    if valid_only and "clip_is_valid" in index.columns:
        index = index[index["clip_is_valid"].astype(bool)]
    uuids = index.index.astype(str)
    if ID_COLUMN not in index.columns:
        return list(uuids)
    ours = index[ID_COLUMN]
    return [o if isinstance(o, str) else u for o, u in zip(ours, uuids, strict=True)]


def _our_id(index: pd.DataFrame, clip_uuid: str) -> str:
    if ID_COLUMN in index.columns and isinstance(index.at[clip_uuid, ID_COLUMN], str):
        return index.at[clip_uuid, ID_COLUMN]
    return str(clip_uuid)


def _find_uuid(index: pd.DataFrame, clip_id: str) -> str | None:
    if clip_id in index.index:
        return clip_id
    if ID_COLUMN in index.columns:
        hits = index.index[index[ID_COLUMN] == clip_id]
        if len(hits):
            return str(hits[0])
    return None


def read_clip(
    root: str | Path,
    clip_id: str,
    cameras: Sequence[str],
    times_us: np.ndarray | None = None,
) -> Clip:
    """Read one clip through the devkit, at `times_us` (int64 µs, strictly increasing).

    By default the times are the 10 Hz grid (multiples of 100 ms) over the span that every requested
    camera and the egomotion cover. Each camera yields the latest frame at or before each time, at the
    video's own resolution; poses come from the devkit's egomotion interpolator (cubic spline for
    position, slerp for rotation). Every returned timestamp array equals `times_us`. Raises ClipError
    for an unknown clip, a missing camera, an undecodable video, missing / bad / non-finite egomotion,
    or times outside what the clip covers. `clip_id` may be our id or the dataset UUID.
    """
    if len(set(cameras)) != len(cameras) or not cameras:
        raise ValueError(f"cameras must be non-empty and distinct, got {list(cameras)}")
    snapshot = resolve_root(root)
    ds = open_dataset(snapshot)
    clip_uuid = _find_uuid(ds.clip_index, clip_id)
    if clip_uuid is None:
        raise ClipError(clip_id, ClipError.UNKNOWN_CLIP, f"not in {snapshot}/clip_index.parquet")
    clip_id = _our_id(ds.clip_index, clip_uuid)

    readers: dict[str, Any] = {}  # the devkit's SeekVideoReaders, each holding its mp4 in memory
    try:
        for cam in cameras:
            readers[cam] = _open_camera(ds, clip_uuid, clip_id, cam)
        egomotion = _open_egomotion(ds, clip_uuid, clip_id)
        spans = {cam: (int(r.timestamps[0]), int(r.timestamps[-1])) for cam, r in readers.items()}
        spans[EGOMOTION] = tuple(int(t) for t in egomotion.time_range)
        times = _read_times(clip_id, spans, times_us)

        state = egomotion(times)
        xyz = np.asarray(state.pose.translation, np.float64).reshape(len(times), 3)
        quat = np.asarray(state.pose.rotation.as_quat(), np.float64).reshape(len(times), 4)
        if not (np.isfinite(xyz).all() and np.isfinite(quat).all()):
            raise ClipError(clip_id, ClipError.NON_FINITE_POSES, "interpolated poses are not finite")

        frames = {}
        for cam, reader in readers.items():
            try:
                images, _ = reader.decode_images_from_timestamps(times)
            except Exception as e:  # anything PyAV or the devkit's decode loop throws is the video's fault
                raise ClipError(clip_id, ClipError.CORRUPT_VIDEO, f"{cam}: {type(e).__name__}: {e}") from e
            frames[cam] = images
    finally:
        for reader in readers.values():
            reader.close()
    return Clip(
        clip_id=clip_id,
        frames=frames,
        frame_timestamps={cam: times.copy() for cam in cameras},
        pose_timestamps=times,
        xyz=xyz,
        quat=quat,
        coc=_read_coc(snapshot, int(ds.get_clip_chunk(clip_uuid)), clip_uuid),
    )


def _open_camera(ds: PhysicalAIAVDatasetInterface, clip_uuid: str, clip_id: str, cam: str) -> Any:
    present = ds.feature_presence
    if cam not in ds.features.ALL or (
        cam in present.columns and clip_uuid in present.index and not bool(present.at[clip_uuid, cam])
    ):
        raise ClipError(clip_id, ClipError.MISSING_CAMERA, f"{cam} is not recorded for this clip")
    try:
        return ds.get_clip_feature(clip_uuid, cam)
    except (FileNotFoundError, KeyError) as e:  # chunk archive or its member absent
        raise ClipError(clip_id, ClipError.MISSING_CAMERA, f"{cam}: {type(e).__name__}: {e}") from e
    except Exception as e:  # the container does not open (truncated, garbage) or its timestamps are bad
        raise ClipError(clip_id, ClipError.CORRUPT_VIDEO, f"{cam}: {type(e).__name__}: {e}") from e


def _open_egomotion(ds: PhysicalAIAVDatasetInterface, clip_uuid: str, clip_id: str) -> Any:
    try:
        with np.errstate(invalid="ignore"):  # NaN poses warn deep in scipy; they are reported below
            return ds.get_clip_feature(clip_uuid, EGOMOTION)
    except (FileNotFoundError, KeyError) as e:
        raise ClipError(clip_id, ClipError.MISSING_EGOMOTION, f"{type(e).__name__}: {e}") from e
    except Exception as e:
        # scipy refuses non-finite poses with messages that do not say so; look at the raw table.
        if not _raw_poses_finite(ds, clip_uuid):
            raise ClipError(clip_id, ClipError.NON_FINITE_POSES, "egomotion has non-finite poses") from e
        raise ClipError(clip_id, ClipError.BAD_EGOMOTION, f"{type(e).__name__}: {e}") from e


def _raw_poses_finite(ds: PhysicalAIAVDatasetInterface, clip_uuid: str) -> bool:
    archive = ds.features.get_chunk_feature_filename(ds.get_clip_chunk(clip_uuid), EGOMOTION)
    member = ds.features.get_clip_files_in_zip(clip_uuid, EGOMOTION)[EGOMOTION]
    try:
        with ds.open_file(archive) as f, zipfile.ZipFile(f) as zf:
            table = pd.read_parquet(io.BytesIO(zf.read(member)))
        return bool(np.isfinite(table[["x", "y", "z", "qx", "qy", "qz", "qw"]].to_numpy(np.float64)).all())
    except Exception:
        return True  # unreadable for another reason: let the caller report the original error


def _read_times(clip_id: str, spans: dict[str, tuple[int, int]], times_us: np.ndarray | None) -> np.ndarray:
    lo, hi = max(s[0] for s in spans.values()), min(s[1] for s in spans.values())
    if times_us is None:
        first = -(-lo // GRID_US) * GRID_US  # ceil to the grid
        times = np.arange(first, hi + 1, GRID_US, dtype=np.int64)
        if len(times) == 0:
            raise ClipError(clip_id, ClipError.OUT_OF_RANGE, f"no 10 Hz time common to all of {spans}")
        return times
    times = np.asarray(times_us)
    if times.ndim != 1 or len(times) == 0 or not np.issubdtype(times.dtype, np.integer):
        raise ValueError(f"times_us must be a non-empty 1-D integer array, got {times.dtype} {times.shape}")
    if np.any(np.diff(times) <= 0):
        raise ValueError("times_us must be strictly increasing")
    times = times.astype(np.int64)
    if times[0] < lo or times[-1] > hi:
        raise ClipError(
            clip_id, ClipError.OUT_OF_RANGE, f"times [{times[0]}, {times[-1]}] not all within {spans}"
        )
    return times


def _read_coc(snapshot: Path, chunk: int, clip_uuid: str) -> dict[int, str]:
    """Our CoC side file, read straight from the snapshot (the devkit knows nothing of it)."""
    path = snapshot / COC_DIR / f"flashdrive_coc.chunk_{chunk:04d}.parquet"
    if not path.is_file():
        return {}
    table = pd.read_parquet(path)
    rows = table[table["clip_id"] == clip_uuid]
    return {int(t0): str(text) for t0, text in zip(rows["t0_us"], rows["coc"], strict=True)}
