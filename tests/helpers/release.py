"""A checkpoint folder shaped like NVIDIA's Alpamayo release, at tiny size, and its backbone folder.

Written the way NVIDIA's files are, by hand and with the libraries (not through this project's
writer), so the loader is tested against the release's layout rather than against itself:

- ``<root>/<ckpt>/config.json`` in the release schema: the keys ``save_pretrained`` writes for
  ``AlpamayoR1Config`` / ``Alpamayo1_5Config`` (NVlabs/alpamayo ``models/base_model.py``
  ``ReasoningVLAConfig``, ``config.py``): ``vlm_name_or_path`` is a hub id, there is no
  ``vlm_config``; ``vocab_size``, ``traj_token_start_idx`` and ``traj_token_ids`` are what NVIDIA's
  tokenizer build gives; ``expert_cfg`` carries ``dtype`` as the release does;
- ``model-0000i-of-0000n.safetensors`` + ``model.safetensors.index.json``, all tensors bf16; for 1.5
  the non-persistent buffers (Fourier frequencies, action statistics) are absent; no tokenizer file;
- ``<root>/<backbone>/``: a Hugging Face-layout Qwen3-VL folder (``config.json`` with text_config and
  vision_config in transformers 4.57's style, tokenizer files, ``preprocessor_config.json``).
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass, replace
from pathlib import Path

import torch
from safetensors.torch import save_file

from flashdrive_train.data.world.tokenizer import write_tiny_backbone_tokenizer
from flashdrive_train.model.config import VLAConfig
from flashdrive_train.model.presets import load_preset
from flashdrive_train.model.vla import AlpamayoVLA

HUB_ID = "flashdrive-fixtures/Qwen3-VL-tiny-Instruct"  # a hub-style id no hub serves
# NVIDIA's added specials in their order (alpamayo_r1 base_model.py SPECIAL_TOKENS_KEYS; 1.5 renames
# the unused ones _padding_k at the same positions). <|image_pad|> is Qwen's own, so it adds no id.
SPECIAL_KEYS = (
    "prompt_start",
    "prompt_end",
    "image_start",
    "image_pre_tkn",
    "image_end",
    "traj_history_start",
    "traj_history_pre_tkn",
    "traj_history_end",
    "cot_start",
    "cot_end",
    "meta_action_start",
    "meta_action_end",
    "traj_future_start",
    "traj_future_pre_tkn",
    "traj_future_end",
    "traj_history",
    "traj_future",
    "image_pad",
    "vectorized_wm_0",
    "vectorized_wm_1",
    "vectorized_wm_2",
    "vectorized_wm_3",
    "route_start",
    "route_pad",
    "route_end",
    "question_start",
    "question_end",
    "answer_start",
    "answer_end",
)
TRAJ_TOKEN = {
    "history": "traj_history",
    "future": "traj_future",
    "history_start": "traj_history_start",
    "future_start": "traj_future_start",
    "history_end": "traj_history_end",
    "future_end": "traj_future_end",
}
OMITTED_IN_1_5 = (
    "action_in_proj.sinus.0.freqs",
    "action_in_proj.sinus.1.freqs",
    "action_in_proj.timestep_fourier_encoder.freqs",
    "action_space.accel_mean",
    "action_space.accel_std",
    "action_space.curvature_mean",
    "action_space.curvature_std",
)
_PKG = {"alpamayo_r1": "alpamayo_r1", "alpamayo1_5": "alpamayo1_5"}
_ARCH = {"alpamayo_r1": "AlpamayoR1", "alpamayo1_5": "Alpamayo1_5"}


@dataclass
class ReleaseFixture:
    checkpoint: Path  # the Alpamayo folder
    backbone: Path  # the Qwen3-VL folder vlm_name_or_path names
    hub_id: str
    model: AlpamayoVLA  # the fp32 model whose weights were written (rounded to bf16)
    config: dict  # config.json as written


def special_ids(cfg: VLAConfig) -> dict[str, int]:
    """Ids NVIDIA's tokenizer build gives the added specials: after the <i*> block, in list order."""
    start = cfg.tokens.base_vocab_size + cfg.tokens.traj_vocab_size
    keys = [k for k in SPECIAL_KEYS if k != "image_pad"]
    return {k: start + i for i, k in enumerate(keys)}


