"""Per-GPU memory of the training jobs, estimated from the model's shapes and the recipe's settings.

An estimate for planning a run, not a measurement: it counts the large tensors each job holds at
its peak and leaves out the allocator's fragmentation and the CUDA context (a few GB). What it counts:

- weights: frozen parts in ``model.dtype``, trained parts as fp32 masters (4 B/param);
- optimizer: fp32 gradients (4 B) + AdamW's two moments (8 B) per trained parameter, and DDP's
  gradient buckets (another 4 B; none with FSDP);
- rollout KV caches (streaming_ft): per sample the streaming state's pre-RoPE keys and values over the
  whole prompt (one copy: keys are rotated one layer at a time when read);
- gradient-step activations: the expert's saved tensors for its 64 action tokens in every layer, and,
  in every layer, the cache's keys/values concatenated with the action tokens' (saved for backward:
  one more KV cache); with activation checkpointing only each layer's input is kept and one layer's
  working set is recomputed at a time;
- the frozen VLM's no-grad step: one layer's working set over the batch's prompts at a time;
- drafter: the target's capture caches for the batch, and the drafter's logits over every anchor's
  block (bf16 and the fp32 copy cross-entropy takes, each with its gradient).

Plans: DDP, or FSDPx<world> (the frozen parts sharded over ``world`` GPUs, one layer gathered at a
time; the trained parts stay replicated), each with or without AC (activation checkpointing of the
trained layers). Sizes are GiB (2^30 bytes).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch

from .config import TextConfig, VLAConfig
from .image_processing import num_image_tokens

GIB = float(2**30)
# text tokens of Alpamayo's prompt besides images, history and CoC: chat markers, the system prompt
# and the instruction (about 40 with Qwen's tokenizer) with margin
PROMPT_TEXT_TOKENS = 64
PLAN_LEGEND = "AC: activation checkpointing of the trained layers; FSDPx8: frozen parts sharded over 8 GPUs"


def _bytes(dtype: str) -> int:
    return torch.empty(0, dtype=getattr(torch, dtype)).element_size()


def prompt_tokens(cfg: VLAConfig, coc_tokens: int) -> int:
    """Tokens of one window's prompt through ``<|traj_future_start|>`` with ``coc_tokens`` of CoC."""
    w = cfg.window
    per_image = (
        num_image_tokens(w.image_height, w.image_width, cfg.image, cfg.vlm.vision) + 2
    )  # + vision start/end
    history = 3 * w.num_history_steps + 2
    return len(w.cameras) * w.num_frames * per_image + history + PROMPT_TEXT_TOKENS + coc_tokens + 2


def kv_bytes_per_token(text: TextConfig, dtype: str) -> int:
    """Keys and values of every layer for one token."""
    return 2 * text.num_hidden_layers * text.num_key_value_heads * text.head_dim * _bytes(dtype)


def _layer_activation_elems(t: TextConfig) -> int:
    """Elements a transformer layer saves for backward per token (norm inputs, q/k/v/o, SwiGLU)."""
    q, kv = t.num_attention_heads * t.head_dim, t.num_key_value_heads * t.head_dim
    return 6 * t.hidden_size + 3 * q + 4 * kv + 4 * t.intermediate_size


@dataclass
class MemoryPlan:
    """One way to run a job on one GPU: its components in GiB."""

    name: str
    parts: dict[str, float] = field(default_factory=dict)

    @property
    def total(self) -> float:
        return sum(self.parts.values())


@dataclass
class MemoryEstimate:
    job: str
    batch: int  # per GPU
    seq_len: int
    plans: list[MemoryPlan]
    notes: list[str]
    budget_gib: float = 80e9 / GIB  # an "80 GB" GPU (H100/A100 80GB: 80e9 bytes)

    def fits(self, plan: MemoryPlan) -> bool:
        return plan.total <= self.budget_gib


def _plans(
    name_parts: dict[str, float],
    frozen_gib: float,
    largest_frozen_gib: float,
    world: int,
    act_full: float,
    act_ckpt: float,
    ddp_buckets: float,
) -> list[MemoryPlan]:
    out = []
    for fsdp in (False, True):
        for ckpt in (False, True):
            parts = dict(name_parts)
            parts["frozen weights"] = (frozen_gib / world + largest_frozen_gib) if fsdp else frozen_gib
            if not fsdp:
                parts["DDP gradient buckets"] = ddp_buckets
            parts["gradient-step activations"] = act_ckpt if ckpt else act_full
            label = f"FSDPx{world}" if fsdp else "DDP"
            out.append(MemoryPlan(label + (" + AC" if ckpt else ""), parts))
    return out


def _largest_layer_params(model: torch.nn.Module) -> int:
    layers = model.vlm.model.language_model.layers
    return max(sum(p.numel() for p in layer.parameters()) for layer in layers)


