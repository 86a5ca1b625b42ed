"""Streaming KV reuse across overlapping windows: one state for streaming_ft, eval and the engine
(docs/design.md, streaming contract).

Consecutive windows of a clip are 0.1 s apart, so each view's frames 1-3 of one window are frames 0-2
of the next. A ``StreamingState`` keeps one KV cache per clip (a batch of clips runs in lockstep) whose
slots are fixed: slot s always holds the token at prompt index s and keeps the 3-axis mRoPE position
the first window's full prompt gave it. Keys are cached before RoPE and rotated at their slot's
position when read, so a frame whose KV moves one frame-slot left takes the position of its new slot.

The state owns its call protocol: one ``step`` per window. The first step of a clip is a full
prefill (every frame) and fixes the clip's ``StreamingLayout``, read from that window's prompt, and
the cache, preallocated for exactly the prompt (decoding reads a copy, ``read_cache``); each step
after it:
  1. move every view's frames 1-3 into the slots of frames 0-2 (all layers, in place),
  2. encode only the newest frame of each view and run it, plus the history/text tail, through the
     decoder at their own slots under the streaming mask, overwriting those slots.
``StreamingState.batch`` (or ``window_batch`` where the batches are built ahead, in a collate) builds
the batch each step takes. Older frames keep KV computed in older contexts: exact in layer 0, stale
deeper (what streaming_ft trains the expert to tolerate).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import torch
from torch import Tensor

from ..data.batch import BatchBuilder, VLABatch
from ..data.windows import Window
from ..model.config import VLAConfig
from ..model.kv_cache import KVCache
from ..model.rope import apply_rope
from ..model.text import causal_mask
from ..model.tokens import TokenIds
from ..model.vla import AlpamayoVLA
from .decode import MAX_NEW_TOKENS, Decoded, cache_room, decode_after_prefill, new_cache
from .prefill import Prefilled, prefill_prompt


@dataclass(frozen=True)
class StreamingLayout:
    """Slot ranges of a prompt that ends at ``<|cot_start|>`` (the same for every window of a clip).

    ``frames[v][f]`` is (first, end) of view v, frame f including its ``<|vision_start|>`` and
    ``<|vision_end|>``; ``tail`` is everything after the last frame through ``<|cot_start|>``.
    """

    frames: tuple[tuple[tuple[int, int], ...], ...]
    tail: tuple[int, int]

    @classmethod
    def from_ids(cls, ids: Sequence[int], cfg: VLAConfig) -> StreamingLayout:
        """The layout of a generation prompt, read from its token ids: each ``<|vision_start|>`` ..
        ``<|vision_end|>`` is one frame, view-major and oldest first (``PromptBuilder``'s order)."""
        ids = list(ids)
        cot_start = TokenIds.from_config(cfg.tokens)["cot_start"]
        if not ids or ids[-1] != cot_start:
            raise ValueError("streaming: a window's prompt must end at <|cot_start|> (built with_coc=False)")
        vs, ve = cfg.vlm.vision_start_token_id, cfg.vlm.vision_end_token_id
        starts = [i for i, t in enumerate(ids) if t == vs]
        ends = [i + 1 for i, t in enumerate(ids) if t == ve]
        views = len(cfg.window.cameras)
        if not starts or len(starts) != len(ends) or len(starts) % views:
            raise ValueError(
                f"streaming: the prompt has {len(starts)} <|vision_start|> and {len(ends)} "
                f"<|vision_end|>, expected the same number of frames for each of {views} views"
            )
        spans = list(zip(starts, ends, strict=True))
        per_view = len(spans) // views
        frames = tuple(tuple(spans[v * per_view : (v + 1) * per_view]) for v in range(views))
        sizes = {e - s for view in frames for s, e in view}
        if len(sizes) != 1:
            raise ValueError(f"streaming needs equal-sized frames, got sizes {sorted(sizes)}")
        return cls(frames, (frames[-1][-1][1], len(ids)))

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
        a label's text belongs to its slot, never to a frame (the authors'
        ``kv_shift_mode="vision_only"``)."""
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


def window_batch(builder: BatchBuilder, windows: Sequence[Window], *, first: bool) -> VLABatch:
    """The batch a streaming step takes, one window per clip: every frame for the clip's first window
    (a full prefill), each view's newest frame after; the prompt ids always describe the whole window."""
    return builder(windows, with_coc=False, newest_frames_only=not first)


