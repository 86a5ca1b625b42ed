"""Peak tensor memory of a piece of CPU work, for checking ``model/memory.py``'s estimates.

torch's CPU allocator keeps no statistics (``torch.cuda.max_memory_allocated`` has no CPU twin), and
the profiler's ``profile_memory`` events did not add up on CPU (a handful of events for a workload of
more allocations), so ``LiveTensorBytes`` counts for itself: a ``TorchDispatchMode`` that sees every
op's outputs, adds the bytes of each storage an op creates (not a view of, or a write into, one of
its inputs) and subtracts them when the storage is freed (a weakref finalizer). Backward runs
through the mode too (the autograd engine carries it), as does activation checkpointing's
recomputation. Tensors that existed before the mode are the caller's to add (``storage_bytes``).
"""

from __future__ import annotations

import contextlib
import dataclasses
import warnings
import weakref
from collections.abc import Callable, Iterable

import torch
from torch.utils._python_dispatch import TorchDispatchMode, _disable_current_modes
from torch.utils._pytree import tree_leaves

from flashdrive_train.model.config import VLAConfig
from flashdrive_train.model.memory import (
    GIB,
    SINGLE,
    Levers,
    MemoryPlan,
    estimate_drafter,
    estimate_streaming_ft,
)
from flashdrive_train.model.presets import load_preset
from flashdrive_train.model.vla import AlpamayoVLA


def storage_bytes(tensors: Iterable[torch.Tensor]) -> int:
    """Bytes of the distinct storages under ``tensors``."""
    return sum({t.untyped_storage().data_ptr(): t.untyped_storage().nbytes() for t in tensors}.values())


class LiveTensorBytes(TorchDispatchMode):
    """``peak``: the most bytes of tensors created under the mode alive at once; ``phase_peak``: the
    same per ``phase`` (a label the caller sets as the work goes)."""

    def __init__(self) -> None:
        super().__init__()
        self.live: dict[int, int] = {}
        self.current = self.peak = 0
        self.phase: str | None = None
        self.phase_peak: dict[str | None, int] = {}

    def _free(self, key: int) -> None:
        self.current -= self.live.pop(key, 0)

    def _add(self, t: torch.Tensor, inputs: set[int] | None = None) -> None:
        storage = t.untyped_storage()
        key = storage.data_ptr()
        if not key or key in self.live or (inputs is not None and key in inputs):
            return
        self.live[key] = storage.nbytes()
        self.current += storage.nbytes()
        self.peak = max(self.peak, self.current)
        self.phase_peak[self.phase] = max(self.phase_peak.get(self.phase, 0), self.current)
        weakref.finalize(storage, self._free, key)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        outs = [t for t in tree_leaves(out) if isinstance(t, torch.Tensor) and t.device.type == "cpu"]
        if outs:
            inputs = {
                t.untyped_storage().data_ptr()
                for t in tree_leaves((args, kwargs))
                if isinstance(t, torch.Tensor)
            }
            for t in outs:
                self._add(t, inputs)
        return out

    def host_side(self, fn: Callable) -> Callable:
        """``fn`` run outside the mode, its tensor outputs counted once: work a GPU run does in host
        memory (image preprocessing), of which only the result reaches the device."""

        def wrapped(*args, **kwargs):
            with _disable_current_modes():
                out = fn(*args, **kwargs)
            for t in tree_leaves(out):
                if isinstance(t, torch.Tensor):
                    self._add(t)
            return out

        return wrapped


# ---------------------------------------------------------------------------------------------
# one training step of each job at its steady state, measured on CPU (LiveTensorBytes) or CUDA
# (torch.cuda.max_memory_allocated), and the estimate for the same shapes and levers


def _levers(ckpt: bool, device: str) -> Levers:
    return Levers(SINGLE, 1, ckpt, "bf16-mixed" if device == "cuda" else "32-true")


def _autocast(device: str):
    return torch.autocast("cuda", dtype=torch.bfloat16) if device == "cuda" else contextlib.nullcontext()


