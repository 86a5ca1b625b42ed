"""``base=…`` (and ``streaming_ft=…`` / ``drafter=…`` exports) for the jobs that start from trained
weights, and the embedded tiny defaults.

With ``base`` unset and the tiny preset, jobs use a tiny base cached under ``paths.cache_dir`` and
build it with ``sft`` the first time (logged), so every job runs out of the box. ``eval`` resolves
its ``streaming_ft`` and ``drafter`` exports the same way, training them on the tiny base once.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
from pathlib import Path

from hydra import compose, initialize_config_dir
from hydra.core.global_hydra import GlobalHydra
from omegaconf import DictConfig, OmegaConf, open_dict

from ..model.presets import load_preset
from ..paths import CONF_DIR
from .common import to_plain, vla_config

log = logging.getLogger(__name__)


def _compose(job: str, overrides: list[str]) -> DictConfig:
    if GlobalHydra.instance().is_initialized():  # inside a running job
        return compose(job, overrides=overrides)
    with initialize_config_dir(str(CONF_DIR), version_base="1.3"):
        return compose(job, overrides=overrides)


def _recipe_tag(job_cfg: DictConfig, parent: Path | None) -> str:
    """A short hash of everything that shapes a cached build: the job's composed config (paths aside),
    the synthetic world's version, the prompt format and the parent export, so a changed default, world or
    prompt rebuilds the cache instead of silently reusing a stale one (and a debug build never stands in
    for the real one)."""
    from ..data.world import WORLD_VERSION
    from ..model.tokens import PROMPT_FORMAT_VERSION

    recipe = OmegaConf.to_container(job_cfg, resolve=False)
    recipe.pop("paths", None)
    key = json.dumps(
        {"recipe": recipe, "world": WORLD_VERSION, "prompt": PROMPT_FORMAT_VERSION, "parent": str(parent)},
        sort_keys=True,
        default=str,
    )
    return hashlib.sha1(key.encode()).hexdigest()[:8]


def _cached_build(
    cfg: DictConfig,
    job: str,
    name: str,
    overrides: list[str],
    extra: dict | None = None,
    parent: Path | None = None,
) -> Path:
    """``<cache_dir>/<name>-<tag>/export``, built by running ``job`` there the first time."""
    job_cfg = _compose(job, [f"paths.cache_dir={cfg.paths.cache_dir}", "logger=none", *overrides])
    with open_dict(job_cfg):
        for k, v in (extra or {}).items():
            job_cfg[k] = v
    cache = Path(cfg.paths.cache_dir) / f"{name}-{_recipe_tag(job_cfg, parent)}"
    export = cache / "export"
    if (export / "config.json").is_file():
        log.info("%s: using the cached %s %s", cfg.job, name, export)
        return export
    log.warning(
        "%s: no %s in %s yet; building it with `%s` %s(first time only)",
        cfg.job,
        name,
        cache,
        job,
        " ".join(overrides) + " " if overrides else "",
    )
    job_cfg.paths.root_dir = job_cfg.paths.output_dir = str(cache)
    import importlib

    importlib.import_module(f"{__package__}.{job}").run(job_cfg)
    return export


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
    if (
        dataclasses.replace(vla_config(cfg), diffusion=tiny.diffusion, dtype=tiny.dtype) != tiny
    ):  # steps, dtype may differ
        raise ValueError(
            f"base is required for model_type={cfg.model.model_type} with this preset: "
            "point base=… at a local "
            "checkpoint directory (the embedded default exists for model=tiny only)"
        )
    return _cached_build(cfg, "sft", "tiny_base", list(to_plain(cfg.get("base_sft_overrides")) or []))


def base_options(cfg: DictConfig) -> dict:
    """``load_base`` keywords from a job's config: ``backbone`` (the folder of the backbone a release
    base names by ``vlm_name_or_path``; unset: that id as a local folder or in the Hugging Face cache)
    and ``model.dtype`` (the frozen parts' dtype)."""
    return {"backbone": cfg.get("backbone"), "dtype": cfg.model.get("dtype", "float32")}


def resolve_job_export(cfg: DictConfig, job: str) -> Path:
    """The export of ``job`` (``streaming_ft`` or ``drafter``) named by ``cfg[job]``; unset with the
    tiny base, one trained on it once and cached (``<job>_overrides`` are that job's overrides)."""
    given = cfg.get(job)
    if given:
        path = Path(given)
        if not (path / "config.json").is_file():
            raise FileNotFoundError(
                f"{job}={given}: expected a `{job}` export directory (config.json + model.safetensors)"
            )
        return path
    if cfg.get("base"):
        raise ValueError(
            f"{job}=… is required with base={cfg.base}: "
            f"the cached {job} export is trained on the tiny base only"
        )
    base = resolve_base(cfg)  # the same error as the other jobs for a non-tiny preset without base
    overrides = list(to_plain(cfg.get(f"{job}_overrides")) or [])
    base_overrides = list(to_plain(cfg.get("base_sft_overrides")) or [])
    extra = {"base_sft_overrides": base_overrides} if base_overrides else None
    return _cached_build(cfg, job, f"tiny_{job}", overrides, extra, parent=base)
