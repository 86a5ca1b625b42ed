"""Alpamayo's unicycle action space: per-waypoint (acceleration, curvature), z-score normalised.

``action_to_traj`` integrates the unicycle model from the t0 pose (origin, yaw 0) with a speed
``v0`` estimated from the history; ``traj_to_action`` inverts it for training targets with a chain
of small regularised least-squares fits (yaw, speed, acceleration, curvature).

Every fit below solves ``(AᵀA + λ/dt²ᵏ·DₖᵀDₖ + ridge·I) x = Aᵀb``, where ``Dₖ`` is the k-th order
difference operator (Tikhonov smoothing; the ``dt`` power makes λ penalise the k-th time
derivative), by a batched Cholesky factorisation. Systems are 64x64 at most, so dense is fine.
"""

from __future__ import annotations

import torch
from torch import nn

from flashdrive_train.model.config import ActionSpaceConfig

# ---------------------------------------------------------------------------------------------
# geometry


def yaw_from_rot(rot: torch.Tensor) -> torch.Tensor:
    """Yaw of (..., 3, 3) rotation matrices (angle of the rotated x axis in the xy plane)."""
    return torch.atan2(rot[..., 1, 0], rot[..., 0, 0])


def yaw_to_rot(yaw: torch.Tensor) -> torch.Tensor:
    """(...,) yaw angles -> (..., 3, 3) rotations about z."""
    c, s = torch.cos(yaw), torch.sin(yaw)
    zero, one = torch.zeros_like(yaw), torch.ones_like(yaw)
    return torch.stack(
        [
            torch.stack([c, -s, zero], dim=-1),
            torch.stack([s, c, zero], dim=-1),
            torch.stack([zero, zero, one], dim=-1),
        ],
        dim=-2,
    )


def unwrap_angle(phi: torch.Tensor) -> torch.Tensor:
    """Unwrap along the last dim so that consecutive differences lie in [-pi, pi]."""
    d = torch.diff(phi, dim=-1)
    d = torch.atan2(torch.sin(d), torch.cos(d))
    return torch.cat([phi[..., :1], phi[..., :1] + torch.cumsum(d, dim=-1)], dim=-1)


# ---------------------------------------------------------------------------------------------
# regularised least squares


_BINOMIAL_DIFF = {1: (-1.0, 1.0), 2: (-1.0, 2.0, -1.0), 3: (-1.0, 3.0, -3.0, 1.0)}


def smoothing_gram(
    n: int, order: int, lam: float, dt: float, *, dtype: torch.dtype, device: torch.device
) -> torch.Tensor:
    """``lam / dt^(2·order) · DᵀD`` for the (n-order, n) difference operator D of that order."""
    coeffs = _BINOMIAL_DIFF[order]
    rows = max(n - order, 0)
    d = torch.zeros(rows, n, dtype=dtype, device=device)
    idx = torch.arange(rows, device=device)
    for k, c in enumerate(coeffs):
        d[idx, idx + k] = c
    return (lam / dt ** (2 * order)) * (d.T @ d)


def cholesky_solve_ridge(
    lhs: torch.Tensor, rhs: torch.Tensor, ridge: float, max_tries: int = 6
) -> torch.Tensor:
    """Solve ``(lhs + ridge·I) x = rhs`` (batched); raises the ridge tenfold if a factorisation fails.

    Only the curvature system can go singular (a stationary car gives zero arc length and no
    smoothing term pins the null space), so the retry is a safety net, not the common path.
    """
    eye = torch.eye(lhs.shape[-1], dtype=lhs.dtype, device=lhs.device)
    for _ in range(max_tries):
        chol, info = torch.linalg.cholesky_ex(lhs + ridge * eye)
        if not bool((info != 0).any()):
            return torch.cholesky_solve(rhs.unsqueeze(-1), chol).squeeze(-1)
        ridge *= 10.0
    raise RuntimeError(f"action space: least-squares system singular even with ridge {ridge:g}")


