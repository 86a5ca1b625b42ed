"""The VLM as a transformers Qwen3-VL folder: what ``Qwen3VLForConditionalGeneration.from_pretrained`` and
``AutoProcessor.from_pretrained`` open (``export.hf_vlm``).

Written from our own objects, without transformers (a dev dependency only): ``VLM().state_dict()``
already carries transformers' parameter names (``model.visual.*``, ``model.language_model.*``,
``lm_head.weight``), and ``VLMConfig.to_hf`` is the one mapping of our config onto ``Qwen3VLConfig``
(the parity tests build transformers' model from it too). The processor files state the pixel
pipeline of ``image_processing.py`` in Qwen2-VL's image processor keys, which Qwen3-VL uses.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from tokenizers import Tokenizer

from ..files import read_json_object
from .config import ImageProcessorConfig, VisionConfig, VLMConfig
from .loading import write_safetensors_dir
from .tokenizer import TOKENIZER_FILE
from .vlm import VLM

if TYPE_CHECKING:
    from .base import Base

HF_VLM_DIR = "hf_vlm"  # the folder's name inside an export
PROCESSOR_CLASS = "Qwen3VLProcessor"
# Qwen's ChatML: a turn ends at <|im_end|>; <|endoftext|> pads (Qwen3-VL's tokenizer_config.json)
EOS_TOKEN, PAD_TOKEN = "<|im_end|>", "<|endoftext|>"
_RESAMPLE_BICUBIC = 3  # PIL.Image.BICUBIC, the resize image_processing.py implements
# What Qwen3-VL-2B-Instruct's folder names, the processor NVIDIA's Alpamayo opens: transformers 4.57 reads
# it as the torchvision backend (whose uint8 resize image_processing.py reproduces), 5.x as the
# torchvision backend where torchvision imports and the PIL one elsewhere
IMAGE_PROCESSOR_TYPE = "Qwen2VLImageProcessorFast"
# save_pretrained's default shard size ("5GB"): the 8B backbone's weights go in several files
MAX_SHARD_BYTES = 5 * 10**9


def hf_config(
    cfg: VLMConfig,
    dtype: torch.dtype = torch.float32,
    eos_token_id: int | None = None,
    pad_token_id: int | None = None,
) -> dict[str, Any]:
    """``config.json``: ``VLMConfig.to_hf`` plus the weights' dtype and the chat's end/pad ids (left out
    when None). The rope goes in Qwen3-VL's release keys (``rope_theta`` + ``rope_scaling``), which
    transformers 4.57 reads as well as 5 (5 converts them to ``rope_parameters``, which 4.57 ignores)."""
    name = str(dtype).removeprefix("torch.")
    ids = {k: v for k, v in (("eos_token_id", eos_token_id), ("pad_token_id", pad_token_id)) if v is not None}
    d = cfg.to_hf()
    text = dict(d["text_config"])
    rope = dict(text.pop("rope_parameters"))
    text["rope_theta"] = rope.pop("rope_theta")
    text.update(rope_scaling=rope, model_type="qwen3_vl_text", dtype=name, **ids)
    d["text_config"] = text
    d["vision_config"] = {**d["vision_config"], "model_type": "qwen3_vl"}
    return {**d, "dtype": name, **ids}


def image_processor_config(image: ImageProcessorConfig, vision: VisionConfig) -> dict[str, Any]:
    """``preprocessor_config.json``: Qwen2-VL's image processor doing what ``preprocess_images`` does
    (smart resize to multiples of patch x merge within [min_pixels, max_pixels], bicubic, /255,
    mean/std, patches of temporal_patch_size repeated frames)."""
    return {
        "image_processor_type": IMAGE_PROCESSOR_TYPE,
        "processor_class": PROCESSOR_CLASS,
        "do_resize": True,
        "resample": _RESAMPLE_BICUBIC,
        "size": {"shortest_edge": image.min_pixels, "longest_edge": image.max_pixels},
        "do_rescale": True,
        "rescale_factor": 1 / 255,
        "do_normalize": True,
        "image_mean": list(image.image_mean),
        "image_std": list(image.image_std),
        "do_convert_rgb": True,
        "patch_size": vision.patch_size,
        "temporal_patch_size": vision.temporal_patch_size,
        "merge_size": vision.spatial_merge_size,
    }


def video_processor_config(image: ImageProcessorConfig, vision: VisionConfig) -> dict[str, Any]:
    """``video_preprocessor_config.json``: Qwen3VLProcessor builds a video processor too. The model was
    never trained on video, so only what must fit its vision tower (patching, normalisation) is set;
    the pixel budget (over frames, unlike the image one) stays Qwen3VLVideoProcessor's default."""
    keys = ("image_mean", "image_std", "patch_size", "temporal_patch_size", "merge_size")
    image_cfg = image_processor_config(image, vision)
    return {
        "video_processor_type": "Qwen3VLVideoProcessor",
        "processor_class": PROCESSOR_CLASS,
        **{k: image_cfg[k] for k in keys},
    }


def read_chat_template(backbone_dir: str | Path) -> str:
    """The chat template of a Hugging Face tokenizer folder: ``chat_template.jinja``, else
    ``chat_template.json``'s, else ``tokenizer_config.json``'s ``chat_template`` (the places
    transformers reads it from); a folder with none is an error naming the files looked in."""
    folder = Path(backbone_dir)
    jinja = folder / "chat_template.jinja"
    if jinja.is_file():
        return jinja.read_text()
    for name in ("chat_template.json", "tokenizer_config.json"):
        path = folder / name
        if path.is_file():
            template = read_json_object(path, "a tokenizer's settings").get("chat_template")
            if isinstance(template, str):
                return template
    raise FileNotFoundError(
        f"{folder}: no chat template (looked for chat_template.jinja, chat_template.json and "
        "tokenizer_config.json's chat_template); export.hf_vlm needs the backbone's template"
    )


