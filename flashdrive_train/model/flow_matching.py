"""Flow matching as in Alpamayo: noise at t=0, data at t=1, straight-line paths, Euler sampling.

    x_t = t·x + (1 − t)·ε,   target velocity  v = x − ε,   loss = mean((pred − v)²)

Training times come from ``t = t_max − t_max·Beta(α, β)`` (π0's choice, α=1.5, β=1: more weight
near t=0, the noisy end) or a uniform draw on the same range (0, t_max].

The Euler sampler takes an optional per-step ``reuse`` schedule: on a step marked True it skips the
model and reuses the previous step's velocity. That is the seam for FlashDrive's adaptive-step flow
matching (cache the velocity on middle steps); with no schedule it is Alpamayo's plain Euler.

Alpamayo 1.5's classifier-free guidance (``diffusion/flow_matching.py`` ``_guided_v``) blends a second,
unguided velocity at every step, v = (1 − w)·v_uncond + w·v_cond, and its initial noise is scaled by a
``temperature`` (``randn * temperature``).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F

from flashdrive_train.model.config import DiffusionConfig

VelocityFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


class FlowMatching:
    """Stateless helper (no parameters): time sampling, interpolation, target, loss, Euler sampler."""

    def __init__(self, cfg: DiffusionConfig) -> None:
        if cfg.t_sampler not in ("beta", "uniform"):
            raise ValueError(f"diffusion: t_sampler={cfg.t_sampler!r} must be 'beta' or 'uniform'")
        if cfg.int_method != "euler":
            raise ValueError(f"diffusion: int_method={cfg.int_method!r}; only 'euler' is implemented")
        if not 0.0 < cfg.t_max <= 1.0:
            raise ValueError(f"diffusion: t_max={cfg.t_max} must be in (0, 1]")
        self.cfg = cfg

    # -- training ---------------------------------------------------------------------------

    def sample_t(
        self, batch: int, generator: torch.Generator | None = None, device: torch.device | str | None = None
    ) -> torch.Tensor:
        """(batch,) float32 training times in (0, t_max].

        Drawn in float64 so that a Beta draw of 1 − 1e-9 does not round to t = 0 in float32.
        """
        cfg = self.cfg
        if cfg.t_sampler == "beta":
            s = self._beta(batch, generator)
        else:
            s = torch.rand(
                batch,
                generator=generator,
                dtype=torch.float64,
                device=generator.device if generator is not None else "cpu",
            )
        t = cfg.t_max * (1.0 - s)
        return t.to(device=device if device is not None else s.device, dtype=torch.float32)

    def _beta(self, n: int, generator: torch.Generator | None) -> torch.Tensor:
        dist = torch.distributions.Beta(
            torch.tensor(self.cfg.beta_alpha, dtype=torch.float64),
            torch.tensor(self.cfg.beta_beta, dtype=torch.float64),
        )
        if generator is None:
            return dist.sample((n,))
        # torch's Beta/Gamma samplers take no generator: seed a forked CPU RNG from it instead, so
        # the draw is reproducible from the generator and leaves the global RNG untouched.
        seed = int(torch.randint(0, 2**62, (1,), generator=generator, device=generator.device))
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            return dist.sample((n,))

    @staticmethod
    def _expand_t(t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        """(B,) times -> (B, 1, ..., 1) so they broadcast over ``like``; other shapes pass through."""
        t = torch.as_tensor(t, device=like.device, dtype=like.dtype)
        if t.dim() == 1 and like.dim() > 1:
            t = t.view(-1, *([1] * (like.dim() - 1)))
        return t

    def interpolate(self, x: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """x_t = t·x + (1 − t)·ε; t is (B,) or broadcastable to x."""
        t = self._expand_t(t, x)
        return t * x + (1.0 - t) * noise

    @staticmethod
    def target(x: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """The straight-line velocity d x_t / dt = x − ε."""
        return x - noise

    @staticmethod
    def loss(pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """Plain MSE, mean over every element (Alpamayo's ``mse_loss``)."""
        return F.mse_loss(pred.float(), target.float())

    # -- inference --------------------------------------------------------------------------

    def time_grid(
        self, num_steps: int | None = None, device: torch.device | str | None = None
    ) -> torch.Tensor:
        """The Euler grid linspace(0, 1, N+1) (fp32)."""
        n = num_steps or self.cfg.num_inference_steps
        return torch.linspace(0.0, 1.0, n + 1, device=device)

    def sample(
        self,
        velocity_fn: VelocityFn,
        shape: Sequence[int],
        num_steps: int | None = None,
        noise: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        reuse: Sequence[bool] | None = None,
        device: torch.device | str | None = None,
        dtype: torch.dtype = torch.float32,
        trace: list | None = None,
        unguided_fn: VelocityFn | None = None,
        guidance_weight: float = 1.0,
        temperature: float = 1.0,
    ) -> torch.Tensor:
        """Integrate dx/dt = velocity_fn(x_t, t) from noise (t=0) to data (t=1) with Euler steps.

        velocity_fn gets x_t (shape) and fp32 t of shape (B, 1, ..., 1), the start of the interval.
        ``reuse[i]`` True skips the model on step i and reuses the last velocity (step 0 always
        evaluates). ``trace``, if given, receives the velocity used on every step (what the velocity
        similarity analysis measures). With ``unguided_fn`` that velocity is Alpamayo 1.5's guided
        blend (1 − guidance_weight)·unguided_fn + guidance_weight·velocity_fn, and a reused step
        reuses the blend. The start is ``noise * temperature`` (the noise drawn here when None).
        Gradients flow if the caller enables them; wrap in ``torch.no_grad`` for inference.
        """
        n = num_steps or self.cfg.num_inference_steps
        if reuse is not None:
            reuse = list(reuse)
            if len(reuse) != n:
                raise ValueError(f"flow matching: reuse schedule has {len(reuse)} entries for {n} steps")
            if reuse and reuse[0]:
                raise ValueError("flow matching: step 0 has no previous velocity to reuse")
        if noise is None:
            noise = torch.randn(*shape, generator=generator, device=device, dtype=dtype)
        elif tuple(noise.shape) != tuple(shape):
            raise ValueError(f"flow matching: noise shape {tuple(noise.shape)} != {tuple(shape)}")
        x = noise * temperature if temperature != 1.0 else noise
        grid = self.time_grid(n, device=x.device)  # fp32 even for bf16 x, so t and dt stay exact-ish
        t_shape = (x.shape[0], *([1] * (x.dim() - 1)))
        v = None
        for i in range(n):
            if v is None or not (reuse is not None and reuse[i]):
                t = grid[i].expand(t_shape)
                v = velocity_fn(x, t)
                if unguided_fn is not None:
                    v = guided_velocity(v, unguided_fn(x, t), guidance_weight)
            if trace is not None:
                trace.append(v)
            x = x + (grid[i + 1] - grid[i]) * v
        return x


def guided_velocity(guided: torch.Tensor, unguided: torch.Tensor, weight: float) -> torch.Tensor:
    """Alpamayo 1.5's classifier-free-guidance blend (Guided Flows, eq. 6): (1 − w)·v_u + w·v_g."""
    return (1 - weight) * unguided + weight * guided


__all__ = ["FlowMatching", "VelocityFn", "guided_velocity"]
