"""Alpamayo 1.5's unguided branch for classifier-free guidance over the navigation text, as its
``sample_trajectories_from_data_with_vlm_rollout_cfg_nav`` builds it: the prompt with its
``<|route_start|>`` … ``<|route_end|>`` span removed (``tokens.remove_nav_text``), prefilled on its
own cache, then the guided CoC (with ``<|cot_end|>`` and ``<|traj_future_start|>``) replayed on it,
so the expert's unguided velocity reads the same reasoning without the route. The CoC is decoded
once, on the guided prompt; the blend of the two velocities is ``FlowMatching.sample``'s.
"""

from __future__ import annotations

import dataclasses

import torch

from ..data.batch import VLABatch
from ..model.kv_cache import KVCache
from ..model.tokens import remove_nav_text
from ..model.vla import AlpamayoVLA, UnguidedBranch, action_positions
from .decode import Decoded


def check_guidance(model: AlpamayoVLA) -> None:
    """Guidance samples a model trained for it: its config says so (``config.json``
    ``diffusion_cfg.use_classifier_free_guidance``), else the unguided velocity is untrained."""
    if not model.cfg.diffusion.use_classifier_free_guidance:
        raise ValueError(
            "engine: guidance=true needs a model trained for classifier-free guidance over navigation "
            "(config.json diffusion_cfg.use_classifier_free_guidance=true); this one has false"
        )


def unguided_batch(batch: VLABatch, model: AlpamayoVLA) -> VLABatch:
    """The batch of one window without its route span: the token rows cut as ``remove_nav_text``
    cuts them, the image grid (and the images' order) unchanged, no pixels. A prompt without a span
    (a window with ``nav_text=None``) is refused: guidance has nothing to remove."""
    if batch.input_ids.shape[0] != 1:
        raise ValueError(f"guidance: the engine's batch is one window, got {batch.input_ids.shape[0]}")
    ids = model.token_ids
    row = batch.input_ids[0].tolist()
    try:
        kept = remove_nav_text(row, ids)
    except ValueError as e:
        clip = batch.clip_ids[0] if batch.clip_ids else "?"
        raise ValueError(
            f"guidance: the window of clip {clip!r} at t0={batch.t0_us[0] if batch.t0_us else '?'} has no "
            f"navigation text to guide with ({e}); give the data a nav_text"
        ) from None
    start, cut = row.index(ids["route_start"]), len(row) - len(kept)
    keep = torch.ones(len(row), dtype=torch.bool)
    keep[start : start + cut] = False

    def rows(t: torch.Tensor) -> torch.Tensor:
        return t[:, keep.to(t.device)]

    tfs = batch.traj_future_start
    return dataclasses.replace(
        batch,
        pixel_values=batch.pixel_values[:0],  # none: the guided batch's encoded images are read again
        input_ids=rows(batch.input_ids),
        attention_mask=rows(batch.attention_mask),
        labels=rows(batch.labels),
        traj_future_start=torch.where(tfs > start, tfs - cut, tfs),
    )


@torch.no_grad()
def replay_coc(model: AlpamayoVLA, cache: KVCache, dec: Decoded) -> UnguidedBranch:
    """The unguided branch over ``cache`` (the prefilled unguided prompt of one window): the guided
    CoC, ``<|cot_end|>`` and ``<|traj_future_start|>`` run through the VLM in one causal forward,
    appended to the cache; the expert then reads every slot through ``<|traj_future_start|>``."""
    ids = model.token_ids
    device = cache.positions.device
    tokens = torch.tensor([[*dec.coc[0], ids["cot_end"], ids["traj_future_start"]]], device=device)
    model.vlm(tokens, cache=cache, logits_to_keep=1)  # no mask: the chunk after the cache is causal
    tfs = torch.full((1,), cache.length - 1, dtype=torch.long, device=device)
    visible = torch.ones(1, cache.length, dtype=torch.bool, device=device)
    return UnguidedBranch(cache, action_positions(cache.positions, tfs, model.n_waypoints), visible)
