"""The quant switch (inference/quant.py): which layers it touches, what each mode stores, its errors,
and the engine over quantised weights (speculative still lossless against its own greedy)."""

import copy
import dataclasses
import sys

import pytest
import torch
from helpers.models import builder_for, clip_windows, make_model
from torch import nn

from flashdrive_train.inference.engine import Engine, EngineConfig, Switches
from flashdrive_train.inference.quant import Fp8Int4ReferenceLinear, quantize, quantized_linears
from flashdrive_train.model.drafter import Drafter, drafter_config_for
from flashdrive_train.model.init import init_weights
from flashdrive_train.model.text import fuse_projections
from flashdrive_train.model.vla import AlpamayoVLA

pytest.importorskip("torchao")
BLOCK_PREFIXES = ("vlm.model.visual.blocks.", "vlm.model.language_model.layers.", "expert.layers.")


@pytest.fixture(scope="module")
def model():
    model = make_model(layers=2)
    for part in (model.expert, model.action_in_proj, model.action_out_proj):
        init_weights(part)  # a smooth expert, as in test_engine: rounding does not blow up over Euler steps
    return model


def test_only_transformer_block_linears_are_chosen(model):
    fused = copy.deepcopy(model)
    fuse_projections(fused)
    for m in (model, fused):
        linears = {n for n, x in m.named_modules() if isinstance(x, nn.Linear)}
        chosen = set(quantized_linears(m))
        assert chosen == {n for n in linears if n.startswith(BLOCK_PREFIXES)}
        # what stays in full precision: the boundaries every token passes through
        kept = linears - chosen
        assert {"vlm.lm_head", "action_out_proj", "vlm.model.visual.merger.linear_fc1"} <= kept
    assert "vlm.model.language_model.layers.0.self_attn.qkv_proj" in quantized_linears(fused)


def test_int8_stores_int8_rows_within_half_a_step(model):
    q = copy.deepcopy(model)
    n = quantize(q, "int8")
    assert n == len(quantized_linears(model))
    for name in quantized_linears(model):
        w = model.get_submodule(name).weight.detach()
        qw = q.get_submodule(name).weight
        assert qw.qdata.dtype == torch.int8 and qw.qdata.shape == w.shape
        # symmetric over int8: one scale per output row, its largest weight at (127 - (-128)) / 2 steps
        step = w.abs().amax(1, keepdim=True) / 127.5
        torch.testing.assert_close(qw.scale.reshape(-1, 1), step, rtol=1e-5, atol=0)
        err = (qw.dequantize() - w).abs()
        assert (err <= step / 2 + 1e-7).all() and err.max() > 0
    lm = q.get_submodule("vlm.lm_head").weight
    assert type(lm) is nn.Parameter and torch.equal(lm, model.vlm.lm_head.weight)


def test_quantising_leaves_inductors_settings_alone(model):
    """A quantised row changes no process-wide compile setting the rows after it would inherit."""
    before = torch._inductor.config.get_config_copy()
    for mode in ("int8", "w4a8_reference"):
        quantize(copy.deepcopy(model), mode)
    after = torch._inductor.config.get_config_copy()
    assert {k: after[k] for k in before if after[k] != before[k]} == {}


