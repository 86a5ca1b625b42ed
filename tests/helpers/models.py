"""Small models and inputs the tests build: tiny VLAs with large weights (so context and wiring effects
stand far above rounding), synthetic windows of one clip, and a prompt builder for them."""

import dataclasses

import numpy as np
import torch

from flashdrive_train.data.batch import BatchBuilder
from flashdrive_train.data.windows import Window
from flashdrive_train.model.image_processing import preprocess_images
from flashdrive_train.model.init import init_weights
from flashdrive_train.model.presets import load_preset
from flashdrive_train.model.tokenizer import add_alpamayo_tokens, prompt_words, word_tokenizer
from flashdrive_train.model.tokens import PromptBuilder
from flashdrive_train.model.vla import AlpamayoVLA

VIEWS, FRAMES = 4, 4


def make_model(
    layers: int = 2, seed: int = 0, model_type: str = "alpamayo_r1", **labels: bool
) -> AlpamayoVLA:
    """``model_type="alpamayo1_5"``: prompts carry 1.5's camera names and ``frame k `` labels;
    ``labels`` (``include_camera_ids``, ``include_frame_nums``) set them one by one."""
    cfg = dataclasses.replace(load_preset("tiny"), model_type=model_type, **labels)
    text = dataclasses.replace(cfg.vlm.text, num_hidden_layers=layers)
    vision = dataclasses.replace(cfg.vlm.vision, deepstack_visual_indexes=[0] if layers > 1 else [])
    cfg = dataclasses.replace(cfg, vlm=dataclasses.replace(cfg.vlm, text=text, vision=vision))
    torch.manual_seed(seed)
    model = AlpamayoVLA(cfg).eval()
    init_weights(model, std=0.2)  # large weights: context effects stand far above rounding
    return model


def clip_windows(model: AlpamayoVLA, n: int, seed: int = 0) -> list[Window]:
    """n consecutive windows of one clip: window k shows frames k..k+3 of each view."""
    cfg = model.cfg.window
    rng = np.random.default_rng(seed)
    video = rng.integers(
        0, 256, (VIEWS, n + FRAMES - 1, cfg.image_height, cfg.image_width, 3), dtype=np.uint8
    )
    out = []
    for k in range(n):
        hist = np.cumsum(rng.uniform(0.5, 1.5, (16, 3)), 0).astype(np.float32) - 16.0
        hist[:, 2] = 0.0
        rot = np.broadcast_to(np.eye(3, dtype=np.float32), (16, 3, 3)).copy()
        fut = np.cumsum(np.ones((64, 3), np.float32), 0)
        out.append(
            Window(
                clip_id="c",
                t0_us=100_000 * k,
                cameras=tuple(cfg.cameras),
                frames=video[:, k : k + FRAMES],
                frame_timestamps=np.zeros((VIEWS, FRAMES), np.int64),
                hist_timestamps=np.zeros(16, np.int64),
                hist_xyz=hist,
                hist_rot=rot,
                fut_timestamps=np.zeros(64, np.int64),
                fut_xyz=fut,
                fut_rot=np.broadcast_to(np.eye(3, dtype=np.float32), (64, 3, 3)).copy(),
                coc="",
            )
        )
    return out


def builder_for(model: AlpamayoVLA) -> BatchBuilder:
    tok = add_alpamayo_tokens(word_tokenizer(prompt_words(), model.cfg.tokens.base_vocab_size), model.cfg)
    return BatchBuilder(model, tok)


def tiny_vla(seed: int = 0) -> AlpamayoVLA:
    """A tiny VLA with weights 10x the training init, so wiring effects stand far above rounding."""
    torch.manual_seed(seed)
    model = AlpamayoVLA(load_preset("tiny")).eval()
    init_weights(model, std=0.2)
    return model


def tiny_inputs(model: AlpamayoVLA, batch: int = 2, seed: int = 0):
    """A full teacher-forced prompt for each sample: 16 random frames, a history, a short CoC."""
    cfg = model.cfg
    g = torch.Generator().manual_seed(seed)
    tok = add_alpamayo_tokens(
        word_tokenizer(prompt_words() + ["stop", "go", "left"], cfg.tokens.base_vocab_size), cfg
    )
    builder = PromptBuilder(tok, cfg)
    n_img = len(cfg.window.cameras) * cfg.window.num_frames
    frames = torch.randint(
        0, 256, (batch * n_img, cfg.window.image_height, cfg.window.image_width, 3), generator=g
    )
    pixel_values, grid = preprocess_images(frames.to(torch.uint8), cfg.image, cfg.vlm.vision)
    per_image = int(grid[0].prod()) // cfg.vlm.vision.spatial_merge_size**2
    hist = torch.cumsum(torch.rand(batch, 16, 3, generator=g), 1) - 8.0
    ids, layouts = [], []
    for b in range(batch):
        hist_ids = model.history_token_ids(hist[b : b + 1])[0].tolist()
        lay = builder.build(per_image, hist_ids, coc_ids=builder.encode_text("stop go left"))
        ids.append(lay.input_ids)
        layouts.append(lay)
    return torch.tensor(ids), pixel_values, grid, layouts
