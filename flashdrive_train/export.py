"""The export writer and reader shared by every job and the engine (docs/design.md, export contract).

``<run dir>/export`` is a symlink to ``<run dir>/exports/step-NNNNNNN``. A new export is written into
a temporary folder, renamed into ``exports/``, and only then is the ``export`` link swapped with an
atomic ``os.replace``, so a job killed at any point leaves the previous export whole and loadable.
"""

from __future__ import annotations

import contextlib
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


# a merged checkpoint leaves out what the base's folder holds about its own run: the merge writes its own
_NOT_COPIED = {"metadata.json", "train_config.yaml", "result.json"}


def write_merged(
    base: str | Path, overlay: str | Path, out: str | Path, *, dtype: Any = None
) -> dict[str, Any]:
    """Write ``base`` with ``overlay``'s tensors in place of its own into ``out``, in the base's layout:
    each of the base's weight files again under its name with the same tensors (an index's shard
    assignment kept, its ``total_size`` recomputed), every floating tensor cast to ``dtype`` (None:
    each as stored), and the base's other files (``config.json`` byte for byte, tokenizer files). The
    overlay must be checked against the base first (``Base.check_overlay``). Tensors the overlay holds that
    the base's files leave out (Alpamayo 1.5's non-persistent buffers, rebuilt from the config on
    load) stay out. Returns {"from_overlay": names written from the overlay, "left_out": names left out}.
    Reads one tensor at a time, so a 10B base needs no more memory than its largest tensor."""
    from safetensors.torch import save_file

    from .model.checkpoint import ALPAMAYO_1_5_OMITTED
    from .model.loading import INDEX_FILE, SINGLE_FILE, open_safetensors, safetensors_files, stored_tensors

    base, overlay, out = Path(base), Path(overlay), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = safetensors_files(base)
    in_base = set(stored_tensors(base))
    from_overlay = {k: v.file for k, v in stored_tensors(overlay).items()}
    left_out = sorted(set(from_overlay) - in_base)
    unplaced = [k for k in left_out if k not in ALPAMAYO_1_5_OMITTED]
    if unplaced:
        raise ValueError(
            f"streaming_ft={overlay}: tensors {unplaced[:5]} are in no weight file of base={base}; "
            "Base.check_overlay should have refused it"
        )

    def cast(t: Any) -> Any:
        return t.to(dtype) if dtype is not None and t.is_floating_point() else t

    total, written = 0, []
    with contextlib.ExitStack() as stack:
        handles: dict[Path, Any] = {}

        def overlay_tensor(name: str) -> Any:
            file = from_overlay[name]
            if file not in handles:
                handles[file] = stack.enter_context(open_safetensors(file))
            return handles[file].get_tensor(name)

        for file, keys in files.items():
            shard: dict[str, Any] = {}
            with open_safetensors(file) as f:
                for name in keys if keys is not None else sorted(f.keys()):
                    t = overlay_tensor(name) if name in from_overlay else f.get_tensor(name)
                    shard[name] = cast(t).contiguous()
                    if name in from_overlay:
                        written.append(name)
            total += sum(t.numel() * t.element_size() for t in shard.values())
            save_file(shard, str(out / file.name), metadata={"format": "pt"})
            del shard
    index = base / INDEX_FILE
    if index.is_file():
        d = read_json_object(index, "a safetensors index")
        d["metadata"] = {**(d.get("metadata") or {}), "total_size": total}
        (out / INDEX_FILE).write_text(json.dumps(d, indent=2))
    weights = {f.name for f in files} | {INDEX_FILE, SINGLE_FILE}
    for f in sorted(base.iterdir()):
        if f.is_file() and f.name not in weights and f.name not in _NOT_COPIED:
            shutil.copyfile(f, out / f.name)
    return {"from_overlay": sorted(written), "left_out": left_out}
