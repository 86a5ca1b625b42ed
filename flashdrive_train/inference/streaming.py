"""Streaming KV reuse across overlapping windows (DESIGN §5): one state for streaming_ft, eval and the engine.

Consecutive windows of a clip are 0.1 s apart, so each view's frames 1-3 of one window are frames 0-2
of the next. A ``StreamingState`` keeps one KV cache per clip (a batch of clips runs in lockstep) whose
slots are fixed: slot s always holds the token at prompt index s and keeps the 3-axis mRoPE position
the first window's full prompt gave it. Keys are cached before RoPE and rotated at their slot's
position when read, so a frame whose KV moves one frame-slot left takes the position of its new slot.

Each step after the first:
  1. drop the previous step's CoC tokens (slots >= prompt length),
  2. move every view's frames 1-3 into the slots of frames 0-2 (all layers),
  3. encode only the newest frame of each view and run it, plus the history/text tail, through the
     decoder at their own slots under the streaming mask, overwriting those slots.
Older frames keep KV computed in older contexts: exact in layer 0, stale deeper (what streaming_ft
trains the expert to tolerate).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..data.batch import VLABatch
from ..model.kv_cache import KVCache
from ..model.rope import apply_rope
from ..model.text import causal_mask
from ..model.tokens import PromptLayout
from ..model.vla import AlpamayoVLA
from .decode import Decoded, decode_after_prefill


@dataclass(frozen=True)
class StreamingLayout:
    """Slot ranges of a prompt that ends at ``<|cot_start|>`` (the same for every window of a clip).

    ``frames[v][f]`` is (first, end) of view v, frame f including its ``<|vision_start|>`` and
    ``<|vision_end|>``; ``tail`` is everything after the last frame through ``<|cot_start|>``.
    """

    frames: tuple[tuple[tuple[int, int], ...], ...]
    tail: tuple[int, int]

    @classmethod
    def from_prompt(cls, layout: PromptLayout) -> "StreamingLayout":
        frames = tuple(tuple((s - 1, e + 1) for s, e in view) for view in layout.image_spans)
        sizes = {e - s for view in frames for s, e in view}
        if len(sizes) != 1:
            raise ValueError(f"streaming needs equal-sized frames, got sizes {sorted(sizes)}")
        return cls(frames, (frames[-1][-1][1], layout.cot_start + 1))

    @property
    def length(self) -> int:
        """Prompt slots: through ``<|cot_start|>``."""
        return self.tail[1]

    @property
    def num_frames(self) -> int:
        return len(self.frames[0])

    def shift(self) -> tuple[Tensor, Tensor]:
        """(src, dst) slots: every view's frames 1..F-1 onto frames 0..F-2, frame span by frame span, so
        the text between frames (Alpamayo 1.5's ``frame k `` labels) keeps its slots and its cached KV:
        a label's text belongs to its slot, never to a frame (the authors' ``kv_shift_mode="vision_only"``)."""
        src = [torch.arange(*f) for view in self.frames for f in view[1:]]
        dst = [torch.arange(*f) for view in self.frames for f in view[:-1]]
        return torch.cat(src), torch.cat(dst)

    def step_slots(self) -> Tensor:
        """Slots a streaming step recomputes: each view's newest frame, then the tail (query order)."""
        parts = [torch.arange(*view[-1]) for view in self.frames] + [torch.arange(*self.tail)]
        return torch.cat(parts)


def streaming_mask(layout: StreamingLayout, q_slots: Tensor) -> Tensor:
    """Bool [1, 1, Q, P]: view i's new frame sees the system prompt, views < i in full, its own older
    frames and itself causally; the tail sees every view and itself causally; nothing past the prompt.

    Slots follow prompt order (system, view 0 frames 0..3, view 1, ..., tail), so this is exactly
    "key slot <= query slot" over the prompt's P slots.
    """
    return causal_mask(q_slots, layout.length)


