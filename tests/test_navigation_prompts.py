"""Navigation text from the data into the prompt: only Alpamayo 1.5's prompts carry it (its route
span); R1 prompts and the tiny tokenizer's earlier words stay token for token what they were."""

import dataclasses

import pytest
from helpers.models import builder_for, clip_windows, make_model

from flashdrive_train.data.batch import BatchBuilder
from flashdrive_train.data.world import COC_WORDS, NAV_WORDS, SyntheticWorldConfig, simulate
from flashdrive_train.data.world.tokenizer import build_tiny_tokenizer
from flashdrive_train.model.tokenizer import prompt_words, word_tokenizer
from flashdrive_train.model.tokens import remove_nav_text


@pytest.mark.parametrize("model_type", ["alpamayo_r1", "alpamayo1_5"])
def test_the_route_span_is_in_1_5_prompts_only(model_type):
    """contract: an R1 prompt of a window with navigation equals the one without, token for token; a
    1.5 prompt holds the text in its route span, and without the span it is the plain prompt."""
    model = make_model(1, model_type=model_type)
    b = builder_for(model)
    w = clip_windows(model, 1)[0]
    for with_coc in (False, True):
        nav = (
            b([dataclasses.replace(w, nav_text="Turn left in 40m")], with_coc=with_coc).input_ids[0].tolist()
        )
        plain = b([w], with_coc=with_coc).input_ids[0].tolist()
        if model_type == "alpamayo_r1":
            assert nav == plain
        else:
            assert nav != plain and remove_nav_text(nav, model.token_ids) == plain


def test_the_tiny_tokenizer_knows_the_worlds_navigation_words_and_keeps_every_earlier_id():
    """The navigation words come after the CoC words, so every word the tokenizer had keeps its id (R1
    prompts and CoC targets unchanged); every instruction the world writes encodes without <|unk|>."""
    model = make_model(1, model_type="alpamayo1_5")
    tok = build_tiny_tokenizer(model.cfg)
    before = word_tokenizer([*prompt_words(), *COC_WORDS], model.cfg.tokens.base_vocab_size)
    for word, i in before.get_vocab().items():
        if not word.startswith("<|reserved_"):  # fillers: ids the new words take
            assert tok.token_to_id(word) == i, word
    b = BatchBuilder(model, tok)
    unk = tok.token_to_id("<|unk|>")
    texts = set(simulate(0, SyntheticWorldConfig(duration_s=8.0)).nav) | {"Continue straight"}
    for text in texts:
        ids = b.prompts.encode_text(text)
        assert unk not in ids and len(ids) == len(text.split()), text
    assert set(NAV_WORDS) - set(COC_WORDS) <= set(tok.get_vocab())
