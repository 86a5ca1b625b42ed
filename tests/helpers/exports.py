"""Exports the tests write by hand, as the jobs write them: an overlay or a drafter plus the
``metadata.json`` naming the job and the fingerprint of the base it was trained on."""

import json
from pathlib import Path

from flashdrive_train.model.drafter import Drafter, save_drafter
from flashdrive_train.model.overlay import save_overlay
from flashdrive_train.model.provenance import base_fingerprint
from flashdrive_train.model.vla import AlpamayoVLA


def write_metadata(path: Path, job: str, base: Path | None) -> Path:
    meta = {"job": job, "parent_checkpoint": str(base) if base else None}
    if base is not None:
        meta["base_fingerprint"] = base_fingerprint(base)
    (Path(path) / "metadata.json").write_text(json.dumps(meta))
    return Path(path)


def write_overlay(model: AlpamayoVLA, base: Path, path: Path) -> Path:
    """A streaming_ft export of ``model``'s action head, trained on ``base``."""
    save_overlay(model, path)
    return write_metadata(path, "streaming_ft", base)


def write_drafter(drafter: Drafter, base: Path, path: Path) -> Path:
    """A drafter export of ``drafter``, trained against the target ``base``."""
    save_drafter(drafter, path)
    return write_metadata(path, "drafter", base)
