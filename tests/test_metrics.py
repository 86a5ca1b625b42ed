import math

import torch

from flashdrive_train.inference.baselines import constant_velocity
from flashdrive_train.inference.closed_loop import summarize
from flashdrive_train.inference.speculative import SpecStats
from flashdrive_train.metrics import (
    ade,
    mean_of_clip_means,
    min_ade,
    paired_clip_difference,
    ratio_se,
    token_accuracy,
)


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


def test_ratio_se_over_clips_golden():
    """Clip a: 10 tokens over 5 rounds (two windows), clip b: 6 over 2. R = 16/7; residuals
    n_c - R d_c = -10/7, +10/7; mean d 3.5: se = sqrt((200/49) / 2) / 3.5 = 0.40816."""
    se = ratio_se([4, 6, 6], [2, 3, 2], ["a", "a", "b"])
    assert math.isclose(se, math.sqrt((200 / 49) / 2) / 3.5, rel_tol=1e-12)
    assert math.isclose(se, 0.408163, rel_tol=1e-5)
    assert math.isnan(ratio_se([4], [2], ["a"]))  # one clip: undefined


def test_tau_has_its_standard_error_over_clips():
    def stats(accepted, clip):
        return SpecStats(accepted, clip=clip)

    pairs = [(stats([3, 1], "a"), stats([3, 3], "a")), (stats([5], "b"), stats([7], "b"))]
    s = summarize(pairs, block=8)
    assert s["tau"] == (4 + 2 + 6) / 3
    assert math.isclose(s["tau_se"], ratio_se([6, 6], [2, 1], ["a", "b"]), rel_tol=1e-12)
    assert s["tau_se"] > 0
    assert math.isnan(summarize([(SpecStats([1]), SpecStats([1]))], 8)["tau_se"])  # no clip recorded
