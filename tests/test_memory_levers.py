"""The memory levers the real recipes run change memory, not results: activation checkpointing of the
expert and drafter layers, the drafter's chunked cross-entropy, and anchor sampling per window."""

import torch
from helpers.models import tiny_inputs, tiny_vla

from flashdrive_train.data.batch import IGNORE
from flashdrive_train.jobs.drafter import position_weights, sample_anchors, weighted_block_ce
from flashdrive_train.model.drafter import Drafter, drafter_config_for
from flashdrive_train.model.kv_cache import KVCache
from flashdrive_train.model.vla import action_positions


def _grads(params):
    return [p.grad.clone() for p in params]


def test_chunked_cross_entropy_equals_the_unchunked_loss_and_gradients():
    g = torch.Generator().manual_seed(0)
    n, blk, hidden_size, vocab = 13, 8, 16, 97
    head = torch.nn.Linear(hidden_size, vocab, bias=False)
    hidden = torch.randn(n, blk - 1, hidden_size, generator=g, requires_grad=True)
    labels = torch.randint(0, vocab, (n, blk - 1), generator=g)
    labels[3, 4:] = IGNORE  # blocks that run past cot_end
    labels[11, 1:] = IGNORE
    w = position_weights(blk, 3.0)
    out = {}
    for chunk in (None, 4, 1, 64):
        hidden.grad, head.weight.grad = None, None
        loss, acc = weighted_block_ce(hidden, head, labels, w, chunk)
        loss.backward()
        out[chunk] = (loss.detach(), acc, hidden.grad.clone(), head.weight.grad.clone())
    ref = out[None]
    for chunk in (4, 1, 64):
        for a, b in zip(out[chunk], ref, strict=True):
            torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)
    # the reference itself: the weighted mean of per-token cross-entropies over valid positions
    ce = torch.nn.functional.cross_entropy(
        head(hidden).transpose(1, 2), labels, ignore_index=IGNORE, reduction="none"
    )
    valid = labels != IGNORE
    want = (ce * w * valid).sum() / (w * valid).sum()
    torch.testing.assert_close(ref[0], want.detach())


def test_expert_checkpointing_keeps_the_loss_and_gradients():
    model = tiny_vla()
    input_ids, pv, grid, layouts = tiny_inputs(model)
    cache = KVCache(model.cfg.vlm.text.num_hidden_layers, input_ids.shape[1] + model.n_waypoints)
    with torch.no_grad():
        model.vlm(input_ids=input_ids, pixel_values=pv, image_grid_thw=grid, cache=cache)
    tfs = torch.tensor([lay.traj_future_start for lay in layouts])
    pos = action_positions(cache.positions, tfs, model.n_waypoints)
    visible = torch.ones(input_ids.shape, dtype=torch.bool)
    g = torch.Generator().manual_seed(1)
    actions, noise = (torch.randn(2, model.n_waypoints, 2, generator=g) for _ in range(2))
    t = torch.tensor([0.2, 0.9])
    params = list(model.expert.parameters()) + list(model.action_in_proj.parameters())
    runs = []
    for ckpt in (False, True):
        model.zero_grad(set_to_none=True)
        model.expert.checkpoint_layers = ckpt
        loss = model.flow_matching_loss(actions, cache, pos, visible, noise=noise, t=t)
        loss.backward()
        runs.append((loss.detach(), _grads(params)))
    model.expert.checkpoint_layers = False
    assert torch.equal(runs[0][0], runs[1][0])
    for a, b in zip(runs[0][1], runs[1][1], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)


def test_drafter_checkpointing_keeps_the_loss_and_gradients():
    target = tiny_vla()
    torch.manual_seed(0)
    drafter = Drafter(drafter_config_for(target.cfg, block_size=4, context_len=3))
    cfg = drafter.cfg
    g = torch.Generator().manual_seed(2)
    anchor = torch.randint(0, 50, (5,), generator=g)
    ctx = torch.randn(5, 3, len(cfg.target_layer_ids) * cfg.hidden_size, generator=g)
    labels = torch.randint(0, 50, (5, 3), generator=g)
    lm = target.vlm
    runs = []
    for ckpt in (False, True):
        drafter.zero_grad(set_to_none=True)
        drafter.checkpoint_layers = ckpt
        hidden = drafter.hidden(lm.model.language_model.embed_tokens, anchor, ctx)
        loss, _ = weighted_block_ce(hidden, lm.lm_head, labels, position_weights(4, 2.0), 2)
        loss.backward()
        runs.append((loss.detach(), _grads(drafter.parameters())))
    assert torch.equal(runs[0][0], runs[1][0])
    for a, b in zip(runs[0][1], runs[1][1], strict=True):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-7)


def test_anchor_sampling_keeps_k_blocks_per_window_in_order():
    parts = [
        (torch.arange(10), torch.arange(10)[:, None].expand(10, 3), torch.arange(10)[:, None] * 2),
        (torch.arange(3) + 100, torch.zeros(3, 3), torch.zeros(3, 1)),
    ]
    kept = sample_anchors(parts, 4, torch.Generator().manual_seed(0))
    ids = kept[0][0]
    assert len(ids) == 4 and torch.equal(ids, ids.sort().values) and len(set(ids.tolist())) == 4
    assert torch.equal(kept[0][1][:, 0], ids) and torch.equal(kept[0][2][:, 0], ids * 2)  # rows stay together
    assert torch.equal(kept[1][0], parts[1][0])  # a window with fewer CoC anchors keeps all of them
    again = sample_anchors(parts, 4, torch.Generator().manual_seed(0))
    assert torch.equal(again[0][0], ids)  # the same (seed, step): the same blocks
    assert all(torch.equal(a, b) for a, b in zip(sample_anchors(parts, None, None)[0], parts[0], strict=True))
