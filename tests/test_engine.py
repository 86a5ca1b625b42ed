"""The engine: every switch combination runs; fusion and compilation change nothing beyond rounding;
adaptive steps with nothing reused are plain Euler; speculative decoding stays lossless inside it."""

import copy
import itertools

import pytest
import torch
from helpers.models import builder_for, clip_windows, make_model

from flashdrive_train.inference.adaptive import AdaptiveSteps
from flashdrive_train.inference.engine import STAGES, Engine, EngineConfig, Switches
from flashdrive_train.model import Base
from flashdrive_train.model.drafter import Drafter, drafter_config_for
from flashdrive_train.model.init import init_weights
from flashdrive_train.model.text import fuse_projections

STEPS, K, MAX_NEW = 3, 2, 12


@pytest.fixture(scope="module")
def world():
    model = make_model(layers=2)  # large VLM weights: greedy CoC has clear margins, so no near-ties
    for part in (model.expert, model.action_in_proj, model.action_out_proj):
        init_weights(part)  # a smooth expert: rounding differences do not blow up over the Euler steps
    torch.manual_seed(1)
    drafter = Drafter(drafter_config_for(model.cfg, block_size=4)).eval()
    windows = clip_windows(model, STEPS, seed=3)
    noise = torch.randn(STEPS, K, model.n_waypoints, 2, generator=torch.Generator().manual_seed(0))
    return model, builder_for(model), drafter, windows, noise


def run(world, switches: Switches, cfg: EngineConfig | None = None, steps: int = STEPS, dtype=torch.float32):
    model, builder, drafter, windows, noise = world
    cfg = cfg or EngineConfig(max_new_tokens=MAX_NEW)
    engine = Engine(copy.deepcopy(model).to(dtype), builder, switches, cfg, copy.deepcopy(drafter).to(dtype))
    return [engine.step(w, noise[i].to(dtype)) for i, w in enumerate(windows[:steps])]


COMBOS = [
    dict(zip(("streaming", "speculative", "adaptive_steps", "fused"), bits, strict=True))
    for bits in itertools.product([False, True], repeat=4)
]


@pytest.mark.parametrize("combo", COMBOS, ids=lambda c: Switches(**c).label())
def test_every_switch_combination_runs(world, combo):
    outs = run(world, Switches(**combo), steps=2)  # the second step is a streaming one
    for out in outs:
        assert out.xyz.shape == (K, 64, 3) and torch.isfinite(out.xyz).all()
        assert set(out.latency) == set(STAGES) and all(v > 0 for v in out.latency.values())
        assert 0 < len(out.coc) <= MAX_NEW and out.decoded_tokens == len(out.coc) + 2
        assert (out.spec is not None) == combo["speculative"]


# The same CoC token for token as the plain engine, and the same trajectories. In fp32 the speculative
# verify forward (blocks, not single tokens) rounds the CoC's KV differently and ten Euler steps plus the
# 6.4 s unicycle integration amplify that to centimetres, seed by seed; in fp64 rounding is out of the
# way and both switches must reproduce the plain engine to 1e-9 m.
@pytest.mark.parametrize("streaming", [False, True])
@pytest.mark.parametrize("switch", ["speculative", "fused"])
def test_speculative_and_fused_equal_the_plain_engine(world, streaming, switch):
    torch.set_default_dtype(torch.float64)  # the autouse fixture restores it
    plain = run(world, Switches(streaming=streaming), dtype=torch.float64)
    other = run(world, Switches(streaming=streaming, **{switch: True}), dtype=torch.float64)
    atol = rtol = 1e-9
    for a, b in zip(plain, other, strict=True):
        assert a.coc == b.coc
        torch.testing.assert_close(b.xyz, a.xyz, atol=atol, rtol=rtol)
        assert (b.spec is not None and b.spec.rounds >= 1) == (switch == "speculative")


def test_fusion_is_one_matmul_per_group(world):
    model, drafter = copy.deepcopy(world[0]), copy.deepcopy(world[2])
    Engine(model, world[1], Switches(speculative=True, fused=True), drafter=drafter)
    layer = model.vlm.model.language_model.layers[0]
    assert hasattr(layer.self_attn, "qkv_proj") and not hasattr(layer.self_attn, "q_proj")
    assert hasattr(layer.mlp, "gate_up_proj") and not hasattr(layer.mlp, "up_proj")
    assert hasattr(model.expert.layers[0].mlp, "gate_up_proj")
    assert_fused_drafter(drafter)


