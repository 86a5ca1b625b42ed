"""``describe``: a model preset's components and parameter counts, without allocating weights."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig, OmegaConf

from ..model.config import VLAConfig
from ..model.vla import AlpamayoVLA
from ..report import Table, show, write_json

# Components in Alpamayo's checkpoint layout, most specific prefix first.
COMPONENTS: tuple[tuple[str, str], ...] = (
    ("vision tower", "vlm.model.visual."),
    ("text embeddings", "vlm.model.language_model.embed_tokens."),
    ("text layers + norm", "vlm.model.language_model."),
    ("lm_head", "vlm.lm_head."),
    ("action expert", "expert."),
    ("action_in_proj", "action_in_proj."),
    ("action_out_proj", "action_out_proj."),
)


def count_parameters(model: torch.nn.Module) -> dict[str, int]:
    counts = {name: 0 for name, _ in COMPONENTS}
    for pname, p in model.named_parameters():
        for name, prefix in COMPONENTS:
            if pname.startswith(prefix):
                counts[name] += p.numel()
                break
        else:
            raise KeyError(f"parameter {pname} belongs to no known component")
    counts["total"] = sum(counts.values())
    return counts


def run(cfg: DictConfig) -> dict[str, Any]:
    vla_cfg = VLAConfig(**OmegaConf.to_container(cfg.model, resolve=True))
    with torch.device(cfg.device):
        model = AlpamayoVLA(vla_cfg)
    counts = count_parameters(model)
    table = Table(f"{cfg.model.get('model_type')} ({cfg.device})", ["component", "parameters"])
    for name, n in counts.items():
        table.add_row(name, f"{n:,}")
    show(table)
    out = Path(cfg.paths.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "model_summary.json", counts)
    return counts