def solve_scaled(
    s: torch.Tensor, y: torch.Tensor, *, order: int, lam: float, ridge: float, dt: float
) -> torch.Tensor:
    """argmin_x Σ (s_i·x_i − y_i)² + smoothing of x (no boundary constraint). (..., N) -> (..., N)."""
    n = y.shape[-1]
    lhs = torch.diag_embed(s * s) + smoothing_gram(n, order, lam, dt, dtype=y.dtype, device=y.device)
    return cholesky_solve_ridge(lhs, s * y, ridge)


def solve_anchored(
    target: torch.Tensor, x0: torch.Tensor, *, order: int, lam: float, ridge: float, dt: float
) -> torch.Tensor:
    """argmin over x_1..x_N of Σ (x_i − target_i)² + smoothing of (x0, x_1, ..., x_N).

    target: (..., N), x0: (...,) -> (..., N+1) with x0 in front.
    """
    n = target.shape[-1]
    g = smoothing_gram(n + 1, order, lam, dt, dtype=target.dtype, device=target.device)
    eye = torch.eye(n, dtype=target.dtype, device=target.device)
    rhs = target - g[1:, 0] * x0.unsqueeze(-1)
    x = cholesky_solve_ridge(eye + g[1:, 1:], rhs, ridge)
    return torch.cat([x0.unsqueeze(-1), x], dim=-1)


