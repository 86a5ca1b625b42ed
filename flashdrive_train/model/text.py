"""Qwen3-VL text decoder: GQA with q/k RMSNorm, interleaved mRoPE, SwiGLU, DeepStack injection.

The same module is the VLM's language model and (built with ``with_embeddings=False`` from the
expert's config) the action expert, which reads the VLM's per-layer cache through ``TextModel.read``
without modifying it. The DFlash drafter's layers are
the same ``DecoderLayer`` too, attending over an extra context (``Attend.over_context``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch.nn.attention.bias import CausalBias, causal_lower_right
from torch.utils.checkpoint import checkpoint

from flashdrive_train.model.config import TextConfig
from flashdrive_train.model.kv_cache import KVCache
from flashdrive_train.model.rope import MRoPE, apply_rope


class RMSNorm(nn.Module):
    def __init__(self, dim: int, eps: float = 1e-6) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(dim))
        self.eps = eps

    def forward(self, x: Tensor) -> Tensor:
        # normalise in fp32, scale in the input dtype (transformers' rounding order)
        xf = x.float()
        xf = xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + self.eps)
        return self.weight * xf.to(x.dtype)


def causal_mask(q_slots: Tensor, kv_len: int, key_padding: Tensor | None = None) -> Tensor:
    """Bool mask [B or 1, 1, T, kv_len]: query t sees key slots <= q_slots[t] that are not padding.

    q_slots [T] are the queries' own slots among the keys; key_padding [B, kv_len] is 1/True for real
    tokens (a transformers-style 2D attention mask over cache + new tokens).
    """
    mask = torch.arange(kv_len, device=q_slots.device) <= q_slots[:, None]  # [T, S]
    mask = mask[None, None]
    if key_padding is not None:
        mask = mask & key_padding.bool()[:, None, None, :]
    return mask


def chunk_causal_mask(T: int, kv_len: int, device: torch.device) -> Tensor:
    """T queries that are the last T of ``kv_len`` keys, causal among themselves (a verify block, a
    chunk appended to a cache). On CUDA in eager a ``CausalBias``, which reaches the flash kernel with
    nothing materialised; elsewhere the [1, 1, T, S] bool block, which is what ``CausalBias`` itself
    falls back to on CPU, and which torch.compile traces (it cannot trace ``CausalBias``: the whole
    forward would fall back to eager)."""
    if device.type == "cuda" and not torch.compiler.is_compiling():
        return causal_lower_right(T, kv_len)
    return causal_mask(torch.arange(kv_len - T, kv_len, device=device), kv_len)


def attention(
    q: Tensor, k: Tensor, v: Tensor, mask: Tensor | None = None, is_causal: bool = False, gqa: bool = False
) -> Tensor:
    """SDPA of q [B, H, T, D] over k/v [B, n_kv, S, D]; GQA through SDPA's ``enable_gqa``, so no KV head
    is ever copied. ``mask`` is what the call needs and no more:

      * None: every key (one decoded token or the expert over a valid cache prefix), or with
        ``is_causal`` plain causal, T == S (a prefill from an empty cache);
      * ``causal_lower_right(T, S)`` (``chunk_causal_mask`` on CUDA): the T queries are the last T of
        the S keys, causal among themselves, not materialised (the flash kernel in half precision);
      * bool [B|1, 1, T, S], True = may attend: padding, a streaming step's [Q, P] block, a verify
        block's [T, S] elsewhere, hidden slots.

    On CUDA the first two run the flash kernel; a bool mask runs SDPA's memory-efficient kernel, which
    takes a mask but not GQA (flash takes GQA but no mask), else the call would fall to the math kernel
    (fp32 scores, materialised): there (``pack_gqa``) the query heads sharing a KV head are packed as
    rows of one head, q [B, n_kv, rep * T, D] under the mask repeated per packed head, so no K/V is
    copied (a bucketed decode reads the whole padded cache under a mask every token). ``gqa``: k/v
    have fewer heads than q (the module's config says so: a shape comparison would be symbolic under
    torch.compile, and SDPA takes a plain bool only).
    """
    if gqa and pack_gqa(q, mask):
        B, H, T, D = q.shape
        n_kv = k.shape[1]
        rep = H // n_kv
        # query head h reads KV head h // rep (SDPA's GQA): rows (r, t) of packed head g are head g*rep+r
        packed = q.reshape(B, n_kv, rep * T, D)
        rows = mask.expand(*mask.shape[:2], T, mask.shape[-1]).repeat(1, 1, rep, 1)
        y = F.scaled_dot_product_attention(packed, k, v, attn_mask=rows)
        return y.reshape(B, H, T, D)
    return F.scaled_dot_product_attention(q, k, v, attn_mask=mask, is_causal=is_causal, enable_gqa=gqa)


def pack_gqa(q: Tensor, mask: Tensor | None) -> bool:
    """Whether a GQA call packs its query heads per KV head: a tensor mask on CUDA (see ``attention``).
    The CPU's math kernel handles GQA itself, so elsewhere nothing changes."""
    return q.is_cuda and isinstance(mask, Tensor) and not isinstance(mask, CausalBias)