def assert_fused_drafter(drafter: Drafter) -> None:
    for layer in drafter.layers:  # the text model's layers: fused the same way
        assert hasattr(layer.self_attn, "qkv_proj") and hasattr(layer.mlp, "gate_up_proj")
        assert not any(hasattr(layer.self_attn, f"{p}_proj") for p in "qkv")
        assert not any(hasattr(layer.mlp, f"{p}_proj") for p in ("gate", "up"))


def test_fused_drafter_equals_unfused(world):
    """The fused QKV projects queries from the block only and keys/values from [context, block]."""
    drafter = world[2]
    fused = copy.deepcopy(drafter)
    assert fuse_projections(fused) == 2 * drafter.cfg.num_hidden_layers  # one attention, one MLP per layer
    assert_fused_drafter(fused)
    g = torch.Generator().manual_seed(4)
    cfg = drafter.cfg
    hidden = torch.randn(2, cfg.context_len, len(cfg.target_layer_ids) * cfg.hidden_size, generator=g)
    block = torch.randn(2, cfg.block_size, cfg.hidden_size, generator=g)
    keep = torch.ones(2, cfg.context_len, dtype=torch.bool)
    keep[0, :3] = False  # padding before the CoC start
    with torch.no_grad():
        for mask in (None, keep):
            want = drafter(block, hidden, mask)
            torch.testing.assert_close(fused(block, hidden, mask), want, atol=1e-6, rtol=1e-6)


# slow: torch.compile on CPU compiles every graph (~2 min on the shared 2 cores)
@pytest.mark.slow
def test_compiled_equals_eager(world):
    sw = dict(streaming=True, adaptive_steps=True, fused=True)
    eager = run(world, Switches(**sw))
    compiled = run(world, Switches(**sw, compile=True))
    for a, b in zip(eager, compiled, strict=True):
        assert a.coc == b.coc
        torch.testing.assert_close(b.xyz, a.xyz, atol=1e-3, rtol=1e-3)


# slow: torch.compile on CPU (~1 min)
@pytest.mark.slow
def test_a_compiled_clip_compiles_in_its_first_windows_only(world):
    """Graphs are per clip, not per token: once a clip's first full and first streaming window have run,
    later windows (each token a new cache length, each verify block its own accepted length) replay
    what is compiled; dynamo raises on any recompile."""
    model, builder, drafter, _, _ = world
    windows = clip_windows(model, 5, seed=5)
    noise = torch.randn(5, K, model.n_waypoints, 2, generator=torch.Generator().manual_seed(2))
    sw = Switches(streaming=True, speculative=True, adaptive_steps=True, fused=True, compile=True)
    cfg = EngineConfig(max_new_tokens=MAX_NEW)
    engine = Engine(copy.deepcopy(model), builder, sw, cfg, copy.deepcopy(drafter))
    for i in range(2):
        engine.step(windows[i], noise[i])
    with torch._dynamo.config.patch(error_on_recompile=True):
        outs = [engine.step(windows[i], noise[i]) for i in range(2, 5)]
    assert all(torch.isfinite(o.xyz).all() and o.spec.rounds >= 2 for o in outs)


def test_adaptive_steps_without_reuse_is_plain_euler(world):
    n = world[0].cfg.diffusion.num_inference_steps
    plain = run(world, Switches())
    cfg = EngineConfig(max_new_tokens=MAX_NEW, adaptive=AdaptiveSteps(num_steps=n, reuse=()))
    adaptive = run(world, Switches(adaptive_steps=True), cfg)
    for a, b in zip(plain, adaptive, strict=True):
        assert a.coc == b.coc and torch.equal(a.xyz, b.xyz)


def test_adaptive_steps_reuse_the_cached_velocity(world):
    """The paper's schedule calls the expert on steps 0, 1, 2, 7 only, and steps 3-6 move along step 2's
    velocity: the result equals a hand-written Euler loop doing exactly that."""
    model, builder, _, windows, noise = world
    model = copy.deepcopy(model)
    engine = Engine(model, builder, Switches(adaptive_steps=True), EngineConfig(max_new_tokens=MAX_NEW))
    calls = []
    hook = model.action_out_proj.register_forward_hook(lambda *a: calls.append(1))
    out = engine.step(windows[0], noise[0, :1])
    hook.remove()
    assert len(calls) == 4

    from flashdrive_train.inference.decode import decode_coc
    from flashdrive_train.model.vla import action_positions

    batch = builder([windows[0]], with_coc=False)
    dec = decode_coc(
        model,
        batch,
        max_new_tokens=MAX_NEW,
    )
    pos = action_positions(dec.cache.positions, dec.traj_future_start, model.n_waypoints)
    x, grid = noise[0, :1].clone(), torch.linspace(0, 1, 9)
    with torch.no_grad():
        for i in range(8):
            if i not in (3, 4, 5, 6):
                v = model.velocity(x, grid[i].expand(1, 1, 1), dec.cache, pos, dec.visible)
            x = x + (grid[i + 1] - grid[i]) * v
    xyz = model.action_space.action_to_traj(x, batch.hist_xyz, batch.hist_rot)[0][0]
    torch.testing.assert_close(out.xyz[0], xyz, atol=1e-5, rtol=1e-5)


