"""``eval``: the paper's Table 1 on held-out clips, one engine configuration per row.

Every row runs the same clips step by step through the engine (batch 1, as a car would), with the
same flow-matching noise per (clip, step), so rows differ only by their switches. The first
``eval.warmup`` steps of every clip are run but not scored (the first full prefill happens there),
and each row first runs ``eval.warmup_clips`` whole clips unscored, so that compilation happens
there too: a path first taken late in a clip (a longer CoC, a fully accepted draft block) would
otherwise recompile inside a scored step. Latency is per stage, mean over scored steps, of the first
trajectory only (the paper's "latency with 1 trajectory"); the other samples are drawn untimed for
minADE_6. Rows with ``streaming`` use the ``streaming_ft`` expert, as in the paper. On CPU the table
reports latency as speedups against the baseline row of the same run; milliseconds only on a GPU.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from omegaconf import DictConfig

from ..data.datamodule import EvalClips
from ..inference.engine import STAGES, Engine, EngineConfig, Switches, engine_dtype
from ..inference.rows import RowExports, engine_config, row_engine
from ..inference.scoring import add_paired_differences, add_speedups, score_row
from ..model.base import Base
from ..progress import track
from ..report import RESULT, Table, pm, save_figure, show, subplots, write_json, write_markdown
from ..schema import section
from ..schema.sections import EngineSchema, TableEvalSchema
from .base import base_options, checked_base, resolve_base, resolve_job_export
from .common import start, to_plain
from .logs import Logged, record
from .training import build_datamodule, ensure_prepared, eval_set

log = logging.getLogger(__name__)


def report(result: dict[str, Any], out: Path) -> Logged:
    rows, meta = result["rows"], result["meta"]
    gpu, k = meta["device"].startswith("cuda"), meta["num_samples"]
    stages = [*STAGES, "total"]

    def lat(r: dict, s: str) -> str:
        x = f"{r['speedup'][s]:.2f}x"
        return f"{r['latency_s'][s] * 1e3:.1f} ms ({x})" if gpu else x

    base = meta["baseline"]
    # tau: tokens per verify; d: the paired difference from the baseline row over clips
    cols = [*stages, "tok/s", "minADE_1", f"minADE_{k}", f"d minADE_1 vs {base}", "CoC acc", "tau"]
    unit = "ms (speedup)" if gpu else "speedup vs baseline"
    title = (
        f"eval: {meta['windows']} windows of {meta['clips']} clips of the "
        f"{meta.get('eval_set', {}).get('label', 'held-out split')} in {meta.get('dtype', 'float32')}, "
        f"latency {unit} per stage "
        f"(1 trajectory, {meta['warmup']} warm-up steps per clip excluded); minADE: mean of per-clip means "
        "± standard error over clips"
    )
    table = Table(title, ["row", *cols])
    for name, r in rows.items():
        tps = f"{r['decode_tokens_per_s']:.0f}" if gpu else f"{r['speedup']['decode_tokens_per_s']:.2f}x"
        vals = [lat(r, s) for s in stages] + [
            tps,
            pm(r["minade_1"], r["minade_1_se"]),
            pm(r[f"minade_{k}"], r[f"minade_{k}_se"]),
            "-"
            if name == base
            else pm(r["vs_baseline"]["minade_1"]["diff"], r["vs_baseline"]["minade_1"]["se"], "+"),
            f"{r['coc_token_accuracy']:.3f}",
            "-" if r["tau"] is None else f"{r['tau']:.2f}",
        ]
        table.add_row(name, *vals)
    show(table, min_width=150)  # a narrow terminal would truncate the figures
    write_markdown(out / "eval_table.md", title, table.markdown())
    write_json(out / "eval_table.json", result)
    png = latency_chart(rows, gpu, out / "latency.png")
    return Logged(tables={"eval_table": table}, images={"latency": png})


def latency_chart(rows: dict[str, dict[str, Any]], gpu: bool, path: Path) -> Path:
    """Stacked per-stage latency per row: milliseconds on a GPU, fractions of the baseline total on CPU."""
    names = list(rows)
    base_total = rows[names[0]]["latency_s"]["total"]
    fig, ax = subplots(figsize=(8, 0.5 * len(names) + 1.5))
    left = [0.0] * len(names)
    for s in STAGES:
        vals = [rows[n]["latency_s"][s] * (1e3 if gpu else 1 / base_total) for n in names]
        ax.barh(names, vals, left=left, label=s)
        left = [a + b for a, b in zip(left, vals, strict=True)]
    ax.invert_yaxis()
    ax.set_xlabel(
        "latency per step (ms)" if gpu else f"latency per step, fraction of '{names[0]}' total (CPU)"
    )
    ax.legend(loc="lower right")
    return save_figure(fig, path)


@dataclass(frozen=True)
class RowSetup:
    """What every row of a table (``eval``'s, ``closed_loop``'s) runs on, set up before any row: the
    rows' switches, the checked base and exports, the prepared held-out set, the device and the
    engine's dtype."""

    rows: dict[str, Switches]
    base: Base
    exports: RowExports
    prep: dict[str, Any]  # ensure_prepared's record of the prepared data
    held_out_set: EvalClips
    device: torch.device
    dtype: torch.dtype  # engine.dtype (``engine_dtype``; auto falls back to model.dtype off CUDA)

    def engine(self, switches: Switches, ecfg: EngineConfig) -> Engine:
        """The engine of one row (``inference.rows.row_engine``)."""
        return row_engine(self.base, switches, ecfg, self.exports, device=self.device, dtype=self.dtype)

    def export_paths(self) -> dict[str, str | None]:
        """The exports' folders, as the result's meta records them."""
        ft, drafter = self.exports.streaming_ft, self.exports.drafter
        return {
            "streaming_ft": str(ft.path) if ft else None,
            "drafter": str(drafter.path) if drafter else None,
        }


