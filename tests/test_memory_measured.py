"""The per-GPU memory estimate (model/memory.py) against the peak a training step allocates on CPU.

A step of each job's own LightningModule (``training_step``, backward, AdamW's step) at the steady
state (the second step: AdamW's moments exist, the gradients were set to None), measured with
``helpers.memory.LiveTensorBytes``, must come within 25 % of the estimate for the same shapes and
levers, so the 10B figures ``describe`` prints rest on a checked model. The rollout batch is on the
device before the step (Lightning moves it there); the drafter's image preprocessing runs on the
host, only its pixel values reach the device. The `tiny` preset runs in the default suite, `small`
(the CPU benchmark size, ~25M parameters) is slow.
"""

from __future__ import annotations

import dataclasses
import warnings

import pytest
import torch
from helpers.memory import LiveTensorBytes, storage_bytes
from helpers.models import builder_for, clip_windows

import flashdrive_train.data.batch as batch_module
from flashdrive_train.jobs import drafter as drafter_job
from flashdrive_train.jobs import streaming_ft
from flashdrive_train.model.drafter import Drafter, drafter_config_for
from flashdrive_train.model.memory import GIB, SINGLE, Levers, estimate_drafter, estimate_streaming_ft
from flashdrive_train.model.presets import load_preset
from flashdrive_train.model.vla import AlpamayoVLA

TOLERANCE = 0.25
LEVERS = {False: Levers(SINGLE, 1, False, "32-true"), True: Levers(SINGLE, 1, True, "32-true")}


def _steady_step(module, opt, step) -> tuple[float, dict]:
    """Peak GiB of the second call of ``step`` (its first warms AdamW's state), persistent tensors
    (parameters, buffers, AdamW's moments) included."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # self.log without a trainer
        step(None)
        state = [v for s in opt.state.values() for v in s.values() if torch.is_tensor(v)]
        base = storage_bytes([*module.parameters(), *module.buffers(), *state])
        mode = LiveTensorBytes()
        with mode:
            step(mode)
    return (base + mode.peak) / GIB, {k: round((base + v) / 2**20, 1) for k, v in mode.phase_peak.items()}


def measure_streaming_ft(preset: str, batch: int, coc: int, length: int, ckpt: bool):
    torch.manual_seed(0)
    cfg = load_preset(preset)
    model = AlpamayoVLA(cfg)
    builder = builder_for(model)
    rollout = streaming_ft.RolloutCollate(builder)(
        [clip_windows(model, length, seed=i) for i in range(batch)]
    )
    ft = {
        "rollout": [length, length],
        "decode": {"temperature": 0.0, "top_p": 0.98, "max_new_tokens": coc},
        "optimizer": {"lr": 1e-4, "weight_decay": 1e-4, "betas": [0.9, 0.999], "eps": 1e-8},
        "warmup": 1,
        "activation_checkpointing": ckpt,
    }
    module = streaming_ft.StreamingFTModule(model, ft, total_steps=2, seed=0)
    opt = module.configure_optimizers()["optimizer"]
    inputs = [getattr(b, f.name) for b in rollout.steps for f in dataclasses.fields(b)]

    def step(mode):
        if mode:
            mode.phase = "step"
        module.training_step(rollout, 0).backward()
        if mode:
            mode.phase = "optimizer"
        opt.step()
        opt.zero_grad(set_to_none=True)

    measured, phases = _steady_step(module, opt, step)
    measured += storage_bytes(t for t in inputs if torch.is_tensor(t)) / GIB  # the batch on the device
    est = estimate_streaming_ft(
        model,
        cfg,
        batch=batch,
        rollout_max=length,
        coc_tokens=coc,
        trained=streaming_ft.TRAINED,
        levers=[LEVERS[ckpt]],
    )
    return measured, est.plans[0], phases


def measure_drafter(preset, batch, coc, length, ckpt, num_anchors, loss_chunk, monkeypatch):
    torch.manual_seed(0)
    cfg = load_preset(preset)
    target = AlpamayoVLA(cfg)
    drafter = Drafter(drafter_config_for(cfg, block_size=8, context_len=4))
    builder = builder_for(target)
    samples = [clip_windows(target, length, seed=i) for i in range(batch)]
    dcfg = {
        "context": "streaming",
        "optimizer": {"lr": 1e-3, "weight_decay": 0.01, "warmup": 1},
        "num_anchors": num_anchors,
        "loss_chunk": loss_chunk,
        "activation_checkpointing": ckpt,
    }
    module = drafter_job.DrafterModule(target, drafter, builder, dcfg, total_steps=2, max_new_tokens=coc)
    opt = module.configure_optimizers()["optimizer"]
    preprocess = batch_module.preprocess_images

    def step(mode):
        if mode:
            monkeypatch.setattr(batch_module, "preprocess_images", mode.host_side(preprocess))
            mode.phase = "step"
        module.training_step(samples, 0).backward()
        if mode:
            mode.phase = "optimizer"
        opt.step()
        opt.zero_grad(set_to_none=True)

    measured, phases = _steady_step(module, opt, step)
    est = estimate_drafter(
        target,
        drafter,
        cfg,
        batch=batch,
        block=8,
        coc_tokens=coc,
        streaming=True,
        num_anchors=num_anchors,
        loss_chunk=loss_chunk,
        levers=[LEVERS[ckpt]],
    )
    return measured, est.plans[0], phases


def check(measured: float, plan, phases: dict) -> None:
    ratio = measured / plan.total
    detail = (
        f"measured {measured * 1024:.1f} MiB (by phase {phases}), estimated {plan.total * 1024:.1f} MiB "
        f"(peak in {plan.peak_phase}; { ({k: round(v * 1024, 1) for k, v in plan.phase_totals().items()}) })"
    )
    assert abs(ratio - 1) <= TOLERANCE, detail


def test_streaming_ft_step_peak_is_the_estimate_tiny():
    check(*measure_streaming_ft("tiny", batch=2, coc=8, length=2, ckpt=True))


def test_drafter_step_peak_is_the_estimate_tiny(monkeypatch):
    check(*measure_drafter("tiny", 2, 8, 2, True, num_anchors=4, loss_chunk=3, monkeypatch=monkeypatch))


@pytest.mark.slow
@pytest.mark.parametrize("ckpt", [False, True])
def test_streaming_ft_step_peak_is_the_estimate_small(ckpt):
    check(*measure_streaming_ft("small", batch=2, coc=16, length=2, ckpt=ckpt))


@pytest.mark.slow
@pytest.mark.parametrize("levers", [(False, None, None), (True, 4, 8)])
def test_drafter_step_peak_is_the_estimate_small(levers, monkeypatch):
    ckpt, num_anchors, loss_chunk = levers
    check(*measure_drafter("small", 2, 16, 2, ckpt, num_anchors, loss_chunk, monkeypatch))
