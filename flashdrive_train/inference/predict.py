"""Full (non-streaming) prediction for a batch of windows: decode the CoC, then sample trajectories."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch

from ..data.batch import BatchBuilder
from ..data.windows import Window
from ..model.vla import AlpamayoVLA, UnguidedBranch, action_positions
from .decode import Decoded, decode_coc


@dataclass
class Prediction:
    xyz: torch.Tensor  # [B, K, 64, 3] ego frame at t0
    coc: list[list[int]]  # generated CoC ids per row
    reference_coc: list[list[int]]  # the world's CoC ids per row
    fut_xyz: torch.Tensor  # [B, 64, 3] ground truth
    hist_xyz: torch.Tensor  # [B, 16, 3]
    clip_ids: list[str]


@torch.no_grad()
def sample_poses(
    model: AlpamayoVLA,
    dec: Decoded,
    hist_xyz: torch.Tensor,
    hist_rot: torch.Tensor,
    noise: torch.Tensor,
    num_steps: int | None = None,
    reuse: list[bool] | None = None,
    unguided: UnguidedBranch | None = None,
    guidance_weight: float | None = None,
    temperature: float = 1.0,
) -> tuple[torch.Tensor, torch.Tensor]:
    """([B, K, 64, 3] positions, [B, K, 64, 3, 3] rotations), ego frame at t0, from the expert over a
    decoded cache, one per noise draw ``noise`` [B, K, 64, 2]; the same noise gives the same draw for
    any expert. The rotations are the action space's own (the heading it integrated), which finite
    differences of the positions cannot recover at standstill or in reverse. ``reuse``: the
    adaptive-step schedule (``FlowMatching.sample``); ``unguided``, ``guidance_weight`` and
    ``temperature``: classifier-free guidance and the initial-noise scale (``sample_actions``)."""
    pos = action_positions(dec.cache.positions, dec.traj_future_start, model.n_waypoints)
    xyz, rot = [], []
    for k in range(noise.shape[1]):
        actions = model.sample_actions(
            dec.cache,
            pos,
            dec.visible,
            num_steps=num_steps,
            noise=noise[:, k],
            reuse=reuse,
            unguided=unguided,
            guidance_weight=guidance_weight,
            temperature=temperature,
        )
        p, r = model.action_space.action_to_traj(actions, hist_xyz, hist_rot)
        xyz.append(p)
        rot.append(r)
    return torch.stack(xyz, 1), torch.stack(rot, 1)


def sample_trajectories(
    model: AlpamayoVLA,
    dec: Decoded,
    hist_xyz: torch.Tensor,
    hist_rot: torch.Tensor,
    noise: torch.Tensor,
    num_steps: int | None = None,
    reuse: list[bool] | None = None,
) -> torch.Tensor:
    """The positions of ``sample_poses``: [B, K, 64, 3]."""
    return sample_poses(model, dec, hist_xyz, hist_rot, noise, num_steps, reuse)[0]


@torch.no_grad()
def predict(
    model: AlpamayoVLA,
    builder: BatchBuilder,
    windows: Sequence[Window],
    *,
    num_samples: int = 6,
    num_steps: int | None = None,
    max_new_tokens: int = 48,
    temperature: float = 0.0,
    generator: torch.Generator | None = None,
) -> Prediction:
    """One VLM rollout per window (greedy CoC by default), then ``num_samples`` flow-matching draws."""
    device = next(model.parameters()).device
    batch = builder(windows, with_coc=False).to(device)
    dec = decode_coc(
        model,
        batch,
        max_new_tokens=max_new_tokens,
        temperature=temperature,
        generator=generator,
    )
    # drawn sample-major (sample k's noise for every window, then sample k+1's): the order a seeded
    # evaluation's figures are defined by; on the generator's device, so a CPU-seeded evaluation
    # draws the same noise whichever device the model is on
    on = generator.device if generator is not None else device
    noise = torch.stack(
        [
            torch.randn(len(windows), model.n_waypoints, 2, generator=generator, device=on)
            for _ in range(num_samples)
        ],
        1,
    ).to(device)
    return Prediction(
        xyz=sample_trajectories(model, dec, batch.hist_xyz, batch.hist_rot, noise, num_steps),
        coc=dec.coc,
        reference_coc=[builder.coc_ids(w.coc) for w in windows],
        fut_xyz=batch.fut_xyz,
        hist_xyz=batch.hist_xyz,
        clip_ids=[w.clip_id for w in windows],
    )
