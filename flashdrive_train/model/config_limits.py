"""Sane ranges for a model's architecture fields and a memory plan against the machine, checked before
anything is built: a config.json claiming 100,000 layers is refused in milliseconds, naming the field,
instead of building modules for minutes until memory runs out.

A field may be up to ``FACTOR`` times the largest value any preset (``conf/model/*.yaml``) or the real
model's defaults give it; a model whose parameters alone, at 2 bytes each, would need more than
``MEMORY_FACTOR`` times this machine's memory (RAM and every GPU together) is refused too.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from collections.abc import Mapping
from typing import Any

from omegaconf import OmegaConf

from ..paths import CONF_DIR
from ..typecheck import ConfigFieldError

FACTOR = 8
MEMORY_FACTOR = 4
# section -> its size fields (the config dataclasses' names, as config.json's text/vision/expert keys)
FIELDS = {
    "text": (
        "vocab_size",
        "hidden_size",
        "intermediate_size",
        "num_hidden_layers",
        "num_attention_heads",
        "num_key_value_heads",
        "head_dim",
    ),
    "vision": ("depth", "hidden_size", "intermediate_size", "num_heads", "out_hidden_size"),
    "expert": ("hidden_size", "intermediate_size", "num_attention_heads", "head_dim"),
}


class ConfigRangeError(ConfigFieldError):
    """An architecture field outside any sane range, or a model far larger than the machine."""


@functools.cache
def limits(section: str, sized: type) -> dict[str, int]:
    """field -> the largest value allowed in ``section`` (``FACTOR`` x the largest that any preset or
    ``sized``'s defaults, the real model's sizes, give it). Presets are read as YAML, not built, and
    the defaults read, not constructed: construction checks the ranges."""
    defaults = {f.name: f.default for f in dataclasses.fields(sized)}
    largest = {f: defaults[f] for f in FIELDS[section]}
    for path in sorted((CONF_DIR / "model").glob("*.yaml")):
        preset = OmegaConf.to_container(OmegaConf.load(path))
        sections = {
            "text": (preset.get("vlm") or {}).get("text") or {},
            "vision": (preset.get("vlm") or {}).get("vision") or {},
            "expert": preset.get("expert") or {},
        }
        values = sections[section]
        for f in FIELDS[section]:
            if isinstance(values.get(f), int):
                largest[f] = max(largest[f], values[f])
    return {f: FACTOR * v for f, v in largest.items()}


def check_ranges(section: str, values: Mapping[str, Any] | Any, where: str, sized: type) -> None:
    """Refuse a ``section`` ("text", "vision", "expert"; its dataclass ``sized``) whose size fields lie
    outside 1..limit, naming ``where`` (the file and key, e.g. ``<file>: text_config``), the field, its
    value and the range."""
    if not isinstance(values, Mapping):
        values = dataclasses.asdict(values)
    bad = []
    for field, most in limits(section, sized).items():
        v = values.get(field)
        if isinstance(v, int) and not isinstance(v, bool) and not 1 <= v <= most:
            bad.append(f"{field}={v}")
    if bad:
        raise ConfigRangeError(
            f"{where}: {', '.join(bad)} outside any sane range (1 to {FACTOR}x the largest preset's: "
            + ", ".join(f"{f} <= {limits(section, sized)[f]}" for f in (b.split("=")[0] for b in bad))
            + "); expected an Alpamayo/Qwen3-VL architecture"
        )


def parameter_count(cfg: Any) -> int:
    """About how many parameters a ``VLAConfig`` builds: the text decoder, the expert, the vision tower
    and the embeddings (norms, biases and the small action head are left out)."""

    def decoder(layers: int, h: int, inter: int, heads: int, kv: int, hd: int) -> int:
        return layers * (2 * h * heads * hd + 2 * h * kv * hd + 3 * h * inter)

    t, v = cfg.vlm.text, cfg.vlm.vision
    e = cfg.expert
    text = decoder(t.num_hidden_layers, t.hidden_size, t.intermediate_size, t.num_attention_heads,
                   t.num_key_value_heads, t.head_dim)  # fmt: skip
    expert = decoder(t.num_hidden_layers, e.hidden_size, e.intermediate_size, e.num_attention_heads,
                     t.num_key_value_heads, e.head_dim)  # fmt: skip
    vision = v.depth * (4 * v.hidden_size**2 + 2 * v.hidden_size * v.intermediate_size)
    embeddings = t.vocab_size * t.hidden_size * (1 if cfg.vlm.tie_word_embeddings else 2)
    return text + expert + vision + embeddings


def machine_bytes() -> int:
    """RAM plus every visible GPU's memory."""
    total = os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    import torch

    if torch.cuda.is_available():
        total += sum(
            torch.cuda.get_device_properties(i).total_memory for i in range(torch.cuda.device_count())
        )
    return total


def check_memory_plan(cfg: Any, where: str, available: int | None = None) -> None:
    """Refuse a model whose parameters alone, at 2 bytes each (bf16), exceed ``MEMORY_FACTOR`` times
    ``available`` (default: this machine's RAM and GPUs), naming the size fields that make it so."""
    need = 2 * parameter_count(cfg)
    have = machine_bytes() if available is None else available
    if need > MEMORY_FACTOR * have:
        t = cfg.vlm.text
        raise ConfigRangeError(
            f"{where}: the model would hold about {need / 2**30:.0f} GiB of parameters even in bf16 "
            f"(text num_hidden_layers={t.num_hidden_layers}, hidden_size={t.hidden_size}, "
            f"intermediate_size={t.intermediate_size}, vocab_size={t.vocab_size}), over "
            f"{MEMORY_FACTOR}x this machine's {have / 2**30:.0f} GiB of RAM and GPU memory; expected a "
            "model that fits"
        )
