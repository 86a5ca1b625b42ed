"""The tokenizer as Alpamayo builds it: the backbone's tokenizer plus Alpamayo's added tokens.

NVIDIA's release folders carry no tokenizer: ``ReasoningVLA._build_tokenizer`` (``models/base_model.py``,
NVlabs/alpamayo and alpamayo1.5) loads the backbone's tokenizer from ``vlm_name_or_path``, adds
``traj_vocab_size`` plain tokens ``<i0>``..., then (``add_special_tokens``, the released setting) every
``<|key|>`` of ``SPECIAL_TOKENS_KEYS`` as special tokens, skipping those the backbone already has
(``<|image_pad|>``). The ids that gives must be the checkpoint's (``traj_token_start_idx``, ``vocab_size``),
so they are checked here before any model is built.

The tiny stand-in's tokenizer is made the same way from a tiny backbone folder in the Hugging Face
layout (``write_tiny_backbone_tokenizer``): a word-level text vocabulary with Qwen's specials.
"""

from __future__ import annotations

import json
import tempfile
from collections.abc import Sequence
from pathlib import Path

from tokenizers import AddedToken, Regex, Tokenizer, models, pre_tokenizers

from .cameras import CAMERA_DISPLAY_NAMES
from .config import VLAConfig
from .tokens import (
    INSTRUCTION,
    QWEN_SPECIALS,
    SYSTEM_PROMPT,
    TokenIds,
    frame_label,
    special_token_names,
)

TOKENIZER_FILE = "tokenizer.json"
CHAT_TEMPLATE = Path(__file__).with_name("chatml_template.jinja")  # ours: ChatML as Qwen3-VL renders it


class TokenizerError(ValueError):
    """A tokenizer that cannot give the checkpoint's ids, or no tokenizer at all."""


def add_alpamayo_tokens(tok: Tokenizer, cfg: VLAConfig) -> Tokenizer:
    """Add ``<i*>`` and Alpamayo's specials to a backbone tokenizer in NVIDIA's order, then check
    every added id against the model config (``tokens.base_vocab_size`` = the checkpoint's
    ``traj_token_start_idx``, ``vlm.text.vocab_size`` = its ``vocab_size``)."""
    tcfg = cfg.tokens
    base = tok.get_vocab_size(with_added_tokens=True)
    if base != tcfg.base_vocab_size:
        raise TokenizerError(
            f"the backbone tokenizer has {base} entries, so <i0> would get id {base}; the checkpoint expects "
            f"<i0> at tokens.base_vocab_size={tcfg.base_vocab_size} (its traj_token_start_idx): "
            "wrong backbone tokenizer for this checkpoint"
        )
    # NVIDIA: tokenizer.add_tokens(discrete_tokens) -- plain (not special) added tokens
    bins = range(tcfg.traj_vocab_size)
    tok.add_tokens([AddedToken(f"<i{i}>", special=False, normalized=True) for i in bins])
    # NVIDIA: tokenizer.add_tokens(SPECIAL_TOKENS, special_tokens=True), which skips tokens already present
    vocab = tok.get_vocab(with_added_tokens=True)
    new = [s for s in special_token_names(cfg.model_type) if s not in vocab]
    tok.add_special_tokens([AddedToken(s, special=True, normalized=False) for s in new])
    check_alpamayo_ids(tok, cfg)
    return tok


def check_alpamayo_ids(tok: Tokenizer, cfg: VLAConfig) -> None:
    """Every Alpamayo id where the checkpoint has it; raises naming the token, its id and the expected id."""
    ids = TokenIds.from_config(cfg.tokens)
    want = {f"<i{i}>": ids.traj_token_start + i for i in range(cfg.tokens.traj_vocab_size)}
    want.update({name: ids[k] for k, name in zip(ids.specials, _names_by_key(cfg.model_type), strict=True)})
    for name, expected in want.items():
        got = tok.token_to_id(name)
        if got != expected:
            raise TokenizerError(
                f"tokenizer has {name} at id {got}, the checkpoint expects {expected} "
                f"(traj_token_start_idx={cfg.tokens.base_vocab_size}, vocab_size={cfg.vlm.text.vocab_size})"
            )
    size = tok.get_vocab_size(with_added_tokens=True)
    if size != cfg.vlm.text.vocab_size:
        raise TokenizerError(
            f"tokenizer has {size} entries, the checkpoint's vocab_size is {cfg.vlm.text.vocab_size}"
        )


