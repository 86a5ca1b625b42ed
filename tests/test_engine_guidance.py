"""The engine's guidance rows (Alpamayo 1.5's classifier-free guidance over the navigation text): the
unguided branch is the prompt without its route span with the guided CoC replayed on it; w = 1 is the
plain guided engine and w = 0 the no-navigation prompt's plan; streaming keeps a second state of its
own and equals the full recompute in a one-layer model; speculative decoding decodes the CoC once,
guided; adaptive steps reuse the blend. In float64, where rounding is out of the way."""

import copy
import dataclasses

import pytest
import torch
from helpers.models import builder_for, clip_windows, make_model

from flashdrive_train.inference.decode import new_cache
from flashdrive_train.inference.engine import Engine, EngineConfig, Switches
from flashdrive_train.model.drafter import Drafter, drafter_config_for
from flashdrive_train.model.init import init_weights
from flashdrive_train.model.tokens import remove_nav_text
from flashdrive_train.model.vla import action_positions

STEPS, K, MAX_NEW = 3, 2, 8
NAVS = ("Turn left onto Front camera", "Continue straight", "Turn right")


def guided_model(layers: int):
    model = make_model(layers=layers, model_type="alpamayo1_5")
    for part in (model.expert, model.action_in_proj, model.action_out_proj):
        init_weights(part)  # a smooth expert: rounding differences do not blow up over the Euler steps
    diffusion = dataclasses.replace(model.cfg.diffusion, use_classifier_free_guidance=True)
    model.cfg = dataclasses.replace(model.cfg, diffusion=diffusion)
    return model.double()


@pytest.fixture(scope="module")
def world():
    dtype = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        model = guided_model(2)
        torch.manual_seed(1)
        drafter = Drafter(drafter_config_for(model.cfg, block_size=4)).eval().double()
        windows = [
            dataclasses.replace(w, nav_text=NAVS[i]) for i, w in enumerate(clip_windows(model, STEPS, seed=3))
        ]
        noise = torch.randn(STEPS, K, model.n_waypoints, 2, generator=torch.Generator().manual_seed(0))
    finally:
        torch.set_default_dtype(dtype)
    return model, builder_for(model), drafter, windows, noise.double()


def run(world, switches: Switches, windows=None, model=None, **cfg):
    base, builder, drafter, ws, noise = world
    engine = Engine(
        copy.deepcopy(model or base),
        builder,
        switches,
        EngineConfig(max_new_tokens=MAX_NEW, **cfg),
        copy.deepcopy(drafter),
    )
    return [engine.step(w, noise[i]) for i, w in enumerate(windows or ws)]


def no_nav(windows):
    return [dataclasses.replace(w, nav_text=None) for w in windows]


def assert_same(a, b, atol=1e-9):
    for x, y in zip(a, b, strict=True):
        assert x.coc == y.coc
        torch.testing.assert_close(y.xyz, x.xyz, rtol=0, atol=atol)


def test_weight_one_is_the_plain_guided_engine_bit_for_bit(world):
    """contract: at w = 1 the unguided velocity enters with weight 0: the guided engine's plans."""
    plain, guided = run(world, Switches()), run(world, Switches(guidance=True), guidance_weight=1.0)
    for a, b in zip(plain, guided, strict=True):
        assert a.coc == b.coc and torch.equal(a.xyz, b.xyz) and torch.equal(a.rot, b.rot)


