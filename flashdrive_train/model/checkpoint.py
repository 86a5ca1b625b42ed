"""Alpamayo checkpoint directories: ``config.json`` + (sharded) safetensors, read and written.

A released Alpamayo-R1 / 1.5 ``config.json`` (what NVIDIA's ``save_pretrained`` writes) names its
backbone by hub id (``vlm_name_or_path``) and carries the expert / action-head settings under
``*_cfg`` keys; the backbone's shapes, tokenizer and image processor come from that backbone's folder
(``model/backbone.py``). It is parsed here directly, never through Alpamayo's config class (which
calls the network). Checkpoints this project writes use the same keys plus ``vlm_config`` (the
transformers Qwen3-VL dict of their backbone, so they need no backbone folder),
``im_start_token_id``/``im_end_token_id`` and ``flashdrive_window`` (the sample window).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

import torch

from .backbone import PREPROCESSOR_FILE, Backbone, read_backbone, resolve_backbone
from .checkpoint_checks import ARCHITECTURES, check_alpamayo_config
from .config import (
    ActionInProjConfig,
    ActionSpaceConfig,
    ConfigFieldError,
    DiffusionConfig,
    ExpertConfig,
    ImageProcessorConfig,
    VLAConfig,
    VLMConfig,
    WindowConfig,
    check_field_types,
)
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
from .presets import load_preset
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

_ARCH = ARCHITECTURES
_REAL_BACKBONE = "nvidia/Cosmos-Reason2-8B"  # Alpamayo's training configs (alpamayo_arch.md §1)


def _fields(cls: type, d: dict[str, Any]) -> dict[str, Any]:
    names = {f.name for f in dataclasses.fields(cls)}
    return {k: v for k, v in d.items() if k in names}


def alpamayo_config(cfg: VLAConfig, dtype: torch.dtype = torch.float32) -> dict[str, Any]:
    """The ``config.json`` dict for a VLA, in Alpamayo's schema."""
    if cfg.model_type not in _ARCH:
        raise ValueError(f"model_type={cfg.model_type!r}; expected one of {sorted(_ARCH)}")
    pkg = "alpamayo_r1" if cfg.model_type == "alpamayo_r1" else "alpamayo1_5"
    t = cfg.tokens
    out: dict[str, Any] = {
        "architectures": [_ARCH[cfg.model_type]],
        "model_type": cfg.model_type,
        "dtype": str(dtype).removeprefix("torch."),
        "model_dtype": str(dtype).removeprefix("torch."),
        "keep_same_dtype": True,
        "vlm_backend": "qwenvl3",
        "vlm_name_or_path": _REAL_BACKBONE,
        "vocab_size": cfg.vlm.text.vocab_size,
        "traj_vocab_size": t.traj_vocab_size,
        "traj_token_start_idx": t.base_vocab_size,
        "tokens_per_history_traj": 3 * cfg.window.num_history_steps,
        "tokens_per_future_traj": 2 * cfg.action_space.n_waypoints,
        "add_special_tokens": True,
        "min_pixels": cfg.image.min_pixels,
        "max_pixels": cfg.image.max_pixels,
        "expert_cfg": cfg.expert.to_alpamayo(),
        "expert_non_causal_attention": cfg.expert_non_causal_attention,
        "action_in_proj_cfg": {
            "_target_": f"{pkg}.models.action_in_proj.PerWaypointActionInProjV2",
            **dataclasses.asdict(cfg.action_in_proj),
        },
        "action_out_proj_cfg": {"_target_": "torch.nn.Linear"},
        "action_space_cfg": {
            "_target_": f"{pkg}.action_space.UnicycleAccelCurvatureActionSpace",
            **dataclasses.asdict(cfg.action_space),
        },
        "diffusion_cfg": {
            "_target_": f"{pkg}.diffusion.flow_matching.FlowMatching",
            **dataclasses.asdict(cfg.diffusion),
        },
        "hist_traj_tokenizer_cfg": {
            "_target_": f"{pkg}.models.delta_tokenizer.DeltaTrajectoryTokenizer",
            "num_bins": t.num_history_bins,
            "ego_xyz_min": list(t.history_delta_min),
            "ego_xyz_max": list(t.history_delta_max),
        },
        "traj_tokenizer_cfg": {
            "_target_": f"{pkg}.action_space.discrete_action_space.DiscreteTrajectoryTokenizer",
            "num_bins": t.num_future_bins,
            "dims_min": [-t.future_action_bound] * 2,
            "dims_max": [t.future_action_bound] * 2,
        },
        "im_start_token_id": t.im_start_token_id,
        "im_end_token_id": t.im_end_token_id,
        "flashdrive_window": dataclasses.asdict(cfg.window),
        "flashdrive_image": dataclasses.asdict(cfg.image),
    }
    real = load_preset(cfg.model_type).vlm
    if cfg.vlm != real:
        out["vlm_config"] = cfg.vlm.to_hf()
        out["vlm_name_or_path"] = None
    return out


