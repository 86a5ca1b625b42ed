"""A driving clip as every source yields it: frames per camera, ego poses, optional CoC texts.

Everything is at the source's own rate and in the world (clip) frame; windows in the ego frame at t0
are cut later by the samplers. Timestamps are int64 microseconds, as in PhysicalAI-AV.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np


@dataclass
class Clip:
    clip_id: str
    # camera name (PhysicalAI-AV feature name, e.g. "camera_front_wide_120fov") -> uint8 [N, H, W, 3] RGB
    frames: dict[str, np.ndarray]
    # camera name -> int64 [N] µs, strictly increasing, one per frame
    frame_timestamps: dict[str, np.ndarray]
    pose_timestamps: np.ndarray  # int64 [M] µs
    xyz: np.ndarray  # float64 [M, 3], metres, world frame (x forward at the start, y left, z up)
    quat: np.ndarray  # float64 [M, 4], (qx, qy, qz, qw) world-from-ego, as egomotion parquets store it
    # chain-of-causation text per t0 (µs); empty when the source has none
    coc: dict[int, str] = field(default_factory=dict)
    # navigation instruction per t0 (µs), Alpamayo 1.5's route text; empty when the source has none
    nav: dict[int, str] = field(default_factory=dict)

    @property
    def cameras(self) -> tuple[str, ...]:
        return tuple(self.frames)

    @property
    def duration_us(self) -> int:
        return int(self.pose_timestamps[-1] - self.pose_timestamps[0])


class ClipError(Exception):
    """A clip that cannot be read; `reason` is a short code the prepare job can count skips by."""

    UNKNOWN_CLIP = "unknown_clip"
    MISSING_CAMERA = "missing_camera"
    CORRUPT_VIDEO = "corrupt_video"
    MISSING_EGOMOTION = "missing_egomotion"
    NON_FINITE_POSES = "non_finite_poses"
    BAD_EGOMOTION = "bad_egomotion"
    OUT_OF_RANGE = "out_of_range"
    TOO_SHORT = "too_short"  # fewer poses than one window needs
    WORKER_DIED = "worker_died"  # the process loading it died (a signal, a crash in a decoder)

    def __init__(self, clip_id: str, reason: str, detail: str = "") -> None:
        self.clip_id, self.reason, self.detail = clip_id, reason, detail
        super().__init__(f"clip {clip_id}: {reason}" + (f": {detail}" if detail else ""))

    def __reduce__(self) -> tuple:
        # Exception pickles as cls(*self.args), i.e. with the message alone; prepare's worker
        # processes send ClipErrors back to the parent, which must rebuild them whole.
        return type(self), (self.clip_id, self.reason, self.detail)


class ClipSource(Protocol):
    """Where clips come from; ``describe`` is what the prepared fingerprint hashes (with the clip ids),
    so it must name every setting of the source that changes what ``load`` returns."""

    def clip_ids(self) -> list[str]: ...

    def load(self, clip_id: str) -> Clip: ...

    def describe(self) -> dict[str, Any]: ...
