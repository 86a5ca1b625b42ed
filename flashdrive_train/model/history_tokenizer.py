"""Ego history -> discrete tokens: Alpamayo's ``DeltaTrajectoryTokenizer`` (xyz only).

The Th history points (t0 frame) are zero-padded in front and differenced, so the first "delta"
is the absolute position of the oldest point (which usually clamps: 1.5 s of driving is far more
than 4 m); the rest are per-step displacements. Each delta is mapped from [min, max] to [0, 1],
clamped and quantised to ``round(u·(num_bins − 1))``, point-major: (dx, dy, dz) per point, so 16
points give 48 bins. With the symmetric default ranges and num_bins = 1000, a zero delta falls
exactly between two bins (499.5) and decodes half a bin off; that is Alpamayo's quantiser too.

Bins are in [0, num_bins). Token ids are ``bins + offset``; the offset (Alpamayo's
``hist_token_start_idx``: the id of the first history ``<i*>`` token) belongs to the token scheme,
so it is an argument here with default 0 (plain bins).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch

from flashdrive_train.model.config import TokenConfig


class DeltaTrajectoryTokenizer:
    """Quantise per-step xyz deltas of the history into ``num_bins`` bins per axis."""

    def __init__(
        self,
        delta_min: Sequence[float] = (-4.0, -4.0, -10.0),
        delta_max: Sequence[float] = (4.0, 4.0, 10.0),
        num_bins: int = 1000,
    ) -> None:
        if len(delta_min) != 3 or len(delta_max) != 3:
            raise ValueError("history tokenizer: delta_min/delta_max need 3 values (x, y, z)")
        if any(hi <= lo for lo, hi in zip(delta_min, delta_max, strict=True)):
            raise ValueError(f"history tokenizer: need min < max, got {delta_min} / {delta_max}")
        if num_bins < 2:
            raise ValueError(f"history tokenizer: num_bins={num_bins} must be >= 2")
        self.delta_min = tuple(float(v) for v in delta_min)
        self.delta_max = tuple(float(v) for v in delta_max)
        self.num_bins = int(num_bins)

    @classmethod
    def from_config(cls, cfg: TokenConfig) -> DeltaTrajectoryTokenizer:
        return cls(cfg.history_delta_min, cfg.history_delta_max, cfg.num_history_bins)

    @property
    def vocab_size(self) -> int:
        return self.num_bins

    @property
    def bin_width(self) -> torch.Tensor:
        """(3,) metres per bin on each axis."""
        lo, hi = self._bounds(torch.float32, "cpu")
        return (hi - lo) / (self.num_bins - 1)

    def _bounds(self, dtype: torch.dtype, device: torch.device | str) -> tuple[torch.Tensor, torch.Tensor]:
        return (
            torch.tensor(self.delta_min, dtype=dtype, device=device),
            torch.tensor(self.delta_max, dtype=dtype, device=device),
        )

    def encode(self, hist_xyz: torch.Tensor, offset: int = 0) -> torch.LongTensor:
        """(B, Th, 3) positions -> (B, 3·Th) ids = bins + offset."""
        xyz = hist_xyz.float()
        deltas = torch.diff(xyz, dim=-2, prepend=torch.zeros_like(xyz[..., :1, :]))
        lo, hi = self._bounds(xyz.dtype, xyz.device)
        u = ((deltas - lo) / (hi - lo)).clamp(0.0, 1.0)
        bins = torch.round(u * (self.num_bins - 1)).long()
        return bins.flatten(-2) + offset

    def decode(self, ids: torch.Tensor, offset: int = 0, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """(B, 3·Th) ids -> (B, Th, 3) positions (cumulative sum of the bin-centre deltas).

        Exact up to quantisation only where nothing clamped; a clamped first point (the usual case)
        shifts every decoded position by the same offset, the relative motion is still right.
        """
        bins = (ids - offset).to(dtype).unflatten(-1, (-1, 3))
        lo, hi = self._bounds(dtype, ids.device)
        deltas = bins / (self.num_bins - 1) * (hi - lo) + lo
        return torch.cumsum(deltas, dim=-2)


__all__ = ["DeltaTrajectoryTokenizer"]
