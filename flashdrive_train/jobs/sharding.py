"""FSDP of the parts a job trains: each trained decoder layer one unit, the frozen VLM or target left
out (replicated on every rank), gradients and AdamW state sharded as the authors' DeepSpeed ZeRO-2
path shards them. ``register_strategies`` names it ``fsdp_shard_grad_op`` and ``fsdp_full_shard`` in
Lightning's registry, so ``trainer.strategy=`` and ``conf/trainer/fsdp.yaml`` take them."""

from __future__ import annotations

import functools
from typing import Any

import torch
from lightning.pytorch.strategies import FSDPStrategy, StrategyRegistry

from ..model.text import DecoderLayer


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


def register_strategies() -> None:
    """``trainer.strategy=fsdp_shard_grad_op`` / ``fsdp_full_shard``: Lightning's registry names for
    ``TrainedPartsFSDP`` (``build_trainer`` calls this before it builds a Trainer)."""
    for name, sharding in FSDP_STRATEGIES.items():
        if name not in StrategyRegistry:
            StrategyRegistry.register(
                name,
                TrainedPartsFSDP,
                description=f"FSDP ({sharding}) of the trained layers; frozen parts replicated",
                sharding_strategy=sharding,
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
