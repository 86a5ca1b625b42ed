"""Interleaved multimodal RoPE (Qwen3-VL) and the 3-axis position index of a token sequence.

Every token carries three position ids (temporal, height, width). Text tokens have the same value on
all three axes; image tokens get their grid coordinates offset by the text position they start at.
Each rotary frequency reads one axis: frequency ``j`` uses H when ``j % 3 == 1`` and ``j < 3 *
mrope_section[1]``, W when ``j % 3 == 2`` and ``j < 3 * mrope_section[2]``, T otherwise.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from flashdrive_train.model.config import TextConfig


class MRoPE(nn.Module):
    """cos/sin tables for 3-axis positions, in the layout ``apply_rope`` expects.

    Holds no buffers: the frequencies are recomputed (a few dozen floats) on the positions' device
    in float32 on every call, so casting the model to bf16 or building it on the meta device can
    neither degrade nor lose them.
    """

    def __init__(self, cfg: TextConfig) -> None:
        super().__init__()
        self.head_dim = cfg.head_dim
        self.theta = cfg.rope_theta
        self.mrope_section = tuple(cfg.mrope_section)

    def forward(self, position_ids: Tensor) -> tuple[Tensor, Tensor]:
        """position_ids [3, B, T] -> (cos, sin), each float32 [B, T, head_dim]."""
        if position_ids.ndim != 3 or position_ids.shape[0] != 3:
            raise ValueError(f"position_ids must be [3, B, T], got {tuple(position_ids.shape)}")
        dev = position_ids.device
        half = self.head_dim // 2
        j = torch.arange(half, device=dev)
        exponent = torch.arange(0, self.head_dim, 2, device=dev, dtype=torch.float32) / self.head_dim
        inv_freq = 1.0 / (self.theta**exponent)
        freqs = position_ids.float()[..., None] * inv_freq  # [3, B, T, half]
        _, sec_h, sec_w = self.mrope_section
        use_h = (j % 3 == 1) & (j < 3 * sec_h)
        use_w = (j % 3 == 2) & (j < 3 * sec_w)
        freqs = torch.where(use_h, freqs[1], torch.where(use_w, freqs[2], freqs[0]))
        emb = torch.cat((freqs, freqs), dim=-1)
        return emb.cos(), emb.sin()


def rotate_half(x: Tensor) -> Tensor:
    x1, x2 = x.chunk(2, dim=-1)
    return torch.cat((-x2, x1), dim=-1)


def apply_rope(x: Tensor, cos: Tensor, sin: Tensor) -> Tensor:
    """Rotate x [B, H, T, D] by cos/sin [B, T, D]; the tables are cast to x's dtype first, as
    transformers does, so bf16 runs round the same way."""
    cos = cos.to(x.dtype).unsqueeze(1)
    sin = sin.to(x.dtype).unsqueeze(1)
    return x * cos + rotate_half(x) * sin


def get_rope_index(
    input_ids: Tensor,
    image_grid_thw: Tensor | None = None,
    attention_mask: Tensor | None = None,
    *,
    image_token_id: int,
    vision_start_token_id: int,
    spatial_merge_size: int,
) -> tuple[Tensor, Tensor]:
    """3-axis positions of a (left- or right-) padded batch, as Qwen3-VL assigns them.

    An image is ``<vision_start>`` followed by exactly ``t * h * w / merge**2`` image tokens; images
    take rows of ``image_grid_thw`` in order across the whole batch. Image token (ti, hi, wi) sits at
    ``start + (ti, hi, wi)`` where ``start`` is the next text position; text after the image resumes
    at the image's max position + 1. Padding (``attention_mask == 0``) is skipped and gets position 0.

    Returns position_ids [3, B, T] and rope_deltas [B, 1] = max position + 1 - number of real
    tokens, so a decoded token's position is ``(its index among real tokens) + rope_delta``.
    """
    B, T = input_ids.shape
    all_ids = input_ids.cpu()  # a host loop over tokens; one copy back at the end
    keep_all = torch.ones(B, T, dtype=torch.bool) if attention_mask is None else attention_mask.cpu().bool()
    position_ids = torch.zeros(3, B, T, dtype=torch.long)
    deltas = torch.zeros(B, 1, dtype=torch.long)
    grids = image_grid_thw.tolist() if image_grid_thw is not None else []
    next_grid = 0
    for b in range(B):
        ids = all_ids[b][keep_all[b]].tolist()
        chunks: list[Tensor] = []
        pos = 0  # next free position
        done = 0  # tokens of ids already placed
        n_image_tokens = 0
        for s in (i for i, tok in enumerate(ids) if tok == vision_start_token_id):
            nxt = ids[s + 1] if s + 1 < len(ids) else None
            if nxt != image_token_id:
                raise NotImplementedError(
                    f"row {b}: vision_start at {s} is followed by token {nxt}, not the image token "
                    f"{image_token_id}; only images are supported (no videos)"
                )
            if next_grid == len(grids):
                raise ValueError(
                    f"row {b}: more images in input_ids than rows in image_grid_thw ({len(grids)})"
                )
            t, h, w = grids[next_grid]
            next_grid += 1
            h, w = h // spatial_merge_size, w // spatial_merge_size
            n = t * h * w
            if ids[s + 1 : s + 1 + n] != [image_token_id] * n:
                grid = grids[next_grid - 1]
                raise ValueError(f"row {b}: the image at {s + 1} needs {n} image tokens for grid {grid}")
            chunks.append(torch.arange(s + 1 - done).expand(3, -1) + pos)  # text through <vision_start>
            pos += s + 1 - done
            thw = torch.meshgrid(torch.arange(t), torch.arange(h), torch.arange(w), indexing="ij")
            chunks.append(torch.stack(thw).reshape(3, -1) + pos)
            pos += max(t, h, w)
            done = s + 1 + n
            n_image_tokens += n
        if ids.count(image_token_id) != n_image_tokens:
            raise ValueError(
                f"row {b}: image tokens outside a <vision_start> + image block, or more than its grid"
            )
        chunks.append(torch.arange(len(ids) - done).expand(3, -1) + pos)
        row = torch.cat(chunks, dim=1)
        position_ids[:, b, keep_all[b]] = row
        deltas[b, 0] = row.max() + 1 - len(ids) if ids else 0
    if next_grid != len(grids):
        raise ValueError(f"image_grid_thw has {len(grids)} rows but input_ids hold {next_grid} images")
    return position_ids.to(input_ids.device), deltas.to(input_ids.device)
