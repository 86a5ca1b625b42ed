"""Per-GPU memory of the training jobs, estimated from the model's shapes and the levers a run uses.

An estimate for planning a run, not a measurement: it counts the large tensors each job holds at
its peak and leaves out the allocator's fragmentation and the CUDA context (a few GB); a test
checks it against the peak measured on CPU (``tests/test_memory_measured.py``), and
``scripts/gpu_memory_check.py`` against ``torch.cuda.max_memory_allocated``. What it counts:

- weights: frozen parts in ``model.dtype``, replicated on every rank (the jobs shard trained parts
  only: ``jobs.sharding.TrainedPartsFSDP``); trained parts as fp32 masters (4 B/param);
- trained state: fp32 gradients (4 B) and AdamW's two moments (8 B) per trained parameter; under
  DDP its gradient buckets (another 4 B); under FSDP masters, gradients and moments divided by the
  world size, plus the gathered fp32 parameters (all of them from forward to backward with
  ``SHARD_GRAD_OP``, two units at a time with ``FULL_SHARD``) and two units' unsharded gradients;
- the batch's fp32 pixel values on the device (streaming_ft: every window of the longest rollout;
  drafter: one window step's, preprocessed on the host);
- KV caches: per sample the streaming state's pre-RoPE keys and values over the prompt, and the
  rotated copy the CoC decode and the expert read (with room for the CoC and the action tokens);
- gradient-step activations: the expert's saved tensors for its action tokens in every layer, and
  in every layer the cache's keys/values concatenated with the action tokens' (saved for backward:
  one more KV cache); with activation checkpointing only each layer's input is kept and one layer's
  working set is recomputed at a time;
- the frozen VLM's no-grad step: one layer's working set over the batch's prompts at a time and the
  visual features DeepStack injects;
- drafter: the target's capture caches, every layer's hidden states over the tokens captured, the
  tapped states for the batch, the context features
  of every CoC anchor, the drafter's activations for the sampled anchors (``num_anchors``) and the
  head's logits with the cross-entropy's copies and their gradients, over ``loss_chunk`` blocks at
  a time when the loss is chunked, else over all of them.

Each plan sums what is live in each phase of a step (the persistent weights and optimizer state,
plus: the rollout's prefills, its CoC decode, the gradient step, the optimizer step; the drafter's
capture prefill and features instead of the rollout) and takes the largest. Activations are 2
bytes under bf16/fp16 autocast, 4 under fp32. Sizes are GiB (2^30 bytes).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import torch

from .config import TextConfig, VLAConfig
from .image_processing import num_image_tokens

GIB = float(2**30)
# text tokens of Alpamayo's prompt besides images, history and CoC: chat markers, the system prompt
# and the instruction (about 40 with Qwen's tokenizer) with margin
PROMPT_TEXT_TOKENS = 64
# trainer.strategy values the estimate models (the FSDP names are jobs.sharding.FSDP_STRATEGIES')
SINGLE, DDP, SHARD_GRAD_OP, FULL_SHARD = "single", "ddp", "fsdp_shard_grad_op", "fsdp_full_shard"
STRATEGIES = (SINGLE, DDP, SHARD_GRAD_OP, FULL_SHARD)
PLAN_LEGEND = (
    "AC: activation checkpointing of the trained layers; FSDPxN: gradients and AdamW state of the "
    "trained layers sharded over N GPUs (SHARD_GRAD_OP), frozen parts replicated"
)


def _bytes(dtype: str) -> int:
    return torch.empty(0, dtype=getattr(torch, dtype)).element_size()


def activation_bytes(precision: str) -> int:
    """Bytes per activation element under a Lightning precision: 2 with 16-bit autocast, else 4."""
    return 2 if str(precision).startswith(("bf16", "16")) else 4


@dataclass(frozen=True)
class Levers:
    """How a job runs on each GPU, as far as memory goes: the plan an estimate is of."""

    strategy: str = DDP
    world: int = 8
    checkpointing: bool = False
    precision: str = "bf16-mixed"

    def __post_init__(self) -> None:
        if self.strategy not in STRATEGIES:
            raise ValueError(f"memory estimate: strategy {self.strategy!r}, expected one of {STRATEGIES}")

    @property
    def name(self) -> str:
        base = {SINGLE: "1 GPU", DDP: "DDP", SHARD_GRAD_OP: f"FSDPx{self.world}"}.get(
            self.strategy, f"FSDP-full x{self.world}"
        )
        return base + (" + AC" if self.checkpointing else "")


def compared_levers(world: int = 8, precision: str = "bf16-mixed") -> list[Levers]:
    """The plans describe compares: DDP and FSDP, each with and without activation checkpointing."""
    return [
        Levers(strategy, world, ckpt, precision)
        for strategy in (DDP, SHARD_GRAD_OP)
        for ckpt in (False, True)
    ]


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
    """One way to run a job on one GPU: its components in GiB, and which are live when. The
    ``persistent`` parts live throughout; each phase adds its own (``phases``); the peak is the
    largest phase's sum. Without phases every part counts at once."""

    name: str
    parts: dict[str, float] = field(default_factory=dict)
    levers: Levers | None = None
    persistent: tuple[str, ...] = ()
    phases: dict[str, tuple[str, ...]] = field(default_factory=dict)

    def phase_totals(self) -> dict[str, float]:
        if not self.phases:
            return {"all": sum(self.parts.values())}
        base = sum(self.parts.get(k, 0.0) for k in self.persistent)
        return {ph: base + sum(self.parts.get(k, 0.0) for k in ks) for ph, ks in self.phases.items()}

    @property
    def total(self) -> float:
        return max(self.phase_totals().values())

    @property
    def peak_phase(self) -> str:
        totals = self.phase_totals()
        return max(totals, key=totals.get)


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