def estimate_streaming_ft(
    model: torch.nn.Module,
    cfg: VLAConfig,
    *,
    batch: int,
    rollout_max: int,
    coc_tokens: int,
    trained: tuple[str, ...],
    world: int = 8,
) -> MemoryEstimate:
    """streaming_ft: frozen VLM, trained expert and projections; the batch's rollout caches."""
    n_train = sum(p.numel() for n, p in model.named_parameters() if n.split(".", 1)[0] in trained)
    n_frozen = sum(p.numel() for n, p in model.named_parameters() if n.split(".", 1)[0] not in trained)
    frozen_b, act_b = _bytes(cfg.dtype), 2  # activations under bf16 autocast
    s = prompt_tokens(cfg, coc_tokens)
    t, e = cfg.vlm.text, cfg.expert_text
    n_act = cfg.action_space.n_waypoints
    kv_tok = kv_bytes_per_token(t, cfg.dtype)
    kv_cache = batch * s * kv_tok / GIB
    expert_saved = batch * n_act * e.num_hidden_layers * _layer_activation_elems(e) * act_b / GIB
    concat_kv = batch * (s + n_act) * kv_bytes_per_token(t, "bfloat16") / GIB  # every layer's, once
    ckpt_inputs = batch * n_act * e.num_hidden_layers * e.hidden_size * act_b / GIB
    one_layer = (expert_saved + concat_kv) / e.num_hidden_layers
    vlm_step = batch * s * (2 * t.intermediate_size + 4 * t.hidden_size) * act_b / GIB
    common = {
        "trained weights (fp32 masters)": n_train * 4 / GIB,
        "gradients + AdamW moments": n_train * 12 / GIB,
        "rollout KV caches": kv_cache,
        "frozen VLM step (one layer)": vlm_step,
    }
    plans = _plans(
        common,
        n_frozen * frozen_b / GIB,
        _largest_layer_params(model) * frozen_b / GIB,
        world,
        expert_saved + concat_kv,
        ckpt_inputs + one_layer,
        n_train * 4 / GIB,
    )
    notes = [
        f"prompt {s} tokens per window (images, history, {PROMPT_TEXT_TOKENS} text tokens, "
        f"{coc_tokens} CoC); "
        f"rollout length L<={rollout_max} reuses one cache per sample, so L sets time, not memory",
        f"frozen parts in {cfg.dtype}; trained parts ({', '.join(trained)}) {n_train / 1e9:.2f}B parameters",
        PLAN_LEGEND,
    ]
    return MemoryEstimate("streaming_ft", batch, s, plans, notes)


def estimate_drafter(
    model: torch.nn.Module,
    drafter: torch.nn.Module,
    cfg: VLAConfig,
    *,
    batch: int,
    block: int,
    coc_tokens: int,
    streaming: bool,
    world: int = 8,
) -> MemoryEstimate:
    """drafter: the frozen target whole, the trained drafter; every CoC token of the batch anchors a block."""
    n_train = sum(p.numel() for p in drafter.parameters())
    n_frozen = sum(p.numel() for p in model.parameters())
    frozen_b, act_b = _bytes(cfg.dtype), 2
    s = prompt_tokens(cfg, coc_tokens)
    t = cfg.vlm.text
    anchors = batch * coc_tokens
    dcfg = drafter.cfg
    capture = batch * s * kv_bytes_per_token(t, cfg.dtype) / GIB  # full prefill or the streaming state's
    feats = anchors * dcfg.context_len * len(dcfg.target_layer_ids or [0]) * t.hidden_size * act_b / GIB
    layer = TextConfig(**{**t.__dict__, "num_hidden_layers": dcfg.num_hidden_layers})
    drafter_act = (
        anchors
        * (block + dcfg.context_len)
        * dcfg.num_hidden_layers
        * _layer_activation_elems(layer)
        * act_b
        / GIB
    )
    logits = anchors * block * t.vocab_size * (2 + 4) * 2 / GIB  # bf16 + fp32 copy, each with its gradient
    common = {
        "trained weights (fp32 masters)": n_train * 4 / GIB,
        "gradients + AdamW moments": n_train * 12 / GIB,
        "target capture KV caches": capture,
        "captured context features": feats,
        "drafter logits over all blocks": logits,
        "frozen target step (one layer)": batch
        * s
        * (2 * t.intermediate_size + 4 * t.hidden_size)
        * act_b
        / GIB,
    }
    ckpt = anchors * (block + dcfg.context_len) * dcfg.num_hidden_layers * layer.hidden_size * act_b / GIB
    plans = _plans(
        common,
        n_frozen * frozen_b / GIB,
        _largest_layer_params(model) * frozen_b / GIB,
        world,
        drafter_act,
        ckpt + drafter_act / dcfg.num_hidden_layers,
        n_train * 4 / GIB,
    )
    notes = [
        f"prompt {s} tokens per window; {anchors} anchors per step ({batch} windows x {coc_tokens} CoC "
        "tokens), "
        f"block {block}, context {dcfg.context_len}"
        + (", contexts captured under streaming" if streaming else "")
        + "; every CoC token up to decode.max_new_tokens counted as an anchor (an upper bound)",
        f"the whole target is resident in {cfg.dtype}; the drafter has {n_train / 1e9:.2f}B parameters",
        PLAN_LEGEND,
    ]
    return MemoryEstimate("drafter", batch, s, plans, notes)


def max_batch_that_fits(estimate_at, budget_gib: float, plan_index: int, upto: int = 4096) -> int:
    """The largest per-GPU batch whose ``plan_index``-th plan fits ``budget_gib`` (0 if none);
    ``estimate_at(batch)`` returns a MemoryEstimate. Memory grows with the batch, so bisect."""
    lo, hi = 0, upto
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if estimate_at(mid).plans[plan_index].total <= budget_gib:
            lo = mid
        else:
            hi = mid - 1
    return lo


__all__ = [
    "MemoryEstimate",
    "MemoryPlan",
    "estimate_drafter",
    "estimate_streaming_ft",
    "max_batch_that_fits",
    "prompt_tokens",
]
