"""Model configuration: one set of dataclasses for the tiny stand-in and the real Alpamayo shapes.

Field names follow transformers' Qwen3-VL config and Alpamayo's ``config.json`` so that a real
checkpoint's config maps onto them key for key. Presets live as YAML in ``conf/model/``.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from ..typecheck import ConfigFieldError, field_types, fits, type_name
from .cameras import in_index_order
from .config_limits import check_ranges


def _check_ranges(section: str, values: Any, where: str) -> None:
    sized = {"text": TextConfig, "vision": VisionConfig, "expert": ExpertConfig}[section]
    check_ranges(section, values, where, sized)  # the limits scale with these classes' defaults


def check_field_types(schema: type | Mapping[str, Any], values: Any, where: str) -> None:
    """Refuse a config section whose value is not an object, or any of whose keys that ``schema`` (a
    dataclass, or key -> type) knows holds a value of another type: one ``ConfigFieldError`` naming
    ``where`` (the section, after its file: ``<file>: expert_cfg``; ``<file>:`` for top-level keys),
    the key, the value and the type expected. Keys the schema does not know are left to the caller."""
    if not isinstance(values, Mapping):
        raise ConfigFieldError(f"{where} is {values!r}; expected an object")
    types_ = field_types(schema) if isinstance(schema, type) else schema
    sep = " " if where.endswith(":") else "."
    for key, value in values.items():
        if key in types_ and not fits(value, types_[key]):
            want = type_name(types_[key], mapping="an object")  # JSON's word for a mapping
            raise ConfigFieldError(
                f"{where}{sep}{key}={value!r} is a {type(value).__name__}; expected {want}"
            )


def require_keys(values: Mapping[str, Any], keys: tuple[str, ...], where: str) -> None:
    """Refuse a config section that lacks any of ``keys``, naming them and the section."""
    missing = [k for k in keys if k not in values]
    if missing:
        raise ConfigFieldError(f"{where} has no {', '.join(missing)} (required)")


@dataclass
class TextConfig:
    """Qwen3-VL text decoder (also the template the action expert is built from)."""

    vocab_size: int = 155697
    hidden_size: int = 4096
    intermediate_size: int = 12288
    num_hidden_layers: int = 36
    num_attention_heads: int = 32
    num_key_value_heads: int = 8
    head_dim: int = 128
    rms_norm_eps: float = 1e-6
    rope_theta: float = 5_000_000.0
    mrope_section: tuple[int, int, int] = (24, 20, 20)
    max_position_embeddings: int = 262144
    attention_bias: bool = False
    hidden_act: str = "silu"

    def __post_init__(self) -> None:
        _check_ranges("text", self, "text config")
        self.mrope_section = tuple(self.mrope_section)
        if sum(self.mrope_section) * 2 != self.head_dim:
            raise ValueError(
                f"text config: mrope_section {list(self.mrope_section)} must sum to head_dim/2 = "
                f"{self.head_dim // 2}"
            )
        if self.num_attention_heads % self.num_key_value_heads:
            raise ValueError(
                f"text config: num_attention_heads={self.num_attention_heads} must be a multiple of "
                f"num_key_value_heads={self.num_key_value_heads}"
            )

    @classmethod
    def from_hf(cls, t: dict[str, Any], where: str = "text_config") -> TextConfig:
        """Parse a transformers Qwen3-VL ``text_config`` dict, old (``rope_theta`` + ``rope_scaling``)
        or new (``rope_parameters``) rope keys; a top-level ``rope_theta`` wins over a nested one.
        ``where`` names the dict in errors (a missing key or a value of the wrong type)."""
        defaulted = ("num_key_value_heads", "head_dim")  # null there means "derive it", as in transformers
        check_field_types(cls, {k: v for k, v in t.items() if not (v is None and k in defaulted)}, where)
        required = ("vocab_size", "hidden_size", "intermediate_size", "num_hidden_layers")
        require_keys(t, (*required, "num_attention_heads"), where)
        rope = t.get("rope_parameters") or t.get("rope_scaling") or {}
        check_field_types(cls, rope, f"{where}.rope_parameters")
        _check_ranges("text", t, where)  # naming the file's key (construction would say "text config")
        return cls(
            vocab_size=t["vocab_size"],
            hidden_size=t["hidden_size"],
            intermediate_size=t["intermediate_size"],
            num_hidden_layers=t["num_hidden_layers"],
            num_attention_heads=t["num_attention_heads"],
            num_key_value_heads=t.get("num_key_value_heads") or t["num_attention_heads"],
            head_dim=t.get("head_dim") or t["hidden_size"] // t["num_attention_heads"],
            rms_norm_eps=t.get("rms_norm_eps", 1e-6),
            rope_theta=t.get("rope_theta", rope.get("rope_theta", 5_000_000.0)),
            mrope_section=t.get("mrope_section", rope.get("mrope_section", (24, 20, 20))),
            max_position_embeddings=t.get("max_position_embeddings", 262144),
            attention_bias=t.get("attention_bias", False),
            hidden_act=t.get("hidden_act", "silu"),
        )

    def to_hf(self) -> dict[str, Any]:
        """The transformers ``text_config`` dict (new-style ``rope_parameters``)."""
        t = dataclasses.asdict(self)
        rope_theta, mrope = t.pop("rope_theta"), list(t.pop("mrope_section"))
        t["rope_parameters"] = {
            "rope_type": "default",
            "rope_theta": rope_theta,
            "mrope_section": mrope,
            "mrope_interleaved": True,
        }
        return t


@dataclass
class VisionConfig:
    """Qwen3-VL vision tower."""

    depth: int = 27
    hidden_size: int = 1152
    intermediate_size: int = 4304
    num_heads: int = 16
    in_channels: int = 3
    patch_size: int = 16
    temporal_patch_size: int = 2
    spatial_merge_size: int = 2
    out_hidden_size: int = 4096
    num_position_embeddings: int = 2304
    deepstack_visual_indexes: tuple[int, ...] = (8, 16, 24)
    hidden_act: str = "gelu_pytorch_tanh"

    def __post_init__(self) -> None:
        _check_ranges("vision", self, "vision config")
        self.deepstack_visual_indexes = tuple(self.deepstack_visual_indexes)
        side = int(round(self.num_position_embeddings**0.5))
        if side * side != self.num_position_embeddings:
            raise ValueError(
                f"vision config: num_position_embeddings={self.num_position_embeddings} must be a square"
            )
        bad = [i for i in self.deepstack_visual_indexes if not 0 <= i < self.depth]
        if bad:
            raise ValueError(f"vision config: deepstack_visual_indexes {bad} outside depth {self.depth}")


@dataclass
class ImageProcessorConfig:
    """Qwen2-VL-style smart resize + normalisation (Alpamayo uses Qwen3-VL-2B's processor)."""

    min_pixels: int = 163840
    max_pixels: int = 196608
    image_mean: tuple[float, float, float] = (0.5, 0.5, 0.5)
    image_std: tuple[float, float, float] = (0.5, 0.5, 0.5)

    def __post_init__(self) -> None:
        self.image_mean = tuple(self.image_mean)
        self.image_std = tuple(self.image_std)


@dataclass
class VLMConfig:
    """The Qwen3-VL backbone: text + vision + the Qwen ids that the model itself reads."""

    text: TextConfig = field(default_factory=TextConfig)
    vision: VisionConfig = field(default_factory=VisionConfig)
    image_token_id: int = 151655
    video_token_id: int = 151656
    vision_start_token_id: int = 151652
    vision_end_token_id: int = 151653
    tie_word_embeddings: bool = False

    def __post_init__(self) -> None:
        if isinstance(self.text, dict):
            self.text = TextConfig(**self.text)
        if isinstance(self.vision, dict):
            self.vision = VisionConfig(**self.vision)
        if self.vision.out_hidden_size != self.text.hidden_size:
            raise ValueError(
                f"vlm config: vision.out_hidden_size={self.vision.out_hidden_size} must equal "
                f"text.hidden_size={self.text.hidden_size}"
            )

    @classmethod
    def from_hf(cls, d: dict[str, Any], where: str = "config.json") -> VLMConfig:
        """Parse a transformers ``Qwen3VLConfig`` dict (``config.json``), old or new rope keys.
        ``where`` names the dict in errors (a missing key or a value of the wrong type)."""
        check_field_types(cls, d, where)
        require_keys(d, ("text_config", "vision_config"), where)
        text = TextConfig.from_hf(dict(d["text_config"]), f"{where}: text_config")
        v = dict(d["vision_config"])
        check_field_types(VisionConfig, v, f"{where}: vision_config")
        required = ("depth", "hidden_size", "intermediate_size", "num_heads", "patch_size")
        required += ("temporal_patch_size", "spatial_merge_size", "out_hidden_size")
        required += ("num_position_embeddings", "deepstack_visual_indexes")
        require_keys(v, required, f"{where}: vision_config")
        _check_ranges("vision", v, f"{where}: vision_config")
        vision = VisionConfig(
            depth=v["depth"],
            hidden_size=v["hidden_size"],
            intermediate_size=v["intermediate_size"],
            num_heads=v["num_heads"],
            in_channels=v.get("in_channels", 3),
            patch_size=v["patch_size"],
            temporal_patch_size=v["temporal_patch_size"],
            spatial_merge_size=v["spatial_merge_size"],
            out_hidden_size=v["out_hidden_size"],
            num_position_embeddings=v["num_position_embeddings"],
            deepstack_visual_indexes=v["deepstack_visual_indexes"],
            hidden_act=v.get("hidden_act", "gelu_pytorch_tanh"),
        )
        return cls(
            text=text,
            vision=vision,
            image_token_id=d.get("image_token_id", 151655),
            video_token_id=d.get("video_token_id", 151656),
            vision_start_token_id=d.get("vision_start_token_id", 151652),
            vision_end_token_id=d.get("vision_end_token_id", 151653),
            tie_word_embeddings=d.get("tie_word_embeddings", False),
        )

    def to_hf(self) -> dict[str, Any]:
        """The transformers ``Qwen3VLConfig`` dict for these shapes (for parity tests and export)."""
        t = self.text.to_hf()
        v = dataclasses.asdict(self.vision)
        v["deepstack_visual_indexes"] = list(v["deepstack_visual_indexes"])
        return {
            "model_type": "qwen3_vl",
            "architectures": ["Qwen3VLForConditionalGeneration"],
            "text_config": t,
            "vision_config": v,
            "image_token_id": self.image_token_id,
            "video_token_id": self.video_token_id,
            "vision_start_token_id": self.vision_start_token_id,
            "vision_end_token_id": self.vision_end_token_id,
            "tie_word_embeddings": self.tie_word_embeddings,
        }


# Text-config keys an ``expert_cfg`` may carry that do not change the expert's computation here:
# dtypes and attention kernels are run settings, the rest are HF bookkeeping.
EXPERT_CFG_RUN_KEYS: frozenset[str] = frozenset(
    {
        "dtype",
        "torch_dtype",
        "attn_implementation",
        "_attn_implementation",
        "_attn_implementation_internal",
        "initializer_range",
        "use_cache",
        "bos_token_id",
        "eos_token_id",
        "pad_token_id",
        "model_type",
        "tie_word_embeddings",
        "transformers_version",
        "architectures",
        "output_attentions",
        "output_hidden_states",
        "return_dict",
        "attention_dropout",
        "vocab_size",
    }
)
# The expert reads the VLM's layer-i KV cache, so these must stay the VLM's.
EXPERT_SHARED_KEYS: tuple[str, ...] = ("num_hidden_layers", "num_key_value_heads", "head_dim")


@dataclass
class ExpertConfig:
    """Overrides applied to the text config to build the action expert (Alpamayo's ``expert_cfg``).

    As in Alpamayo (``alpamayo_r1.py``: ``setattr(expert_config, key, value)`` for every key), every
    key applies: the four widths below, and any other text-config field in ``overrides`` (e.g.
    ``rms_norm_eps``, ``rope_theta``). Layer count, KV heads and head_dim must stay the VLM's so that
    expert layer i can attend over the VLM's layer-i KV cache. ``dtype`` is the expert's dtype in
    Alpamayo's build (``expert_cfg.dtype``); under ``keep_same_dtype`` the action head's rebuilt
    buffers are rounded to it.
    """

    hidden_size: int = 2048
    intermediate_size: int = 8256
    num_attention_heads: int = 16
    head_dim: int = 128
    overrides: dict[str, Any] = field(default_factory=dict)
    dtype: str | None = None

    def __post_init__(self) -> None:
        _check_ranges("expert", self, "expert config")
        names = {f.name for f in dataclasses.fields(TextConfig)}
        bad = sorted(set(self.overrides) - names)
        if bad:
            raise ValueError(
                f"expert overrides {bad} are not text-config fields; expected some of {sorted(names)}"
            )

    def text_config(self, vlm_text: TextConfig) -> TextConfig:
        if self.head_dim != vlm_text.head_dim:
            raise ValueError(
                f"expert_cfg.head_dim={self.head_dim} must equal the VLM's head_dim={vlm_text.head_dim} "
                "(the expert reads the VLM's per-layer KV cache)"
            )
        for key in EXPERT_SHARED_KEYS:
            if key in self.overrides and self.overrides[key] != getattr(vlm_text, key):
                raise ValueError(
                    f"expert_cfg.{key}={self.overrides[key]} must equal the VLM's {key}="
                    f"{getattr(vlm_text, key)} (the expert reads the VLM's per-layer KV cache)"
                )
        return dataclasses.replace(
            vlm_text,
            **self.overrides,
            hidden_size=self.hidden_size,
            intermediate_size=self.intermediate_size,
            num_attention_heads=self.num_attention_heads,
        )

    @classmethod
    def from_alpamayo(cls, expert_cfg: dict[str, Any], vlm_text: TextConfig, source: str) -> ExpertConfig:
        """An ``expert_cfg`` dict applied on top of the VLM's text config, key by key as Alpamayo does.

        A key that is neither a text-config field nor a run setting (``EXPERT_CFG_RUN_KEYS``) is an
        error naming it: silently dropping it could build a different expert than Alpamayo's.
        """
        where = f"{source}: expert_cfg"
        check_field_types(TextConfig, expert_cfg, where)
        _check_ranges("expert", expert_cfg, where)
        base_hf = vlm_text.to_hf()
        understood = set(base_hf) | {f.name for f in dataclasses.fields(TextConfig)} | {"rope_scaling"}
        unknown = sorted(set(expert_cfg) - understood - EXPERT_CFG_RUN_KEYS)
        if unknown:
            raise ValueError(
                f"{source}: expert_cfg has keys {unknown} that this project cannot apply to the expert; "
                f"it understands {sorted(understood)} "
                f"(and ignores run settings {sorted(EXPERT_CFG_RUN_KEYS)})"
            )
        if expert_cfg.get("attention_dropout", 0.0):
            raise ValueError(
                f"{source}: expert_cfg.attention_dropout={expert_cfg['attention_dropout']}; "
                "only 0 is supported"
            )
        merged = {**base_hf, **{k: v for k, v in expert_cfg.items() if k in understood}}
        nested_rope = "rope_scaling" in expert_cfg or "rope_parameters" in expert_cfg
        if nested_rope and "rope_theta" not in expert_cfg:
            nested = expert_cfg.get("rope_parameters") or expert_cfg.get("rope_scaling") or {}
            merged["rope_theta"] = nested.get("rope_theta", vlm_text.rope_theta)
        merged.setdefault("rope_theta", vlm_text.rope_theta)
        try:
            text = TextConfig.from_hf(merged, where)
        except ConfigFieldError:
            raise
        except ValueError as err:
            raise ValueError(f"{where}: {err}") from None
        widths = ("hidden_size", "intermediate_size", "num_attention_heads", "head_dim")
        overrides = {
            f.name: getattr(text, f.name)
            for f in dataclasses.fields(TextConfig)
            if f.name not in (*widths, "vocab_size") and getattr(text, f.name) != getattr(vlm_text, f.name)
        }
        dtype = expert_cfg.get("dtype", expert_cfg.get("torch_dtype"))
        return cls(
            **{w: getattr(text, w) for w in widths},
            overrides=overrides,
            dtype=None if dtype is None else str(dtype).removeprefix("torch."),
        )

    def to_alpamayo(self) -> dict[str, Any]:
        """The ``expert_cfg`` dict (text-config key names)."""
        out: dict[str, Any] = {
            "head_dim": self.head_dim,
            "hidden_size": self.hidden_size,
            "intermediate_size": self.intermediate_size,
            "num_attention_heads": self.num_attention_heads,
            **{k: list(v) if isinstance(v, tuple) else v for k, v in self.overrides.items()},
        }
        if self.dtype is not None:
            out["dtype"] = self.dtype
        return out


@dataclass
class ActionInProjConfig:
    """``PerWaypointActionInProjV2``: Fourier features of each action channel and of t, MLP, LayerNorm."""

    hidden_size: int = 512
    num_enc_layers: int = 2
    num_fourier_feats: int = 20
    max_freq: float = 100.0

    def __post_init__(self) -> None:
        if self.num_fourier_feats % 2:
            raise ValueError(f"action_in_proj_cfg.num_fourier_feats={self.num_fourier_feats} must be even")


@dataclass
class ActionSpaceConfig:
    """``UnicycleAccelCurvatureActionSpace``: (acceleration, curvature) per waypoint, z-scored."""

    n_waypoints: int = 64
    dt: float = 0.1
    accel_mean: float = 0.029027
    accel_std: float = 0.681043
    curvature_mean: float = 0.000269217
    curvature_std: float = 0.0261483
    accel_bounds: tuple[float, float] = (-9.8, 9.8)
    curvature_bounds: tuple[float, float] = (-0.33, 0.33)
    theta_lambda: float = 1e-6
    theta_ridge: float = 1e-8
    v_lambda: float = 1e-6
    v_ridge: float = 1e-4
    a_lambda: float = 1e-4
    a_ridge: float = 1e-4
    kappa_lambda: float = 1e-4
    kappa_ridge: float = 1e-4

    def __post_init__(self) -> None:
        self.accel_bounds = tuple(self.accel_bounds)
        self.curvature_bounds = tuple(self.curvature_bounds)


@dataclass
class DiffusionConfig:
    """Flow matching: noise at t=0, data at t=1; Euler sampling on ``num_inference_steps``."""

    num_inference_steps: int = 10
    int_method: str = "euler"  # Alpamayo's diffusion_cfg name; Euler is the only method
    t_sampler: str = "beta"  # "beta" (Alpamayo default) or "uniform"
    beta_alpha: float = 1.5
    beta_beta: float = 1.0
    t_max: float = 0.999
    # Alpamayo 1.5's classifier-free guidance over the navigation text (diffusion/base.py,
    # flow_matching.py): whether the checkpoint was trained for it, and the blend weight w of
    # v = (1 - w) v_uncond + w v_cond the engine's ``guidance`` rows sample with
    use_classifier_free_guidance: bool = False
    inference_guidance_weight: float = 1.0

    def __post_init__(self) -> None:
        if not isinstance(self.use_classifier_free_guidance, bool):
            raise ValueError(
                f"diffusion.use_classifier_free_guidance={self.use_classifier_free_guidance!r}; "
                "expected true or false"
            )
        w = self.inference_guidance_weight
        if isinstance(w, bool) or not isinstance(w, int | float) or not math.isfinite(w):
            raise ValueError(f"diffusion.inference_guidance_weight={w!r}; expected a finite number")
        self.inference_guidance_weight = float(w)


@dataclass
class TokenConfig:
    """Alpamayo's id scheme: base text vocab, then ``<i*>`` bins (future, then history), then specials."""

    base_vocab_size: int = 151669  # the text tokenizer's length; <i0> starts here
    num_future_bins: int = 3000
    num_history_bins: int = 1000
    traj_vocab_size: int = 4000
    history_delta_min: tuple[float, float, float] = (-4.0, -4.0, -10.0)
    history_delta_max: tuple[float, float, float] = (4.0, 4.0, 10.0)
    future_action_bound: float = 10.0  # discrete future path: bins over +/- this, in normalised units
    # Qwen chat ids the prompt uses (inside the base vocab)
    im_start_token_id: int = 151644
    im_end_token_id: int = 151645

    def __post_init__(self) -> None:
        self.history_delta_min = tuple(self.history_delta_min)
        self.history_delta_max = tuple(self.history_delta_max)
        if self.num_future_bins + self.num_history_bins > self.traj_vocab_size:
            raise ValueError(
                f"tokens: num_future_bins + num_history_bins = "
                f"{self.num_future_bins + self.num_history_bins} "
                f"exceeds traj_vocab_size={self.traj_vocab_size}"
            )


@dataclass
class WindowConfig:
    """What one sample holds: cameras x frames, history and future poses (10 Hz)."""

    cameras: tuple[str, ...] = (
        "camera_cross_left_120fov",
        "camera_front_wide_120fov",
        "camera_cross_right_120fov",
        "camera_front_tele_30fov",
    )
    num_frames: int = 4
    num_history_steps: int = 16
    num_future_steps: int = 64
    image_height: int = 1080  # raw frame size before the processor's smart resize
    image_width: int = 1920

    def __post_init__(self) -> None:
        # NVIDIA's loader sorts the views by camera index (load_physical_aiavdataset.py) and its
        # training recipes assert that order, so the data, the prompt and the engine take them so too
        self.cameras = in_index_order(self.cameras)


# The model types whose release prompts carry both labels when a config does not say: NVIDIA's 1.5
# helper labels every camera and frame whenever the loader's camera_indices are passed, as all its
# examples do (helper.create_message, test_inference.py)
LABELLED_MODEL_TYPES = frozenset({"alpamayo1_5"})
# The model types whose prompts carry a window's navigation text in the route span: Alpamayo 1.5's
# chat template has a route component (alpamayo-recipes chat_template/r1_5.py, nav.yaml; NVIDIA's 1.5
# helper adds the span whenever nav_text is given); R1's has none, so R1 prompts never change with it
ROUTE_MODEL_TYPES = frozenset({"alpamayo1_5"})


@dataclass
class VLAConfig:
    """The whole Alpamayo-layout VLA: backbone, expert overrides, action head, tokens, window."""

    model_type: str = "alpamayo_r1"
    vlm: VLMConfig = field(default_factory=VLMConfig)
    expert: ExpertConfig = field(default_factory=ExpertConfig)
    expert_non_causal_attention: bool = True
    action_in_proj: ActionInProjConfig = field(default_factory=ActionInProjConfig)
    action_space: ActionSpaceConfig = field(default_factory=ActionSpaceConfig)
    diffusion: DiffusionConfig = field(default_factory=DiffusionConfig)
    tokens: TokenConfig = field(default_factory=TokenConfig)
    image: ImageProcessorConfig = field(default_factory=ImageProcessorConfig)
    window: WindowConfig = field(default_factory=WindowConfig)
    # Alpamayo 1.5's prompt labels (its config.json keys): the camera's display name before each
    # camera's first frame, "frame k " before each frame; each on its own, as NVIDIA's recipes set them
    # (vla_processor default.yaml: neither, nav.yaml: both). None: the model type's release format
    # (``camera_labels`` / ``frame_labels``).
    include_camera_ids: bool | None = None
    include_frame_nums: bool | None = None
    # The run's dtype for the frozen parts (``model.dtype``): "float32" or "bfloat16". A run setting,
    # never read from a checkpoint; trainable parts keep fp32 master weights either way.
    dtype: str = "float32"

    def __post_init__(self) -> None:
        if self.dtype not in ("float32", "bfloat16"):
            raise ValueError(f"model.dtype={self.dtype!r}; expected 'float32' or 'bfloat16'")
        for name, cls in (
            ("vlm", VLMConfig),
            ("expert", ExpertConfig),
            ("action_in_proj", ActionInProjConfig),
            ("action_space", ActionSpaceConfig),
            ("diffusion", DiffusionConfig),
            ("tokens", TokenConfig),
            ("image", ImageProcessorConfig),
            ("window", WindowConfig),
        ):
            value = getattr(self, name)
            if isinstance(value, dict):
                setattr(self, name, cls(**value))
        if self.window.num_future_steps != self.action_space.n_waypoints:
            raise ValueError(
                f"window.num_future_steps={self.window.num_future_steps} must equal "
                f"action_space.n_waypoints={self.action_space.n_waypoints}"
            )

    @property
    def camera_labels(self) -> bool:
        """Whether prompts name each camera before its first frame."""
        if self.include_camera_ids is None:
            return self.model_type in LABELLED_MODEL_TYPES
        return self.include_camera_ids

    @property
    def frame_labels(self) -> bool:
        """Whether prompts put ``frame k `` before each frame."""
        if self.include_frame_nums is None:
            return self.model_type in LABELLED_MODEL_TYPES
        return self.include_frame_nums

    @property
    def route_in_prompt(self) -> bool:
        """Whether prompts put a window's navigation text in ``<|route_start|>`` … ``<|route_end|>``."""
        return self.model_type in ROUTE_MODEL_TYPES

    @property
    def expert_text(self) -> TextConfig:
        return self.expert.text_config(self.vlm.text)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)
