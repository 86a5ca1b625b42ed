"""Which base an export was trained on, and whether it may be applied to a given one (docs/design.md,
export contract).

Every export of a job that starts from a base (``streaming_ft``'s overlay, the drafter) records the
base's fingerprint in its ``metadata.json`` (``base_fingerprint``); applying it to a base recomputes
that base's fingerprint and refuses a mismatch, naming both folders. An export without
``metadata.json`` is refused too: nothing says which base it belongs to (the project writes one with
every export; the refusal says how to vouch for a foreign one).

The fingerprint is cheap for a 10B checkpoint, never a hash of every weight byte: a sha256 over the
base's ``config.json`` (parsed, so formatting does not count), every tensor's name, dtype and shape
(the safetensors headers) and a content sample, ``SAMPLES`` windows of ``SAMPLE_BYTES`` bytes at evenly
spaced offsets of every tensor's data, so two bases of one architecture (another seed, another
fine-tune) differ. It does not depend on the folder's path or on how the weights are sharded; a copy
cast to another dtype is another base.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import torch
from safetensors import safe_open

from ..files import read_json_object
from .loading import CheckpointMismatchError, read_config_json, safetensors_files, stored_tensors

SCHEME = "fdfp1"  # bump when what the fingerprint covers changes: old records then name their scheme
SAMPLES = 4
SAMPLE_BYTES = 64
METADATA = "metadata.json"
# the argument that takes an export of each job (what a refusal tells the user to pass instead)
ARGUMENT_OF_JOB = {"streaming_ft": "streaming_ft", "drafter": "drafter", "sft": "base"}


def _safetensors_header(file: Path) -> tuple[int, dict[str, Any]]:
    """(offset of the data, header) of a safetensors file (its 8-byte length, then JSON)."""
    try:
        with open(file, "rb") as f:
            n = int.from_bytes(f.read(8), "little")
            header = json.loads(f.read(n))
        return 8 + n, header
    except (OSError, ValueError) as err:
        raise CheckpointMismatchError(f"{file}: not a readable safetensors file ({err})") from None


def _sample_offsets(nbytes: int) -> list[int]:
    if nbytes <= SAMPLE_BYTES:
        return [0]
    return sorted({i * (nbytes - SAMPLE_BYTES) // (SAMPLES - 1) for i in range(SAMPLES)})


def base_fingerprint(path: str | Path) -> str:
    """The fingerprint of a checkpoint directory (module docstring): ``"<SCHEME>:<32 hex digits>"``."""
    path = Path(path)
    tensors: dict[str, list] = {}
    for file, keys in safetensors_files(path).items():
        start, header = _safetensors_header(file)
        names = keys if keys is not None else [k for k in header if k != "__metadata__"]
        with open(file, "rb") as f:
            for name in names:
                entry = header[name]
                begin, end = entry["data_offsets"]
                sample = hashlib.sha256()
                for off in _sample_offsets(end - begin):
                    f.seek(start + begin + off)
                    sample.update(f.read(min(SAMPLE_BYTES, end - begin - off)))
                tensors[name] = [entry["dtype"], list(entry["shape"]), sample.hexdigest()]
    key = {"config": read_config_json(path), "tensors": sorted(tensors.items())}
    return f"{SCHEME}:{hashlib.sha256(json.dumps(key, sort_keys=True).encode()).hexdigest()[:32]}"


def read_export_metadata(export: Path) -> dict[str, Any] | None:
    """An export's ``metadata.json``, or None when it has none."""
    file = Path(export) / METADATA
    if not file.is_file():
        return None
    return read_json_object(file, "an export's metadata (job, step, base_fingerprint, ...)")


def is_dflash_config(d: dict[str, Any]) -> bool:
    """Whether a ``config.json`` dict is a DFlash drafter's (``model.drafter.dflash_config``)."""
    return "dflash_config" in d or "DFlashDraftModel" in (d.get("architectures") or [])


