"""Lightning callbacks for checkpoints, faults and resumes: periodic checkpoints with retention, a
preemption signal (SIGTERM, SIGUSR1, Ctrl-C), a non-finite loss, a stop at ``max_steps`` in the middle
of an epoch, and a resume with other run-defining settings.

The first two leave a checkpoint a run can resume from with ``ckpt_path=…`` and never touch the
export: an export is written only when a job finishes, atomically (``flashdrive_train.export``).
"""

from __future__ import annotations

import copy
import logging
import math
from pathlib import Path
from typing import Any

import lightning as L
import torch
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.utilities.exceptions import SIGTERMException

from . import rundir

log = logging.getLogger(__name__)

LAST_GOOD = "last-good.ckpt"


class NonFiniteLossError(RuntimeError):
    pass


class PeriodicCheckpoint(ModelCheckpoint):
    """``<dirpath>/step<N>.ckpt`` every ``every_n_train_steps`` steps, of which the newest ``keep`` stay
    (``-1``: all; ``0``: none), and ``last.ckpt``. Retention is Lightning's top-k with the step as the
    score, so it deletes only the periodic files this callback wrote (in this run dir, as recorded in
    the checkpoint it resumed from), never the checkpoint resumed from, nor ``last.ckpt``,
    ``sigterm.ckpt``, ``last-good.ckpt``, ``trained.ckpt`` or a best-metric checkpoint (the drafter's
    ``best-tau.ckpt``), which other callbacks own. Configured as ``callbacks.checkpoint``."""

    def __init__(
        self,
        dirpath: str,
        keep: int,
        every_n_train_steps: int,
        filename: str = "step{step:07d}",
        save_last: bool = True,
    ) -> None:
        if isinstance(keep, bool) or not isinstance(keep, int) or keep < -1:
            raise ValueError(f"callbacks.checkpoint.keep={keep!r}: expected an int >= -1 (-1: keep all)")
        super().__init__(
            dirpath=dirpath,
            filename=filename,
            auto_insert_metric_name=False,
            save_last=save_last,
            every_n_train_steps=every_n_train_steps,
            save_top_k=keep,
            monitor="step",  # always among Lightning's monitor candidates: the newest are the "top" k
            mode="max",
        )


class CheckpointOnSigterm(L.Callback):
    """On a preemption signal (SIGTERM; SIGINT and SIGUSR1 too, through ``rundir.handle_preemption``)
    Lightning finishes the current step and raises ``SIGTERMException``; this saves
    ``<dirpath>/sigterm.ckpt`` first, with the data position and RNG state of that step, which a rerun
    in the same run dir resumes from (``rundir.claim_run_dir``), and for a SIGUSR1 under SLURM
    requeues the job. ``jobs.runner`` then ends the job with ``128 + signal`` and the rerun line."""

    def __init__(self, dirpath: str) -> None:
        self.dirpath = Path(dirpath)

    def on_exception(self, trainer: L.Trainer, module: L.LightningModule, exception: BaseException) -> None:
        if not isinstance(exception, SIGTERMException):
            return
        path = self.dirpath / "sigterm.ckpt"
        trainer.save_checkpoint(path)
        setattr(trainer, rundir.PREEMPT_CHECKPOINT, path)