def _preset(preset: str, device: str) -> VLAConfig:
    """The preset, its frozen parts in bf16 on CUDA (as the real recipes load them), its special
    token ids those of the stand-in tokenizer (``_builder``'s; Qwen's ids for the real presets): the
    shapes, all the estimate reads, are the preset's."""
    from flashdrive_train.data.world.tokenizer import build_tiny_tokenizer

    cfg = load_preset(preset)
    tok = build_tiny_tokenizer(cfg)
    ids = {
        name: tok.token_to_id(f"<|{name}|>")
        for name in ("vision_start", "vision_end", "image_pad", "im_start", "im_end")
    }
    vlm = dataclasses.replace(
        cfg.vlm,
        vision_start_token_id=ids["vision_start"],
        vision_end_token_id=ids["vision_end"],
        image_token_id=ids["image_pad"],
    )
    tokens = dataclasses.replace(cfg.tokens, im_start_token_id=ids["im_start"], im_end_token_id=ids["im_end"])
    cfg = dataclasses.replace(cfg, vlm=vlm, tokens=tokens)
    return dataclasses.replace(cfg, dtype="bfloat16") if device == "cuda" else cfg


def _builder(model: AlpamayoVLA):
    """A batch builder with a tokenizer whose ids are the preset's (the real presets' too)."""
    from flashdrive_train.data.batch import BatchBuilder
    from flashdrive_train.data.world.tokenizer import build_tiny_tokenizer

    return BatchBuilder(model, build_tiny_tokenizer(model.cfg))


