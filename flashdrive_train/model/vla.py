"""The Alpamayo-layout VLA: Qwen3-VL backbone, action expert, action projections and action space.

Module names equal Alpamayo's (``vlm.model.visual``, ``vlm.model.language_model``, ``vlm.lm_head``,
``expert.layers``, ``expert.norm``, ``action_in_proj``, ``action_out_proj``, ``action_space``), so the
same state dict loads into this module and into Alpamayo's code.

The expert is a text model of the same kind with no embeddings. In layer i it attends over the
VLM's layer-i KV cache (the prompt through ``<|traj_future_start|>``) plus its own action tokens,
bidirectionally among those tokens; the tokens' positions continue straight after
``<|traj_future_start|>`` on all three mRoPE axes (Alpamayo's convention).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from .action_proj import PerWaypointActionInProj
from .action_space import UnicycleAccelCurvatureActionSpace
from .config import VLAConfig
from .flow_matching import FlowMatching
from .history_tokenizer import DeltaTrajectoryTokenizer
from .init import init_weights
from .kv_cache import KVCache
from .text import TextModel
from .tokens import TokenIds
from .vlm import VLM

# the action head: the expert and its in/out projections, what reads the VLM's KV cache; the parts the
# expert-only stages train and export (sft's stage 2, streaming_ft), by their Alpamayo names
EXPERT_PARTS = ("expert", "action_in_proj", "action_out_proj")


def action_positions(prefix_positions: torch.Tensor, traj_future_start: torch.Tensor, n: int) -> torch.Tensor:
    """Positions of n action tokens: ``<|traj_future_start|>``'s (text) position + 1 + arange(n).

    prefix_positions: [3, B, S]; traj_future_start: [B] index of that token in the prefix.
    Returns [3, B, n] with the same value on every axis.
    """
    b = torch.arange(prefix_positions.shape[1], device=prefix_positions.device)
    start = prefix_positions[0, b, traj_future_start] + 1  # text tokens share one id on all axes
    pos = start[:, None] + torch.arange(n, device=start.device)[None]
    return pos.unsqueeze(0).expand(3, -1, -1)


def visible_or_none(prefix_visible: torch.Tensor) -> torch.Tensor | None:
    """None where every row may read every cache slot: the expert then attends with no mask at all
    (checked once per sample or loss, not per Euler step: the check reads the device)."""
    return None if bool(prefix_visible.all()) else prefix_visible


def expert_attention_mask(prefix_visible: torch.Tensor, n: int) -> torch.Tensor:
    """[B, 1, n, S + n] bool mask: every action token sees the visible prefix and all n action tokens.

    prefix_visible: [B, S] bool, True for cache entries the expert may read (the prompt through
    ``<|traj_future_start|>``; False for padding and anything generated after it).
    """
    bsz = prefix_visible.shape[0]
    own = torch.ones(bsz, n, dtype=torch.bool, device=prefix_visible.device)
    row = torch.cat([prefix_visible.bool(), own], dim=1)  # [B, S + n]
    return row[:, None, None, :].expand(bsz, 1, n, row.shape[1])


@dataclass
class UnguidedBranch:
    """Alpamayo 1.5's unguided branch: the VLM cache of the prompt without its route span (the guided
    CoC replayed on it, ``tokens.remove_nav_text``), the action positions in it and its readable
    slots, as ``sample_actions`` takes them for the guided one."""

    cache: KVCache
    positions: torch.Tensor  # [3, B, n]
    prefix_visible: torch.Tensor  # [B, S]


class AlpamayoVLA(nn.Module):
    def __init__(self, cfg: VLAConfig):
        super().__init__()
        ids = TokenIds.from_config(cfg.tokens)
        if ids.vocab_size != cfg.vlm.text.vocab_size:
            raise ValueError(
                f"vlm.text.vocab_size={cfg.vlm.text.vocab_size} but the token scheme gives "
                f"{ids.vocab_size} (base {cfg.tokens.base_vocab_size} + traj {cfg.tokens.traj_vocab_size} + "
                f"{len(ids.specials)} specials)"
            )
        self.cfg = cfg
        self.token_ids = ids
        expert_text = cfg.expert_text
        self.vlm = VLM(cfg.vlm)
        self.expert = TextModel(expert_text, with_embeddings=False)
        self.action_in_proj = PerWaypointActionInProj(
            cfg.action_in_proj, action_dim=2, out_dim=expert_text.hidden_size
        )
        self.action_out_proj = nn.Linear(expert_text.hidden_size, 2)
        for part in (self.expert, self.action_in_proj, self.action_out_proj):
            init_weights(part)
        self.action_space = UnicycleAccelCurvatureActionSpace(cfg.action_space)
        self.flow = FlowMatching(cfg.diffusion)
        self.history_tokenizer = DeltaTrajectoryTokenizer.from_config(cfg.tokens)

    @property
    def n_waypoints(self) -> int:
        return self.cfg.action_space.n_waypoints

    def reset_buffers(self) -> None:
        """Rebuild the buffers Alpamayo 1.5 checkpoints omit (Fourier frequencies, action statistics)."""
        self.action_in_proj.reset_buffers()
        self.action_space.reset_buffers()

    def history_token_ids(self, hist_xyz: torch.Tensor) -> torch.Tensor:
        """[B, 16, 3] history in the ego frame at t0 -> [B, 48] token ids in the history-bin block."""
        return self.history_tokenizer.encode(hist_xyz, offset=self.token_ids.hist_token_start)

    def velocity(
        self,
        x_t: torch.Tensor,
        t: torch.Tensor,
        cache: KVCache,
        positions: torch.Tensor,
        prefix_visible: torch.Tensor | None,
    ) -> torch.Tensor:
        """The expert's velocity for noisy actions x_t [B, n, 2] at flow time t, given the VLM cache.

        positions: [3, B, n] (see ``action_positions``); the cache is read, never written (its slots
        ``< length``). prefix_visible [B, S] the slots each row may read; None = all of them (no mask).
        """
        h = self.action_in_proj(x_t, t)
        mask = None if prefix_visible is None else expert_attention_mask(prefix_visible, x_t.shape[1])
        out = self.expert.read(h, cache=cache, position_ids=positions, attention_mask=mask)
        return self.action_out_proj(out.last_hidden_state)

    def flow_matching_loss(
        self,
        actions: torch.Tensor,
        cache: KVCache,
        positions: torch.Tensor,
        prefix_visible: torch.Tensor,
        noise: torch.Tensor | None = None,
        t: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Alpamayo's stage-2 loss on normalised actions [B, n, 2]; noise and t may be given for golden
        tests."""
        noise = torch.randn_like(actions) if noise is None else noise
        t = self.flow.sample_t(actions.shape[0], device=actions.device) if t is None else t
        x_t = self.flow.interpolate(actions, noise, t)
        pred = self.velocity(x_t, t, cache, positions, visible_or_none(prefix_visible))
        return self.flow.loss(pred, self.flow.target(actions, noise))

    @torch.no_grad()
    def sample_actions(
        self,
        cache: KVCache,
        positions: torch.Tensor,
        prefix_visible: torch.Tensor,
        num_steps: int | None = None,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        reuse: list[bool] | None = None,
        trace: list | None = None,
        unguided: UnguidedBranch | None = None,
        guidance_weight: float | None = None,
        temperature: float = 1.0,
    ) -> torch.Tensor:
        """Euler-integrate the expert's velocity field from noise to normalised actions [B, n, 2];
        ``reuse``/``trace`` as in ``FlowMatching.sample`` (adaptive steps, velocity analysis).
        ``unguided``: Alpamayo 1.5's classifier-free guidance, the expert's velocity over the
        unguided branch's cache blended in at every step with ``guidance_weight`` (default the
        config's ``inference_guidance_weight``); ``temperature`` scales the initial noise."""
        b = prefix_visible.shape[0]
        shape = (b, self.n_waypoints, 2)
        dtype = self.action_out_proj.weight.dtype
        visible = visible_or_none(prefix_visible)
        unguided_fn = None
        if unguided is not None:
            u_visible = visible_or_none(unguided.prefix_visible)
            unguided_fn = lambda x, t: self.velocity(x, t, unguided.cache, unguided.positions, u_visible)  # noqa: E731
        if guidance_weight is None:
            guidance_weight = self.cfg.diffusion.inference_guidance_weight
        return self.flow.sample(
            lambda x, t: self.velocity(x, t, cache, positions, visible),
            shape,
            num_steps=num_steps,
            noise=noise,
            generator=generator,
            device=prefix_visible.device,
            dtype=dtype,
            reuse=reuse,
            trace=trace,
            unguided_fn=unguided_fn,
            guidance_weight=guidance_weight,
            temperature=temperature,
        )