PERSISTENT = (
    "frozen weights",
    "trained weights (fp32 masters)",
    "AdamW moments (fp32)",
    "DDP gradient buckets",
)
GRADIENTS = ("gradients (fp32)", "FSDP gathered parameters", "FSDP unsharded gradients")
OPTIMIZER = ("gradients (fp32)", "AdamW update temporaries")


def trained_state(n_train: int, largest_unit: int, levers: Levers) -> dict[str, float]:
    """fp32 masters, gradients and AdamW moments of ``n_train`` trained parameters on one rank, and
    what the strategy adds (DDP's buckets, FSDP's gathered parameters and unsharded gradients), and
    the optimizer step's temporaries (one fp32 copy of the rank's parameters: foreach AdamW)."""
    shard = levers.world if levers.strategy in (SHARD_GRAD_OP, FULL_SHARD) else 1
    parts = {
        "trained weights (fp32 masters)": n_train * 4 / shard / GIB,
        "gradients (fp32)": n_train * 4 / shard / GIB,
        "AdamW moments (fp32)": n_train * 8 / shard / GIB,
        "AdamW update temporaries": n_train * 4 / shard / GIB,
    }
    if levers.strategy == DDP:
        parts["DDP gradient buckets"] = n_train * 4 / GIB
    elif shard > 1:
        gathered = (
            n_train if levers.strategy == SHARD_GRAD_OP else 2 * largest_unit
        )  # the next one prefetched
        parts["FSDP gathered parameters"] = gathered * 4 / GIB
        parts["FSDP unsharded gradients"] = 2 * largest_unit * 4 / GIB
    return parts


def image_tokens(cfg: VLAConfig) -> int:
    """Merged visual tokens of one image (what the language model reads per frame)."""
    w = cfg.window
    return num_image_tokens(w.image_height, w.image_width, cfg.image, cfg.vlm.vision)