def _qwen3_vl_config(cfg: VLAConfig) -> dict:
    """The backbone's config.json as transformers 4.57 writes Qwen3-VL's (rope_theta + rope_scaling)."""
    t, v = cfg.vlm.text, cfg.vlm.vision
    return {
        "architectures": ["Qwen3VLForConditionalGeneration"],
        "model_type": "qwen3_vl",
        "image_token_id": cfg.vlm.image_token_id,
        "video_token_id": cfg.vlm.video_token_id,
        "vision_start_token_id": cfg.vlm.vision_start_token_id,
        "vision_end_token_id": cfg.vlm.vision_end_token_id,
        "tie_word_embeddings": cfg.vlm.tie_word_embeddings,
        "transformers_version": "4.57.1",
        "text_config": {
            "model_type": "qwen3_vl_text",
            "attention_bias": t.attention_bias,
            "attention_dropout": 0.0,
            "bos_token_id": 0,
            "eos_token_id": cfg.tokens.im_end_token_id,
            "dtype": "bfloat16",
            "head_dim": t.head_dim,
            "hidden_act": t.hidden_act,
            "hidden_size": t.hidden_size,
            "initializer_range": 0.02,
            "intermediate_size": t.intermediate_size,
            "max_position_embeddings": t.max_position_embeddings,
            "num_attention_heads": t.num_attention_heads,
            "num_hidden_layers": t.num_hidden_layers,
            "num_key_value_heads": t.num_key_value_heads,
            "rms_norm_eps": t.rms_norm_eps,
            "rope_scaling": {
                "mrope_interleaved": True,
                "mrope_section": list(t.mrope_section),
                "rope_type": "default",
            },
            "rope_theta": t.rope_theta,
            "use_cache": True,
            "vocab_size": cfg.tokens.base_vocab_size,  # the backbone's own, before Alpamayo's tokens
        },
        "vision_config": {
            "model_type": "qwen3_vl",
            "deepstack_visual_indexes": list(v.deepstack_visual_indexes),
            "depth": v.depth,
            "hidden_act": v.hidden_act,
            "hidden_size": v.hidden_size,
            "in_channels": v.in_channels,
            "initializer_range": 0.02,
            "intermediate_size": v.intermediate_size,
            "num_heads": v.num_heads,
            "num_position_embeddings": v.num_position_embeddings,
            "out_hidden_size": v.out_hidden_size,
            "patch_size": v.patch_size,
            "spatial_merge_size": v.spatial_merge_size,
            "temporal_patch_size": v.temporal_patch_size,
        },
    }


def _preprocessor_config(cfg: VLAConfig) -> dict:
    v = cfg.vlm.vision
    return {
        "image_processor_type": "Qwen2VLImageProcessorFast",
        "processor_class": "Qwen3VLProcessor",
        "do_resize": True,
        "do_rescale": True,
        "rescale_factor": 1 / 255,
        "do_normalize": True,
        "image_mean": list(cfg.image.image_mean),
        "image_std": list(cfg.image.image_std),
        "patch_size": v.patch_size,
        "temporal_patch_size": v.temporal_patch_size,
        "merge_size": v.spatial_merge_size,
        "size": {"shortest_edge": cfg.image.min_pixels, "longest_edge": cfg.image.max_pixels},
    }


