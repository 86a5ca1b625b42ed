"""The prefill every inference path starts from: a prompt ending at ``<|cot_start|>`` run into a decode
cache, giving the logits at each row's last prompt token and, when asked, the hidden states the
drafter and the hidden-state capture read.

``prefill`` is the one entry, full or streaming: with a ``stream`` (a clip's ``StreamingState``) the
window is a streaming step over the clip's cache, rotated once into the decode cache afterwards; the
stream's own first step is a full prefill (``prefill_prompt``) into its pre-RoPE cache.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import torch
from torch import Tensor

from ..data.batch import VLABatch
from ..model.drafter import DrafterConfig
from ..model.kv_cache import KVCache
from ..model.vla import AlpamayoVLA

Images = tuple[Tensor, list[Tensor]]  # ``AlpamayoVLM.encode_images``' output


@dataclass
class Prefilled:
    logits: Tensor  # [B, V] at each row's last prompt token
    cache: KVCache  # holding the prompt's KV
    hidden: tuple[Tensor, ...] | None = None  # every layer's hidden states of the positions computed
    slots: Tensor | None = None  # the prompt slots ``hidden`` covers; None: all of them

    def tapped(self, layer_ids: Sequence[int]) -> Tensor:
        """[B, T, taps*H]: the tapped decoder layers' outputs at the positions computed."""
        if self.hidden is None:
            raise ValueError("this prefill kept no hidden states: run it with hidden=True")
        return tapped(self.hidden, layer_ids)

    def drafter_context(self, cfg: DrafterConfig) -> Tensor:
        """The DFlash drafter's context: the tapped states of the last ``context_len`` positions
        computed (a streaming step's are the slots it recomputed: the context never reaches further)."""
        return self.tapped(cfg.target_layer_ids)[:, -cfg.context_len :]


def tapped(hidden_states: Sequence[Tensor], layer_ids: Sequence[int]) -> Tensor:
    """[B, T, taps*H]: the outputs of the tapped decoder layers (DFlash's ``extract_context_feature``)."""
    return torch.cat([hidden_states[i + 1] for i in layer_ids], -1)


class Stream(Protocol):
    """A clip's streaming state as ``prefill`` uses it (``streaming.StreamingState``)."""

    def prefill(self, batch: VLABatch, images: Images, output_hidden_states: bool = False) -> Prefilled: ...

    def read_cache(self, room: int, into: KVCache | None = None) -> KVCache: ...


@torch.no_grad()
def prefill_prompt(
    model: AlpamayoVLA,
    batch: VLABatch,
    cache: KVCache,
    *,
    images: Images | None = None,
    padded: bool = False,
    hidden: bool = False,
) -> Prefilled:
    """A full prefill of ``batch``'s prompts into the empty ``cache``. ``images``: the vision tower's
    output when the caller ran it (else it runs here); ``padded``: rows are right-padded, so the batch's
    attention mask is applied and each row's logits are taken at its last real token (without it the
    prompt attends causally, unmasked, and the logits are the last column's)."""
    pixels = None if images is not None else batch.pixel_values
    mask = batch.attention_mask if padded else None
    out = model.vlm(
        batch.input_ids,
        pixels,
        batch.image_grid_thw,
        attention_mask=mask,
        cache=cache,
        images=images,
        output_hidden_states=hidden,
        logits_to_keep=1,
    )
    if padded:  # the head over each row's last real position only, never over the whole prompt
        last = batch.attention_mask.long().sum(1) - 1
        logits = model.vlm.lm_head(out.last_hidden_state[torch.arange(len(last)), last])
    else:
        logits = out.logits[:, -1]
    return Prefilled(logits, cache, out.hidden_states)


@torch.no_grad()
def prefill(
    model: AlpamayoVLA,
    batch: VLABatch,
    cache: KVCache,
    *,
    stream: Stream | None = None,
    images: Images | None = None,
    padded: bool = False,
    hidden: bool = False,
) -> Prefilled:
    """``batch``'s prompts prefilled into the empty decode ``cache`` (post-RoPE, room to decode), in full
    or, with ``stream``, as the clip's next streaming step (the batch built by ``stream.batch``; no
    padding) whose prompt KV are then rotated into ``cache``."""
    if stream is None:
        return prefill_prompt(model, batch, cache, images=images, padded=padded, hidden=hidden)
    if images is None:
        images = model.vlm.encode_images(batch.pixel_values, batch.image_grid_thw)
    out = stream.prefill(batch, images, output_hidden_states=hidden)
    room = cache.capacity - batch.input_ids.shape[1]
    return Prefilled(out.logits, stream.read_cache(room, cache), out.hidden, out.slots)
