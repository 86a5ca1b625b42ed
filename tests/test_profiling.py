"""The per-stage profile: every op an engine step runs lands in the stage that ran it."""

import pytest
import torch
from helpers.models import builder_for, clip_windows, make_model

from flashdrive_train.inference.engine import STAGES, Engine, EngineConfig, Switches
from flashdrive_train.inference.profiling import OVERHEAD, format_stage_tables, stage_times


@pytest.fixture(scope="module")
def engine_and_window():
    model = make_model(layers=1)
    engine = Engine(model, builder_for(model), Switches(streaming=True), EngineConfig(max_new_tokens=4))
    return engine, clip_windows(model, 1, seed=0)[0], torch.randn(1, model.n_waypoints, 2)


def test_each_stage_holds_its_ops_and_no_more_than_its_time(engine_and_window):
    engine, window, noise = engine_and_window
    out = {}
    per = stage_times(lambda: out.setdefault("step", engine.step(window, noise)), engine.device)
    latency = out["step"].latency
    assert list(per) == list(STAGES)
    for s, ops in per.items():
        assert OVERHEAD in ops and any(n.startswith("aten::") for n in ops), (s, ops)
        # self times below the range add up to the range's own wall time, inside the stage's timer
        assert 0.2 * latency[s] * 1e6 < sum(ops.values()) <= latency[s] * 1e6, (s, latency[s])
    assert "aten::conv3d" in per["encode"] or "aten::linear" in per["encode"]
    assert not any("conv" in n for s in ("decode", "action") for n in per[s])  # the patch embed is encode's
    text = format_stage_tables(per, steps=1, top=3)
    assert text.count(" ms per step") == len(STAGES) and text.count("%") == 3 * len(STAGES)


@pytest.mark.parametrize("speculative", [False, True])
def test_decoding_waits_for_the_device_once_per_token_or_round(speculative):
    """Host syncs (``profiling.SYNCS``), counted on the CPU: one copy of the token(s) per decoded token,
    or per speculative round, plus one before the loop; the plain loop used to read 4 values and each
    appended token apart."""
    from collections import Counter

    from flashdrive_train.model.drafter import Drafter, drafter_config_for

    model = make_model(layers=1)
    torch.manual_seed(1)
    drafter = Drafter(drafter_config_for(model.cfg, block_size=4)).eval() if speculative else None
    sw = Switches(speculative=speculative)
    engine = Engine(model, builder_for(model), sw, EngineConfig(max_new_tokens=8), drafter)
    window, noise = clip_windows(model, 1, seed=0)[0], torch.randn(1, model.n_waypoints, 2)
    syncs, out = Counter(), {}
    stage_times(lambda: out.setdefault("step", engine.step(window, noise)), engine.device, syncs)
    step = out["step"]
    loops = len(step.spec.accepted) if speculative else step.decoded_tokens
    assert syncs["decode"] == loops + 1, (syncs, loops)
