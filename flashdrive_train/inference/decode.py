"""Prefill a prompt and decode the chain of causation until ``<|traj_future_start|>`` is in the cache.

Alpamayo's rules: the ``<i*>`` trajectory tokens are never sampled (ExpertLogitsProcessor), and
generation stops one token after ``<|traj_future_start|>`` so that token's KV is cached before the
expert runs (StopAfterEOS). Rows of a batch are right-padded; padding slots stay masked.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from ..data.batch import VLABatch
from ..model.constrained import ban, banned_ids, greedy
from ..model.kv_cache import KVCache
from ..model.vla import AlpamayoVLA
from .prefill import prefill_prompt

MAX_NEW_TOKENS = 64  # the decoders' default CoC budget


def cache_room(model: AlpamayoVLA, max_new_tokens: int, draft_block: int = 0) -> int:
    """Cache slots a clip needs past its prompt: the CoC, ``<|cot_end|>`` and ``<|traj_future_start|>``,
    one verify block of ``draft_block`` tokens beyond the committed ones (speculative decoding) and the
    expert's action tokens, which it writes past the cache as scratch (``KVCache.read``)."""
    return max_new_tokens + 2 + draft_block + model.n_waypoints


def new_cache(
    model: AlpamayoVLA,
    prompt_len: int,
    room: int,
    pre_rope: bool = False,
    batch: int | None = None,
    bucket: int | None = None,
) -> KVCache:
    """An empty static cache of the VLM for a prompt of ``prompt_len`` tokens plus ``room``; with
    ``batch``, its buffers allocated now in the language model's dtype and device (``KVCache.allocate``:
    the engine's, for CUDA graphs), else on the first write; ``bucket``: see ``KVCache``."""
    text = model.cfg.vlm.text
    cache = KVCache(text.num_hidden_layers, prompt_len + room, pre_rope=pre_rope, bucket=bucket)
    if batch is not None:
        weight = next(model.vlm.model.language_model.parameters())
        cache.allocate(batch, text.num_key_value_heads, text.head_dim, weight.dtype, weight.device)
    return cache


@dataclass
class Decoded:
    coc: list[list[int]]  # generated CoC ids per row, without <|cot_end|> / <|traj_future_start|>
    cache: KVCache  # prompt + generated tokens, <|traj_future_start|> included
    visible: Tensor  # [B, S] bool: real slots through <|traj_future_start|> (what the expert reads)
    traj_future_start: Tensor  # [B] slot of <|traj_future_start|>


HOST_RANGE = "host sync"  # torch.profiler's name for a device-to-host copy of values the host needs


def host_list(t: Tensor) -> list:
    """``t.tolist()``, under a profiler range: on CUDA each is a wait for the device (the per-stage
    profile counts them, ``profiling.host_syncs``)."""
    with torch.profiler.record_function(HOST_RANGE):
        return t.tolist()


def _pick(
    logits: Tensor, banned: Tensor, temperature: float, top_p: float, generator: torch.Generator | None
) -> Tensor:
    if temperature <= 0:
        return greedy(logits, banned)
    probs = torch.softmax(ban(logits, banned).float() / temperature, -1)
    sorted_p, idx = probs.sort(-1, descending=True)
    keep = sorted_p.cumsum(-1) - sorted_p < top_p  # smallest set whose mass reaches top_p
    sorted_p = sorted_p * keep
    choice = torch.multinomial(sorted_p / sorted_p.sum(-1, keepdim=True), 1, generator=generator)
    return idx.gather(-1, choice).squeeze(-1)


