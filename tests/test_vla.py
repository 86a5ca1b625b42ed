"""The VLA wiring: the expert over the VLM cache, its bidirectional mask and its positions."""

import copy

import pytest
import torch
from helpers.models import tiny_inputs, tiny_vla

from flashdrive_train.model.kv_cache import KVCache
from flashdrive_train.model.vla import action_positions, expert_attention_mask


def prefill(model, input_ids, pixel_values, grid):
    cache = KVCache(model.cfg.vlm.text.num_hidden_layers, input_ids.shape[1] + model.n_waypoints)
    with torch.no_grad():
        model.vlm(input_ids=input_ids, pixel_values=pixel_values, image_grid_thw=grid, cache=cache)
    return cache


@pytest.fixture(scope="module")
def setup():
    model = tiny_vla()
    input_ids, pv, grid, layouts = tiny_inputs(model)
    cache = prefill(model, input_ids, pv, grid)
    tfs = torch.tensor([lay.traj_future_start for lay in layouts])
    pos = action_positions(cache.positions, tfs, model.n_waypoints)
    visible = torch.ones(input_ids.shape, dtype=torch.bool)
    return model, cache, pos, visible, tfs


def test_action_positions_follow_traj_future_start(setup):
    model, cache, pos, _, tfs = setup
    assert pos.shape == (3, 2, model.n_waypoints)
    for b in range(2):
        p_tfs = cache.positions[:, b, tfs[b]]
        assert torch.all(p_tfs == p_tfs[0])  # a text token: one id on every axis
        assert torch.equal(pos[:, b], (p_tfs[0] + 1 + torch.arange(model.n_waypoints)).expand(3, -1))
    # positions continue text-style after the largest prefix position, not after the token count
    assert int(pos[0, 0, 0]) == int(cache.positions[:, 0].max()) + 1 < cache.length + 1


def test_expert_mask_is_bidirectional_over_visible_prefix():
    visible = torch.tensor([[True, False, True]])
    m = expert_attention_mask(visible, 2)
    want = torch.tensor([[True, False, True, True, True]] * 2)
    assert m.shape == (1, 1, 2, 5) and torch.equal(m[0, 0], want)


def test_expert_reads_cache_and_mask(setup):
    model, cache, pos, visible, _ = setup
    g = torch.Generator().manual_seed(1)
    x = torch.randn(2, model.n_waypoints, 2, generator=g)
    t = torch.full((2,), 0.3)
    with torch.no_grad():
        v = model.velocity(x, t, cache, pos, visible)
        # the cache is read, never written
        assert cache.length == visible.shape[1]
        # bidirectional: the last waypoint's input moves the first waypoint's output
        x2 = x.clone()
        x2[:, -1] += 1.0
        v2 = model.velocity(x2, t, cache, pos, visible)
        assert (v2[:, 0] - v[:, 0]).abs().max() > 1e-4
        # the VLM cache matters: perturb the values of a visible slot in every layer
        saved = [val.clone() for val in cache.values]
        for val in cache.values:
            val[:, :, 10] += 1.0
        v3 = model.velocity(x, t, cache, pos, visible)
        assert (v3 - v).abs().max() > 1e-4
        # ... unless that slot is masked out: then only the mask decides
        hidden = visible.clone()
        hidden[:, 10] = False
        v4 = model.velocity(x, t, cache, pos, hidden)
        for val, s in zip(cache.values, saved, strict=True):
            val.copy_(s)
        v5 = model.velocity(x, t, cache, pos, hidden)
        torch.testing.assert_close(v4, v5, rtol=0, atol=1e-6)
        assert (v5 - v).abs().max() > 1e-4  # and hiding it changes the answer


