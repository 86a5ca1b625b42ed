"""Acceleration / curvature statistics of a world, for a preset's ``action_space`` z-scoring.

Fits Alpamayo's unicycle actions (unclamped) to the future of evenly spaced windows of the
synthetic world and prints their mean and std, plus the spread they give under the current preset.

    python scripts/action_stats.py --clips 64 --model tiny
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from flashdrive_train.data.windows import WindowSpec, cut_window, valid_t0_indices
from flashdrive_train.data.world import SyntheticWorldConfig, simulate
from flashdrive_train.model.action_space import UnicycleAccelCurvatureActionSpace
from flashdrive_train.model.presets import load_preset


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--clips", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--stride", type=int, default=7)
    ap.add_argument("--model", default="tiny")
    args = ap.parse_args()
    cfg = load_preset(args.model)
    spec = WindowSpec.from_config(cfg.window)
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("hist_xyz", "hist_rot", "fut_xyz", "fut_rot")}
    for seed in range(args.seed, args.seed + args.clips):
        trace = simulate(seed, SyntheticWorldConfig())  # poses only: no rendering needed
        n = len(trace.t_us)
        row = {
            "clip_id": str(seed),
            "cameras": ["c"],
            "pose_timestamps": trace.t_us,
            "xyz": trace.xyz,
            "quat": trace.quat,
            "coc": [""] * n,
            "frames": np.zeros((n, 1, 1, 1, 3), np.uint8),
            "frame_timestamps": trace.t_us[:, None],
        }
        for i0 in valid_t0_indices(n, spec)[:: args.stride]:
            w = cut_window(row, i0, spec)
            for k in parts:
                parts[k].append(getattr(w, k))
    t = {k: torch.from_numpy(np.stack(v)).float() for k, v in parts.items()}
    space = UnicycleAccelCurvatureActionSpace(cfg.action_space)
    action = space.traj_to_action(t["fut_xyz"], t["fut_rot"], t["hist_xyz"], t["hist_rot"], clamp=False)
    accel, kappa = space.denormalize(action)
    print(f"{len(action)} windows of {args.clips} clips")
    print(f"accel_mean: {accel.mean():.4f}  accel_std: {accel.std():.4f}")
    print(f"curvature_mean: {kappa.mean():.6f}  curvature_std: {kappa.std():.6f}")
    print(
        f"normalised std under preset '{args.model}': accel {action[..., 0].std():.3f}, "
        f"curvature {action[..., 1].std():.3f}"
    )


if __name__ == "__main__":
    main()