class StreamingState:
    """The streaming cache of a batch of clips. ``step`` takes one window per clip, in clip order."""

    def __init__(self, model: AlpamayoVLA) -> None:
        self.model = model
        self.cache: KVCache | None = None
        self.layout: StreamingLayout | None = None
        self.steps = 0

    def reset(self) -> None:
        self.cache, self.layout, self.steps = None, None, 0

    @torch.no_grad()
    def step(self, batch: VLABatch, layout: StreamingLayout, output_hidden_states: bool = False):
        """Prefill one window per clip; returns the logits [B, V] at ``<|cot_start|>``.

        The first step is a full prefill of ``batch`` (all frames); later steps want ``batch`` built
        with only each view's newest frame (``BatchBuilder(..., newest_frames_only=True)``).
        ``output_hidden_states``: also return the decoder's hidden states of the slots this step
        computed and those slots, ``(logits, hidden_states, slots)``.
        """
        return self.prefill(batch, layout, self.encode(batch), output_hidden_states)

    @torch.no_grad()
    def encode(self, batch: VLABatch) -> tuple[Tensor, list[Tensor]]:
        """The vision tower over the batch's frames (all of them first, the newest ones after)."""
        return self.model.vlm.encode_images(batch.pixel_values, batch.image_grid_thw)

    @torch.no_grad()
    def prefill(
        self, batch: VLABatch, layout: StreamingLayout, images: tuple[Tensor, list[Tensor]], output_hidden_states: bool = False
    ):
        """``step`` after the vision tower (benchmarks time the two apart)."""
        vlm = self.model.vlm
        if self.cache is None:
            if batch.input_ids.shape[1] != layout.length:
                raise ValueError(f"first streaming step: prompt has {batch.input_ids.shape[1]} tokens, layout {layout.length}")
            self.cache = KVCache(self.model.cfg.vlm.text.num_hidden_layers, pre_rope=True)
            self.layout = layout
            out = vlm(batch.input_ids, image_grid_thw=batch.image_grid_thw, images=images, cache=self.cache,
                      logits_to_keep=1, output_hidden_states=output_hidden_states)  # fmt: skip
            self.steps = 1
            if output_hidden_states:
                return out.logits[:, -1], out.hidden_states, torch.arange(layout.length, device=batch.input_ids.device)
            return out.logits[:, -1]
        if layout != self.layout:
            raise ValueError("streaming step: the window's prompt layout differs from the clip's first window")
        cache = self.cache
        cache.crop(layout.length)  # the previous step's CoC: never read again
        cache.move(*(s.to(batch.input_ids.device) for s in layout.shift()))
        slots = layout.step_slots().to(batch.input_ids.device)
        embeds, deepstack = vlm.embed(batch.input_ids[:, slots], images)
        out = vlm.model.language_model(
            inputs_embeds=embeds,
            position_ids=cache.positions[:, :, slots],
            attention_mask=streaming_mask(layout, slots),
            cache=cache,
            cache_index=slots,
            deepstack=deepstack,
            output_hidden_states=output_hidden_states,
        )
        self.steps += 1
        logits = vlm.lm_head(out.last_hidden_state[:, -1])
        return (logits, out.hidden_states, slots) if output_hidden_states else logits

    @torch.no_grad()
    def read_cache(self) -> KVCache:
        """The prompt's KV after ``step``, keys rotated once at their slots' positions, as a plain
        (post-RoPE) cache for decoding and the expert to read and append to. Reading the pre-RoPE cache
        directly would re-rotate every prompt key on every decode token and every flow-matching step;
        the result is the same either way (the same rotation of the same keys). The streaming cache
        itself stays pre-RoPE and untouched, ready for the next shift."""
        c = self.cache
        if c is None or c.length != self.layout.length:
            raise ValueError("StreamingState.read_cache must follow step()")
        cos, sin = self.model.vlm.model.language_model.rotary_emb(c.positions)
        out = KVCache(len(c.keys), pre_rope=False)
        out.keys = [apply_rope(k, cos, sin) for k in c.keys]
        out.values = list(c.values)  # appends concatenate into new tensors: these are never written
        out.positions = c.positions.clone()
        return out

    def decode(self, logits: Tensor, **decode_kwargs) -> Decoded:
        """Decode the CoC after ``step`` (see ``decode_after_prefill``) over ``read_cache()``; every
        decode step is masked to the prompt plus the row's own generated tokens."""
        cache = self.read_cache()
        mask = torch.ones(logits.shape[0], self.layout.length, dtype=torch.bool, device=logits.device)
        return decode_after_prefill(self.model, logits, cache, mask, **decode_kwargs)
