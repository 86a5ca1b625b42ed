"""A Hydra callback that ends every multirun with one table of its jobs' results.

Each job of a sweep writes ``result.json`` in its own run dir (``<sweep dir>/<job num>/``). When the
sweep ends, this collects them with each job's overrides and writes ``summary.md`` and
``summary.json`` in the sweep dir, and prints the table. The columns are the swept keys followed by
the job's ``summary_metrics`` (dotted paths into its result.json); a job that failed shows as such.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

from hydra.experimental.callback import Callback
from omegaconf import DictConfig, OmegaConf

from .files import atomic_write_text
from .report import RESULT, Table, value_at, write_json

log = logging.getLogger(__name__)


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return "-" if v is None else str(v)


def summarize(sweep_dir: Path, metrics: list[str]) -> dict[str, Any]:
    """Rows (one per job dir holding ``.hydra/overrides.yaml``), ordered by job number."""
    jobs = sorted(
        (p for p in sweep_dir.iterdir() if (p / ".hydra" / "overrides.yaml").is_file()),
        key=lambda p: (not p.name.isdigit(), int(p.name) if p.name.isdigit() else p.name),
    )
    rows, swept = [], []
    for job in jobs:
        overrides = dict(
            o.split("=", 1) for o in OmegaConf.load(job / ".hydra" / "overrides.yaml") if "=" in o
        )
        result_path = job / RESULT
        result = json.loads(result_path.read_text()) if result_path.is_file() else None
        rows.append(
            {
                "job": job.name,
                "overrides": overrides,
                "metrics": {m: value_at(result, m) for m in metrics} if result else None,
            }
        )
        swept += [k for k in overrides if k not in swept]
    # a key is "swept" if its value differs between jobs; the rest is the sweep's common setting
    swept = [k for k in swept if len({r["overrides"].get(k) for r in rows}) > 1] or swept
    return {"sweep_dir": str(sweep_dir), "swept": swept, "metrics": metrics, "rows": rows}


def markdown(summary: dict[str, Any]) -> str:
    cols = ["job", *summary["swept"], *summary["metrics"]]
    table = Table("sweep summary", cols, left=len(cols))
    for r in summary["rows"]:
        cells = [r["job"], *(r["overrides"].get(k, "-") for k in summary["swept"])]
        cells += (
            [_fmt(r["metrics"][m]) for m in summary["metrics"]]
            if r["metrics"]
            else ["failed"] * len(summary["metrics"])
        )
        table.add_row(*cells)
    return table.markdown() + "\n"


class SweepSummary(Callback):
    def on_multirun_end(self, config: DictConfig, **kwargs: Any) -> None:
        sweep_dir = Path(config.hydra.sweep.dir)
        if not sweep_dir.is_dir():
            return
        metrics = list(OmegaConf.to_container(config.get("summary_metrics") or [], resolve=True))
        summary = summarize(sweep_dir, metrics)
        md = markdown(summary)
        atomic_write_text(sweep_dir / "summary.md", md)
        write_json(sweep_dir / "summary.json", summary)
        print(f"\nsweep summary ({sweep_dir / 'summary.md'}):\n{md}", flush=True)
