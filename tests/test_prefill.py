"""The one prefill: a right-padded batch gives each row the logits and the cache of its own prompt
prefilled alone, and a streaming step through ``prefill`` equals the state's own step rotated into a
decode cache."""

import dataclasses

import torch
from helpers.models import builder_for, clip_windows, make_model

from flashdrive_train.inference.decode import cache_room, new_cache
from flashdrive_train.inference.prefill import prefill, prefill_prompt
from flashdrive_train.inference.streaming import StreamingState


def test_a_padded_batch_gives_each_row_its_own_prompts_logits_and_cache():
    model = make_model(2, model_type="alpamayo1_5")
    b = builder_for(model)
    short, long = (
        dataclasses.replace(clip_windows(model, 1, seed=s)[0], nav_text=t)
        for s, t in ((0, "Turn left"), (1, "Bear right in 20m then keep left"))
    )
    batch = b([short, long], with_coc=False)
    lengths = batch.attention_mask.sum(1).tolist()
    assert lengths[0] < lengths[1]  # row 0 is right-padded
    room = cache_room(model, 4)
    both = prefill_prompt(model, batch, new_cache(model, batch.input_ids.shape[1], room), padded=True)
    for row, w in enumerate((short, long)):
        alone = b([w], with_coc=False)
        ref = prefill_prompt(model, alone, new_cache(model, alone.input_ids.shape[1], room))
        torch.testing.assert_close(both.logits[row], ref.logits[0], rtol=0, atol=1e-5)
        n = lengths[row]
        torch.testing.assert_close(
            both.cache.keys[1][row, :, :n], ref.cache.keys[1][0, :, :n], rtol=0, atol=1e-5
        )


def test_a_streaming_prefill_is_the_states_step_rotated_into_the_decode_cache():
    model = make_model(2)
    b = builder_for(model)
    ws = clip_windows(model, 2)
    states = StreamingState(model), StreamingState(model)
    for state in states:
        state.step(state.batch(b, [ws[0]]))
    batch = states[0].batch(b, [ws[1]])
    room = cache_room(model, 4)
    got = prefill(
        model, batch, new_cache(model, batch.input_ids.shape[1], room), stream=states[0], hidden=True
    )
    ref = states[1].step(states[1].batch(b, [ws[1]]), output_hidden_states=True)
    assert torch.equal(got.logits, ref.logits) and torch.equal(got.slots, ref.slots)
    rotated = states[1].read_cache(room)
    assert not got.cache.pre_rope and got.cache.length == rotated.length == batch.input_ids.shape[1]
    for k_got, k_ref in zip(got.cache.keys, rotated.keys, strict=True):
        assert torch.equal(k_got, k_ref)
    assert got.tapped([0, 1]).shape[1] == len(ref.slots)  # the recomputed slots only
