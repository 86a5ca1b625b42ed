"""The per-GPU memory estimate (model/memory.py) against the peak a training step allocates.

A step of each job's own LightningModule (``training_step``, backward, AdamW's step) at the steady
state (the second step: AdamW's moments exist, the gradients were set to None), measured on CPU
with ``helpers.memory.LiveTensorBytes`` (on CUDA: ``torch.cuda.max_memory_allocated``), must come
within 25 % of the estimate for the same shapes and levers, so the 10B figures ``describe`` prints
rest on a checked model. The rollout batch is on the device before the step (Lightning moves it
there); the drafter's image preprocessing runs on the host, only its pixel values reach the device.
The `tiny` preset runs in the default suite, `small` (the CPU benchmark size, ~25M parameters) is
slow; the CUDA variant (-m gpu) runs `small` in bf16 (``scripts/gpu_memory_check.py``: 10B shapes).
"""

from __future__ import annotations

import pytest
import torch
from helpers.memory import compare, measure_drafter, measure_streaming_ft

TOLERANCE = 0.25


def check(measured: float, plan, phases: dict) -> None:
    ratio, line = compare(measured, plan, phases)
    assert abs(ratio - 1) <= TOLERANCE, line


def test_streaming_ft_step_peak_is_the_estimate_tiny():
    check(*measure_streaming_ft("tiny", batch=2, coc=8, length=2, ckpt=True))


def test_drafter_step_peak_is_the_estimate_tiny():
    check(*measure_drafter("tiny", 2, 8, 2, True, num_anchors=4, loss_chunk=3))


@pytest.mark.slow
@pytest.mark.parametrize("ckpt", [False, True])
def test_streaming_ft_step_peak_is_the_estimate_small(ckpt):
    check(*measure_streaming_ft("small", batch=2, coc=16, length=2, ckpt=ckpt))


@pytest.mark.slow
@pytest.mark.parametrize("levers", [(False, None, None), (True, 4, 8)])
def test_drafter_step_peak_is_the_estimate_small(levers):
    ckpt, num_anchors, loss_chunk = levers
    check(*measure_drafter("small", 2, 16, 2, ckpt, num_anchors, loss_chunk))


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
@pytest.mark.parametrize("job", ["streaming_ft", "drafter"])
def test_step_peak_is_the_estimate_on_cuda(job):
    """bf16 frozen weights, bf16 autocast, fp32 masters: the real recipes' precision."""
    if job == "streaming_ft":
        check(*measure_streaming_ft("small", batch=4, coc=16, length=3, ckpt=True, device="cuda"))
    else:
        check(*measure_drafter("small", 4, 16, 2, True, num_anchors=8, loss_chunk=8, device="cuda"))
