"""An Alpamayo ``config.json``, both ways: ``alpamayo_config`` writes a VLAConfig in Alpamayo's schema
(the keys NVIDIA's ``save_pretrained`` writes, plus this project's ``vlm_config``, chat-token ids and
sample window); ``vla_config_from_alpamayo`` parses a released or this project's config.json, each
key type-checked and the token fields checked against the id scheme, naming the file and key."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import torch

from .backbone import PREPROCESSOR_FILE, Backbone
from .checkpoint_checks import ARCHITECTURES
from .config import (
    ActionInProjConfig,
    ActionSpaceConfig,
    ConfigFieldError,
    DiffusionConfig,
    ExpertConfig,
    ImageProcessorConfig,
    TokenConfig,
    VLAConfig,
    VLMConfig,
    WindowConfig,
    check_field_types,
)
from .presets import load_preset

_ARCH = ARCHITECTURES
_REAL_BACKBONE = "nvidia/Cosmos-Reason2-8B"  # the backbone Alpamayo's training configs name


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
        "include_camera_ids": cfg.camera_labels,
        "include_frame_nums": cfg.frame_labels,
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
        "given (Base.resolve reads them from the backbone folder's tokenizer.json)"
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
    "include_camera_ids": bool,
    "include_frame_nums": bool,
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


def _vlm_config(d: dict[str, Any], source: str, backbone: Backbone | None) -> tuple[VLMConfig, Any]:
    """The VLM's shapes (``vlm_config``, else the backbone folder's config.json, whose preprocessor
    config comes back too), its text vocabulary resized to ``vocab_size`` as NVIDIA does."""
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
            "vlm_config; the backbone folder is needed for its shapes (Base.resolve resolves it)"
        )
    if "vocab_size" in d:  # NVIDIA: vlm_config.text_config.vocab_size = config.vocab_size
        vlm = dataclasses.replace(vlm, text=dataclasses.replace(vlm.text, vocab_size=d["vocab_size"]))
    return vlm, proc


def _token_config(
    base: TokenConfig, d: dict[str, Any], source: str, token_to_id: TokenLookup | None
) -> TokenConfig:
    """The trajectory tokenizers' vocabulary and bins and the chat-token ids; unset: ``base``'s."""
    hist = d.get("hist_traj_tokenizer_cfg", {})
    fut = d.get("traj_tokenizer_cfg", {})
    return dataclasses.replace(
        base,
        base_vocab_size=d.get("traj_token_start_idx", base.base_vocab_size),
        traj_vocab_size=d.get("traj_vocab_size", base.traj_vocab_size),
        num_history_bins=hist.get("num_bins", base.num_history_bins),
        num_future_bins=fut.get("num_bins", base.num_future_bins),
        future_action_bound=float(fut.get("dims_max", [base.future_action_bound])[0]),
        history_delta_min=tuple(hist.get("ego_xyz_min", base.history_delta_min)),
        history_delta_max=tuple(hist.get("ego_xyz_max", base.history_delta_max)),
        **_chat_ids(d, source, token_to_id),
    )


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
    vlm, proc = _vlm_config(d, source, backbone)
    tokens = _token_config(base.tokens, d, source, token_to_id)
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
        # the prompt's labels, each on its own; unset: the model type's release format
        include_camera_ids=d.get("include_camera_ids", base.include_camera_ids),
        include_frame_nums=d.get("include_frame_nums", base.include_frame_nums),
    )
    _check_token_fields(cfg, d, source)
    return cfg
