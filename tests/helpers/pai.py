"""PhysicalAI-AV-layout fixtures: smooth clips with the real rig's seven cameras, written by
``physical_ai_av_writer`` (not by the reader under test), and the ways real clips go bad."""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import av
import numpy as np
from scipy.spatial.transform import Rotation

from flashdrive_train.data.clip import Clip
from flashdrive_train.data.physical_ai_av_writer import dataset_clip_uuid
from flashdrive_train.model.cameras import CAMERAS

# the front camera at 30 Hz, the others at 10 Hz: mixed rates, like a real rig
RATES = {"camera_front_wide_120fov": 30}


def smooth_clip(clip_id: str, seconds: float = 4.0, cameras=CAMERAS, seed: int = 0, size: int = 64) -> Clip:
    """Smooth moving sinusoids per camera (distinct phase per camera and frame; the codec keeps them
    within a few levels), frames off the 10 Hz grid, poses at 20 Hz on a 40 m arc at 8 m/s."""
    h = w = size
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    frames, stamps = {}, {}
    for k, cam in enumerate(cameras):
        hz = RATES.get(cam, 10)
        n = int(seconds * hz) + 1
        stamps[cam] = (1_000 + k * 700 + np.arange(n) * (1_000_000 // hz)).astype(np.int64)
        phase = 0.3 * np.arange(n)[:, None, None] + k + seed
        frames[cam] = np.stack(
            [
                128 + 60 * np.sin(0.10 * xx + phase),
                128 + 60 * np.cos(0.08 * yy - 0.7 * phase),
                128 + 50 * np.sin(0.05 * (xx + yy) + 0.5 * phase),
            ],
            axis=-1,
        ).astype(np.uint8)
    pose_ts = np.arange(0, int(seconds * 1e6) + 1, 50_000, dtype=np.int64)
    s = pose_ts / 1e6
    heading = 8.0 * s / 40.0
    xyz = np.stack([40 * np.sin(heading), 40 * (1 - np.cos(heading)), 0.02 * s], axis=-1)
    quat = Rotation.from_euler("z", heading[:, None]).as_quat()
    coc = {1_700_000: f"{clip_id}: slow down for the crossing pedestrian"}
    return Clip(clip_id, frames, stamps, pose_ts, xyz, quat, coc)


def member(root: Path, rel: str, name: str) -> bytes:
    with zipfile.ZipFile(root / rel) as zf:
        return zf.read(name)


def replace_member(archive: Path, name: str, data: bytes) -> None:
    with zipfile.ZipFile(archive) as zf:
        members = {n: zf.read(n) for n in zf.namelist()}
    members[name] = data
    with zipfile.ZipFile(archive, "w") as zf:
        for n, d in members.items():
            zf.writestr(n, d)


def video_archive(root: Path, cam: str, chunk: int) -> Path:
    return root / f"camera/{cam}/{cam}.chunk_{chunk:04d}.zip"


def truncate_video(root: Path, clip_id: str, cam: str, chunk: int) -> None:
    """Cut the clip's mp4 in half: its index (written last) is gone, so the container does not open."""
    archive, name = video_archive(root, cam, chunk), f"{dataset_clip_uuid(clip_id)}.{cam}.mp4"
    mp4 = member(root, archive.relative_to(root).as_posix(), name)
    replace_member(archive, name, mp4[: len(mp4) // 2])


def faststart(mp4: bytes, scratch: Path) -> bytes:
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
