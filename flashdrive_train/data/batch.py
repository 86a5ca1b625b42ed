"""Windows -> model inputs: the one place prompts, pixels, labels and action targets are built.

Training (every job), evaluation and the engine all build their batches here, so the prompt layout,
the history tokens and the action targets cannot drift apart between them.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np
import torch
from tokenizers import Tokenizer

from ..model.config import VLAConfig
from ..model.image_processing import num_image_tokens, preprocess_images, resized_size
from ..model.tokens import PromptBuilder, PromptLayout
from ..model.vla import AlpamayoVLA
from .windows import Window

IGNORE = -100


@dataclass
class VLABatch:
    input_ids: torch.Tensor  # [B, T] right-padded
    attention_mask: torch.Tensor  # [B, T] bool
    labels: torch.Tensor  # [B, T]: the token to predict at t (the caller shifts), IGNORE elsewhere
    pixel_values: torch.Tensor  # [N_patches, C*T*P*P], images view-major then batch-major
    image_grid_thw: torch.Tensor  # [B * n_images, 3]
    traj_future_start: torch.Tensor  # [B] index of <|traj_future_start|>
    hist_xyz: torch.Tensor  # [B, 16, 3] ego frame at t0
    hist_rot: torch.Tensor  # [B, 16, 3, 3]
    fut_xyz: torch.Tensor  # [B, 64, 3]
    fut_rot: torch.Tensor  # [B, 64, 3, 3]
    actions: torch.Tensor  # [B, 64, 2] normalised (acceleration, curvature) targets
    clip_ids: list[str]
    t0_us: list[int]
    cocs: list[str]

    def to(self, device: torch.device | str) -> VLABatch:
        out = {}
        for f in fields(self):
            v = getattr(self, f.name)
            out[f.name] = v.to(device) if isinstance(v, torch.Tensor) else v
        return VLABatch(**out)

    @property
    def prefix_visible(self) -> torch.Tensor:
        """[B, T] what the expert may read: the prompt through <|traj_future_start|>, no padding."""
        idx = torch.arange(self.input_ids.shape[1], device=self.input_ids.device)
        return self.attention_mask & (idx[None] <= self.traj_future_start[:, None])


def future_action_tokens(actions: torch.Tensor, model: AlpamayoVLA) -> torch.Tensor:
    """[B, 64, 2] normalised actions -> [B, 128] ``<i*>`` ids (Alpamayo's discrete future path:
    (acceleration, curvature) per waypoint, uniform bins over +/- tokens.future_action_bound)."""
    cfg = model.cfg.tokens
    n, bound = cfg.num_future_bins, cfg.future_action_bound
    u = ((actions.clamp(-bound, bound) + bound) / (2 * bound)).float()
    return torch.round(u * (n - 1)).long().flatten(1) + model.token_ids.traj_token_start


class BatchBuilder:
    """Turns windows into a VLABatch with the model's tokenizer, processor and action space."""

    def __init__(self, model: AlpamayoVLA, tokenizer: Tokenizer, *, future_tokens: bool = False):
        self.model = model
        self.cfg: VLAConfig = model.cfg
        self.prompts = PromptBuilder(tokenizer, self.cfg)
        self.pad_id = tokenizer.token_to_id("<|endoftext|>")
        self.future_tokens = future_tokens
        self.device: torch.device | None = None  # where batches go; None: the host (a DataLoader's)
        self.pin = False  # pixel values through page-locked memory on their way to ``device``

    def on(self, device: torch.device | str, pin: bool | None = None) -> BatchBuilder:
        """This builder with its batches moved to ``device``: for batches built inside a step (the
        drafter's captures and closed loop, the engine), where Lightning cannot move them. ``pin``
        (default: ``device`` is CUDA): the pixel values, ~70 MB a window at Alpamayo's size, are
        copied into page-locked memory and from there to the device without blocking the host."""
        other = copy.copy(self)
        other.device = torch.device(device)
        other.pin = other.device.type == "cuda" if pin is None else pin
        return other

    def coc_ids(self, text: str) -> list[int]:
        return self.prompts.encode_text(text)

    def generation_layout(self) -> PromptLayout:
        """The layout every generation prompt (ending at ``<|cot_start|>``) shares."""
        cfg = self.cfg
        per_image = num_image_tokens(
            cfg.window.image_height, cfg.window.image_width, cfg.image, cfg.vlm.vision
        )
        hist = [self.model.token_ids.hist_token_start] * (3 * cfg.window.num_history_steps)
        return self.prompts.build(per_image, hist)

    @torch.no_grad()
    def __call__(
        self,
        windows: Sequence[Window],
        coc_override: Sequence[list[int]] | None = None,
        *,
        with_coc: bool = True,
        newest_frames_only: bool = False,
    ) -> VLABatch:
        """Teacher-forced prompts through ``<|traj_future_start|>`` (the window's CoC, or
        ``coc_override``); with ``with_coc=False`` prompts end at ``<|cot_start|>`` for decoding.
        ``newest_frames_only``: pixels of each view's newest frame only (a streaming step's input);
        the prompt ids still describe the whole window."""
        cfg = self.cfg
        to_t = lambda name: torch.from_numpy(np.stack([getattr(w, name) for w in windows])).float()  # noqa: E731
        hist_xyz, hist_rot, fut_xyz, fut_rot = (
            to_t(n) for n in ("hist_xyz", "hist_rot", "fut_xyz", "fut_rot")
        )
        actions = self.model.action_space.traj_to_action(fut_xyz, fut_rot, hist_xyz, hist_rot)
        hist_ids = self.model.history_token_ids(hist_xyz)
        pick = (lambda f: f[:, -1:]) if newest_frames_only else (lambda f: f)  # noqa: E731
        frames = np.concatenate(
            [pick(w.frames).reshape(-1, *w.frames.shape[-3:]) for w in windows]
        )  # view-major
        # every frame to the processor's size for the model's raw frame size (NVIDIA's processor on the
        # raw frames), whether it comes raw or already resized by prepare: so the image-token count is
        # the config's (generation_layout), the same for prepare, prompt layout and streaming
        size = resized_size(cfg.window.image_height, cfg.window.image_width, cfg.image, cfg.vlm.vision)
        pixel_values, grid = preprocess_images(frames, cfg.image, cfg.vlm.vision, size=size)
        per_image = int(grid[0].prod()) // cfg.vlm.vision.spatial_merge_size**2
        fut_tok = future_action_tokens(actions, self.model) if self.future_tokens else None
        seqs, labels, tfs = [], [], []
        for b, w in enumerate(windows):
            coc = (
                None if not with_coc else coc_override[b] if coc_override is not None else self.coc_ids(w.coc)
            )
            nav = w.nav_text if cfg.route_in_prompt else None  # R1 prompts have no route span
            lay: PromptLayout = self.prompts.build(
                per_image, hist_ids[b].tolist(), coc_ids=coc, cameras=w.cameras, nav_text=nav
            )
            ids = list(lay.input_ids)
            lab = [IGNORE] * len(ids)
            for t in range(lay.cot_start + 1, len(ids)):  # CoC, <|cot_end|>, <|traj_future_start|>
                lab[t] = ids[t]
            if fut_tok is not None and with_coc:
                extra = fut_tok[b].tolist() + [self.model.token_ids["traj_future_end"]]
                ids += extra
                lab += extra
            seqs.append(ids)
            labels.append(lab)
            tfs.append(lay.traj_future_start)
        T = max(map(len, seqs))
        input_ids = torch.full((len(seqs), T), self.pad_id, dtype=torch.long)
        label_t = torch.full((len(seqs), T), IGNORE, dtype=torch.long)
        mask = torch.zeros(len(seqs), T, dtype=torch.bool)
        for b, (ids, lab) in enumerate(zip(seqs, labels, strict=True)):
            input_ids[b, : len(ids)] = torch.tensor(ids)
            label_t[b, : len(lab)] = torch.tensor(lab)
            mask[b, : len(ids)] = True
        batch = VLABatch(
            input_ids=input_ids,
            attention_mask=mask,
            labels=label_t,
            pixel_values=pixel_values,
            image_grid_thw=grid,
            traj_future_start=torch.tensor(tfs),
            hist_xyz=hist_xyz,
            hist_rot=hist_rot,
            fut_xyz=fut_xyz,
            fut_rot=fut_rot,
            actions=actions,
            clip_ids=[w.clip_id for w in windows],
            t0_us=[int(w.t0_us) for w in windows],
            cocs=[w.coc for w in windows],
        )
        if self.device is None:
            return batch
        if self.pin:
            # the caching host allocator hands back a pinned block only after its last copy is done
            batch.pixel_values = batch.pixel_values.pin_memory().to(self.device, non_blocking=True)
        return batch.to(self.device)
