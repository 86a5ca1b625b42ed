"""How checkpoints reach the disk and come back: whole or not at all, and a damaged one named.

Lightning's ``TorchCheckpointIO`` writes through an fsspec transaction, which for a local path writes a
temporary file in the system temp folder and moves it into place: across filesystems that is a copy
that can be cut short under the final name, and a full ``/tmp`` breaks checkpointing even when the run
folder has room. ``AtomicCheckpointIO`` writes ``<name>.tmp`` beside the checkpoint, fsyncs it and
renames it (``files.atomic_write``), and refuses to load a file that is not a whole checkpoint, naming
it and the newest whole one in its folder.
"""

from __future__ import annotations

import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from lightning.pytorch.plugins.io import TorchCheckpointIO

from ..files import CorruptFileError, atomic_write, size_of

# never resumed from automatically: last-good.ckpt is the state before a blow-up, to be resumed from
# deliberately (e.g. at a lower learning rate)
NOT_RESUMED = ("last-good.ckpt",)


def checkpoint_problem(path: str | Path) -> str | None:
    """What is wrong with the checkpoint file ``path`` (None: it is whole). ``torch.save`` writes a zip
    archive whose directory comes last, so a truncated or empty file has none: checking for it reads
    the file's end, not its gigabytes. A file in torch's legacy pickle format is left to ``torch.load``
    (with ``weights_only``, which refuses anything but tensors and plain data)."""
    path = Path(path)
    if not path.is_file():
        return "no such file"
    try:
        with zipfile.ZipFile(path) as archive:
            if not any(n.endswith("/data.pkl") or n == "data.pkl" for n in archive.namelist()):
                return f"a zip archive without torch's data.pkl ({size_of(path)})"
    except (zipfile.BadZipFile, OSError, EOFError) as err:
        with open(path, "rb") as f:
            if f.read(1) == b"\x80":  # torch's legacy (pickle) format: torch.load (weights only) reads it
                return None
        return f"not a whole torch checkpoint ({size_of(path)}: {err})"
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


def check_checkpoint(path: str | Path, what: str = "ckpt_path") -> None:
    """Refuse a damaged checkpoint, naming it and offering the newest whole one beside it."""
    path = Path(path)
    problem = checkpoint_problem(path)
    if problem is None:
        return
    if problem == "no such file":
        raise FileNotFoundError(f"{what}={path}: no such file")
    others = [p for p in resumable(path.parent) if p != path]
    offer = (
        f"; the newest whole checkpoint there is {others[0]} (resume with ckpt_path={others[0]})"
        if others
        else ""
    )
    raise CorruptFileError(f"{what}={path}: {problem}{offer}")


class AtomicCheckpointIO(TorchCheckpointIO):
    """``TorchCheckpointIO`` that writes each checkpoint as a same-folder temporary file, fsynced and
    renamed (a full disk names the file and leaves what was there whole), and checks a checkpoint is
    whole before loading it."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path: Any, storage_options: Any = None) -> None:
        if storage_options is not None:
            raise TypeError(
                f"{type(self).__name__}: storage_options are not supported (got {storage_options!r})"
            )
        atomic_write(Path(path), _saver(checkpoint))

    def load_checkpoint(self, path: Any, map_location: Any = None, weights_only: bool | None = None) -> dict:
        check_checkpoint(path)
        kwargs = {} if map_location is None else {"map_location": map_location}
        return super().load_checkpoint(path, weights_only=weights_only, **kwargs)


def _saver(checkpoint: dict[str, Any]) -> Callable[[Any], None]:
    return lambda f: torch.save(checkpoint, f)
