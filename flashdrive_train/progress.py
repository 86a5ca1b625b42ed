"""Progress of the long loops (evaluations, the eval job's rows x clips, checkpoint shards, data
preparation): ``track`` wraps a loop, ``counting`` hands out an ``advance(n)`` where a loop counts more
than one item at a time; every such loop goes through one of them.

In a terminal it is a live rich bar with counts, elapsed time and ETA; loops nested inside a tracked
loop add their bar to the same display (and drop it when done). Anywhere else (a log file, a SLURM job,
pytest's capture) it writes plain log lines at a bounded rate (``PlainLines``), never one per item nor
carriage returns. Only rank 0 shows anything: under DDP every other rank iterates silently.
"""

from __future__ import annotations

import logging
import math
import os
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TypeVar

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TaskProgressColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)

log = logging.getLogger(__name__)
T = TypeVar("T")
_now = time.monotonic  # the plain lines' clock (a name of its own, so a test can replace it alone)


@dataclass(frozen=True)
class PlainLines:
    """When a loop writes a plain line (not in a terminal): at its start, each time another
    ``every_fraction`` of its total is done, after an item once ``every_seconds`` passed since its last
    line (slow items, or a loop of unknown length), and at its end."""

    every_fraction: float = 0.1
    every_seconds: float = 60.0

    def __post_init__(self) -> None:
        if not 0 < self.every_fraction <= 1 or self.every_seconds <= 0:
            raise ValueError(
                f"PlainLines(every_fraction={self.every_fraction}, every_seconds={self.every_seconds}): "
                "expected 0 < every_fraction <= 1 and every_seconds > 0"
            )


PLAIN_LINES = PlainLines()

_display: Progress | None = None  # the live display of the outermost tracked loop, in a terminal


def track(
    iterable: Iterable[T],
    description: str,
    total: int | None = None,
    *,
    unit: str = "items",
    console: Console | None = None,
    plain: PlainLines = PLAIN_LINES,
) -> Iterator[T]:
    """Yield exactly the items of ``iterable`` while showing ``description`` and how many of ``total``
    (default ``len(iterable)`` where it has one) are done (see ``counting``)."""
    if total is None and hasattr(iterable, "__len__"):
        total = len(iterable)  # type: ignore[arg-type]
    with counting(description, total, unit=unit, console=console, plain=plain) as advance:
        for item in iterable:
            yield item
            advance()


@contextmanager
def counting(
    description: str,
    total: int | None,
    *,
    unit: str = "items",
    console: Console | None = None,
    plain: PlainLines = PLAIN_LINES,
    enabled: bool = True,
    note: Callable[[], str] | None = None,
) -> Iterator[Callable[[int], None]]:
    """``advance(n=1)`` for a loop that counts ``total`` ``unit`` (None: unknown) under
    ``description``. ``console`` (default rich's global console, the one Lightning's progress bar draws
    on) decides a live bar (a terminal) or plain lines; nothing is shown when ``enabled`` is false,
    ``total`` is 0 or this is not rank 0. ``note`` adds its text to each plain line (a training
    run's loss, learning rate and throughput; a bar in a terminal has its own)."""
    if not enabled or total == 0 or _rank() != 0:
        yield lambda n=1: None
        return
    console = console or _default_console()
    if _display is not None or console.is_terminal:
        with _rich(description, total, console) as advance:
            yield advance
    else:
        with _plain(description, total, unit, plain, note) as advance:
            yield advance


def _rank() -> int:
    """This process's global rank: Lightning's once it is imported (its strategies set it), else what
    a launcher put in the environment (the variables Lightning reads at import); so that loading a
    checkpoint need not import Lightning."""
    lightning = sys.modules.get("lightning.fabric.utilities.rank_zero")
    if lightning is not None:
        return int(getattr(lightning.rank_zero_only, "rank", 0))
    for key in ("RANK", "LOCAL_RANK", "SLURM_PROCID", "JSM_NAMESPACE_RANK"):
        if os.environ.get(key) is not None:
            return int(os.environ[key])
    return 0


