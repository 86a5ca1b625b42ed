"""The export writer and reader shared by every job and the engine (docs/design.md, export contract).

``<run dir>/export`` is a symlink to ``<run dir>/exports/step-NNNNNNN``. A new export is written into
a temporary folder, renamed into ``exports/``, and only then is the ``export`` link swapped with an
atomic ``os.replace``, so a job killed at any point leaves the previous export whole and loadable.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import uuid
from collections.abc import Callable
from pathlib import Path
from typing import Any

from omegaconf import OmegaConf

from .files import read_json_object

EXPORT = "export"


def git_revision() -> str:
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=Path(__file__).parent, capture_output=True, text=True, timeout=5
        )
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def write_export(
    run_dir: str | Path,
    write_model: Callable[[Path], None],
    *,
    train_config: Any,
    metadata: dict[str, Any],
) -> Path:
    """Write an export: ``write_model(folder)`` puts the model files there (safetensors, config.json,
    tokenizer); this adds ``train_config.yaml`` (resolved) and ``metadata.json``. Returns the link."""
    run_dir = Path(run_dir)
    exports = run_dir / "exports"
    exports.mkdir(parents=True, exist_ok=True)
    _sweep_abandoned(exports)
    step = int(metadata.get("step", 0))
    tmp = exports / f".tmp-{os.getpid()}-{uuid.uuid4().hex[:8]}"
    tmp.mkdir()
    try:
        write_model(tmp)
        cfg = (
            OmegaConf.to_container(train_config, resolve=True)
            if OmegaConf.is_config(train_config)
            else train_config
        )
        (tmp / "train_config.yaml").write_text(OmegaConf.to_yaml(cfg))
        meta = {"git_revision": git_revision(), **metadata}
        (tmp / "metadata.json").write_text(json.dumps(meta, indent=2, default=str))
        _follow_umask(tmp)
        for f in tmp.rglob("*"):  # durable before it becomes visible (subfolders too: hf_vlm/)
            if f.is_file() and not f.is_symlink():
                with open(f, "rb") as fh:
                    os.fsync(fh.fileno())
        final = exports / f"step-{step:07d}"
        if (
            final.exists()
        ):  # a second export at this step (a resumed run): never delete what the link may show
            final = exports / f"step-{step:07d}-{uuid.uuid4().hex[:8]}"
        tmp.rename(final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    link_tmp = run_dir / f".{EXPORT}-{uuid.uuid4().hex[:8]}"
    os.symlink(final.relative_to(run_dir), link_tmp)
    os.replace(link_tmp, run_dir / EXPORT)
    return run_dir / EXPORT


def _current_umask() -> int:
    """The process's umask, read without changing it where Linux shows it (``/proc/self/status``);
    elsewhere by setting and restoring it."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("Umask:"):
                return int(line.split()[1], 8)
    except OSError:
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _follow_umask(folder: Path) -> None:
    """Give every file and folder under ``folder`` the mode an ordinary one gets (0666 / 0777 less the
    umask): some writers (safetensors) create their files 0600, which would hide an export from the
    group a shared cache or run folder is meant for."""
    mask = _current_umask()
    folder.chmod(0o777 & ~mask)
    for path in folder.rglob("*"):
        if not path.is_symlink():
            path.chmod((0o777 if path.is_dir() else 0o666) & ~mask)


def _sweep_abandoned(exports: Path) -> None:
    """Remove temporary folders of writers that died mid-export (SIGKILL leaves no chance to clean up);
    a live writer's folder (its pid is in the name) is left alone."""
    for tmp in exports.glob(".tmp-*"):
        try:
            pid = int(tmp.name.split("-")[1])
            os.kill(pid, 0)
        except (ValueError, IndexError, ProcessLookupError):
            shutil.rmtree(tmp, ignore_errors=True)
        except PermissionError:  # alive, another user's
            pass


def resolve_export(path: str | Path) -> Path:
    """``path`` itself, or for a run's ``export`` link (or any link to a folder) the folder it shows
    now (``<run dir>/exports/step-NNNNNNN``): what a reader actually uses, and what it should record.
    Only the links are followed; the rest of the path is kept as given."""
    path = Path(path)
    for _ in range(40):  # the kernel's own bound on a chain of links
        if not path.is_symlink():
            return path
        path = Path(os.path.normpath(path.parent / os.readlink(path)))
    raise OSError(f"{path}: too many levels of symbolic links")


def read_metadata(export_dir: str | Path) -> dict[str, Any]:
    path = Path(export_dir) / "metadata.json"
    if not path.is_file():
        raise FileNotFoundError(f"{export_dir} is not an export of this project: {path} is missing")
    return read_json_object(path, "an export's metadata (job, step, parent checkpoint, ...)")