def export_kind(path: str | Path) -> tuple[str | None, str]:
    """(the job that wrote an export, what says so): ``metadata.json``'s ``job``; without one,
    "drafter" for a DFlash config.json, else None (unknown)."""
    path = Path(path)
    meta = read_export_metadata(path)
    if meta is not None and meta.get("job"):
        return str(meta["job"]), f"its {METADATA} says job={meta['job']}"
    if (path / "config.json").is_file() and is_dflash_config(read_config_json(path)):
        return "drafter", "its config.json is a DFlash drafter's"
    return None, ""


def check_kind(export: Path, kind: str, arg: str) -> None:
    """Refuse an export of another job than ``kind`` given as ``arg=``, saying what to pass instead."""
    found, why = export_kind(export)
    if found is None or found == kind:
        return
    instead = ARGUMENT_OF_JOB.get(found)
    hint = f"pass it as {instead}={export}" if instead else f"give a `{kind}` export"
    raise CheckpointMismatchError(f"{arg}={export} is a `{found}` export ({why}), not a `{kind}` one: {hint}")


def check_recorded_base(export: Path, base: Path, actual: str, kind: str, arg: str) -> None:
    """The base fingerprint ``export`` records must be ``actual``, ``base``'s (module docstring)."""
    meta = read_export_metadata(export)
    vouch = (
        f'if you know it was trained on base={base}, write {export / METADATA} with {{"job": "{kind}", '
        f'"base_fingerprint": "{actual}"}}'
    )
    if meta is None:
        raise CheckpointMismatchError(
            f"{arg}={export} has no {METADATA}, so nothing says which base it was trained on (this project "
            f"writes one with every export); refused for base={base}. To use it anyway: {vouch}"
        )
    recorded = meta.get("base_fingerprint")
    if recorded is None:
        raise CheckpointMismatchError(
            f"{arg}={export}: its {METADATA} records no base_fingerprint (written before exports recorded "
            f"their base; parent_checkpoint={meta.get('parent_checkpoint')}); refused for base={base}. "
            f"Retrain it (a cached build: delete its run folder to rebuild it), or {vouch}"
        )
    if recorded != actual:
        raise CheckpointMismatchError(
            f"{arg}={export} was trained on another base: its {METADATA} records base_fingerprint "
            f"{recorded} (parent_checkpoint={meta.get('parent_checkpoint')}), but base={base} has {actual}"
        )


def iter_tensors(path: Path, files: list[Path] | None = None) -> Iterator[tuple[str, torch.Tensor]]:
    """(name, tensor) of a checkpoint directory (or of ``files``), one tensor in memory at a time."""
    by_file: dict[Path, list[str]] = {}
    if files is None:
        for name, spec in stored_tensors(path).items():
            by_file.setdefault(spec.file, []).append(name)
    else:
        for file in files:
            with safe_open(str(file), framework="pt") as f:
                by_file[file] = list(f.keys())
    for file, names in by_file.items():
        with safe_open(str(file), framework="pt") as f:
            for name in names:
                yield name, f.get_tensor(name)


def nonfinite(tensors: Iterator[tuple[str, torch.Tensor]] | dict[str, torch.Tensor]) -> list[str]:
    """Names of the floating tensors holding a NaN or an infinity."""
    items = tensors.items() if isinstance(tensors, dict) else tensors
    return [k for k, v in items if v.is_floating_point() and not bool(torch.isfinite(v).all())]


def refuse_nonfinite(export: Path, bad: list[str], arg: str, base: Path | None = None) -> None:
    if bad:
        shown = ", ".join(bad[:5]) + (f" and {len(bad) - 5} more" if len(bad) > 5 else "")
        target = f" (for base={base})" if base is not None else ""
        raise CheckpointMismatchError(
            f"{arg}={export}{target}: {len(bad)} tensors hold NaN or inf, e.g. {shown}; a training run "
            "that diverged exported them"
        )
