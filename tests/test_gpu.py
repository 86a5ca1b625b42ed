"""On a CUDA device (``-m gpu``; ``scripts/gpu_check.sh`` runs these, without the suite's conftest): the
attention paths on the GPU's kernels equal the masked reference, and the engine runs a clip in bf16,
the system row and every technique, eager and compiled (CUDA graphs), with the same CoC. Skipped
without CUDA."""

import copy

import pytest
import torch
from helpers.models import builder_for, clip_windows, make_model

from flashdrive_train.inference.engine import Engine, EngineConfig, Switches
from flashdrive_train.model.drafter import Drafter, drafter_config_for
from flashdrive_train.model.text import attention, causal_mask, chunk_causal_mask

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device"),
]


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize("path", ["decode", "prefill", "verify", "bucketed_decode", "bucketed_verify"])
def test_cuda_attention_paths_equal_the_masked_reference(path, dtype):
    """bucketed: the queries' slots end 20 before the keys' (a cache read at its padded length), under
    a bool mask: the memory-efficient kernel over query heads packed per KV head."""
    g = torch.Generator(device="cuda").manual_seed(0)
    B, H, KV, D, S = 1, 8, 2, 64, 300
    T = {"decode": 1, "prefill": S, "verify": 9, "bucketed_decode": 1, "bucketed_verify": 9}[path]
    q, k, v = (
        torch.randn(B, h, n, D, generator=g, device="cuda", dtype=dtype)
        for h, n in ((H, T), (KV, S), (KV, S))
    )
    end = S - 20 if path.startswith("bucketed") else S
    allowed = causal_mask(torch.arange(end - T, end, device="cuda"), S)
    mask = chunk_causal_mask(T, S, q.device) if path == "verify" else None
    mask = allowed if path.startswith("bucketed") else mask
    out = attention(q, k, v, mask, is_causal=path == "prefill", gqa=True)
    rep = H // KV
    ref = torch.nn.functional.scaled_dot_product_attention(
        q.float(), k.float().repeat_interleave(rep, 1), v.float().repeat_interleave(rep, 1), attn_mask=allowed
    )
    tol = 1e-5 if dtype == torch.float32 else 2e-2
    assert (out.float() - ref).abs().max() < tol


ROWS = {  # conf/eval.yaml's system row (plain decode, the full prefill) and its all row
    "system": dict(fused=True),
    "all": dict(streaming=True, speculative=True, adaptive_steps=True, fused=True),
}


@pytest.mark.parametrize("T", [1, 9, 300])
def test_cuda_masked_gqa_attention_runs_a_fused_kernel(T):
    """A bool mask with GQA (the streaming prefill, verify and the tail under torch.compile) runs the
    memory-efficient or flash kernel: the math kernel is ruled out, so a fallback raises."""
    from torch.nn.attention import SDPBackend, sdpa_kernel

    g = torch.Generator(device="cuda").manual_seed(0)
    B, H, KV, D, S = 1, 16, 8, 128, 300
    q = torch.randn(B, H, T, D, generator=g, device="cuda", dtype=torch.bfloat16)
    k, v = (torch.randn(B, KV, S, D, generator=g, device="cuda", dtype=torch.bfloat16) for _ in range(2))
    mask = causal_mask(torch.arange(S - T, S, device="cuda"), S)
    with sdpa_kernel([SDPBackend.MATH]):
        ref = attention(q, k, v, mask, gqa=True)
    with sdpa_kernel(
        [SDPBackend.EFFICIENT_ATTENTION, SDPBackend.FLASH_ATTENTION, SDPBackend.CUDNN_ATTENTION]
    ):
        out = attention(q, k, v, mask, gqa=True)
    assert (out.float() - ref.float()).abs().max() < 2e-2


