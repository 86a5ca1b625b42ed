"""Lightning plumbing every training job shares: data, trainer, loggers, callbacks, precision, resume."""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import lightning as L
import rich
import torch
from lightning.pytorch.callbacks import LearningRateMonitor, ProgressBar
from omegaconf import DictConfig

from ..ckpt_check import JOB_KEY
from ..data.datamodule import DrivingDataModule, EvalClips, RolloutDataset
from ..data.evalset import SYNTHETIC, check_eval_data, describe
from ..data.prepare import PreparedClips, load_prepared, prepare_configured
from ..data.windows import WindowSpec
from ..model.config import VLAConfig
from ..model.text import RMSNorm
from .callbacks import (
    OptimizerSettingsFromConfig,
    PlainTrainingProgress,
    ResumeMidEpoch,
    SameRunSettings,
)
from .common import to_plain
from .logs import build_loggers
from .rundir import build_object
from .sharding import register_strategies
from .train_stats import TrainingStats

log = logging.getLogger(__name__)


def ensure_prepared(cfg: DictConfig, model_cfg: VLAConfig) -> tuple[Path, dict[str, Any]]:
    """Prepare ``cfg.data`` unless an identical prepare already did (``data.prepare.prepare_configured``)."""
    path, summary = prepare_configured(to_plain(cfg.data), model_cfg)
    return path, summary.to_dict()


def eval_set(cfg: DictConfig, model_cfg: VLAConfig, dm: DrivingDataModule) -> EvalClips:
    """The clips every held-out report scores (``cfg.eval_data``, ``data.evalset``): the fixed
    synthetic set, prepared like ``cfg.data`` (by ``prepare_configured``, into a folder keyed by its
    settings, so the first job prepares it and every later one reuses it), or ``dm``'s held-out
    split. Refuses a synthetic set whose seeds overlap the training clips'."""
    data, eval_data = to_plain(cfg.data), to_plain(cfg.eval_data)
    check_eval_data(data, eval_data)
    if eval_data.get("source") != SYNTHETIC:
        return dm.held_out()
    path, summary = prepare_configured(eval_data, model_cfg)
    ds, recorded = load_prepared(path, cameras=model_cfg.window.cameras)
    clips = PreparedClips(ds, recorded)  # checks the content against summary.json
    dataset = RolloutDataset(clips, WindowSpec.from_config(model_cfg.window))
    label = describe(eval_data, len(clips))
    return EvalClips(dataset, range(len(clips)), label, path, summary.fingerprint)


def build_datamodule(
    cfg: DictConfig,
    prepared_dir: Path,
    model_cfg: VLAConfig,
    collate: Callable,
    l_range: tuple[int, int] = (1, 1),
) -> DrivingDataModule:
    """The job's DataModule from ``cfg.data`` (batch size, per-clip cap, split) and ``cfg.seed``."""
    data = to_plain(cfg.data)
    return DrivingDataModule(
        prepared_dir,
        model_cfg,
        collate,
        batch_size=data["batch_size"],
        l_range=tuple(l_range),
        per_clip_cap=data.get("per_clip_cap"),
        val_fraction=data["val_fraction"],
        seed=cfg.seed,
        num_workers=data["num_workers"],
        record_samples=data.get("record_samples"),
    )


def resolve_precision(trainer_cfg: dict[str, Any]) -> str:
    p = trainer_cfg.get("precision", "auto")
    if p != "auto":
        return p
    gpu = trainer_cfg.get("accelerator", "auto") in ("auto", "gpu", "cuda") and torch.cuda.is_available()
    return "bf16-mixed" if gpu else "32-true"


class RecordJob(L.Callback):
    """Names the job in every checkpoint (``ckpt_check.JOB_KEY``), so a resume by another job is
    refused naming both before it builds anything."""

    def __init__(self, job: str):
        self.job = job

    def on_save_checkpoint(self, trainer: L.Trainer, module: L.LightningModule, checkpoint: dict) -> None:
        checkpoint[JOB_KEY] = self.job