def pixel_bytes(cfg: VLAConfig, images: int) -> int:
    """fp32 pixel values of ``images`` frames as the vision tower takes them (patch vectors of
    channels x temporal patch x patch^2, ``spatial_merge_size``^2 patches per visual token)."""
    v = cfg.vlm.vision
    patches = image_tokens(cfg) * v.spatial_merge_size**2
    return images * patches * v.in_channels * v.temporal_patch_size * v.patch_size**2 * 4


def vlm_step_bytes(cfg: VLAConfig, batch: int, tokens: int, act_b: int) -> float:
    """A no-grad forward of the frozen VLM over ``tokens`` per sample, at its largest: one decoder
    layer's SwiGLU (gate, up, their activation and product) and hidden states (embeddings, residual,
    norm, output), and the visual features kept for DeepStack injection (every image of the window)."""
    t = cfg.vlm.text
    layer = batch * tokens * (4 * t.intermediate_size + 4 * t.hidden_size) * act_b
    images = len(cfg.window.cameras) * cfg.window.num_frames
    deepstack = 1 + len(cfg.vlm.vision.deepstack_visual_indexes)
    return layer + batch * images * image_tokens(cfg) * t.hidden_size * deepstack * act_b


def step_tokens(cfg: VLAConfig) -> int:
    """Slots a streaming step recomputes: each view's newest frame and the text after the frames."""
    w = cfg.window
    return len(w.cameras) * (image_tokens(cfg) + 2) + 3 * w.num_history_steps + 2 + PROMPT_TEXT_TOKENS


def estimate_streaming_ft(
    model: torch.nn.Module,
    cfg: VLAConfig,
    *,
    batch: int,
    rollout_max: int,
    coc_tokens: int,
    trained: tuple[str, ...],
    levers: Sequence[Levers] | None = None,
) -> MemoryEstimate:
    """streaming_ft: frozen VLM, trained expert and projections; the batch's rollout caches. One
    plan per ``levers`` (default ``compared_levers()``). Phases: the rollout's prefills (the
    streaming cache and one VLM layer's working set), the CoC decode (the streaming cache and its
    rotated copy, with room for the CoC and the action tokens), the expert's gradient step (the
    rotated cache, activations, gradients) and the optimizer step."""
    levers = list(levers or compared_levers())
    parts_of = dict(model.named_children())
    trained_mods = [parts_of[name] for name in trained]
    n_train = sum(p.numel() for m in trained_mods for p in m.parameters())
    n_frozen = sum(p.numel() for p in model.parameters()) - n_train
    per_layer = [sum(p.numel() for p in layer.parameters()) for layer in model.expert.layers]
    unit = max([n_train - sum(per_layer), *per_layer])  # a trained layer, or the root unit's rest
    frozen_b = _bytes(cfg.dtype)
    s = prompt_tokens(cfg, coc_tokens)
    t, e = cfg.vlm.text, cfg.expert_text
    n_act = cfg.action_space.n_waypoints
    kv_tok = kv_bytes_per_token(t, cfg.dtype)
    prompt = s - coc_tokens - 2  # the streamed prompt, through <|cot_start|>
    n_cams, frames = len(cfg.window.cameras), cfg.window.num_frames
    plans = []
    for lv in levers:
        act_b = activation_bytes(lv.precision)
        expert_saved = batch * n_act * e.num_hidden_layers * _layer_activation_elems(e) * act_b / GIB
        concat_kv = batch * (s + n_act) * kv_tok / GIB  # every layer's cache + action K/V, once
        if lv.checkpointing:
            inputs = batch * n_act * e.num_hidden_layers * e.hidden_size * act_b / GIB
            acts = inputs + (expert_saved + concat_kv) / e.num_hidden_layers
        else:
            acts = expert_saved + concat_kv
        parts = {
            "frozen weights": n_frozen * frozen_b / GIB,
            **trained_state(n_train, unit, lv),
            # the batch on the device through the step: all frames of window 1, the newest of each later one
            "rollout pixel values": batch * pixel_bytes(cfg, n_cams * (frames + rollout_max - 1)) / GIB,
            "streaming KV cache (pre-RoPE)": batch * prompt * kv_tok / GIB,
            "rotated KV cache (decode, expert)": batch * (prompt + coc_tokens + 2 + n_act) * kv_tok / GIB,
            "frozen VLM step (one layer)": vlm_step_bytes(cfg, batch, prompt, act_b) / GIB,
            "gradient-step activations": acts,
        }
        phases = {
            "rollout prefill": ("streaming KV cache (pre-RoPE)", "frozen VLM step (one layer)"),
            "CoC decode": ("streaming KV cache (pre-RoPE)", "rotated KV cache (decode, expert)"),
            "gradient step": ("rotated KV cache (decode, expert)", "gradient-step activations", *GRADIENTS),
            "optimizer step": OPTIMIZER,
        }
        plans.append(MemoryPlan(lv.name, parts, lv, (*PERSISTENT, "rollout pixel values"), phases))
    notes = [
        f"prompt {s} tokens per window (images, history, {PROMPT_TEXT_TOKENS} text tokens, "
        f"{coc_tokens} CoC); "
        f"rollout length L<={rollout_max} reuses one cache per sample, so L sets time, not memory",
        f"frozen parts in {cfg.dtype}; trained parts ({', '.join(trained)}) {n_train / 1e9:.2f}B parameters",
        PLAN_LEGEND,
    ]
    return MemoryEstimate("streaming_ft", batch, s, plans, notes)


