"""Alpamayo 1.5's classifier-free guidance over the navigation text, at the model level: the unguided
prompt (NVIDIA's ``nav_utils.remove_nav_text``), the blended Euler velocity at every step
(``flow_matching._guided_v``) and the initial-noise temperature; the engine's guided rows are
tests/test_engine_guidance.py."""

import dataclasses

import pytest
import torch
from helpers.models import builder_for, clip_windows, make_model

from flashdrive_train.data.world.tokenizer import build_tiny_tokenizer
from flashdrive_train.model.config import DiffusionConfig
from flashdrive_train.model.flow_matching import FlowMatching
from flashdrive_train.model.kv_cache import KVCache
from flashdrive_train.model.tokens import PromptBuilder, TokenIds, remove_nav_text
from flashdrive_train.model.vla import UnguidedBranch, action_positions

NAV = "turn left in 40 m then keep straight"


@pytest.mark.parametrize("labels", [True, False])
@pytest.mark.parametrize("nav", [NAV, ""])
def test_unguided_prompt_is_the_prompt_without_its_route_span(labels, nav):
    """contract: removing <|route_start|> … <|route_end|> from a prompt (generation or teacher-forced,
    the guided CoC replayed) gives exactly the prompt built without navigation text; a prompt with no
    span is refused naming the missing token."""
    cfg = dataclasses.replace(make_model(1).cfg, model_type="alpamayo1_5", include_camera_ids=labels)
    tok = build_tiny_tokenizer(cfg)
    b, ids = PromptBuilder(tok, cfg), TokenIds.from_config(cfg.tokens)
    hist = [ids.hist_token_start + i for i in range(48)]
    coc = b.encode_text("turn left")
    for coc_ids in (None, coc):
        guided = b.build(4, hist, coc_ids, nav_text=nav)
        plain = b.build(4, hist, coc_ids, nav_text=None)
        assert guided.route_span is not None and guided.input_ids != plain.input_ids
        assert remove_nav_text(guided.input_ids, ids) == plain.input_ids
    with pytest.raises(ValueError, match=r"no <\|route_start\|>"):
        remove_nav_text(plain.input_ids, ids)


def _linear(a: float, c: float):
    return lambda x, t: a * x + c * t


def test_blend_at_every_euler_step_and_the_weights_ends():
    """contract: with an unguided velocity the sampler integrates (1 - w) v_u + w v_g at every step
    (Guided Flows eq. 6, as Alpamayo 1.5's _euler does); w = 1 is the guided sampler and w = 0 the
    unguided one, bit for bit."""
    flow = FlowMatching(DiffusionConfig())
    vg, vu = _linear(-0.7, 1.3), _linear(0.4, -2.0)
    noise = torch.randn(3, 8, 2, generator=torch.Generator().manual_seed(0))
    for w in (1.5, 0.3):
        x, grid = noise.clone(), flow.time_grid(5)
        for i in range(5):
            t = grid[i].expand(3, 1, 1)
            x = x + (grid[i + 1] - grid[i]) * ((1 - w) * vu(x, t) + w * vg(x, t))
        got = flow.sample(vg, noise.shape, num_steps=5, noise=noise, unguided_fn=vu, guidance_weight=w)
        torch.testing.assert_close(got, x, rtol=0, atol=1e-6)
    plain_g = flow.sample(vg, noise.shape, num_steps=5, noise=noise)
    plain_u = flow.sample(vu, noise.shape, num_steps=5, noise=noise)
    assert torch.equal(flow.sample(vg, noise.shape, 5, noise, unguided_fn=vu, guidance_weight=1.0), plain_g)
    assert torch.equal(flow.sample(vg, noise.shape, 5, noise, unguided_fn=vu, guidance_weight=0.0), plain_u)
    assert not torch.allclose(plain_g, plain_u)


def test_reuse_applies_to_the_blended_velocity_and_temperature_scales_the_noise():
    """contract: an adaptive-step reuse reuses the blend (neither branch is called on that step); the
    start is noise * temperature, as Alpamayo 1.5 draws randn * temperature."""
    flow = FlowMatching(DiffusionConfig())
    calls = {"g": 0, "u": 0}

    def counted(name, fn):
        def run(x, t):
            calls[name] += 1
            return fn(x, t)

        return run

    noise = torch.randn(2, 4, 2, generator=torch.Generator().manual_seed(1))
    trace: list = []
    reuse = [False, True, True, False]
    unguided = counted("u", _linear(0.4, -2.0))
    g = counted("g", _linear(-0.7, 1.3))
    flow.sample(g, noise.shape, 4, noise, reuse=reuse, trace=trace, unguided_fn=unguided, guidance_weight=1.5)
    assert calls == {"g": 2, "u": 2}
    assert trace[1] is trace[0] and trace[2] is trace[0] and trace[3] is not trace[0]
    still = flow.sample(lambda x, t: torch.zeros_like(x), noise.shape, 4, noise, temperature=0.6)
    assert torch.equal(still, noise * 0.6)
    assert torch.equal(flow.sample(lambda x, t: torch.zeros_like(x), noise.shape, 4, noise), noise)


def _cache(model, batch):
    cache = KVCache(model.cfg.vlm.text.num_hidden_layers, batch.input_ids.shape[1] + model.n_waypoints)
    with torch.no_grad():
        model.vlm(batch.input_ids, batch.pixel_values, batch.image_grid_thw, cache=cache)
    pos = action_positions(cache.positions, batch.traj_future_start, model.n_waypoints)
    return cache, pos, batch.prefix_visible


def test_guided_actions_from_the_two_prompts_caches():
    """contract: sample_actions with the unguided branch (the cache of the prompt without its route
    span, the guided CoC replayed on it) gives the guided prompt's plan at w = 1, the no-navigation
    prompt's plan at w = 0, and their per-step blend in between, on a 1.5 model whose plan the
    navigation text moves."""
    model = make_model(layers=2, model_type="alpamayo1_5")
    b = builder_for(model)
    window = dataclasses.replace(clip_windows(model, 1)[0], coc="stop go left")
    guided = b([dataclasses.replace(window, nav_text="Front camera")])
    plain = b([window])
    assert remove_nav_text(guided.input_ids[0].tolist(), model.token_ids) == plain.input_ids[0].tolist()
    g, u = _cache(model, guided), _cache(model, plain)
    noise = torch.randn(1, model.n_waypoints, 2, generator=torch.Generator().manual_seed(2))
    with torch.no_grad():
        plan_g = model.sample_actions(*g, num_steps=4, noise=noise)
        plan_u = model.sample_actions(*u, num_steps=4, noise=noise)
        branch = UnguidedBranch(*u)

        def guided_plan(w):
            return model.sample_actions(*g, num_steps=4, noise=noise, unguided=branch, guidance_weight=w)

        assert torch.equal(guided_plan(1.0), plan_g) and torch.equal(guided_plan(0.0), plan_u)
        assert (plan_g - plan_u).abs().max() > 1e-3  # the navigation text moves this model's plan
        x, grid = noise.clone(), model.flow.time_grid(4)
        for i in range(4):
            t = grid[i].expand(1, 1, 1)
            vg, vu = model.velocity(x, t, g[0], g[1], None), model.velocity(x, t, u[0], u[1], None)
            x = x + (grid[i + 1] - grid[i]) * (-0.5 * vu + 1.5 * vg)
        torch.testing.assert_close(guided_plan(1.5), x, rtol=0, atol=1e-5)