@pytest.mark.parametrize("row", list(ROWS))
def test_cuda_engine_runs_a_clip_in_bf16_eager_and_compiled(row):
    """Compiled with CUDA-graph trees (one generation per step): every step's outputs, read only after
    the whole clip has run, are those of eager; no graph output of one module was overwritten while
    the next read it ("accessing tensor output of CUDAGraphs that has been overwritten")."""
    model = make_model(layers=2).to("cuda", torch.bfloat16)
    torch.manual_seed(1)
    drafter = Drafter(drafter_config_for(model.cfg, block_size=4)).to("cuda", torch.bfloat16).eval()
    windows = clip_windows(model, 6, seed=3)
    noise = torch.randn(6, 1, model.n_waypoints, 2, generator=torch.Generator().manual_seed(0))
    cfg = EngineConfig(max_new_tokens=12, compile_mode="reduce-overhead")
    runs = {}
    for compiled in (False, True):
        sw = Switches(**ROWS[row], compile=compiled)
        engine = Engine(copy.deepcopy(model), builder_for(model), sw, cfg, copy.deepcopy(drafter))
        runs[compiled] = [engine.step(w, noise[i].to(torch.bfloat16)) for i, w in enumerate(windows)]
    for eager, compiled in zip(runs[False], runs[True], strict=True):
        assert torch.isfinite(compiled.xyz).all()
        assert compiled.spec is None or compiled.spec.rounds >= 1
        assert compiled.coc == eager.coc
        torch.testing.assert_close(compiled.xyz, eager.xyz, atol=0.5, rtol=0.05)  # bf16 over 64 waypoints


def test_cuda_graphs_run_every_cache_writing_graph_and_a_clip_compiles_in_its_first_windows():
    """Over the static caches (``KVCache.allocate`` marks their buffers static addresses) CUDA-graph
    trees skip no compiled graph for writing the cache, and once a clip's first full and streaming
    windows have run, later windows replay what is compiled: dynamo raises on any recompile."""
    from torch._dynamo.utils import counters

    model = make_model(layers=2).to("cuda", torch.bfloat16)
    torch.manual_seed(1)
    drafter = Drafter(drafter_config_for(model.cfg, block_size=4)).to("cuda", torch.bfloat16).eval()
    windows = clip_windows(model, 5, seed=5)
    noise = torch.randn(5, 1, model.n_waypoints, 2, generator=torch.Generator().manual_seed(2))
    sw = Switches(streaming=True, speculative=True, adaptive_steps=True, fused=True, compile=True)
    cfg = EngineConfig(max_new_tokens=12, compile_mode="reduce-overhead")
    engine = Engine(copy.deepcopy(model), builder_for(model), sw, cfg, copy.deepcopy(drafter))
    counters.clear()
    for i in range(2):
        engine.step(windows[i], noise[i].to(torch.bfloat16))
    with torch._dynamo.config.patch(error_on_recompile=True):
        outs = [engine.step(windows[i], noise[i].to(torch.bfloat16)) for i in range(2, 5)]
    assert all(torch.isfinite(o.xyz).all() for o in outs)
    assert counters["inductor"]["cudagraph_skips"] == 0, dict(counters["inductor"])


def test_cuda_w4a8_fp8_kernel_matches_its_reference():
    """quant=w4a8_fp8 (fbgemm's f8i4 kernels through torchao) gives the numbers of its CPU reference
    (``Fp8Int4ReferenceLinear``), which assumes the kernel rounds each int4 x group-scale product to
    e4m3: a wrong assumption shows as a few percent here. Skipped without fbgemm-gpu-genai or sm_90."""
    pytest.importorskip("torchao")
    pytest.importorskip("fbgemm_gpu.experimental.gen_ai")
    if torch.cuda.get_device_capability() < (9, 0):
        pytest.skip("the f8i4 kernels need sm_90 or newer")
    from torch import nn

    from flashdrive_train.inference.quant import quantize

    torch.manual_seed(0)
    lin = nn.Linear(512, 256, bias=False)
    block = nn.ModuleDict(
        {"language_model": nn.ModuleDict({"layers": nn.ModuleList([nn.ModuleDict({"p": lin})])})}
    )
    block = block.to("cuda", torch.bfloat16)
    ref, ker = copy.deepcopy(block), copy.deepcopy(block)
    assert quantize(ref, "w4a8_fp8_reference") == quantize(ker, "w4a8_fp8") == 1
    x = torch.randn(7, 512, device="cuda", dtype=torch.bfloat16)
    with torch.no_grad():
        y_ref = ref["language_model"]["layers"][0]["p"](x).float()
        y = ker["language_model"]["layers"][0]["p"](x).float()
    assert (y - y_ref).abs().max() < 0.01 * y_ref.abs().max()


