"""Peak tensor memory of a piece of CPU work, for checking ``model/memory.py``'s estimates.

torch's CPU allocator keeps no statistics (``torch.cuda.max_memory_allocated`` has no CPU twin), and
the profiler's ``profile_memory`` events did not add up on CPU (a handful of events for a workload of
more allocations), so ``LiveTensorBytes`` counts for itself: a ``TorchDispatchMode`` that sees every
op's outputs, adds the bytes of each storage an op creates (not a view of, or a write into, one of
its inputs) and subtracts them when the storage is freed (a weakref finalizer). Backward runs
through the mode too (the autograd engine carries it), as does activation checkpointing's
recomputation. Tensors that existed before the mode are the caller's to add (``storage_bytes``).
"""

from __future__ import annotations

import weakref
from collections.abc import Callable, Iterable

import torch
from torch.utils._python_dispatch import TorchDispatchMode, _disable_current_modes
from torch.utils._pytree import tree_leaves


def storage_bytes(tensors: Iterable[torch.Tensor]) -> int:
    """Bytes of the distinct storages under ``tensors``."""
    return sum({t.untyped_storage().data_ptr(): t.untyped_storage().nbytes() for t in tensors}.values())


class LiveTensorBytes(TorchDispatchMode):
    """``peak``: the most bytes of tensors created under the mode alive at once; ``phase_peak``: the
    same per ``phase`` (a label the caller sets as the work goes)."""

    def __init__(self) -> None:
        super().__init__()
        self.live: dict[int, int] = {}
        self.current = self.peak = 0
        self.phase: str | None = None
        self.phase_peak: dict[str | None, int] = {}

    def _free(self, key: int) -> None:
        self.current -= self.live.pop(key, 0)

    def _add(self, t: torch.Tensor, inputs: set[int] | None = None) -> None:
        storage = t.untyped_storage()
        key = storage.data_ptr()
        if not key or key in self.live or (inputs is not None and key in inputs):
            return
        self.live[key] = storage.nbytes()
        self.current += storage.nbytes()
        self.peak = max(self.peak, self.current)
        self.phase_peak[self.phase] = max(self.phase_peak.get(self.phase, 0), self.current)
        weakref.finalize(storage, self._free, key)

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        outs = [t for t in tree_leaves(out) if isinstance(t, torch.Tensor) and t.device.type == "cpu"]
        if outs:
            inputs = {
                t.untyped_storage().data_ptr()
                for t in tree_leaves((args, kwargs))
                if isinstance(t, torch.Tensor)
            }
            for t in outs:
                self._add(t, inputs)
        return out

    def host_side(self, fn: Callable) -> Callable:
        """``fn`` run outside the mode, its tensor outputs counted once: work a GPU run does in host
        memory (image preprocessing), of which only the result reaches the device."""

        def wrapped(*args, **kwargs):
            with _disable_current_modes():
                out = fn(*args, **kwargs)
            for t in tree_leaves(out):
                if isinstance(t, torch.Tensor):
                    self._add(t)
            return out

        return wrapped