@dataclass(kw_only=True)
class Attend:
    """What every layer needs from one forward, computed once by a ``TextModel`` mode (or, for the
    drafter, by ``over_context``); each sets only the fields its call needs."""

    cos: Tensor  # rotation of the new tokens [B, T, D]
    sin: Tensor
    kv_cos: Tensor | None = None  # rotation of all keys read, for a pre-RoPE cache or a context
    kv_sin: Tensor | None = None
    mask: Tensor | None = None  # bool [B|1, 1, T|1, S], a CausalBias, or None: see ``attention``
    row_ok: Tensor | None = None  # [B|1, 1, T, 1]: False where the given mask allowed no key at all
    is_causal: bool = False
    # the new K/V are appended to the cache, written at its slots ``cache_index``, or, with
    # ``write_cache`` False, read after it and not kept
    cache: KVCache | None = None
    cache_index: Tensor | None = None
    write_cache: bool = True
    # [B, C, hidden]: states whose keys/values (projected by each layer) come before the new tokens'
    # and which ask no queries (DFlash's fused target context); not combined with a cache
    context: Tensor | None = None
    # a bucketed cache (``KVCache.bucket``): the new K/V's slots [T] and the key slots read (padded)
    slots: Tensor | None = None
    kv_len: int | None = None

    @classmethod
    def over_context(
        cls, context: Tensor, cos: Tensor, sin: Tensor, key_mask: Tensor | None = None
    ) -> Attend:
        """T new tokens attending, with no causal mask, over the C ``context`` entries and themselves.

        cos/sin [B, C + T, D] rotate the keys (context first); the queries take the last T. key_mask
        [B, C + T] bool, True = may attend; every query must be allowed at least one key.
        """
        C = context.shape[1]
        mask = None if key_mask is None else key_mask[:, None, None, :]
        return cls(cos=cos[:, C:], sin=sin[:, C:], kv_cos=cos, kv_sin=sin, mask=mask, context=context)


