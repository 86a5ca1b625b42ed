"""Inputs for the backbone parity tests against transformers' Qwen3-VL."""

import torch

from flashdrive_train.model.config import VLMConfig


def build_inputs(cfg: VLMConfig, rows, pad_to: int):
    """Left-padded ids, mask, pixel values and grids for ``rows``: ints are that many random text
    tokens, (t, h, w) tuples an image of that patch grid between its vision tokens."""
    merge = cfg.vision.spatial_merge_size
    ids, masks, grids = [], [], []
    for row in rows:
        seq = []
        for item in row:
            if isinstance(item, int):
                seq += torch.randint(0, 100, (item,)).tolist()
            else:
                t, h, w = item
                grids.append(item)
                seq += [cfg.vision_start_token_id] + [cfg.image_token_id] * (t * h * w // merge**2)
                seq += [cfg.vision_end_token_id]
        ids.append([0] * (pad_to - len(seq)) + seq)
        masks.append([0] * (pad_to - len(seq)) + [1] * len(seq))
    input_ids, attention_mask, grid = torch.tensor(ids), torch.tensor(masks), torch.tensor(grids)
    v = cfg.vision
    pixel_values = torch.randn(
        int(grid.prod(-1).sum()), v.in_channels * v.temporal_patch_size * v.patch_size**2
    )
    return input_ids, attention_mask, pixel_values, grid
