"""The Qwen3-VL backbone: vision tower + text decoder + LM head, under transformers' module names.

``VLM().state_dict()`` keys equal ``Qwen3VLForConditionalGeneration``'s: ``model.visual.*``,
``model.language_model.*``, ``lm_head.weight``. Streaming and the action expert drive the pieces
directly: ``encode_images`` (the vision stage), ``embed`` (token embeddings with image features
scattered in), ``position_ids`` (3-axis positions) and ``model.language_model`` (the decoder, entered
by mode: ``TextModel``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from flashdrive_train.model.config import VLMConfig
from flashdrive_train.model.init import init_weights
from flashdrive_train.model.kv_cache import KVCache
from flashdrive_train.model.rope import get_rope_index
from flashdrive_train.model.text import TextModel, causal_mask
from flashdrive_train.model.vision import VisionModel


class VLMModel(nn.Module):
    """transformers' ``Qwen3VLModel`` tree: ``visual`` and ``language_model``."""

    def __init__(self, cfg: VLMConfig) -> None:
        super().__init__()
        self.visual = VisionModel(cfg.vision)
        self.language_model = TextModel(cfg.text)


@dataclass
class VLMOutput:
    logits: Tensor  # [B, T or logits_to_keep, vocab]
    last_hidden_state: Tensor  # [B, T, hidden], after the final norm
    hidden_states: tuple[Tensor, ...] | None = None  # see TextOutput.hidden_states


class VLM(nn.Module):
    def __init__(self, cfg: VLMConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.model = VLMModel(cfg)
        self.lm_head = nn.Linear(cfg.text.hidden_size, cfg.text.vocab_size, bias=False)
        init_weights(self)
        self.tie_weights()

    def tie_weights(self) -> None:
        """Share lm_head with the embeddings when the config ties them (call again after ``to_empty``,
        which unties shared parameters)."""
        if self.cfg.tie_word_embeddings:
            self.lm_head.weight = self.model.language_model.embed_tokens.weight

    def encode_images(self, pixel_values: Tensor, image_grid_thw: Tensor) -> tuple[Tensor, list[Tensor]]:
        """Vision tower: (merged image embeddings [N_tokens, hidden], DeepStack features)."""
        return self.model.visual(pixel_values, image_grid_thw)

    def embed(
        self, input_ids: Tensor, images: tuple[Tensor, list[Tensor]] | None = None
    ) -> tuple[Tensor, tuple[Tensor, list[Tensor]] | None]:
        """Token embeddings [B, T, hidden] with ``images`` (from ``encode_images``, in prompt order)
        written into the image-token positions, and the DeepStack argument for the decoder."""
        embeds = self.model.language_model.embed_tokens(input_ids)
        if images is None:
            return embeds, None
        feats, deepstack = images
        is_image = input_ids == self.cfg.image_token_id
        n = int(is_image.sum())
        if n != feats.shape[0]:
            raise ValueError(
                f"input_ids hold {n} image tokens but the images give {feats.shape[0]} embeddings"
            )
        embeds = embeds.masked_scatter(is_image[..., None], feats.to(embeds.dtype))
        return embeds, (is_image, deepstack)

    def position_ids(
        self, input_ids: Tensor, image_grid_thw: Tensor | None = None, attention_mask: Tensor | None = None
    ) -> tuple[Tensor, Tensor]:
        """(position_ids [3, B, T], rope_deltas [B, 1]) for a prompt; see ``rope.get_rope_index``."""
        return get_rope_index(
            input_ids,
            image_grid_thw,
            attention_mask,
            image_token_id=self.cfg.image_token_id,
            vision_start_token_id=self.cfg.vision_start_token_id,
            spatial_merge_size=self.cfg.vision.spatial_merge_size,
        )

    def forward(
        self,
        input_ids: Tensor,
        pixel_values: Tensor | None = None,
        image_grid_thw: Tensor | None = None,
        attention_mask: Tensor | None = None,
        position_ids: Tensor | None = None,
        cache: KVCache | None = None,
        output_hidden_states: bool = False,
        logits_to_keep: int | None = None,
        images: tuple[Tensor, list[Tensor]] | None = None,
    ) -> VLMOutput:
        """A prefill (no cache or an empty one) or a decode / verify step after a non-empty ``cache``;
        either appends to ``cache`` (if given).

        attention_mask: 2D padding mask [B, cached + T] (1 = real token), as in transformers.
        position_ids: None = from ``position_ids()`` on an empty cache, else text positions
          continuing after the cache's largest position per row.
        logits_to_keep: compute logits for the last n tokens only (None = all).
        images: ``encode_images``' output, when the caller already ran the vision tower.
        """
        if images is None and pixel_values is not None:
            images = self.encode_images(pixel_values, image_grid_thw)
        embeds, deepstack = self.embed(input_ids, images)
        B, T = input_ids.shape
        cached = 0 if cache is None else cache.length
        if position_ids is None and cached == 0:
            position_ids, _ = self.position_ids(input_ids, image_grid_thw, attention_mask)
        mask = None
        if attention_mask is not None:
            if attention_mask.shape != (B, cached + T):
                raise ValueError(
                    f"attention_mask must be [B, cached + T] = [{B}, {cached + T}], "
                    f"got {tuple(attention_mask.shape)}"
                )
            mask = causal_mask(cached + torch.arange(T, device=input_ids.device), cached + T, attention_mask)
        lm = self.model.language_model
        run = lm.prefill if cached == 0 else lm.extend
        out = run(
            embeds,
            cache=cache,
            position_ids=position_ids,
            attention_mask=mask,
            deepstack=deepstack,
            output_hidden_states=output_hidden_states,
        )
        h = out.last_hidden_state if logits_to_keep is None else out.last_hidden_state[:, -logits_to_keep:]
        return VLMOutput(self.lm_head(h), out.last_hidden_state, out.hidden_states)
