"""The evaluation set every held-out report scores: ``cfg.eval_data`` (``conf/eval_data/``).

``eval_data.source=synthetic``: a fixed set of clips of the training world (``data.world``) from a
seed range of its own, prepared like ``data`` (``prepare.prepare_configured``: a folder keyed by its
settings, reused by every later job). It must not overlap the training clips' seeds.
``eval_data.source=held_out``: the clips ``data.val_fraction`` holds out of ``data`` (what every
report scored before; the set of ``data=physical_ai_av`` runs).

The rules here are plain Python (no torch), so the schema checks them before a job starts; the clips
themselves come from ``jobs.training.eval_set``.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from ..choices import EVAL_DATA_HELD_OUT, EVAL_DATA_SOURCES, EVAL_DATA_SYNTHETIC

SYNTHETIC, HELD_OUT, SOURCES = EVAL_DATA_SYNTHETIC, EVAL_DATA_HELD_OUT, EVAL_DATA_SOURCES


def seed_range(cfg: Mapping[str, Any]) -> tuple[int, int]:
    """``[seed, seed + num_clips)``: the seeds of a synthetic source's clips (clip i is seed + i)."""
    return int(cfg["seed"]), int(cfg["seed"]) + int(cfg["num_clips"])


def eval_data_errors(data: Mapping[str, Any], eval_data: Mapping[str, Any]) -> list[str]:
    """What is wrong with ``eval_data`` beside ``data`` (empty: nothing): a synthetic set for a
    source that is not the synthetic world, or a seed range that overlaps the training clips'."""
    if eval_data.get("source") != SYNTHETIC:
        return []
    if data.get("source") != SYNTHETIC:
        return [
            f"eval_data.source=synthetic scores clips of the synthetic world, but data.source="
            f"{data.get('source')}: pick eval_data=held_out (the held-out split of data)"
        ]
    numbers = [data.get("seed"), data.get("num_clips"), eval_data.get("seed"), eval_data.get("num_clips")]
    if not all(isinstance(x, int) and not isinstance(x, bool) for x in numbers):
        return []  # a type error, reported by the schema's own checks
    (a, b), (c, d) = seed_range(eval_data), seed_range(data)
    if a < d and c < b:
        below = f" (or to {c - (b - a)} or below)" if c - (b - a) >= 0 else ""
        return [
            f"eval_data seeds [{a}, {b}) (eval_data.seed={a}, eval_data.num_clips={b - a}) overlap the "
            f"training clips' seeds [{c}, {d}) (data.seed={c}, data.num_clips={d - c}): the evaluation "
            f"set must be clips no job trains on; move eval_data.seed to {d} or above{below}"
        ]
    return []


def check_eval_data(data: Mapping[str, Any], eval_data: Mapping[str, Any]) -> None:
    """Raise ``ValueError`` with ``eval_data_errors``' message, if any."""
    errors = eval_data_errors(data, eval_data)
    if errors:
        raise ValueError("; ".join(errors))


def describe(eval_data: Mapping[str, Any], size: int, of: int | None = None) -> str:
    """The set a report scored, in words: ``eval set synthetic seed 1000000 x 128 clips``, or
    ``held-out split of data (19 of 192 clips)``; ``size``: the set's clips, ``of``: data's (held_out)."""
    if eval_data.get("source") == SYNTHETIC:
        return f"eval set synthetic seed {int(eval_data['seed'])} x {size} clips"
    return f"held-out split of data ({size} of {of} clips)" if of is not None else "held-out split of data"
