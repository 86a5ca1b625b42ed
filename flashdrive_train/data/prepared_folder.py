"""A prepared folder's own files: which prepare wrote, which are a user's, whether it is complete, and
what a damaged record does.

Prepare deletes nothing it did not write: a user's file where prepare would write (dataset/, parts/)
stops it before it writes anything, and so does a non-empty folder prepare never wrote into (no
settings.json). A complete folder is read without the write lock, so a read-only shared cache works. A
damaged record (``settings.json``, ``summary.json``, a manifest cut short) in the project's cache is
rebuilt under the lock (the folder is a cache); in a folder the user gave (``data.prepared_dir``) it is
named with the one command that clears it.
"""

from __future__ import annotations

import contextlib
import fcntl
import logging
import re
import shlex
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from ..files import CorruptFileError, read_json_object

log = logging.getLogger(__name__)

LOCK = ".prepare.lock"
SETTINGS, SUMMARY = "settings.json", "summary.json"
# every name prepare writes at the folder's top level
# (settings.json.tmp: its atomic write, files.atomic_write, in flight or cut short)
OWN = frozenset(
    {LOCK, SETTINGS, f"{SETTINGS}.tmp", SUMMARY, f".tmp-{SUMMARY}", "dataset", ".tmp-dataset", "parts"}
)
PART = re.compile(r"(\.tmp-)?part-\d{5}")
DATASET_FILES = re.compile(
    r"(data-\d{5}-of-\d{5}\.arrow|dataset_info\.json|state\.json|flashdrive_part\.json)"
)


def _listed(paths: list[Any]) -> str:
    return ", ".join(str(p) for p in paths[:5]) + (f" and {len(paths) - 5} more" if len(paths) > 5 else "")


def foreign(out: Path) -> list[Path]:
    """Files and folders where prepare writes (and later replaces) that prepare did not write."""
    if out.exists() and not out.is_dir():
        return [out]
    found = []
    for name in ("dataset", ".tmp-dataset"):
        if (out / name).exists():
            found += _foreign_in_dataset(out / name)
    if (out / "parts").exists():
        if not (out / "parts").is_dir():
            return [*found, out / "parts"]
        for part in sorted((out / "parts").iterdir()):
            found += _foreign_in_dataset(part) if PART.fullmatch(part.name) else [part]
    return found


def _foreign_in_dataset(folder: Path) -> list[Path]:
    if not folder.is_dir():
        return [folder]
    return [f for f in sorted(folder.iterdir()) if not (DATASET_FILES.fullmatch(f.name) and f.is_file())]


def remove_ours(folder: Path) -> None:
    """Delete a dataset folder prepare wrote, file by file: only names it writes, then the (now empty)
    folder; anything else in it makes this fail instead of going with it."""
    if not folder.exists():
        return
    for f in folder.iterdir():
        if DATASET_FILES.fullmatch(f.name) and f.is_file():
            f.unlink()
    try:
        folder.rmdir()
    except OSError as err:
        raise FileExistsError(
            f"{folder} holds files prepare did not write ({sorted(p.name for p in folder.iterdir())}); "
            "it deletes only its own: move them away"
        ) from err


def check_prepared_dir(out: Path, key: str = "data.prepared_dir") -> None:
    """Refuse a folder prepare may not write into: a file; user files where prepare writes; a
    non-empty folder that holds no settings.json (not one prepare wrote), naming what is there."""
    found = foreign(out)
    if found:
        raise FileExistsError(
            f"prepare: {out} holds files prepare did not write ({_listed(found)}); it deletes only what "
            f"it wrote, so point {key} at a new or empty folder"
        )
    if not out.is_dir() or (out / SETTINGS).exists():
        return
    others = sorted(p.name for p in out.iterdir() if p.name not in OWN)
    if others:
        raise FileExistsError(
            f"{key}={out}: holds {_listed(others)} and no {SETTINGS}, so it is not a prepared dataset; "
            f"expected a new, empty or prepared folder: point {key} at one (prepare writes dataset/, "
            f"{SETTINGS}, {SUMMARY} there)"
        )


def clear_command(out: Path) -> str:
    return f"rm -r {shlex.quote(str(out))}"


def read_record(path: Path, expected: str, out: Path, *, cache: bool, locked: bool) -> dict[str, Any] | None:
    """One of prepare's JSON records, or None when absent or, in the project's cache, damaged (deleted
    when ``locked``, so the caller rebuilds it). Damaged in a user's folder: a ``CorruptFileError``
    naming the file and the command that clears the folder."""
    if not path.is_file():
        return None
    try:
        return read_json_object(path, expected)
    except CorruptFileError as err:
        if not cache:
            raise CorruptFileError(
                f"{err}. This folder is not prepare's cache, so prepare deletes nothing in it: clear it "
                f"with `{clear_command(out)}` and run again"
            ) from None
        if locked:
            log.warning("prepare: %s; it is in the cache: deleting it and building it again", err)
            path.unlink()
        return None


def check_folder(out: Path, config_fp: str, *, cache: bool = False, locked: bool = False) -> None:
    """``check_prepared_dir``, then: a folder prepare wrote must be of these settings (its
    settings.json's fingerprint)."""
    check_prepared_dir(out)
    if not out.is_dir() or not any(out.iterdir()):
        return
    settings_path = out / SETTINGS
    exists = settings_path.is_file()
    record = read_record(settings_path, "prepare's settings record", out, cache=cache, locked=locked)
    if exists and record is None:
        return  # damaged, in the cache: rebuilt for these settings (the folder's name) under the lock
    recorded = (record or {}).get("fingerprint")
    if recorded is None and not any((out / n).exists() for n in ("dataset", "parts", SUMMARY)):
        return  # only a lock left by a prepare that stopped before writing
    if recorded != config_fp:
        raise FileExistsError(
            f"prepare: {out} holds data prepared with other settings ({settings_path}: fingerprint "
            f"{recorded}, these settings: {config_fp}); leave data.prepared_dir unset (each setting gets "
            "its own folder) or pick another"
        )


@contextlib.contextmanager
def write_lock(out: Path) -> Iterator[None]:
    """One prepare per folder at a time: two jobs started together (a sweep, sft + streaming_ft) wait
    for the first, then reuse its result instead of racing on the same parts."""
    with open(out / LOCK, "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        yield
