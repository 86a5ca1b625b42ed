"""Lightning plumbing every training job shares: data, trainer, loggers, callbacks, precision, resume."""

from __future__ import annotations

import functools
import logging
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import lightning as L
import rich
import torch
from hydra.utils import instantiate
from lightning.pytorch.callbacks import LearningRateMonitor, ProgressBar
from lightning.pytorch.strategies import FSDPStrategy, StrategyRegistry
from omegaconf import DictConfig

from ..data.datamodule import DrivingDataModule, EvalClips, RolloutDataset
from ..data.evalset import SYNTHETIC, check_eval_data, describe
from ..data.prepare import PreparedClips, load_prepared, prepare_configured
from ..data.windows import WindowSpec
from ..model.config import VLAConfig
from ..model.text import DecoderLayer, RMSNorm
from .callbacks import OptimizerSettingsFromConfig, PlainTrainingProgress, ResumeMidEpoch
from .common import to_plain
from .logs import build_loggers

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


def frozen_modules(root: torch.nn.Module) -> list[torch.nn.Module]:
    """The largest submodules of ``root`` that hold parameters and train none (the frozen VLM or
    target): sharding leaves them out, so each rank keeps them whole."""
    out = []
    for child in root.children():
        params = list(child.parameters())
        if params and not any(p.requires_grad for p in params):
            out.append(child)
        elif any(p.requires_grad for p in params):
            out += frozen_modules(child)
    return out


def _trained_layer(module: torch.nn.Module) -> bool:
    params = list(module.parameters())
    return isinstance(module, DecoderLayer) and bool(params) and all(p.requires_grad for p in params)


class TrainedPartsFSDP(FSDPStrategy):
    """Lightning's FSDP over the parts a job trains, the way the authors' DeepSpeed ZeRO-2 path
    shards: each trained ``DecoderLayer`` (the expert's or the drafter's) is one FSDP unit, the
    remaining trained parameters the root unit, and the frozen modules (``frozen_modules``) are
    ``ignored_modules``, replicated on every rank, since all of them run without gradient at every
    rollout step and gathering them each time would only add traffic. Gradients and AdamW state are
    sharded over the ranks (``SHARD_GRAD_OP`` keeps the gathered parameters from forward to
    backward; ``FULL_SHARD`` gathers them again in backward). Parameters stay fp32 (FSDP's mixed
    precision off): ``bf16-mixed`` is Lightning's autocast, as under DDP, so both compute alike."""

    def __init__(self, sharding_strategy: str = "SHARD_GRAD_OP", **kwargs: Any) -> None:
        from torch.distributed.fsdp import MixedPrecision
        from torch.distributed.fsdp.wrap import lambda_auto_wrap_policy

        kwargs.setdefault(
            "auto_wrap_policy", functools.partial(lambda_auto_wrap_policy, lambda_fn=_trained_layer)
        )
        kwargs.setdefault("mixed_precision", MixedPrecision())
        kwargs.setdefault("state_dict_type", "full")
        super().__init__(sharding_strategy=sharding_strategy, **kwargs)

    def _setup_model(self, model: torch.nn.Module) -> torch.nn.Module:
        self.kwargs["ignored_modules"] = frozen_modules(model)
        if self.root_device.type == "cpu":  # Lightning passes device_id=None there, which FSDP refuses
            from torch.distributed.fsdp import FullyShardedDataParallel

            model = FullyShardedDataParallel(
                module=model,
                cpu_offload=self.cpu_offload,
                mixed_precision=self.mixed_precision_config,
                sharding_strategy=self.sharding_strategy,
                device_id=self.root_device,
                **self.kwargs,
            )
            self.kwargs.pop("auto_wrap_policy")  # applied: Lightning skips a wrapped model's wrapping
        return super()._setup_model(model)

    def _full_state_dict(self):
        """FSDP's full state dict, gathered on rank 0; on a CPU run not offloaded (it is on the host
        already: Lightning always offloads, which segfaults in torch 2.13's FSDP1 on CPU)."""
        from torch.distributed.fsdp import FullStateDictConfig, StateDictType
        from torch.distributed.fsdp import FullyShardedDataParallel as FSDP
        from torch.distributed.fsdp.api import FullOptimStateDictConfig

        return FSDP.state_dict_type(
            self.model,
            StateDictType.FULL_STATE_DICT,
            FullStateDictConfig(offload_to_cpu=False, rank0_only=True),
            FullOptimStateDictConfig(offload_to_cpu=False, rank0_only=True),
        )

    def load_checkpoint(self, checkpoint_path, weights_only: bool | None = None) -> dict[str, Any]:
        """Lightning's, loading the module state non-strictly when the module's checkpoints hold its
        trained parts only (``TrainedStateOnly``): FSDP loads through the root unit, whose strict load
        would ask for the frozen parts too; a wrong shape is still refused."""
        module = self.lightning_module
        strict = module.strict_loading
        module.strict_loading = strict and not hasattr(module, "trained_prefixes")
        try:
            return super().load_checkpoint(checkpoint_path, weights_only=weights_only)
        finally:
            module.strict_loading = strict

    def lightning_module_state_dict(self) -> dict[str, Any]:
        if self.root_device.type != "cpu":
            return super().lightning_module_state_dict()
        with self._full_state_dict():
            return self.model.state_dict()

    def optimizer_state(self, optimizer) -> dict[str, Any]:
        if self.root_device.type != "cpu":
            return super().optimizer_state(optimizer)
        from lightning.pytorch.core.optimizer import LightningOptimizer
        from torch.distributed.fsdp import FullyShardedDataParallel as FSDP
        from torch.distributed.fsdp import OptimStateKeyType

        optimizer = optimizer._optimizer if isinstance(optimizer, LightningOptimizer) else optimizer
        with self._full_state_dict():
            state = FSDP.optim_state_dict(self.model, optimizer)
            if self.global_rank == 0:  # Lightning's layout: keyed by parameter index
                state = FSDP.rekey_optim_state_dict(state, OptimStateKeyType.PARAM_ID, self.model)
            return state


