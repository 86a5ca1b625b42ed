"""``merge``: the checkpoints people serve, written from a base and what the project trained on it.

``streaming_ft=<export>``: base + that action-head overlay as one full checkpoint in the base's own
layout (a release's bf16 shards and index, its ``config.json``), which ``load_vla`` and Alpamayo's
``from_pretrained`` read like the release. ``hf_vlm=true``: the base's VLM as a transformers Qwen3-VL
folder (``<export>/hf_vlm``: weights, tokenizer with chat template, processor settings), what vLLM
or SGLang serve with the drafter. The export is written like every job's (a temporary folder renamed
into ``exports/``, ``metadata.json`` naming the base, the overlay and their fingerprints).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from ..export import read_metadata, resolve_export, write_export, write_merged
from ..model.checkpoint import torch_dtype
from ..model.hf_vlm import HF_VLM_DIR, write_hf_vlm_of
from ..report import RESULT, write_json
from .base import checked_base, resolve_base
from .common import start

log = logging.getLogger(__name__)

# what an overlay's metadata.json says about its run, carried into the merged checkpoint's
_OVERLAY_PROVENANCE = (
    "job",
    "step",
    "git_revision",
    "parent_checkpoint",
    "base_fingerprint",
    "data_fingerprint",
)


def run(cfg: DictConfig) -> dict[str, Any]:
    out = start(cfg)
    if not cfg.get("base"):
        raise ValueError("merge: base=<checkpoint dir> is required (a release folder or a run's export)")
    if not cfg.get("streaming_ft") and not cfg.get("hf_vlm"):
        raise ValueError(
            "merge: nothing to write; set streaming_ft=<export> (base + that overlay as one checkpoint) "
            "and/or hf_vlm=true (the base's VLM as a transformers Qwen3-VL folder)"
        )
    base = checked_base(cfg, resolve_base(cfg))  # before any weight is read
    overlay = None
    if cfg.get("streaming_ft"):
        given = resolve_export(Path(cfg.streaming_ft))
        overlay = base.check_overlay(given, arg="streaming_ft").check_values().path
    dtype = torch_dtype(cfg.dtype)
    overlay_meta = read_metadata(overlay) if overlay is not None else {}
    meta = {
        "job": "merge",
        "step": int(overlay_meta.get("step", 0)),
        "parent_checkpoint": str(base.path),
        "base_fingerprint": base.fingerprint,
        "streaming_ft": None if overlay is None else str(overlay),
        "streaming_ft_metadata": {k: overlay_meta[k] for k in _OVERLAY_PROVENANCE if k in overlay_meta},
        "dtype": cfg.dtype,
        "hf_vlm": bool(cfg.hf_vlm),
    }
    merged: dict[str, Any] = {}

    def write(folder: Path) -> None:
        if overlay is not None:
            merged.update(write_merged(base.path, overlay, folder, dtype=dtype))
            log.info("merge: %d tensors from %s over %s", len(merged["from_overlay"]), overlay, base.path)
        if cfg.hf_vlm:
            write_hf_vlm_of(base, folder / HF_VLM_DIR, dtype=dtype)

    link = write_export(out, write, train_config=cfg, metadata=meta)
    result = {
        "export": str(link),
        "checkpoint": str(link) if overlay is not None else None,
        "hf_vlm": str(link / HF_VLM_DIR) if cfg.hf_vlm else None,
        "from_overlay": len(merged.get("from_overlay", [])),
    }
    write_json(out / RESULT, result)
    log.info("merge: wrote %s", link)
    return result
