"""The project's metrics (docs/design.md): ADE over xy at 6.4 s, minADE_K, per-clip aggregation, CoC
token accuracy."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Sequence

import numpy as np
import torch


def ade(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """Mean over waypoints of the xy L2 error: pred [..., T, >=2], gt broadcastable -> [...]."""
    return torch.linalg.vector_norm(pred[..., :2] - gt[..., :2], dim=-1).mean(-1)


def min_ade(pred: torch.Tensor, gt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """pred [B, K, T, 3] (K samples of one run), gt [B, T, 3] -> (minADE_K [B], ADE of sample 0 [B])."""
    per_sample = ade(pred, gt[:, None])
    return per_sample.min(1).values, per_sample[:, 0]


def mean_of_clip_means(values: Sequence[float], clip_ids: Sequence[str]) -> float:
    """Average per clip first, then over clips, so long clips do not dominate (how we report)."""
    by_clip: dict[str, list[float]] = defaultdict(list)
    for v, c in zip(values, clip_ids, strict=True):
        by_clip[c].append(float(v))
    return float(np.mean([np.mean(v) for v in by_clip.values()])) if by_clip else float("nan")


def clip_mean_se(values: Sequence[float], clip_ids: Sequence[str]) -> float:
    """Standard error of ``mean_of_clip_means`` over clips (the independent units); NaN below 2 clips."""
    by_clip: dict[str, list[float]] = defaultdict(list)
    for v, c in zip(values, clip_ids, strict=True):
        by_clip[c].append(float(v))
    means = np.array([np.mean(v) for v in by_clip.values()])
    return float(means.std(ddof=1) / np.sqrt(len(means))) if len(means) > 1 else float("nan")


def ratio_se(num: Sequence[float], den: Sequence[float], clip_ids: Sequence[str]) -> float:
    """Standard error over clips of the pooled ratio sum(num) / sum(den) (e.g. τ: committed tokens
    over verify rounds), by the delta method on per-clip totals: sqrt(sum_c (n_c - R d_c)^2 /
    (C (C - 1))) / mean_c d_c. NaN below 2 clips."""
    n_by: dict[str, float] = defaultdict(float)
    d_by: dict[str, float] = defaultdict(float)
    for x, y, c in zip(num, den, clip_ids, strict=True):
        n_by[c] += float(x)
        d_by[c] += float(y)
    n, d = np.array(list(n_by.values())), np.array([d_by[c] for c in n_by])
    if len(n) < 2 or d.sum() == 0:
        return float("nan")
    resid = n - n.sum() / d.sum() * d
    return float(np.sqrt((resid**2).sum() / (len(n) * (len(n) - 1))) / d.mean())


def paired_clip_difference(
    a: Sequence[float], b: Sequence[float], clip_ids: Sequence[str]
) -> tuple[float, float]:
    """Mean of per-clip means of ``a - b`` (paired rows: same windows, same noise) and its standard
    error over clips (clips, not windows, are the independent units). The mean equals
    ``mean_of_clip_means(a) - mean_of_clip_means(b)``."""
    by_clip: dict[str, list[float]] = defaultdict(list)
    for x, y, c in zip(a, b, clip_ids, strict=True):
        by_clip[c].append(float(x) - float(y))
    d = np.array([np.mean(v) for v in by_clip.values()])
    if len(d) == 0:
        return float("nan"), float("nan")
    return float(d.mean()), float(d.std(ddof=1) / np.sqrt(len(d))) if len(d) > 1 else float("nan")


def token_accuracy(pred: Sequence[Sequence[int]], ref: Sequence[Sequence[int]]) -> float:
    """Exact-token accuracy of generated against reference CoC: position-wise matches over reference
    tokens (a missing or extra token counts against it), pooled over rows."""
    hits = total = 0
    for p, r in zip(pred, ref, strict=True):
        hits += sum(int(a == b) for a, b in zip(p, r, strict=False))
        total += max(len(r), len(p))
    return hits / total if total else float("nan")