def _names_by_key(model_type: str) -> list[str]:
    """Token strings of TokenIds.specials' keys, in the same order (``<|image_pad|>`` is Qwen's)."""
    return [s for s in special_token_names(model_type) if s != "<|image_pad|>"]


def _has_alpamayo_tokens(tok: Tokenizer) -> bool:
    return tok.token_to_id("<i0>") is not None


def load_alpamayo_tokenizer(
    backbone_dirs: str | Path | Sequence[str | Path], cfg: VLAConfig, *, option: str = "backbone"
) -> Tokenizer:
    """The tokenizer of a model config, from the first of ``backbone_dirs`` that holds ``tokenizer.json``.

    A backbone's tokenizer (Hugging Face layout) gets Alpamayo's tokens added; one that already has them
    (this project's exports write the built tokenizer) is checked as it is. With none in any folder, one
    error names every folder looked in and ``option``, the setting that points at a backbone folder.
    """
    one = isinstance(backbone_dirs, str | Path)
    dirs = [Path(backbone_dirs)] if one else [Path(d) for d in backbone_dirs]
    for d in dirs:
        path = d / TOKENIZER_FILE
        if path.is_file():
            try:
                tok = Tokenizer.from_file(str(path))
            except Exception as e:  # tokenizers raises a bare Exception on a bad file
                raise TokenizerError(f"{path}: not a Hugging Face tokenizer file ({e})") from e
            try:
                if _has_alpamayo_tokens(tok):
                    check_alpamayo_ids(tok, cfg)
                    return tok
                return add_alpamayo_tokens(tok, cfg)
            except TokenizerError as e:
                raise TokenizerError(f"{path}: {e}") from None
    looked = ", ".join(str(d) for d in dirs) or "(no folder given)"
    raise TokenizerError(
        f"no {TOKENIZER_FILE} in any of: {looked}. Alpamayo's release folders carry no tokenizer: set "
        f"{option}=<folder> to the backbone named by config.json's vlm_name_or_path (Hugging Face layout: "
        f"{TOKENIZER_FILE} + tokenizer_config.json), e.g. a local Qwen3-VL-8B-Instruct"
    )


# ---- the tiny stand-in's backbone -------------------------------------------------------------

# Words and punctuation kept as tokens, and every newline on its own, as Qwen's BPE keeps "\n" (so the
# ChatML template's "<|im_end|>\n" and "user\n" are real tokens); spaces between words are dropped.
_TINY_PRE_TOKENIZER = pre_tokenizers.Split(Regex(r"\w+|[^\w\s]+|\n"), behavior="removed", invert=True)


def word_tokenizer(words: Sequence[str], base_vocab_size: int) -> Tokenizer:
    """A word-level text tokenizer with Qwen's specials at the front and ``base_vocab_size`` entries.

    Unused ids up to ``base_vocab_size`` are reserved fillers, so adding words later keeps every later id
    (and the model's shapes) unchanged.
    """
    vocab: dict[str, int] = {}
    for w in (*QWEN_SPECIALS, "<|unk|>", *words):
        vocab.setdefault(w, len(vocab))
    if len(vocab) > base_vocab_size:
        raise TokenizerError(f"{len(vocab)} words do not fit tokens.base_vocab_size={base_vocab_size}")
    for i in range(len(vocab), base_vocab_size):
        vocab[f"<|reserved_{i}|>"] = i
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<|unk|>"))
    tok.pre_tokenizer = _TINY_PRE_TOKENIZER
    tok.add_special_tokens([AddedToken(s, special=True, normalized=False) for s in QWEN_SPECIALS])
    return tok


def prompt_words() -> list[str]:
    """Every word of Alpamayo's fixed prompt text (chat roles, system prompt, instruction, 1.5's camera
    names and frame labels), split as the tiny tokenizer splits."""
    texts = ["system\nuser\nassistant\n", SYSTEM_PROMPT, INSTRUCTION, *CAMERA_DISPLAY_NAMES.values()]
    texts += ["Camera", *(frame_label(k) for k in range(10))]
    words = [w for t in texts for w, _ in _TINY_PRE_TOKENIZER.pre_tokenize_str(t)]
    return list(dict.fromkeys(words))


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
        from ..data.world import COC_WORDS, NAV_WORDS  # the world's; model/ otherwise needs no data/

        words = [*COC_WORDS, *(w for w in NAV_WORDS if w not in COC_WORDS)]
    if base_vocab_size is None:
        from .presets import load_preset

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
