"""Trajectory baselines a learned planner is measured against."""

from __future__ import annotations

import torch


def constant_velocity(hist_xyz: torch.Tensor, n: int) -> torch.Tensor:
    """Extrapolate the velocity of the last history step [B, 16, 3] over n future steps."""
    v = hist_xyz[:, -1] - hist_xyz[:, -2]  # per 0.1 s, ego frame at t0
    k = torch.arange(1, n + 1, dtype=v.dtype, device=v.device)
    return hist_xyz[:, -1:, :] + k[None, :, None] * v[:, None, :]