def _default_console() -> Console:
    from rich import get_console

    return get_console()


@contextmanager
def _rich(description: str, total: int | None, console: Console) -> Iterator[Callable[[int], None]]:
    """A task on the live display: its own display when outermost, else the outer loop's."""
    global _display
    outermost = _display is None
    if outermost:
        _display = Progress(
            TextColumn("[progress.description]{task.description}"),
            BarColumn(),
            MofNCompleteColumn(),
            TaskProgressColumn(),
            TimeElapsedColumn(),
            TextColumn("ETA"),
            TimeRemainingColumn(),
            console=console,
        )
    display = _display
    task = display.add_task(description, total=total)
    try:
        with _live(display) if outermost else _nothing():
            yield lambda n=1: display.advance(task, n)
    finally:
        if outermost:
            _display = None
        else:
            display.remove_task(task)


@contextmanager
def _nothing() -> Iterator[None]:
    yield


@contextmanager
def _live(display: Progress) -> Iterator[None]:
    """The display running, with the log handlers that write to the terminal's stdout/stderr pointed
    at the display's redirected streams meanwhile, so that log lines print above the bar instead of
    through it."""
    original = {id(sys.stdout): "stdout", id(sys.stderr): "stderr"}
    display.start()
    moved = [
        (h, h.stream)
        for h in logging.getLogger().handlers
        if type(h) is logging.StreamHandler and id(h.stream) in original
    ]
    try:
        for h, stream in moved:
            h.setStream(getattr(sys, original[id(stream)]))
        yield
    finally:
        for h, stream in moved:
            h.setStream(stream)
        display.stop()


@contextmanager
def _plain(
    description: str, total: int | None, unit: str, plain: PlainLines, note: Callable[[], str] | None = None
) -> Iterator[Callable[[int], None]]:
    """Plain lines (``PlainLines``): a line when the count passes another ``every_fraction`` of the
    total, or ``every_seconds`` after the last line; a loop that ends short of its total (or has
    none) ends with a done line."""
    start = _now()
    last, done = start, 0
    marks = 1 / plain.every_fraction  # a line each time done * marks / total passes an integer
    _line(description, 0, total, unit, 0.0)

    def advance(n: int = 1) -> None:
        nonlocal last, done
        before, done = done, done + n
        now = _now()
        passed_mark = total is not None and math.floor(done * marks / total) > math.floor(
            before * marks / total
        )
        if done == total or passed_mark or now - last >= plain.every_seconds:
            _line(description, done, total, unit, now - start, note=note() if note else "")
            last = now

    yield advance
    if done != total:
        _line(description, done, total, unit, _now() - start, finished=True)


def _line(
    description: str,
    done: int,
    total: int | None,
    unit: str,
    elapsed: float,
    finished: bool = False,
    note: str = "",
) -> None:
    """One plain line: ``done/total unit (pct), elapsed, ETA`` and the ``note``; without a total (or
    for a loop that ended short of it, ``finished``) the count and the elapsed time."""
    note = f"; {note}" if note else ""
    if total is None or finished:
        count = f"{done}" if total is None else f"{done} of {total}"
        done_ = " (done)" * finished
        log.info("%s: %s %s, %s elapsed%s%s", description, count, unit, _clock(elapsed), done_, note)
        return
    eta = f", ETA {_clock(elapsed / done * (total - done))}" if 0 < done < total else ""
    pct = 100.0 * done / total
    line = "%s: %d/%d %s (%.0f%%), %s elapsed%s%s"
    log.info(line, description, done, total, unit, pct, _clock(elapsed), eta, note)


def _clock(seconds: float) -> str:
    """``12.3s`` under a minute, else ``h:mm:ss``."""
    if seconds < 60:
        return f"{seconds:.1f}s"
    s = round(seconds)
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"
