"""What a run leaves in its loggers (the ``logger`` group: wandb, CSV, any Lightning logger), written
once for every job: the resolved config as hyperparameters when the loggers are built, and at the
report the summary figures, the tables and the PNGs the report wrote beside itself.

wandb gets the figures as its run summary, each table as a ``wandb.Table`` and each PNG as a
``wandb.Image``; the CSV logger gets the figures as a row of ``metrics.csv`` and each table as a CSV
file in its log dir (``hparams.yaml`` holds the config); other loggers get ``log_metrics``.

A logger entry whose ``name`` is null is named from the job and its overrides (Hydra's
``hydra.job.override_dirname``: ``conf/hydra/default.yaml`` leaves paths out), one whose ``group``
is null joins its multirun's group (the sweep dir), so a sweep's runs sit together; inside the group
a job is named by its swept values alone (the settings its jobs share would crowd them out).
"""

from __future__ import annotations

import csv
import hashlib
import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lightning.pytorch.loggers import CSVLogger, Logger, WandbLogger
from omegaconf import DictConfig, OmegaConf

from ..files import atomic_write_text
from ..report import Table
from .rundir import build_object

# wandb shows about this much of a run name; a longer one is cut and ends in a hash of the whole
# name, so two long override lists never share a name
RUN_NAME_MAX = 96
NAME_HASH = 8


@dataclass
class Logged:
    """What a job's report shows besides its figures: tables by key, and the PNGs it wrote by key."""

    tables: dict[str, Table] = field(default_factory=dict)
    images: dict[str, Path] = field(default_factory=dict)


def run_name(job: str, override_dirname: str = "", max_len: int = RUN_NAME_MAX) -> str:
    """``job`` or ``job:<overrides>``; over ``max_len`` characters, cut and ended by a hash of the
    whole name."""
    name = f"{job}:{override_dirname}" if override_dirname else job
    if len(name) <= max_len:
        return name
    digest = hashlib.sha1(name.encode()).hexdigest()[:NAME_HASH]
    return f"{name[: max_len - NAME_HASH - 1]}~{digest}"


def multirun_group(job: str, hydra_cfg: Any) -> str | None:
    """``job/<sweep dir name>`` for a job of a multirun, shared by its jobs; None for a single run."""
    if not str(hydra_cfg.mode).endswith("MULTIRUN"):
        return None
    return f"{job}/{Path(str(hydra_cfg.sweep.dir)).name}"


