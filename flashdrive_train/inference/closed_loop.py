"""Closed-loop drafting: draft and verify against the frozen target on held-out windows (reference
note B), as the drafter is measured: τ, its ceiling under the perfect drafter, and whether the
speculative CoC equals plain greedy decoding.

Each held-out sample is a rollout: its last window is drafted, under a full prefill when the rollout
is that window alone, else under the streaming state after the earlier windows were streamed (the
contexts the engine serves the drafter)."""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch

from ..data.batch import BatchBuilder
from ..data.windows import Window
from ..metrics import ratio_se
from ..model.drafter import Drafter
from ..model.kv_cache import KVCache
from ..model.vla import AlpamayoVLA
from ..progress import track
from .decode import cache_room, decode_after_prefill, new_cache
from .prefill import prefill
from .speculative import ReferenceDrafter, SpecStats, speculative_decode
from .streaming import StreamingState

log = logging.getLogger(__name__)


@torch.no_grad()
def drafting_prefill(
    target: AlpamayoVLA,
    drafter: Drafter,
    builder: BatchBuilder,
    rollout: Sequence[Window],
    max_new_tokens: int,
) -> tuple[torch.Tensor, torch.Tensor, KVCache]:
    """(logits [1, V] at ``<|cot_start|>``, the drafter's context, a cache holding exactly the prompt,
    with room to decode ``max_new_tokens``) of the rollout's last window: a full prefill for a
    one-window rollout, else the streaming state's step after the earlier windows, its context the
    tapped states of the slots it recomputed (what the engine's streaming + speculative path hands
    the drafter)."""
    state = StreamingState(target) if len(rollout) > 1 else None
    for w in rollout[:-1]:
        state.step(state.batch(builder, [w]))
    last = [rollout[-1]]
    batch = state.batch(builder, last) if state is not None else builder(last, with_coc=False)
    room = cache_room(target, max_new_tokens, drafter.cfg.block_size)
    cache = new_cache(target, batch.input_ids.shape[1], room)
    pre = prefill(target, batch, cache, stream=state, hidden=True)
    return pre.logits, pre.drafter_context(drafter.cfg), pre.cache


@torch.no_grad()
def closed_loop(
    target: AlpamayoVLA,
    drafter: Drafter,
    builder: BatchBuilder,
    rollouts: Sequence[Sequence[Window]],
    max_new_tokens: int,
    progress: str | None = None,
) -> tuple[list[tuple[SpecStats, SpecStats]], float, float]:
    """Per rollout (its last window, see ``drafting_prefill``): speculative decoding with ``drafter``
    and with a perfect drafter (the ceiling), both checked against plain greedy decoding.
    ``progress``: the description to count the rollouts under (None inside Lightning's validation
    loop, whose own bar counts the batches). Returns ([(stats, ceiling)], seconds plain, seconds spec)."""
    drafter.eval()
    perfect = ReferenceDrafter(drafter.cfg)
    cot_end = target.token_ids["cot_end"]
    out, t_plain, t_spec = [], 0.0, 0.0
    for rollout in rollouts if progress is None else track(rollouts, progress, unit="rollouts"):
        w = rollout[-1]
        logits, ctx, cache = drafting_prefill(target, drafter, builder, rollout, max_new_tokens)
        prompt_len = cache.length
        t = time.perf_counter()
        mask = torch.ones(1, prompt_len, dtype=torch.bool, device=logits.device)
        ref = decode_after_prefill(target, logits, cache, mask, max_new_tokens=max_new_tokens)
        t_plain += time.perf_counter() - t
        cache.crop(prompt_len)
        t = time.perf_counter()
        dec, stats = speculative_decode(target, drafter, logits, ctx, cache, max_new_tokens=max_new_tokens)
        t_spec += time.perf_counter() - t
        if dec.coc != ref.coc:  # exact in exact arithmetic; fp32 near-ties can flip an argmax
            log.warning(
                "drafter: speculative CoC of %s@%d differs from plain greedy (a near-tie?)",
                w.clip_id,
                w.t0_us,
            )
        stats.lossless, stats.clip = dec.coc == ref.coc, w.clip_id
        cache.crop(prompt_len)
        perfect.follow(ref.coc[0], cot_end)
        _, ceiling = speculative_decode(target, perfect, logits, ctx, cache, max_new_tokens=max_new_tokens)
        ceiling.clip = w.clip_id
        out.append((stats, ceiling))
    drafter.train()
    return out, t_plain, t_spec


def summarize(pairs: list[tuple[SpecStats, SpecStats]], block: int) -> dict[str, Any]:
    """The closed loop's figures over windows: τ of the drafter and of the perfect drafter on the same
    CoCs, acceptance by block position, the acceptance histograms, and the lossless fraction."""
    drafted = SpecStats.pooled(s for s, _ in pairs)
    ceiling = SpecStats.pooled(c for _, c in pairs)

    def se(stats: list[SpecStats]) -> float:  # over clips, the independent units
        clips = [s.clip for s in stats]
        if None in clips:
            return float("nan")
        return ratio_se([s.committed for s in stats], [s.rounds for s in stats], clips)

    return {
        "tau": drafted.tau,
        "tau_se": se([s for s, _ in pairs]),
        "tau_ceiling": ceiling.tau,
        "tau_ceiling_se": se([c for _, c in pairs]),
        "tau_ratio": drafted.tau / ceiling.tau,
        "acceptance_by_position": drafted.acceptance_by_position(block),
        "lossless_fraction": float(np.mean([s.lossless for s, _ in pairs])),
        "rounds": drafted.rounds,
        "windows": len(pairs),
        "accepted_histogram": drafted.histogram(block),
        "ceiling_histogram": ceiling.histogram(block),
    }
