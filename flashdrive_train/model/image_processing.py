"""Qwen2-VL / Qwen3-VL image preprocessing in torch: smart resize, normalise, patchify.

Produces the same ``pixel_values`` / ``image_grid_thw`` as transformers' Qwen2-VL image processor (the
one Qwen3-VL uses): rows are patches in merge-block order (each 2x2 block of patches contiguous), each
row the flat (C, T, P, P) voxel of one patch, with a still image repeated over T. Works on any device,
so the engine can preprocess on the GPU.

Resizing is the processor's: NVIDIA's Alpamayo opens Qwen3-VL-2B-Instruct's processor folder, which
names the torchvision backend (``Qwen2VLImageProcessorFast``); torchvision hands uint8 frames on the
CPU to torch's own uint8 bicubic antialiased interpolation unchanged (separable passes in fixed point,
each rounded and clamped to uint8), and so does ``resize_frames``, pixel for pixel. Float frames are
resized in float. Against the PIL backend the uint8 path agrees to within one level.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
import torch.nn.functional as F

from flashdrive_train.model.config import ImageProcessorConfig, VisionConfig

Frames = np.ndarray | torch.Tensor


def smart_resize(
    height: int, width: int, factor: int = 32, min_pixels: int = 163840, max_pixels: int = 196608
) -> tuple[int, int]:
    """Qwen's target size: both sides multiples of ``factor``, area within [min_pixels, max_pixels],
    aspect ratio kept as closely as rounding allows. Defaults are Alpamayo's (Qwen3-VL, factor 32)."""
    if max(height, width) / min(height, width) > 200:
        raise ValueError(f"smart_resize: aspect ratio of {height}x{width} exceeds 200")
    # Python's round (half to even) on purpose: it is what the reference uses.
    h, w = round(height / factor) * factor, round(width / factor) * factor
    if h * w > max_pixels:
        scale = math.sqrt(height * width / max_pixels)
        h = max(factor, math.floor(height / scale / factor) * factor)
        w = max(factor, math.floor(width / scale / factor) * factor)
    elif h * w < min_pixels:
        scale = math.sqrt(min_pixels / (height * width))
        h = math.ceil(height * scale / factor) * factor
        w = math.ceil(width * scale / factor) * factor
    return h, w


def resized_size(
    height: int, width: int, proc_cfg: ImageProcessorConfig, vision_cfg: VisionConfig
) -> tuple[int, int]:
    """The (h, w) in pixels a height x width frame is resized to."""
    factor = vision_cfg.patch_size * vision_cfg.spatial_merge_size
    return smart_resize(height, width, factor, proc_cfg.min_pixels, proc_cfg.max_pixels)


def image_grid_thw(
    height: int, width: int, proc_cfg: ImageProcessorConfig, vision_cfg: VisionConfig
) -> tuple[int, int, int]:
    """The (t, h, w) patch grid of one still frame (t is always 1)."""
    h, w = resized_size(height, width, proc_cfg, vision_cfg)
    return 1, h // vision_cfg.patch_size, w // vision_cfg.patch_size


def num_image_tokens(
    height: int, width: int, proc_cfg: ImageProcessorConfig, vision_cfg: VisionConfig
) -> int:
    """LLM tokens (``<|image_pad|>`` count) for one height x width frame: patches / merge^2."""
    t, gh, gw = image_grid_thw(height, width, proc_cfg, vision_cfg)
    return t * gh * gw // vision_cfg.spatial_merge_size**2