class SameRunSettings(L.Callback):
    """Checkpoints record the run-defining settings (``rundir.RUN_KEYS``) and the world size they were
    trained with; a resume from one whose settings differ from this run's is refused, naming each,
    unless ``resume_allow_changes`` lists them. ``rundir.claim_run_dir`` checks the same against the
    run's config.yaml before any work; this also covers a checkpoint moved away from its run."""

    KEY = "run_settings"

    def __init__(self, cfg: Any) -> None:
        self.settings = rundir.run_settings(cfg)
        self.allowed = [str(a) for a in (cfg.get(rundir.ALLOW_CHANGES) or [])]

    def _now(self, trainer: L.Trainer) -> dict[str, Any]:
        return {**self.settings, "world_size": trainer.world_size}

    def on_save_checkpoint(self, trainer: L.Trainer, module: L.LightningModule, checkpoint: dict) -> None:
        checkpoint[self.KEY] = self._now(trainer)

    def on_load_checkpoint(self, trainer: L.Trainer, module: L.LightningModule, checkpoint: dict) -> None:
        before = checkpoint.get(self.KEY)
        if before is None:  # saved before checkpoints recorded their settings
            return
        world = {"trainer", "trainer.devices", "trainer.num_nodes"} & set(self.allowed)
        allowed = [*self.allowed, *(["world_size"] if world else [])]
        diff = rundir.changed_settings(before, self._now(trainer), allowed)
        if diff:
            keys = ",".join(d.split(":")[0] for d in diff)
            raise rundir.RunDirError(
                f"ckpt_path={trainer.ckpt_path}: not an exact resume: these settings differ from the "
                f"checkpoint's run: {'; '.join(diff)}. Run with its settings, or continue anyway (not an "
                f"exact resume) with {rundir.ALLOW_CHANGES}=[{keys}]"
            )


class ResumeMidEpoch(L.Callback):
    """Makes a resume continue exactly where the checkpoint was taken; Lightning (2.x) gets two cases
    wrong, and this fixes the loop state such checkpoints record:

    - a run that stops at ``max_steps`` (or early) in the middle of an epoch is, to Lightning, at the
      end of that epoch: the checkpoint saved then (``last.ckpt`` at train end, ``jobs.runner``'s
      trained checkpoint) counts the epoch as done, so a resume to a larger ``max_steps`` would start
      the next epoch's data and skip the rest of this one. Its epoch is put back in progress, so the
      resume continues at the batch after the last trained one (where the loader's own position,
      ``data.datamodule.ResumableLoader``, already points);
    - a checkpoint saved after a training batch that a validation follows (a periodic checkpoint at a
      ``val_check_interval`` step) resumes past that validation without running it, so its metrics
      and a best-metric checkpoint (the drafter's best τ) would be missing. It is recorded as a
      validation just started, which the resume runs in full before training on.

    Checkpoints saved at any other time are left as they are."""

    def on_save_checkpoint(self, trainer: L.Trainer, module: L.LightningModule, checkpoint: dict) -> None:
        fit = trainer.fit_loop
        loops = checkpoint["loops"]["fit_loop"]
        batch = fit.epoch_loop.batch_progress.current
        ended = fit.epoch_progress.current.processed == fit.epoch_progress.current.started
        if ended and 0 < batch.completed < trainer.num_training_batches:
            progress = loops["epoch_progress"]
            for part in ("current", "total"):
                p = progress[part]
                p["processed"] = p["completed"] = p["started"] - 1
            checkpoint["epoch"] = progress["current"]["completed"]
        # between a batch's on_train_batch_end (processed, not completed) and the validation after it;
        # _should_check_val_fx is the decision Lightning takes right after this hook
        after_batch = trainer.training and batch.processed == batch.completed + 1
        if after_batch and fit.epoch_loop._should_check_val_fx(fit._data_fetcher):
            val = loops["epoch_loop.val_loop.batch_progress"]
            done = val["total"]["completed"]
            val["total"].update(ready=done + 1, started=done + 1, processed=done)
            val["current"].update(ready=1, started=1, processed=0, completed=0)