TokenLookup = Callable[[str], "int | None"]
# Alpamayo's ``traj_token_ids`` keys (base_model.py TRAJ_TOKEN) -> the special each names
_TRAJ_TOKEN_IDS = {
    "history": "traj_history",
    "future": "traj_future",
    "history_start": "traj_history_start",
    "future_start": "traj_future_start",
    "history_end": "traj_history_end",
    "future_end": "traj_future_end",
}


def _chat_ids(d: dict[str, Any], source: str, token_to_id: TokenLookup | None) -> dict[str, int]:
    """``<|im_start|>``/``<|im_end|>`` ids: from the tokenizer when given (a release folder stores
    none), else from the ids this project's own checkpoints store."""
    names = {"im_start_token_id": "<|im_start|>", "im_end_token_id": "<|im_end|>"}
    if token_to_id is not None:
        out = {}
        for field_name, token in names.items():
            got = token_to_id(token)
            if got is None:
                raise ValueError(f"{source}: the backbone's tokenizer has no {token} (Qwen's chat token)")
            out[field_name] = int(got)
        return out
    if all(k in d for k in names):
        return {k: int(d[k]) for k in names}
    raise ValueError(
        f"{source}: the ids of <|im_start|>/<|im_end|> come from the backbone's tokenizer, and none was "
        "given (read_vla_config reads them from the backbone folder's tokenizer.json)"
    )


def _image_config(
    base: ImageProcessorConfig,
    d: dict[str, Any],
    proc: dict[str, Any] | None,
    vlm: VLMConfig,
    proc_source: str,
) -> ImageProcessorConfig:
    """Pixels budget from config.json (NVIDIA passes min/max_pixels to the processor); mean/std from
    the backbone's ``preprocessor_config.json``, whose patch geometry must match the vision tower."""
    image = dataclasses.replace(base, **_fields(ImageProcessorConfig, d.get("flashdrive_image", {})))
    if proc is not None:
        want = {
            "patch_size": vlm.vision.patch_size,
            "temporal_patch_size": vlm.vision.temporal_patch_size,
            "merge_size": vlm.vision.spatial_merge_size,
        }
        for key, value in want.items():
            if key in proc and proc[key] != value:
                have = f"the backbone's vision config has {value}"
                raise ValueError(f"{proc_source}: {key}={proc[key]} but {have}")
        image = dataclasses.replace(
            image,
            image_mean=tuple(proc.get("image_mean", image.image_mean)),
            image_std=tuple(proc.get("image_std", image.image_std)),
        )
    return dataclasses.replace(
        image,
        min_pixels=d.get("min_pixels", image.min_pixels),
        max_pixels=d.get("max_pixels", image.max_pixels),
    )


