"""The engine of one row of a table (``eval``'s, ``closed_loop``'s, the AlpaSim driver's): a checked
base, the exports the rows use, each checked against it once before any row runs (``RowExports``),
the row's switches and the engine settings (``engine_config``, from an ``engine`` config section)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from ..model.base import Base
from ..model.drafter import DrafterExport
from ..model.overlay import Overlay
from .adaptive import AdaptiveSteps
from .engine import Engine, EngineConfig, Switches


def engine_config(e: Any, max_new_tokens: int) -> EngineConfig:
    """The ``EngineConfig`` of a typed ``engine`` section ``e`` (the jobs' ``EngineSchema``, the AlpaSim
    driver's ``EngineSettings``: the same fields), with the job's CoC budget ``max_new_tokens``."""
    return EngineConfig(
        max_new_tokens=max_new_tokens,
        num_steps=e.num_steps,
        adaptive=AdaptiveSteps(num_steps=e.adaptive.num_steps, reuse=tuple(e.adaptive.reuse)),
        compile_mode=e.compile_mode,
        quant_group_size=e.quant_group_size,
        cache_bucket=e.cache_bucket,
        guidance_weight=e.guidance_weight,
        noise_temperature=e.noise_temperature,
    )


@dataclass(frozen=True)
class RowExports:
    """The exports a table's rows use: the streaming_ft overlay (rows with ``streaming``) and the
    drafter (rows with ``speculative``), or None where no row uses one."""

    streaming_ft: Overlay | None = None
    drafter: DrafterExport | None = None

    @classmethod
    def check(cls, base: Base, streaming_ft: Path | None, drafter: Path | None) -> RowExports:
        """Every export the rows will use, against the base, before any row runs (or data is prepared):
        each is the job's kind, fits the base, records the base's fingerprint and holds finite tensors."""
        overlay = None
        if streaming_ft is not None:
            overlay = base.check_overlay(streaming_ft, arg="streaming_ft").check_values()
        checked = None if drafter is None else base.check_drafter(drafter).check_values()
        return cls(overlay, checked)


def row_engine(
    base: Base,
    switches: Switches,
    cfg: EngineConfig,
    exports: RowExports,
    *,
    device: str | torch.device,
    dtype: str | torch.dtype | None,
) -> Engine:
    """The engine of one row: the base, plus the streaming_ft overlay and the drafter where the row's
    switches use them, in ``dtype`` (``engine_dtype``) on ``device``."""
    return Engine.load(
        base,
        switches,
        cfg,
        streaming_ft=exports.streaming_ft if switches.streaming else None,
        drafter=exports.drafter if switches.speculative else None,
        device=device,
        dtype=dtype,
    )