@torch.no_grad()
def decode_coc(
    model: AlpamayoVLA,
    batch: VLABatch,
    *,
    max_new_tokens: int = MAX_NEW_TOKENS,
    temperature: float = 0.0,
    top_p: float = 1.0,
    generator: torch.Generator | None = None,
    cache: KVCache | None = None,
) -> Decoded:
    """Prefill ``batch``'s right-padded prompts, each ending at ``<|cot_start|>``, and decode each row's
    CoC (greedy at temperature 0)."""
    P = batch.input_ids.shape[1]
    cache = cache if cache is not None else new_cache(model, P, cache_room(model, max_new_tokens))
    pre = prefill_prompt(model, batch, cache, padded=True)
    return decode_after_prefill(
        model,
        pre.logits,
        cache,
        batch.attention_mask.bool(),
        max_new_tokens=max_new_tokens,
        temperature=temperature,
        top_p=top_p,
        generator=generator,
    )


@torch.no_grad()
def decode_after_prefill(
    model: AlpamayoVLA,
    logits: Tensor,
    cache: KVCache,
    mask: Tensor,
    *,
    max_new_tokens: int = MAX_NEW_TOKENS,
    temperature: float = 0.0,
    top_p: float = 1.0,
    generator: torch.Generator | None = None,
) -> Decoded:
    """Decode from a prefilled cache: ``logits`` [B, V] at each row's last prompt token, ``mask`` [B, S]
    the cache slots each row may read. A step reads the prompt slots plus the row's own generated
    tokens, so nothing stale or empty in the cache is ever attended: while every slot is readable (one
    clip, or rows without padding) the token attends with no mask, else under the explicit one.

    A row that reaches ``max_new_tokens`` without ``<|cot_end|>`` gets ``<|cot_end|>`` and
    ``<|traj_future_start|>`` appended, so every row ends with the latter in the cache.
    """
    ids = model.token_ids
    cot_end, tfs = ids["cot_end"], ids["traj_future_start"]
    device = logits.device
    banned = banned_ids(ids, device)
    B = logits.shape[0]
    if mask.shape != (B, cache.length):
        raise ValueError(f"mask must be [B, cache length] = [{B}, {cache.length}], got {tuple(mask.shape)}")
    coc: list[list[int]] = [[] for _ in range(B)]
    state = torch.zeros(B, dtype=torch.long, device=device)  # 0 CoC, 1 need tfs, 2 done
    tfs_slot = torch.full((B,), -1, dtype=torch.long, device=device)
    # every slot readable so far (then a decode step needs no mask): the prompt's, read once, and each
    # step's from the host copy below
    unmasked = host_list(mask.all().reshape(1))[0]
    for step in range(max_new_tokens + 2):
        nxt = _pick(logits, banned, temperature, top_p, generator)
        force_end = (state == 0) & (step >= max_new_tokens)
        nxt = torch.where(force_end, torch.full_like(nxt, cot_end), nxt)
        nxt = torch.where(state == 1, torch.full_like(nxt, tfs), nxt)  # after <|cot_end|> comes tfs
        active = state < 2
        was = state
        slot = cache.length
        tfs_slot = torch.where(active & (nxt == tfs), torch.full_like(tfs_slot, slot), tfs_slot)
        mask = torch.cat([mask, active[:, None]], 1)
        state = torch.where(active & (nxt == tfs), torch.full_like(state, 2), state)
        state = torch.where((state == 0) & (nxt == cot_end), torch.ones_like(state), state)
        # the one device-to-host transfer of a token: the control flow below needs these values
        toks, before, after = host_list(torch.stack([nxt, was, state]))
        for b in range(B):
            if before[b] == 0 and toks[b] != cot_end:  # an active row still in its CoC
                coc[b].append(toks[b])
        if all(s == 2 for s in before):  # no row was active
            mask = mask[:, :-1]
            break
        step_ids = torch.where(active, nxt, torch.zeros_like(nxt))[:, None]
        unmasked = unmasked and all(s < 2 for s in before)
        logits = model.vlm(step_ids, attention_mask=None if unmasked else mask, cache=cache).logits[:, -1]
        if all(s == 2 for s in after):
            break
    slots = torch.arange(cache.length, device=device)
    visible = mask[:, : cache.length] & (slots[None] <= tfs_slot[:, None])
    return Decoded(coc, cache, visible, tfs_slot)
