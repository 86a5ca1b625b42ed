"""Lossless speculative CoC decoding with a DFlash drafter (greedy), one clip at a time.

Each round the drafter fills a block [last token, MASK x (B-1)] from the tapped target hidden states
of the last ``context_len`` committed tokens; the target verifies the whole block in one forward;
the matching prefix of the drafts plus the target's own next token (the bonus) is committed, the
cache is cut back to what was committed, and the context slides by the verified positions. The
output is the target's greedy CoC token for token: there is no output-rewriting heuristic, and the
stop rules (``<|cot_end|>``, ``max_new_tokens``) are those of ``decode_after_prefill``.
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from ..model.constrained import banned_ids, greedy
from ..model.drafter import Drafter, DrafterConfig
from ..model.kv_cache import KVCache
from ..model.vla import AlpamayoVLA
from .decode import MAX_NEW_TOKENS, Decoded, host_list
from .prefill import tapped


@dataclass
class SpecStats:
    """Draft acceptance of one speculative decode, or of many pooled: every statistic of speculative
    decoding (τ, acceptance per block position, the histogram) is computed here."""

    accepted: list[int] = field(default_factory=list)  # drafts accepted per round (0..B-1)
    lossless: bool = True  # set by callers that compare against plain greedy decoding
    clip: str | None = None  # the clip decoded, set by callers that report over clips

    @classmethod
    def pooled(cls, stats: Iterable[SpecStats]) -> SpecStats:
        """The rounds of several decodes as one (lossless only if every one was)."""
        stats = list(stats)
        return cls([a for s in stats for a in s.accepted], all(s.lossless for s in stats))

    @property
    def rounds(self) -> int:
        return len(self.accepted)

    @property
    def committed(self) -> int:
        """Tokens committed over all rounds (accepted drafts + one bonus each)."""
        return sum(a + 1 for a in self.accepted)

    @property
    def tau(self) -> float:
        """Mean tokens committed per target verify (accepted drafts + the bonus); NaN without rounds."""
        return self.committed / self.rounds if self.rounds else float("nan")

    def acceptance_by_position(self, block: int) -> list[float]:
        """P(the draft at block position k is accepted), k = 1..block-1: a draft counts only with every
        draft before it accepted. NaN without rounds."""
        n = self.rounds
        return [sum(a >= k for a in self.accepted) / n if n else float("nan") for k in range(1, block)]

    def histogram(self, block: int) -> list[int]:
        """Rounds by the number of drafts accepted, 0..block-1."""
        counts = [0] * block
        for a in self.accepted:
            counts[a] += 1
        return counts


@torch.no_grad()
def speculative_decode(
    model: AlpamayoVLA,
    drafter: Drafter,
    logits: Tensor,
    context: Tensor,
    cache: KVCache,
    *,
    max_new_tokens: int = MAX_NEW_TOKENS,
) -> tuple[Decoded, SpecStats]:
    """Decode after a prefill of one prompt (batch 1): ``logits`` [1, V] at ``<|cot_start|>``,
    ``context`` [1, >=1, taps*H] its tapped hidden states (the last ``context_len`` are used), and
    ``cache`` holding exactly the prompt, with room for ``cache_room(model, max_new_tokens,
    block_size)``. Returns the same ``Decoded`` as plain greedy decoding. The verify block attends to
    the cache in full and causally within itself, with no materialised mask."""
    if logits.shape[0] != 1:
        raise ValueError(f"speculative_decode runs one clip at a time, got batch {logits.shape[0]}")
    ids = model.token_ids
    cot_end, tfs = ids["cot_end"], ids["traj_future_start"]
    banned = banned_ids(ids, logits.device)
    embed, head = model.vlm.model.language_model.embed_tokens, model.vlm.lm_head
    C = drafter.cfg.context_len
    prompt_len = cache.length
    ctx = context[:, -C:]
    anchor = greedy(logits[0], banned)[None]  # [1]: the last committed token, on the device
    out = host_list(anchor)  # committed tokens; the last one is not in the cache yet
    stats = SpecStats()
    while cot_end not in out and len(out) < max_new_tokens:
        drafts = drafter.propose(embed, head, anchor, ctx, banned)[0]  # [blk-1]
        block = torch.cat([anchor, drafts])[None]  # [1, blk]
        n_cached = cache.length
        res = model.vlm(block, cache=cache, output_hidden_states=True)
        posterior = greedy(res.logits[0], banned)  # the target's next token after each block position
        hidden = tapped(res.hidden_states, drafter.cfg.target_layer_ids)
        del res  # compiled outputs (CUDA graphs): dead before the next round's graphs (Engine.step)
        # the round's one device-to-host transfer: the drafts and the target's tokens; accepted are the
        # drafts up to the first the target disagrees with, then the target's own token there
        both = host_list(torch.cat([drafts, posterior]))
        drafted, target = both[: len(drafts)], both[len(drafts) :]
        acc = next(
            (i for i, (d, t) in enumerate(zip(drafted, target[:-1], strict=True)) if d != t), len(drafted)
        )
        stats.accepted.append(acc)
        out += drafted[:acc] + [target[acc]]
        anchor = posterior[acc : acc + 1]  # the next round's anchor without a host-to-device copy
        cache.crop(n_cached + acc + 1)  # anchor + accepted drafts stay; rejected drafts go
        ctx = torch.cat([ctx, hidden[:, : acc + 1]], 1)[:, -C:]
    # the plain decoder's stop rules: the CoC ends at <|cot_end|> or after max_new_tokens tokens
    coc = out[: out.index(cot_end)] if cot_end in out else out
    coc = coc[:max_new_tokens]
    cache.crop(min(cache.length, prompt_len + len(coc)))  # drop anything cached past the CoC
    tail = coc[cache.length - prompt_len :] + [cot_end, tfs]
    model.vlm(torch.tensor([tail], device=logits.device), cache=cache)
    visible = torch.ones(1, cache.length, dtype=torch.bool, device=logits.device)
    return Decoded([coc], cache, visible, torch.tensor([cache.length - 1], device=logits.device)), stats


class ReferenceDrafter(nn.Module):
    """The perfect drafter of a known continuation: each round it proposes the reference tokens after
    those committed, so speculative decoding with it gives the ceiling τ of a CoC (full blocks, except
    those cut short at the end of the text). The one reference drafter of the drafter job's closed loop,
    the tests and the engine benchmark.

    ``follow(coc, cot_end)`` sets the continuation before each decode: the target's own greedy CoC.
    The target then keeps exactly the drafts that match the reference, so the drafter tracks what is
    committed from its own proposals and needs no view of the cache. With ``drafter``, each round also
    runs that drafter's forward (its tokens discarded): a benchmark pays a real drafter's cost. Were the
    target to decode other than the reference (a near-tie under other arithmetic), the proposals would
    only be accepted less.
    """

    def __init__(self, cfg: DrafterConfig, drafter: Drafter | None = None) -> None:
        super().__init__()
        self.cfg, self.drafter = cfg, drafter
        self.follow([], 0)

    def follow(self, coc: list[int], cot_end: int) -> None:
        """A new decode whose greedy CoC is ``coc``: the reference is ``coc`` + ``<|cot_end|>``."""
        self.ref = [*coc, cot_end]
        self.done = 1  # committed tokens: the first comes from the prefill's logits
        self._last: list[int] | None = None

    def reference(self, done: int) -> list[int]:
        """The block-size - 1 reference tokens after ``done`` committed ones; past the end anything
        (here the last token repeated): nothing is accepted past ``<|cot_end|>``. Always a full block,
        even when a target that strayed from the reference has decoded past its end."""
        last = len(self.ref) - 1
        return [self.ref[min(i, last)] for i in range(done, done + self.cfg.block_size - 1)]

    def draft(self, done: int) -> list[int]:
        """The drafts proposed after ``done`` committed tokens: the reference (tests override this to
        make a drafter err)."""
        return self.reference(done)

    def propose(self, embed, head, anchor: Tensor, ctx: Tensor, banned: Tensor | None = None) -> Tensor:
        if self.drafter is not None:
            self.drafter.propose(embed, head, anchor, ctx, banned)  # the drafting cost only
        if self._last is not None:  # the last round kept the drafts matching the reference, then the bonus
            ref = self.reference(self.done)
            pairs = enumerate(zip(self._last, ref, strict=True))
            accepted = next((i for i, (d, r) in pairs if d != r), len(self._last))
            self.done += accepted + 1
        self._last = self.draft(self.done)
        return torch.tensor([self._last], device=anchor.device)

    def compile(self, *args, **kwargs) -> None:
        """This module has no forward of its own: compiling it compiles the drafter whose cost it pays."""
        if self.drafter is not None:
            self.drafter.compile(*args, **kwargs)
