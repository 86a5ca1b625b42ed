"""The streaming contract (docs/design.md): what is exact is tested as exact."""

import dataclasses

import pytest
import torch
from helpers.models import FRAMES, VIEWS, builder_for, clip_windows, make_model

from flashdrive_train.data.windows import Window
from flashdrive_train.inference.decode import decode_coc
from flashdrive_train.inference.streaming import StreamingLayout, StreamingState, streaming_mask
from flashdrive_train.model.kv_cache import KVCache
from flashdrive_train.model.rope import apply_rope


def run_stream(model, builder, windows_per_clip: list[list[Window]]):
    """Stream B clips in lockstep; yields (step, streaming logits, full-recompute logits)."""
    state = StreamingState(model)
    for k in range(len(windows_per_clip[0])):
        ws = [clip[k] for clip in windows_per_clip]
        full = builder(ws, with_coc=False)
        logits = state.step(state.batch(builder, ws)).logits
        with torch.no_grad():
            ref = model.vlm(full.input_ids, full.pixel_values, full.image_grid_thw, logits_to_keep=1).logits[
                :, -1
            ]
        yield k, logits, ref, state


def test_layout_slots():
    model = make_model()
    b = builder_for(model)
    prompt = b.generation_layout()
    lay = StreamingLayout.from_ids(prompt.input_ids, model.cfg)
    # the frames read back from the ids are the prompt builder's image spans plus their delimiters
    assert [[(s + 1, e - 1) for s, e in view] for view in lay.frames] == prompt.image_spans
    assert lay.tail == (prompt.image_spans[-1][-1][1] + 1, prompt.cot_start + 1)
    ids = torch.tensor(prompt.input_ids)
    vs, ve = model.cfg.vlm.vision_start_token_id, model.cfg.vlm.vision_end_token_id
    for view in lay.frames:
        for s, e in view:
            assert ids[s] == vs and ids[e - 1] == ve
    assert lay.length == len(prompt.input_ids) and ids[lay.length - 1] == model.token_ids["cot_start"]
    src, dst = lay.shift()
    size = lay.frames[0][0][1] - lay.frames[0][0][0]
    assert torch.equal(src - dst, torch.full_like(src, size))  # each frame moves exactly one frame-slot left
    assert len(lay.step_slots()) == VIEWS * size + (lay.tail[1] - lay.tail[0])


def test_mask_matches_an_independent_reference():
    """Built here region by region from the streaming mask's rule, not from slot order."""
    model = make_model()
    lay = StreamingLayout.from_ids(builder_for(model).generation_layout().input_ids, model.cfg)
    slots = lay.step_slots()
    P = lay.length
    system_end = lay.frames[0][0][0]
    ref = torch.zeros(len(slots), P, dtype=torch.bool)
    q = 0
    for i, view in enumerate(lay.frames):
        new_s, new_e = view[-1]
        for t in range(new_s, new_e):
            ref[q, :system_end] = True  # system prompt
            for j in range(i):  # earlier views in full
                ref[q, lay.frames[j][0][0] : lay.frames[j][-1][1]] = True
            ref[q, view[0][0] : view[-2][1]] = True  # own older frames
            ref[q, new_s : t + 1] = True  # itself, causally
            q += 1
    for t in range(*lay.tail):
        ref[q, : lay.tail[0]] = True  # every view
        ref[q, lay.tail[0] : t + 1] = True  # itself, causally
        q += 1
    assert torch.equal(streaming_mask(lay, slots)[0, 0], ref)


def test_first_step_equals_full_prefill():
    model = make_model(layers=2)
    b = builder_for(model)
    clips = [clip_windows(model, 1, seed=s) for s in (0, 1)]
    k, logits, ref, _ = next(run_stream(model, b, clips))
    assert torch.equal(logits, ref)


