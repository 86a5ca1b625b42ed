"""``base=…`` (and ``streaming_ft=…`` / ``drafter=…`` exports) for the jobs that start from trained
weights, and the embedded tiny defaults.

With ``base`` unset and the tiny preset, jobs use a tiny base cached under ``paths.cache_dir`` and
build it with ``sft`` the first time (logged), so every job runs out of the box. ``eval`` resolves
its ``streaming_ft`` and ``drafter`` exports the same way, training them on the tiny base once.
Jobs started together over an empty cache build each folder once: the others wait for the builder's
lock (``build_once``) and use its export.
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib
import json
import logging
from collections.abc import Callable
from pathlib import Path

from filelock import FileLock, Timeout
from omegaconf import DictConfig, OmegaConf, open_dict

from ..compose import compose_job
from ..export import EXPORT, resolve_export
from ..model.base import Base
from ..model.presets import load_preset
from .common import to_plain, vla_config
from .rundir import Preempted, literal, nested_build, override, preempted

log = logging.getLogger(__name__)


def _recipe_tag(job_cfg: DictConfig, parent: Path | None) -> str:
    """A short hash of everything that shapes a cached build: the job's composed config (paths aside),
    the synthetic world's version, the prompt format, the provenance scheme exports record and the parent
    export, so a changed default, world, prompt or export record rebuilds the cache instead of silently
    reusing a stale one (and a debug build never stands in for the real one)."""
    from ..data.world import WORLD_VERSION
    from ..model.provenance import SCHEME
    from ..model.tokens import PROMPT_FORMAT_VERSION

    recipe = OmegaConf.to_container(job_cfg, resolve=False)
    recipe.pop("paths", None)
    key = json.dumps(
        {
            "recipe": recipe,
            "world": WORLD_VERSION,
            "prompt": PROMPT_FORMAT_VERSION,
            "provenance": SCHEME,
            "parent": str(parent),
        },
        sort_keys=True,
        default=str,
    )
    return hashlib.sha1(key.encode()).hexdigest()[:8]


BUILD_LOCK = ".build.lock"  # in the cache folder: one builder per folder, the others wait for it


def build_once(cache: Path, build: Callable[[], object], who: str, what: str) -> Path:
    """``cache/export``'s step folder, built by ``build()`` (a job writing ``cache/export``) unless a
    finished build is there. Builders of one folder take turns under an OS file lock (released by the
    kernel when a holder dies, so a killed builder never leaves it stuck); one that waited finds the
    finished export and uses it. "Finished" is ``export/config.json``: the ``export`` link appears only
    once the whole export is written and renamed (``write_export``), and a job writes its one export
    after training and evaluation, so a builder killed before that leaves no link and is built again.
    """
    export = cache / EXPORT
    if (export / "config.json").is_file():
        log.info("%s: using the cached %s %s", who, what, export)
        return resolve_export(export)
    cache.mkdir(parents=True, exist_ok=True)
    lock = FileLock(cache / BUILD_LOCK)
    try:
        lock.acquire(timeout=0)
    except Timeout:
        log.warning(
            "%s: another process is building the %s in %s; waiting for it (lock %s)",
            who,
            what,
            cache,
            lock.lock_file,
        )
        lock.acquire()
    try:
        if (export / "config.json").is_file():
            log.info("%s: the other process built the %s; using %s", who, what, export)
            return resolve_export(export)
        if any(p.name != BUILD_LOCK for p in cache.iterdir()):
            log.warning(
                "%s: %s holds an unfinished %s build (stopped?); continuing it from its newest "
                "checkpoint if it has one, else building it again",
                who,
                cache,
                what,
            )
        build()
        if not (export / "config.json").is_file():
            raise RuntimeError(f"{who}: building the {what} in {cache} finished without {export}/config.json")
        return resolve_export(export)
    finally:
        lock.release()


def _cached_build(
    cfg: DictConfig,
    job: str,
    name: str,
    overrides: list[str],
    extra: dict | None = None,
    parent: Path | None = None,
) -> Path:
    """The step folder of ``<cache_dir>/<name>-<tag>/export``, built by running ``job`` there the first
    time (``build_once``)."""
    job_cfg = compose_job(job, [override("paths.cache_dir", cfg.paths.cache_dir), "logger=none", *overrides])
    with open_dict(job_cfg):
        for k, v in (extra or {}).items():
            job_cfg[k] = v
    cache = Path(cfg.paths.cache_dir) / f"{name}-{_recipe_tag(job_cfg, parent)}"

    def build() -> None:
        log.warning(
            "%s: no %s in %s yet; building it with `%s` %s(first time only)",
            cfg.job,
            name,
            cache,
            job,
            " ".join(overrides) + " " if overrides else "",
        )
        job_cfg.paths.root_dir = job_cfg.paths.output_dir = literal(cache)
        try:
            with nested_build():
                importlib.import_module(f"{__package__}.{job}").run(job_cfg)
        except Preempted as inner:  # the build resumes in its own folder (the same tag) on the rerun
            stopped = inner.line.split(" stopped by ", 1)[-1].split("; to continue", 1)[0]
            what = f"while building the {name} in {cache} (`{job}` {stopped.split(' ', 1)[-1]})"
            raise preempted(inner.signum, cfg, what) from None

    return build_once(cache, build, cfg.job, name)


def resolve_base(cfg: DictConfig) -> Path:
    """The checkpoint directory a job starts from: ``cfg.base``, or the cached tiny base; a run's moving
    ``export`` link is followed to the step folder it shows now, so the job reads and records
    (``parent_checkpoint``) the same weights even if that run exports again meanwhile."""
    base = cfg.get("base")
    if base:
        path = Path(base)
        if not (path / "config.json").is_file():
            raise FileNotFoundError(
                f"base={base}: expected an Alpamayo checkpoint directory (config.json + *.safetensors), "
                f"e.g. a local Alpamayo-R1-10B or a run's export/"
            )
        return resolve_export(path)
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


def checked_base(cfg: DictConfig, path: Path) -> Base:
    """The base at ``path`` (``resolve_base``'s) resolved with the job's ``backbone`` (the folder of the
    backbone a release base names by ``vlm_name_or_path``; unset: that id as a local folder or in the
    Hugging Face cache) and checked (``Base.check``): jobs call it first, so a bad base fails before
    data is prepared or a weight is read."""
    return Base.resolve(path, backbone=cfg.get("backbone")).check()


def base_options(cfg: DictConfig) -> dict:
    """``Base.load`` keywords from a job's config: ``model.dtype`` (the frozen parts' dtype)."""
    return {"dtype": cfg.model.get("dtype", "float32")}


def resolve_job_export(cfg: DictConfig, job: str) -> Path:
    """The export of ``job`` (``streaming_ft`` or ``drafter``) named by ``cfg[job]``; unset with the
    tiny base, one trained on it once and cached (``<job>_overrides`` are that job's overrides). Like
    ``resolve_base``, an ``export`` link is followed to its step folder."""
    given = cfg.get(job)
    if given:
        path = Path(given)
        if not (path / "config.json").is_file():
            raise FileNotFoundError(
                f"{job}={given}: expected a `{job}` export directory (config.json + model.safetensors)"
            )
        return resolve_export(path)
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
