"""One clip as a prepared dataset row: checked, its frames resampled onto the 10 Hz pose grid, resized
to the model's resolution and stored as lossless PNGs. Prepare's workers call it, one clip each."""

from __future__ import annotations

import io
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from PIL import Image

from ..model.image_processing import resize_frames
from .clip import Clip, ClipError
from .windows import WindowSpec, valid_t0_indices


def _png(frame: np.ndarray) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(frame).save(buf, format="PNG", compress_level=1)  # fast; PNG stays lossless
    return buf.getvalue()


def _on_grid(frames: np.ndarray, frame_ts: np.ndarray, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The latest frame at or before each grid time (the first frame before the video starts), and
    that frame's own timestamp."""
    idx = np.clip(np.searchsorted(frame_ts, grid, side="right") - 1, 0, len(frames) - 1)
    return frames[idx], frame_ts[idx]


def clip_to_row(
    clip: Clip, cameras: Sequence[str], size: tuple[int, int], spec: WindowSpec
) -> dict[str, Any]:
    """Validate a clip and turn it into a dataset row; raises ClipError with a countable reason."""
    missing = [c for c in cameras if c not in clip.frames]
    if missing:
        raise ClipError(clip.clip_id, ClipError.MISSING_CAMERA, f"{missing} not among {list(clip.frames)}")
    if not (np.isfinite(clip.xyz).all() and np.isfinite(clip.quat).all()):
        raise ClipError(clip.clip_id, ClipError.NON_FINITE_POSES, "xyz or quaternion holds NaN/inf")
    grid = np.asarray(clip.pose_timestamps, np.int64)
    if len(valid_t0_indices(len(grid), spec)) == 0:
        raise ClipError(
            clip.clip_id, ClipError.TOO_SHORT, f"{len(grid)} poses; one window needs {spec.min_poses}"
        )
    h, w = size
    per_cam, per_cam_ts = [], []
    for cam in cameras:
        frames, ts = _on_grid(
            np.asarray(clip.frames[cam]), np.asarray(clip.frame_timestamps[cam], np.int64), grid
        )
        if frames.shape[1:3] != (h, w):
            x = torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2)
            frames = np.ascontiguousarray(resize_frames(x, h, w).permute(0, 2, 3, 1).numpy())
        per_cam.append(frames)
        per_cam_ts.append(ts)
    stacked = np.stack(per_cam, axis=1)  # [N, n_cam, H, W, 3]
    return {
        "clip_id": clip.clip_id,
        "cameras": list(cameras),
        "frames": [{"bytes": _png(f), "path": None} for f in stacked.reshape(-1, h, w, 3)],
        "frame_timestamps": np.stack(per_cam_ts, axis=1),
        "pose_timestamps": grid,
        "xyz": np.asarray(clip.xyz, np.float64),
        "quat": np.asarray(clip.quat, np.float64),
        "coc": [clip.coc.get(int(t), "") for t in grid],
        "nav_text": [clip.nav.get(int(t)) for t in grid] if clip.nav else None,
    }