def test_one_layer_streaming_equals_full_recompute():
    """Layer-0 KV do not depend on context, so with one layer streaming is exact at every step."""
    model = make_model(layers=1)
    b = builder_for(model)
    clips = [clip_windows(model, 6, seed=s) for s in (0, 1)]
    steps = 0
    for _, logits, ref, _ in run_stream(model, b, clips):
        torch.testing.assert_close(logits, ref, rtol=0, atol=2e-5)
        steps += 1
    assert steps == 6


def test_deeper_backbone_streaming_is_approximate():
    """With two layers the shifted frames' layer-1 KV are stale: streaming must differ from recompute
    (else the test above would prove nothing about the shift)."""
    model = make_model(layers=2)
    b = builder_for(model)
    clips = [clip_windows(model, 3, seed=0)]
    diffs = [float((logits - ref).abs().max()) for k, logits, ref, _ in run_stream(model, b, clips)]
    assert diffs[0] == 0.0 and diffs[2] > 1e-3


def test_rerotated_pre_rope_keys_equal_keys_at_new_positions():
    """After a shift, the moved pre-RoPE keys rotated at their new slots equal the keys a fresh
    prefill of the new window computes there (layer 0, where keys are context-free)."""
    model = make_model(layers=2)
    b = builder_for(model)
    clip = clip_windows(model, 2)
    stream = run_stream(model, b, [clip])
    next(stream)
    _, _, _, state = next(stream)
    cache = state.cache
    full = b([clip[1]], with_coc=False)
    fresh = KVCache(model.cfg.vlm.text.num_hidden_layers, full.input_ids.shape[1])  # keys stored rotated
    with torch.no_grad():
        model.vlm(full.input_ids, full.pixel_values, full.image_grid_thw, cache=fresh)
    lay = state.layout
    _, dst = lay.shift()
    cos, sin = model.vlm.model.language_model.rotary_emb(cache.positions)
    rotated = apply_rope(cache.keys[0], cos, sin)
    torch.testing.assert_close(rotated[:, :, dst], fresh.keys[0][:, :, dst], rtol=0, atol=1e-5)
    assert torch.equal(cache.positions, fresh.positions)  # positions belong to slots
    # and the raw moved keys are not simply the old rotated ones: rotation happens at read time
    assert not torch.allclose(cache.keys[0][:, :, dst], fresh.keys[0][:, :, dst], atol=1e-3)


def test_decode_after_streaming_sees_only_the_prompt_and_its_own_tokens():
    """The CoC decoded after step 2 does not depend on how much step 1 generated (stale CoC slots are
    dropped and every decode step is masked), and <|traj_future_start|> ends the cache."""
    model = make_model(layers=2)
    b = builder_for(model)
    clip = clip_windows(model, 2)
    outs = []
    for first_tokens in (3, 9):
        state = StreamingState(model)
        d1 = state.decode(state.step(state.batch(b, [clip[0]])), max_new_tokens=first_tokens)
        lay = state.layout
        assert (
            d1.cache.length > lay.length and state.cache.length == lay.length
        )  # decoding reads a rotated copy
        step = state.step(state.batch(b, [clip[1]]))
        assert state.cache.length == lay.length
        d2 = state.decode(step, max_new_tokens=8)
        outs.append((d2.coc, step.logits))
        assert int(d2.traj_future_start[0]) == d2.cache.length - 1
    assert outs[0][0] == outs[1][0] and torch.equal(outs[0][1], outs[1][1])


def test_streaming_decode_matches_full_decode_on_the_first_step():
    model = make_model(layers=2)
    b = builder_for(model)
    ws = [clip_windows(model, 1, seed=s)[0] for s in (0, 1)]
    full = b(ws, with_coc=False)
    ref = decode_coc(model, full, max_new_tokens=6)
    state = StreamingState(model)
    dec = state.decode(state.step(full), max_new_tokens=6)
    assert dec.coc == ref.coc
    assert torch.equal(dec.traj_future_start, ref.traj_future_start)


