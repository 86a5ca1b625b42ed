"""Static KV cache with per-slot mRoPE positions, shared by decode, verify, streaming and the expert."""

from __future__ import annotations

import torch
from torch import Tensor


class KVCache:
    """Keys and values of every cached token, per layer, plus each slot's 3-axis position, in buffers
    preallocated for ``capacity`` slots (allocated on the first write, which fixes batch, heads, dtype
    and device, or up front by ``allocate``): writes copy into them by index and reads are views, so
    decoding allocates nothing per token and the buffers keep their addresses for a clip's whole life
    (CUDA graphs).

    Invariants, holding between forwards (a forward writes the positions first, then layer by layer):
      * ``keys[i]`` and ``values[i]`` are views ``[B, n_kv, S, head_dim]`` of layer i's buffers, and
        ``positions`` a view ``[3, B, S]``, with ``S == length <= capacity``. Slots ``>= length`` hold
        no state: ``crop`` only moves ``length`` back, and a reader's scratch writes land there.
      * ``positions[:, b, s]`` is the position of slot ``s``. With ``pre_rope=False`` keys are stored
        already rotated at that position. With ``pre_rope=True`` keys are stored un-rotated and every
        reader rotates them at ``positions`` when it attends, so a key copied to another slot
        (``move``) takes that slot's position: positions belong to slots, not to tokens.
      * Appending T tokens writes slots ``[length, length + T)``; an ``index`` write overwrites slots
        ``< length``. Either way the same K/V at the same slots give the same attention outputs.
      * Appending past ``capacity`` raises (naming both lengths): size the cache from the prompt, the
        CoC, one draft block and the expert's action tokens (``inference.decode.cache_room``).
      * Writes (append, ``index``, ``move``) happen in place; ``read`` leaves slots ``< length``
        untouched. Never write into a cache whose buffers a pending backward saved: the VLM's cache is
        built without grad, and a read under grad mode concatenates instead of writing (so autograd
        keeps tensors of its own).
    """

    def __init__(
        self, num_layers: int, capacity: int, pre_rope: bool = False, bucket: int | None = None
    ) -> None:
        if capacity < 1:
            raise ValueError(f"KVCache: capacity must be >= 1 slot, got {capacity}")
        if bucket is not None and (bucket < 1 or pre_rope):
            raise ValueError(f"KVCache: bucket={bucket} needs a post-RoPE cache and >= 1 slot")
        self.capacity, self.pre_rope = capacity, pre_rope
        # readers past a non-empty cache attend over ``padded`` slots, the rest masked (TextModel): a
        # compiled decoder then sees one key length per bucket, not one per token (CUDA graphs)
        self.bucket = bucket
        self.length = 0
        self._k: list[Tensor | None] = [None] * num_layers
        self._v: list[Tensor | None] = [None] * num_layers
        self._pos: Tensor | None = None  # [3, B, capacity]

    def allocate(
        self, batch: int, kv_heads: int, head_dim: int, dtype: torch.dtype, device: torch.device
    ) -> KVCache:
        """Allocate every buffer now, outside any compiled region, and mark each a static address for
        torch.compile: CUDA-graph trees skip a graph that writes into an input they do not own unless
        it is static, and the decode, verify and expert graphs all write the cache. A later write's
        shapes must match (batch, heads, dtype)."""
        num_layers = len(self._k)
        self._pos = torch.zeros(3, batch, self.capacity, dtype=torch.long, device=device)
        self._k = [torch.zeros(batch, kv_heads, self.capacity, head_dim, dtype=dtype, device=device)]
        self._k += [torch.zeros_like(self._k[0]) for _ in range(num_layers - 1)]
        self._v = [torch.zeros_like(self._k[0]) for _ in range(num_layers)]
        for t in (self._pos, *self._k, *self._v):
            torch._dynamo.mark_static_address(t)
        return self

    @property
    def batch(self) -> int | None:
        """The batch its buffers hold (None before they are allocated)."""
        return None if self._pos is None else self._pos.shape[1]

    @property
    def positions(self) -> Tensor | None:
        return None if self._pos is None else self._pos[..., : self.length]

    @property
    def keys(self) -> list[Tensor | None]:
        return [None if k is None else k[:, :, : self.length] for k in self._k]

    @property
    def values(self) -> list[Tensor | None]:
        return [None if v is None else v[:, :, : self.length] for v in self._v]

    def write_positions(self, position_ids: Tensor, index: Tensor | None = None) -> Tensor:
        """Record the positions of T new tokens [3, B, T], appended or at slots ``index`` [T]; returns
        the positions of the whole cache. An append reserves its T slots for the layers' K/V."""
        if index is not None:
            self._require_slots()
            self.positions.index_copy_(-1, index, position_ids)
            return self.positions
        T = position_ids.shape[-1]
        self._check_room(T, "append")
        if self._pos is None:
            B = position_ids.shape[1]
            self._pos = position_ids.new_zeros(3, B, self.capacity)
        elif self._pos.shape[1] != position_ids.shape[1]:
            raise ValueError(
                f"KVCache holds batch {self._pos.shape[1]}, got positions of batch {position_ids.shape[1]}"
            )
        self._pos[..., self.length : self.length + T] = position_ids
        self.length += T
        return self.positions

    def update(self, layer: int, k: Tensor, v: Tensor, index: Tensor | None = None) -> tuple[Tensor, Tensor]:
        """Store layer ``layer``'s new k/v [B, n_kv, T, D] in the T slots the positions' append reserved
        (``index`` None) or at slots ``index``; return views of the layer's keys and values."""
        if self._k[layer] is None:
            B, n_kv, _, D = k.shape
            self._k[layer] = k.new_zeros(B, n_kv, self.capacity, D)
            self._v[layer] = v.new_zeros(B, n_kv, self.capacity, v.shape[-1])
        keys, values = self._k[layer][:, :, : self.length], self._v[layer][:, :, : self.length]
        if index is None:
            keys[:, :, -k.shape[2] :] = k
            values[:, :, -v.shape[2] :] = v
        else:
            keys.index_copy_(2, index, k)
            values.index_copy_(2, index, v)
        return keys, values

    def read(self, layer: int, k: Tensor, v: Tensor) -> tuple[Tensor, Tensor]:
        """The layer's cached keys/values followed by k/v [B, n_kv, T, D], slots ``< length`` untouched.

        Without grad, k/v go to the scratch slots ``[length, length + T)`` and views come back (no
        allocation: the expert's Euler steps); under grad mode the result is a new concatenation, so
        the buffers are never part of a graph that a later write would invalidate. So is a read in
        another dtype than the cache's (fp32 masters of a trained expert over a bf16 backbone's
        cache): the concatenation promotes the cache to the reader's dtype rather than rounding the
        reader's keys to the cache's."""
        if self._k[layer] is None:
            return k, v
        keys, values = self._k[layer], self._v[layer]
        n, T = self.length, k.shape[2]
        if torch.is_grad_enabled() or k.dtype != keys.dtype:
            return torch.cat((keys[:, :, :n], k), 2), torch.cat((values[:, :, :n], v), 2)
        self._check_room(T, "read with")
        keys[:, :, n : n + T], values[:, :, n : n + T] = k, v
        return keys[:, :, : n + T], values[:, :, : n + T]

    def padded(self, length: int) -> int:
        """``length`` rounded up to a multiple of ``bucket`` (at most ``capacity``): the key slots a
        bucketed reader attends over."""
        if self.bucket is None:
            return length
        return min(self.capacity, -(-length // self.bucket) * self.bucket)

    def write_slots(
        self, layer: int, k: Tensor, v: Tensor, slots: Tensor, upto: int
    ) -> tuple[Tensor, Tensor]:
        """Write layer ``layer``'s k/v [B, n_kv, T, D] at slots [T] (a tensor: no Python int of the
        length reaches a compiled graph) and return views of its first ``upto`` slots. The caller
        keeps ``length`` and masks every slot it must not read (a read's scratch slots included)."""
        if self._k[layer] is None:
            B, n_kv, _, D = k.shape
            self._k[layer] = k.new_zeros(B, n_kv, self.capacity, D)
            self._v[layer] = v.new_zeros(B, n_kv, self.capacity, v.shape[-1])
        keys, values = self._k[layer], self._v[layer]
        keys.index_copy_(2, slots, k)
        values.index_copy_(2, slots, v)
        return keys[:, :, :upto], values[:, :, :upto]

    def crop(self, length: int) -> None:
        """Keep the first ``length`` slots (no-op past the current length); the buffers stay."""
        self.length = max(0, min(length, self.length))

    def clear(self) -> None:
        """Empty the cache and keep its buffers (the next clip of the same shape reuses them)."""
        self.length = 0

    def move(self, src: Tensor, dst: Tensor) -> None:
        """Copy every layer's K/V from slots ``src`` to slots ``dst`` (overlap allowed), in place;
        positions stay with their slots, so the moved keys are read at their new slots' positions."""
        if not self.pre_rope:
            raise ValueError(
                "KVCache.move needs pre_rope=True: post-RoPE keys keep their old slots' rotation"
            )
        self._require_slots()
        for t in (*self.keys, *self.values):
            t.index_copy_(2, dst, t.index_select(2, src))  # index_select copies, so overlap is safe

    def _check_room(self, T: int, what: str) -> None:
        if self.length + T > self.capacity:
            raise ValueError(
                f"KVCache full: cannot {what} {T} tokens at length {self.length}, capacity "
                f"{self.capacity}; size it for prompt + CoC + draft block + action tokens"
            )

    def _require_slots(self) -> None:
        if self.length == 0:
            raise ValueError("cannot write at explicit slots of an empty cache; append first")
