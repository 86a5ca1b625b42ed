"""What makes a ``config.json`` an Alpamayo checkpoint's, checked before anything is resolved from it
(its backbone, its tokenizer), so another model's config given as ``base=`` is named as such."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from .config import ConfigFieldError

ARCHITECTURES = {"alpamayo_r1": "AlpamayoR1", "alpamayo1_5": "Alpamayo1_5"}  # model_type -> class name


def check_alpamayo_config(d: dict[str, Any], file: Path) -> None:
    """Refuse a config.json that is not an Alpamayo one, naming the key that shows it: ``model_type``
    (one of ``ARCHITECTURES``), then the backbone (``vlm_name_or_path``, or ``vlm_config`` inlined)."""
    model_type, arch = d.get("model_type"), d.get("architectures")
    expected = (
        f"an Alpamayo checkpoint's: model_type one of {sorted(ARCHITECTURES)} (architectures "
        f"{[[a] for a in ARCHITECTURES.values()]}) and vlm_name_or_path or vlm_config naming its backbone"
    )
    if model_type not in ARCHITECTURES:
        looks = ""
        if "text_config" in d or str(model_type).startswith("qwen"):
            looks = (
                "; it is a Hugging Face model's config (a backbone?): pass an Alpamayo checkpoint as base= "
                "and a Qwen3-VL folder as backbone="
            )
        raise ConfigFieldError(
            f"{file}: model_type={model_type!r} is not an Alpamayo checkpoint's config (architectures="
            f"{arch!r}); expected {expected}{looks}"
        )
    if "vlm_config" not in d and not d.get("vlm_name_or_path"):
        raise ConfigFieldError(
            f"{file}: vlm_name_or_path={d.get('vlm_name_or_path')!r} and no vlm_config: the backbone is not "
            f"named; expected {expected}"
        )
