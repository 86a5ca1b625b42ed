"""Weight initialisation, the transformers convention (``initializer_range`` 0.02) for every module.

One scale everywhere matters for a model trained from scratch: with PyTorch's defaults the token
embeddings are N(0, 1) while the vision tower's merged features are ~50x smaller, so image tokens
start drowned in the residual stream and the tiny stand-in learns to ignore the cameras.
"""

from __future__ import annotations

import torch
from torch import nn


@torch.no_grad()
def init_weights(module: nn.Module, std: float = 0.02) -> None:
    """N(0, std) weights for Linear / Conv / Embedding, zero biases, unit-gain norms."""
    for m in module.modules():
        if isinstance(m, (nn.Linear, nn.Conv3d, nn.Embedding)):
            m.weight.normal_(0.0, std)
            if getattr(m, "bias", None) is not None:
                m.bias.zero_()
        elif isinstance(m, nn.LayerNorm):
            m.weight.fill_(1.0)
            m.bias.zero_()
