"""The DFlash block-diffusion drafter (z-lab DFlash, as FlashDrive trains it).

The text model's decoder layers (``text.DecoderLayer``, Qwen3-style), whose queries come only from the
block's token embeddings ([anchor, MASK, ...]); in every layer the keys and values are the fused target
context (the tapped target layers' hidden states of the last ``context_len`` tokens, concatenated,
through ``fc`` and ``hidden_norm``) followed by the block itself, with no causal mask. The drafter has
no embeddings or head of its own: it reads the frozen target's ``embed_tokens`` and ``lm_head``, the
MASK positions included: MASK is an id inside the target's vocabulary (``mask_token_for``), embedded
by the target's own table, as z-lab's runtime, vLLM and SGLang embed it.

Tensor names equal z-lab's ``DFlashDraftModel`` (``layers.N.*``, ``fc``, ``hidden_norm``, ``norm``), so
the export loads into the ``dflash`` package's model class.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import torch
from safetensors import safe_open
from torch import Tensor, nn
from torch.utils.checkpoint import checkpoint

from ..choices import DRAFTER_MASK_TOKENS
from ..files import read_json_object
from .config import TextConfig, VLAConfig
from .constrained import greedy
from .loading import check_shapes, read_config_json
from .provenance import check_kind, check_recorded_base, iter_tensors, nonfinite, refuse_nonfinite
from .rope import MRoPE
from .text import Attend, DecoderLayer, RMSNorm
from .tokens import SPECIAL_KEYS, TokenIds, special_token_names

# The MASK token: a row of the target's embedding table that no prompt or CoC holds and the target is
# never trained to produce. Alpamayo's table has no spare rows (NVIDIA resizes Qwen3-VL's 151936 rows
# to exactly the tokenizer's 155697, so Qwen's padding rows hold <i0>..<i266>), but Alpamayo adds nine
# special tokens that no prompt uses; Alpamayo 1.5 renames them <|_padding_0|>..<|_padding_8|>. MASK is
# the first: R1's <|image_pre_tkn|>, 1.5's <|_padding_0|> (id 155672 in both). The keys are R1's names.
MASK_TOKEN_KEYS: tuple[str, ...] = DRAFTER_MASK_TOKENS
DEFAULT_MASK_TOKEN = MASK_TOKEN_KEYS[0]


def mask_token_for(target: VLAConfig, key: str = DEFAULT_MASK_TOKEN) -> tuple[int, str]:
    """(id, token string as ``target``'s tokenizer names it) of the reserved slot ``key``."""
    if key not in MASK_TOKEN_KEYS:
        raise ValueError(
            f"drafter.mask_token={key!r}: the MASK must be one of the special tokens no prompt uses "
            f"(Alpamayo 1.5's _padding_k slots): {', '.join(MASK_TOKEN_KEYS)}"
        )
    names = dict(zip(SPECIAL_KEYS, special_token_names(target.model_type), strict=True))
    return TokenIds.from_config(target.tokens)[key], names[key]


def spread_layers(num_target_layers: int, num_taps: int) -> list[int]:
    """DFlash's default taps: evenly from layer 1 to N-3 (``build_target_layer_ids``)."""
    if num_taps == 1:
        return [num_target_layers // 2]
    start, end = 1, max(1, num_target_layers - 3)
    return [round(start + i * (end - start) / (num_taps - 1)) for i in range(num_taps)]


@dataclass
class DrafterConfig:
    hidden_size: int  # the target's: the drafter shares its embeddings and head
    intermediate_size: int
    num_attention_heads: int
    num_key_value_heads: int
    head_dim: int
    vocab_size: int  # the target's
    num_target_layers: int
    mask_token_id: int  # a row of the target's embedding table (mask_token_for)
    mask_token: str = ""  # its string in the target's tokenizer (SGLang checks the id against it)
    num_hidden_layers: int = 2
    block_size: int = 8
    context_len: int = 8  # target tokens whose hidden states form the context
    target_layer_ids: list[int] = field(default_factory=list)  # empty: spread_layers(num_target_layers, 5)
    num_taps: int = 5
    rms_norm_eps: float = 1e-6
    rope_theta: float = 1_000_000.0
    max_position_embeddings: int = 262144  # the target's: runtimes rotate by absolute positions

    def __post_init__(self) -> None:
        if not self.target_layer_ids:  # every layer of a target too shallow to spread num_taps over
            n = self.num_target_layers
            shallow = n <= self.num_taps + 3
            self.target_layer_ids = list(range(n)) if shallow else spread_layers(n, self.num_taps)
        self.target_layer_ids = [int(i) for i in self.target_layer_ids]
        bad = [i for i in self.target_layer_ids if not 0 <= i < self.num_target_layers]
        if bad:
            n = self.num_target_layers
            raise ValueError(f"drafter: target_layer_ids {bad} outside the target's {n} layers")
        if self.block_size < 2:
            raise ValueError(f"drafter: block_size must be >= 2, got {self.block_size}")
        if not 0 <= self.mask_token_id < self.vocab_size:
            raise ValueError(
                f"drafter: mask_token_id={self.mask_token_id} outside the target's vocabulary "
                f"(vocab_size={self.vocab_size}); runtimes embed MASK with the target's table"
            )

    def text_config(self) -> TextConfig:
        """The layer shapes as a TextConfig (1-D RoPE: mRoPE with equal axes is plain RoPE)."""
        half = self.head_dim // 2
        sections = (half - 2 * (half // 3), half // 3, half // 3)
        return TextConfig(
            vocab_size=self.vocab_size,
            hidden_size=self.hidden_size,
            intermediate_size=self.intermediate_size,
            num_hidden_layers=self.num_hidden_layers,
            num_attention_heads=self.num_attention_heads,
            num_key_value_heads=self.num_key_value_heads,
            head_dim=self.head_dim,
            rms_norm_eps=self.rms_norm_eps,
            rope_theta=self.rope_theta,
            mrope_section=sections,
            max_position_embeddings=self.max_position_embeddings,
        )


class Drafter(nn.Module):
    """``forward(block_embeds [B, blk, H], target_hidden [B, C, taps*H]) -> hidden [B, blk, H]``."""

    def __init__(self, cfg: DrafterConfig) -> None:
        super().__init__()
        self.cfg = cfg
        # the target's decoder layers, attending over the context as well (``Attend.over_context``)
        text = cfg.text_config()
        self.layers = nn.ModuleList(DecoderLayer(text, i) for i in range(cfg.num_hidden_layers))
        self.norm = RMSNorm(cfg.hidden_size, cfg.rms_norm_eps)
        self.fc = nn.Linear(len(cfg.target_layer_ids) * cfg.hidden_size, cfg.hidden_size, bias=False)
        self.hidden_norm = RMSNorm(cfg.hidden_size, cfg.rms_norm_eps)
        self.rotary = MRoPE(text)
        # activation checkpointing of the layers under grad (``drafter.activation_checkpointing``)
        self.checkpoint_layers = False

    def block_ids(self, anchor: Tensor) -> Tensor:
        """[B, blk] token ids [anchor, MASK x (blk-1)] for anchor ids [B] (dflash_generate's block)."""
        mask = anchor.new_full((anchor.shape[0], self.cfg.block_size - 1), self.cfg.mask_token_id)
        return torch.cat([anchor[:, None], mask], 1)

    def embed_block(self, embed_tokens: nn.Embedding, anchor: Tensor) -> Tensor:
        """[B, blk, H]: the block's ids through the target's embedding table, MASK rows included."""
        return embed_tokens(self.block_ids(anchor))

    def logits(
        self,
        embed_tokens: nn.Embedding,
        lm_head: nn.Module,
        anchor: Tensor,
        context: Tensor,
        context_mask: Tensor | None = None,
    ) -> Tensor:
        """[B, blk-1, V]: the target head over the drafter's hidden states of block positions 1..

        The drafter computes in its own dtype (fp32 masters) and the frozen target's embeddings and head
        in theirs (bf16 in the real-run recipes); outside autocast (the closed-loop eval) each side's
        input is cast at the boundary, inside it autocast picks the kernels."""
        return lm_head(self.hidden(embed_tokens, anchor, context, context_mask).to(lm_head.weight.dtype))

    def hidden(
        self, embed_tokens: nn.Embedding, anchor: Tensor, context: Tensor, context_mask: Tensor | None = None
    ) -> Tensor:
        """[B, blk-1, H]: the drafter's hidden states of block positions 1.. (what the head reads)."""
        return self(self.embed_block(embed_tokens, anchor), context, context_mask)[:, 1:]

    def propose(
        self,
        embed_tokens: nn.Embedding,
        lm_head: nn.Module,
        anchor: Tensor,
        context: Tensor,
        banned: Tensor | None = None,
    ) -> Tensor:
        """[B, blk-1] greedy draft tokens after ``anchor`` [B]."""
        return greedy(self.logits(embed_tokens, lm_head, anchor, context), banned)

    def forward(
        self, block_embeds: Tensor, target_hidden: Tensor, context_mask: Tensor | None = None
    ) -> Tensor:
        """context_mask [B, C] bool: which context entries are real (False: padding before the CoC start)."""
        B, Q, _ = block_embeds.shape
        C = target_hidden.shape[1]
        dtype = self.fc.weight.dtype  # a bf16 target's hidden states and embeddings enter a fp32 drafter
        block_embeds, target_hidden = block_embeds.to(dtype), target_hidden.to(dtype)
        ctx = self.hidden_norm(self.fc(target_hidden))
        pos = torch.arange(C + Q, device=block_embeds.device)  # context 0..C-1, block C..C+Q-1
        cos, sin = self.rotary(pos.expand(3, B, -1))
        key_mask = None
        if context_mask is not None:
            block_keys = torch.ones(B, Q, dtype=torch.bool, device=ctx.device)
            key_mask = torch.cat([context_mask.bool(), block_keys], 1)
        a = Attend.over_context(ctx, cos, sin, key_mask)  # non-causal: the block sees all of itself
        h = block_embeds
        ckpt = self.checkpoint_layers and torch.is_grad_enabled()
        for layer in self.layers:
            h = checkpoint(layer, h, a, use_reentrant=False) if ckpt else layer(h, a)
        return self.norm(h)


def drafter_config_for(target: VLAConfig, mask_token: str = DEFAULT_MASK_TOKEN, **overrides) -> DrafterConfig:
    """A drafter sized like the target's layers (DFlash's choice), MASK the reserved slot ``mask_token``
    (``drafter.mask_token``), with ``overrides`` on top."""
    target_text = target.vlm.text
    mask_id, mask_str = mask_token_for(target, mask_token)
    base = dict(
        hidden_size=target_text.hidden_size,
        intermediate_size=target_text.intermediate_size,
        num_attention_heads=target_text.num_attention_heads,
        num_key_value_heads=target_text.num_key_value_heads,
        head_dim=target_text.head_dim,
        vocab_size=target_text.vocab_size,
        num_target_layers=target_text.num_hidden_layers,
        mask_token_id=mask_id,
        mask_token=mask_str,
        rms_norm_eps=target_text.rms_norm_eps,
        max_position_embeddings=target_text.max_position_embeddings,
    )
    names = {f.name for f in dataclasses.fields(DrafterConfig)}
    unknown = set(overrides) - names
    if unknown:
        raise ValueError(f"drafter config: unknown keys {sorted(unknown)}; valid: {sorted(names)}")
    return DrafterConfig(**{**base, **overrides})


# ---------------------------------------------------------------------------------------------
# the z-lab DFlash checkpoint format (docs/design.md, export contract)

DFLASH_TENSORS = ("fc.weight", "hidden_norm.weight", "norm.weight")  # plus layers.N.*
# Earlier exports kept their own MASK row here (id = the target's vocab size, past its table)
LEGACY_MASK_EMBEDDING_FILE = "mask_embedding.safetensors"


def dflash_config(cfg: DrafterConfig) -> dict:
    """A Qwen3-style ``config.json`` that z-lab's ``DFlashDraftModel`` (and vLLM/SGLang's DFlash
    loaders) read; ``context_len`` is ours (the authors' TODO: read it from the draft config)."""
    return {
        "architectures": ["DFlashDraftModel"],
        "model_type": "qwen3",
        "hidden_size": cfg.hidden_size,
        "intermediate_size": cfg.intermediate_size,
        "num_hidden_layers": cfg.num_hidden_layers,
        "num_attention_heads": cfg.num_attention_heads,
        "num_key_value_heads": cfg.num_key_value_heads,
        "head_dim": cfg.head_dim,
        "hidden_act": "silu",
        "rms_norm_eps": cfg.rms_norm_eps,
        "rope_theta": cfg.rope_theta,
        "rope_parameters": {"rope_type": "default", "rope_theta": cfg.rope_theta},
        "attention_bias": False,
        "tie_word_embeddings": False,
        "vocab_size": cfg.vocab_size,  # the target's: vLLM maps draft ids to target ids otherwise
        "max_position_embeddings": cfg.max_position_embeddings,
        "block_size": cfg.block_size,
        "num_target_layers": cfg.num_target_layers,
        "dflash_config": {
            "target_layer_ids": list(cfg.target_layer_ids),
            "mask_token_id": cfg.mask_token_id,
            "mask_token": cfg.mask_token,
            "context_len": cfg.context_len,
        },
    }


def drafter_config_from_dflash(d: dict, source: str = "config.json") -> DrafterConfig:
    try:
        dc = d["dflash_config"]
        if int(dc["mask_token_id"]) >= int(d["vocab_size"]):
            raise ValueError(
                f"{source}: mask_token_id={dc['mask_token_id']} is not inside vocab_size={d['vocab_size']}: "
                "a drafter exported before MASK became a row of the target's vocabulary (its own row, "
                "past the target's table, which z-lab's runtime, vLLM and SGLang cannot embed); "
                "train it again"
            )
        return DrafterConfig(
            hidden_size=d["hidden_size"],
            intermediate_size=d["intermediate_size"],
            num_attention_heads=d["num_attention_heads"],
            num_key_value_heads=d["num_key_value_heads"],
            head_dim=d.get("head_dim", d["hidden_size"] // d["num_attention_heads"]),
            vocab_size=int(d["vocab_size"]),
            num_target_layers=d["num_target_layers"],
            mask_token_id=int(dc["mask_token_id"]),
            mask_token=str(dc.get("mask_token", "")),
            num_hidden_layers=d["num_hidden_layers"],
            block_size=d["block_size"],
            context_len=int(dc.get("context_len", 8)),
            target_layer_ids=list(dc["target_layer_ids"]),
            rms_norm_eps=d["rms_norm_eps"],
            rope_theta=float(d.get("rope_parameters", {}).get("rope_theta", d.get("rope_theta", 1e6))),
            max_position_embeddings=int(d["max_position_embeddings"]),
        )
    except KeyError as err:
        raise ValueError(f"{source}: not a DFlash drafter config, missing key {err}") from None


def save_drafter(drafter: Drafter, path) -> None:
    """``config.json`` + ``model.safetensors`` (DFlash's tensor names)."""
    import json
    from pathlib import Path

    from safetensors.torch import save_file

    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous() for k, v in drafter.state_dict().items()}
    save_file(state, str(path / "model.safetensors"), metadata={"format": "pt"})
    (path / "config.json").write_text(json.dumps(dflash_config(drafter.cfg), indent=2))


def _drafter_files(path: Path) -> list[Path]:
    legacy = path / LEGACY_MASK_EMBEDDING_FILE
    if legacy.is_file():
        raise ValueError(
            f"{path}: holds {LEGACY_MASK_EMBEDDING_FILE}, a MASK row of its own past the target's "
            "vocabulary (an export of an earlier version), which z-lab's runtime, vLLM and SGLang "
            "cannot embed; train the drafter again"
        )
    return [path / "model.safetensors"]


def load_drafter(
    path,
    device: str | torch.device = "cpu",
    dtype: torch.dtype | None = None,
    *,
    cfg: DrafterConfig | None = None,
) -> Drafter:
    """Read a DFlash drafter directory strictly (missing or unexpected tensors name themselves; a NaN
    or inf tensor is refused), each tensor read straight into ``dtype`` (None: the default dtype, fp32,
    its training masters'). ``cfg``: its config when already read (``DrafterExport``, which checks it
    against the target it serves)."""
    from .loading import load_into_meta, materialize_meta_buffers, stored_tensors

    path = Path(path)
    _drafter_files(path)  # an earlier version's export is named before its config is read
    if cfg is None:
        config = path / "config.json"
        cfg = drafter_config_from_dflash(read_json_object(config, "a DFlash drafter config"), str(config))
    stored = stored_tensors(path)  # headers only: a wrong export fails before any weight is read
    missing = [k for k in DFLASH_TENSORS if k not in stored]
    if missing:
        raise ValueError(f"{path}: not a DFlash drafter, missing {missing}")
    with torch.device("meta"):  # each tensor is read straight into dtype on device: no fp32 copy first
        drafter = Drafter(cfg)
    check_shapes(drafter, {k: v.shape for k, v in stored.items()}, source=str(path))
    want = dtype or torch.get_default_dtype()
    load_into_meta(drafter, stored, dtype_for=lambda _: want, device=device)
    materialize_meta_buffers(drafter, dtype_for=lambda _: want, device=device)
    refuse_nonfinite(path, nonfinite(drafter.state_dict()), "drafter")
    return drafter


@dataclass(frozen=True)
class DrafterExport:
    """A drafter export checked against the target base folder ``base`` (``check``), given as ``arg=``."""

    path: Path
    cfg: DrafterConfig
    base: Path
    arg: str = "drafter"

    @classmethod
    def check(
        cls, path: str | Path, base: Path, target: TextConfig, fingerprint: str, *, arg: str = "drafter"
    ) -> DrafterExport:
        """Refuse a drafter export that does not belong to the target ``base`` (text config ``target``,
        fingerprint ``fingerprint``), naming both folders, before any weight is read: another job's
        export; a target hidden size, vocabulary (the MASK id) or layer count other than the base's (so
        every tapped layer id is one of its layers); tensors other than those of the drafter its config
        describes (names and shapes, from the headers); a recorded base fingerprint other than the
        base's (``provenance``)."""
        path = Path(path)
        check_kind(path, "drafter", arg)
        files = _drafter_files(path)
        cfg = drafter_config_from_dflash(read_config_json(path), str(path / "config.json"))
        want = {
            "hidden_size": target.hidden_size,
            "vocab_size": target.vocab_size,
            "num_target_layers": target.num_hidden_layers,
        }
        got = {k: getattr(cfg, k) for k in want}
        if got != want:
            raise ValueError(
                f"{arg}={path}: built for a target with {got} (tapped layers {cfg.target_layer_ids}), but "
                f"base={base} has {want}"
            )
        shapes = {}
        for file in files:
            with safe_open(str(file), framework="pt") as f:
                shapes.update({k: tuple(f.get_slice(k).get_shape()) for k in f.keys()})  # noqa: SIM118
        with torch.device("meta"):
            model = Drafter(cfg)
        check_shapes(model, shapes, source=f"{arg}={path}")
        check_recorded_base(path, base, fingerprint, "drafter", arg)
        return cls(path, cfg, base, arg)

    def check_values(self) -> DrafterExport:
        """Every tensor of the export is finite (read one tensor at a time)."""
        refuse_nonfinite(self.path, nonfinite(iter_tensors(self.path, _drafter_files(self.path))), self.arg)
        return self

    def load(self, device: str | torch.device = "cpu", dtype: torch.dtype | None = None) -> Drafter:
        """The drafter's weights (``load_drafter``), its config as checked."""
        return load_drafter(self.path, device, dtype, cfg=self.cfg)
