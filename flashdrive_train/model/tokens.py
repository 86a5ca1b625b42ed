"""Alpamayo's token id scheme and the prompt builder (the tokenizer itself: ``tokenizer.py``).

Ids (Alpamayo ``base_model.py``; checked against the real 8B figures in ``tests/test_tokens.py``):
the text tokenizer's vocabulary, then ``traj_vocab_size`` ``<i*>`` tokens (future bins first, then
history bins), then Alpamayo's ``<|key|>`` specials in the order below, skipping ``<|image_pad|>``,
which Qwen already has.

The prompt is NVIDIA's ``helper.create_message`` rendered by Qwen3-VL's ChatML template with
``continue_final_message=True`` (``tests/test_tokens.py`` renders it with transformers as the peer).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

from tokenizers import Tokenizer

from ..choices import DRAFTER_MASK_TOKENS
from .cameras import camera_label, in_index_order
from .config import TokenConfig, VLAConfig

# NVIDIA's SPECIAL_TOKENS_KEYS (alpamayo_r1 models/base_model.py), in order
SPECIAL_KEYS: tuple[str, ...] = (
    "prompt_start",
    "prompt_end",
    "image_start",
    "image_pre_tkn",
    "image_end",
    "traj_history_start",
    "traj_history_pre_tkn",
    "traj_history_end",
    "cot_start",
    "cot_end",
    "meta_action_start",
    "meta_action_end",
    "traj_future_start",
    "traj_future_pre_tkn",
    "traj_future_end",
    "traj_history",
    "traj_future",
    "image_pad",
    "vectorized_wm",
    "vectorized_wm_start",
    "vectorized_wm_end",
    "vectorized_wm_pre_tkn",
    "route_start",
    "route_pad",
    "route_end",
    "question_start",
    "question_end",
    "answer_start",
    "answer_end",
)

# Alpamayo 1.5 renames the slots it does not use to ``_padding_k`` (alpamayo1_5 models/base_model.py);
# the ids stay, only the token strings differ.
ALPAMAYO1_5_RENAMES: dict[str, str] = {k: f"_padding_{i}" for i, k in enumerate(DRAFTER_MASK_TOKENS)}

# Qwen's own specials that the prompt uses; they live inside the base vocabulary.
QWEN_SPECIALS: tuple[str, ...] = (
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|image_pad|>",
    "<|video_pad|>",
)

SYSTEM_PROMPT = "You are a driving assistant that generates safe and accurate actions."
INSTRUCTION = (
    "output the chain-of-thought reasoning of the driving process, then output the future trajectory."
)

# The prompt's token layout and the tiny tokenizer's vocabulary, versioned: a cached build trained on
# another version's prompts is rebuilt, not reused (jobs/base.py _recipe_tag). 2: Qwen's ChatML newlines,
# 1.5's labels and route span, the tiny backbone's newline token and label words; 3: its navigation words.
PROMPT_FORMAT_VERSION = 3


def special(key: str) -> str:
    return f"<|{key}|>"


def special_token_names(model_type: str) -> list[str]:
    """Alpamayo's ``<|key|>`` token strings in NVIDIA's order, as ``model_type``'s release names them."""
    renames = ALPAMAYO1_5_RENAMES if model_type == "alpamayo1_5" else {}
    return [special(renames.get(k, k)) for k in SPECIAL_KEYS]


def frame_label(k: int) -> str:
    return f"frame {k} "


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
    def from_config(cls, cfg: TokenConfig) -> TokenIds:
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


