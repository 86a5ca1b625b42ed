"""Alpamayo's text-decoding constraint: the ``<i*>`` trajectory tokens are never decoded as text (its
``ExpertLogitsProcessor``). Every decoder (plain, speculative and the drafter's proposals) picks its
tokens through ``ban``."""

from __future__ import annotations

import torch
from torch import Tensor

from .tokens import TokenIds


def banned_ids(ids: TokenIds, device: torch.device | str) -> Tensor:
    """The ids no CoC may hold, on ``device``: all ``<i*>`` trajectory tokens."""
    return torch.tensor(list(ids.traj_token_ids), device=device)


def ban(logits: Tensor, banned: Tensor | None) -> Tensor:
    """``logits`` [..., V] with the ``banned`` ids at -inf (a copy; the input is left as it is)."""
    if banned is None or not len(banned):
        return logits
    logits = logits.clone()
    logits[..., banned] = float("-inf")
    return logits


def greedy(logits: Tensor, banned: Tensor | None = None) -> Tensor:
    """The argmax over the vocabulary with the ``banned`` ids excluded."""
    return ban(logits, banned).argmax(-1)