class TextAttention(nn.Module):
    def __init__(self, cfg: TextConfig, layer_idx: int) -> None:
        super().__init__()
        self.layer_idx = layer_idx
        self.n_heads, self.n_kv = cfg.num_attention_heads, cfg.num_key_value_heads
        self.head_dim = cfg.head_dim
        bias = cfg.attention_bias
        self.q_proj = nn.Linear(cfg.hidden_size, self.n_heads * self.head_dim, bias=bias)
        self.k_proj = nn.Linear(cfg.hidden_size, self.n_kv * self.head_dim, bias=bias)
        self.v_proj = nn.Linear(cfg.hidden_size, self.n_kv * self.head_dim, bias=bias)
        self.o_proj = nn.Linear(self.n_heads * self.head_dim, cfg.hidden_size, bias=bias)
        self.q_norm = RMSNorm(self.head_dim, cfg.rms_norm_eps)
        self.k_norm = RMSNorm(self.head_dim, cfg.rms_norm_eps)

    @torch.no_grad()
    def fuse(self) -> None:
        """Replace q/k/v_proj by one ``qkv_proj`` (one matmul instead of three; inference only: the
        state dict's names change, so checkpoints are written from the unfused model)."""
        if hasattr(self, "qkv_proj"):
            return
        parts = (self.q_proj, self.k_proj, self.v_proj)
        self.qkv_proj = _concat_linear(parts)
        self.qkv_split = [p.out_features for p in parts]
        del self.q_proj, self.k_proj, self.v_proj

    def _qkv(self, x: Tensor, context: Tensor | None) -> tuple[Tensor, Tensor, Tensor]:
        """Queries of ``x`` [B, T, hidden]; keys and values of ``context`` (if any) followed by ``x``."""
        kv_in = x if context is None else torch.cat([context, x], 1)
        if hasattr(self, "qkv_proj"):
            q, k, v = self.qkv_proj(kv_in).split(self.qkv_split, -1)
            # still one matmul with a context: its rows' queries are computed and dropped (at the
            # drafter's few rows the matmul is bound by reading the weight, not by the rows)
            return (q if context is None else q[:, context.shape[1] :]), k, v
        return self.q_proj(x), self.k_proj(kv_in), self.v_proj(kv_in)

    def forward(self, x: Tensor, a: Attend) -> Tensor:
        B, T, _ = x.shape
        q, k, v = self._qkv(x, a.context)
        S = k.shape[1]  # T, or C + T with a context
        q = self.q_norm(q.view(B, T, -1, self.head_dim)).transpose(1, 2)
        k = self.k_norm(k.view(B, S, -1, self.head_dim)).transpose(1, 2)
        v = v.view(B, S, -1, self.head_dim).transpose(1, 2)
        q = apply_rope(q, a.cos, a.sin)
        cache = a.cache
        if a.context is not None:
            k = apply_rope(k, a.kv_cos, a.kv_sin)  # the context's keys sit at their own positions
        elif cache is None or not cache.pre_rope:
            k = apply_rope(k, a.cos, a.sin)
        if cache is not None:
            if a.slots is not None:
                k, v = cache.write_slots(self.layer_idx, k, v, a.slots, a.kv_len)
            elif a.write_cache:
                k, v = cache.update(self.layer_idx, k, v, a.cache_index)
            else:
                k, v = cache.read(self.layer_idx, k, v)
            if cache.pre_rope:
                k = apply_rope(k, a.kv_cos, a.kv_sin)
        y = attention(q, k, v, a.mask, a.is_causal, self.n_kv != self.n_heads)
        if a.row_ok is not None:
            y = y * a.row_ok  # rows with no visible key output exactly 0 on every backend
        return self.o_proj(y.transpose(1, 2).reshape(B, T, -1))


class TextMLP(nn.Module):
    def __init__(self, cfg: TextConfig) -> None:
        super().__init__()
        if cfg.hidden_act != "silu":
            raise ValueError(f"text config: hidden_act={cfg.hidden_act!r} is not supported (only 'silu')")
        self.gate_proj = nn.Linear(cfg.hidden_size, cfg.intermediate_size, bias=False)
        self.up_proj = nn.Linear(cfg.hidden_size, cfg.intermediate_size, bias=False)
        self.down_proj = nn.Linear(cfg.intermediate_size, cfg.hidden_size, bias=False)

    @torch.no_grad()
    def fuse(self) -> None:
        """Replace gate/up_proj by one ``gate_up_proj`` (inference only, see ``TextAttention.fuse``)."""
        if hasattr(self, "gate_up_proj"):
            return
        self.gate_up_proj = _concat_linear((self.gate_proj, self.up_proj))
        del self.gate_proj, self.up_proj

    def forward(self, x: Tensor) -> Tensor:
        if hasattr(self, "gate_up_proj"):
            gate, up = self.gate_up_proj(x).chunk(2, -1)
        else:
            gate, up = self.gate_proj(x), self.up_proj(x)
        return self.down_proj(F.silu(gate) * up)


