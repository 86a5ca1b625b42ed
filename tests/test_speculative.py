"""Speculative decoding is lossless: the same CoC and cache as plain greedy decoding, whatever the
drafter proposes (a random drafter, a perfect one, one that errs at a given block position)."""

import pytest
import torch
from helpers.models import builder_for, clip_windows, make_model

from flashdrive_train.inference.decode import cache_room, decode_coc, new_cache
from flashdrive_train.inference.prefill import prefill
from flashdrive_train.inference.speculative import ReferenceDrafter, SpecStats, speculative_decode
from flashdrive_train.model.drafter import Drafter, drafter_config_for

MAX_NEW = 20


class OracleDrafter(ReferenceDrafter):
    """The perfect drafter, with a wrong token at block position ``wrong_at`` (None: never); it checks
    that the reference drafter's own count of committed tokens agrees with the cache."""

    def __init__(self, cfg, reference: list[int], cache, prompt_len: int, wrong_at: int | None, vocab: int):
        super().__init__(cfg)
        self.follow(reference[:-1], reference[-1])
        self.cache, self.prompt_len, self.wrong_at = cache, prompt_len, wrong_at

    def propose(self, embed, head, anchor, ctx, banned):
        assert self.ref[self.cache.length - self.prompt_len] == int(anchor[0])
        return super().propose(embed, head, anchor, ctx, banned)

    def draft(self, done):
        assert done == self.cache.length - self.prompt_len + 1  # the cached tokens and the anchor
        nxt = super().draft(done)
        if self.wrong_at is not None:
            nxt[self.wrong_at] = (nxt[self.wrong_at] + 1) % 200
        return nxt


def plain(model, builder, window):
    return decode_coc(model, builder([window], with_coc=False), max_new_tokens=MAX_NEW)


def prefill_with_context(model, drafter, batch):
    """(logits, the drafter's context, the prompt's cache with room for a speculative decode)."""
    room = cache_room(model, MAX_NEW, drafter.cfg.block_size)
    pre = prefill(model, batch, new_cache(model, batch.input_ids.shape[1], room), hidden=True)
    return pre.logits, pre.drafter_context(drafter.cfg), pre.cache


@pytest.mark.parametrize("block", [4, 8, 16])
def test_speculative_equals_greedy(block):
    model = make_model(layers=2)
    b = builder_for(model)
    torch.manual_seed(0)
    drafter = Drafter(drafter_config_for(model.cfg, block_size=block)).eval()
    for seed in range(3):  # three clips
        window = clip_windows(model, 1, seed=seed)[0]
        ref = plain(model, b, window)
        full = b([window], with_coc=False)
        cases = [("random drafter", None), ("oracle", None), ("oracle", (seed * 3) % (block - 1))]
        for name, wrong_at in cases:
            logits, ctx, cache = prefill_with_context(model, drafter, full)
            d = drafter
            if name == "oracle":
                d = OracleDrafter(
                    drafter.cfg,
                    ref.coc[0] + [model.token_ids["cot_end"]],
                    cache,
                    cache.length,
                    wrong_at,
                    model.cfg.vlm.text.vocab_size,
                )
            dec, stats = speculative_decode(model, d, logits, ctx, cache, max_new_tokens=MAX_NEW)
            assert dec.coc == ref.coc, (name, wrong_at, seed)
            assert torch.equal(dec.traj_future_start, ref.traj_future_start)
            assert dec.cache.length == ref.cache.length
            for k_ours, k_ref in zip(dec.cache.keys, ref.cache.keys, strict=True):
                torch.testing.assert_close(k_ours, k_ref, rtol=0, atol=1e-4)
            if name == "oracle" and wrong_at is None:
                assert max(stats.accepted) == block - 1  # full blocks accepted
            if name == "oracle" and wrong_at is not None:
                assert max(stats.accepted) <= wrong_at


@pytest.mark.parametrize("wrong_at", [None, 0, 2])  # full block accepted, nothing accepted, 2 accepted
def test_context_slides_by_the_verified_positions(wrong_at):
    """After a round that accepts a drafts, the context's newest a+1 entries are the tapped hidden
    states of the anchor and the accepted drafts, at their positions in a full forward."""
    model = make_model(layers=2)
    b = builder_for(model)
    torch.manual_seed(0)
    drafter = Drafter(drafter_config_for(model.cfg, block_size=4, context_len=8)).eval()
    window = clip_windows(model, 1, seed=0)[0]
    ref = plain(model, b, window)
    seq = ref.coc[0]
    full = b([window], with_coc=False)
    seen = []

    class Spy(OracleDrafter):
        def propose(self, embed, head, anchor, ctx, banned):
            seen.append(ctx.clone())
            return super().propose(embed, head, anchor, ctx, banned)

    logits, ctx0, cache = prefill_with_context(model, drafter, full)
    spy = Spy(drafter.cfg, seq + [model.token_ids["cot_end"]], cache, cache.length, wrong_at, 0)
    speculative_decode(model, spy, logits, ctx0, cache, max_new_tokens=MAX_NEW)
    # the reference: tapped hidden states of prompt + CoC from one full forward
    ids = torch.cat([full.input_ids, torch.tensor([seq])], 1)
    with torch.no_grad():
        out = model.vlm(ids, full.pixel_values, full.image_grid_thw, output_hidden_states=True)
    feats = torch.cat([out.hidden_states[i + 1] for i in drafter.cfg.target_layer_ids], -1)
    P = full.input_ids.shape[1]
    per_round = 4 if wrong_at is None else wrong_at + 1  # tokens cached per round: anchor + accepted
    for r in range(3):  # round r sees the 8 newest cached tokens
        end = P + r * per_round
        torch.testing.assert_close(seen[r], feats[:, end - 8 : end], rtol=0, atol=1e-4)


def test_spec_stats_golden():
    """τ, acceptance by position and the histogram of block-4 rounds, pooled over two decodes."""
    s = SpecStats.pooled([SpecStats([3, 0]), SpecStats([1, 3], lossless=False)])
    assert s.accepted == [3, 0, 1, 3] and s.rounds == 4 and not s.lossless
    assert s.tau == (4 + 1 + 2 + 4) / 4
    assert s.acceptance_by_position(4) == [3 / 4, 2 / 4, 2 / 4]
    assert s.histogram(4) == [1, 1, 0, 2]
    empty = SpecStats()
    assert empty.tau != empty.tau and all(a != a for a in empty.acceptance_by_position(4))  # NaN: no rounds
    assert empty.histogram(3) == [0, 0, 0]


def test_reference_drafter_always_proposes_a_full_block():
    """A target that strays from the reference can decode past its end: the drafts stay a full block of
    ids (an empty one would reach the target's embedding as a float tensor)."""
    cfg = drafter_config_for(make_model(layers=1).cfg, block_size=4)
    d = ReferenceDrafter(cfg)
    d.follow([5, 6], 9)
    assert d.reference(1) == [6, 9, 9] and d.reference(2) == [9, 9, 9] and d.reference(40) == [9, 9, 9]
    anchor = torch.tensor([5])
    assert d.propose(None, None, anchor, None).tolist() == [[6, 9, 9]]  # done = 1
    for _ in range(20):  # every round fully "accepted": the count runs far past the reference
        out = d.propose(None, None, anchor, None)
    assert d.done == 1 + 20 * 4 and out.dtype == torch.long and out.tolist() == [[9, 9, 9]]
