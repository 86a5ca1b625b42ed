"""Vision tower and image preprocessing: parity with transformers' Qwen3-VL / Qwen2-VL reference code."""

import dataclasses
import hashlib
import importlib.util
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from transformers import Qwen3VLVisionConfig
from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil
from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import smart_resize as hf_smart_resize
from transformers.models.qwen3_vl.modeling_qwen3_vl import Qwen3VLVisionModel

from flashdrive_train.model.config import ImageProcessorConfig, VisionConfig
from flashdrive_train.model.image_processing import (
    image_grid_thw,
    num_image_tokens,
    preprocess_images,
    smart_resize,
)
from flashdrive_train.model.vision import VisionModel

TINY = VisionConfig(
    depth=4,
    hidden_size=64,
    intermediate_size=96,
    num_heads=4,
    patch_size=16,
    temporal_patch_size=2,
    spatial_merge_size=2,
    out_hidden_size=48,
    num_position_embeddings=36,
    deepstack_visual_indexes=(0, 2),
)
ALPAMAYO_PROC = ImageProcessorConfig(min_pixels=163840, max_pixels=196608)
LEVEL = 1 / 127.5  # one uint8 level after rescale (1/255) and normalise (std 0.5)


def _hf_vision(cfg: VisionConfig) -> Qwen3VLVisionModel:
    d = dataclasses.asdict(cfg)
    d["deepstack_visual_indexes"] = list(d["deepstack_visual_indexes"])
    hf_cfg = Qwen3VLVisionConfig(**d)
    hf_cfg._attn_implementation = "sdpa"
    model = Qwen3VLVisionModel(hf_cfg).eval()
    with torch.no_grad():  # larger than the 0.02 init, LayerNorms included, so every term matters
        for p in model.parameters():
            p.normal_(0.0, 0.2)
    return model


def _hf_processor(proc: ImageProcessorConfig, cfg: VisionConfig) -> Qwen2VLImageProcessorPil:
    return Qwen2VLImageProcessorPil(
        patch_size=cfg.patch_size,
        merge_size=cfg.spatial_merge_size,
        temporal_patch_size=cfg.temporal_patch_size,
        min_pixels=proc.min_pixels,
        max_pixels=proc.max_pixels,
        image_mean=list(proc.image_mean),
        image_std=list(proc.image_std),
    )


