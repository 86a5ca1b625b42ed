"""The shapes a compiled engine row feeds its graphs over a clip are bounded: CUDA-graph trees record one
graph per distinct set of concrete input shapes (and int inputs) of a compiled graph, so a shape that
changes with every decoded token records a graph inside a timed step. Here every compiled graph is run
by a spy backend (dynamo's graphs, run as they are, no inductor) that records each call's signature."""

import copy

import pytest
import torch
from helpers.models import builder_for, clip_windows, make_model

from flashdrive_train.inference.engine import Engine, EngineConfig, Switches
from flashdrive_train.model.drafter import Drafter, drafter_config_for

STEPS, MAX_NEW, BUCKET = 3, 12, 8


class Spy:
    """A torch.compile backend: each graph runs as dynamo traced it; each call's (compiled callable,
    graph, shapes and int inputs) is recorded, which is what a CUDA-graph tree keys its recordings on."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, int, tuple]] = []
        self.graphs = 0

    def backend(self, label: str):
        def compile_graph(gm: torch.fx.GraphModule, example_inputs):
            gid = self.graphs
            self.graphs += 1

            def run(*args):
                sig = tuple(tuple(a.shape) if isinstance(a, torch.Tensor) else a for a in args)
                self.calls.append((label, gid, sig))
                return gm.forward(*args)

            return run

        return compile_graph

    def decoder_groups(self, hidden: int) -> dict[tuple, set]:
        """The decoder layers' distinct signatures (``TextModel._layers``: the VLM and the expert), by
        graph and by the new tokens' shape [1, T, hidden]."""
        groups: dict[tuple, set] = {}
        for label, gid, sig in self.calls:
            if label == "_layers":
                h = next(s for s in sig if isinstance(s, tuple) and len(s) == 3 and s[2] == hidden)
                groups.setdefault((gid, h), set()).add(sig)
        return groups


def compiled_row(monkeypatch, sw: Switches, cfg: EngineConfig, world) -> tuple[Engine, Spy]:
    model, builder, drafter = world
    spy = Spy()
    real = torch.compile

    def spied(fn=None, **kwargs):
        return real(fn, backend=spy.backend(fn.__name__), dynamic=kwargs.get("dynamic"))

    monkeypatch.setattr(torch, "compile", spied)
    torch._dynamo.reset()
    e = Engine(copy.deepcopy(model), builder, sw, cfg, copy.deepcopy(drafter))
    return e, spy


@pytest.fixture(scope="module")
def world():
    model = make_model(layers=2)
    torch.manual_seed(1)
    drafter = Drafter(drafter_config_for(model.cfg, block_size=4)).eval()
    return model, builder_for(model), drafter


@pytest.mark.parametrize("speculative", [False, True], ids=["decode", "speculative"])
def test_a_compiled_clip_feeds_its_decoders_one_shape_per_cache_bucket(world, monkeypatch, speculative):
    """Decode tokens, verify blocks, the tail and the expert read the static cache at its length rounded
    up to ``cache_bucket`` (the slots past it masked): per graph and token count, the signatures a
    clip's decoders see are bounded by the buckets its lengths fall in, where they grew with every
    token; a second clip adds none."""
    model = world[0]
    windows = clip_windows(model, 2 * STEPS, seed=3)
    noise = torch.randn(2 * STEPS, 1, model.n_waypoints, 2, generator=torch.Generator().manual_seed(0))
    sw = Switches(streaming=True, speculative=speculative, compile=True)
    e, spy = compiled_row(monkeypatch, sw, EngineConfig(max_new_tokens=MAX_NEW, cache_bucket=BUCKET), world)
    for i in range(STEPS):
        e.step(windows[i], noise[i])
    first = spy.decoder_groups(model.cfg.vlm.text.hidden_size)
    # a clip's cache lengths span the CoC, its two closing tokens and a verify block past the prompt
    span = MAX_NEW + 2 + world[2].cfg.block_size
    assert first and all(len(s) <= span // BUCKET + 2 for s in first.values()), first
    e.reset()
    for i in range(STEPS, 2 * STEPS):
        e.step(windows[i], noise[i])
    assert spy.decoder_groups(model.cfg.vlm.text.hidden_size) == first  # nothing new to record
    torch._dynamo.reset()


def test_the_spy_sees_one_signature_per_length_with_one_slot_buckets(world, monkeypatch):
    """The probe can fail: with ``cache_bucket=1`` each decoded token's cache length is its own
    signature of the one-token decode graph."""
    model = world[0]
    windows = clip_windows(model, 1, seed=3)
    noise = torch.randn(1, 1, model.n_waypoints, 2, generator=torch.Generator().manual_seed(0))
    cfg = EngineConfig(max_new_tokens=MAX_NEW, cache_bucket=1)
    e, spy = compiled_row(monkeypatch, Switches(compile=True), cfg, world)
    out = e.step(windows[0], noise[0])
    hidden = model.cfg.vlm.text.hidden_size
    decode = [s for (_, h), s in spy.decoder_groups(hidden).items() if h == (1, 1, hidden)]
    assert len(decode) == 1 and len(decode[0]) >= out.decoded_tokens - 2
    torch._dynamo.reset()


def test_the_bucket_is_a_setting_of_every_engine_config(tmp_path):
    """engine.cache_bucket (conf/eval.yaml, closed_loop.yaml, the AlpaSim driver's) reaches the engine."""
    import dataclasses

    from flashdrive_train.inference.rows import engine_config
    from flashdrive_train.integrations.alpasim.driver import load_settings
    from flashdrive_train.schema import default_section
    from flashdrive_train.schema.sections import EngineSchema

    sections = [default_section(job, "engine", EngineSchema) for job in ("eval", "closed_loop")]
    settings = tmp_path / "driver.yaml"
    settings.write_text("base: /ckpt\n")  # the driver's own defaults under a user's file
    for e in [*sections, load_settings(settings).engine]:
        assert engine_config(e, 4).cache_bucket == e.cache_bucket == 32, e
        assert engine_config(dataclasses.replace(e, cache_bucket=8), 4).cache_bucket == 8
