"""Composing a job's config from ``conf/``: the config nodes Hydra takes from code, and one compose
that works inside a running job and outside one."""

from __future__ import annotations

from typing import TYPE_CHECKING

from .paths import CONF_DIR

if TYPE_CHECKING:
    from omegaconf import DictConfig


def register_structured_configs() -> None:
    """Config nodes whose defaults live in code, one source of truth: ``data/world/synthetic`` is
    ``SyntheticWorldConfig`` (``conf/data/synthetic.yaml`` picks it), so every world setting shows in a
    run's config and takes a plain, type-checked override such as ``data.world.duration_s=10``.
    Every composer calls it before composing (storing the node again is harmless)."""
    from hydra.core.config_store import ConfigStore

    from .data.world.config import SyntheticWorldConfig

    ConfigStore.instance().store(group="data/world", name="synthetic", node=SyntheticWorldConfig)


def compose_job(job: str, overrides: list[str]) -> DictConfig:
    """``job``'s composed config under ``overrides``, in the running job's Hydra if there is one."""
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    register_structured_configs()
    if GlobalHydra.instance().is_initialized():  # inside a running job
        return compose(job, overrides=overrides)
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        return compose(job, overrides=overrides)
