"""KV cache with per-slot mRoPE positions, shared by decode, streaming and the action expert."""

from __future__ import annotations

import torch
from torch import Tensor


class KVCache:
    """Keys and values of every cached token, per layer, plus each slot's 3-axis position.

    Invariants, holding between forwards (a forward writes the positions first, then layer by layer):
      * ``keys[i]`` and ``values[i]`` are ``[B, n_kv, S, head_dim]`` for every layer, and
        ``positions`` is ``[3, B, S]`` with ``S == length``.
      * ``positions[:, b, s]`` is the position of slot ``s``. With ``pre_rope=False`` keys are stored
        already rotated at that position. With ``pre_rope=True`` keys are stored un-rotated and every
        reader rotates them at ``positions`` when it attends, so a key copied to another slot
        (``move``) takes that slot's position: positions belong to slots, not to tokens.
      * Writes (append, ``index`` writes, ``move``) mutate the cache; ``read`` never does. Index writes
        and ``move`` happen in place, so do not write into a cache whose tensors a pending backward
        still needs (the VLM's cache is built without grad).
    """

    def __init__(self, num_layers: int, pre_rope: bool = False) -> None:
        self.pre_rope = pre_rope
        self.keys: list[Tensor | None] = [None] * num_layers
        self.values: list[Tensor | None] = [None] * num_layers
        self.positions: Tensor | None = None

    @property
    def length(self) -> int:
        return 0 if self.positions is None else self.positions.shape[-1]

    def write_positions(self, position_ids: Tensor, index: Tensor | None = None) -> Tensor:
        """Record the positions of T new tokens [3, B, T], appended or at slots ``index`` [T]; returns
        the positions of the whole cache."""
        if index is None:
            if self.positions is None:  # own the storage: index writes later mutate it in place
                self.positions = position_ids.clone(memory_format=torch.contiguous_format)
            else:
                self.positions = torch.cat((self.positions, position_ids), -1)
        else:
            self._require_slots()
            self.positions.index_copy_(-1, index, position_ids)
        return self.positions

    def update(self, layer: int, k: Tensor, v: Tensor, index: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Store layer ``layer``'s new k/v [B, n_kv, T, D] (appended, or at slots ``index``); return the
        layer's full keys and values."""
        if index is None:
            if self.keys[layer] is None:
                self.keys[layer], self.values[layer] = k, v
            else:
                self.keys[layer] = torch.cat((self.keys[layer], k), 2)
                self.values[layer] = torch.cat((self.values[layer], v), 2)
        else:
            self.keys[layer].index_copy_(2, index, k)
            self.values[layer].index_copy_(2, index, v)
        return self.keys[layer], self.values[layer]

    def read(self, layer: int, k: Tensor, v: Tensor) -> tuple[Tensor, Tensor]:
        """The layer's cached keys/values followed by k/v, without writing anything."""
        if self.keys[layer] is None:
            return k, v
        return torch.cat((self.keys[layer], k), 2), torch.cat((self.values[layer], v), 2)

    def crop(self, length: int) -> None:
        """Keep the first ``length`` slots."""
        if self.positions is None:
            return
        self.positions = self.positions[..., :length]
        self.keys = [None if k is None else k[:, :, :length] for k in self.keys]
        self.values = [None if v is None else v[:, :, :length] for v in self.values]

    def move(self, src: Tensor, dst: Tensor) -> None:
        """Copy every layer's K/V from slots ``src`` to slots ``dst`` (overlap allowed); positions stay
        with their slots, so the moved keys are read at their new slots' positions."""
        if not self.pre_rope:
            raise ValueError(
                "KVCache.move needs pre_rope=True: post-RoPE keys keep their old slots' rotation"
            )
        self._require_slots()
        for store in (self.keys, self.values):
            for t in store:
                t.index_copy_(2, dst, t.index_select(2, src))  # index_select copies, so overlap is safe

    def _require_slots(self) -> None:
        if self.positions is None:
            raise ValueError("cannot write at explicit slots of an empty cache; append first")
