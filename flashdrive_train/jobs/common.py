"""What every job does first: resolve and show its config, save it, seed, read the model config."""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

from lightning.pytorch.utilities import rank_zero_only
from omegaconf import DictConfig, OmegaConf
from rich.console import Console
from rich.syntax import Syntax
from rich.tree import Tree

from ..files import atomic_write_text
from ..model.config import VLAConfig
from ..schema import validate


def config_tree(cfg: DictConfig) -> Tree:
    tree = Tree("config", guide_style="dim")
    for key, value in cfg.items():
        text = OmegaConf.to_yaml(value, resolve=True) if OmegaConf.is_config(value) else f"{value}\n"
        tree.add(f"[bold]{key}[/bold]").add(Syntax(text.rstrip(), "yaml", background_color="default"))
    return tree


class MissingSetting(ValueError):
    """A setting a recipe declares ``required`` is unset."""


def check_required(cfg: DictConfig) -> None:
    """Real-run recipes list what they cannot run without (``required: {key: what it is}``, e.g. the
    local checkpoint and dataset); refuse to start, naming each, before anything is written."""
    need = to_plain(cfg.get("required")) or {}
    missing = {
        k: why
        for k, why in need.items()
        if OmegaConf.select(cfg, k, default=None, throw_on_missing=False) in (None, "")
    }
    if missing:
        given = ", ".join(f"{k}=… ({why})" for k, why in missing.items())
        raise MissingSetting(
            f"{cfg.job}: this recipe needs {given}; pass them as overrides, e.g. "
            f"{' '.join(f'{k}=/path' for k in missing)}"
        )


def start(cfg: DictConfig, *, print_config: bool = True) -> Path:
    """Refuse a config that does not fit the job's schema (``flashdrive_train.schema``: the CLI
    checked it already; programmatic callers get the same check) or lacks a recipe's required
    settings or names an input path that is missing or of the wrong kind (``preflight``), then claim
    the run dir (``rundir.claim_run_dir``: never another run's; a restarted run resumes from its own
    checkpoint), print the resolved config as a tree and save it as ``config.yaml`` in the run dir.
    From here a preemption signal ends the job with the line to rerun (``rundir.handle_preemption``)."""
    from .preflight import check_inputs  # it imports torch (the checkpoint check): after validate
    from .rundir import claim_run_dir, handle_preemption

    validate(cfg)
    check_required(cfg)
    handle_preemption(cfg)
    claim_run_dir(cfg)  # the run dir is this run's own (or it resumes the run in it)
    check_inputs(cfg)
    out = Path(cfg.paths.output_dir)
    out.mkdir(parents=True, exist_ok=True)
    if rank_zero_only.rank != 0:  # DDP children: the run dir is rank 0's; it writes the config once
        return out
    resolved = OmegaConf.to_container(cfg, resolve=True)
    atomic_write_text(out / "config.yaml", OmegaConf.to_yaml(resolved))
    if print_config:
        console = Console()
        console.print(config_tree(cfg))
        text = io.StringIO()
        Console(file=text, width=120).print(config_tree(cfg))
        atomic_write_text(out / "config_tree.log", text.getvalue())
    return out


def vla_config(cfg: DictConfig) -> VLAConfig:
    return VLAConfig(**OmegaConf.to_container(cfg.model, resolve=True))


def to_plain(node: Any) -> Any:
    return OmegaConf.to_container(node, resolve=True) if OmegaConf.is_config(node) else node