class StreamingState:
    """The streaming cache of a batch of clips (one window per clip per ``step``, in clip order)."""

    def __init__(self, model: AlpamayoVLA, static: bool = False, pool: list[KVCache] | None = None) -> None:
        """``static``: allocate the cache before the first forward and keep its buffers from clip to
        clip while the layout's length stays (``KVCache.allocate``; the engine's, for CUDA graphs).
        ``pool``: idle static caches shared with other states (an AlpaSim driver's sessions): a state
        gives its cache back on ``reset`` and takes one of the clip's shape from it on a first step, so
        a new session reuses the buffers, and the CUDA graphs recorded over them, of one that ended."""
        self.model, self.static = model, static
        self.cache: KVCache | None = None
        self.layout: StreamingLayout | None = None  # fixed by a clip's first step
        self.steps = 0
        self.pool: list[KVCache] = [] if pool is None else pool
        self._slots: tuple[Tensor, Tensor, Tensor] | None = None  # the clip's shift and step slots

    def reset(self) -> None:
        """Start new clips: the next step is a full prefill again (a static cache goes to the pool)."""
        if self.static and self.cache is not None:
            self.pool.append(self.cache)
        self.cache, self.layout, self.steps, self._slots = None, None, 0, None

    def batch(self, builder: BatchBuilder, windows: Sequence[Window]) -> VLABatch:
        """The batch the next ``step`` takes for ``windows`` (see ``window_batch``). A prompt whose
        length differs from the clip's layout (a navigation text of another length in the tail) starts
        the clip's stream again: the state resets and the batch is a full one, so the step is exact."""
        if self.steps:
            batch = window_batch(builder, windows, first=False)
            if batch.input_ids.shape[1] == self.layout.length:
                return batch
            self.reset()
        return window_batch(builder, windows, first=True)

    @torch.no_grad()
    def step(self, batch: VLABatch, output_hidden_states: bool = False) -> Prefilled:
        """One window per clip, prefilled over the clip's cache: its logits [B, V] at ``<|cot_start|>``
        (``Prefilled.cache`` is the streaming cache itself; ``read_cache`` for decoding).

        The first step is a full prefill of ``batch`` (all frames); later steps take each view's newest
        frame only: build ``batch`` with ``self.batch``. ``output_hidden_states``: also the decoder's
        hidden states of the slots this step computed, and those slots.
        """
        return self.prefill(batch, self.encode(batch), output_hidden_states)

    @torch.no_grad()
    def encode(self, batch: VLABatch) -> tuple[Tensor, list[Tensor]]:
        """The vision tower over the batch's frames (all of them first, the newest ones after)."""
        return self.model.vlm.encode_images(batch.pixel_values, batch.image_grid_thw)

    def _check(self, batch: VLABatch) -> None:
        """A batch of the wrong kind would otherwise fail deep in the decoder, or not at all."""
        B, P = batch.input_ids.shape
        w = self.model.cfg.window
        first = self.steps == 0
        images = B * len(w.cameras) * (w.num_frames if first else 1)
        if batch.image_grid_thw.shape[0] != images:
            want = "every frame" if first else "the newest frame of each view"
            got = batch.image_grid_thw.shape[0]
            raise ValueError(
                f"streaming step {self.steps}: the batch holds {got} images, expected {images} "
                f"({want} of {B} windows); build it with StreamingState.batch"
            )
        if not first and P != self.layout.length:
            raise ValueError(
                f"streaming step {self.steps}: the window's prompt has {P} tokens, but the "
                f"layout of the clip's first window has {self.layout.length} (a navigation text of "
                "another token length changes the prompt: StreamingState.batch starts the stream again)"
            )

    @torch.no_grad()
    def prefill(
        self, batch: VLABatch, images: tuple[Tensor, list[Tensor]], output_hidden_states: bool = False
    ) -> Prefilled:
        """``step`` after the vision tower (benchmarks time ``encode`` and this apart)."""
        vlm = self.model.vlm
        self._check(batch)
        if self.cache is None:
            layouts = {StreamingLayout.from_ids(row, self.model.cfg) for row in batch.input_ids.tolist()}
            if len(layouts) != 1:
                raise ValueError(
                    "first streaming step: the clips' prompts differ in layout; one is needed (clips "
                    "whose navigation texts differ in token length stream apart)"
                )
            self.layout = layouts.pop()
            self.cache = self._first_cache(batch.input_ids.shape[0])
            self.steps = 1
            return prefill_prompt(self.model, batch, self.cache, images=images, hidden=output_hidden_states)
        layout, cache = self.layout, self.cache
        if self._slots is None:  # once per clip: each step's copy to the device would be a host sync
            device = batch.input_ids.device
            self._slots = tuple(t.to(device) for t in (*layout.shift(), layout.step_slots()))
        src, dst, slots = self._slots
        cache.move(src, dst)
        embeds, deepstack = vlm.embed(batch.input_ids[:, slots], images)
        out = vlm.model.language_model.overwrite(
            embeds,
            cache=cache,
            slots=slots,
            position_ids=cache.positions[:, :, slots],
            attention_mask=streaming_mask(layout, slots),
            deepstack=deepstack,
            output_hidden_states=output_hidden_states,
        )
        self.steps += 1
        logits = vlm.lm_head(out.last_hidden_state[:, -1])
        return Prefilled(logits, cache, out.hidden_states, slots if output_hidden_states else None)

    def _first_cache(self, batch: int) -> KVCache:
        length = self.layout.length
        for i, kept in enumerate(self.pool if self.static else []):
            if kept.capacity == length and kept.batch == batch:
                kept.clear()
                return self.pool.pop(i)
        return new_cache(self.model, length, 0, pre_rope=True, batch=batch if self.static else None)

    @torch.no_grad()
    def read_cache(self, room: int, into: KVCache | None = None) -> KVCache:
        """The prompt's KV after ``step``, keys rotated once at their slots' positions, as a plain
        (post-RoPE) cache with ``room`` slots past the prompt (``cache_room``) for decoding and the
        expert. ``into``: a cache to reuse (cleared first; a clip's engine keeps one), else a new one.
        Reading the pre-RoPE cache directly would re-rotate every prompt key on every decode token and
        every flow-matching step; the result is the same either way (the same rotation of the same
        keys). The streaming cache itself stays pre-RoPE and untouched, ready for the next shift."""
        c = self.cache
        if c is None or c.length != self.layout.length:
            raise ValueError("StreamingState.read_cache must follow step()")
        if into is None:
            into = new_cache(self.model, c.length, room)
        elif into.pre_rope or into.capacity < c.length + room:
            raise ValueError(
                f"read_cache: `into` must be a post-RoPE cache of capacity >= {c.length + room}, got "
                f"pre_rope={into.pre_rope}, capacity {into.capacity}"
            )
        into.clear()
        cos, sin = self.model.vlm.model.language_model.rotary_emb(c.positions)
        into.write_positions(c.positions)
        for i, (k, v) in enumerate(zip(c.keys, c.values, strict=True)):
            into.update(i, apply_rope(k, cos, sin), v)
        return into

    def decode(self, step: Prefilled, max_new_tokens: int = MAX_NEW_TOKENS, **decode_kwargs) -> Decoded:
        """Decode the CoC after ``step``'s prefill (see ``decode_after_prefill``) over ``read_cache``;
        every decode step reads the prompt plus the row's own generated tokens."""
        cache = self.read_cache(cache_room(self.model, max_new_tokens))
        logits = step.logits
        mask = torch.ones(logits.shape[0], self.layout.length, dtype=torch.bool, device=logits.device)
        return decode_after_prefill(
            self.model, logits, cache, mask, max_new_tokens=max_new_tokens, **decode_kwargs
        )
