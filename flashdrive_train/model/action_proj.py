"""``action_in_proj``: Alpamayo's ``PerWaypointActionInProjV2``.

Each action channel and the flow time t get their own Fourier encoder; the concatenated features go
through an MLP trunk and a LayerNorm, one token per waypoint. Module names match Alpamayo's
checkpoint keys: ``sinus.{i}.freqs``, ``timestep_fourier_encoder.freqs``,
``encoder.trunk.{0,3,6,...}`` (Linear) / ``encoder.trunk.{2,5,...}`` (RMSNorm), ``norm``.
There is no positional embedding: waypoint order reaches the expert only through RoPE.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from flashdrive_train.model.config import ActionInProjConfig
from flashdrive_train.model.text import RMSNorm


class FourierEncoder(nn.Module):
    """``√2·[sin(2πf·x), cos(2πf·x)]`` for ``dim/2`` frequencies log-spaced over [1, max_freq].

    The √2 gives unit mean power per feature. ``freqs`` has shape (1, dim/2) as in Alpamayo's
    checkpoints; ``reset_buffers`` recomputes it (Alpamayo 1.5 checkpoints omit it).
    """

    freqs: torch.Tensor

    def __init__(self, dim: int, max_freq: float = 100.0) -> None:
        super().__init__()
        if dim % 2:
            raise ValueError(f"FourierEncoder: dim={dim} must be even")
        self.out_dim = dim
        self.max_freq = float(max_freq)
        self.register_buffer("freqs", self._make_freqs(), persistent=True)

    def _make_freqs(self) -> torch.Tensor:
        return torch.logspace(0.0, math.log10(self.max_freq), steps=self.out_dim // 2)[None, :]

    @torch.no_grad()
    def reset_buffers(self) -> None:
        """Recompute ``freqs`` from (dim, max_freq), in place (keeps device and dtype)."""
        self.freqs.copy_(self._make_freqs())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(...,) -> (..., dim): sin features first, then cos."""
        arg = x[..., None] * self.freqs.reshape(-1) * (2.0 * math.pi)  # buffer is (1, dim/2)
        return torch.cat([torch.sin(arg), torch.cos(arg)], dim=-1) * math.sqrt(2.0)


class MLPEncoder(nn.Module):
    """``trunk`` = Linear(in→H), SiLU, then (num_layers−1)×[RMSNorm, Linear(H→H), SiLU],
    then RMSNorm, Linear(H→out). With 2 layers the Linears sit at trunk.{0,3,6}, the norms at {2,5}."""

    def __init__(self, in_dim: int, hidden_size: int, out_dim: int, num_layers: int) -> None:
        super().__init__()
        if num_layers < 1:
            raise ValueError(f"action_in_proj: num_enc_layers={num_layers} must be >= 1")
        layers: list[nn.Module] = [nn.Linear(in_dim, hidden_size), nn.SiLU()]
        for _ in range(num_layers - 1):
            layers += [RMSNorm(hidden_size, eps=1e-5), nn.Linear(hidden_size, hidden_size), nn.SiLU()]
        layers += [RMSNorm(hidden_size, eps=1e-5), nn.Linear(hidden_size, out_dim)]
        self.trunk = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.trunk(x)


class PerWaypointActionInProj(nn.Module):
    """Normalised actions (B, T, action_dim) and flow time t -> expert input embeddings (B, T, out_dim)."""

    def __init__(self, cfg: ActionInProjConfig, action_dim: int = 2, *, out_dim: int) -> None:
        super().__init__()
        self.cfg = cfg
        self.action_dim = action_dim
        self.out_dim = out_dim
        f = cfg.num_fourier_feats
        self.sinus = nn.ModuleList(FourierEncoder(f, cfg.max_freq) for _ in range(action_dim))
        self.timestep_fourier_encoder = FourierEncoder(f, cfg.max_freq)
        self.encoder = MLPEncoder((action_dim + 1) * f, cfg.hidden_size, out_dim, cfg.num_enc_layers)
        self.norm = nn.LayerNorm(out_dim)

    def reset_buffers(self) -> None:
        """Recompute every Fourier ``freqs`` buffer from the config."""
        for enc in (*self.sinus, self.timestep_fourier_encoder):
            enc.reset_buffers()

    def forward(self, action_norm: torch.Tensor, t: torch.Tensor | float) -> torch.Tensor:
        """action_norm: (B, T, action_dim). t: scalar, (B,), (B, 1), (B, 1, 1) — one time per sample,
        repeated over the waypoints (Alpamayo's use) — or (B, T) / (B, T, 1) for a time per waypoint."""
        b, n, c = action_norm.shape
        if c != self.action_dim:
            raise ValueError(f"action_in_proj: got {c} action channels, expected {self.action_dim}")
        t = torch.as_tensor(t, device=action_norm.device)
        if t.dim() == 0:
            t = t.expand(b)
        if t.numel() not in (b, b * n):
            raise ValueError(f"action_in_proj: t of shape {tuple(t.shape)} fits neither (B,) nor (B, T)")
        t = t.reshape(b, -1).to(action_norm.dtype)  # (B, 1) or (B, T)
        feats = [enc(action_norm[..., i]) for i, enc in enumerate(self.sinus)]
        feats.append(self.timestep_fourier_encoder(t).expand(b, n, -1))
        x = torch.cat(feats, dim=-1).to(self.encoder.trunk[0].weight.dtype)
        return self.norm(self.encoder(x))


__all__ = ["FourierEncoder", "MLPEncoder", "PerWaypointActionInProj"]