def _concat_linear(parts: tuple[nn.Linear, ...]) -> nn.Linear:
    """One Linear whose output is the concatenation of ``parts``' outputs (same input, dtype, device)."""
    w = parts[0].weight
    bias = parts[0].bias is not None
    out = sum(p.out_features for p in parts)
    fused = nn.Linear(w.shape[1], out, bias=bias, device=w.device, dtype=w.dtype)
    fused.weight.copy_(torch.cat([p.weight for p in parts]))
    if bias:
        fused.bias.copy_(torch.cat([p.bias for p in parts]))
    fused.weight.requires_grad_(w.requires_grad)
    return fused


def fuse_projections(model: nn.Module) -> int:
    """Fuse QKV and gate/up in every text decoder layer of ``model`` (VLM, expert and drafter alike);
    returns the number of modules fused. The paper's kernel fusion; the outputs equal the unfused ones
    up to floating-point summation order."""
    mods = [m for m in model.modules() if isinstance(m, (TextAttention, TextMLP))]
    for m in mods:
        m.fuse()
    return len(mods)


class DecoderLayer(nn.Module):
    def __init__(self, cfg: TextConfig, layer_idx: int) -> None:
        super().__init__()
        self.self_attn = TextAttention(cfg, layer_idx)
        self.mlp = TextMLP(cfg)
        self.input_layernorm = RMSNorm(cfg.hidden_size, cfg.rms_norm_eps)
        self.post_attention_layernorm = RMSNorm(cfg.hidden_size, cfg.rms_norm_eps)

    def forward(self, x: Tensor, a: Attend) -> Tensor:
        x = x + self.self_attn(self.input_layernorm(x), a)
        return x + self.mlp(self.post_attention_layernorm(x))


@dataclass
class TextOutput:
    last_hidden_state: Tensor  # after the final norm [B, T, hidden]
    # transformers' layout: [0] = the input embeddings, [i] = decoder layer i-1's output (before
    # DeepStack adds to it), except the last entry, which is last_hidden_state (after the norm)
    hidden_states: tuple[Tensor, ...] | None = None


def _check_mask(mask: Tensor | None, T: int, S: int) -> None:
    """A caller's attention_mask must be bool [B|1, 1, T, S]: the new tokens x the keys the call reads."""
    if mask is not None and (mask.dtype != torch.bool or mask.ndim != 4 or mask.shape[-2:] != (T, S)):
        raise ValueError(
            f"attention_mask must be bool [B, 1, {T}, {S}] (new tokens x keys read), "
            f"got {mask.dtype} {tuple(mask.shape)}"
        )


def _masked(mask: Tensor | None, **attend) -> Attend:
    """The ``Attend`` of a call under ``mask`` (see ``_open_empty_rows``), with the rest of ``attend``."""
    mask, row_ok = _open_empty_rows(mask)
    return Attend(mask=mask, row_ok=row_ok, **attend)


def _open_empty_rows(mask: Tensor | None) -> tuple[Tensor | None, Tensor | None]:
    """(mask, row_ok) for ``attention``: a bool mask's rows that allow no key are opened, since an
    all-False row makes some SDPA kernels return NaN, and ``row_ok`` zeroes those rows' outputs (as
    transformers does for padding). None and a ``CausalBias`` pass as they are."""
    if mask is None or isinstance(mask, CausalBias):
        return mask, None
    row_ok = mask.any(-1, keepdim=True)
    return mask | ~row_ok, row_ok


