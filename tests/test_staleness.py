"""scripts/staleness.py measures what the streaming contract says (docs/design.md): the full prefill
and layer 0 are exact, deeper layers of the older frame slots (and of 1.5's label slots) are stale;
its context-swap probe scores only windows that show their own frames."""

import importlib.util
from pathlib import Path

import numpy as np
import torch
from helpers.models import builder_for, clip_windows, make_model

from flashdrive_train.inference.streaming import StreamingState

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "staleness.py"


def _script():
    spec = importlib.util.spec_from_file_location("staleness", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_staleness_is_exact_at_the_prefill_and_in_layer_0_and_stale_deeper():
    staleness = _script().staleness
    model = make_model(layers=2)
    clips = [clip_windows(model, 3, seed=s) for s in (0, 1)]
    got = staleness(model, builder_for(model), clips)  # [steps, layers, (K, V)]
    assert got.shape == (3, 2, 2)
    assert np.abs(got[0]).max() < 1e-5  # step 0 is the full prefill itself
    assert np.abs(got[:, 0]).max() < 1e-5  # layer 0's K/V see only their own token
    assert got[1:, 1].min() > 1e-3  # layer 1's saw the frames that streaming dropped


def test_label_slots_are_the_text_between_frames_and_stay_those_of_the_full_prefill():
    script = _script()
    model = make_model(layers=2, model_type="alpamayo1_5")
    clips = [clip_windows(model, 3, seed=s) for s in (0, 1)]
    got = script.staleness(model, builder_for(model), clips, script.label_slots)
    assert got.shape == (3, 2, 2)
    assert np.abs(got[:, 0]).max() < 1e-5  # layer 0: a label's own token, at its own slot
    assert got[1:, 1].min() > 1e-3  # layer 1: computed over the clip's first window, never again
    state, builder = StreamingState(model), builder_for(model)
    state.step(state.batch(builder, [c[0] for c in clips]))  # the full prefill
    slots = script.label_slots(state)
    assert slots.numel() > 0
    prefill = [
        (k[:, :, slots].clone(), v[:, :, slots].clone())
        for k, v in zip(state.cache.keys, state.cache.values, strict=True)
    ]
    for step in (1, 2):
        state.step(state.batch(builder, [c[step] for c in clips]))
        for (k, v), (k0, v0) in zip(
            zip(state.cache.keys, state.cache.values, strict=True), prefill, strict=True
        ):
            assert torch.equal(k[:, :, slots], k0) and torch.equal(v[:, :, slots], v0)
    unlabelled = make_model(layers=2)
    state = StreamingState(unlabelled)
    builder = builder_for(unlabelled)
    state.step(state.batch(builder, [clip_windows(unlabelled, 1)[0]]))
    assert script.label_slots(state).numel() == 0  # R1's prompt: frames back to back


def test_context_swap_is_exact_for_one_layer_once_the_window_shows_its_own_frames():
    """With one layer a cached frame's KV see only its own token, so the other clip's context can
    change nothing from window F-1 on (an off-by-one in the probe would show here); two layers do
    read it."""
    swap = _script().context_swap
    for layers, exact in ((1, True), (2, False)):
        model = make_model(layers=layers)
        own = [clip_windows(model, 5, seed=s) for s in (0, 1)]
        others = [clip_windows(model, 4, seed=s) for s in (2, 3)]
        rows = swap(model, builder_for(model), own, others, primer=3, max_new_tokens=4)
        assert [r["step"] for r in rows] == [3, 4]  # windows F-1 = 3 and 4
        if exact:
            assert max(abs(r["shift"]) + abs(r["diff"]) for r in rows) < 1e-4
        else:
            assert rows[0]["shift"] > 1e-3
