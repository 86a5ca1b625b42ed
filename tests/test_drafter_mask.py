"""The drafter's MASK token: a row inside the target's vocabulary that no prompt or CoC holds."""

import dataclasses
import itertools
import json
import re

import pytest
import torch
from safetensors.torch import save_file

from flashdrive_train.data.world import coc_grammar
from flashdrive_train.data.world.tokenizer import build_tiny_tokenizer
from flashdrive_train.model.cameras import CAMERA_DISPLAY_NAMES
from flashdrive_train.model.drafter import (
    LEGACY_MASK_EMBEDDING_FILE,
    Drafter,
    dflash_config,
    drafter_config_for,
    load_drafter,
    mask_token_for,
    save_drafter,
)
from flashdrive_train.model.presets import load_preset, preset_names
from flashdrive_train.model.tokens import PromptBuilder, TokenIds


def test_mask_is_a_reserved_row_of_every_presets_table():
    """contract: for every preset the MASK id is one of Alpamayo's unused specials, inside the target's
    vocabulary (the export's vocab_size is the target's), and Alpamayo's real id is 155672, named
    <|image_pre_tkn|> by R1's tokenizer and <|_padding_0|> by 1.5's."""
    for name in preset_names():
        cfg = load_preset(name)
        dc = drafter_config_for(cfg)
        ids = TokenIds.from_config(cfg.tokens)
        assert dc.mask_token_id < cfg.vlm.text.vocab_size == dc.vocab_size, name
        assert dc.mask_token_id == ids["image_pre_tkn"] and dc.mask_token_id not in ids.traj_token_ids
        exported = dflash_config(dc)
        assert exported["vocab_size"] == cfg.vlm.text.vocab_size
        assert exported["dflash_config"]["mask_token_id"] == dc.mask_token_id
    assert mask_token_for(load_preset("alpamayo_r1")) == (155672, "<|image_pre_tkn|>")
    assert mask_token_for(load_preset("alpamayo1_5")) == (155672, "<|_padding_0|>")
    assert load_preset("tiny").vlm.text.vocab_size == 668 and mask_token_for(load_preset("tiny"))[0] == 643
    with pytest.raises(ValueError, match="drafter.mask_token='cot_end'.*image_pre_tkn"):
        drafter_config_for(load_preset("tiny"), "cot_end")  # a token the target reads and writes
    with pytest.raises(ValueError, match="mask_token_id=668 outside the target's vocabulary"):
        dataclasses.replace(drafter_config_for(load_preset("tiny")), mask_token_id=668)


def _every_coc() -> list[str]:
    """Every CoC sentence the synthetic world's grammar can render (each template, every slot value)."""
    out = []
    for template in coc_grammar.TEMPLATES.values():
        names = sorted(set(re.findall(r"\{(\w+)\}", template)))
        for values in itertools.product(*(coc_grammar.SLOTS[n] for n in names)):
            out.append(template.format(**dict(zip(names, values, strict=True))))
    return out


@pytest.mark.parametrize("model_type", ["alpamayo_r1", "alpamayo1_5"])
def test_no_prompt_or_coc_the_project_builds_holds_the_mask(model_type):
    """contract: the target's tokenizer names the MASK id by the token the export records (SGLang checks
    them against each other) and produces it for no text the project feeds it: every CoC the world
    renders, every prompt (labelled or not, with navigation text, the extreme history bins)."""
    cfg = dataclasses.replace(load_preset("tiny"), model_type=model_type)
    dc = drafter_config_for(cfg)
    tok = build_tiny_tokenizer(cfg)
    assert tok.token_to_id(dc.mask_token) == dc.mask_token_id
    builder = PromptBuilder(tok, cfg)
    ids = TokenIds.from_config(cfg.tokens)
    history = [ids.hist_token_start, ids.hist_token_start + ids.num_history_bins - 1] * 24
    n_views, n_frames = len(cfg.window.cameras), cfg.window.num_frames
    cocs = _every_coc()
    assert len(cocs) > len(coc_grammar.TEMPLATES)
    for coc in cocs:
        coc_ids = builder.encode_text(coc)
        assert dc.mask_token_id not in coc_ids, coc
        for nav in ("", "turn left in 40 m then keep straight"):
            layout = builder.build(4, history, coc_ids, n_views, n_frames, nav_text=nav)
            assert dc.mask_token_id not in layout.input_ids, (coc, nav)
    prompt = builder.build(4, history, None, n_views, n_frames)  # as served: open at <|cot_start|>
    assert dc.mask_token_id not in prompt.input_ids
    text = " ".join([*CAMERA_DISPLAY_NAMES.values(), *coc_grammar.COC_WORDS])
    assert dc.mask_token_id not in builder.encode_text(text)


def test_an_export_with_its_own_mask_row_is_named(tmp_path):
    """contract: an export of the earlier format (a MASK row past the target's table, id = vocab size,
    in mask_embedding.safetensors) is refused by name, not loaded with a MASK no runtime can embed."""
    d = Drafter(drafter_config_for(load_preset("tiny"), block_size=4))
    save_drafter(d, tmp_path)
    save_file({"mask_embedding": torch.zeros(d.cfg.hidden_size)}, str(tmp_path / LEGACY_MASK_EMBEDDING_FILE))
    with pytest.raises(ValueError, match=f"holds {LEGACY_MASK_EMBEDDING_FILE}.*train the drafter again"):
        load_drafter(tmp_path)
    (tmp_path / LEGACY_MASK_EMBEDDING_FILE).unlink()
    config = json.loads((tmp_path / "config.json").read_text())
    config["dflash_config"]["mask_token_id"] = config["vocab_size"]
    (tmp_path / "config.json").write_text(json.dumps(config))
    with pytest.raises(ValueError, match="mask_token_id=668 is not inside vocab_size=668"):
        load_drafter(tmp_path)
