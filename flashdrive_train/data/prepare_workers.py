"""Loading clips, in worker processes when asked. Workers come from a forkserver, never a fork of
this process: a fork inherits whatever threads hold (a video decoder that ran here left
swscale's slice threads behind, and the forked child waited on them forever). Each worker gets
the source once, then clip ids over its own pipe, one at a time, so the parent always knows which
clip a worker holds: a worker that dies (a signal, a segfault in a decoder, the OOM killer) is
seen on its sentinel and its clip is known. (concurrent.futures' pool cannot say which clip
broke it, and on Python 3.11 a result that does not unpickle left its shutdown joining forever.)
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import multiprocessing.connection
import signal
from collections.abc import Iterator, Sequence
from typing import Any

from .clip import ClipError, ClipSource
from .clip_row import clip_to_row

_ATTEMPTS = 2  # a clip whose worker dies is tried once more in a fresh worker, then skipped


def _load_row(source: ClipSource, clip_id: str, cameras, size, spec) -> dict[str, Any] | ClipError:
    try:
        return clip_to_row(source.load(clip_id), cameras, size, spec)
    except ClipError as err:
        return err
    except Exception as err:
        err.add_note(f"prepare: while loading clip {clip_id}")
        raise


def _worker(conn, source: ClipSource, cameras, size, spec) -> None:
    """A worker's loop: a clip id in, ("row", row or ClipError) or ("error", exception) out; None or
    the parent's end closing stops it. Ctrl-C reaches the whole process group: the parent alone acts
    on it (it stops its workers), so a worker ignores SIGINT, and one whose parent is gone (its pipe
    closed: stopped, killed) ends quietly instead of printing a BrokenPipeError."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    while True:
        try:
            clip_id = conn.recv()
        except (EOFError, ConnectionResetError):
            return
        if clip_id is None:
            return
        try:
            reply = ("row", _load_row(source, clip_id, cameras, size, spec))
        except Exception as err:
            reply = ("error", err)
        try:
            _reply(conn, clip_id, reply)
        except (BrokenPipeError, ConnectionResetError):
            return


def _reply(conn, clip_id: str, reply: tuple[str, Any]) -> None:
    try:
        conn.send(reply)
    except (BrokenPipeError, ConnectionResetError):
        raise
    except Exception as err:  # it does not pickle: send what it said
        what = f"clip {clip_id}: {type(reply[1]).__name__}: {reply[1]} (not picklable: {err!r})"
        conn.send(("error", RuntimeError(what)))


def load_rows(
    source: ClipSource, ids: Sequence[str], cameras, size, spec, num_workers: int
) -> Iterator[tuple[str, dict[str, Any] | ClipError]]:
    """(clip_id, row or ClipError) in order; loading and encoding in ``num_workers`` processes.

    A clip whose worker dies is tried again in a fresh worker; if that one dies too, the clip is a
    ``worker_died`` ClipError (skipped, or an error with strict). Any other exception in a worker
    stops the prepare, naming the clip; so does a result that cannot be read back."""
    if num_workers <= 1:
        for clip_id in ids:
            yield clip_id, _load_row(source, clip_id, cameras, size, spec)
        return
    ctx = _worker_context()
    pending, results, attempts = list(ids), {}, dict.fromkeys(ids, 0)
    idle: list[tuple[Any, Any]] = []
    busy: dict[Any, tuple[Any, str]] = {}  # parent end of the pipe -> (process, the clip it holds)

    def start():
        mine, theirs = ctx.Pipe()
        proc = ctx.Process(target=_worker, args=(theirs, source, cameras, size, spec), daemon=True)
        proc.start()
        theirs.close()
        idle.append((mine, proc))

    try:
        for _ in range(min(num_workers, len(ids))):
            start()
        done = 0
        while done < len(ids):
            while idle and pending:
                conn, proc = idle.pop()
                clip_id = pending.pop(0)
                attempts[clip_id] += 1
                conn.send(clip_id)
                busy[conn] = (proc, clip_id)
            ready = set(multiprocessing.connection.wait([*busy, *(p.sentinel for p, _ in busy.values())]))
            for conn, (proc, clip_id) in list(busy.items()):
                if conn not in ready and proc.sentinel not in ready:
                    continue
                del busy[conn]
                try:
                    kind, value = conn.recv()  # a worker that sent its result, then died, still counts
                except EOFError:  # it died holding this clip
                    conn.close()
                    proc.join()
                    if attempts[clip_id] < _ATTEMPTS:
                        pending.insert(0, clip_id)
                    else:
                        how = f"the process loading it {_exit_text(proc.exitcode)}"
                        results[clip_id] = ClipError(clip_id, ClipError.WORKER_DIED, how)
                    start()
                    continue
                except Exception as err:
                    what = f"prepare: clip {clip_id}: its loader's result does not unpickle: {err!r}"
                    raise RuntimeError(what) from err
                if kind == "error":
                    raise value
                results[clip_id] = value
                idle.append((conn, proc))
            while done < len(ids) and ids[done] in results:
                yield ids[done], results.pop(ids[done])
                done += 1
    finally:
        _stop([*idle, *((c, p) for c, (p, _) in busy.items())])


def _stop(workers: Sequence[tuple[Any, Any]]) -> None:
    for conn, _ in workers:
        with contextlib.suppress(OSError):
            conn.send(None)
        conn.close()
    for _, proc in workers:
        proc.join(timeout=10)
        if proc.is_alive():  # still loading (the prepare stopped early): it is only ever ours to end
            proc.kill()
            proc.join()


def _worker_context() -> mp.context.BaseContext:
    ctx = mp.get_context("forkserver")
    # the server imports these once; each worker forks from it with them loaded
    ctx.set_forkserver_preload(
        [
            __name__,
            "flashdrive_train.data.prepare",
            "flashdrive_train.data.sources",
            "flashdrive_train.data.physical_ai_av",
        ]
    )
    return ctx


def _exit_text(code: int | None) -> str:
    if code is not None and code < 0:
        with_name = signal.Signals(-code).name if -code in signal.Signals._value2member_map_ else str(-code)
        return f"was killed by signal {with_name}"
    return f"exited with code {code}"