def test_layout_mismatch_is_an_error():
    model = make_model(layers=1)
    b = builder_for(model)
    state = StreamingState(model)
    state.step(state.batch(b, clip_windows(model, 1)))
    new = state.batch(b, clip_windows(model, 1))
    longer = torch.cat([new.input_ids[:, :1], new.input_ids], 1)  # a prompt of one more token
    other = dataclasses.replace(new, input_ids=longer)
    with pytest.raises(ValueError, match="layout"):
        state.step(other)


def test_a_batch_of_the_wrong_kind_is_an_error():
    """The first step needs every frame, a later one each view's newest frame only: ``batch`` builds the
    right one, and a mix-up fails clearly instead of deep in the decoder."""
    model = make_model(layers=1)
    b = builder_for(model)
    ws = clip_windows(model, 2)
    state = StreamingState(model)
    with pytest.raises(ValueError, match=r"holds 4 images, expected 16 \(every frame"):
        state.step(b([ws[0]], with_coc=False, newest_frames_only=True))
    assert state.steps == 0 and state.batch(b, [ws[0]]).image_grid_thw.shape[0] == VIEWS * FRAMES
    state.step(state.batch(b, [ws[0]]))
    assert state.batch(b, [ws[1]]).image_grid_thw.shape[0] == VIEWS
    with pytest.raises(ValueError, match=r"holds 16 images, expected 4 \(the newest frame"):
        state.step(b([ws[1]], with_coc=False))
    state.reset()
    assert state.layout is None and state.batch(b, [ws[1]]).image_grid_thw.shape[0] == VIEWS * FRAMES


# ---- Alpamayo 1.5's labelled layout: labels keep their slots and their cached KV ----------------

LABELLED = "alpamayo1_5"


def test_labelled_layout_moves_frames_and_keeps_labels():
    model = make_model(model_type=LABELLED)
    prompt = builder_for(model).generation_layout()
    lay = StreamingLayout.from_ids(prompt.input_ids, model.cfg)
    labels = {t for view in prompt.label_spans for s, e in view for t in range(s, e)}
    assert all(e > s for view in prompt.label_spans for s, e in view)  # every frame is labelled
    src, dst = lay.shift()
    assert not labels & set(src.tolist()) and not labels & set(dst.tolist())
    for v, view in enumerate(lay.frames):
        for f, (s, _) in enumerate(view):
            assert prompt.label_spans[v][f][1] == s  # the label ends where the frame's <|vision_start|> is
    stride = lay.frames[0][1][0] - lay.frames[0][0][0]  # a frame plus the next frame's label
    assert stride > lay.frames[0][0][1] - lay.frames[0][0][0]
    assert torch.equal(src - dst, torch.full_like(src, stride))
    assert not labels & set(lay.step_slots().tolist())  # a step recomputes frames and the tail only


def test_labelled_first_step_equals_full_prefill():
    model = make_model(layers=2, model_type=LABELLED)
    clips = [clip_windows(model, 1, seed=s) for s in (0, 1)]
    k, logits, ref, _ = next(run_stream(model, builder_for(model), clips))
    assert torch.equal(logits, ref)


@pytest.mark.parametrize(
    "labels",
    [
        {},
        {"include_camera_ids": True, "include_frame_nums": False},
        {"include_frame_nums": True, "include_camera_ids": False},
    ],
    ids=["both", "camera_ids_only", "frame_nums_only"],
)
def test_labelled_one_layer_streaming_equals_full_recompute(labels):
    """Labels keep their cached KV across steps; in layer 0 that KV is the label's own (same text, same
    slot, same position), so with one layer streaming stays exact with labels present, whichever of
    the two the checkpoint's flags ask for."""
    model = make_model(layers=1, model_type=LABELLED, **labels)
    spans = builder_for(model).generation_layout().label_spans
    assert all((e > s) == (f == 0 or model.cfg.frame_labels) for v in spans for f, (s, e) in enumerate(v))
    clips = [clip_windows(model, 5, seed=s) for s in (0, 1)]
    steps = 0
    for _, logits, ref, _ in run_stream(model, builder_for(model), clips):
        torch.testing.assert_close(logits, ref, rtol=0, atol=2e-5)
        steps += 1
    assert steps == 5