def test_flow_loss_and_sampling_shapes(setup):
    model, cache, pos, visible, _ = setup
    g = torch.Generator().manual_seed(2)
    actions = torch.randn(2, model.n_waypoints, 2, generator=g)
    noise = torch.randn(2, model.n_waypoints, 2, generator=g)
    t = torch.tensor([0.2, 0.9])
    loss = model.flow_matching_loss(actions, cache, pos, visible, noise=noise, t=t)
    with torch.no_grad():
        x_t = t[:, None, None] * actions + (1 - t[:, None, None]) * noise
        manual = ((model.velocity(x_t, t, cache, pos, visible) - (actions - noise)) ** 2).mean()
    torch.testing.assert_close(loss.detach(), manual)
    loss.backward()
    assert model.expert.layers[0].self_attn.q_proj.weight.grad is not None
    assert model.vlm.lm_head.weight.grad is None  # the cache was built without grad
    out = model.sample_actions(cache, pos, visible, num_steps=3, noise=noise)
    assert out.shape == actions.shape and torch.isfinite(out).all()


def test_expert_gradient_through_the_static_cache_is_unchanged(setup):
    """Training reads the no-grad VLM cache under grad mode: the read concatenates, so a no-grad read
    between forward and backward (sampling writes its action tokens into the scratch slots) changes
    neither the loss nor a gradient, and the cache's buffers never join the graph."""
    model, cache, pos, visible, _ = setup
    g = torch.Generator().manual_seed(5)
    actions, noise = (torch.randn(2, model.n_waypoints, 2, generator=g) for _ in range(2))
    t = torch.tensor([0.3, 0.7])
    params = [p for p in model.expert.parameters() if p.requires_grad]

    def grads(sample_between: bool):
        model.zero_grad(set_to_none=True)
        loss = model.flow_matching_loss(actions, cache, pos, visible, noise=noise, t=t)
        if sample_between:
            with torch.no_grad():
                model.sample_actions(cache, pos, visible, num_steps=2, noise=noise + 1.0)
        loss.backward()
        return loss.detach(), [p.grad.clone() for p in params]

    (l0, g0), (l1, g1) = grads(False), grads(True)
    assert torch.equal(l0, l1) and all(torch.equal(a, b) for a, b in zip(g0, g1, strict=True))
    assert all(not k.requires_grad and k.grad_fn is None for k in (*cache.keys, *cache.values))
    with torch.no_grad():  # the no-grad read (scratch views) and the grad-mode read (a concatenation) agree
        x = torch.randn(2, model.n_waypoints, 2, generator=g)
        v_scratch = model.velocity(x, t, cache, pos, None)
    with torch.enable_grad():
        v_cat = model.velocity(x, t, cache, pos, None)
    torch.testing.assert_close(v_cat.detach(), v_scratch, rtol=0, atol=1e-6)
    model.zero_grad(set_to_none=True)


def test_fp32_expert_reads_a_bf16_cache_in_fp32(setup):
    """A bf16 backbone's cache read by the fp32 masters of a trained expert (streaming_ft with
    model.dtype=bfloat16): sampling promotes the cache to fp32, exactly as the grad-mode read of
    training does, and never rounds the expert's own keys to bf16."""
    model, cache, pos, visible, _ = setup
    half = copy.deepcopy(cache)
    for store in (half._k, half._v):
        for i, t in enumerate(store):
            store[i] = t.to(torch.bfloat16)
    g = torch.Generator().manual_seed(7)
    x, t = torch.randn(2, model.n_waypoints, 2, generator=g), torch.tensor([0.4, 0.8])
    with torch.no_grad():
        v_read = model.velocity(x, t, half, pos, None)
    with torch.enable_grad():
        v_train = model.velocity(x, t, half, pos, None)
    assert v_read.dtype == torch.float32
    torch.testing.assert_close(v_read, v_train.detach(), rtol=0, atol=0)
    with torch.no_grad():  # and it is the fp32 cache rounded once, nothing more
        rounded = copy.deepcopy(cache)
        for store in (rounded._k, rounded._v):
            for i, t_ in enumerate(store):
                store[i] = t_.to(torch.bfloat16).float()
        torch.testing.assert_close(v_read, model.velocity(x, t, rounded, pos, None), rtol=0, atol=1e-6)
