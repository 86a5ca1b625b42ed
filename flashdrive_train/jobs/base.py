"""``base=…`` for the jobs that start from a trained VLA, and the embedded tiny default.

With ``base`` unset and the tiny preset, jobs use a tiny base cached under ``paths.cache_dir`` and
build it with ``sft`` the first time (logged), so every job runs out of the box.
"""

from __future__ import annotations

import dataclasses
import hashlib
import logging
from pathlib import Path

from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import DictConfig

from ..model.presets import load_preset
from ..paths import CONF_DIR
from .common import to_plain, vla_config

log = logging.getLogger(__name__)


def _compose_sft(overrides: list[str]) -> DictConfig:
    if GlobalHydra.instance().is_initialized():  # inside a running job
        return compose("sft", overrides=overrides)
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        return compose("sft", overrides=overrides)


def resolve_base(cfg: DictConfig) -> Path:
    """The checkpoint directory a job starts from: ``cfg.base``, or the cached tiny base."""
    base = cfg.get("base")
    if base:
        path = Path(base)
        if not (path / "config.json").is_file():
            raise FileNotFoundError(
                f"base={base}: expected an Alpamayo checkpoint directory (config.json + *.safetensors), "
                f"e.g. a local Alpamayo-R1-10B or a run's export/"
            )
        return path
    tiny = load_preset("tiny")
    if dataclasses.replace(vla_config(cfg), diffusion=tiny.diffusion) != tiny:  # step counts may differ
        raise ValueError(
            f"base is required for model_type={cfg.model.model_type} with this preset: point base=… at a local "
            "checkpoint directory (the embedded default exists for model=tiny only)"
        )
    extra = list(to_plain(cfg.get("base_sft_overrides")) or [])
    # one cached base per distinct override list, so e.g. a debug base never stands in for the real one
    tag = "" if not extra else "-" + hashlib.sha1("\n".join(extra).encode()).hexdigest()[:8]
    cache = Path(cfg.paths.cache_dir) / f"tiny_base{tag}"
    export = cache / "export"
    if (export / "config.json").is_file():
        log.info("base: using the cached tiny base %s", export)
        return export
    log.warning("base: no tiny base in %s yet; building it with `sft` %s(first time only)", cache, " ".join(extra) + " " if extra else "")
    sft_cfg = _compose_sft(
        [f"paths.root_dir={cache}", f"paths.output_dir={cache}", f"paths.cache_dir={cfg.paths.cache_dir}",
         "logger=none", *extra]  # fmt: skip
    )
    from . import sft

    sft.run(sft_cfg)
    return export
