"""scripts/bench_engine.py holds one row's model at a time (Alpamayo 1.5 is 22 GB in bf16: a GPU holds
few), builds it in the benchmark's dtype, and writes its JSON after every row."""

import gc
import importlib.util
import json
import sys
import weakref
from pathlib import Path

import torch

from flashdrive_train.inference.engine import Engine
from flashdrive_train.model.vla import AlpamayoVLA

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


def load_bench():
    sys.path.insert(0, str(SCRIPTS))  # the script imports its neighbour bench_streaming
    try:
        spec = importlib.util.spec_from_file_location("bench_engine", SCRIPTS / "bench_engine.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(str(SCRIPTS))
    return module


def test_the_bench_builds_one_row_at_a_time_and_writes_each_row(monkeypatch, tmp_path):
    bench = load_bench()
    built: list[weakref.ref] = []
    alive_at_build: list[int] = []
    build = bench.build

    def spy(preset, device="cpu", dtype=torch.float32, guided=False):
        if device != "meta":
            gc.collect()
            alive_at_build.append(sum(r() is not None for r in built))
        model, builder = build(preset, device, dtype, guided)
        if device != "meta":
            built.append(weakref.ref(model))
        return model, builder

    writes: list[list[str]] = []
    write = bench.write_json
    monkeypatch.setattr(bench, "build", spy)
    monkeypatch.setattr(Engine, "_compile", lambda self: None)  # not what this test is about (slow on CPU)
    monkeypatch.setattr(
        bench, "write_json", lambda a, r: (writes.append(sorted(r["repeats"][0])), write(a, r))
    )
    out = tmp_path / "bench.json"
    rows = ["baseline", "speculative", "system"]
    argv = ["bench", "--model", "tiny", "--steps", "2", "--warmup", "1", "--max-new-tokens", "3"]
    monkeypatch.setattr(sys, "argv", [*argv, "--adaptive", "4", "2", "--rows", *rows, "--json", str(out)])
    bench.main()
    # four models (the speculative row's untimed reference pass is one), never two at once
    assert len(alive_at_build) == 4 and alive_at_build == [0, 0, 0, 0]
    assert writes[:3] == [["baseline"], ["baseline", "speculative"], rows]  # after each row, then the summary
    assert set(json.loads(out.read_text())["latency_ms"]) == set(rows)


def test_the_bench_builds_its_model_in_the_target_dtype(monkeypatch):
    bench = load_bench()
    made = []

    def spy(cfg):
        model = AlpamayoVLA(cfg)
        made.append({p.dtype for p in model.parameters()})  # before any cast
        return model

    monkeypatch.setattr(bench, "AlpamayoVLA", spy)
    model, _ = bench.build("tiny", "cpu", torch.bfloat16)
    assert made == [{torch.bfloat16}] and torch.get_default_dtype() == torch.float32
    assert {b.dtype for b in model.buffers() if b.is_floating_point()} <= {torch.bfloat16}


def test_the_bench_prompts_a_release_shaped_vocabulary():
    """Alpamayo 1.5's ids (Qwen's specials at 151643-151656, Alpamayo's tokens after 151669): the
    bench's tokenizer puts every special where the config has it, and an engine steps on it (here the
    tiny model's widths under 1.5's vocabulary; the real one does not fit a CPU test)."""
    import dataclasses

    from flashdrive_train.inference.engine import EngineConfig
    from flashdrive_train.model.presets import load_preset

    bench = load_bench()
    tiny, release = load_preset("tiny"), load_preset("alpamayo1_5")
    ids = {k: getattr(release.vlm, k) for k in ("image_token_id", "video_token_id", "vision_start_token_id")}
    text = dataclasses.replace(tiny.vlm.text, vocab_size=release.vlm.text.vocab_size)
    vlm = dataclasses.replace(tiny.vlm, text=text, vision_end_token_id=release.vlm.vision_end_token_id, **ids)
    cfg = dataclasses.replace(tiny, model_type="alpamayo1_5", vlm=vlm, tokens=release.tokens)
    tok = bench.bench_tokenizer(cfg)
    assert tok.token_to_id("<|vision_start|>") == 151652 and tok.token_to_id("<|im_start|>") == 151644
    assert tok.get_vocab_size(with_added_tokens=True) == release.vlm.text.vocab_size
    model = AlpamayoVLA(cfg).eval()
    engine = Engine(model, bench.BatchBuilder(model, tok), bench.Switches(), EngineConfig(max_new_tokens=3))
    window = bench.clip_windows(model, 1)[0]
    out = engine.step(window, torch.randn(1, model.n_waypoints, 2))
    assert torch.isfinite(out.xyz).all() and len(out.coc) <= 3


def test_the_bench_runs_each_row_guided_too(monkeypatch, tmp_path):
    """--guidance: a 1.5 guidance preset, every window with navigation, each row beside its guided
    twin, and the twin compared against it."""
    bench = load_bench()
    monkeypatch.setattr(Engine, "_compile", lambda self: None)
    out = tmp_path / "bench.json"
    argv = ["bench", "--model", "tiny", "--steps", "2", "--warmup", "1", "--max-new-tokens", "3"]
    monkeypatch.setattr(sys, "argv", [*argv, "--rows", "baseline", "--guidance", "--json", str(out)])
    bench.main()
    result = json.loads(out.read_text())
    assert set(result["latency_ms"]) == {"baseline", "baseline+guidance"}
    assert "baseline+guidance vs baseline" in result["speedup"]