def _smooth_frames(n: int, h: int, w: int, seed: int = 0) -> np.ndarray:
    """Camera-like uint8 [n, h, w, 3] frames: low-frequency content, no pixel-level noise."""
    g = torch.Generator().manual_seed(seed)
    low = torch.rand(n, 3, max(h // 12, 2), max(w // 12, 2), generator=g) * 255
    x = F.interpolate(low, size=(h, w), mode="bilinear", align_corners=False)
    return x.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()


# ---------------------------------------------------------------- vision tower


def test_state_dict_keys_match_transformers():
    ours = VisionModel(TINY).state_dict()
    ref = _hf_vision(TINY).state_dict()
    assert {k: tuple(v.shape) for k, v in ours.items()} == {k: tuple(v.shape) for k, v in ref.items()}


@pytest.mark.parametrize(
    "grids",
    [
        [(1, 4, 4), (1, 6, 8), (1, 2, 2)],  # ragged sizes: per-frame attention loop
        [(1, 4, 6), (1, 4, 6), (1, 4, 6)],  # equal sizes: one batched attention call
        [(2, 4, 4), (1, 8, 12)],  # a 2-frame video grid: frames attend separately
    ],
)
def test_vision_tower_matches_transformers(grids):
    ref = _hf_vision(TINY)
    ours = VisionModel(TINY).eval()
    ours.load_state_dict(ref.state_dict(), strict=True)
    grid_thw = torch.tensor(grids)
    n = int(grid_thw.prod(-1).sum())
    pixel_values = torch.randn(n, 3 * 2 * 16 * 16)
    with torch.no_grad():
        out = ref(pixel_values, grid_thw=grid_thw)
        embeds, deepstack = ours(pixel_values, grid_thw)

    assert embeds.shape == (n // 4, TINY.out_hidden_size)
    torch.testing.assert_close(embeds, out.pooler_output, rtol=0, atol=1e-4)
    assert len(deepstack) == len(out.deepstack_features) == len(TINY.deepstack_visual_indexes)
    for ours_ds, ref_ds in zip(deepstack, out.deepstack_features, strict=True):
        assert ours_ds.shape == embeds.shape
        torch.testing.assert_close(ours_ds, ref_ds, rtol=0, atol=1e-4)


def test_images_do_not_attend_to_each_other():
    model = VisionModel(TINY).eval()
    grids = [(1, 4, 4), (1, 6, 8)]
    pvs = [torch.randn(t * h * w, 1536) for t, h, w in grids]
    with torch.no_grad():
        joint, joint_ds = model(torch.cat(pvs), torch.tensor(grids))
        alone = [model(pv, torch.tensor([g])) for pv, g in zip(pvs, grids, strict=True)]
    torch.testing.assert_close(joint, torch.cat([a[0] for a in alone]), rtol=0, atol=1e-5)
    for k in range(len(joint_ds)):
        torch.testing.assert_close(joint_ds[k], torch.cat([a[1][k] for a in alone]), rtol=0, atol=1e-5)


def test_vision_tower_rejects_mismatched_grid():
    with pytest.raises(ValueError, match="grid_thw"):
        VisionModel(TINY)(torch.randn(10, 1536), torch.tensor([[1, 4, 4]]))


# ---------------------------------------------------------------- smart resize


def test_smart_resize_alpamayo_golden():
    assert smart_resize(1080, 1920, 32, 163840, 196608) == (320, 576)
    assert smart_resize(720, 1280, 32, 163840, 196608) == (320, 576)
    assert smart_resize(320, 576, 32, 163840, 196608) == (320, 576)  # already conforming: unchanged
    assert image_grid_thw(1080, 1920, ALPAMAYO_PROC, VisionConfig()) == (1, 20, 36)  # 720 patches
    assert num_image_tokens(1080, 1920, ALPAMAYO_PROC, VisionConfig()) == 180


def test_smart_resize_small_goldens():
    tiny_proc = ImageProcessorConfig(min_pixels=64 * 64, max_pixels=64 * 64)
    assert smart_resize(64, 64, 32, 4096, 4096) == (64, 64)
    assert num_image_tokens(64, 64, tiny_proc, TINY) == 4
    assert smart_resize(10, 10, 32, 4096, 65536) == (64, 64)  # too small: scaled up to min_pixels
    assert smart_resize(1000, 1000, 32, 4096, 65536) == (256, 256)  # too large: down to max_pixels
    assert smart_resize(48, 80, 32, 1024, 65536) == (64, 64)  # Python rounds half to even: 1.5 -> 2, 2.5 -> 2
    with pytest.raises(ValueError, match="aspect ratio"):
        smart_resize(10, 2010, 32, 4096, 65536)


def test_smart_resize_matches_transformers_sweep():
    rng = np.random.default_rng(0)
    for _ in range(500):
        h, w = (int(v) for v in rng.integers(16, 4000, 2))
        if max(h, w) / min(h, w) > 200:
            continue
        lo = int(rng.integers(32 * 32, 512 * 512))
        hi = lo + int(rng.integers(0, 2048 * 2048))
        factor = int(rng.choice([28, 32]))
        assert smart_resize(h, w, factor, lo, hi) == hf_smart_resize(h, w, factor, lo, hi), (h, w, lo, hi)


# ---------------------------------------------------------------- preprocessing


@pytest.mark.parametrize(
    "size,proc",
    [
        ((64, 64), ImageProcessorConfig(min_pixels=64 * 64, max_pixels=64 * 64)),
        ((64, 96), ImageProcessorConfig(min_pixels=32 * 32, max_pixels=128 * 128)),
        ((320, 576), ALPAMAYO_PROC),  # the real post-resize frame size
    ],
)
def test_preprocess_matches_processor_at_target_size(size, proc):
    h, w = size
    assert smart_resize(h, w, 32, proc.min_pixels, proc.max_pixels) == size  # no resampling involved
    frames = np.random.default_rng(0).integers(0, 256, (3, h, w, 3), dtype=np.uint8)
    ref = _hf_processor(proc, TINY)(images=list(frames), return_tensors="pt")
    pixel_values, grid = preprocess_images(frames, proc, TINY)
    assert grid.tolist() == ref["image_grid_thw"].tolist() == [[1, h // 16, w // 16]] * 3
    torch.testing.assert_close(pixel_values, ref["pixel_values"].float(), rtol=0, atol=1e-6)
    # torch uint8 input, and float [N, 3, H, W] in [0, 1], give the same rows
    torch.testing.assert_close(preprocess_images(torch.from_numpy(frames), proc, TINY)[0], pixel_values)
    as_float = torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255
    torch.testing.assert_close(preprocess_images(as_float, proc, TINY)[0], pixel_values, rtol=0, atol=1e-6)


def test_preprocess_mixed_sizes_keeps_order():
    proc = ImageProcessorConfig(min_pixels=32 * 32, max_pixels=128 * 128)
    a = np.random.default_rng(1).integers(0, 256, (2, 64, 64, 3), dtype=np.uint8)
    b = np.random.default_rng(2).integers(0, 256, (1, 64, 128, 3), dtype=np.uint8)
    ref = _hf_processor(proc, TINY)(images=[a[0], b[0], a[1]], return_tensors="pt")
    pixel_values, grid = preprocess_images([a[:1], b, a[1:]], proc, TINY)
    assert grid.tolist() == ref["image_grid_thw"].tolist() == [[1, 4, 4], [1, 4, 8], [1, 4, 4]]
    torch.testing.assert_close(pixel_values, ref["pixel_values"].float(), rtol=0, atol=1e-6)


@pytest.mark.parametrize(
    "size,proc",
    [
        ((1080, 1920), ALPAMAYO_PROC),  # the real camera frame: 1080x1920 -> 320x576
        ((100, 150), ImageProcessorConfig(min_pixels=4096, max_pixels=20000)),  # down in h, up in w
        ((50, 70), ImageProcessorConfig(min_pixels=10000, max_pixels=40000)),  # upscale
    ],
)
def test_preprocess_resize_close_to_processor(size, proc):
    """Our resize (torch's uint8 bicubic antialiased kernel) vs the processor's PIL backend: within two
    uint8 levels on camera-like frames (on white noise PIL's upscale can differ by far more). NVIDIA's
    processor is the torchvision one, matched exactly below."""
    frames = _smooth_frames(2, *size)
    ref = _hf_processor(proc, TINY)(images=list(frames), return_tensors="pt")
    pixel_values, grid = preprocess_images(frames, proc, TINY)
    assert grid.tolist() == ref["image_grid_thw"].tolist()
    diff = (pixel_values - ref["pixel_values"].float()).abs()
    assert diff.max().item() <= 2 * LEVEL * 1.001
    assert diff.mean().item() < 0.3 * LEVEL


# transformers' Qwen2VLImageProcessor, the torchvision backend NVIDIA's Alpamayo runs (Qwen3-VL-2B-Instruct's
# folder names Qwen2VLImageProcessorFast), on seeded noise frames (np.random.default_rng(seed).integers(0,
# 256, (n, H, W, 3), uint8)), mean = std = 0.5, patch 16, merge 2: the sha256 of its pixel_values turned back
# into uint8 levels (round((v * 0.5 + 0.5) * 255), row-major bytes) and its grid. Recorded with
# transformers 5.27.1, torchvision 0.29.1 and torch 2.14.1 on the CPU, where PyPI's torchvision imports
# (it does not beside the CPU torch the tests install, so the peer cannot run here).
NVIDIA_PROCESSOR = {
    # name: ((n, H, W), (min_pixels, max_pixels), seed, grid, sha256)
    "camera_alpamayo": (
        (2, 1080, 1920),
        (163840, 196608),
        0,
        (1, 20, 36),
        "00b39826b57b827ae2b9e344d81d7bfe5434f5087f4bbe2ee49fa2a9ddb23824",
    ),
    "camera_tiny_budget": (
        (2, 1080, 1920),
        (4096, 4096),
        1,
        (1, 2, 4),
        "d3de30d1f5813d5c2fc441f83d4c1aa070b66df77ecf564a82cab4d5ec031214",
    ),
    "down_h_up_w": (
        (2, 100, 150),
        (4096, 20000),
        2,
        (1, 6, 10),
        "55c945b709a58c1805f4a701f91303ca16cb0c8d5f39a75eafd8378a42f9b618",
    ),
    "upscale": (
        (2, 50, 70),
        (10000, 40000),
        3,
        (1, 6, 8),
        "e731e7c17e47455195bd5c526c9ffd065a1b4bab055081a62352c5fcc1d84af9",
    ),
    "small_noise": (
        (3, 80, 112),
        (4096, 8192),
        4,
        (1, 4, 8),
        "291b19c7045cbaddae583ec15e027ae86ad5a15e5767842f26e7c39c4f0f567e",
    ),
}


@pytest.mark.parametrize("name", sorted(NVIDIA_PROCESSOR))
def test_preprocess_equals_nvidias_processor_on_noise_and_camera_sized_frames(name):
    """contract: our pixel values are the torchvision-backend processor's to float rounding (6e-8 when
    recorded), on white noise, where a float resize rounded once is up to 21 levels off, and on
    1080x1920 camera frames resized to the Alpamayo budget (320x576) and to a tiny one: the same uint8
    levels, hash for hash. Where torchvision imports, the live processor is compared as well."""
    (n, h, w), (lo, hi), seed, grid_want, sha = NVIDIA_PROCESSOR[name]
    frames = np.random.default_rng(seed).integers(0, 256, (n, h, w, 3), dtype=np.uint8)
    proc = ImageProcessorConfig(min_pixels=lo, max_pixels=hi, image_mean=(0.5,) * 3, image_std=(0.5,) * 3)
    pixel_values, grid = preprocess_images(frames, proc, TINY)
    assert grid.tolist() == [list(grid_want)] * n
    levels = (pixel_values.double() * 0.5 + 0.5) * 255
    assert (levels - levels.round()).abs().max().item() < 1e-4  # uint8 levels, rescaled and normalised
    assert hashlib.sha256(levels.round().to(torch.uint8).numpy().tobytes()).hexdigest() == sha
    if importlib.util.find_spec("torchvision") is None:  # the torchvision backend needs it
        return
    from transformers import Qwen2VLImageProcessor
    from transformers.image_processing_backends import TorchvisionBackend

    sizes = {"min_pixels": lo, "max_pixels": hi, "image_mean": [0.5] * 3, "image_std": [0.5] * 3}
    processor = Qwen2VLImageProcessor(patch_size=16, merge_size=2, temporal_patch_size=2, **sizes)
    assert isinstance(processor, TorchvisionBackend)
    ref = processor(images=list(frames), return_tensors="pt")["pixel_values"]
    torch.testing.assert_close(pixel_values, ref.float(), rtol=0, atol=1e-6)


def test_preprocess_feeds_vision_tower():
    proc = ImageProcessorConfig(min_pixels=64 * 64, max_pixels=64 * 64)
    frames = _smooth_frames(4, 64, 64)
    pixel_values, grid = preprocess_images(frames, proc, TINY)
    embeds, deepstack = VisionModel(TINY)(pixel_values, grid)
    n_tokens = 4 * num_image_tokens(64, 64, proc, TINY)
    assert embeds.shape == (n_tokens, TINY.out_hidden_size)
    assert all(d.shape == embeds.shape for d in deepstack)
    assert math.prod(grid[0].tolist()) == 16
