"""Adaptive-step flow matching beyond the paper's fixed schedule: choose the reused steps from measured
velocity similarity.

The paper (Fig. on velocity similarity) observes a U shape: consecutive Euler velocities differ most at
the first and last steps and hardly at all in the middle, which is why steps 3-6 can reuse step 2's
velocity. Here the same curves are measured on held-out windows and a schedule is proposed for a
tolerance: step j reuses the last computed velocity v_a when the mean relative difference
||v_j - v_a|| / ||v_a|| over the measured windows is at most the tolerance.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor


@dataclass(frozen=True)
class AdaptiveSteps:
    """Euler steps and the 0-based steps that reuse the last computed velocity."""

    num_steps: int = 8
    reuse: tuple[int, ...] = (3, 4, 5, 6)

    def schedule(self) -> list[bool]:
        bad = [i for i in self.reuse if not 0 < i < self.num_steps]
        if bad:
            raise ValueError(
                f"adaptive steps: reuse steps {bad} must be in 1..{self.num_steps - 1} "
                "(step 0 has no velocity to reuse)"
            )
        return [i in self.reuse for i in range(self.num_steps)]


def velocity_stats(velocities: Tensor) -> dict[str, Tensor]:
    """velocities [W, N, ...]: the N Euler-step velocities of W draws (windows x samples).

    Returns, each averaged over the W draws:
      cosine [N-1]: cos(v_i, v_{i+1});  rel_diff [N-1]: ||v_{i+1} - v_i|| / ||v_i||;
      rel_to [N, N]: rel_to[j, a] = ||v_j - v_a|| / ||v_a|| (what reusing v_a on step j costs).
    """
    v = velocities.flatten(2).double()  # [W, N, D]
    norm = v.norm(dim=-1)  # [W, N]
    cos = torch.nn.functional.cosine_similarity(v[:, :-1], v[:, 1:], dim=-1)
    diff = (v[:, :, None] - v[:, None, :]).norm(dim=-1)  # [W, N(j), N(a)]
    rel_to = diff / norm[:, None, :].clamp_min(1e-12)
    n = v.shape[1]
    steps = torch.arange(n - 1)
    return {"cosine": cos.mean(0), "rel_diff": rel_to[:, steps + 1, steps].mean(0), "rel_to": rel_to.mean(0)}


def propose_reuse(rel_to: Tensor, tolerance: float) -> list[int]:
    """Greedy schedule from ``velocity_stats(...)["rel_to"]`` [N, N]: walking the steps in order, step j
    (j >= 1) reuses the last computed velocity v_a if rel_to[j, a] <= tolerance, else it is computed and
    becomes the anchor. Returns the 0-based reused steps (``AdaptiveSteps.reuse``)."""
    anchor, reuse = 0, []
    for j in range(1, rel_to.shape[0]):
        if float(rel_to[j, anchor]) <= tolerance:
            reuse.append(j)
        else:
            anchor = j
    return reuse