@pytest.mark.parametrize("layers", [1, 2])
def test_the_streaming_report_measures_how_far_streaming_moves_the_plan(layers):
    """evaluate_streaming's plan shift (the same noise planned from the streamed and the recomputed
    cache): zero where streaming is exact (one layer), and the CoC the same in every window; with two
    layers the stale KV move the plan."""
    from flashdrive_train.jobs.streaming_ft import evaluate_streaming
    from flashdrive_train.schema import default_section
    from flashdrive_train.schema.sections import StreamingEvalSchema

    model = make_model(layers=layers)
    b = builder_for(model)
    clips = [
        [dataclasses.replace(w, clip_id=f"c{s}") for w in clip_windows(model, 4, seed=s)] for s in (0, 1)
    ]
    settings = {"num_samples": 2, "num_steps": 2, "max_new_tokens": 3, "every": 1, "warmup": 1}
    cfg = default_section("streaming_ft", "eval", StreamingEvalSchema, **settings)
    s = evaluate_streaming(model, model, b, clips, cfg, seed=0)["summary"]
    assert s["sampler_spread_ade_1"] > 0.0  # two noise draws: two plans
    if layers == 1:
        assert s["streaming_shift_ade_1"] == pytest.approx(0.0, abs=1e-4)
        assert s["streaming_same_coc"] == 1.0
        assert s["streaming_gap_minade_1"] == pytest.approx(0.0, abs=1e-4)
    else:
        assert s["streaming_shift_ade_1"] > 1e-2


def test_a_static_state_streams_the_same_into_buffers_it_keeps_from_clip_to_clip():
    """The engine's state (``static=True``: allocated before the first forward, reused by the next
    clip of the same layout) gives the logits of the lazily allocated one, and every clip's writes
    land in the same buffers (CUDA graphs replay over fixed addresses)."""
    model = make_model(layers=2)
    builder = builder_for(model)
    clips = [clip_windows(model, 2, seed=s) for s in (0, 1)]
    logits, addresses = {}, []
    for static in (False, True):
        state, logits[static] = StreamingState(model, static=static), []
        for clip in clips:
            state.reset()
            for w in clip:
                logits[static].append(state.step(state.batch(builder, [w])).logits)
            if static:
                # the views themselves, kept alive: a freed buffer's address could be handed out again
                addresses.append((*state.cache.keys, *state.cache.values))
    for a, b in zip(logits[False], logits[True], strict=True):
        torch.testing.assert_close(b, a, atol=1e-6, rtol=1e-6)
    assert [t.data_ptr() for t in addresses[0]] == [t.data_ptr() for t in addresses[1]]


def test_a_route_text_of_another_length_starts_the_stream_again():
    """The navigation text sits in the tail: one of another length changes the prompt's layout, so
    ``batch`` resets the state and gives a full batch (exact), and one of the same length streams."""
    model = make_model(layers=1, model_type="alpamayo1_5")
    b = builder_for(model)
    ws = clip_windows(model, 3)
    navs = ("Turn left", "Turn right", "Continue straight ahead")
    ws = [dataclasses.replace(w, nav_text=n) for w, n in zip(ws, navs, strict=True)]
    state = StreamingState(model)
    state.step(state.batch(b, [ws[0]]))
    same = state.batch(b, [ws[1]])
    assert state.steps == 1 and same.image_grid_thw.shape[0] == VIEWS  # "left"/"right": one token each
    state.step(same)
    longer = state.batch(b, [ws[2]])
    assert state.steps == 0 and state.layout is None and longer.image_grid_thw.shape[0] == VIEWS * FRAMES
    state.step(longer)
    assert state.layout.length == longer.input_ids.shape[1]
