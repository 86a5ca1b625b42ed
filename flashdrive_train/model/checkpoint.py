"""Alpamayo checkpoint directories: ``config.json`` + (sharded) safetensors, read and written.

A real Alpamayo-R1 / 1.5 ``config.json`` names its backbone by hub id (``vlm_name_or_path``) and
carries the expert / action-head settings under ``*_cfg`` keys. It is parsed here directly, never
through Alpamayo's config class (which calls the network). Checkpoints this project writes use the
same keys plus ``vlm_config`` (the transformers Qwen3-VL dict of a backbone that is not the 8B one)
and ``flashdrive_window`` (the sample window the model was trained for).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

import torch

from .config import (
    ActionInProjConfig,
    ActionSpaceConfig,
    DiffusionConfig,
    ExpertConfig,
    ImageProcessorConfig,
    VLAConfig,
    VLMConfig,
    WindowConfig,
)
from .loading import (
    CheckpointMismatchError,
    load_state_dict_strict,
    read_config_json,
    read_safetensors_dir,
    write_safetensors_dir,
)
from .presets import load_preset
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

_ARCH = {"alpamayo_r1": "AlpamayoR1", "alpamayo1_5": "Alpamayo1_5"}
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
        "expert_cfg": dataclasses.asdict(cfg.expert),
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
        "diffusion_cfg": {"_target_": f"{pkg}.diffusion.flow_matching.FlowMatching", **dataclasses.asdict(cfg.diffusion)},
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


def vla_config_from_alpamayo(d: dict[str, Any], source: str = "config.json") -> VLAConfig:
    """Parse an Alpamayo ``config.json`` dict; what it does not say comes from the model_type's preset."""
    model_type = d.get("model_type")
    if model_type not in _ARCH:
        raise ValueError(
            f"{source}: model_type={model_type!r} is not an Alpamayo checkpoint; expected one of {sorted(_ARCH)}"
        )
    base = load_preset(model_type)
    if "vlm_config" in d:
        vlm = VLMConfig.from_hf(d["vlm_config"])
    elif d.get("vlm_backend", "qwenvl3") == "qwenvl3":
        vlm = base.vlm  # the Qwen3-VL-8B backbone every released Alpamayo uses
        vlm = dataclasses.replace(vlm, text=dataclasses.replace(vlm.text, vocab_size=d.get("vocab_size", vlm.text.vocab_size)))
    else:
        raise ValueError(f"{source}: vlm_backend={d.get('vlm_backend')!r}; only 'qwenvl3' (Qwen3-VL) is supported")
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
        im_start_token_id=d.get("im_start_token_id", base.tokens.im_start_token_id),
        im_end_token_id=d.get("im_end_token_id", base.tokens.im_end_token_id),
    )
    image = dataclasses.replace(base.image, **_fields(ImageProcessorConfig, d.get("flashdrive_image", {})))
    image = dataclasses.replace(image, min_pixels=d.get("min_pixels", image.min_pixels), max_pixels=d.get("max_pixels", image.max_pixels))
    return VLAConfig(
        model_type=model_type,
        vlm=vlm,
        expert=ExpertConfig(**{**dataclasses.asdict(base.expert), **_fields(ExpertConfig, d.get("expert_cfg", {}))}),
        expert_non_causal_attention=d.get("expert_non_causal_attention", True),
        action_in_proj=ActionInProjConfig(
            **{**dataclasses.asdict(base.action_in_proj), **_fields(ActionInProjConfig, d.get("action_in_proj_cfg", {}))}
        ),
        action_space=ActionSpaceConfig(
            **{**dataclasses.asdict(base.action_space), **_fields(ActionSpaceConfig, d.get("action_space_cfg", {}))}
        ),
        diffusion=DiffusionConfig(
            **{**dataclasses.asdict(base.diffusion), **_fields(DiffusionConfig, d.get("diffusion_cfg", {}))}
        ),
        tokens=tokens,
        image=image,
        window=WindowConfig(**{**dataclasses.asdict(base.window), **_fields(WindowConfig, d.get("flashdrive_window", {}))}),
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


def overlay_vla(model: AlpamayoVLA, path: str | Path) -> list[str]:
    """Copy a partial checkpoint's tensors (e.g. a streaming_ft export: expert and projections) onto
    ``model``; every tensor must exist in the model with the same shape. Returns the names copied."""
    path = Path(path)
    state = read_safetensors_dir(path)
    own = model.state_dict()
    bad = [k for k in state if k not in own]
    if bad:
        raise CheckpointMismatchError(f"{path}: overlay tensors the model does not have: {bad[:5]}")
    shapes = [f"{k}: {tuple(v.shape)} vs model {tuple(own[k].shape)}" for k, v in state.items() if v.shape != own[k].shape]
    if shapes:
        raise CheckpointMismatchError(f"{path}: overlay shapes differ: {shapes[:5]}")
    with torch.no_grad():
        for k, v in state.items():
            own[k].copy_(v)
    return sorted(state)


def load_vla(
    path: str | Path,
    *,
    overlay: str | Path | None = None,
    dtype: torch.dtype | None = None,
    device: str | torch.device = "cpu",
) -> AlpamayoVLA:
    """Read an Alpamayo checkpoint directory (real or tiny) into the VLA, strictly by name and shape,
    then copy ``overlay``'s tensors over it (a partial export such as streaming_ft's).

    Buffers that Alpamayo 1.5 omits are rebuilt from the config when absent; every other missing,
    unexpected or mis-shaped tensor is an error naming it.
    """
    path = Path(path)
    cfg = vla_config_from_alpamayo(read_config_json(path), source=str(path / "config.json"))
    with torch.device("meta"):
        model = AlpamayoVLA(cfg)
    if dtype is not None:
        model = model.to(dtype=dtype)  # still on meta: allocate straight in the target dtype
    model = model.to_empty(device=device)
    model.vlm.tie_weights()  # to_empty unties shared parameters
    model.reset_buffers()
    state = read_safetensors_dir(path, device=device)
    if not any(k.startswith("vlm.") for k in state) and (path / "metadata.json").is_file():
        parent = json.loads((path / "metadata.json").read_text()).get("parent_checkpoint")
        raise CheckpointMismatchError(
            f"{path} holds only {sorted({k.split('.')[0] for k in state})} tensors (a partial export): "
            f"load_vla(<base>, overlay='{path}') with its base, e.g. {parent}"
        )
    load_state_dict_strict(model, state, source=str(path), allow_missing=ALPAMAYO_1_5_OMITTED)
    if overlay is not None:
        overlay_vla(model, overlay)
    return model


def load_tokenizer(base_dir: str | Path):
    """The tokenizer a base was trained with (``tokenizer.json`` beside its weights)."""
    from tokenizers import Tokenizer

    path = Path(base_dir) / "tokenizer.json"
    if not path.is_file():
        raise FileNotFoundError(f"base={base_dir}: {path.name} is missing (the tokenizer the base was trained with)")
    return Tokenizer.from_file(str(path))


def load_base(base_dir: str | Path, overlay: str | Path | None = None):
    """(model, tokenizer) of a base checkpoint directory, optionally overlaid (``load_vla``)."""
    tokenizer = load_tokenizer(base_dir)  # first: a missing tokenizer fails before any weights load
    return load_vla(base_dir, overlay=overlay), tokenizer