def _release_config(cfg: VLAConfig, hub_id: str, expert_extra: dict) -> dict:
    pkg, t, a = _PKG[cfg.model_type], cfg.tokens, cfg.action_space
    ids = special_ids(cfg)
    action_space_cfg = {
        "_target_": f"{pkg}.action_space.UnicycleAccelCurvatureActionSpace",
        "accel_mean": a.accel_mean,
        "accel_std": a.accel_std,
        "curvature_mean": a.curvature_mean,
        "curvature_std": a.curvature_std,
        "accel_bounds": list(a.accel_bounds),
        "curvature_bounds": list(a.curvature_bounds),
        "dt": a.dt,
        "n_waypoints": a.n_waypoints,
        "theta_lambda": a.theta_lambda,
        "theta_ridge": a.theta_ridge,
        "v_lambda": a.v_lambda,
        "v_ridge": a.v_ridge,
        "a_lambda": a.a_lambda,
        "a_ridge": a.a_ridge,
        "kappa_lambda": a.kappa_lambda,
        "kappa_ridge": a.kappa_ridge,
    }
    e = cfg.expert
    d = {
        "architectures": [_ARCH[cfg.model_type]],
        "model_type": cfg.model_type,
        "dtype": "bfloat16",
        "model_dtype": "bfloat16",
        "attn_implementation": "flash_attention_2",
        "transformers_version": "4.57.1",
        "vlm_name_or_path": hub_id,
        "vlm_backend": "qwenvl3",
        "traj_vocab_size": t.traj_vocab_size,
        "tokens_per_history_traj": 3 * cfg.window.num_history_steps,
        "tokens_per_future_traj": 2 * a.n_waypoints,
        "min_pixels": cfg.image.min_pixels,
        "max_pixels": cfg.image.max_pixels,
        "add_special_tokens": True,
        "vocab_size": max(ids.values()) + 1,
        "traj_token_start_idx": t.base_vocab_size,
        "traj_token_ids": {k: ids[v] for k, v in TRAJ_TOKEN.items()},
        "expert_cfg": {
            "head_dim": e.head_dim,
            "hidden_size": e.hidden_size,
            "intermediate_size": e.intermediate_size,
            "num_attention_heads": e.num_attention_heads,
            "dtype": "bfloat16",
            **expert_extra,
        },
        "expert_non_causal_attention": True,
        "keep_same_dtype": True,
        "action_in_proj_cfg": {
            "_target_": f"{pkg}.models.action_in_proj.PerWaypointActionInProjV2",
            "hidden_size": cfg.action_in_proj.hidden_size,
            "num_enc_layers": cfg.action_in_proj.num_enc_layers,
            "num_fourier_feats": cfg.action_in_proj.num_fourier_feats,
            "max_freq": cfg.action_in_proj.max_freq,
        },
        "action_out_proj_cfg": {"_target_": "torch.nn.Linear"},
        "action_space_cfg": action_space_cfg,
        "diffusion_cfg": {
            "_target_": f"{pkg}.diffusion.flow_matching.FlowMatching",
            "int_method": "euler",
            "num_inference_steps": cfg.diffusion.num_inference_steps,
            "x_dims": "???",
        },
        "hist_traj_tokenizer_cfg": {
            "_target_": f"{pkg}.models.delta_tokenizer.DeltaTrajectoryTokenizer",
            "ego_xyz_min": list(t.history_delta_min),
            "ego_xyz_max": list(t.history_delta_max),
            "num_bins": t.num_history_bins,
        },
        "traj_tokenizer_cfg": {
            "_target_": f"{pkg}.action_space.discrete_action_space.DiscreteTrajectoryTokenizer",
            "action_space_cfg": action_space_cfg,
            "dims_min": [-t.future_action_bound] * 2,
            "dims_max": [t.future_action_bound] * 2,
            "num_bins": t.num_future_bins,
        },
    }
    if cfg.model_type == "alpamayo1_5":
        # Alpamayo1_5Config's own keys, which save_pretrained always writes
        d |= {"include_camera_ids": cfg.camera_labels, "include_frame_nums": cfg.frame_labels}
    return d


def _write_shards(state: dict[str, torch.Tensor], folder: Path, num_shards: int) -> None:
    keys = list(state)
    total = sum(v.numel() * v.element_size() for v in state.values())
    per = total / num_shards
    shards: list[list[str]] = [[]]
    size = 0
    for k in keys:
        nbytes = state[k].numel() * state[k].element_size()
        if shards[-1] and size + nbytes > per and len(shards) < num_shards:
            shards.append([])
            size = 0
        shards[-1].append(k)
        size += nbytes
    n = len(shards)
    weight_map = {}
    for i, names in enumerate(shards, 1):
        name = f"model-{i:05d}-of-{n:05d}.safetensors"
        save_file({k: state[k].contiguous() for k in names}, str(folder / name), metadata={"format": "pt"})
        weight_map |= dict.fromkeys(names, name)
    index = {"metadata": {"total_size": total}, "weight_map": weight_map}
    (folder / "model.safetensors.index.json").write_text(json.dumps(index, indent=2))