def build_trainer(cfg: DictConfig, callbacks: Sequence[L.Callback] = ()) -> L.Trainer:
    loggers = build_loggers(cfg)  # given the resolved config as hyperparameters
    cbs = [build_object(c) for c in (cfg.get("callbacks") or {}).values()]
    if not loggers:  # Lightning refuses an LR monitor without a logger
        cbs = [c for c in cbs if not isinstance(c, LearningRateMonitor)]
    kwargs = to_plain(cfg.trainer)
    kwargs["precision"] = resolve_precision(kwargs)
    if kwargs.get("fast_dev_run") and loggers:
        log.warning(
            "trainer.fast_dev_run (debug=fdr) records nothing: Lightning swaps the %s logger for a dummy; "
            "for a short logged run use trainer.max_steps=N instead",
            "/".join(type(lg).__name__ for lg in loggers),
        )
    if not rich.get_console().is_terminal and any(isinstance(c, ProgressBar) for c in cbs):
        # a log file: plain lines of steps instead of a bar that draws nothing until the end
        cbs = [c for c in cbs if not isinstance(c, ProgressBar)] + [PlainTrainingProgress()]
        kwargs["enable_progress_bar"] = False
    kwargs["plugins"] = [*(kwargs.get("plugins") or []), *trainer_plugins()]
    register_strategies()
    # whatever the callbacks group says: how a resume restores is not an option
    return L.Trainer(
        **kwargs,
        # TrainingStats first: its figures are logged before a progress line prints them
        callbacks=[
            TrainingStats(),
            *cbs,
            *callbacks,
            ResumeMidEpoch(),
            OptimizerSettingsFromConfig(),
            SameRunSettings(cfg),
            RecordJob(cfg.job),
        ],
        logger=loggers or False,
        default_root_dir=cfg.paths.output_dir,
    )


def trainer_plugins() -> list[Any]:
    """Checkpoints written whole or not at all, beside their final name (``AtomicCheckpointIO``); under
    SLURM, Lightning's SLURM environment (ranks, nodes, addresses from srun) with its requeue left to
    ``jobs.rundir``: Lightning's own saves from inside the signal handler, wherever the step is, and
    trains on, where ours stops at the end of the step, checkpoints it and requeues."""
    from lightning.fabric.plugins.environments import SLURMEnvironment

    from .checkpoint_io import AtomicCheckpointIO

    plugins: list[Any] = [AtomicCheckpointIO()]
    if SLURMEnvironment.detect():
        plugins.append(SLURMEnvironment(auto_requeue=False))
    return plugins


# Modules whose parameters are gains/shifts of a normalisation: decaying a gain towards 0 fights the
# scale the norm exists to set. Decided by module type, not by name: the action encoder's RMSNorms
# (``action_in_proj.encoder.trunk.{2,5}``) have no "norm" in their names, so a name
# list decays them (the FlashDrive authors' code does, and its list also misses q/k-norm).
NORM_TYPES: tuple[type[torch.nn.Module], ...] = (
    RMSNorm,
    torch.nn.RMSNorm,
    torch.nn.LayerNorm,
    torch.nn.GroupNorm,
    torch.nn.modules.batchnorm._NormBase,
)


def no_decay_names(root: torch.nn.Module) -> set[str]:
    """Names (as ``root.named_parameters()`` gives them) of every norm parameter and every bias."""
    names = set()
    for prefix, module in root.named_modules():
        for local, _ in module.named_parameters(recurse=False):
            if isinstance(module, NORM_TYPES) or local == "bias":
                names.add(f"{prefix}.{local}" if prefix else local)
    return names


def param_groups(
    root: torch.nn.Module,
    lr: float,
    weight_decay: float,
    trained: Callable[[str], bool] = lambda name: True,
) -> list[dict[str, Any]]:
    """Two AdamW groups over ``root``'s parameters whose names pass ``trained``: decayed weights,
    and norm parameters and biases without decay (``no_decay_names``). Every job's optimizer."""
    skip = no_decay_names(root)
    named = [(n, p) for n, p in root.named_parameters() if trained(n)]
    return [
        {"params": [p for n, p in named if n not in skip], "lr": lr, "weight_decay": weight_decay},
        {"params": [p for n, p in named if n in skip], "lr": lr, "weight_decay": 0.0},
    ]


def step_generator(seed: int, step: int, device: torch.device | str = "cpu") -> torch.Generator:
    """Noise and flow times drawn from (seed, step): a resumed run sees the same draws."""
    return torch.Generator(device=device).manual_seed(seed * 1_000_003 + step)


def warmup_cosine(step: int, start: int, length: int, warmup: float, min_ratio: float = 0.1) -> float:
    """LR multiplier for a phase [start, start + length): linear warm-up (``warmup`` steps, or that
    fraction of the phase when below 1), then cosine to min_ratio; 0 outside the phase."""
    import math

    if 0 < warmup < 1:
        warmup = max(1, round(warmup * length))
    s = step - start
    if s < 0 or s >= length:
        return 0.0
    if s < warmup:
        return (s + 1) / warmup
    progress = (s - warmup) / max(1, length - warmup)
    return min_ratio + (1 - min_ratio) * 0.5 * (1 + math.cos(math.pi * progress))


def run_steps(module: L.LightningModule, given: int) -> int:
    """The run's optimizer steps: ``given`` (``trainer.max_steps``) when positive, else Lightning's
    estimate for epoch-based runs (``max_steps=-1, max_epochs=N``, as the paper recipes train)."""
    return given if given > 0 else int(module.trainer.estimated_stepping_batches)
