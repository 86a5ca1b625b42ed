"""Alpamayo checkpoint directories written (``save_vla``: ``config.json`` + (sharded) safetensors) and
read into the VLA (``read_vla``: the model built on the meta device, every tensor read from its shard
straight into its final dtype, the buffers Alpamayo 1.5 omits rebuilt from the config). What a
directory holds is resolved and checked first, once, by ``base.Base``.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import torch

from .alpamayo_config import alpamayo_config
from .config import VLAConfig
from .loading import StoredTensor, load_into_meta, materialize_meta_buffers, write_safetensors_dir
from .vla import AlpamayoVLA

# Non-persistent in Alpamayo 1.5, so its shards leave them out; rebuilt from the config on load.
ALPAMAYO_1_5_OMITTED: tuple[str, ...] = (
    "action_in_proj.sinus.0.freqs",
    "action_in_proj.sinus.1.freqs",
    "action_in_proj.timestep_fourier_encoder.freqs",
    "action_space.accel_mean",
    "action_space.accel_std",
    "action_space.curvature_mean",
    "action_space.curvature_std",
)


def save_vla(
    model: AlpamayoVLA,
    path: str | Path,
    *,
    dtype: torch.dtype | None = None,
    max_shard_bytes: int | None = None,
    omit_buffers: tuple[str, ...] = (),
) -> Path:
    """Write ``config.json`` and the state dict in Alpamayo's layout (sharded past ``max_shard_bytes``).

    ``omit_buffers`` leaves named buffers out, as Alpamayo 1.5's release does.
    """
    path = Path(path)
    state = {k: v for k, v in model.state_dict().items() if k not in omit_buffers}
    if dtype is not None:
        state = {k: v.to(dtype) if v.is_floating_point() else v for k, v in state.items()}
    saved = dtype or next(iter(state.values())).dtype
    path.mkdir(parents=True, exist_ok=True)
    (path / "config.json").write_text(json.dumps(alpamayo_config(model.cfg, saved), indent=2))
    write_safetensors_dir(state, path, max_shard_bytes=max_shard_bytes)
    return path


def torch_dtype(name: str | torch.dtype | None, default: torch.dtype = torch.float32) -> torch.dtype:
    if name is None:
        return default
    if isinstance(name, torch.dtype):
        return name
    value = getattr(torch, str(name).removeprefix("torch."), None)
    if not isinstance(value, torch.dtype):
        raise ValueError(f"dtype={name!r} is not a torch dtype")
    return value


def keep_same_dtype_of(d: dict[str, Any]) -> torch.dtype | None:
    """The dtype Alpamayo's build gives the action head's buffers, or None when it keeps fp32.

    NVIDIA (``alpamayo_r1.py`` / ``alpamayo1_5.py``): with ``keep_same_dtype`` (default True) the
    action modules are cast ``.to(self.expert.dtype)``; the expert is built from the VLM text config
    (dtype ``model_dtype``, default bfloat16) with ``expert_cfg`` applied (its ``dtype`` wins).
    """
    if not d.get("keep_same_dtype", True):
        return None
    expert_cfg = d.get("expert_cfg") or {}
    return torch_dtype(expert_cfg.get("dtype") or d.get("model_dtype") or "bfloat16")


def read_vla(
    cfg: VLAConfig,
    stored: Mapping[str, StoredTensor],
    config: dict[str, Any],
    *,
    dtype: torch.dtype = torch.float32,
    keep_fp32: Iterable[str] = (),
    device: str | torch.device = "cpu",
) -> AlpamayoVLA:
    """The VLA of ``cfg`` filled with a checkpoint's tensors (``stored``, from its headers, names and
    shapes already checked against the model: ``Base.check``), strictly by name.

    The model is built on the meta device and each tensor is read from its shard straight into its
    final dtype (``dtype``; the top-level modules named in ``keep_fp32``, e.g. the trained ones, stay
    float32 as master weights), so a bfloat16 load never materialises float32 copies of the frozen
    parts. Buffers that Alpamayo 1.5 omits are rebuilt from the config and, under ``keep_same_dtype``
    (of ``config``, the checkpoint's config.json), the Fourier frequencies are rounded to the expert's
    dtype as Alpamayo's build does (``keep_same_dtype_of``).
    """
    fp32 = tuple(keep_fp32)

    def dtype_for(name: str) -> torch.dtype:
        return torch.float32 if name.split(".", 1)[0] in fp32 else dtype

    with torch.device("meta"):
        model = AlpamayoVLA(cfg)
    load_into_meta(model, stored, dtype_for=dtype_for, device=device)
    model.vlm.tie_weights()
    rebuilt = materialize_meta_buffers(model, dtype_for=dtype_for, device=device)
    if rebuilt:
        _rebuild_buffers(model, rebuilt, keep_same_dtype_of(config))
    return model


@torch.no_grad()
def _rebuild_buffers(model: AlpamayoVLA, names: list[str], round_to: torch.dtype | None) -> None:
    """Refill the omitted buffers from the config (computed in fp32), then round the Fourier
    frequencies through ``round_to`` (Alpamayo's ``keep_same_dtype`` cast of action_in_proj)."""
    unknown = sorted(set(names) - set(ALPAMAYO_1_5_OMITTED))
    if unknown:
        raise RuntimeError(f"buffers with no rebuild rule: {unknown}")
    buffers = dict(model.named_buffers())
    kept = {n: buffers[n].clone() for n in ALPAMAYO_1_5_OMITTED if n not in names}  # loaded: keep them
    model.reset_buffers()
    for n, value in kept.items():
        buffers[n].copy_(value)
    if round_to is None:
        return
    for name in names:
        if name.startswith("action_in_proj."):
            buf = buffers[name]
            buf.copy_(buf.to(round_to))
