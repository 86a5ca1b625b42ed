"""``prepare``: clips from ``data.source`` -> a Hugging Face dataset in the folder every job with the
same data and model settings reads (``data.prepared_dir``, or one keyed by those settings); with
``eval_data=synthetic``, the fixed evaluation set too (``data.evalset``), in its own keyed folder."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from ..data.evalset import SYNTHETIC, describe
from ..data.prepare import PrepareSummary, prepare_configured
from ..report import Table, show
from .common import start, to_plain, vla_config
from .logs import Logged, record


def summary_table(title: str, path: Path, summary: PrepareSummary) -> Table:
    table = Table(f"{title} {path}", ["", ""])
    table.add_row("clips kept", str(summary.kept))
    for reason, n in sorted(summary.skipped.items()):
        table.add_row(f"skipped: {reason}", str(n))
    table.add_row("MB on disk", f"{summary.bytes_on_disk / 1e6:.1f}")
    table.add_row("seconds", f"{summary.seconds:.1f}")
    if summary.reused_parts:
        table.add_row("parts reused", str(summary.reused_parts))
    table.add_row("fingerprint", summary.fingerprint)
    return table


def run(cfg: DictConfig) -> dict[str, Any]:
    start(cfg)
    model_cfg = vla_config(cfg)
    # plain mappings, as data.prepare keys its folders by them (data's keys differ by source); start's
    # schema check has refused an eval set that overlaps data's clips, before either is prepared
    data, eval_data = to_plain(cfg.data), to_plain(cfg.get("eval_data")) or {}
    path, summary = prepare_configured(data, model_cfg)
    tables = {"prepared": summary_table("prepared", path, summary)}
    result = {**summary.to_dict(), "prepared_dir": str(path)}
    if eval_data.get("source") == SYNTHETIC:  # held_out: the split of the folder above
        eval_path, eval_summary = prepare_configured(eval_data, model_cfg)
        label = describe(eval_data, eval_summary.kept)
        tables["prepared_eval_set"] = summary_table(f"prepared {label}:", eval_path, eval_summary)
        result["eval_set"] = {**eval_summary.to_dict(), "prepared_dir": str(eval_path), "label": label}
    show(*tables.values())
    record(cfg, result, Logged(tables=tables))
    return result