def test_weight_zero_is_the_no_navigation_prompts_plan(world):
    """contract: at w = 0 the plan is the expert's over the prompt without navigation holding the
    guided CoC: the full recompute of that prompt, and (where the two prompts decode the same CoC)
    the plain engine's plan on the window without navigation; the navigation moves the plan."""
    model, builder, _, windows, noise = world
    guided = run(world, Switches(guidance=True), guidance_weight=0.0)
    plain = run(world, Switches())
    for i, (w, out) in enumerate(zip(windows, guided, strict=True)):
        ids = remove_nav_text(builder([w], with_coc=False).input_ids[0].tolist(), model.token_ids)
        assert ids == builder([dataclasses.replace(w, nav_text=None)], with_coc=False).input_ids[0].tolist()
        full = ids + out.coc + [model.token_ids["cot_end"], model.token_ids["traj_future_start"]]
        batch = builder([w], with_coc=False)
        cache = new_cache(model, len(full), model.n_waypoints)
        with torch.no_grad():
            model.vlm(torch.tensor([full]), batch.pixel_values, batch.image_grid_thw, cache=cache)
            pos = action_positions(cache.positions, torch.tensor([len(full) - 1]), model.n_waypoints)
            visible = torch.ones(1, len(full), dtype=torch.bool)
            want = [model.sample_actions(cache, pos, visible, noise=noise[i, k][None]) for k in range(K)]
            to_traj = model.action_space.action_to_traj
            want = torch.cat([to_traj(a, batch.hist_xyz, batch.hist_rot)[0] for a in want])
        torch.testing.assert_close(out.xyz, want, rtol=0, atol=1e-9)
        assert (out.xyz - plain[i].xyz).abs().max() > 1e-4  # the navigation text moves this plan
    unguided_own = run(world, Switches(), windows=no_nav(windows))
    same = [i for i in range(STEPS) if unguided_own[i].coc == guided[i].coc]
    assert same, "no window decodes the same CoC with and without navigation: the check is empty"
    for i in same:
        torch.testing.assert_close(guided[i].xyz, unguided_own[i].xyz, rtol=0, atol=1e-9)


def test_the_blend_between_the_ends(world):
    """w = 1.5 is neither end; the CoC is the guided one whatever w."""
    ends = run(world, Switches(guidance=True), guidance_weight=1.0)
    mid = run(world, Switches(guidance=True), guidance_weight=1.5)
    for a, b in zip(ends, mid, strict=True):
        assert a.coc == b.coc and (a.xyz - b.xyz).abs().max() > 1e-4


def test_streaming_guided_equals_full_recompute_guided_in_a_one_layer_model(world):
    """contract: with one layer a streaming step equals a full recompute, for the unguided prompt's own
    streaming state (its own fixed slots) as for the guided one."""
    _, builder, drafter, windows, noise = world
    dtype = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        model = guided_model(1)
        one = (model, builder_for(model), drafter, windows, noise)
        same_nav = [dataclasses.replace(w, nav_text=NAVS[0]) for w in windows]  # one layout per clip
        for ws in (same_nav, windows):  # the second changes the route text's length every window
            full = run(one, Switches(guidance=True), windows=ws, guidance_weight=1.5)
            streamed = run(one, Switches(guidance=True, streaming=True), windows=ws, guidance_weight=1.5)
            assert_same(full, streamed)
        engine = Engine(copy.deepcopy(model), one[1], Switches(guidance=True, streaming=True))
        for i, w in enumerate(same_nav):
            engine.step(w, noise[i])
    finally:
        torch.set_default_dtype(dtype)
    clip = engine.session()
    assert clip.state.steps == clip.unguided.steps == STEPS  # streamed, not restarted
    assert clip.unguided.layout.length < clip.state.layout.length  # the span is gone


def test_guided_speculative_coc_equals_guided_greedy(world):
    """contract: speculative decoding is lossless under guidance (the CoC decoded once, guided)."""
    greedy = run(world, Switches(guidance=True), guidance_weight=1.5)
    spec = run(world, Switches(guidance=True, speculative=True), guidance_weight=1.5)
    assert_same(greedy, spec)
    assert all(out.spec is not None and out.spec.rounds >= 1 for out in spec)


