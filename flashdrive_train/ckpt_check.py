"""A Lightning checkpoint given as ``ckpt_path``, checked before a job prepares data or builds a base:
it exists, is a whole torch archive (an empty file, a truncated one, garbage are named with their size
and what was expected), holds a Lightning training state, and was written by the job resuming it.

Torch writes a checkpoint as a zip archive whose directory is its last bytes, so a file cut short
(a full disk, a copy stopped midway) lacks it and is found without reading the weights; the pickle is
then read with the tensors memory-mapped (``mmap=True``), never loaded.
"""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path
from typing import Any

import torch

from .files import CorruptFileError, size_of

JOB_KEY = "flashdrive_job"  # the checkpoint entry naming the job that wrote it (``jobs.training``)
LIGHTNING_KEYS = ("state_dict", "global_step")  # what every Lightning training checkpoint holds
# ckpt_path values Lightning resolves itself ("last": the run's newest), not file names
LIGHTNING_NAMES = frozenset({"last", "best", "hpc", "registry"})
EXPECTED = (
    "a Lightning checkpoint (.ckpt: a torch zip archive) that a training run wrote under its checkpoints/"
)


class CheckpointJobError(ValueError):
    """A whole checkpoint of another job than the one resuming it."""


def checkpoint_job(ckpt: dict[str, Any]) -> str | None:
    """The job that wrote a loaded checkpoint: its ``JOB_KEY``, else what its entries show (the
    drafter's config; ``TrainedStateOnly``'s frozen-parts record, streaming_ft's; sft's full model)."""
    if ckpt.get(JOB_KEY):
        return str(ckpt[JOB_KEY])
    if "drafter_config" in ckpt:
        return "drafter"
    if "frozen_parts" in ckpt:
        return "streaming_ft"
    if any(str(k).startswith("model.vlm.") for k in ckpt.get("state_dict") or {}):
        return "sft"
    return None


# never resumed from automatically: last-good.ckpt is the state before a blow-up, to be resumed from
# deliberately (e.g. at a lower learning rate)
NOT_RESUMED = ("last-good.ckpt",)


def checkpoint_problem(path: str | Path) -> str | None:
    """What is wrong with the checkpoint file ``path`` (None: it is whole), read from its zip directory
    only. A file in torch's legacy pickle format is left to ``torch.load`` (weights only)."""
    path = Path(path)
    if not path.is_file():
        return "no such file"
    size = path.stat().st_size
    if size == 0:
        return "empty (0 bytes)"
    with open(path, "rb") as f:
        if f.read(1) == b"\x80":  # torch's legacy (pickle) format
            return None
    if not zipfile.is_zipfile(path):
        return (
            f"{size_of(path)}, not a whole checkpoint archive (no zip directory at its end: cut short, "
            "e.g. by a full disk while it was written, or not a checkpoint)"
        )
    try:
        with zipfile.ZipFile(path) as z:
            infos = z.infolist()
    except (zipfile.BadZipFile, OSError, EOFError) as err:
        return f"{size_of(path)}, not a whole checkpoint archive ({err})"
    if not any(i.filename.endswith("data.pkl") for i in infos):
        return f"{size_of(path)}, a zip archive without a torch pickle (data.pkl)"
    outside = [i.filename for i in infos if i.header_offset + i.compress_size > size]
    if outside:
        return f"{size_of(path)}, not a whole checkpoint archive (records {outside[:3]} end past its end)"
    return None


def resumable(folder: str | Path) -> list[Path]:
    """The whole checkpoints in ``folder`` a run may resume from, newest first (by modification
    time: a periodic, the last, the preemption and the finished-training checkpoint alike)."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    found = [p for p in folder.glob("*.ckpt") if p.name not in NOT_RESUMED and p.is_file()]
    found.sort(key=lambda p: p.stat().st_mtime_ns, reverse=True)
    return [p for p in found if checkpoint_problem(p) is None]


def check_whole(path: str | Path, arg: str = "ckpt_path") -> None:
    """Refuse a missing, empty, truncated or garbage checkpoint file, naming it and what was expected,
    and offering the newest whole checkpoint beside it."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{arg}={path}: no such file; expected {EXPECTED}")
    if path.is_dir():
        inside = sorted(p.name for p in path.glob("*.ckpt"))[:5]
        raise IsADirectoryError(
            f"{arg}={path} is a folder; expected a .ckpt file{f' (it holds {inside})' if inside else ''}"
        )
    problem = checkpoint_problem(path)
    if problem is None:
        return
    others = [p for p in resumable(path.parent) if p != path]
    offer = f"; the newest whole checkpoint there is {others[0]} (ckpt_path={others[0]})" if others else ""
    raise CorruptFileError(f"{arg}={path}: {problem}; expected {EXPECTED}{offer}")


def check_checkpoint_file(
    path: str | Path, *, job: str | None = None, arg: str = "ckpt_path"
) -> dict[str, Any]:
    """Refuse ``path`` unless it is a whole Lightning checkpoint (of ``job``, when given), naming the
    file and what was expected; returns it loaded with its tensors memory-mapped (cheap at any size)."""
    path = Path(path)
    check_whole(path, arg)
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except pickle.UnpicklingError as err:  # what it would run is refused: said as torch says it
        err.add_note(f"{arg}={path}: refused; expected {EXPECTED}")
        raise
    except Exception as err:  # torch's reader names no file
        raise CorruptFileError(
            f"{path}: {size_of(path)}, does not load ({type(err).__name__}: {err}); expected {EXPECTED}"
        ) from None
    if not isinstance(ckpt, dict) or any(k not in ckpt for k in LIGHTNING_KEYS):
        keys = sorted(ckpt)[:8] if isinstance(ckpt, dict) else type(ckpt).__name__
        raise CorruptFileError(f"{path}: holds {keys}, not a Lightning training state; expected {EXPECTED}")
    wrote = checkpoint_job(ckpt)
    if job is not None and wrote is not None and wrote != job:
        raise CheckpointJobError(
            f"{arg}={path} is a {wrote} checkpoint (step {ckpt.get('global_step')}); this is {job}, which "
            f"resumes only its own: pass a .ckpt from a {job} run's checkpoints/ folder, or leave "
            "ckpt_path unset to start afresh"
        )
    return ckpt
