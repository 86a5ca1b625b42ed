"""Reading the files a job is given (checkpoints, configs, prepared data): a file that is not what it
should be is a ``CorruptFileError`` naming the file and what was expected, never a parser's bare error.
Writing the files a job leaves: ``atomic_write`` (a same-folder temporary file, fsync, rename), so a
file appears under its name complete or not at all."""

from __future__ import annotations

import errno
import json
import os
from collections.abc import Callable
from pathlib import Path
from typing import Any, BinaryIO


class CorruptFileError(ValueError):
    """A file that exists but is not what it should be: truncated, garbage, malformed JSON."""


def size_of(path: Path) -> str:
    """``N bytes`` of a file, for messages (a truncated file shows in its size)."""
    try:
        return f"{path.stat().st_size} bytes"
    except OSError:
        return "size unknown"


def read_json_object(path: str | Path, expected: str) -> dict[str, Any]:
    """The JSON object in ``path``; a file that is not UTF-8 JSON, or holds another JSON value, is a
    ``CorruptFileError`` naming the file, where parsing stopped and ``expected`` (what it should be)."""
    path = Path(path)
    try:
        value = json.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as err:
        raise CorruptFileError(
            f"{path}: not UTF-8 text (byte {err.start}, {size_of(path)}); expected {expected}"
        ) from None
    except json.JSONDecodeError as err:
        raise CorruptFileError(
            f"{path}: not valid JSON ({err.msg} at line {err.lineno} column {err.colno}, "
            f"{size_of(path)}); expected {expected}"
        ) from None
    if not isinstance(value, dict):
        kind = type(value).__name__
        raise CorruptFileError(f"{path}: holds a JSON {kind}; expected {expected} (an object)")
    return value


def fsync_dir(folder: Path) -> None:
    """Make a rename in ``folder`` durable (the directory entry itself); a no-op where directories
    cannot be opened (some network filesystems)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write(path: str | Path, write: Callable[[BinaryIO], None]) -> Path:
    """``write(f)`` into ``<path>.tmp`` in ``path``'s own folder (so the rename never crosses a
    filesystem), fsync it, then rename it to ``path``: the file appears under its name complete or not
    at all, and what was there before stays whole until the new one replaces it. A write that fails
    (a full disk: ``ENOSPC``) removes the temporary file and is an ``OSError`` naming ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp")
    try:
        with open(tmp, "wb") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as err:
        tmp.unlink(missing_ok=True)
        if isinstance(err, OSError):
            why = err.strerror or str(err)
            full = " (the disk is full: free space and rerun)" if err.errno == errno.ENOSPC else ""
            kept = (
                "the previous file under that name is unchanged" if path.exists() else "nothing was written"
            )
            raise OSError(err.errno, f"{path}: could not be written: {why}{full}; {kept}") from err
        raise
    fsync_dir(path.parent)
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    """``text`` (UTF-8) as ``path``, written by ``atomic_write``."""
    return atomic_write(path, lambda f: f.write(text.encode("utf-8")))
