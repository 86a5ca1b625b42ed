"""Alpamayo's token id scheme, the tokenizer that realises it, and the prompt builder.

Ids (Alpamayo ``base_model.py``; checked against the real 8B figures in ``tests/test_tokens.py``):
the text tokenizer's vocabulary, then ``traj_vocab_size`` ``<i*>`` tokens (future bins first, then
history bins), then Alpamayo's ``<|key|>`` specials in the order below, skipping ``<|image_pad|>``,
which Qwen already has.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

from tokenizers import AddedToken, Tokenizer, models, pre_tokenizers

from .config import TokenConfig, VLAConfig

SPECIAL_KEYS: tuple[str, ...] = (
    "prompt_start", "prompt_end",
    "image_start", "image_pre_tkn", "image_end",
    "traj_history_start", "traj_history_pre_tkn", "traj_history_end",
    "cot_start", "cot_end",
    "meta_action_start", "meta_action_end",
    "traj_future_start", "traj_future_pre_tkn", "traj_future_end",
    "traj_history", "traj_future",
    "image_pad",
    "vectorized_wm_0", "vectorized_wm_1", "vectorized_wm_2", "vectorized_wm_3",
    "route_start", "route_pad", "route_end",
    "question_start", "question_end",
    "answer_start", "answer_end",
)  # fmt: skip

# Qwen's own specials that the prompt uses; they live inside the base vocabulary.
QWEN_SPECIALS: tuple[str, ...] = (
    "<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>",
    "<|image_pad|>", "<|video_pad|>",
)  # fmt: skip

SYSTEM_PROMPT = "You are a driving assistant that generates safe and accurate actions."
INSTRUCTION = "output the chain-of-thought reasoning of the driving process, then output the future trajectory."


def special(key: str) -> str:
    return f"<|{key}|>"


@dataclass(frozen=True)
class TokenIds:
    """Every id the model and the jobs need, derived from a TokenConfig by Alpamayo's formulas."""

    traj_token_start: int
    num_future_bins: int
    hist_token_start: int
    num_history_bins: int
    specials: dict[str, int] = field(repr=False)
    vocab_size: int = 0

    @classmethod
    def from_config(cls, cfg: TokenConfig) -> "TokenIds":
        start = cfg.base_vocab_size
        after_traj = start + cfg.traj_vocab_size
        specials, k = {}, 0
        for key in SPECIAL_KEYS:
            if key == "image_pad":  # Qwen's own token; no new id
                continue
            specials[key] = after_traj + k
            k += 1
        return cls(
            traj_token_start=start,
            num_future_bins=cfg.num_future_bins,
            hist_token_start=start + cfg.num_future_bins,
            num_history_bins=cfg.num_history_bins,
            specials=specials,
            vocab_size=after_traj + k,
        )

    def __getitem__(self, key: str) -> int:
        return self.specials[key]

    @property
    def traj_token_ids(self) -> range:
        """All ``<i*>`` ids: masked out of CoC decoding (Alpamayo's ExpertLogitsProcessor)."""
        return range(self.traj_token_start, self.vocab_size - len(self.specials))


def add_alpamayo_tokens(tok: Tokenizer, cfg: TokenConfig) -> Tokenizer:
    """Add ``<i*>`` and Alpamayo's specials to a base tokenizer, as Alpamayo's build does.

    The base tokenizer must hold exactly ``cfg.base_vocab_size`` entries, so that the new ids land
    where the formulas say; the result is checked, not assumed.
    """
    base = tok.get_vocab_size(with_added_tokens=True)
    if base != cfg.base_vocab_size:
        raise ValueError(
            f"tokenizer has {base} entries but tokens.base_vocab_size={cfg.base_vocab_size}; "
            "the <i*> block must start right after the text vocabulary"
        )
    tok.add_tokens([AddedToken(f"<i{i}>", special=True) for i in range(cfg.traj_vocab_size)])
    new = [special(k) for k in SPECIAL_KEYS if k != "image_pad"]
    tok.add_special_tokens([AddedToken(s, special=True) for s in new])
    ids = TokenIds.from_config(cfg)
    for key, want in ids.specials.items():
        got = tok.token_to_id(special(key))
        if got != want:
            raise ValueError(f"tokenizer put {special(key)} at id {got}, the scheme expects {want}")
    return tok


def word_tokenizer(words: Sequence[str], base_vocab_size: int) -> Tokenizer:
    """A word-level text tokenizer for the tiny stand-in, with Qwen's specials at the front.

    Unused ids up to ``base_vocab_size`` are reserved fillers, so adding words later keeps every
    later id (and the model's shapes) unchanged.
    """
    vocab: dict[str, int] = {}
    for w in (*QWEN_SPECIALS, "<|unk|>", *words):
        vocab.setdefault(w, len(vocab))
    if len(vocab) > base_vocab_size:
        raise ValueError(f"{len(vocab)} words do not fit tokens.base_vocab_size={base_vocab_size}")
    for i in range(len(vocab), base_vocab_size):
        vocab[f"<|reserved_{i}|>"] = i
    tok = Tokenizer(models.WordLevel(vocab, unk_token="<|unk|>"))
    tok.pre_tokenizer = pre_tokenizers.Whitespace()
    tok.add_special_tokens([AddedToken(s, special=True) for s in QWEN_SPECIALS])
    return tok