def test_cuda_a_freed_bench_row_leaves_no_memory_behind():
    """scripts/bench_engine.py holds one row at a time: once a compiled row (CUDA graphs recorded over
    its weights) is freed, the device's allocated memory is back where it was before the row."""
    import importlib.util
    import sys
    from pathlib import Path

    scripts = Path(__file__).resolve().parents[1] / "scripts"
    sys.path.insert(0, str(scripts))
    try:
        spec = importlib.util.spec_from_file_location("bench_engine", scripts / "bench_engine.py")
        bench = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(bench)
    finally:
        sys.path.remove(str(scripts))
    torch.cuda.synchronize()
    before = torch.cuda.memory_allocated()
    model, builder = bench.build("tiny", "cuda", torch.bfloat16)
    cfg = EngineConfig(max_new_tokens=6, compile_mode="reduce-overhead")
    engine = Engine(model, builder, Switches(fused=True, compile=True), cfg)
    windows = clip_windows(model, 3, seed=1)
    for w in windows:
        engine.step(w, torch.randn(1, model.n_waypoints, 2, dtype=torch.bfloat16))
    assert torch.cuda.memory_allocated() > before
    del engine, model, builder
    bench.free("cuda")
    assert torch.cuda.memory_allocated() <= before + 2**20


@pytest.mark.parametrize("speculative", [False, True], ids=["decode", "speculative"])
def test_cuda_graph_recordings_per_row_stay_constant_after_the_first_clip(monkeypatch, speculative):
    """With one cache bucket over the whole allocated cache (``cache_bucket`` >= its capacity) every
    decode token, verify block, tail and expert call of any clip reads the same key length: a second
    clip, with its own CoC lengths, records no CUDA graph the first did not (the trees' recordings
    counted as ``scripts/bench_engine.py`` counts them)."""
    from torch._inductor.cudagraph_trees import CUDAGraphTreeManager

    recorded = [0]
    record = CUDAGraphTreeManager.record_function

    def counted(self, *args, **kwargs):
        recorded[0] += 1
        return record(self, *args, **kwargs)

    monkeypatch.setattr(CUDAGraphTreeManager, "record_function", counted)
    torch._dynamo.reset()
    model = make_model(layers=2).to("cuda", torch.bfloat16)
    torch.manual_seed(1)
    drafter = Drafter(drafter_config_for(model.cfg, block_size=4)).to("cuda", torch.bfloat16).eval()
    sw = Switches(streaming=True, speculative=speculative, compile=True)
    cfg = EngineConfig(max_new_tokens=12, compile_mode="reduce-overhead", cache_bucket=1 << 16)
    engine = Engine(copy.deepcopy(model), builder_for(model), sw, cfg, copy.deepcopy(drafter))
    noise = torch.randn(3, 1, model.n_waypoints, 2, generator=torch.Generator().manual_seed(2))
    counts = []
    for seed in (5, 6):
        engine.reset()
        for i, w in enumerate(clip_windows(model, 3, seed=seed)):
            engine.step(w, noise[i].to(torch.bfloat16))
        counts.append(recorded[0])
    assert counts[0] > 0 and counts[1] == counts[0], counts
    torch._dynamo.reset()