def _steady_step(module, opt, step, persistent: Callable[[], list], device: str) -> tuple[float, dict]:
    """Peak GiB of the second call of ``step`` (its first warms AdamW's state and the gradients are
    set to None after each), what lives through it (``persistent()``) included."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # self.log without a trainer
        step(None)
        if device == "cuda":
            torch.cuda.synchronize()
            torch.cuda.reset_peak_memory_stats()
            step(None)
            torch.cuda.synchronize()
            return torch.cuda.max_memory_allocated() / GIB, {}
        base = storage_bytes(persistent())
        mode = LiveTensorBytes()
        with mode:
            step(mode)
    return (base + mode.peak) / GIB, {k: round((base + v) / 2**20, 1) for k, v in mode.phase_peak.items()}


def _optimizer_state(opt) -> list[torch.Tensor]:
    return [v for s in opt.state.values() for v in s.values() if torch.is_tensor(v)]


def measure_streaming_ft(
    preset: str, batch: int, coc: int, length: int, ckpt: bool, device: str = "cpu"
) -> tuple[float, MemoryPlan, dict]:
    """(measured GiB, the estimate's plan, measured peak per phase on CPU) of a streaming_ft step."""
    from flashdrive_train.jobs import streaming_ft
    from flashdrive_train.schema import default_section
    from flashdrive_train.schema.sections import StreamingFTSection
    from helpers.models import clip_windows

    torch.manual_seed(0)
    cfg = _preset(preset, device)
    with torch.device(device):
        model = AlpamayoVLA(cfg)
    model.vlm.to(getattr(torch, cfg.dtype))  # frozen parts in the preset's dtype, trained ones fp32
    builder = _builder(model)
    windows = [clip_windows(model, length, seed=i) for i in range(batch)]
    rollout = streaming_ft.RolloutCollate(builder)(windows).to(device)  # Lightning moves the batch
    ft = default_section(
        "streaming_ft",
        "streaming_ft",
        StreamingFTSection,
        rollout=[length, length],
        decode={"temperature": 0.0, "top_p": 0.98, "max_new_tokens": coc},
        optimizer={"lr": 1e-4, "weight_decay": 1e-4, "betas": [0.9, 0.999], "eps": 1e-8},
        warmup=1,
        activation_checkpointing=ckpt,
    )
    module = streaming_ft.StreamingFTModule(model, ft, total_steps=2, seed=0)
    opt = module.configure_optimizers()["optimizer"]
    inputs = [getattr(b, f.name) for b in rollout.steps for f in dataclasses.fields(b)]

    def step(mode):
        if mode:
            mode.phase = "step"
        with _autocast(device):
            loss = module.training_step(rollout, 0)
        loss.backward()
        if mode:
            mode.phase = "optimizer"
        opt.step()
        opt.zero_grad(set_to_none=True)

    def persistent():
        return [
            *module.parameters(),
            *module.buffers(),
            *_optimizer_state(opt),
            *filter(torch.is_tensor, inputs),
        ]

    measured, phases = _steady_step(module, opt, step, persistent, device)
    est = estimate_streaming_ft(
        model,
        cfg,
        batch=batch,
        rollout_max=length,
        coc_tokens=coc,
        trained=streaming_ft.TRAINED_PARTS,
        levers=[_levers(ckpt, device)],
    )
    return measured, est.plans[0], phases


def measure_drafter(
    preset: str,
    batch: int,
    coc: int,
    length: int,
    ckpt: bool,
    num_anchors: int | None,
    loss_chunk: int | None,
    device: str = "cpu",
) -> tuple[float, MemoryPlan, dict]:
    """The same for a drafter step on streaming contexts (``length`` windows per rollout). On CPU the
    image preprocessing counts as host work (``LiveTensorBytes.host_side``): a GPU run does it in
    host memory, only the pixel values reach the device."""
    import flashdrive_train.data.batch as batch_module
    from flashdrive_train.jobs import drafter as drafter_job
    from flashdrive_train.model.drafter import Drafter, drafter_config_for
    from flashdrive_train.schema import default_section
    from flashdrive_train.schema.sections import DrafterSection
    from helpers.models import clip_windows

    torch.manual_seed(0)
    cfg = _preset(preset, device)
    with torch.device(device):
        target = AlpamayoVLA(cfg)
        drafter = Drafter(drafter_config_for(cfg, block_size=8, context_len=4))
    target.to(getattr(torch, cfg.dtype))
    builder = _builder(target)
    samples = [clip_windows(target, length, seed=i) for i in range(batch)]
    dcfg = default_section(
        "drafter",
        "drafter",
        DrafterSection,
        context="streaming",
        optimizer={"lr": 1e-3, "weight_decay": 0.01, "warmup": 1},
        num_anchors=num_anchors,
        loss_chunk=loss_chunk,
        activation_checkpointing=ckpt,
    )
    module = drafter_job.DrafterModule(target, drafter, builder, dcfg, total_steps=2, max_new_tokens=coc)
    opt = module.configure_optimizers()["optimizer"]
    preprocess = batch_module.preprocess_images

    def step(mode):
        if mode:
            batch_module.preprocess_images = mode.host_side(preprocess)
            mode.phase = "step"
        try:
            with _autocast(device):
                loss = module.training_step(samples, 0)
            loss.backward()
            if mode:
                mode.phase = "optimizer"
            opt.step()
            opt.zero_grad(set_to_none=True)
        finally:
            batch_module.preprocess_images = preprocess

    def persistent():
        return [*module.parameters(), *module.buffers(), *_optimizer_state(opt)]

    measured, phases = _steady_step(module, opt, step, persistent, device)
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
        levers=[_levers(ckpt, device)],
    )
    return measured, est.plans[0], phases


def compare(measured: float, plan: MemoryPlan, phases: dict) -> tuple[float, str]:
    """(measured / estimated, a line saying both and where each peaks)."""
    totals = {k: round(v * 1024, 1) for k, v in plan.phase_totals().items()}
    line = (
        f"measured {measured * 1024:.1f} MiB{f' (by phase {phases})' if phases else ''}, estimated "
        f"{plan.total * 1024:.1f} MiB (peak in {plan.peak_phase}; {totals})"
    )
    return measured / plan.total, line
