import math

import torch

from flashdrive_train.inference.baselines import constant_velocity
from flashdrive_train.metrics import ade, mean_of_clip_means, min_ade, paired_clip_difference, token_accuracy


def test_ade_is_xy_mean_l2():
    gt = torch.zeros(1, 4, 3)
    pred = torch.tensor([[[3.0, 4.0, 100.0]] * 4])  # z is ignored
    assert ade(pred, gt).item() == 5.0


def test_min_ade_picks_best_sample_and_reports_sample0():
    gt = torch.zeros(2, 3, 3)
    pred = torch.stack([torch.full((2, 3, 3), 2.0), torch.full((2, 3, 3), 1.0)], 1)  # [B, K=2, T, 3]
    best, first = min_ade(pred, gt)
    assert torch.allclose(best, torch.full((2,), 2**0.5)) and torch.allclose(first, torch.full((2,), 8**0.5))


def test_mean_of_clip_means_weights_clips_equally():
    assert mean_of_clip_means([1.0, 1.0, 1.0, 5.0], ["a", "a", "a", "b"]) == 3.0


def test_paired_clip_difference_is_the_clip_mean_gap_with_its_standard_error():
    a, b = [3.0, 5.0, 2.0, 2.0, 10.0], [1.0, 1.0, 1.0, 1.0, 4.0]
    clips = ["x", "x", "y", "y", "z"]
    mean, se = paired_clip_difference(a, b, clips)  # per-clip gaps: x 3, y 1, z 6
    assert math.isclose(mean, 10 / 3) and math.isclose(
        mean, mean_of_clip_means(a, clips) - mean_of_clip_means(b, clips)
    )
    assert math.isclose(se, math.sqrt(((3 - 10 / 3) ** 2 + (1 - 10 / 3) ** 2 + (6 - 10 / 3) ** 2) / 2 / 3))
    assert math.isnan(paired_clip_difference([1.0], [0.0], ["x"])[1])  # one clip: no spread to measure


def test_token_accuracy_is_positional():
    assert token_accuracy([[1, 2, 3]], [[1, 2, 3]]) == 1.0
    assert token_accuracy([[1, 9, 3]], [[1, 2, 3]]) == 2 / 3
    assert token_accuracy([[1, 2]], [[1, 2, 3, 4]]) == 0.5  # missing tokens count as wrong
    assert token_accuracy([[1, 2, 3, 4]], [[1, 2]]) == 0.5  # so do extra ones


def test_constant_velocity_is_exact_on_constant_velocity():
    t = torch.arange(-15, 65, dtype=torch.float32) * 0.1
    path = torch.stack([12.0 * t, -0.5 * t, torch.zeros_like(t)], -1)[None]
    cv = constant_velocity(path[:, :16], 64)
    assert torch.allclose(cv, path[:, 16:], atol=1e-4)