@dataclass
class PromptLayout:
    """A built prompt: ids plus where each part sits (streaming and the expert index by these spans).

    ``image_spans[v][f]`` is the (start, end) of view v, frame f's image-pad tokens (end exclusive),
    frames oldest first. ``label_spans[v][f]`` is the text right before that frame's
    ``<|vision_start|>`` (Alpamayo 1.5: ``"Front camera: frame 0 "``, ``"frame 1 "``, ...); it is empty
    (start == end) in an unlabelled prompt. A label's text depends only on its slot, never on the window.
    ``route_span`` covers ``<|route_start|>`` … ``<|route_end|>`` (None when ``nav_text`` is None).
    ``traj_future_start`` is the index of ``<|traj_future_start|>``, or -1 when the prompt stops at
    ``<|cot_start|>`` for generation.
    """

    input_ids: list[int]
    image_spans: list[list[tuple[int, int]]]
    history_span: tuple[int, int]
    cot_start: int
    cot_span: tuple[int, int] | None
    traj_future_start: int
    label_spans: list[list[tuple[int, int]]] = field(default_factory=list)
    route_span: tuple[int, int] | None = None


class _Ids:
    """Ids built left to right with text runs encoded whole, as a tokenizer sees the rendered string:
    it splits out special tokens first and encodes the text between two of them as one piece, so two
    adjacent content items ("user\n" and a camera label) must be encoded together, not apart."""

    def __init__(self, tok: Tokenizer):
        self.tok, self.ids, self.text, self.marks = tok, [], "", []

    def add_text(self, text: str) -> None:
        self.text += text

    def mark(self) -> list[int]:
        """A placeholder filled with the token index where the text added next begins."""
        m = [-1]
        self.marks.append((len(self.text), m))
        return m

    def add_ids(self, ids: Sequence[int]) -> int:
        """Append ids after the pending text; returns the index of the first."""
        self.flush()
        self.ids += ids
        return len(self.ids) - len(ids)

    def flush(self) -> None:
        if self.text:
            enc = self.tok.encode(self.text, add_special_tokens=False)
            for char, m in self.marks:
                starts = [i for i, (s, _) in enumerate(enc.offsets) if s >= char]
                m[0] = len(self.ids) + (starts[0] if starts else len(enc.ids))
                if starts and enc.offsets[starts[0]][0] != char and char < len(self.text):
                    raise ValueError(f"the tokenizer merges text across a label boundary in {self.text!r}")
            self.ids += enc.ids
        else:
            for _, m in self.marks:
                m[0] = len(self.ids)
        self.text, self.marks = "", []