def setup_rows(cfg: DictConfig, job: str) -> RowSetup:
    """The rows of ``cfg.rows``, then the base and every export a row will use, checked before data is
    prepared or a weight is read, then the prepared held-out set (``eval_set``) and the device."""
    rows = {name: Switches.parse(to_plain(sw) or {}) for name, sw in to_plain(cfg.rows).items()}
    base = checked_base(cfg, resolve_base(cfg))  # before data or weights
    ft_dir = resolve_job_export(cfg, "streaming_ft") if any(s.streaming for s in rows.values()) else None
    drafter_dir = resolve_job_export(cfg, "drafter") if any(s.speculative for s in rows.values()) else None
    exports = RowExports.check(base, ft_dir, drafter_dir)
    prepared_dir, prep = ensure_prepared(cfg, base.vla_config)
    dm = build_datamodule(cfg, prepared_dir, base.vla_config, collate=None)
    held_out_set = eval_set(cfg, base.vla_config, dm)
    device = torch.device(
        cfg.device if cfg.device != "auto" else ("cuda" if torch.cuda.is_available() else "cpu")
    )
    dtype = engine_dtype(cfg.engine.dtype, device, base_options(cfg)["dtype"])
    return RowSetup(rows, base, exports, prep, held_out_set, device, dtype)


def run(cfg: DictConfig) -> dict[str, Any]:
    out = start(cfg)
    setup = setup_rows(cfg, "eval")
    model_cfg, held_out_set, device = setup.base.vla_config, setup.held_out_set, setup.device
    ev = section(cfg, "eval", TableEvalSchema)
    clips = held_out_set.clips(ev.steps, ev.max_clips)
    g = torch.Generator().manual_seed(cfg.seed)
    n_waypoints = model_cfg.action_space.n_waypoints
    noise = torch.randn(len(clips), ev.steps, ev.num_samples, n_waypoints, 2, generator=g)
    ecfg = engine_config(section(cfg, "engine", EngineSchema), ev.max_new_tokens)
    rows = {}
    for name, sw in track(setup.rows.items(), "eval: rows", unit="rows"):
        log.info("eval: row %s (%s)", name, sw.label())
        engine = setup.engine(sw, ecfg)
        rows[name] = score_row(engine, clips, noise, ev.warmup, ev.warmup_clips, name=name)
    add_speedups(rows, next(iter(rows)))
    add_paired_differences(rows, next(iter(rows)))
    # one figure per clip and row: a file of their own, not figures in every logger's summary
    write_json(out / "eval_clip_means.json", {name: r.pop("clip_means") for name, r in rows.items()})
    result = {
        "rows": rows,
        "meta": {
            "device": str(device) if device.type == "cpu" else f"cuda ({torch.cuda.get_device_name(device)})",
            "dtype": str(next(engine.model.parameters()).dtype).removeprefix("torch."),  # engine.dtype
            "baseline": next(iter(rows)),
            "clips": len(clips),
            "windows": rows[next(iter(rows))]["windows"],
            "warmup": ev.warmup,
            "num_samples": ev.num_samples,
            "aggregation": "mean of per-clip means",
            "latency": "per stage, mean over scored steps, first trajectory only",
            "base": str(setup.base.path),
            **setup.export_paths(),
            "data_fingerprint": setup.prep["fingerprint"],
            "eval_set": held_out_set.info(),
        },
    }
    record(cfg, result, report(result, out))  # the config, figures, table and PNG into the loggers
    write_json(out / RESULT, result)
    return result