def test_adaptive_steps_under_guidance(world):
    """The adaptive schedule applies to the blended velocity: at w = 1 it is the plain adaptive row."""
    plain = run(world, Switches(adaptive_steps=True))
    guided = run(world, Switches(adaptive_steps=True, guidance=True), guidance_weight=1.0)
    for a, b in zip(plain, guided, strict=True):
        assert torch.equal(a.xyz, b.xyz)
    blended = run(world, Switches(adaptive_steps=True, guidance=True), guidance_weight=1.5)
    assert (blended[0].xyz - guided[0].xyz).abs().max() > 1e-4


def test_noise_temperature_scales_the_start(world):
    """The flow starts at noise * noise_temperature: the same plan as noise already scaled."""
    model, builder, drafter, windows, noise = world
    hot = run(world, Switches(), noise_temperature=0.5)
    scaled = run((model, builder, drafter, windows, noise * 0.5), Switches())
    for a, b in zip(hot, scaled, strict=True):
        assert torch.equal(a.xyz, b.xyz)


def test_guidance_needs_a_guidance_model_and_navigation(world):
    model, builder, _, windows, noise = world
    plain = copy.deepcopy(model)
    plain.cfg = dataclasses.replace(
        plain.cfg, diffusion=dataclasses.replace(plain.cfg.diffusion, use_classifier_free_guidance=False)
    )
    with pytest.raises(ValueError, match=r"use_classifier_free_guidance=true\); this one has false"):
        Engine(plain, builder, Switches(guidance=True))
    engine = Engine(copy.deepcopy(model), builder, Switches(guidance=True))
    with pytest.raises(ValueError, match=r"clip 'c' at t0=.* has no navigation text"):
        engine.step(no_nav(windows)[0], noise[0])
    assert Switches.parse({"guidance": True}).label() == "guidance"


def test_guidance_settings_round_trip_through_config_json():
    """config.json's diffusion_cfg carries both settings as NVIDIA names them; a wrong type is refused
    naming the file and key."""
    from flashdrive_train.model.alpamayo_config import alpamayo_config, vla_config_from_alpamayo
    from flashdrive_train.model.config import ConfigFieldError

    cfg = guided_model(1).float().cfg
    cfg = dataclasses.replace(
        cfg, diffusion=dataclasses.replace(cfg.diffusion, inference_guidance_weight=1.5)
    )
    d = alpamayo_config(cfg)
    assert d["diffusion_cfg"]["use_classifier_free_guidance"] is True
    read = vla_config_from_alpamayo(d)
    assert (
        read.diffusion.use_classifier_free_guidance is True
        and read.diffusion.inference_guidance_weight == 1.5
    )
    d["diffusion_cfg"]["use_classifier_free_guidance"] = "true"
    with pytest.raises(
        ConfigFieldError, match=r"config.json: diffusion_cfg.use_classifier_free_guidance='true'"
    ):
        vla_config_from_alpamayo(d)


def test_eval_takes_a_guided_row_and_its_weight():
    """The eval config's documented guided row validates; its weight and noise temperature reach the
    engine; a non-boolean guidance and a non-positive temperature are refused naming the key."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf

    from flashdrive_train.inference.rows import engine_config
    from flashdrive_train.paths import CONF_DIR
    from flashdrive_train.schema import ConfigError, section, validate
    from flashdrive_train.schema.sections import EngineSchema

    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        row = "+rows.guided={fused: true, compile: true, guidance: true}"
        cfg = compose("eval", overrides=[row, "engine.guidance_weight=1.5", "engine.noise_temperature=0.8"])
        validate(cfg, "eval")
        assert Switches.parse(OmegaConf.to_container(cfg.rows.guided)).guidance is True
        e = engine_config(section(cfg, "engine", EngineSchema), cfg.eval.max_new_tokens)
        assert (e.guidance_weight, e.noise_temperature) == (1.5, 0.8)
        for bad, message in (
            ("+rows.guided={guidance: 1}", "true or false for guidance"),
            ("engine.noise_temperature=0", "engine.noise_temperature=0: expected > 0"),
        ):
            with pytest.raises(ConfigError, match=message):
                validate(compose("eval", overrides=[bad]), "eval")
