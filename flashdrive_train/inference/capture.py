"""Hidden-state capture from a frozen target: its greedy CoC per window and the tapped decoder layers'
hidden states over prompt + CoC + ``<|cot_end|>``, the features a DFlash drafter learns from.

Either under a full prefill of the window (``capture``) or under the streaming state, the earlier
windows of a rollout streamed first (``capture_streaming``), as the drafter is served.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from ..data.batch import BatchBuilder, VLABatch
from ..data.windows import Window
from ..model.vla import AlpamayoVLA
from .decode import cache_room, decode_after_prefill, new_cache
from .prefill import Prefilled, prefill, tapped
from .streaming import StreamingState

# ids [B, T], feats [B, T, F], the first CoC index, the <|cot_end|> index per row
Captured = tuple[Tensor, Tensor, int, list[int]]


@torch.no_grad()
def capture(
    target: AlpamayoVLA,
    builder: BatchBuilder,
    windows: Sequence[Window],
    layer_ids: Sequence[int],
    max_new_tokens: int,
) -> Captured:
    """The target's greedy CoC per window and the tapped hidden states over prompt + CoC + cot_end,
    under a full prefill.

    One prefill serves both: its hidden states cover the prompt, the cache (cut back to the prompt)
    then takes the teacher-forced CoC + ``<|cot_end|>`` in one forward for the rest (exact: the KV of
    a cached prefix equal the full forward's). Returns (ids [B, T], feats [B, T, F], first CoC index,
    cot_end index per row)."""
    gen = builder(windows, with_coc=False)
    cache = new_cache(target, gen.input_ids.shape[1], cache_room(target, max_new_tokens))
    pre = prefill(target, gen, cache, padded=True, hidden=True)
    return _decode_and_capture(target, builder, gen, pre.tapped(layer_ids), pre, layer_ids, max_new_tokens)


@torch.no_grad()
def capture_streaming(
    target: AlpamayoVLA,
    builder: BatchBuilder,
    rollouts: Sequence[Sequence[Window]],
    layer_ids: Sequence[int],
    max_new_tokens: int,
) -> Captured:
    """``capture`` for the last window of each rollout under the streaming state (the earlier windows
    streamed first), as the drafter is served. Only the prompt positions the last step recomputed
    (newest frames, history/text tail) have features; the context never reaches further back."""
    state = StreamingState(target)
    n = len(rollouts[0])
    for k in range(n - 1):
        state.step(state.batch(builder, [r[k] for r in rollouts]))
    batch = state.batch(builder, [r[-1] for r in rollouts])
    cache = new_cache(target, batch.input_ids.shape[1], cache_room(target, max_new_tokens))
    pre = prefill(target, batch, cache, stream=state, hidden=True)
    feats = pre.tapped(layer_ids)
    prompt_feats = feats.new_zeros(feats.shape[0], state.layout.length, feats.shape[-1])
    prompt_feats[:, pre.slots if pre.slots is not None else slice(None)] = feats
    return _decode_and_capture(target, builder, batch, prompt_feats, pre, layer_ids, max_new_tokens)


def _decode_and_capture(
    target: AlpamayoVLA,
    builder: BatchBuilder,
    prompt: VLABatch,
    prompt_feats: Tensor,
    pre: Prefilled,
    layer_ids: Sequence[int],
    max_new_tokens: int,
) -> Captured:
    """Decode the CoC greedily after a prefill, then run it (+ ``<|cot_end|>``) back through the
    prompt's cache for its hidden states."""
    prompt_ids = prompt.input_ids
    B, P = prompt_ids.shape
    cache, prompt_mask = pre.cache, prompt.attention_mask.bool()
    dec = decode_after_prefill(target, pre.logits, cache, prompt_mask, max_new_tokens=max_new_tokens)
    cache.crop(P)
    cot_end = target.token_ids["cot_end"]
    rows = [c + [cot_end] for c in dec.coc]
    T = max(map(len, rows))
    coc = torch.full((B, T), builder.pad_id, dtype=torch.long, device=prompt_ids.device)
    mask = torch.zeros(B, P + T, dtype=torch.bool, device=prompt_ids.device)
    mask[:, :P] = prompt_mask
    for r, row in enumerate(rows):
        coc[r, : len(row)] = torch.tensor(row)
        mask[r, P : P + len(row)] = True
    tail = target.vlm(coc, attention_mask=mask, cache=cache, output_hidden_states=True)
    feats = torch.cat([prompt_feats, tapped(tail.hidden_states, layer_ids)], 1)
    ends = [P + len(row) - 1 for row in rows]  # <|cot_end|>
    return torch.cat([prompt_ids, coc], 1), feats, P, ends