class PromptBuilder:
    """Alpamayo's prompt: NVIDIA's ``helper.create_message`` through Qwen3-VL's ChatML template with
    ``continue_final_message=True``.

    ``<|im_start|>system\n`` prompt ``<|im_end|>\n<|im_start|>user\n``, then for each view its frames
    oldest first, each ``<|vision_start|>`` + image pads + ``<|vision_end|>`` (with the config's
    ``include_camera_ids`` the camera's display name before its first frame, with
    ``include_frame_nums`` ``frame k `` before each), then ``<|traj_history_start|>``
    + 48 history ids + ``<|traj_history_end|>``, the optional ``<|route_start|>`` navigation text
    ``<|route_end|>``, the instruction, ``<|im_end|>\n<|im_start|>assistant\n<|cot_start|>``, left open;
    teacher forcing continues with the CoC, ``<|cot_end|>``, ``<|traj_future_start|>``.
    """

    def __init__(self, tokenizer: Tokenizer, cfg: VLAConfig):
        self.tok = tokenizer
        self.cfg = cfg
        self.ids = TokenIds.from_config(cfg.tokens)
        self.camera_labels, self.frame_labels = cfg.camera_labels, cfg.frame_labels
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
        *,
        cameras: Sequence[str] | None = None,
        nav_text: str | None = None,
    ) -> PromptLayout:
        """Build one prompt. ``history_ids`` are token ids (already offset into the history bins).

        With ``coc_ids`` the prompt is complete through ``<|traj_future_start|>`` (teacher forcing);
        without, it ends at ``<|cot_start|>`` for the VLM to generate the reasoning. ``cameras`` (the
        window's, default the config's, in camera-index order) name the labels. ``nav_text`` is the
        route span's text, as NVIDIA's helper takes it: None gives no span, "" an empty one.
        """
        cameras = tuple(self.cfg.window.cameras if cameras is None else cameras)
        num_views = len(cameras) if num_views is None else num_views
        num_frames = self.cfg.window.num_frames if num_frames is None else num_frames
        if self.camera_labels:
            if len(cameras) < num_views:
                raise ValueError(
                    f"a prompt with camera labels (include_camera_ids) needs a camera name per view: "
                    f"{num_views} views, cameras {cameras}"
                )
            if in_index_order(cameras[:num_views]) != cameras[:num_views]:
                raise ValueError(
                    f"cameras {list(cameras[:num_views])} are not in camera-index order "
                    f"{list(in_index_order(cameras[:num_views]))}: NVIDIA's loader sorts the views so"
                )
        want_hist = 3 * self.cfg.window.num_history_steps
        if len(history_ids) != want_hist:
            raise ValueError(f"history_ids has {len(history_ids)} tokens, expected {want_hist}")
        b = _Ids(self.tok)
        b.add_ids([self.im_start])
        b.add_text(f"system\n{SYSTEM_PROMPT}")
        b.add_ids([self.im_end])
        b.add_text("\n")
        b.add_ids([self.im_start])
        b.add_text("user\n")
        spans: list[list[tuple[int, int]]] = []
        marks: list[list[tuple[list[int], int]]] = []
        for v in range(num_views):
            view, view_marks = [], []
            for f in range(num_frames):
                m = b.mark()
                if self.camera_labels and f == 0:
                    b.add_text(camera_label(cameras[v]))
                if self.frame_labels:
                    b.add_text(frame_label(f))
                vs = b.add_ids([self.vision_start])
                view_marks.append((m, vs))
                view.append((vs + 1, vs + 1 + tokens_per_image))
                b.add_ids([self.image_pad] * tokens_per_image + [self.vision_end])
            spans.append(view)
            marks.append(view_marks)
        labels = [[(m[0], vs) for m, vs in view] for view in marks]
        hs = b.add_ids([self.ids["traj_history_start"], *history_ids, self.ids["traj_history_end"]]) + 1
        history_span = (hs, hs + len(history_ids))
        route_span = None
        if nav_text is not None:  # NVIDIA: f"<|route_start|>{nav_text}<|route_end|>" before the instruction
            rs = b.add_ids([self.ids["route_start"]])
            b.add_text(nav_text)
            route_span = (rs, b.add_ids([self.ids["route_end"]]) + 1)
        b.add_text(INSTRUCTION)
        b.add_ids([self.im_end])
        b.add_text("\n")
        b.add_ids([self.im_start])
        b.add_text("assistant\n")
        cot_start = b.add_ids([self.ids["cot_start"]])
        cot_span, tfs = None, -1
        if coc_ids is not None:
            c = b.add_ids(list(coc_ids))
            cot_span = (c, c + len(coc_ids))
            b.add_ids([self.ids["cot_end"]])
            tfs = b.add_ids([self.ids["traj_future_start"]])
        return PromptLayout(b.ids, spans, history_span, cot_start, cot_span, tfs, labels, route_span)


def remove_nav_text(input_ids: Sequence[int], ids: TokenIds) -> list[int]:
    """The unguided prompt of Alpamayo 1.5's classifier-free guidance (NVIDIA's
    ``nav_utils.remove_nav_text``): ``input_ids`` without everything from the first
    ``<|route_start|>`` through the first ``<|route_end|>``, both included. A prompt without both is an
    error naming the one missing."""
    ids_list = list(input_ids)
    for key in ("route_start", "route_end"):
        if ids[key] not in ids_list:
            raise ValueError(f"remove_nav_text: the prompt has no {special(key)} (id {ids[key]})")
    start, end = ids_list.index(ids["route_start"]), ids_list.index(ids["route_end"])
    return ids_list[:start] + ids_list[end + 1 :]
