"""Qwen3-VL vision tower: patch embed, learned + rotary positions, ViT blocks, 2x2 merger, DeepStack.

Submodule and parameter names equal transformers' ``Qwen3VLVisionModel`` so a real checkpoint's
``model.visual.*`` tensors load strictly. Patches arrive in the processor's order, where each 2x2 merge
block is contiguous (see ``image_processing.patchify``); every per-patch table built here (learned
position embedding, rotary angles) follows that same order.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from flashdrive_train.model.config import VisionConfig
from flashdrive_train.model.init import init_weights
from flashdrive_train.model.rope import rotate_half

# Qwen3-VL's vision rope base; the checkpoint config never changes it, so it is not a config field.
VISION_ROPE_THETA = 10000.0
NORM_EPS = 1e-6

_ACTIVATIONS = {
    "gelu_pytorch_tanh": lambda x: F.gelu(x, approximate="tanh"),
    "gelu": F.gelu,
    "silu": F.silu,
}


def merge_block_order(h: int, w: int, merge: int, device: torch.device | str | None = None) -> torch.Tensor:
    """Raster index (row * w + col) of each patch, listed in merge-block order, made on ``device``.

    Block-major over the (h/merge, w/merge) grid, then row-major inside each merge x merge block.
    """
    idx = torch.arange(h * w, device=device).view(h // merge, merge, w // merge, merge)
    return idx.permute(0, 2, 1, 3).reshape(-1)


def _grid_list(grid_thw: torch.Tensor) -> list[tuple[int, int, int]]:
    return [tuple(int(v) for v in row) for row in grid_thw.tolist()]


class PatchEmbed(nn.Module):
    def __init__(self, cfg: VisionConfig) -> None:
        super().__init__()
        k = (cfg.temporal_patch_size, cfg.patch_size, cfg.patch_size)
        self.proj = nn.Conv3d(cfg.in_channels, cfg.hidden_size, kernel_size=k, stride=k, bias=True)

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        # A Conv3d whose stride equals its kernel, applied to exactly one patch, is a matmul; the flat
        # (C, T, P, P) order of a processor row matches the weight's trailing dims.
        w = self.proj.weight
        return F.linear(pixel_values.to(w.dtype), w.flatten(1), self.proj.bias)


class VisionAttention(nn.Module):
    def __init__(self, cfg: VisionConfig) -> None:
        super().__init__()
        self.num_heads = cfg.num_heads
        self.head_dim = cfg.hidden_size // cfg.num_heads
        self.qkv = nn.Linear(cfg.hidden_size, 3 * cfg.hidden_size, bias=True)
        self.proj = nn.Linear(cfg.hidden_size, cfg.hidden_size, bias=True)

    def forward(
        self, x: torch.Tensor, rope: tuple[torch.Tensor, torch.Tensor], seg_lens: list[int]
    ) -> torch.Tensor:
        n = x.shape[0]
        q, k, v = self.qkv(x).view(n, 3, self.num_heads, self.head_dim).unbind(1)  # each [n, heads, d]
        q, k = _apply_rope(q, k, *rope)
        if len(set(seg_lens)) == 1:
            # Every frame has the same size (the usual case): one batched call, no mask needed.
            s, L = len(seg_lens), seg_lens[0]
            q, k, v = (t.view(s, L, self.num_heads, self.head_dim).transpose(1, 2) for t in (q, k, v))
            out = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(n, -1)
        else:
            # Ragged sizes: attend within each frame separately, so frames never see each other.
            outs = [
                F.scaled_dot_product_attention(qi.transpose(0, 1), ki.transpose(0, 1), vi.transpose(0, 1))
                .transpose(0, 1)
                .reshape(qi.shape[0], -1)
                for qi, ki, vi in zip(q.split(seg_lens), k.split(seg_lens), v.split(seg_lens), strict=True)
            ]
            out = torch.cat(outs)
        return self.proj(out)


def _apply_rope(
    q: torch.Tensor, k: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    # Rotate in fp32 (as the reference does) so bf16 towers keep the same angles.
    cos, sin = cos[:, None, :], sin[:, None, :]
    qf, kf = q.float(), k.float()
    q_out = qf * cos + rotate_half(qf) * sin
    k_out = kf * cos + rotate_half(kf) * sin
    return q_out.to(q.dtype), k_out.to(k.dtype)


class VisionMLP(nn.Module):
    def __init__(self, cfg: VisionConfig) -> None:
        super().__init__()
        self.linear_fc1 = nn.Linear(cfg.hidden_size, cfg.intermediate_size, bias=True)
        self.linear_fc2 = nn.Linear(cfg.intermediate_size, cfg.hidden_size, bias=True)
        self.act = _ACTIVATIONS[cfg.hidden_act]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.linear_fc2(self.act(self.linear_fc1(x)))


class VisionBlock(nn.Module):
    def __init__(self, cfg: VisionConfig) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(cfg.hidden_size, eps=NORM_EPS)
        self.norm2 = nn.LayerNorm(cfg.hidden_size, eps=NORM_EPS)
        self.attn = VisionAttention(cfg)
        self.mlp = VisionMLP(cfg)

    def forward(
        self, x: torch.Tensor, rope: tuple[torch.Tensor, torch.Tensor], seg_lens: list[int]
    ) -> torch.Tensor:
        x = x + self.attn(self.norm1(x), rope, seg_lens)
        return x + self.mlp(self.norm2(x))


class PatchMerger(nn.Module):
    """Concatenate each 2x2 block of patch features (contiguous rows) and project to the LM width.

    The main merger normalises each patch before the concat; the DeepStack mergers normalise the
    concatenated vector instead (``postshuffle_norm``), which changes the norm's width.
    """

    def __init__(self, cfg: VisionConfig, postshuffle_norm: bool) -> None:
        super().__init__()
        self.merged_size = cfg.hidden_size * cfg.spatial_merge_size**2
        self.postshuffle_norm = postshuffle_norm
        self.norm = nn.LayerNorm(self.merged_size if postshuffle_norm else cfg.hidden_size, eps=NORM_EPS)
        self.linear_fc1 = nn.Linear(self.merged_size, self.merged_size, bias=True)
        self.linear_fc2 = nn.Linear(self.merged_size, cfg.out_hidden_size, bias=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.postshuffle_norm:
            x = self.norm(x.reshape(-1, self.merged_size))
        else:
            x = self.norm(x).reshape(-1, self.merged_size)
        return self.linear_fc2(F.gelu(self.linear_fc1(x)))  # exact (erf) GELU here, unlike the blocks


class VisionModel(nn.Module):
    """The Qwen3-VL ViT. ``forward(pixel_values, grid_thw) -> (merged embeds, DeepStack features)``."""

    def __init__(self, cfg: VisionConfig) -> None:
        super().__init__()
        if cfg.hidden_size % cfg.num_heads or (cfg.hidden_size // cfg.num_heads) % 4:
            raise ValueError(
                f"vision config: head_dim = hidden_size/num_heads = {cfg.hidden_size}/{cfg.num_heads} "
                "must be an integer divisible by 4 (2D rotary over h and w)"
            )
        self.cfg = cfg
        self.merge = cfg.spatial_merge_size
        self.side = int(round(cfg.num_position_embeddings**0.5))
        self.patch_embed = PatchEmbed(cfg)
        self.pos_embed = nn.Embedding(cfg.num_position_embeddings, cfg.hidden_size)
        self.blocks = nn.ModuleList(VisionBlock(cfg) for _ in range(cfg.depth))
        self.merger = PatchMerger(cfg, postshuffle_norm=False)
        self.deepstack_visual_indexes = tuple(cfg.deepstack_visual_indexes)
        self.deepstack_merger_list = nn.ModuleList(
            PatchMerger(cfg, postshuffle_norm=True) for _ in self.deepstack_visual_indexes
        )
        init_weights(self)

    @torch.no_grad()
    def rot_pos_emb(
        self, grids: list[tuple[int, int, int]], device: torch.device
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """2D rotary cos/sin [N_patches, head_dim] for the images' (t, h, w) ``grids``: the first half
        of the frequencies rotates by the patch row, the second by the column, duplicated for the
        rotate-half pairing. Positions are made on the device, once per frame size."""
        head_dim = self.cfg.hidden_size // self.cfg.num_heads
        quarter = head_dim // 4
        inv_freq = 1.0 / VISION_ROPE_THETA ** (
            torch.arange(quarter, dtype=torch.float32, device=device) / quarter
        )
        rows, cache = [], {}
        for t, h, w in grids:
            if (h, w) not in cache:
                order = merge_block_order(h, w, self.merge, device)
                cache[(h, w)] = torch.stack((order // w, order % w), dim=-1)  # [h*w, 2] (row, col)
            rows.append(cache[(h, w)].repeat(t, 1))
        pos = torch.cat(rows).float()
        angles = (pos[:, :, None] * inv_freq).flatten(1)  # [N, head_dim/2]: rows' freqs, then cols'
        angles = torch.cat((angles, angles), dim=-1)
        return angles.cos(), angles.sin()

    def interpolated_pos_embed(self, grids: list[tuple[int, int, int]]) -> torch.Tensor:
        """The learned side x side table resized to each image's (t, h, w) grid (bilinear,
        align_corners=True), in merge-block order: [N_patches, hidden]."""
        table = self.pos_embed.weight.view(self.side, self.side, -1).permute(2, 0, 1)[None]
        cache: dict[tuple[int, int], torch.Tensor] = {}
        parts = []
        for t, h, w in grids:
            if (h, w) not in cache:
                grid = F.interpolate(table, size=(h, w), mode="bilinear", align_corners=True)[0]
                order = merge_block_order(h, w, self.merge, table.device)
                cache[(h, w)] = grid.flatten(1).t()[order]
            parts.append(cache[(h, w)].repeat(t, 1))
        return torch.cat(parts)

    def forward(
        self, pixel_values: torch.Tensor, grid_thw: torch.Tensor
    ) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """pixel_values [N_patches, C*T*P*P], grid_thw [n_images, 3] (t, h, w in patches).

        Returns the merged embeddings [N_patches / merge^2, out_hidden_size] and one tensor of the same
        shape per ``deepstack_visual_indexes`` entry. Attention is full within each frame only.
        """
        grids = _grid_list(grid_thw)  # the one read of the grid on the host (a sync on CUDA)
        n_expected = sum(t * h * w for t, h, w in grids)
        if pixel_values.shape[0] != n_expected:
            raise ValueError(
                f"vision: pixel_values has {pixel_values.shape[0]} rows but grid_thw {grids} "
                f"implies {n_expected}"
            )
        x = self.patch_embed(pixel_values)
        x = x + self.interpolated_pos_embed(grids).to(x.dtype)
        rope = self.rot_pos_emb(grids, x.device)
        seg_lens = [h * w for t, h, w in grids for _ in range(t)]  # one attention segment per frame

        ds_slot = {}  # layer -> merger; a repeated index uses its first merger, as transformers does
        for k, layer in enumerate(self.deepstack_visual_indexes):
            ds_slot.setdefault(layer, k)
        deepstack: list[torch.Tensor] = []
        for i, block in enumerate(self.blocks):
            x = block(x, rope, seg_lens)
            if i in ds_slot:
                deepstack.append(self.deepstack_merger_list[ds_slot[i]](x))
        return self.merger(x), deepstack
