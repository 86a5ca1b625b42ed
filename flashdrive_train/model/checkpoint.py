"""Alpamayo checkpoint directories: ``config.json`` + (sharded) safetensors, read and written.

A released Alpamayo-R1 / 1.5 ``config.json`` (what NVIDIA's ``save_pretrained`` writes) names its
backbone by hub id (``vlm_name_or_path``) and carries the expert / action-head settings under
``*_cfg`` keys; the backbone's shapes, tokenizer and image processor come from that backbone's folder
(``model/backbone.py``). It is parsed directly (``alpamayo_config``), never through Alpamayo's config
class (which calls the network). Checkpoints this project writes use the same keys plus ``vlm_config`` (the
transformers Qwen3-VL dict of their backbone, so they need no backbone folder),
``im_start_token_id``/``im_end_token_id`` and ``flashdrive_window`` (the sample window).
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import torch

from .alpamayo_config import TokenLookup, alpamayo_config, vla_config_from_alpamayo
from .backbone import Backbone, read_backbone, resolve_backbone
from .checkpoint_checks import check_alpamayo_config
from .config import VLAConfig
from .config_limits import check_memory_plan
from .loading import (
    CheckpointMismatchError,
    check_stored,
    load_into_meta,
    materialize_meta_buffers,
    read_config_json,
    read_safetensors_dir,
    stored_tensors,
    write_safetensors_dir,
)
from .provenance import (
    check_kind,
    check_recorded_base,
    is_dflash_config,
    iter_tensors,
    nonfinite,
    read_export_metadata,
    refuse_nonfinite,
)
from .vla import EXPERT_PARTS, AlpamayoVLA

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


def read_backbone_for(
    path: str | Path, d: dict[str, Any] | None = None, *, backbone: str | Path | None = None
) -> Backbone | None:
    """The backbone folder a checkpoint directory needs: None for this project's checkpoints (they
    inline ``vlm_config``), else ``vlm_name_or_path`` resolved locally (``resolve_backbone``)."""
    path = Path(path)
    d = read_config_json(path) if d is None else d
    if "vlm_config" in d:
        return None
    return read_backbone(
        resolve_backbone(d.get("vlm_name_or_path"), backbone=backbone, source=str(path / "config.json"))
    )


def read_vla_config(
    path: str | Path, *, backbone: str | Path | None = None, token_to_id: TokenLookup | None = None
) -> VLAConfig:
    """The VLAConfig of a checkpoint directory, its backbone resolved locally when it names one.

    ``token_to_id`` overrides the chat-token lookup (default: the backbone folder's tokenizer.json).
    """
    path = Path(path)
    d = _base_config(path)
    found = read_backbone_for(path, d, backbone=backbone)
    if token_to_id is None and found is not None:
        token_to_id = found.token_to_id()
        if token_to_id is None:
            raise _no_tokenizer(path, found)
    return vla_config_from_alpamayo(d, str(path / "config.json"), backbone=found, token_to_id=token_to_id)


def _no_tokenizer(base_dir: Path, backbone: Backbone | None) -> FileNotFoundError:
    looked = [str(base_dir / "tokenizer.json")] + (
        [str(backbone.path / "tokenizer.json")] if backbone else []
    )
    return FileNotFoundError(
        f"base={base_dir}: no tokenizer; looked in {', '.join(looked)}. A release checkpoint takes it from "
        "its backbone folder: set backbone=<folder> (a Hugging Face-layout Qwen3-VL folder with "
        "tokenizer.json)"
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


# config.json keys that shape the action head's tensors or what they mean: an overlay's must equal
# those its base's config gives (dtype, diffusion steps, window and image budget may differ)
OVERLAY_CONFIG_KEYS = (
    "architectures",
    "model_type",
    "vlm_config",
    "vocab_size",
    "traj_vocab_size",
    "traj_token_start_idx",
    "tokens_per_history_traj",
    "tokens_per_future_traj",
    "expert_cfg",
    "expert_non_causal_attention",
    "action_in_proj_cfg",
    "action_out_proj_cfg",
    "action_space_cfg",
)


def overlay_state(model: AlpamayoVLA) -> dict[str, torch.Tensor]:
    """What a streaming_ft export holds: every state entry of the action head (``EXPERT_PARTS``)."""
    return {k: v for k, v in model.state_dict().items() if k.split(".", 1)[0] in EXPERT_PARTS}


def save_overlay(model: AlpamayoVLA, path: str | Path) -> Path:
    """Write ``overlay_state(model)`` and its ``config.json`` (the job adds ``metadata.json``)."""
    path = Path(path)
    write_safetensors_dir(overlay_state(model), path)
    (path / "config.json").write_text(json.dumps(alpamayo_config(model.cfg, torch.float32), indent=2))
    return path


def _flat(d: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in d.items():
        if isinstance(v, dict) and v:
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def check_overlay(
    overlay: str | Path,
    base: str | Path,
    cfg: VLAConfig,
    *,
    arg: str = "overlay",
    model: AlpamayoVLA | None = None,
) -> None:
    """Refuse an overlay that does not belong to ``base`` (of config ``cfg``), naming both folders:
    another job's export; a config.json whose architecture fields differ from the base's; a tensor set
    other than exactly the action head's (``overlay_state`` of the model, names and shapes, from the
    headers); a base fingerprint other than the base's (``provenance``). Reads no weight: finiteness
    is checked where they are read (``overlay_vla``, ``check_overlay_values``)."""
    overlay, base = Path(overlay), Path(base)
    check_kind(overlay, "streaming_ft", arg)
    d = read_config_json(overlay)
    want = json.loads(json.dumps(alpamayo_config(cfg)))  # the JSON form: tuples as lists
    have_flat = _flat({k: d.get(k) for k in OVERLAY_CONFIG_KEYS})
    want_flat = _flat({k: want.get(k) for k in OVERLAY_CONFIG_KEYS})

    def shown(d: dict[str, Any], k: str) -> str:
        return repr(d[k]) if k in d else "absent"

    diffs = [
        f"{k}: overlay {shown(have_flat, k)}, base {shown(want_flat, k)}"
        for k in sorted(set(have_flat) | set(want_flat))
        if have_flat.get(k) != want_flat.get(k)
    ]
    if diffs:
        raise CheckpointMismatchError(
            f"{arg}={overlay}: its config.json is not of base={base}'s architecture ({len(diffs)} fields "
            "differ):\n  " + "\n  ".join(diffs[:10])
        )
    if model is None:
        with torch.device("meta"):
            model = AlpamayoVLA(cfg)
    expected = {k: tuple(v.shape) for k, v in overlay_state(model).items()}
    stored = {k: tuple(v.shape) for k, v in stored_tensors(overlay).items()}
    missing = sorted(set(expected) - set(stored))
    unexpected = sorted(set(stored) - set(expected))
    wrong = [
        f"{k}: overlay {list(stored[k])}, base {list(want)}"
        for k, want in expected.items()
        if stored.get(k, want) != want
    ]
    if missing or unexpected or wrong:
        lines = [f"{arg}={overlay}: not the action-head overlay ({', '.join(EXPERT_PARTS)}) of base={base}"]
        for title, items in (("missing", missing), ("unexpected", unexpected), ("wrong shape", wrong)):
            if items:
                more = f" (+{len(items) - 5} more)" if len(items) > 5 else ""
                lines.append(f"  {title} ({len(items)}): {', '.join(items[:5])}{more}")
        raise CheckpointMismatchError("\n".join(lines))
    check_recorded_base(overlay, base, "streaming_ft", arg)


def check_overlay_values(overlay: str | Path, base: str | Path, *, arg: str = "overlay") -> None:
    """Every tensor of an overlay is finite (read one tensor at a time)."""
    overlay = Path(overlay)
    refuse_nonfinite(overlay, nonfinite(iter_tensors(overlay)), arg, Path(base))


def overlay_vla(model: AlpamayoVLA, path: str | Path, *, base: str | Path) -> list[str]:
    """Copy a streaming_ft export's tensors (the action head) onto ``model``, loaded from ``base``,
    after ``check_overlay``. Returns the names copied."""
    check_overlay(path, base, model.cfg, model=model)
    return _copy_overlay(model, Path(path), Path(base))


def _copy_overlay(model: AlpamayoVLA, path: Path, base: Path) -> list[str]:
    """Read a checked overlay, refuse NaN/inf in what was read, copy it onto ``model``."""
    state = read_safetensors_dir(path)
    refuse_nonfinite(path, nonfinite(state), "overlay", base)
    own = model.state_dict()
    with torch.no_grad():
        for k, v in state.items():
            own[k].copy_(v)
    return sorted(state)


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


def load_vla(
    path: str | Path,
    *,
    overlay: str | Path | None = None,
    dtype: torch.dtype | str | None = None,
    device: str | torch.device = "cpu",
    backbone: str | Path | None = None,
    token_to_id: TokenLookup | None = None,
    keep_fp32: Iterable[str] = (),
    cfg: VLAConfig | None = None,
) -> AlpamayoVLA:
    """Read an Alpamayo checkpoint directory (released or this project's) into the VLA, strictly by
    name and shape, then copy ``overlay``'s tensors over it (a streaming_ft export, checked against
    this base by ``check_overlay`` before any weight is read).

    The model is built on the meta device and every checkpoint name and shape is checked against it
    from the safetensors headers before any weight is allocated; then each tensor is read from its
    shard straight into its final dtype (``dtype``, default float32; the top-level modules named in
    ``keep_fp32``, e.g. the trained ones, stay float32 as master weights), so a bfloat16 load never
    materialises float32 copies of the frozen parts. Buffers that Alpamayo 1.5 omits are rebuilt
    from the config and, under ``keep_same_dtype``, the Fourier frequencies are rounded to the
    expert's dtype as Alpamayo's build does (``keep_same_dtype_of``). ``backbone``/``token_to_id``:
    see ``read_vla_config``; ``cfg`` skips re-parsing when the caller already has it.
    """
    path = Path(path)
    d = _base_config(path)
    source = str(path)
    if cfg is None:
        cfg = read_vla_config(path, backbone=backbone, token_to_id=token_to_id)
    run_dtype = torch_dtype(dtype)
    fp32 = tuple(keep_fp32)

    def dtype_for(name: str) -> torch.dtype:
        return torch.float32 if name.split(".", 1)[0] in fp32 else run_dtype

    check_memory_plan(cfg, str(path / "config.json"))  # before a module is built
    with torch.device("meta"):
        model = AlpamayoVLA(cfg)
    stored = stored_tensors(path)
    _refuse_partial_export(path, stored)
    check_stored(model, stored, source=source, allow_missing=ALPAMAYO_1_5_OMITTED)
    if overlay is not None:  # before any weight is read
        check_overlay(overlay, path, cfg, model=model)
    load_into_meta(model, stored, dtype_for=dtype_for, device=device)
    model.vlm.tie_weights()
    rebuilt = materialize_meta_buffers(model, dtype_for=dtype_for, device=device)
    if rebuilt:
        _rebuild_buffers(model, rebuilt, keep_same_dtype_of(d))
    if overlay is not None:
        _copy_overlay(model, Path(overlay), path)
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


def load_tokenizer(base_dir: str | Path, cfg: VLAConfig, *, backbone: Backbone | None = None):
    """The tokenizer of a base: ``tokenizer.json`` beside its weights (this project's checkpoints, ids
    checked), else the backbone folder's with Alpamayo's tokens added as NVIDIA adds them (a release
    folder has none); ``model.tokenizer.load_alpamayo_tokenizer`` does both."""
    from .tokenizer import load_alpamayo_tokenizer

    return load_alpamayo_tokenizer([Path(base_dir), *([backbone.path] if backbone else [])], cfg)


def check_base(base_dir: str | Path, *, backbone: str | Path | None = None) -> VLAConfig:
    """Everything ``load_base`` checks before it reads a weight, without reading one: config.json
    (model_type, token fields), the backbone folder, the tokenizer's added-token ids against the
    checkpoint's, and every shard's header (the index's files, names and shapes against the model built
    on the meta device). Jobs call it first, so a bad base fails before data is prepared or weights load.
    Returns the checkpoint's VLAConfig."""
    base_dir = Path(base_dir)
    d = _base_config(base_dir)
    found = read_backbone_for(base_dir, d, backbone=backbone)
    lookup = None if found is None else found.token_to_id()
    if found is not None and lookup is None and not (base_dir / "tokenizer.json").is_file():
        raise _no_tokenizer(base_dir, found)
    cfg = vla_config_from_alpamayo(d, str(base_dir / "config.json"), backbone=found, token_to_id=lookup)
    load_tokenizer(base_dir, cfg, backbone=found)
    check_memory_plan(cfg, str(base_dir / "config.json"))  # before a module is built
    with torch.device("meta"):
        model = AlpamayoVLA(cfg)
    stored = stored_tensors(base_dir)
    _refuse_partial_export(base_dir, stored)
    check_stored(model, stored, source=str(base_dir), allow_missing=ALPAMAYO_1_5_OMITTED)
    return cfg