def logits_bytes_per_element(act_b: int) -> int:
    """The head's logits and what cross-entropy keeps of them, with their gradients: the logits, the
    fp32 copy cross-entropy takes under 16-bit autocast, its log-softmax; each again in backward."""
    return 2 * (act_b + (4 if act_b < 4 else 0) + 4)


def estimate_drafter(
    model: torch.nn.Module,
    drafter: torch.nn.Module,
    cfg: VLAConfig,
    *,
    batch: int,
    block: int,
    coc_tokens: int,
    streaming: bool,
    num_anchors: int | None = None,
    loss_chunk: int | None = None,
    levers: Sequence[Levers] | None = None,
) -> MemoryEstimate:
    """drafter: the frozen target whole, the trained drafter; each of ``batch`` windows anchors a
    block on every CoC token, of which ``num_anchors`` (None: all) train per step. Phases: the
    capture's prefill (caches, one target layer's working set, every layer's hidden states over the
    tokens captured; the head reads each row's last prompt token only), its features (the tapped states
    of prompt + CoC and every block's context), the drafter's gradient step, the optimizer step."""
    levers = list(levers or compared_levers())
    n_train = sum(p.numel() for p in drafter.parameters())
    n_frozen = sum(p.numel() for p in model.parameters())
    per_layer = [sum(p.numel() for p in layer.parameters()) for layer in drafter.layers]
    unit = max([n_train - sum(per_layer), *per_layer])
    frozen_b = _bytes(cfg.dtype)
    s = prompt_tokens(cfg, coc_tokens)
    prompt = s - coc_tokens - 2
    t = cfg.vlm.text
    dcfg = drafter.cfg
    taps, ctx_len = len(dcfg.target_layer_ids or [0]), dcfg.context_len
    every = batch * coc_tokens  # blocks captured (make_blocks: one per CoC token)
    anchors = batch * min(num_anchors or coc_tokens, coc_tokens)  # blocks trained this step
    chunk = anchors if loss_chunk is None else min(loss_chunk, anchors)
    layer = dcfg.text_config()
    kv_dim = layer.num_key_value_heads * layer.head_dim
    kv_tok = kv_bytes_per_token(t, cfg.dtype)
    room = coc_tokens + 2 + cfg.action_space.n_waypoints
    caches = batch * ((2 * prompt + room) if streaming else (prompt + room)) * kv_tok
    captured = step_tokens(cfg) if streaming else prompt  # tokens whose every layer's states are kept
    images = len(cfg.window.cameras) * cfg.window.num_frames
    plans = []
    for lv in levers:
        act_b = activation_bytes(lv.precision)
        # per block and drafter layer: the block's queries, norms and MLP; keys/values over context + block
        per_layer = block * (_layer_activation_elems(layer) - 4 * kv_dim - layer.hidden_size) + (
            ctx_len + block
        ) * (layer.hidden_size + 4 * kv_dim)
        drafter_act = anchors * dcfg.num_hidden_layers * per_layer * act_b / GIB
        if lv.checkpointing:
            inputs = anchors * block * dcfg.num_hidden_layers * layer.hidden_size * act_b / GIB
            drafter_act = inputs + drafter_act / dcfg.num_hidden_layers
        # fc's input in the drafter's fp32 (and autocast's 16-bit copy), its fused output
        fusion = (
            anchors
            * ctx_len
            * (taps * t.hidden_size * (4 + (act_b if act_b < 4 else 0)) + 2 * t.hidden_size * act_b)
        )
        head = (
            anchors * (block - 1) * t.hidden_size * (4 + act_b)
        )  # hidden states the head reads, and their grad
        feats_row = taps * t.hidden_size * frozen_b
        parts = {
            "frozen weights": n_frozen * frozen_b / GIB,
            **trained_state(n_train, unit, lv),
            "pixel values (one window step)": batch * pixel_bytes(cfg, images) / GIB,
            "target capture KV caches": caches / GIB,
            "frozen target step (one layer)": vlm_step_bytes(cfg, batch, prompt, act_b) / GIB,
            "every layer's hidden states (capture)": (t.num_hidden_layers + 1)
            * batch
            * captured
            * t.hidden_size
            * frozen_b
            / GIB,
            "tapped features (prompt + CoC)": 2 * batch * (prompt + coc_tokens + 1) * feats_row / GIB,
            "context features (every block)": every * ctx_len * feats_row / GIB,
            "context features (trained blocks)": anchors * ctx_len * feats_row / GIB,
            "drafter activations": drafter_act + (fusion + head) / GIB,
            "logits + cross-entropy": chunk
            * (block - 1)
            * t.vocab_size
            * logits_bytes_per_element(act_b)
            / GIB,
        }
        prefill = [
            "pixel values (one window step)",
            "target capture KV caches",
            "frozen target step (one layer)",
            "every layer's hidden states (capture)",
        ]
        phases = {
            "capture prefill": tuple(prefill),
            "capture features": (
                "target capture KV caches",
                "tapped features (prompt + CoC)",
                "context features (every block)",
            ),
            "gradient step": (
                "context features (trained blocks)",
                "drafter activations",
                "logits + cross-entropy",
                *GRADIENTS,
            ),
            "optimizer step": OPTIMIZER,
        }
        plans.append(MemoryPlan(lv.name, parts, lv, PERSISTENT, phases))
    sampled = f"{num_anchors} per window" if num_anchors else "every CoC token"
    chunked = (
        f"cross-entropy over {loss_chunk} blocks at a time"
        if loss_chunk
        else "cross-entropy over all blocks at once"
    )
    notes = [
        f"prompt {s} tokens per window; {anchors} blocks trained per step ({batch} windows, {sampled}; "
        f"{coc_tokens} CoC tokens each, decode.max_new_tokens, an upper bound), block {block}, "
        f"context {ctx_len}, {chunked}" + (", contexts captured under streaming" if streaming else ""),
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
    "Levers",
    "MemoryEstimate",
    "MemoryPlan",
    "compared_levers",
    "estimate_drafter",
    "estimate_streaming_ft",
    "max_batch_that_fits",
    "prompt_tokens",
]
