"""Golden values derived by hand from NVIDIA's code (NVlabs/alpamayo, alpamayo1.5), not from ours.

- ``diffusion/flow_matching.py`` ``_euler``: ``time_steps = linspace(0, 1, N+1)``; step i evaluates the
  model at ``t = time_steps[i]`` (the start of the interval) and does ``x += (t[i+1] - t[i]) * v``.
- ``models/alpamayo1_5.py`` ``_build_expert_pos_ids_and_attn_mask``: the expert's positions are
  ``rope_deltas + offset + arange(n)`` on all three mRoPE axes, ``offset`` = index of
  ``<|traj_future_start|>`` + 1, ``rope_deltas`` = max prefix position + 1 - prefix length.
"""

import torch

from flashdrive_train.model.config import DiffusionConfig
from flashdrive_train.model.flow_matching import FlowMatching
from flashdrive_train.model.rope import get_rope_index
from flashdrive_train.model.vla import action_positions


def test_timestep_grid_is_linspace_with_interval_starts():
    fm = FlowMatching(DiffusionConfig(num_inference_steps=4))
    assert fm.time_grid().tolist() == [0.0, 0.25, 0.5, 0.75, 1.0]
    assert fm.time_grid(2).tolist() == [0.0, 0.5, 1.0]
    seen = []

    def v(x, t):
        seen.append(t.flatten().tolist())
        return torch.zeros_like(x)

    fm.sample(v, (2, 3, 2), noise=torch.zeros(2, 3, 2))
    assert seen == [[0.0, 0.0], [0.25, 0.25], [0.5, 0.5], [0.75, 0.75]]  # one t per sample, interval starts


def test_euler_integration_golden():
    fm = FlowMatching(DiffusionConfig(num_inference_steps=4))
    x0 = torch.tensor([[[1.0, -2.0]]])
    # dx/dt = x: Euler gives x0 (1 + 1/4)^4 = 2.44140625 x0 (the exact flow would give e x0)
    out = fm.sample(lambda x, t: x, x0.shape, noise=x0)
    assert torch.equal(out, x0 * 2.44140625)
    # dx/dt = 3 + 8t (x-free): sum over interval starts 0, .25, .5, .75 of 0.25 (3 + 8t) = 3 + 8 * 0.375 = 6
    out = fm.sample(lambda x, t: 3.0 + 8.0 * t.expand_as(x), x0.shape, noise=x0)
    assert torch.equal(out, x0 + 6.0)
    # the default step count is the config's (Alpamayo: 10), with the same rule
    fm10 = FlowMatching(DiffusionConfig())
    out = fm10.sample(lambda x, t: torch.ones_like(x), x0.shape, noise=x0)
    assert torch.allclose(out, x0 + 1.0, atol=1e-6, rtol=0)


def test_action_positions_continue_after_traj_future_start():
    # text text <vs> 4 image tokens (grid 1x4x4, merge 2 -> 2x2) <ve> text <tfs> <one generated token>
    T, VS, IMG, VE, TFS = 7, 1, 2, 3, 4
    ids = torch.tensor([[T, T, VS, IMG, IMG, IMG, IMG, VE, T, TFS, T]])
    pos, _ = get_rope_index(
        ids, torch.tensor([[1, 4, 4]]), image_token_id=IMG, vision_start_token_id=VS, spatial_merge_size=2
    )
    # by hand: text 0, 1, 2; image at 3 + (t, h, w); text resumes at 3 + max(1, 2, 2) = 5
    assert pos[:, 0, :10].tolist() == [
        [0, 1, 2, 3, 3, 3, 3, 5, 6, 7],
        [0, 1, 2, 3, 3, 4, 4, 5, 6, 7],
        [0, 1, 2, 3, 4, 3, 4, 5, 6, 7],
    ]
    # NVIDIA: offset = 9 + 1 = 10; rope_deltas over the 10-token prefix = 7 + 1 - 10 = -2;
    # positions = -2 + 10 + arange(3) = 8, 9, 10 on every axis, whatever was generated after <tfs>
    got = action_positions(pos, torch.tensor([9]), 3)
    assert got.tolist() == [[[8, 9, 10]]] * 3
