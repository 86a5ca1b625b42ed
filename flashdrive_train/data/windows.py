"""Cut one training window at t0 out of a prepared clip row.

A prepared row (one per clip) holds everything on the clip's 10 Hz pose grid: frame i and pose i
belong to the same instant. A window at pose index i0 is then plain slicing:

    history poses  i0-15 … i0      (t0-1.5 s … t0, t0 included)
    frames         i0-3  … i0      (t0-0.3 s … t0, oldest first)
    future poses   i0+1  … i0+64   (t0+0.1 s … t0+6.4 s)

and every pose is re-expressed in the ego frame at t0: p_ego = R_t0ᵀ (p − p_t0), R_ego = R_t0ᵀ R.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from flashdrive_train.model.config import WindowConfig

from ..model.cameras import camera_indices


@dataclass(frozen=True)
class WindowSpec:
    """How many frames and poses one window holds, and the grid step between them."""

    num_frames: int = 4
    num_history_steps: int = 16
    num_future_steps: int = 64
    step_us: int = 100_000

    def __post_init__(self) -> None:
        if min(self.num_frames, self.num_history_steps, self.num_future_steps, self.step_us) < 1:
            raise ValueError(f"window spec: every field must be >= 1, got {self}")

    @classmethod
    def from_config(cls, window_cfg: WindowConfig, step_us: int = 100_000) -> WindowSpec:
        # WindowConfig has no rate: the 10 Hz grid is the dataset's, shared by every preset.
        return cls(
            num_frames=window_cfg.num_frames,
            num_history_steps=window_cfg.num_history_steps,
            num_future_steps=window_cfg.num_future_steps,
            step_us=step_us,
        )

    @property
    def num_past(self) -> int:
        """Poses (or frames) needed strictly before t0."""
        return max(self.num_history_steps, self.num_frames) - 1

    @property
    def min_poses(self) -> int:
        """Shortest clip (in poses) that holds one window."""
        return self.num_past + 1 + self.num_future_steps


@dataclass
class Window:
    """One sample at t0. Poses are float32 in the ego frame at t0; frames are view-major, oldest first."""

    clip_id: str
    t0_us: int
    cameras: tuple[str, ...]
    frames: np.ndarray  # uint8 [n_cam, num_frames, H, W, 3]
    frame_timestamps: np.ndarray  # int64 [n_cam, num_frames], the cameras' own timestamps
    hist_timestamps: np.ndarray  # int64 [num_history_steps], ends at t0
    hist_xyz: np.ndarray  # float32 [num_history_steps, 3]
    hist_rot: np.ndarray  # float32 [num_history_steps, 3, 3]
    fut_timestamps: np.ndarray  # int64 [num_future_steps], starts at t0 + step
    fut_xyz: np.ndarray  # float32 [num_future_steps, 3]
    fut_rot: np.ndarray  # float32 [num_future_steps, 3, 3]
    coc: str  # chain-of-causation text at t0, "" where none
    # Alpamayo 1.5's navigation instruction at t0 (its prompt's <|route_start|>...<|route_end|>), None
    # where the source has none (no route span; "" would give an empty one, as in NVIDIA's helper)
    nav_text: str | None = None

    @property
    def camera_indices(self) -> tuple[int, ...]:
        """Each view's PhysicalAI-AV camera index, as NVIDIA's loader gives ``camera_indices``: what
        Alpamayo 1.5's prompt turns into the camera's display name. Unknown names are an error."""
        return camera_indices(self.cameras)


def _nav_text(value: Any) -> str | None:
    """A stored per-pose instruction: None (a null in the column) stays None."""
    return None if value is None else str(value)


def valid_t0_indices(num_poses: int, spec: WindowSpec) -> range:
    """Pose indices i0 with a full history, all frames and a full future inside the clip."""
    first = spec.num_past
    return range(first, max(first, num_poses - spec.num_future_steps))


def quat_to_matrix(quat: np.ndarray) -> np.ndarray:
    """(qx, qy, qz, qw) [..., 4] -> rotation matrices [..., 3, 3]; normalises first.

    A zero or non-finite quaternion gives NaNs, which the callers' finiteness check reports.
    """
    q = np.asarray(quat, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    x, y, z, w = np.moveaxis(q, -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], axis=-1),
            np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], axis=-1),
            np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=-2,
    )


def cut_window(row: Mapping[str, Any], i0: int, spec: WindowSpec) -> Window:
    """The window at pose index ``i0`` of a prepared row (read ``.with_format("numpy")`` or plain)."""
    clip_id = str(row["clip_id"])
    pose_ts = np.asarray(row["pose_timestamps"], dtype=np.int64)
    n = len(pose_ts)
    if i0 not in valid_t0_indices(n, spec):
        raise ValueError(
            f"clip {clip_id}: i0={i0} has no full window in {n} poses (valid {valid_t0_indices(n, spec)})"
        )
    t0_us = int(pose_ts[i0])
    lo, hi = i0 - spec.num_past, i0 + spec.num_future_steps + 1  # every pose the window touches
    where = f"clip {clip_id} at t0={t0_us} us (i0={i0})"

    # A gap in the grid would silently stretch the trajectory, so the spacing must be exact.
    steps = np.diff(pose_ts[lo:hi])
    if not np.all(steps == spec.step_us):
        bad = int(np.flatnonzero(steps != spec.step_us)[0]) + lo
        raise ValueError(
            f"{where}: pose grid step {int(pose_ts[bad + 1] - pose_ts[bad])} us at index {bad}, "
            f"expected {spec.step_us}"
        )

    xyz = np.asarray(row["xyz"], dtype=np.float64)[lo:hi]
    rot = quat_to_matrix(np.asarray(row["quat"])[lo:hi])
    if not (np.isfinite(xyz).all() and np.isfinite(rot).all()):
        bad_rows = ~(np.isfinite(xyz).all(-1) & np.isfinite(rot).all((-2, -1)))
        raise ValueError(f"{where}: non-finite pose at indices {(np.flatnonzero(bad_rows) + lo).tolist()}")

    # Ego frame at t0: rotate world offsets by R_t0ᵀ (R_t0 is world-from-ego).
    k0 = i0 - lo
    r0_inv = rot[k0].T
    xyz_ego = (xyz - xyz[k0]) @ r0_inv.T
    rot_ego = r0_inv @ rot

    h0 = k0 - spec.num_history_steps + 1
    hist, fut = slice(h0, k0 + 1), slice(k0 + 1, None)
    f0 = i0 - spec.num_frames + 1
    # Stored time-major [N, n_cam, ...]; the prompt wants view-major, oldest first.
    frames = np.asarray(row["frames"][f0 : i0 + 1]).swapaxes(0, 1)  # slice first: frames may decode lazily
    frame_ts = np.asarray(row["frame_timestamps"], dtype=np.int64)[f0 : i0 + 1].swapaxes(0, 1)
    cameras = tuple(str(c) for c in row["cameras"])
    if frames.shape[0] != len(cameras):
        raise ValueError(f"{where}: {frames.shape[0]} camera streams for {len(cameras)} camera names")

    return Window(
        clip_id=clip_id,
        t0_us=t0_us,
        cameras=cameras,
        frames=np.ascontiguousarray(frames, dtype=np.uint8),
        frame_timestamps=np.ascontiguousarray(frame_ts),
        hist_timestamps=pose_ts[lo:hi][hist].copy(),
        hist_xyz=xyz_ego[hist].astype(np.float32),
        hist_rot=rot_ego[hist].astype(np.float32),
        fut_timestamps=pose_ts[lo:hi][fut].copy(),
        fut_xyz=xyz_ego[fut].astype(np.float32),
        fut_rot=rot_ego[fut].astype(np.float32),
        coc=str(row["coc"][i0]),
        nav_text=None if row.get("nav_text") is None else _nav_text(row["nav_text"][i0]),
    )
