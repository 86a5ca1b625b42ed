"""How a training run is going: gradient norm, learning rate and throughput, logged and shown.

``TrainingStats`` logs, every optimizer step, ``train/grad_norm`` (the global L2 norm of the trained
gradients before clipping), and every ``trainer.log_every_n_steps`` steps ``train/samples_per_s`` and
``train/tokens_per_s`` over the steps since its last figure, summed over ranks. They go to the logger
and, with the learning rate and each job's own loss, to the progress bar metrics, which the plain log
line (``PlainTrainingProgress``) prints. A job says what its batch counts by setting
``module.step_counts`` in ``training_step``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import lightning as L
import torch


@dataclass(frozen=True)
class StepCounts:
    """What one training step of this rank consumed: ``samples`` as the job's batch counts them
    (windows, rollouts) and ``tokens`` (the prompt tokens the model read, or trained positions)."""

    samples: int
    tokens: int


def _is_sharded(trainer: L.Trainer) -> bool:
    from lightning.pytorch.strategies import DeepSpeedStrategy, FSDPStrategy

    return isinstance(trainer.strategy, FSDPStrategy | DeepSpeedStrategy)


def grad_norm(params: list[torch.Tensor]) -> torch.Tensor:
    """The global L2 norm of ``params``' gradients (0 without any)."""
    grads = [p.grad for p in params if p.grad is not None]
    if not grads:
        return torch.zeros(())
    return torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads, 2.0)).float(), 2.0)


class TrainingStats(L.Callback):
    def __init__(self) -> None:
        self._since: float | None = None
        self._samples = self._tokens = self._steps = 0

    def on_train_batch_start(self, trainer: L.Trainer, module: L.LightningModule, *args: Any) -> None:
        if self._since is None:
            self._since = time.perf_counter()

    def on_before_optimizer_step(
        self, trainer: L.Trainer, module: L.LightningModule, optimizer: torch.optim.Optimizer
    ) -> None:
        params = [p for g in optimizer.param_groups for p in g["params"]]
        norm = grad_norm(params).to(module.device)
        if _is_sharded(trainer):  # each rank holds a shard of the gradients: add the squares
            norm = trainer.strategy.reduce(norm.square(), reduce_op="sum").sqrt()
        module.log("train/grad_norm", norm, on_step=True, prog_bar=True, batch_size=1)
        # the largest group's: a job may hold a group at 0 (sft's frozen stage); the logger has each
        # group's from LearningRateMonitor
        lr = max(g["lr"] for g in optimizer.param_groups)
        module.log("train/lr", lr, logger=False, prog_bar=True, batch_size=1)

    def on_train_batch_end(self, trainer: L.Trainer, module: L.LightningModule, *args: Any) -> None:
        counts = getattr(module, "step_counts", None)
        if counts is not None:
            self._samples += counts.samples
            self._tokens += counts.tokens
        self._steps += 1
        every = max(1, trainer.log_every_n_steps) * trainer.accumulate_grad_batches
        if self._steps < every or self._since is None:
            return
        totals = torch.tensor([self._samples, self._tokens], dtype=torch.float64, device=module.device)
        totals = trainer.strategy.reduce(totals, reduce_op="sum")  # every rank's share of the batch
        seconds = time.perf_counter() - self._since
        if counts is not None:
            module.log("train/samples_per_s", float(totals[0]) / seconds, prog_bar=True, batch_size=1)
            module.log("train/tokens_per_s", float(totals[1]) / seconds, prog_bar=True, batch_size=1)
        self._since, self._samples, self._tokens, self._steps = time.perf_counter(), 0, 0, 0


def metrics_line(trainer: L.Trainer) -> str:
    """The progress bar metrics as one plain line: ``train/flow 0.123, train/lr 2e-05, ...``."""
    parts = []
    for key, value in trainer.progress_bar_metrics.items():
        v = float(value)
        parts.append(f"{key.removeprefix('train/')} {v:.4g}")
    return ", ".join(parts)