# config.json's own keys and sections (besides expert_cfg and vlm_config) -> what each must hold
_TOP_LEVEL_TYPES: dict[str, Any] = {
    "model_type": str,
    "vlm_backend": str,
    "vlm_name_or_path": str | None,
    "vocab_size": int,
    "traj_vocab_size": int,
    "traj_token_start_idx": int,
    "tokens_per_history_traj": int,
    "tokens_per_future_traj": int,
    "min_pixels": int,
    "max_pixels": int,
    "expert_non_causal_attention": bool,
    "keep_same_dtype": bool,
    "model_dtype": str | None,
    "im_start_token_id": int,
    "im_end_token_id": int,
    **dict.fromkeys(("vlm_config", "expert_cfg", "traj_token_ids"), dict | None),
}
_SECTION_TYPES: dict[str, Any] = {
    "action_in_proj_cfg": ActionInProjConfig,
    "action_space_cfg": ActionSpaceConfig,
    "diffusion_cfg": DiffusionConfig,
    "flashdrive_window": WindowConfig,
    "flashdrive_image": ImageProcessorConfig,
    "hist_traj_tokenizer_cfg": {
        "num_bins": int,
        "ego_xyz_min": tuple[float, float, float],
        "ego_xyz_max": tuple[float, float, float],
    },
    "traj_tokenizer_cfg": {"num_bins": int, "dims_min": tuple[float, ...], "dims_max": tuple[float, ...]},
    "traj_token_ids": dict.fromkeys(_TRAJ_TOKEN_IDS, int | None),
}


def _check_types(d: dict[str, Any], source: str) -> None:
    """Every key this parser reads holds the type it needs, else one error naming file, key and type
    (before a wrong type fails deep in the build as a bare TypeError)."""
    check_field_types(_TOP_LEVEL_TYPES, d, f"{source}:")
    for key, schema in _SECTION_TYPES.items():
        if d.get(key) is not None:
            check_field_types(schema, d[key], f"{source}: {key}")
    if isinstance(d.get("diffusion_cfg"), dict):  # NVIDIA's name for our t_sampler
        check_field_types({"train_timestep_sampler": str}, d["diffusion_cfg"], f"{source}: diffusion_cfg")


def _diffusion_fields(d: dict[str, Any]) -> dict[str, Any]:
    out = _fields(DiffusionConfig, d)
    if "train_timestep_sampler" in d:  # NVIDIA's name (R1 flow_matching.py); ours is t_sampler
        out.setdefault("t_sampler", d["train_timestep_sampler"])
    return out


def _check_token_fields(cfg: VLAConfig, d: dict[str, Any], source: str) -> None:
    """config.json's own vocab and trajectory-token ids must be the ones the id scheme gives."""
    from .tokens import TokenIds

    ids = TokenIds.from_config(cfg.tokens)
    if "vocab_size" in d and d["vocab_size"] != ids.vocab_size:
        raise ValueError(
            f"{source}: vocab_size={d['vocab_size']} but traj_token_start_idx={cfg.tokens.base_vocab_size} + "
            f"traj_vocab_size={cfg.tokens.traj_vocab_size} + {len(ids.specials)} special tokens = "
            f"{ids.vocab_size}"
        )
    for key, special in _TRAJ_TOKEN_IDS.items():
        got = (d.get("traj_token_ids") or {}).get(key)
        if got is not None and got != ids[special]:
            raise ValueError(
                f"{source}: traj_token_ids.{key}={got} but the token scheme puts <|{special}|> at "
                f"{ids[special]}"
            )
    for key, want in (
        ("tokens_per_history_traj", 3 * cfg.window.num_history_steps),
        ("tokens_per_future_traj", 2 * cfg.action_space.n_waypoints),
    ):
        if key in d and d[key] != want:
            raise ValueError(f"{source}: {key}={d[key]} but this model's window gives {want}")