def tokenizer_config(tokenizer: Tokenizer, chat_template: str) -> dict[str, Any]:
    """``tokenizer_config.json``: every added token (Qwen's, ``<i*>``, Alpamayo's specials) as the
    tokenizer holds it, Qwen's end/pad tokens and the chat template."""
    for name in (EOS_TOKEN, PAD_TOKEN):
        if tokenizer.token_to_id(name) is None:
            raise ValueError(f"hf_vlm export: the tokenizer has no {name} (Qwen's ChatML needs it)")
    added = {
        str(i): {
            "content": t.content,
            "lstrip": t.lstrip,
            "normalized": t.normalized,
            "rstrip": t.rstrip,
            "single_word": t.single_word,
            "special": t.special,
        }
        for i, t in sorted(tokenizer.get_added_tokens_decoder().items())
    }
    return {
        "tokenizer_class": "PreTrainedTokenizerFast",
        "processor_class": PROCESSOR_CLASS,
        "added_tokens_decoder": added,
        "bos_token": None,
        "eos_token": EOS_TOKEN,
        "pad_token": PAD_TOKEN,
        "model_max_length": 262144,
        "clean_up_tokenization_spaces": False,
        "chat_template": chat_template,
    }


def write_hf_vlm(
    vlm: VLM,
    tokenizer: Tokenizer,
    image: ImageProcessorConfig,
    out: str | Path,
    *,
    chat_template: str,
    dtype: torch.dtype | None = None,
    max_shard_bytes: int = MAX_SHARD_BYTES,
) -> Path:
    """Write ``vlm`` with ``tokenizer`` and the processor settings ``image`` as a transformers Qwen3-VL
    folder ``out``: ``config.json``, ``model.safetensors`` (shards and their index past
    ``max_shard_bytes``), ``tokenizer.json``,
    ``tokenizer_config.json`` (with ``chat_template``), ``chat_template.jinja`` (the processor's),
    ``preprocessor_config.json``, ``video_preprocessor_config.json``. ``dtype``: the weights' (default
    their own). Returns ``out``."""
    cfg = vlm.cfg
    size = tokenizer.get_vocab_size(with_added_tokens=True)
    if size > cfg.text.vocab_size:
        raise ValueError(
            f"hf_vlm export: the tokenizer has {size} entries, more than the model's "
            f"vocab_size={cfg.text.vocab_size}"
        )
    # transformers' processor expands these tokens by name, the model finds them by id: they must agree
    for name, want in (
        ("<|image_pad|>", cfg.image_token_id),
        ("<|video_pad|>", cfg.video_token_id),
        ("<|vision_start|>", cfg.vision_start_token_id),
        ("<|vision_end|>", cfg.vision_end_token_id),
    ):
        got = tokenizer.token_to_id(name)
        if got != want:
            raise ValueError(f"hf_vlm export: the tokenizer has {name} at id {got}, the model config {want}")
    state = vlm.state_dict()
    if cfg.tie_word_embeddings:  # transformers ties it back from the embeddings
        state.pop("lm_head.weight")
    if dtype is not None:
        state = {k: v.to(dtype) if v.is_floating_point() else v for k, v in state.items()}
    saved = next(iter(state.values())).dtype
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    eos, pad = tokenizer.token_to_id(EOS_TOKEN), tokenizer.token_to_id(PAD_TOKEN)
    tok_cfg = tokenizer_config(tokenizer, chat_template)  # checks eos/pad exist before any file
    files: dict[str, Any] = {
        "config.json": hf_config(cfg, saved, eos, pad),
        "generation_config.json": {"eos_token_id": eos, "pad_token_id": pad},
        "tokenizer_config.json": tok_cfg,
        "preprocessor_config.json": image_processor_config(image, cfg.vision),
        "video_preprocessor_config.json": video_processor_config(image, cfg.vision),
    }
    for name, d in files.items():
        (out / name).write_text(json.dumps(d, indent=2) + "\n")
    (out / "chat_template.jinja").write_text(chat_template)
    tokenizer.save(str(out / TOKENIZER_FILE))
    write_safetensors_dir(state, out, max_shard_bytes=max_shard_bytes)
    return out


def base_chat_template(base: Base) -> str:
    """The chat template of a base: its backbone folder's (a release's), else the base folder's own,
    else, for this project's checkpoints (they inline ``vlm_config`` and were built on the tiny
    backbone), the tiny backbone's ChatML template."""
    from .tokenizer import CHAT_TEMPLATE

    folders = [*([base.backbone.path] if base.backbone is not None else []), base.path]
    for folder in folders:
        try:
            return read_chat_template(folder)
        except FileNotFoundError:
            continue
    if base.backbone is None:  # config.json inlines vlm_config
        return CHAT_TEMPLATE.read_text()
    raise FileNotFoundError(f"hf_vlm of base={base.path}: no chat template in {', '.join(map(str, folders))}")


def write_hf_vlm_of(base: Base, out: str | Path, *, dtype: torch.dtype | None = torch.bfloat16) -> Path:
    """``write_hf_vlm`` for the VLM of a resolved base (a release or this project's): the tokenizer
    with Alpamayo's tokens, the backbone's chat template (``base_chat_template``) and the base's
    image-processor settings."""
    template = base_chat_template(base)
    tokenizer = base.tokenizer()
    model = base.load(dtype=dtype)
    return write_hf_vlm(model.vlm, tokenizer, model.cfg.image, out, chat_template=template, dtype=dtype)