def test_bad_engine_settings_are_named(world):
    model, builder = world[0], world[1]
    with pytest.raises(ValueError, match="needs a drafter"):
        Engine(copy.deepcopy(model), builder, Switches(speculative=True))
    with pytest.raises(ValueError, match="reuse steps \\[0\\]"):
        AdaptiveSteps(num_steps=8, reuse=(0, 3)).schedule()
    with pytest.raises(ValueError, match="unknown \\['stream'\\]"):
        Switches.parse({"stream": True})


def test_engine_loads_base_overlay_and_drafter_exports(world, tmp_path):
    from helpers.exports import write_drafter, write_overlay

    from flashdrive_train.data.world.tokenizer import build_tiny_tokenizer
    from flashdrive_train.model import save_vla
    from flashdrive_train.model.drafter import save_drafter

    model, _, drafter, windows, noise = world
    save_vla(model, tmp_path / "base")
    build_tiny_tokenizer(model.cfg).save(str(tmp_path / "base" / "tokenizer.json"))
    tuned = copy.deepcopy(model)
    torch.nn.init.normal_(tuned.action_out_proj.weight)
    write_overlay(tuned, tmp_path / "base", tmp_path / "ft")  # the action head, with its metadata.json
    write_drafter(drafter, tmp_path / "base", tmp_path / "dft")
    base = Base.resolve(tmp_path / "base").check()
    engine = Engine.load(
        base,
        Switches(speculative=True),
        EngineConfig(max_new_tokens=MAX_NEW),
        streaming_ft=base.check_overlay(tmp_path / "ft"),
        drafter=base.check_drafter(tmp_path / "dft"),
    )
    assert torch.equal(engine.model.action_out_proj.weight, tuned.action_out_proj.weight)
    assert engine.step(windows[0], noise[0, :1]).spec.rounds >= 1
    other = Drafter(drafter_config_for(model.cfg, hidden_size=32, block_size=4))
    save_drafter(other, tmp_path / "wrong")
    with pytest.raises(ValueError, match=r"drafter=.*wrong: built for a target with \{'hidden_size': 32"):
        base.check_drafter(tmp_path / "wrong")


@pytest.mark.parametrize("speculative", [False, True])
def test_engine_attends_without_masks_where_none_is_needed(world, monkeypatch, speculative):
    """Over a streamed clip: decode tokens and the expert attend with no mask, a verify block under its
    own lower-right causal [T, S] block, and the only other mask is the streaming step's [Q, P]
    block; the clip's decode cache is allocated once and reused by every step."""
    from flashdrive_train.model import text

    model, builder, drafter, windows, noise = world
    sw = Switches(streaming=True, speculative=speculative)
    engine = Engine(
        copy.deepcopy(model), builder, sw, EngineConfig(max_new_tokens=MAX_NEW), copy.deepcopy(drafter)
    )
    kinds, real = [], text.attention

    def spy(q, k, v, mask=None, is_causal=False, gqa=False):
        assert k.shape[1] == model.cfg.vlm.text.num_key_value_heads  # no copied KV heads
        if is_causal or mask is None:
            kinds.append("causal" if is_causal else "none")
        else:
            T, S = mask.shape[-2:]
            verify = T <= drafter.cfg.block_size and torch.equal(
                mask, text.chunk_causal_mask(T, S, mask.device)
            )
            kinds.append("verify" if verify else ("block", tuple(mask.shape)))
        return real(q, k, v, mask, is_causal, gqa)

    monkeypatch.setattr(text, "attention", spy)
    engine.step(windows[0], noise[0])
    ptr = engine._caches["guided"].keys[0].data_ptr()
    assert set(kinds) == {"causal", "none"} | ({"verify"} if speculative else set())
    kinds.clear()
    engine.step(windows[1], noise[1])
    assert engine._caches["guided"].keys[0].data_ptr() == ptr
    lay = engine.session().state.layout
    block = ("block", (1, 1, len(lay.step_slots()), lay.length))
    assert set(kinds) == {block, "none"} | ({"verify"} if speculative else set())