def vla_config_from_alpamayo(
    d: dict[str, Any],
    source: str = "config.json",
    *,
    backbone: Backbone | None = None,
    token_to_id: TokenLookup | None = None,
) -> VLAConfig:
    """Parse an Alpamayo ``config.json`` dict.

    The backbone's shapes come from ``d["vlm_config"]`` (this project's checkpoints) or, for a release
    config (no ``vlm_config``), from ``backbone`` (its folder's config.json and preprocessor config),
    with the text vocabulary resized to ``vocab_size`` as NVIDIA does. ``expert_cfg`` applies key by
    key on top of the VLM's text config. ``token_to_id`` (the backbone tokenizer's lookup) gives the
    chat-token ids. What config.json does not say comes from the model_type's preset.
    """
    _check_types(d, source)
    model_type = d.get("model_type")
    if model_type not in _ARCH:
        raise ValueError(
            f"{source}: model_type={model_type!r} is not an Alpamayo checkpoint; expected one of "
            f"{sorted(_ARCH)}"
        )
    base = load_preset(model_type)
    if d.get("vlm_backend", "qwenvl3") != "qwenvl3":
        raise ValueError(
            f"{source}: vlm_backend={d.get('vlm_backend')!r}; only 'qwenvl3' (Qwen3-VL) is supported"
        )
    proc = None
    if "vlm_config" in d:
        vlm = VLMConfig.from_hf(d["vlm_config"], f"{source}: vlm_config")
    elif backbone is not None:
        try:
            vlm = VLMConfig.from_hf(backbone.config, str(backbone.path / "config.json"))
        except ConfigFieldError:
            raise
        except (KeyError, ValueError) as err:
            raise ValueError(
                f"{backbone.path / 'config.json'}: not a usable Qwen3-VL config ({err!s})"
            ) from None
        proc = backbone.image_processor
    else:
        raise ValueError(
            f"{source}: names its backbone by vlm_name_or_path={d.get('vlm_name_or_path')!r} and inlines no "
            "vlm_config; the backbone folder is needed for its shapes (read_vla_config resolves it)"
        )
    if "vocab_size" in d:  # NVIDIA: vlm_config.text_config.vocab_size = config.vocab_size
        vlm = dataclasses.replace(vlm, text=dataclasses.replace(vlm.text, vocab_size=d["vocab_size"]))
    hist = d.get("hist_traj_tokenizer_cfg", {})
    fut = d.get("traj_tokenizer_cfg", {})
    tokens = dataclasses.replace(
        base.tokens,
        base_vocab_size=d.get("traj_token_start_idx", base.tokens.base_vocab_size),
        traj_vocab_size=d.get("traj_vocab_size", base.tokens.traj_vocab_size),
        num_history_bins=hist.get("num_bins", base.tokens.num_history_bins),
        num_future_bins=fut.get("num_bins", base.tokens.num_future_bins),
        future_action_bound=float(fut.get("dims_max", [base.tokens.future_action_bound])[0]),
        history_delta_min=tuple(hist.get("ego_xyz_min", base.tokens.history_delta_min)),
        history_delta_max=tuple(hist.get("ego_xyz_max", base.tokens.history_delta_max)),
        **_chat_ids(d, source, token_to_id),
    )
    cfg = VLAConfig(
        model_type=model_type,
        vlm=vlm,
        expert=ExpertConfig.from_alpamayo(d.get("expert_cfg") or {}, vlm.text, source),
        expert_non_causal_attention=d.get("expert_non_causal_attention", True),
        action_in_proj=ActionInProjConfig(
            **{
                **dataclasses.asdict(base.action_in_proj),
                **_fields(ActionInProjConfig, d.get("action_in_proj_cfg", {})),
            }
        ),
        action_space=ActionSpaceConfig(
            **{
                **dataclasses.asdict(base.action_space),
                **_fields(ActionSpaceConfig, d.get("action_space_cfg", {})),
            }
        ),
        diffusion=DiffusionConfig(
            **{**dataclasses.asdict(base.diffusion), **_diffusion_fields(d.get("diffusion_cfg", {}))}
        ),
        tokens=tokens,
        image=_image_config(
            base.image, d, proc, vlm, "" if backbone is None else str(backbone.path / PREPROCESSOR_FILE)
        ),
        window=WindowConfig(
            **{**dataclasses.asdict(base.window), **_fields(WindowConfig, d.get("flashdrive_window", {}))}
        ),
    )
    _check_token_fields(cfg, d, source)
    return cfg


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
