"""inference/scoring.py: one engine row scored over clips, on a stand-in engine with known outputs
(test_cli's eval run and scripts/bench_engine.py use it on the real engine)."""

import pytest
import torch
from helpers.scoring import CLIPS, Engine, window

from flashdrive_train.inference.engine import STAGES
from flashdrive_train.inference.scoring import add_speedups, score_row


def test_a_row_scores_the_steps_after_warmup_with_the_hook_before_each():
    engine, seen = Engine(), []
    noise = torch.zeros(2, 3, 2, 64, 2)
    hook = lambda c, k: seen.append((c, k))  # noqa: E731
    row = score_row(engine, CLIPS, noise, warmup=1, warmup_clips=1, before_step=hook)
    assert seen == [(0, 0), (0, 1), (0, 2), (0, 0), (0, 1), (0, 2), (1, 0), (1, 1), (1, 2)]
    assert engine.resets == 3
    # scored: steps 5, 6 (clip a after its warm-up clip and step) and 8, 9 (clip b)
    seconds = 25 + 36 + 64 + 81
    assert row["latency_s"] == {**{s: seconds / 4 for s in STAGES}, "total": seconds}
    assert row["decode_tokens_per_s"] == 4 * 3 / seconds
    assert row["minade_1"] == pytest.approx(2.0)  # the mean of clip means 1 and 3
    assert row["minade_2"] == 0.0
    assert row["coc_token_accuracy"] == 0.5 and row["tau"] == 3.0 and row["windows"] == 4
    assert row["switches"] == {
        **dict.fromkeys(("streaming", "adaptive_steps", "fused", "compile", "guidance"), False),
        "speculative": True,
        "quant": "none",
    }


def test_latency_takes_the_given_statistic_and_speedups_divide_by_the_baseline():
    import statistics

    noise = torch.zeros(1, 4, 1, 64, 2)
    row = score_row(Engine(), [[window("a", 1.0)] * 4], noise, warmup=0, latency=statistics.median)
    assert row["latency_s"]["decode"] == 6.5  # the median of 1, 4, 9, 16 (the mean is 7.5)
    assert row["decode_tokens_per_s"] == 4 * 3 / 30  # over the total time, whatever the statistic
    rows = {
        "base": {"latency_s": {"encode": 2.0}, "decode_tokens_per_s": 10.0},
        "fast": {"latency_s": {"encode": 0.5}, "decode_tokens_per_s": 40.0},
    }
    add_speedups(rows, "base")
    assert rows["fast"]["speedup"] == {"encode": 4.0, "decode_tokens_per_s": 4.0}
    assert rows["base"]["speedup"] == {"encode": 1.0, "decode_tokens_per_s": 1.0}