def _base_config(path: Path) -> dict[str, Any]:
    """A base's ``config.json``; a drafter or streaming_ft export given as a base is refused before
    anything else is looked for (its backbone, its tokenizer), saying what to pass instead."""
    d = read_config_json(path)
    meta = read_export_metadata(path) or {}
    parent = meta.get("parent_checkpoint")
    if is_dflash_config(d) or meta.get("job") == "drafter":
        target = parent or "<its target>"
        raise CheckpointMismatchError(
            f"base={path} is a drafter export (a DFlash drafter, trained on target {target}), not a base "
            f"checkpoint: pass base={target} drafter={path}"
        )
    if meta.get("job") == "streaming_ft":
        _refuse_overlay_as_base(path, parent, "is a streaming_ft export, an overlay of the action head")
    check_alpamayo_config(d, path / "config.json")
    return d


def _refuse_overlay_as_base(path: Path, parent: str | None, what: str) -> None:
    base = parent or "<its base>"
    raise CheckpointMismatchError(
        f"base={path} {what} (trained on base {base}), not a base checkpoint: pass base={base} "
        f"streaming_ft={path} (in Python: "
        f"load_vla('{base}', overlay='{path}'))"
    )


def _refuse_partial_export(path: Path, stored: dict) -> None:
    """A checkpoint without the VLM (``vlm.*``) is an overlay, not a base."""
    if not any(k.startswith("vlm.") for k in stored):
        parts = sorted({k.split(".")[0] for k in stored})
        parent = (read_export_metadata(path) or {}).get("parent_checkpoint")
        _refuse_overlay_as_base(path, parent, f"holds only {parts} tensors, an overlay")


