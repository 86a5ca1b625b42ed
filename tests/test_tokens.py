import pytest

from flashdrive_train.model.presets import load_preset, preset_names
from flashdrive_train.model.tokens import (
    QWEN_SPECIALS,
    PromptBuilder,
    TokenIds,
    add_alpamayo_tokens,
    prompt_words,
    word_tokenizer,
)


def test_real_ids_match_alpamayo():
    # Figures from the reference note (alpamayo_arch.md §1), derived there from Alpamayo's build.
    ids = TokenIds.from_config(load_preset("alpamayo_r1").tokens)
    assert ids.traj_token_start == 151669
    assert ids.hist_token_start == 154669
    expected = {
        "traj_history_start": 155674, "traj_history_end": 155676, "cot_start": 155677, "cot_end": 155678,
        "traj_future_start": 155681, "traj_future_end": 155683, "traj_history": 155684,
        "traj_future": 155685, "route_start": 155690, "question_start": 155693, "answer_start": 155695,
    }  # fmt: skip
    assert {k: ids[k] for k in expected} == expected
    assert ids.vocab_size == 155697
    assert len(ids.specials) == 28


@pytest.mark.parametrize("name", preset_names())
def test_every_preset_vocab_matches_scheme(name):
    cfg = load_preset(name)
    assert TokenIds.from_config(cfg.tokens).vocab_size == cfg.vlm.text.vocab_size


def _tiny_builder():
    cfg = load_preset("tiny")
    tok = add_alpamayo_tokens(word_tokenizer(prompt_words() + ["slow", "down"], cfg.tokens.base_vocab_size), cfg.tokens)
    return cfg, tok, PromptBuilder(tok, cfg)


def test_tiny_tokenizer_realises_scheme():
    cfg, tok, _ = _tiny_builder()
    ids = TokenIds.from_config(cfg.tokens)
    assert tok.get_vocab_size() == cfg.vlm.text.vocab_size
    assert tok.token_to_id("<i0>") == ids.traj_token_start
    assert tok.token_to_id(f"<i{cfg.tokens.num_future_bins}>") == ids.hist_token_start
    assert [tok.token_to_id(s) for s in QWEN_SPECIALS[3:6]] == [
        cfg.vlm.vision_start_token_id, cfg.vlm.vision_end_token_id, cfg.vlm.image_token_id,
    ]  # fmt: skip
    # specials survive encode as single ids
    assert tok.encode("<|cot_start|> slow down <|cot_end|>", add_special_tokens=False).ids == [
        ids["cot_start"], tok.token_to_id("slow"), tok.token_to_id("down"), ids["cot_end"],
    ]  # fmt: skip


def test_scheme_checks_base_vocab():
    cfg = load_preset("tiny")
    with pytest.raises(ValueError, match="base_vocab_size=256"):
        add_alpamayo_tokens(word_tokenizer(["a"], 200), cfg.tokens)


def test_prompt_layout_view_major():
    cfg, tok, builder = _tiny_builder()
    ids = TokenIds.from_config(cfg.tokens)
    hist = [ids.hist_token_start + i for i in range(48)]
    coc = builder.encode_text("slow down")
    lay = builder.build(tokens_per_image=16, history_ids=hist, coc_ids=coc)
    x = lay.input_ids
    # 4 views x 4 frames, each vision_start + 16 pads + vision_end, in view-major order, contiguous
    assert len(lay.image_spans) == 4 and all(len(v) == 4 for v in lay.image_spans)
    flat = [s for view in lay.image_spans for s in view]
    for (s, e), (s2, _) in zip(flat, flat[1:]):
        assert e - s == 16 and s2 == e + 2  # next image starts after vision_end + vision_start
    for s, e in flat:
        assert x[s - 1] == cfg.vlm.vision_start_token_id and x[e] == cfg.vlm.vision_end_token_id
        assert set(x[s:e]) == {cfg.vlm.image_token_id}
    assert x.count(cfg.vlm.image_token_id) == 16 * 16
    # history follows the last image's vision_end inside its start/end markers
    hs, he = lay.history_span
    assert x[hs - 1] == ids["traj_history_start"] and x[he] == ids["traj_history_end"]
    assert hs - 1 == flat[-1][1] + 1 and x[hs:he] == hist
    # the assistant turn: cot_start, CoC, cot_end, traj_future_start last
    cs, ce = lay.cot_span
    assert x[lay.cot_start] == ids["cot_start"] and cs == lay.cot_start + 1 and x[cs:ce] == coc
    assert x[ce] == ids["cot_end"] and lay.traj_future_start == ce + 1 == len(x) - 1
    assert x[-1] == ids["traj_future_start"]
    # the system turn opens the prompt
    assert x[0] == cfg.tokens.im_start_token_id and x[1] == tok.token_to_id("system")


def test_prompt_for_generation_stops_at_cot_start():
    cfg, _, builder = _tiny_builder()
    hist = [TokenIds.from_config(cfg.tokens).hist_token_start] * 48
    lay = builder.build(tokens_per_image=16, history_ids=hist)
    assert lay.cot_span is None and lay.traj_future_start == -1 and lay.cot_start == len(lay.input_ids) - 1
    with pytest.raises(ValueError, match="expected 48"):
        builder.build(tokens_per_image=16, history_ids=hist[:47])
