"""The ending every training job shares, written once (as the lightning-hydra-template's
``task_wrapper`` is): fit; then rank 0 alone evaluates, reports and exports; the loggers are closed
however the run ends; ``result.json`` comes last. A job's ``run(cfg)`` gives only what differs.

Faults pass through untouched: a preemption signal leaves ``sigterm.ckpt`` and ends the job with
``128 + signal`` and the line to rerun (``jobs.rundir``); a non-finite loss leaves ``last-good.ckpt``
(``jobs.callbacks``); both raise out of ``fit``, so neither reaches the export,
which is written atomically (``flashdrive_train.export``) and only after a finished fit. The finished
training is saved as ``checkpoints/trained.ckpt`` before the evaluation starts: a SIGTERM or crash
there loses no training, and a rerun with ``ckpt_path=<it>`` trains nothing (Lightning finds
``max_steps``/``max_epochs`` reached) and goes straight to the evaluation and the export.
"""

from __future__ import annotations

import logging
import signal
from collections.abc import Callable
from pathlib import Path
from typing import Any

import lightning as L
from lightning.pytorch.utilities.exceptions import SIGTERMException
from omegaconf import DictConfig

from ..export import write_export
from ..report import RESULT, check_finite, write_json
from . import rundir
from .logs import Logged, log_report

log = logging.getLogger(__name__)

TRAINED_CKPT = "trained.ckpt"  # under <run dir>/checkpoints: the finished training, saved before evaluation


class _TrainingRan(L.Callback):
    """Whether this ``fit`` trained at all: a resume from a finished checkpoint skips the loop, and
    ``on_train_start`` with it."""

    ran = False

    def on_train_start(self, trainer: L.Trainer, module: L.LightningModule) -> None:
        self.ran = True


def _preempted(cfg: DictConfig, trainer: L.Trainer) -> rundir.Preempted:
    signum = getattr(trainer, rundir.PREEMPT_SIGNAL, None) or signal.SIGTERM
    saved = getattr(trainer, rundir.PREEMPT_CHECKPOINT, None)
    if signum == signal.SIGUSR1:  # SLURM's warning before the time limit: the step is saved, requeue
        rundir.requeue_slurm_job()
    where = f"at step {trainer.global_step}"
    what = (
        f"{where}, saved as {saved}"
        if saved
        else f"{where} {rundir.where_it_stands(Path(cfg.paths.output_dir))}"
    )
    return rundir.preempted(signum, cfg, what)


def finish_loggers() -> None:
    """Close wandb runs so the next job of a multirun starts its own."""
    try:
        import wandb

        if wandb.run is not None:
            wandb.finish()
    except ImportError:
        pass


def fit_evaluate_export(
    cfg: DictConfig,
    trainer: L.Trainer,
    module: L.LightningModule,
    data: dict[str, Any],
    *,
    job: str,
    evaluate: Callable[[], dict[str, Any]],
    report: Callable[[dict[str, Any], Path], Logged | None],
    write_model: Callable[[Path], None],
    parent: Path | None,
    data_fingerprint: str,
    metadata: dict[str, Any] | None = None,
    undefined_ok: tuple[str, ...] = (),
) -> dict[str, Any]:
    """``trainer.fit(module, **data)`` (resuming from ``cfg.ckpt_path``); on rank 0 then
    ``evaluate()`` -> metrics, ``report(metrics, run_dir)`` (its tables and PNGs, and the metrics, go to
    the loggers: ``logs.log_report``), the export (``write_model(folder)`` plus
    ``metadata.json``: job, step, parent checkpoint, data fingerprint, ``metadata``, the metrics) and
    ``result.json`` (the metrics, step, data fingerprint, export). Other ranks return their step. A
    NaN/inf metric (but those named in ``undefined_ok``) is an error before the report and export."""
    out = Path(cfg.paths.output_dir)
    ran = _TrainingRan()
    trainer.callbacks.append(ran)
    try:
        try:
            with rundir.fitting(trainer):
                trainer.fit(module, **data, ckpt_path=cfg.get("ckpt_path"), weights_only=True)
        except SIGTERMException:  # a preemption signal, the step finished and checkpointed
            raise _preempted(cfg, trainer) from None
        if ran.ran or not cfg.get("ckpt_path"):
            trained = out / "checkpoints" / TRAINED_CKPT
            trainer.save_checkpoint(trained)  # on every rank: a sharded strategy gathers the state
        else:  # resumed from a finished training: that checkpoint is the trained one
            trained = Path(cfg.ckpt_path)
        log.info(
            "%s: training done at step %d, saved as %s; if the evaluation below is cut short, rerun "
            "with ckpt_path=%s: it trains nothing and evaluates and exports",
            job,
            trainer.global_step,
            trained,
            trained,
        )
        if not trainer.is_global_zero:  # rank 0 alone evaluates, reports and exports
            return {"step": trainer.global_step, "global_rank": trainer.global_rank}
        metrics = evaluate()
        check_finite(metrics, f"{job}: the held-out evaluation", undefined_ok)
        log_report(trainer.loggers, metrics, report(metrics, out), trainer.global_step)
        result = {**metrics, "step": trainer.global_step, "data_fingerprint": data_fingerprint}
        meta = {
            "job": job,
            "step": trainer.global_step,
            "parent_checkpoint": None if parent is None else str(parent),
            "data_fingerprint": data_fingerprint,
            **(metadata or {}),
            "eval": metrics,
        }
        result["export"] = str(write_export(out, write_model, train_config=cfg, metadata=meta))
    finally:
        finish_loggers()
    write_json(out / RESULT, result)
    return result