# strategy names for trainer.strategy (conf/trainer/fsdp.yaml): a plain string, as the schema types it
FSDP_STRATEGIES = {"fsdp_shard_grad_op": "SHARD_GRAD_OP", "fsdp_full_shard": "FULL_SHARD"}
for _name, _sharding in FSDP_STRATEGIES.items():
    if _name not in StrategyRegistry:
        StrategyRegistry.register(
            _name,
            TrainedPartsFSDP,
            description=f"FSDP ({_sharding}) of the trained layers; frozen parts replicated",
            sharding_strategy=_sharding,
        )


class ShardedTraining:
    """Mixin for a ``LightningModule`` (listed before it) whose trainer may run ``TrainedPartsFSDP``:
    clips by norm through the root unit's ``clip_grad_norm_`` (Lightning refuses
    ``gradient_clip_algorithm="norm"`` under FSDP, a plain norm over sharded gradients being a
    shard's), and at the end of fit gathers the trained parameters, whole, on rank 0
    (``full_trained_state``) for ``unwrap_fsdp``: the held-out evaluation and the export read the
    module itself, after the ranks are gone. Under every other strategy Lightning's own."""

    full_trained_state: dict[str, torch.Tensor] | None = None

    def configure_gradient_clipping(self, optimizer, gradient_clip_val=None, gradient_clip_algorithm=None):
        from torch.distributed.fsdp import FullyShardedDataParallel

        model = self.trainer.model
        if isinstance(model, FullyShardedDataParallel) and gradient_clip_val:
            if gradient_clip_algorithm not in (None, "norm"):
                raise ValueError(
                    f"trainer.gradient_clip_algorithm={gradient_clip_algorithm!r}: FSDP clips by norm"
                )
            model.clip_grad_norm_(gradient_clip_val)
            return
        super().configure_gradient_clipping(optimizer, gradient_clip_val, gradient_clip_algorithm)

    def on_fit_end(self) -> None:
        super().on_fit_end()
        if isinstance(self.trainer.strategy, TrainedPartsFSDP):  # every rank takes part in the gather
            self.full_trained_state = self.trainer.strategy.lightning_module_state_dict()


def unwrap_fsdp(root: torch.nn.Module, state: dict[str, torch.Tensor] | None) -> None:
    """Put ``root`` back as it was before FSDP wrapped its trained layers: every FSDP wrapper under it
    replaced by the module it wraps, and every parameter named in ``state`` (a full state dict, as
    ``ShardedTraining.full_trained_state`` holds) by a whole copy of its value. No-op for ``None``."""
    from torch.distributed.fsdp import FullyShardedDataParallel

    if state is None:
        return
    for parent in list(root.modules()):
        for name, child in list(parent.named_children()):
            if isinstance(child, FullyShardedDataParallel):
                setattr(parent, name, child.module)
    for name, value in state.items():
        owner, _, leaf = name.rpartition(".")
        module = root.get_submodule(owner)
        if leaf in module._parameters:
            old = module._parameters[leaf]
            module._parameters[leaf] = torch.nn.Parameter(
                value.detach().clone(), requires_grad=old.requires_grad
            )
        elif leaf in module._buffers:
            module._buffers[leaf] = value.detach().clone()


def build_trainer(cfg: DictConfig, callbacks: Sequence[L.Callback] = ()) -> L.Trainer:
    loggers = build_loggers(cfg)  # given the resolved config as hyperparameters
    cbs = [instantiate(c) for c in (cfg.get("callbacks") or {}).values()]
    if not loggers:  # Lightning refuses an LR monitor without a logger
        cbs = [c for c in cbs if not isinstance(c, LearningRateMonitor)]
    kwargs = to_plain(cfg.trainer)
    kwargs["precision"] = resolve_precision(kwargs)
    if not rich.get_console().is_terminal and any(isinstance(c, ProgressBar) for c in cbs):
        # a log file: plain lines of steps instead of a bar that draws nothing until the end
        cbs = [c for c in cbs if not isinstance(c, ProgressBar)] + [PlainTrainingProgress()]
        kwargs["enable_progress_bar"] = False
    # whatever the callbacks group says: how a resume restores is not an option
    return L.Trainer(
        **kwargs,
        callbacks=[*cbs, *callbacks, ResumeMidEpoch(), OptimizerSettingsFromConfig()],
        logger=loggers or False,
        default_root_dir=cfg.paths.output_dir,
    )


# Modules whose parameters are gains/shifts of a normalisation: decaying a gain towards 0 fights the
# scale the norm exists to set. Decided by module type, not by name: the action encoder's RMSNorms
# (``action_in_proj.encoder.trunk.{2,5}``) have no "norm" in their names and were decayed (the
# FlashDrive authors' bug G12; their name list also missed q/k-norm).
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