def write_backbone(folder: Path, cfg: VLAConfig) -> Path:
    """A Hugging Face-layout Qwen3-VL folder for ``cfg``'s backbone."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "config.json").write_text(json.dumps(_qwen3_vl_config(cfg), indent=2))
    (folder / "preprocessor_config.json").write_text(json.dumps(_preprocessor_config(cfg), indent=2))
    write_tiny_backbone_tokenizer(folder, base_vocab_size=cfg.tokens.base_vocab_size)
    return folder


def release_config_json(cfg: VLAConfig, hub_id: str = HUB_ID) -> dict:
    """The ``config.json`` dict ``write_release`` writes for ``cfg``, without writing weights."""
    return _release_config(cfg, hub_id, {})


def release_config_for(model_type: str = "alpamayo_r1", preset: str = "tiny") -> VLAConfig:
    return replace(load_preset(preset), model_type=model_type)


def write_release(
    root: str | Path,
    model_type: str = "alpamayo_r1",
    *,
    cfg: VLAConfig | None = None,
    seed: int = 0,
    num_shards: int = 5,
    hub_id: str = HUB_ID,
    expert_extra: dict | None = None,
    model: AlpamayoVLA | None = None,
) -> ReleaseFixture:
    """Write ``<root>/Alpamayo-<type>-tiny`` (release layout) and ``<root>/Qwen3-VL-tiny`` (backbone).

    ``cfg`` defaults to the tiny preset with ``model_type``; the weights are ``model``'s or a freshly
    initialised one's (seeded), rounded to bf16. ``expert_extra`` adds keys to ``expert_cfg``.
    """
    root = Path(root)
    cfg = cfg or release_config_for(model_type)
    if model is None:
        torch.manual_seed(seed)
        model = AlpamayoVLA(cfg).eval()
        with torch.no_grad():  # a non-zero output bias, so sampled actions are far from zero
            model.action_out_proj.bias.normal_()
    ckpt = root / f"Alpamayo-{model_type}-tiny"
    ckpt.mkdir(parents=True, exist_ok=True)
    state = {
        k: v.detach().to(torch.bfloat16) if v.is_floating_point() else v.detach()
        for k, v in model.state_dict().items()
    }
    if model_type == "alpamayo1_5":
        state = {k: v for k, v in state.items() if k not in OMITTED_IN_1_5}
    d = _release_config(cfg, hub_id, expert_extra or {})
    (ckpt / "config.json").write_text(json.dumps(d, indent=2))
    _write_shards(state, ckpt, num_shards)
    backbone = write_backbone(root / "Qwen3-VL-tiny", cfg)
    return ReleaseFixture(ckpt, backbone, hub_id, model, d)


def install_in_hf_cache(
    backbone: Path, cache_dir: str | Path, repo_id: str, revision: str = "0" * 40
) -> Path:
    """Lay ``backbone`` out as the Hugging Face hub cache does (``models--org--name/snapshots/<rev>``,
    ``refs/main``), as ``huggingface-cli download`` would have left it."""
    repo = Path(cache_dir) / ("models--" + repo_id.replace("/", "--"))
    snap = repo / "snapshots" / revision
    shutil.copytree(backbone, snap, dirs_exist_ok=True)
    (repo / "refs").mkdir(parents=True, exist_ok=True)
    (repo / "refs" / "main").write_text(revision)
    return snap


def backbone_of(cfg: VLAConfig):
    """``cfg``'s backbone as read from a folder (config.json + preprocessor config), without a folder."""
    from flashdrive_train.model.backbone import Backbone

    return Backbone(Path(HUB_ID), _qwen3_vl_config(cfg), _preprocessor_config(cfg))


def chat_token_lookup(cfg: VLAConfig):
    """A tokenizer's id lookup for the two chat tokens the parser asks for."""
    return {"<|im_start|>": cfg.tokens.im_start_token_id, "<|im_end|>": cfg.tokens.im_end_token_id}.get
