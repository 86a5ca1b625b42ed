"""The tiny stand-in's tokenizer: a tiny Qwen-like backbone folder holding the synthetic world's CoC
words, plus Alpamayo's tokens added as ``model.tokenizer`` adds them to a real backbone."""

from __future__ import annotations

import json
import tempfile
from collections.abc import Sequence
from pathlib import Path

from tokenizers import Tokenizer

from ...model.config import VLAConfig
from ...model.tokenizer import (
    CHAT_TEMPLATE,
    TOKENIZER_FILE,
    load_alpamayo_tokenizer,
    prompt_words,
    word_tokenizer,
)
from ...model.tokens import QWEN_SPECIALS
from .coc_grammar import COC_WORDS
from .navigation import NAV_WORDS


def write_tiny_backbone_tokenizer(
    out_dir: str | Path, words: Sequence[str] | None = None, base_vocab_size: int | None = None
) -> Path:
    """Write a tiny Qwen-like backbone tokenizer folder in the Hugging Face layout: ``tokenizer.json``,
    ``tokenizer_config.json`` and ``chat_template.json`` (the project's ChatML template, in Qwen3-VL's
    format); returns the folder.

    Its text vocabulary is the prompt's words plus ``words`` (default: the synthetic world's CoC words,
    then its navigation words: appended, so every earlier word keeps its id),
    padded to ``base_vocab_size`` entries (default: the tiny preset's ``tokens.base_vocab_size``).
    """
    if words is None:
        words = [*COC_WORDS, *(w for w in NAV_WORDS if w not in COC_WORDS)]
    if base_vocab_size is None:
        from ...model.presets import load_preset

        base_vocab_size = load_preset("tiny").tokens.base_vocab_size
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tok = word_tokenizer([*prompt_words(), *words], base_vocab_size)
    tok.save(str(out / TOKENIZER_FILE))
    template = CHAT_TEMPLATE.read_text()
    added = {
        str(tok.token_to_id(s)): {
            "content": s,
            "lstrip": False,
            "normalized": False,
            "rstrip": False,
            "single_word": False,
            "special": True,
        }
        for s in QWEN_SPECIALS
    }
    config = {
        "tokenizer_class": "PreTrainedTokenizerFast",
        "added_tokens_decoder": added,
        "bos_token": None,
        "eos_token": "<|im_end|>",
        "pad_token": "<|endoftext|>",
        "unk_token": "<|unk|>",
        "model_max_length": 262144,
        "chat_template": template,
    }
    (out / "tokenizer_config.json").write_text(json.dumps(config, indent=2))
    (out / "chat_template.json").write_text(json.dumps({"chat_template": template}, indent=2))
    return out


def build_tiny_tokenizer(cfg: VLAConfig, backbone_dir: str | Path | None = None) -> Tokenizer:
    """The tiny stand-in's tokenizer: a tiny backbone folder (in ``backbone_dir``, else a temporary one)
    holding the synthetic world's words, plus Alpamayo's tokens, exactly as a real backbone gets them."""
    size = cfg.tokens.base_vocab_size
    if backbone_dir is not None:
        return load_alpamayo_tokenizer(write_tiny_backbone_tokenizer(backbone_dir, None, size), cfg)
    with tempfile.TemporaryDirectory() as tmp:
        return load_alpamayo_tokenizer(write_tiny_backbone_tokenizer(tmp, None, size), cfg)