def _trapezoid_normal_equations(
    dxy: torch.Tensor, theta: torch.Tensor, dt: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """Normal equations of the trapezoid speed fit  ``v_i·u_i + v_{i+1}·u_{i+1} = 2·Δp_i / dt``.

    u_i = (cos θ_i, sin θ_i). dxy: (..., N, 2), theta: (..., N+1). Returns AᵀA (..., N+1, N+1),
    which is tridiagonal (diag = number of intervals a point touches, off-diagonal = cos Δθ), and
    Aᵀb (..., N+1), built directly rather than through the (2N, N+1) design matrix.
    """
    n = dxy.shape[-2]
    g = (2.0 / dt) * dxy
    u = torch.stack([torch.cos(theta), torch.sin(theta)], dim=-1)  # (..., N+1, 2)
    diag = torch.full_like(theta, 2.0)
    diag[..., 0] = 1.0
    diag[..., -1] = 1.0
    off = torch.cos(theta[..., 1:] - theta[..., :-1])  # (..., N)
    ata = torch.diag_embed(diag) + torch.diag_embed(off, 1) + torch.diag_embed(off, -1)
    left = (u[..., :-1, :] * g).sum(-1)  # point i as the left end of interval i
    right = (u[..., 1:, :] * g).sum(-1)  # point i+1 as the right end of interval i
    atb = torch.zeros_like(theta)
    atb[..., :n] += left
    atb[..., 1:] += right
    return ata, atb


def fit_speed(
    dxy: torch.Tensor,
    theta: torch.Tensor,
    *,
    dt: float,
    lam: float,
    ridge: float,
    v0: torch.Tensor | None = None,
) -> torch.Tensor:
    """Speeds v_0..v_N from displacements and headings (trapezoid model, 3rd-order smoothing).

    With ``v0`` given it is held fixed (future fit); without it all N+1 speeds are free (history).
    """
    ata, atb = _trapezoid_normal_equations(dxy, theta, dt)
    g = smoothing_gram(theta.shape[-1], 3, lam, dt, dtype=theta.dtype, device=theta.device)
    lhs = ata + g
    if v0 is None:
        return cholesky_solve_ridge(lhs, atb, ridge)
    rhs = atb[..., 1:] - lhs[..., 1:, 0] * v0.unsqueeze(-1)
    v = cholesky_solve_ridge(lhs[..., 1:, 1:], rhs, ridge)
    return torch.cat([v0.unsqueeze(-1), v], dim=-1)


# ---------------------------------------------------------------------------------------------


class UnicycleAccelCurvatureActionSpace(nn.Module):
    """(acceleration, curvature) per waypoint at ``dt`` spacing, z-scored by the config statistics.

    The four statistics are persistent buffers, named as in Alpamayo's checkpoints
    (``action_space.{accel,curvature}_{mean,std}``); ``reset_buffers`` refills them from the config
    for checkpoints (Alpamayo 1.5) that leave them out.
    """

    accel_mean: torch.Tensor
    accel_std: torch.Tensor
    curvature_mean: torch.Tensor
    curvature_std: torch.Tensor

    def __init__(self, cfg: ActionSpaceConfig) -> None:
        super().__init__()
        self.cfg = cfg
        for name in ("accel_mean", "accel_std", "curvature_mean", "curvature_std"):
            self.register_buffer(name, torch.tensor(float(getattr(cfg, name))), persistent=True)

    @property
    def n_waypoints(self) -> int:
        return self.cfg.n_waypoints

    @property
    def dt(self) -> float:
        return self.cfg.dt

    def get_action_space_dims(self) -> tuple[int, int]:
        return (self.cfg.n_waypoints, 2)

    @torch.no_grad()
    def reset_buffers(self) -> None:
        """Refill the normalisation buffers from the config, in place (keeps device and dtype)."""
        for name in ("accel_mean", "accel_std", "curvature_mean", "curvature_std"):
            getattr(self, name).fill_(float(getattr(self.cfg, name)))

    # -- normalisation ----------------------------------------------------------------------

    def _stats(self, ref: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return tuple(
            b.to(device=ref.device, dtype=ref.dtype)
            for b in (self.accel_mean, self.accel_std, self.curvature_mean, self.curvature_std)
        )

    def normalize(self, accel: torch.Tensor, kappa: torch.Tensor) -> torch.Tensor:
        """Physical (..., N) accel [m/s²] and curvature [1/m] -> normalised (..., N, 2)."""
        am, asd, km, ksd = self._stats(accel)
        return torch.stack([(accel - am) / asd, (kappa - km) / ksd], dim=-1)

    def denormalize(self, action_norm: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Normalised (..., N, 2) -> physical (accel, curvature), each (..., N)."""
        am, asd, km, ksd = self._stats(action_norm)
        return action_norm[..., 0] * asd + am, action_norm[..., 1] * ksd + km

    def clamp_to_bounds(self, accel: torch.Tensor, kappa: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        lo_a, hi_a = self.cfg.accel_bounds
        lo_k, hi_k = self.cfg.curvature_bounds
        return accel.clamp(lo_a, hi_a), kappa.clamp(lo_k, hi_k)

    def is_within_bounds(self, action_norm: torch.Tensor) -> torch.Tensor:
        """(..., N, 2) normalised -> (...,) bool: every waypoint inside the physical bounds."""
        accel, kappa = self.denormalize(action_norm)
        ca, ck = self.clamp_to_bounds(accel, kappa)
        return ((accel == ca) & (kappa == ck)).all(dim=-1)

    # -- state estimation -------------------------------------------------------------------

    @torch.no_grad()
    def estimate_v0(self, hist_xyz: torch.Tensor, hist_rot: torch.Tensor) -> torch.Tensor:
        """Speed at t0 (the last history point) by the free-endpoint trapezoid fit. -> (...,)"""
        xy = hist_xyz[..., :2].float()
        theta = unwrap_angle(yaw_from_rot(hist_rot.float()))
        v = fit_speed(
            xy[..., 1:, :] - xy[..., :-1, :],
            theta,
            dt=self.cfg.dt,
            lam=self.cfg.v_lambda,
            ridge=self.cfg.v_ridge,
        )
        return v[..., -1]

    # -- action -> trajectory ---------------------------------------------------------------

    def action_to_traj(
        self,
        action_norm: torch.Tensor,
        hist_xyz: torch.Tensor,
        hist_rot: torch.Tensor,
        v0: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Integrate normalised actions (..., N, 2) into future poses in the t0 frame.

        Returns xyz (..., N, 3) and yaw-only rotations (..., N, 3, 3), in ``hist_xyz``'s dtype.
        z is held at the last history z. Differentiable in ``action_norm`` (v0 is not).
        """
        dt = self.cfg.dt
        accel, kappa = self.denormalize(action_norm.float())
        if v0 is None:
            v0 = self.estimate_v0(hist_xyz, hist_rot)
        v0 = v0.float().unsqueeze(-1)
        v = torch.cat([v0, v0 + torch.cumsum(accel * dt, dim=-1)], dim=-1)  # (..., N+1)
        # exact heading change under constant a and κ over the step: κ·(v·dt + a·dt²/2)
        dtheta = kappa * (v[..., :-1] * dt + accel * (0.5 * dt * dt))
        theta = torch.cat([torch.zeros_like(v0), torch.cumsum(dtheta, dim=-1)], dim=-1)
        vx, vy = v * torch.cos(theta), v * torch.sin(theta)
        x = torch.cumsum(0.5 * dt * (vx[..., :-1] + vx[..., 1:]), dim=-1)
        y = torch.cumsum(0.5 * dt * (vy[..., :-1] + vy[..., 1:]), dim=-1)
        z = hist_xyz[..., -1:, 2].float().expand_as(x)
        xyz = torch.stack([x, y, z], dim=-1).to(hist_xyz.dtype)
        return xyz, yaw_to_rot(theta[..., 1:]).to(hist_xyz.dtype)

    # -- trajectory -> action ---------------------------------------------------------------

    @torch.no_grad()
    def traj_to_action(
        self,
        fut_xyz: torch.Tensor,
        fut_rot: torch.Tensor,
        hist_xyz: torch.Tensor,
        hist_rot: torch.Tensor,
        v0: torch.Tensor | None = None,
        clamp: bool = True,
    ) -> torch.Tensor:
        """Fit normalised actions (..., N, 2) that reproduce the future poses (training targets).

        Assumes the t0 frame: the last history pose is the origin with yaw 0. Steps:
        1. yaw: unwrap the future yaws and smooth them (3rd order), anchored at θ_0 = 0;
        2. speed: trapezoid fit of v_1..v_N to the xy displacements, v_0 fixed to the history estimate;
        3. acceleration: a_i ≈ (v_{i+1} − v_i)/dt, 2nd-order smoothed;
        4. curvature: κ_i·(v_i·dt + a_i·dt²/2) ≈ Δθ_i, 2nd-order smoothed;
        5. clamp to the physical bounds (``clamp``), then z-score.
        """
        cfg = self.cfg
        if fut_xyz.shape[-2] != cfg.n_waypoints:
            raise ValueError(
                f"action space: future has {fut_xyz.shape[-2]} poses, expected n_waypoints={cfg.n_waypoints}"
            )
        dt = cfg.dt
        fut_xyz, fut_rot = fut_xyz.float(), fut_rot.float()
        if v0 is None:
            v0 = self.estimate_v0(hist_xyz, hist_rot)
        v0 = v0.float()

        xy = torch.cat([hist_xyz[..., -1:, :2].float(), fut_xyz[..., :2]], dim=-2)  # (..., N+1, 2)
        dxy = xy[..., 1:, :] - xy[..., :-1, :]
        yaw = unwrap_angle(yaw_from_rot(fut_rot))
        theta = solve_anchored(
            yaw, torch.zeros_like(v0), order=3, lam=cfg.theta_lambda, ridge=cfg.theta_ridge, dt=dt
        )  # (..., N+1)
        v = fit_speed(dxy, theta, dt=dt, lam=cfg.v_lambda, ridge=cfg.v_ridge, v0=v0)
        accel = solve_scaled(
            torch.ones_like(dxy[..., 0]),
            torch.diff(v, dim=-1) / dt,
            order=2,
            lam=cfg.a_lambda,
            ridge=cfg.a_ridge,
            dt=dt,
        )
        arc = v[..., :-1] * dt + accel * (0.5 * dt * dt)
        kappa = solve_scaled(
            arc, torch.diff(theta, dim=-1), order=2, lam=cfg.kappa_lambda, ridge=cfg.kappa_ridge, dt=dt
        )
        if clamp:
            accel, kappa = self.clamp_to_bounds(accel, kappa)
        return self.normalize(accel, kappa)


__all__ = [
    "UnicycleAccelCurvatureActionSpace",
    "fit_speed",
    "solve_anchored",
    "solve_scaled",
    "unwrap_angle",
    "yaw_from_rot",
    "yaw_to_rot",
]