class OptimizerSettingsFromConfig(L.Callback):
    """On a resume the optimizer's settings (learning rate, weight decay, betas, …) and the LR
    schedule's base rates come from this run's config, its state (moments, step counts) from the
    checkpoint; Lightning alone would restore the old settings too, so resuming from
    ``last-good.ckpt`` "at a lower learning rate" would rerun the rate that blew up. The same config
    restores the same values, so an exact resume stays exact."""

    def on_fit_start(self, trainer: L.Trainer, module: L.LightningModule) -> None:
        # after configure_optimizers, before the checkpoint's optimizer state is loaded
        self._groups = [copy.deepcopy([_settings(g) for g in o.param_groups]) for o in trainer.optimizers]
        self._base_lrs = [list(getattr(c.scheduler, "base_lrs", [])) for c in trainer.lr_scheduler_configs]

    def on_train_start(self, trainer: L.Trainer, module: L.LightningModule) -> None:
        for optimizer, groups in zip(trainer.optimizers, self._groups, strict=True):
            for group, settings in zip(optimizer.param_groups, groups, strict=True):
                group.update(copy.deepcopy(settings))
        for config, base_lrs in zip(trainer.lr_scheduler_configs, self._base_lrs, strict=True):
            sched = config.scheduler
            if base_lrs:
                sched.base_lrs = list(base_lrs)
            if isinstance(sched, torch.optim.lr_scheduler.LambdaLR):  # the rate of the step resumed at
                lrs = [b * f(sched.last_epoch) for b, f in zip(sched.base_lrs, sched.lr_lambdas, strict=True)]
                for group, lr in zip(sched.optimizer.param_groups, lrs, strict=True):
                    group["lr"] = lr
                sched._last_lr = lrs


def _settings(group: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in group.items() if k != "params"}


def _host_copy(obj: Any, shared: set[int]) -> Any:
    """``obj`` with every tensor copied to the CPU, except those whose storage is in ``shared`` (frozen
    parameters: they cannot change, so a reference is as good as a copy and costs no memory)."""
    if isinstance(obj, torch.Tensor):
        return obj.detach() if obj.data_ptr() in shared else obj.detach().to("cpu", copy=True)
    if isinstance(obj, dict):
        return type(obj)((k, _host_copy(v, shared)) for k, v in obj.items())
    if isinstance(obj, list | tuple):
        return type(obj)(_host_copy(v, shared) for v in obj)
    return copy.deepcopy(obj)


def _trainable(module: L.LightningModule) -> list[torch.Tensor]:
    # under FSDP a rank's views of parameters outside its shard are empty
    return [p for p in module.parameters() if p.requires_grad and p.numel()]


def _on_any_rank(trainer: L.Trainer, bad: bool) -> bool:
    """Whether ``bad`` holds on any rank: every rank stops together, or the others would wait at the
    next collective for one that stopped alone."""
    return bool(trainer.strategy.reduce_boolean_decision(bad, all=False))