class TextModel(nn.Module):
    """The decoder, entered by mode, each building the ``Attend`` of its call:

      * ``prefill``: new tokens with no cache or appended to an empty one;
      * ``extend``: tokens appended after a non-empty cache (decode, a verify block, a chunk);
      * ``overwrite``: tokens whose K/V replace cache slots in place (a streaming step);
      * ``read``: tokens attending over the cache and their own K/V, writing nothing (the expert).

    Embeddings come in as ``inputs_embeds`` (the VLM embeds its tokens: ``VLM.embed``). ``forward``
    runs the decoder layers under a built ``Attend``: the region ``compile_layers`` compiles and module
    hooks see.
    """

    def __init__(self, cfg: TextConfig, with_embeddings: bool = True) -> None:
        super().__init__()
        self.cfg = cfg
        self.embed_tokens = nn.Embedding(cfg.vocab_size, cfg.hidden_size) if with_embeddings else None
        self.layers = nn.ModuleList(DecoderLayer(cfg, i) for i in range(cfg.num_hidden_layers))
        self.norm = RMSNorm(cfg.hidden_size, cfg.rms_norm_eps)
        self.rotary_emb = MRoPE(cfg)
        # activation checkpointing of the layers under grad: each layer's input is kept and its working
        # set recomputed in backward (the trained expert's switch; the frozen VLM runs without grad)
        self.checkpoint_layers = False

    def prefill(
        self,
        inputs_embeds: Tensor,
        *,
        position_ids: Tensor | None = None,
        attention_mask: Tensor | None = None,
        cache: KVCache | None = None,
        deepstack: tuple[Tensor, list[Tensor]] | None = None,
        output_hidden_states: bool = False,
    ) -> TextOutput:
        """T new tokens [B, T, hidden] from nothing, appended to ``cache`` when given (it must be empty).

        position_ids [3, B, T] (None: 0..T-1). attention_mask bool [B|1, 1, T, T], True = may attend
        (padding: ``causal_mask`` with ``key_padding``; a row with no True outputs exactly 0); None =
        causal. deepstack (visual_pos_mask [B, T], features): features[k] [N_visual, hidden] are added
        to the visual positions' hidden states after decoder layer k.
        """
        if cache is not None and cache.length:
            raise ValueError(f"prefill needs an empty cache, got one of length {cache.length}; use extend")
        position_ids, cos, sin = self._rotation(inputs_embeds, position_ids, cache)
        T = inputs_embeds.shape[1]
        _check_mask(attention_mask, T, T)
        kv_cos = kv_sin = None
        if cache is not None:
            kv_cos, kv_sin = self._record_positions(cache, position_ids)
        # is_causal: also right for T == 1; a plain bool keeps compiled shapes symbolic
        causal = attention_mask is None
        a = _masked(
            attention_mask, cos=cos, sin=sin, kv_cos=kv_cos, kv_sin=kv_sin, is_causal=causal, cache=cache
        )
        return self(inputs_embeds, a, deepstack=deepstack, output_hidden_states=output_hidden_states)

    def extend(
        self,
        inputs_embeds: Tensor,
        *,
        cache: KVCache,
        position_ids: Tensor | None = None,
        attention_mask: Tensor | None = None,
        deepstack: tuple[Tensor, list[Tensor]] | None = None,
        output_hidden_states: bool = False,
    ) -> TextOutput:
        """T >= 1 new tokens appended after a non-empty ``cache``: a decoded token, a verify block.

        position_ids None: text positions after the cache's largest per row. attention_mask bool
        [B|1, 1, T, length + T] over the cache after the append; None = every cached slot and the new
        tokens causally (no mask for one token, ``chunk_causal_mask`` for more). deepstack and
        output_hidden_states as in ``prefill``.
        """
        if not cache.length:
            raise ValueError("extend appends after a non-empty cache; an empty one takes prefill")
        position_ids, cos, sin = self._rotation(inputs_embeds, position_ids, cache)
        n, T = cache.length, inputs_embeds.shape[1]
        _check_mask(attention_mask, T, n + T)
        if self._pads_to_bucket(cache):
            cache.write_positions(position_ids)
            slots = n + torch.arange(T, device=position_ids.device)
            a = self._bucketed(cos, sin, cache, slots, cache.length, attention_mask, causal=True)
        else:
            kv_cos, kv_sin = self._record_positions(cache, position_ids)
            mask = attention_mask
            if mask is None and T > 1:  # causal within the new tokens only
                mask = chunk_causal_mask(T, cache.length, inputs_embeds.device)
            a = _masked(mask, cos=cos, sin=sin, kv_cos=kv_cos, kv_sin=kv_sin, cache=cache)
        return self(inputs_embeds, a, deepstack=deepstack, output_hidden_states=output_hidden_states)

    def overwrite(
        self,
        inputs_embeds: Tensor,
        *,
        cache: KVCache,
        slots: Tensor,
        position_ids: Tensor,
        attention_mask: Tensor | None = None,
        deepstack: tuple[Tensor, list[Tensor]] | None = None,
        output_hidden_states: bool = False,
    ) -> TextOutput:
        """T new tokens whose K/V replace ``cache``'s slots ``slots`` [T] (below its length), at
        position_ids [3, B, T]: a streaming step's recomputed slots.

        attention_mask bool [B|1, 1, T, length] over the whole cache after the write; None = causal by
        slot (a query sees the key slots up to its own). deepstack and output_hidden_states as in
        ``prefill``.
        """
        cos, sin = self.rotary_emb(position_ids)
        T = inputs_embeds.shape[1]
        _check_mask(attention_mask, T, cache.length)
        if self._pads_to_bucket(cache):
            cache.write_positions(position_ids, slots)
            a = self._bucketed(cos, sin, cache, slots, cache.length, attention_mask, causal=True)
        else:
            kv_cos, kv_sin = self._record_positions(cache, position_ids, slots)
            mask = causal_mask(slots, cache.length) if attention_mask is None else attention_mask
            a = _masked(mask, cos=cos, sin=sin, kv_cos=kv_cos, kv_sin=kv_sin, cache=cache, cache_index=slots)
        return self(inputs_embeds, a, deepstack=deepstack, output_hidden_states=output_hidden_states)

    def read(
        self,
        inputs_embeds: Tensor,
        *,
        cache: KVCache,
        position_ids: Tensor | None = None,
        attention_mask: Tensor | None = None,
    ) -> TextOutput:
        """T new tokens attending over ``cache`` followed by their own K/V, writing nothing (slots
        below its length stay as they are): the action expert over the VLM's cache.

        position_ids None: text positions after the cache's largest per row. attention_mask bool
        [B|1, 1, T, length + T]; None = every key, the new tokens bidirectional among themselves.
        """
        position_ids, cos, sin = self._rotation(inputs_embeds, position_ids, cache)
        n, T = cache.length, inputs_embeds.shape[1]
        _check_mask(attention_mask, T, n + T)
        if self._pads_to_bucket(cache):
            cache._check_room(T, "read with")
            slots = n + torch.arange(T, device=position_ids.device)  # scratch slots past the cache
            a = self._bucketed(cos, sin, cache, slots, n + T, attention_mask, causal=False)
        else:
            kv_cos = kv_sin = None
            if cache.pre_rope:
                kv_pos = torch.cat((cache.positions, position_ids), -1) if n else position_ids
                kv_cos, kv_sin = self.rotary_emb(kv_pos)
            a = _masked(
                attention_mask, cos=cos, sin=sin, kv_cos=kv_cos, kv_sin=kv_sin, cache=cache, write_cache=False
            )
        return self(inputs_embeds, a)

    def forward(
        self,
        inputs_embeds: Tensor,
        attend: Attend,
        *,
        deepstack: tuple[Tensor, list[Tensor]] | None = None,
        output_hidden_states: bool = False,
    ) -> TextOutput:
        """The decoder layers and final norm over ``inputs_embeds`` under ``attend``, which a mode
        builds (call ``prefill``, ``extend``, ``overwrite`` or ``read``): the compiled layers once
        ``compile_layers`` ran."""
        compiled = self.__dict__.get("_compiled_layers")
        if compiled is not None and not torch.compiler.is_compiling():
            return compiled(inputs_embeds, attend, deepstack, output_hidden_states)
        return self._layers(inputs_embeds, attend, deepstack, output_hidden_states)

    def compile_layers(self, **kwargs) -> None:
        """``torch.compile`` the decoder layers and final norm (``_layers``) with ``kwargs``; the modes'
        work (the cache's bookkeeping, positions, masks) stays eager, so no Python int of a cache
        length enters a graph: over a bucketed cache its graphs see one shape per bucket."""
        self._compiled_layers = torch.compile(self._layers, **kwargs)

    def _rotation(
        self, inputs_embeds: Tensor, position_ids: Tensor | None, cache: KVCache | None
    ) -> tuple[Tensor, Tensor, Tensor]:
        """(position_ids, cos, sin) of the new tokens; position_ids None: text positions continuing
        after the cache's largest position per row (from 0 with no cache or an empty one), which is
        what decoding after a prefill needs."""
        if position_ids is None:
            B, T, _ = inputs_embeds.shape
            dev = inputs_embeds.device
            if cache is not None and cache.length:
                start = cache.positions.amax(dim=(0, 2)) + 1
            else:
                start = torch.zeros(B, dtype=torch.long, device=dev)
            position_ids = (start[:, None] + torch.arange(T, device=dev)).expand(3, B, T)
        cos, sin = self.rotary_emb(position_ids)
        return position_ids, cos, sin

    def _record_positions(
        self, cache: KVCache, position_ids: Tensor, slots: Tensor | None = None
    ) -> tuple[Tensor | None, Tensor | None]:
        """Write the new tokens' positions into ``cache`` (appended, or at ``slots``) and return the
        rotation of every key it then holds, which the layers apply to a pre-RoPE cache's keys
        (None, None for a post-RoPE cache, whose keys are stored rotated)."""
        kv_pos = cache.write_positions(position_ids, slots)
        if not cache.pre_rope:
            return None, None
        return self.rotary_emb(kv_pos)

    @staticmethod
    def _pads_to_bucket(cache: KVCache) -> bool:
        """Whether this call attends over the cache padded to its bucket (``_bucketed``): a bucketed,
        non-empty cache, read without grad (a compiled decoder's decode, verify and expert calls)."""
        return cache.bucket is not None and bool(cache.length) and not torch.is_grad_enabled()

    def _bucketed(
        self,
        cos: Tensor,
        sin: Tensor,
        cache: KVCache,
        slots: Tensor,
        kv_len: int,
        attention_mask: Tensor | None,
        causal: bool,
    ) -> Attend:
        """The ``Attend`` of new tokens over a non-empty bucketed cache whose positions the mode has
        recorded: their K/V go to ``slots`` [T] (appended, overwritten, or a read's scratch slots past
        the cache) and every query attends over ``cache.padded(kv_len)`` key slots under a bool mask
        that hides the slots it must not read (the same keys as the exact path; only the padded slots'
        zero weights are added in). With no ``attention_mask``: a key slot <= the query's slot when
        ``causal``, else every slot below ``kv_len``."""
        L = cache.padded(kv_len)
        if attention_mask is not None:
            mask = F.pad(attention_mask, (0, L - attention_mask.shape[-1]), value=False)
        elif causal:
            mask = causal_mask(slots, L)  # key slot <= query slot: nothing past the cache's end
        else:
            mask = (torch.arange(L, device=slots.device) < kv_len)[None, None, None, :]
        return _masked(mask, cos=cos, sin=sin, cache=cache, slots=slots, kv_len=L)

    def _layers(
        self,
        inputs_embeds: Tensor,
        a: Attend,
        deepstack: tuple[Tensor, list[Tensor]] | None,
        output_hidden_states: bool,
    ) -> TextOutput:
        h = inputs_embeds
        hidden = [h] if output_hidden_states else None
        feats = deepstack[1] if deepstack is not None else []
        ckpt = self.checkpoint_layers and torch.is_grad_enabled()
        for i, layer in enumerate(self.layers):
            h = checkpoint(layer, h, a, use_reentrant=False) if ckpt else layer(h, a)
            if hidden is not None:
                hidden.append(h)
            if i < len(feats):
                h = h.index_put((deepstack[0],), feats[i].to(h.dtype), accumulate=True)
        h = self.norm(h)
        if hidden is not None:
            hidden[-1] = h
        return TextOutput(h, tuple(hidden) if hidden is not None else None)