def resize_frames(x: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Bicubic antialiased resize of frames [N, C, H, W], in their dtype.

    uint8 frames take torch's uint8 kernel, as the processor's torchvision backend does; it runs on the
    CPU (where the processor runs it), so frames on another device go there and back. Float frames are
    resized in float, without rounding.
    """
    if tuple(x.shape[-2:]) == (height, width):
        return x
    if x.dtype == torch.uint8:
        y = F.interpolate(x.cpu(), size=(height, width), mode="bicubic", align_corners=False, antialias=True)
        return y.to(x.device)
    return F.interpolate(x, size=(height, width), mode="bicubic", align_corners=False, antialias=True)


def patchify(x: torch.Tensor, vision_cfg: VisionConfig) -> torch.Tensor:
    """Normalised still frames [N, C, H, W] -> rows [N * gh * gw, C * T * P * P] in merge-block order."""
    n, c, height, width = x.shape
    p, m, t = vision_cfg.patch_size, vision_cfg.spatial_merge_size, vision_cfg.temporal_patch_size
    gh, gw = height // p, width // p
    if gh * p != height or gw * p != width or gh % m or gw % m:
        raise ValueError(
            f"patchify: frame {height}x{width} is not a multiple of patch*merge = {p * m} on both sides"
        )
    x = x.reshape(n, c, gh // m, m, p, gw // m, m, p)
    x = x.permute(0, 2, 5, 3, 6, 1, 4, 7)  # [n, gh/m, gw/m, m, m, C, P, P]
    # A still image fills all T temporal slots of the Conv3d with the same frame.
    x = x.unsqueeze(6).expand(*x.shape[:6], t, p, p)
    return x.reshape(n * gh * gw, c * t * p * p)


def _to_nchw(frames: Frames, channels: int) -> tuple[torch.Tensor, bool]:
    """Frames as [N, C, H, W] (uint8 kept, float as float32) plus whether they were uint8 (values
    0..255, channels-last)."""
    x = torch.from_numpy(np.ascontiguousarray(frames)) if isinstance(frames, np.ndarray) else frames
    if x.dim() == 3:
        x = x[None]
    shape = tuple(x.shape)
    if x.dim() != 4:
        raise ValueError(f"preprocess_images: expected [N, H, W, C] or [N, C, H, W] frames, got {shape}")
    is_uint8 = x.dtype == torch.uint8
    if is_uint8:
        if x.shape[-1] != channels:
            raise ValueError(f"preprocess_images: uint8 frames must be [N, H, W, {channels}], got {shape}")
        x = x.permute(0, 3, 1, 2)
    elif not x.is_floating_point():
        raise ValueError(f"preprocess_images: frames must be uint8 or float, got {x.dtype}")
    elif x.shape[1] != channels:
        raise ValueError(f"preprocess_images: float frames must be [N, {channels}, H, W], got {shape}")
    return (x if is_uint8 else x.float()), is_uint8


def preprocess_images(
    frames: Frames | Sequence[Frames],
    proc_cfg: ImageProcessorConfig,
    vision_cfg: VisionConfig,
    *,
    size: tuple[int, int] | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """RGB frames -> (pixel_values [N_patches, C*T*P*P] float32, image_grid_thw [n_images, 3] long).

    ``frames`` is uint8 [N, H, W, 3] (numpy or torch) or float [N, 3, H, W] in [0, 1], or a sequence of
    such batches (sizes may differ; output keeps their order). Outputs live on the frames' device.
    ``size``: the (h, w) to resize to instead of the smart resize of the frames' own size; the jobs pass
    the processor's size for the model's raw frame size, so frames a prepare already resized to it are
    not resized again (the smart resize is not idempotent when the pixel budget is tight: 1080x1920 ->
    32x64 -> 64x96 under a 4096-pixel budget).
    """
    if isinstance(frames, (list, tuple)):
        outs = [preprocess_images(f, proc_cfg, vision_cfg, size=size) for f in frames]
        return torch.cat([o[0] for o in outs]), torch.cat([o[1] for o in outs])
    x, is_uint8 = _to_nchw(frames, vision_cfg.in_channels)
    h, w = size or resized_size(x.shape[-2], x.shape[-1], proc_cfg, vision_cfg)
    x = resize_frames(x, h, w)
    if is_uint8:
        x = x.float() / 255.0
    mean = torch.tensor(proc_cfg.image_mean, dtype=x.dtype, device=x.device)[:, None, None]
    std = torch.tensor(proc_cfg.image_std, dtype=x.dtype, device=x.device)[:, None, None]
    pixel_values = patchify((x - mean) / std, vision_cfg)
    p = vision_cfg.patch_size
    grid = torch.tensor([[1, h // p, w // p]], dtype=torch.long, device=x.device).repeat(x.shape[0], 1)
    return pixel_values, grid
