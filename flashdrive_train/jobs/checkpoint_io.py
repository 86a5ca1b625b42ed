"""How checkpoints reach the disk and come back: whole or not at all, and a damaged one named.

Lightning's ``TorchCheckpointIO`` writes through an fsspec transaction, which for a local path writes a
temporary file in the system temp folder and moves it into place: across filesystems that is a copy
that can be cut short under the final name, and a full ``/tmp`` breaks checkpointing even when the run
folder has room. ``AtomicCheckpointIO`` writes ``<name>.tmp`` beside the checkpoint, fsyncs it and
renames it (``files.atomic_write``), and refuses to load a file that is not a whole checkpoint, naming
it and the newest whole one in its folder (``ckpt_check.check_whole``).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch
from lightning.pytorch.plugins.io import TorchCheckpointIO

from ..ckpt_check import check_whole
from ..files import atomic_write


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
        check_whole(path)
        kwargs = {} if map_location is None else {"map_location": map_location}
        return super().load_checkpoint(path, weights_only=weights_only, **kwargs)


def _saver(checkpoint: dict[str, Any]) -> Callable[[Any], None]:
    return lambda f: torch.save(checkpoint, f)
