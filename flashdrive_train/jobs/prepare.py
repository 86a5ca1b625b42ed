"""``prepare``: clips from ``data.source`` -> a Hugging Face dataset at ``data.prepared_dir``."""

from __future__ import annotations

from typing import Any

from omegaconf import DictConfig

from ..data.prepare import prepare
from ..data.sources import make_source
from ..data.windows import WindowSpec
from ..report import Table, show
from .common import start, to_plain, vla_config


def run(cfg: DictConfig) -> dict[str, Any]:
    start(cfg)
    model_cfg = vla_config(cfg)
    data = to_plain(cfg.data)
    source = make_source(data, model_cfg.window.cameras, WindowSpec.from_config(model_cfg.window))
    summary = prepare(source, data["prepared_dir"], model_cfg, part_size=data["part_size"], strict=data["strict"],
                      num_workers=data.get("prepare_workers", 0))  # fmt: skip
    table = Table(f"prepared {data['prepared_dir']}", ["", ""])
    table.add_row("clips kept", str(summary.kept))
    for reason, n in sorted(summary.skipped.items()):
        table.add_row(f"skipped: {reason}", str(n))
    table.add_row("MB on disk", f"{summary.bytes_on_disk / 1e6:.1f}")
    table.add_row("seconds", f"{summary.seconds:.1f}")
    if summary.reused_parts:
        table.add_row("parts reused", str(summary.reused_parts))
    table.add_row("fingerprint", summary.fingerprint)
    show(table)
    return summary.to_dict()