def test_w4a8_reference_stores_int4_groups_and_quantises_activations(model):
    q = copy.deepcopy(model)
    quantize(q, "w4a8_reference", group_size=32)
    name = "vlm.model.language_model.layers.0.mlp.down_proj"  # 192 inputs: 6 groups
    w, qw = model.get_submodule(name).weight.detach(), q.get_submodule(name).weight
    assert int(qw.qdata.min()) >= -8 and int(qw.qdata.max()) <= 7 and qw.scale.shape == (64, 6)
    groups = qw.dequantize().reshape(64, 6, 32)
    assert max(len(torch.unique(g)) for g in groups.reshape(-1, 32)) <= 16  # 4 bits per weight
    step = w.reshape(64, 6, 32).abs().amax(-1, keepdim=True) / 7.5
    assert ((groups - w.reshape(64, 6, 32)).abs() <= step / 2 + 1e-6).all()
    # activations go through int8 per token: the layer is not the float layer of the int4 weights
    x = torch.randn(5, 192, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        y, y_w4 = q.get_submodule(name)(x), nn.functional.linear(x, qw.dequantize())
    assert 0 < (y - y_w4).abs().max() < 0.05 * y_w4.abs().max()


def test_modes_fail_clearly(model):
    q = copy.deepcopy(model)
    with pytest.raises(ValueError, match=r"no w4a8 kernel for device 'cpu'.*w4a8_reference"):
        quantize(q, "w4a8")
    with pytest.raises(
        ValueError, match=r"quant='int4': expected one of none, int8, w4a8, w4a8_reference, w4a8_fp8,"
    ):
        quantize(q, "int4")
    too_wide = r"quant_group_size=24 does not divide .*visual\.blocks\.0\.attn\.qkv \(32\)"
    with pytest.raises(ValueError, match=too_wide):
        quantize(q, "w4a8_reference", group_size=24)
    with pytest.raises(ValueError, match=r"no w4a8_fp8 kernel for device 'cpu'.*w4a8_fp8_reference"):
        quantize(q, "w4a8_fp8")
    with pytest.raises(ValueError, match=r"kernels' group of 128 does not divide .*qkv \(32\)"):
        quantize(q, "w4a8_fp8_reference")
    with pytest.raises(ValueError, match="not torch.float64"):
        quantize(copy.deepcopy(model).double(), "int8")
    assert all(type(p) is nn.Parameter for p in q.parameters())  # every refusal changed nothing
    with pytest.raises(ValueError, match="quant='int4'"):
        Switches.parse({"quant": "int4"})
    assert Switches.parse({"fused": True, "quant": "int8"}).label() == "fused+int8"


def test_without_torchao_a_quant_row_names_the_extra(model, monkeypatch):
    monkeypatch.setitem(sys.modules, "torchao.quantization", None)  # as if torchao were not installed
    q = copy.deepcopy(model)
    with pytest.raises(
        ImportError, match=r"quant=int8 needs torchao \(pip install 'flashdrive_train\[quant\]'\)"
    ):
        quantize(q, "int8")
    assert quantize(q, "none") == 0 and all(type(p) is nn.Parameter for p in q.parameters())


@pytest.mark.parametrize("quant", ["int8", "w4a8_reference"])
def test_quantised_engine_streams_and_speculates_losslessly(model, quant):
    """Over quantised weights the speculative engine still decodes the (quantised) target's own greedy
    CoC token for token. Its trajectories equal the plain engine's up to rounding of the verify blocks'
    KV (fp32: 5 mm here; int8 9 mm; w4a8 36 mm, where a rounding flip of one per-token int8 activation
    scale moves a step), far below what quantising moves them (0.36 / 0.45 m against float)."""
    torch.manual_seed(1)
    drafter = Drafter(drafter_config_for(model.cfg, block_size=4)).eval()
    windows, builder = clip_windows(model, 3, seed=3), builder_for(model)
    noise = torch.randn(3, 2, model.n_waypoints, 2, generator=torch.Generator().manual_seed(0))
    cfg = EngineConfig(max_new_tokens=12)

    def run(**sw):
        e = Engine(copy.deepcopy(model), builder, Switches(streaming=True, fused=True, **sw), cfg, drafter)
        return [e.step(w, noise[i]) for i, w in enumerate(windows)]

    full, plain, spec = run(), run(quant=quant), run(quant=quant, speculative=True)
    for a, b in zip(plain, spec, strict=True):
        assert a.coc == b.coc and b.spec.rounds >= 1
        assert torch.isfinite(a.xyz).all()
        torch.testing.assert_close(b.xyz, a.xyz, atol=0.05, rtol=0)
    moved = max((a.xyz - f.xyz).abs().max().item() for f, a in zip(full, plain, strict=True))
    assert moved > 0.1  # the switch changed the weights the engine ran


@pytest.fixture(scope="module")
def wide():
    """A one-layer model whose block linears are multiples of 128 wide (the f8i4 kernels' group)."""
    cfg = make_model(layers=1).cfg
    text = dataclasses.replace(cfg.vlm.text, hidden_size=128, intermediate_size=256)
    vision = dataclasses.replace(cfg.vlm.vision, hidden_size=128, intermediate_size=256, out_hidden_size=128)
    expert = dataclasses.replace(cfg.expert, hidden_size=128, intermediate_size=256)
    cfg = dataclasses.replace(cfg, vlm=dataclasses.replace(cfg.vlm, text=text, vision=vision), expert=expert)
    torch.manual_seed(0)
    model = AlpamayoVLA(cfg).eval()
    init_weights(model, std=0.2)
    for part in (model.expert, model.action_in_proj, model.action_out_proj):
        init_weights(part)
    return model


def test_w4a8_fp8_reference_rounds_weights_and_activations_as_the_kernel(wide):
    q = copy.deepcopy(wide)
    assert quantize(q, "w4a8_fp8_reference") == len(quantized_linears(wide))
    name = "vlm.model.language_model.layers.0.mlp.down_proj"  # 256 inputs: 2 groups of 128
    w, layer = wide.get_submodule(name).weight.detach(), q.get_submodule(name)
    assert isinstance(layer, Fp8Int4ReferenceLinear)
    assert int(layer.qdata.min()) >= -8 and int(layer.qdata.max()) <= 7
    assert layer.group_scale.dtype == torch.float8_e4m3fn and layer.group_scale.shape == (128, 2)
    deq = layer.dequantize()
    assert max(len(torch.unique(g)) for g in deq.reshape(-1, 128)) <= 16  # 4 bits per weight
    # a group's int4 step is its largest magnitude / 8, whose positive end clamps to 7 (one step off);
    # e4m3's 3 mantissa bits add up to 1/16 of a value (at most 8 steps) twice: the row's rounding and
    # the rounding of int4 x group scale
    step = w.reshape(128, 2, 128).abs().amax(-1, keepdim=True) / 8
    err = (deq.reshape(128, 2, 128) - w.reshape(128, 2, 128)).abs()
    assert (err <= 2 * step).all() and (err > step).any()
    x = torch.randn(5, 256, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        y, y_w4 = layer(x), nn.functional.linear(x, deq)
    assert 0 < (y - y_w4).abs().max() < 0.1 * y_w4.abs().max()  # activations rounded to e4m3 per token


def test_w4a8_fp8_reference_engine_speculates_losslessly(wide):
    torch.manual_seed(1)
    drafter = Drafter(drafter_config_for(wide.cfg, block_size=4)).eval()
    windows, builder = clip_windows(wide, 2, seed=3), builder_for(wide)
    noise = torch.randn(2, 1, wide.n_waypoints, 2, generator=torch.Generator().manual_seed(0))

    def run(**sw):
        e = Engine(
            copy.deepcopy(wide),
            builder,
            Switches(streaming=True, fused=True, **sw),
            EngineConfig(12),
            drafter,
        )
        return [e.step(w, noise[i]) for i, w in enumerate(windows)]

    full, plain = run(), run(quant="w4a8_fp8_reference")
    spec = run(quant="w4a8_fp8_reference", speculative=True)
    for a, b in zip(plain, spec, strict=True):
        assert a.coc == b.coc and torch.isfinite(a.xyz).all()
    assert max((a.xyz - f.xyz).abs().max().item() for f, a in zip(full, plain, strict=True)) > 0