def load_base(
    base_dir: str | Path,
    overlay: str | Path | None = None,
    *,
    backbone: str | Path | None = None,
    dtype: torch.dtype | str | None = None,
    keep_fp32: Iterable[str] = (),
    device: str | torch.device = "cpu",
):
    """(model, tokenizer) of a base checkpoint directory, optionally overlaid (``load_vla``).

    Config, backbone and tokenizer are resolved and checked first, so a bad base fails before any
    weight is read; ``backbone``, ``dtype``, ``keep_fp32`` and ``device`` as in ``load_vla``.
    """
    base_dir = Path(base_dir)
    d = _base_config(base_dir)
    found = read_backbone_for(base_dir, d, backbone=backbone)
    lookup = None if found is None else found.token_to_id()
    if found is not None and lookup is None and not (base_dir / "tokenizer.json").is_file():
        raise _no_tokenizer(base_dir, found)  # before any weight is read
    cfg = vla_config_from_alpamayo(d, str(base_dir / "config.json"), backbone=found, token_to_id=lookup)
    tokenizer = load_tokenizer(base_dir, cfg, backbone=found)
    model = load_vla(base_dir, overlay=overlay, dtype=dtype, keep_fp32=keep_fp32, cfg=cfg, device=device)
    return model, tokenizer