def test_engine_dtype_rule_and_bad_names():
    from flashdrive_train.inference.engine import engine_dtype

    assert engine_dtype("auto", "cpu") == torch.float32 and engine_dtype(None, "cpu") == torch.float32
    assert engine_dtype("auto", "cuda") == torch.bfloat16  # the device is only named, never touched
    assert engine_dtype("auto", "cpu", fallback="bfloat16") == torch.bfloat16  # model.dtype off CUDA
    assert engine_dtype("float32", "cuda") == torch.float32  # an explicit dtype wins everywhere
    for bad in ("int8", "fp32", "bool"):
        with pytest.raises(ValueError, match=f"engine.dtype='{bad}': expected auto, float32, bfloat16"):
            engine_dtype(bad, "cpu")


def test_engine_loads_every_weight_in_its_dtype(world, tmp_path):
    """engine.dtype=bfloat16: the base, the overlay and the drafter are read straight into bf16 (the
    same values as rounding the fp32 weights), and the engine steps in it."""
    from helpers.exports import write_drafter, write_overlay

    from flashdrive_train.data.world.tokenizer import build_tiny_tokenizer
    from flashdrive_train.model import save_vla

    model, _, drafter, windows, noise = world
    save_vla(model, tmp_path / "base")
    build_tiny_tokenizer(model.cfg).save(str(tmp_path / "base" / "tokenizer.json"))
    write_overlay(model, tmp_path / "base", tmp_path / "ft")
    write_drafter(drafter, tmp_path / "base", tmp_path / "dft")
    switches = Switches(streaming=True, speculative=True)
    base = Base.resolve(tmp_path / "base").check()
    engine = Engine.load(
        base,
        switches,
        EngineConfig(max_new_tokens=MAX_NEW),
        streaming_ft=base.check_overlay(tmp_path / "ft"),
        drafter=base.check_drafter(tmp_path / "dft"),
        dtype="bfloat16",
    )
    for part in (engine.model, engine.drafter):
        dtypes = {p.dtype for p in part.parameters()}
        assert dtypes == {torch.bfloat16}, dtypes
    w = engine.model.vlm.model.language_model.layers[0].self_attn.q_proj.weight
    ref = model.vlm.model.language_model.layers[0].self_attn.q_proj.weight
    assert torch.equal(w, ref.to(torch.bfloat16))
    for k, window in enumerate(windows):
        out = engine.step(window, noise[k, :1])
        assert torch.isfinite(out.xyz).all() and out.spec.rounds >= 1


def test_batches_for_a_cuda_engine_take_pixels_through_pinned_memory(world, monkeypatch):
    """``BatchBuilder.on``: pinned by default only for a CUDA target; with ``pin`` the pixel values go
    through ``pin_memory`` and a non-blocking copy, and the batch equals the unpinned one. This CPU-only
    torch has no pinned-memory allocator (``pin_memory`` raises without an accelerator), so the pin is
    a recording stand-in here; tests/test_gpu.py's engine runs take the real one."""
    _, builder, _, windows, _ = world
    assert builder.on("cuda").pin and not builder.on("cpu").pin and not builder.pin
    pinned = []
    monkeypatch.setattr(torch.Tensor, "pin_memory", lambda t: (pinned.append(t.shape), t.clone())[1])
    real_to = torch.Tensor.to
    blocking = []

    def to(t, *args, **kwargs):
        blocking.append(kwargs.get("non_blocking", False))
        return real_to(t, *args, **kwargs)

    plain = builder.on("cpu")([windows[0]], with_coc=False)
    assert not pinned
    monkeypatch.setattr(torch.Tensor, "to", to)
    got = builder.on("cpu", pin=True)([windows[0]], with_coc=False)
    assert pinned == [plain.pixel_values.shape] and True in blocking
    for name in ("input_ids", "attention_mask", "pixel_values", "image_grid_thw", "hist_xyz"):
        assert torch.equal(getattr(got, name), getattr(plain, name)), name
    engine = Engine(copy.deepcopy(world[0]), builder, Switches())
    assert engine.builder.device == engine.device and not engine.builder.pin  # a CPU engine: no pinning
