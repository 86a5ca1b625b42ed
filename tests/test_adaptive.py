"""Velocity-similarity statistics and the proposed reuse schedule, on velocities built by hand."""

import math

import pytest
import torch

from flashdrive_train.inference.adaptive import AdaptiveSteps, propose_reuse, velocity_stats


def test_stats_on_known_velocities():
    base = torch.tensor([3.0, 4.0])  # norm 5
    steps = [base, base, 2 * base, -base]  # same, doubled, reversed
    v = torch.stack(steps)[None].expand(3, -1, -1)  # three identical draws
    s = velocity_stats(v)
    torch.testing.assert_close(s["cosine"], torch.tensor([1.0, 1.0, -1.0], dtype=torch.float64))
    torch.testing.assert_close(s["rel_diff"], torch.tensor([0.0, 1.0, 1.5], dtype=torch.float64))
    assert s["rel_to"][3, 0].item() == pytest.approx(2.0)  # ||-b - b|| / ||b||
    assert s["rel_to"][2, 1].item() == pytest.approx(1.0)
    assert torch.all(s["rel_to"].diagonal() == 0)


def test_stats_average_over_draws():
    a = torch.tensor([[1.0, 0.0], [0.0, 1.0]])  # orthogonal consecutive velocities: cos 0
    b = torch.tensor([[1.0, 0.0], [1.0, 0.0]])  # identical: cos 1
    s = velocity_stats(torch.stack([a, b]))
    assert s["cosine"].item() == pytest.approx(0.5)
    assert s["rel_diff"].item() == pytest.approx(math.sqrt(2) / 2)


def test_propose_reuse_walks_from_the_last_computed_step():
    # a U-shaped 6-step field: step 1 differs from 0, steps 2-4 stay near 1, step 5 jumps
    rel = torch.full((6, 6), 1.0)
    rel[2, 1], rel[3, 1], rel[4, 1] = 0.01, 0.03, 0.08
    assert propose_reuse(rel, 0.05) == [2, 3]  # step 4 is 0.08 from its anchor (step 1): computed
    assert propose_reuse(rel, 0.1) == [2, 3, 4]
    assert propose_reuse(rel, 0.0) == []
    assert AdaptiveSteps(6, tuple(propose_reuse(rel, 0.1))).schedule() == [False, False, True, True, True, False]