def prompt_words() -> list[str]:
    """Words of the fixed prompt text, lower-cased and split as the Whitespace pre-tokenizer does."""
    pre = pre_tokenizers.Whitespace()
    words: list[str] = ["system", "user", "assistant"]
    for text in (SYSTEM_PROMPT, INSTRUCTION):
        words += [w for w, _ in pre.pre_tokenize_str(text)]
    return list(dict.fromkeys(words))


@dataclass
class PromptLayout:
    """A built prompt: ids plus where each part sits (streaming and the expert index by these spans).

    ``image_spans[v][f]`` is the (start, end) of view v, frame f's image-pad tokens (end exclusive),
    frames oldest first. ``traj_future_start`` is the index of ``<|traj_future_start|>``, or -1 when
    the prompt stops at ``<|cot_start|>`` for generation.
    """

    input_ids: list[int]
    image_spans: list[list[tuple[int, int]]]
    history_span: tuple[int, int]
    cot_start: int
    cot_span: tuple[int, int] | None
    traj_future_start: int


class PromptBuilder:
    """Alpamayo's chat layout: 4 cameras x 4 frames view-major, history tokens, instruction, CoC.

    ``<|im_start|>system`` prompt ``<|im_end|>``, ``<|im_start|>user`` then for each view its frames
    oldest first as ``<|vision_start|>`` + image pads + ``<|vision_end|>``, then
    ``<|traj_history_start|>`` + 48 history ids + ``<|traj_history_end|>`` and the instruction,
    ``<|im_end|>``, ``<|im_start|>assistant`` ``<|cot_start|>`` CoC ``<|cot_end|>``
    ``<|traj_future_start|>``.
    """

    def __init__(self, tokenizer: Tokenizer, cfg: VLAConfig):
        self.tok = tokenizer
        self.cfg = cfg
        self.ids = TokenIds.from_config(cfg.tokens)
        self.vision_start = cfg.vlm.vision_start_token_id
        self.vision_end = cfg.vlm.vision_end_token_id
        self.image_pad = cfg.vlm.image_token_id
        self.im_start = cfg.tokens.im_start_token_id
        self.im_end = cfg.tokens.im_end_token_id
        for name, want in (
            ("<|vision_start|>", self.vision_start),
            ("<|vision_end|>", self.vision_end),
            ("<|image_pad|>", self.image_pad),
            ("<|im_start|>", self.im_start),
            ("<|im_end|>", self.im_end),
        ):
            got = tokenizer.token_to_id(name)
            if got != want:
                raise ValueError(f"tokenizer has {name} at id {got}, the model config expects {want}")
        self._system = self._text(f"system\n{SYSTEM_PROMPT}")
        self._instruction = self._text(INSTRUCTION)
        self._assistant = self._text("assistant\n")

    def _text(self, text: str) -> list[int]:
        return self.tok.encode(text, add_special_tokens=False).ids

    def encode_text(self, text: str) -> list[int]:
        return self._text(text)

    def build(
        self,
        tokens_per_image: int,
        history_ids: Sequence[int],
        coc_ids: Sequence[int] | None = None,
        num_views: int | None = None,
        num_frames: int | None = None,
    ) -> PromptLayout:
        """Build one prompt. ``history_ids`` are token ids (already offset into the history bins).

        With ``coc_ids`` the prompt is complete through ``<|traj_future_start|>`` (teacher forcing);
        without, it ends at ``<|cot_start|>`` for the VLM to generate the reasoning.
        """
        num_views = len(self.cfg.window.cameras) if num_views is None else num_views
        num_frames = self.cfg.window.num_frames if num_frames is None else num_frames
        want_hist = 3 * self.cfg.window.num_history_steps
        if len(history_ids) != want_hist:
            raise ValueError(f"history_ids has {len(history_ids)} tokens, expected {want_hist}")
        ids: list[int] = [self.im_start, *self._system, self.im_end, self.im_start, *self._text("user\n")]
        spans: list[list[tuple[int, int]]] = []
        for _ in range(num_views):
            view = []
            for _ in range(num_frames):
                ids.append(self.vision_start)
                view.append((len(ids), len(ids) + tokens_per_image))
                ids += [self.image_pad] * tokens_per_image
                ids.append(self.vision_end)
            spans.append(view)
        ids.append(self.ids["traj_history_start"])
        history_span = (len(ids), len(ids) + len(history_ids))
        ids += list(history_ids)
        ids.append(self.ids["traj_history_end"])
        ids += [*self._instruction, self.im_end, self.im_start, *self._assistant]
        cot_start = len(ids)
        ids.append(self.ids["cot_start"])
        cot_span, tfs = None, -1
        if coc_ids is not None:
            cot_span = (len(ids), len(ids) + len(coc_ids))
            ids += list(coc_ids)
            ids.append(self.ids["cot_end"])
            tfs = len(ids)
            ids.append(self.ids["traj_future_start"])
        return PromptLayout(ids, spans, history_span, cot_start, cot_span, tfs)