class StopOnNonFiniteLoss(L.Callback):
    """Stop at the first NaN/inf training loss (before its backward) or non-finite trained weight (after
    an update), and keep as ``<dirpath>/last-good.ckpt`` the last *good* state: the latest one whose
    weights were finite and gave a finite loss, with its optimizer, scheduler, loop and data state, so
    ``ckpt_path=<it>`` (e.g. at a lower learning rate) continues from there.

    A non-finite loss at step g condemns the weights it was computed from, those after g updates (a
    finite loss with a huge learning rate gives finite weights of 1e30 whose next loss is inf): the
    state saved is the one after g - 1 updates, whose loss at step g - 1 was finite. To have it, the
    state after each update is held on the CPU until the next step's loss shows it good (one copy
    of the trained parameters and of the optimizer state; frozen parameters are referenced, not
    copied, as they cannot change). ``keep_last_good=False`` skips the copy (for models whose trained
    part and optimizer state do not fit twice in host memory): the run still stops, but writes no
    ``last-good.ckpt``; resume from a periodic checkpoint then. The checkpoint's ``last_good`` entry
    and the error name the step it holds and the step that failed."""

    def __init__(self, dirpath: str, keep_last_good: bool = True) -> None:
        self.dirpath = Path(dirpath)
        self.keep_last_good = keep_last_good
        self._pending: dict | None = None  # the state after the last update, not yet shown good
        self._good: dict | None = None  # the latest state shown good

    def _snapshot(self, trainer: L.Trainer, module: L.LightningModule) -> dict | None:
        if not self.keep_last_good:
            return None
        frozen = {p.data_ptr() for p in module.parameters() if not p.requires_grad}
        return _host_copy(trainer._checkpoint_connector.dump_checkpoint(weights_only=False), frozen)

    def on_train_start(self, trainer: L.Trainer, module: L.LightningModule) -> None:
        self._pending, self._good = self._snapshot(trainer, module), None

    def on_before_backward(self, trainer: L.Trainer, module: L.LightningModule, loss: torch.Tensor) -> None:
        value = float(loss.detach())
        if _on_any_rank(trainer, not math.isfinite(value)):
            step = trainer.global_step
            what = (
                f"training loss is {value}"
                if trainer.world_size == 1
                else f"a rank's training loss is non-finite (this rank's: {value})"
            )
            self._stop(trainer, f"{what} at step {step}; stopped before its update")

    def on_before_optimizer_step(self, trainer: L.Trainer, module: L.LightningModule, optimizer) -> None:
        # every loss of this step was finite: the weights it started from are good
        if self._pending is not None and self._pending["global_step"] == trainer.global_step:
            self._good = self._pending

    def on_train_batch_end(self, trainer: L.Trainer, module: L.LightningModule, *args: Any) -> None:
        params = _trainable(module)
        bad = bool(params) and not bool(
            torch.stack(torch._foreach_norm(params, float("inf"))).isfinite().all()
        )
        if _on_any_rank(trainer, bad):  # a sharded strategy holds a shard of the weights on each rank
            step = trainer.global_step - 1
            self._stop(trainer, f"trained weights are non-finite after step {step}'s update; stopped")
        self._pending = self._snapshot(trainer, module)

    def _stop(self, trainer: L.Trainer, what: str) -> None:
        path = self.dirpath / LAST_GOOD
        if self._good is None:
            kept = (
                "last-good.ckpt is off (keep_last_good=false): resume from a periodic checkpoint"
                if not self.keep_last_good
                else "no state of this run gave a finite loss, so no last-good.ckpt was written "
                "(resume from the checkpoint this run started from, if any)"
            )
        else:
            step = self._good["global_step"]
            self._good["last_good"] = {"step": step, "failed_at_step": trainer.global_step, "reason": what}
            trainer.strategy.save_checkpoint(self._good, path)
            kept = (
                f"the last good state, after step {step} (the weights its finite loss was computed "
                f"from, with that step's optimizer state), is in {path} (resume with ckpt_path={path}, "
                "e.g. at a lower learning rate)"
            )
        raise NonFiniteLossError(f"{what}. {kept}; the last export, if any, is untouched")


class PlainTrainingProgress(L.Callback):
    """Training steps as ``progress``' plain lines, for a log file (SLURM, ``nohup``, CI): a rich bar
    there shows nothing until the run ends and tqdm writes carriage returns. ``build_trainer`` puts
    this in place of the progress bar when the console is not a terminal."""

    def __init__(self) -> None:
        self._session: Any = None
        self._advance: Any = None
        self._step = 0

    def on_train_start(self, trainer: L.Trainer, module: L.LightningModule) -> None:
        from ..progress import counting
        from .train_stats import metrics_line

        total = trainer.max_steps - trainer.global_step if trainer.max_steps > 0 else None
        self._session = counting("train", total, unit="steps", note=lambda: metrics_line(trainer))
        self._advance, self._step = self._session.__enter__(), trainer.global_step

    def on_train_batch_end(self, trainer: L.Trainer, module: L.LightningModule, *args: Any) -> None:
        if self._advance is not None and trainer.global_step > self._step:
            self._advance(trainer.global_step - self._step)
            self._step = trainer.global_step

    def on_train_end(self, trainer: L.Trainer, module: L.LightningModule) -> None:
        self._close()

    def on_exception(self, trainer: L.Trainer, module: L.LightningModule, exception: BaseException) -> None:
        if self._session is not None:  # not a done line: say where it stopped
            self._session.__exit__(type(exception), exception, exception.__traceback__)
            self._session = self._advance = None
            total = f" of {trainer.max_steps}" if trainer.max_steps > 0 else ""
            why = "preempted" if isinstance(exception, SIGTERMException) else type(exception).__name__
            log.warning("train: stopped at step %d%s (%s)", trainer.global_step, total, why)

    def _close(self) -> None:
        if self._session is not None:
            self._session.__exit__(None, None, None)
        self._session = self._advance = None
