"""Lightning callbacks for faults: a SIGTERM (cluster preemption) and a non-finite loss.

Both leave a checkpoint a run can resume from with ``ckpt_path=…`` and never touch the export: an
export is written only when a job finishes, atomically (``flashdrive_train.export``).
"""

from __future__ import annotations

import logging
import math
from pathlib import Path

import lightning as L
import torch
from lightning.pytorch.utilities.exceptions import SIGTERMException

log = logging.getLogger(__name__)


class NonFiniteLossError(RuntimeError):
    pass


class CheckpointOnSigterm(L.Callback):
    """On SIGTERM Lightning finishes the current step and raises ``SIGTERMException`` (a clean
    ``SystemExit``); this saves ``<dirpath>/sigterm.ckpt`` first, with the data position and RNG state
    of that step, so ``ckpt_path=<dirpath>/sigterm.ckpt`` continues exactly."""

    def __init__(self, dirpath: str) -> None:
        self.dirpath = Path(dirpath)

    def on_exception(self, trainer: L.Trainer, module: L.LightningModule, exception: BaseException) -> None:
        if not isinstance(exception, SIGTERMException):
            return
        path = self.dirpath / "sigterm.ckpt"
        trainer.save_checkpoint(path)
        log.warning("SIGTERM: saved step %d to %s; resume with ckpt_path=%s", trainer.global_step, path, path)


class StopOnNonFiniteLoss(L.Callback):
    """Stop at the first NaN/inf training loss, before its backward and optimizer step can touch the
    weights: save them as ``<dirpath>/last-good.ckpt`` (the state after the last finite step) and raise
    ``NonFiniteLossError`` naming the step, the loss and that checkpoint."""

    def __init__(self, dirpath: str) -> None:
        self.dirpath = Path(dirpath)

    def on_before_backward(self, trainer: L.Trainer, module: L.LightningModule, loss: torch.Tensor) -> None:
        value = float(loss.detach())
        if math.isfinite(value):
            return
        path = self.dirpath / "last-good.ckpt"
        trainer.save_checkpoint(path)
        raise NonFiniteLossError(
            f"training loss is {value} at step {trainer.global_step}; stopped before applying it. "
            "The weights "
            f"after step {trainer.global_step} are in {path} (resume with ckpt_path={path}, e.g. at a lower "
            "learning rate); the last export, if any, is untouched"
        )