def swept_keys(sweep_dir: Path) -> set[str] | None:
    """The keys a multirun sweeps (its command line's and ``hydra.sweeper.params``' sweep overrides),
    read from the ``multirun.yaml`` Hydra's sweeper saves in the sweep dir; None where there is none."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    path = Path(sweep_dir) / "multirun.yaml"
    if not path.is_file():
        return None
    saved = OmegaConf.load(path).hydra
    given = [*saved.overrides.task, *(f"{k}={v}" for k, v in (saved.sweeper.get("params") or {}).items())]
    return {o.key_or_group for o in OverridesParser.create().parse_overrides(given) if o.is_sweep_override()}


def _hydra() -> Any | None:
    from hydra.core.hydra_config import HydraConfig

    return HydraConfig.get() if HydraConfig.initialized() else None


def logger_names(job: str, hydra_cfg: Any | None = None) -> dict[str, str | None]:
    """The ``name`` and ``group`` a logger entry left null gets: from the running Hydra job's
    overrides and multirun (``hydra_cfg``, default the running one); the job alone outside Hydra."""
    hydra_cfg = hydra_cfg if hydra_cfg is not None else _hydra()
    if hydra_cfg is None:
        return {"name": run_name(job), "group": None}
    group = multirun_group(job, hydra_cfg)
    swept = swept_keys(Path(str(hydra_cfg.sweep.dir))) if group else None
    if swept:
        own = [o for o in hydra_cfg.overrides.task if o.split("=", 1)[0].lstrip("+~") in swept]
        return {"name": run_name(job, ",".join(own)), "group": group}
    return {"name": run_name(job, str(hydra_cfg.job.override_dirname)), "group": group}


def build_loggers(cfg: DictConfig) -> list[Logger]:
    """The loggers of ``cfg.logger`` (null ``name``/``group`` derived: ``logger_names``), each given
    the resolved config as its hyperparameters."""
    entries = cfg.get("logger") or {}
    derived = logger_names(str(cfg.job)) if entries else {}
    loggers = []
    for entry in entries.values():
        given = {k: v for k, v in derived.items() if k in entry and entry[k] is None and v is not None}
        loggers.append(build_object(entry, **given))
    if loggers:
        hparams = OmegaConf.to_container(cfg, resolve=True)
        for logger in loggers:
            logger.log_hyperparams(hparams)
    return loggers


def summary_figures(metrics: Mapping[str, Any], prefix: str = "") -> dict[str, float]:
    """Every number in nested dicts and lists by dotted path (a list item as ``key.i``), as the sweep
    summary and ``report.value_at`` name them; text, flags and None are left out."""
    out: dict[str, float] = {}
    items = metrics.items() if isinstance(metrics, Mapping) else enumerate(metrics)
    for k, v in items:
        path = f"{prefix}{k}"
        if isinstance(v, (Mapping, list, tuple)):
            out.update(summary_figures(v, f"{path}."))
        elif isinstance(v, (int, float)) and not isinstance(v, bool):
            out[path] = float(v)
    return out


def _safe(key: str) -> str:
    return "".join(c if c.isalnum() or c in "-_." else "_" for c in key)


def write_table_csv(table: Table, path: Path) -> Path:
    text = io.StringIO(newline="")
    writer = csv.writer(text)
    writer.writerow(table.columns)
    writer.writerows(table.rows)
    return atomic_write_text(path, text.getvalue())


def log_report(
    loggers: Sequence[Logger], metrics: Mapping[str, Any], logged: Logged | None = None, step: int = 0
) -> None:
    """A job's report into each logger: ``metrics``' figures (``summary_figures``), the tables and the
    PNGs of ``logged``. An image the report did not write is an error naming it."""
    logged = logged or Logged()
    missing = [f"{k}: {p}" for k, p in logged.images.items() if not Path(p).is_file()]
    if missing:
        raise FileNotFoundError(f"log_report: images the report did not write: {', '.join(missing)}")
    figures = summary_figures(metrics)
    for logger in loggers:
        if isinstance(logger, WandbLogger):
            _to_wandb(logger, figures, logged, step)
        else:
            if figures:
                logger.log_metrics(figures, step)
            if isinstance(logger, CSVLogger):
                folder = Path(logger.log_dir)
                folder.mkdir(parents=True, exist_ok=True)
                for key, table in logged.tables.items():
                    write_table_csv(table, folder / f"{_safe(key)}.csv")
            logger.save()


def _to_wandb(logger: WandbLogger, figures: dict[str, float], logged: Logged, step: int) -> None:
    import wandb

    run = logger.experiment
    # the run summary is what wandb's tables and sweeps compare; NaN (undefined by design) stays out
    run.summary.update({k: v for k, v in figures.items() if math.isfinite(v)})
    media: dict[str, Any] = {
        f"tables/{key}": wandb.Table(columns=list(t.columns), data=[list(r) for r in t.rows])
        for key, t in logged.tables.items()
    }
    media |= {f"images/{key}": wandb.Image(str(path), caption=key) for key, path in logged.images.items()}
    if media:  # under Lightning's own step key, as its WandbLogger logs
        run.log({**media, "trainer/global_step": step})


def close_loggers(loggers: Sequence[Logger], status: str = "success") -> None:
    """Finalize every logger; a wandb one finishes its run, so the next job of a multirun starts its
    own."""
    for logger in loggers:
        logger.finalize(status)
    if any(isinstance(logger, WandbLogger) for logger in loggers):
        import wandb

        if wandb.run is not None:
            wandb.finish()


def record(cfg: DictConfig, metrics: Mapping[str, Any], logged: Logged | None = None) -> None:
    """A job without a Trainer (eval, velocity, prepare, describe) records its config and report in
    its loggers, opened only now: the base or exports it builds on first use run as jobs in this
    process and finish the active wandb run when they end, which would close one opened earlier."""
    loggers = build_loggers(cfg)
    status = "failed"
    try:
        log_report(loggers, metrics, logged)
        status = "success"
    finally:
        close_loggers(loggers, status)
