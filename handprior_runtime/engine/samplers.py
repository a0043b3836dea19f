"""Samplers: pure functions over a ``denoise(x_t, t) -> x0_hat`` callable.

Two kinds share one signature and one step function, so the batched scheduler
can advance windows that use different samplers in the same denoiser call:

- ``ddpm``: ancestral sampling with the x0-parameterised posterior (paper:
  50-step cosine DDPM). With fewer steps it runs on a respaced schedule.
- ``ddim``: deterministic (eta = 0) or stochastic DDIM on a respaced schedule;
  the few-step default of the runtime.

Classifier-free guidance (paper eq. 9): ``x = x_uncond + s (x_cond - x_uncond)``
with both branches in one batched call of size 2B (see :func:`guided`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch

from handprior_runtime.model.diffusion import CosineSchedule

TRAIN_STEPS = 50  # the schedule the prior is trained with (paper sec. 3.4)
DEFAULT_STEPS = 8  # chosen by measurement (README "quality against speed")
DEFAULT_GUIDANCE = 1.5

DenoiseFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class SamplerOptions:
    kind: str = "ddim"  # "ddim" or "ddpm"
    steps: int = DEFAULT_STEPS  # denoiser calls per window, 1..50
    guidance: float = DEFAULT_GUIDANCE  # CFG scale s; 1 disables guidance (one branch)
    eta: float = 0.0  # DDIM stochasticity; 0 = deterministic given the initial noise

    def validate(self) -> None:
        if self.kind not in ("ddim", "ddpm"):
            raise ValueError(f"sampler must be 'ddim' or 'ddpm', got {self.kind!r}")
        if not 1 <= int(self.steps) <= TRAIN_STEPS:
            raise ValueError(f"steps must be in [1, {TRAIN_STEPS}], got {self.steps}")
        if not (0.0 <= float(self.guidance) <= 20.0):
            raise ValueError(f"guidance must be in [0, 20], got {self.guidance}")
        if not (0.0 <= float(self.eta) <= 1.0):
            raise ValueError(f"eta must be in [0, 1], got {self.eta}")


_SCHEDULES: dict[int, CosineSchedule] = {}


def schedule_for(steps: int) -> CosineSchedule:
    """The training schedule respaced to ``steps`` entries (cached; read-only)."""
    if steps not in _SCHEDULES:
        base = CosineSchedule(TRAIN_STEPS)
        _SCHEDULES[steps] = base if steps == TRAIN_STEPS else base.respace(steps)
    return _SCHEDULES[steps]


def step(opts: SamplerOptions, schedule: CosineSchedule, x_t: torch.Tensor, i: torch.Tensor, x0_hat: torch.Tensor,
         noise: torch.Tensor) -> torch.Tensor:
    """x_t at schedule entry ``i`` (B,) -> the sample at entry i - 1 (or x0 when i == 0)."""
    if opts.kind == "ddpm":
        return schedule.ddpm_step(x_t, i, x0_hat, noise)
    last = (i == 0).view(-1, *([1] * (x_t.dim() - 1)))
    # At the final entry DDIM's alpha_bar_prev is 1, so it returns x0_hat already.
    out = schedule.ddim_step(x_t, i, x0_hat, eta=opts.eta, noise=noise if opts.eta > 0 else None)
    return torch.where(last, x0_hat, out)


def guided(denoise: DenoiseFn, guidance: torch.Tensor | float) -> DenoiseFn:
    """Wrap a 2B-batch denoiser (rows [:B] conditional, [B:] unconditional) into a
    B-batch guided one. ``guidance`` is a scalar or a (B,) tensor of scales."""

    def fn(x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        both = denoise(torch.cat([x_t, x_t]), torch.cat([t, t]))
        cond, uncond = both.chunk(2)
        s = torch.as_tensor(guidance, dtype=x_t.dtype, device=x_t.device)
        s = s.view(-1, *([1] * (x_t.dim() - 1))) if s.dim() else s
        return uncond + s * (cond - uncond)

    return fn


@torch.no_grad()
def sample(denoise: DenoiseFn, x_T: torch.Tensor, opts: SamplerOptions, generator: torch.Generator | None = None) -> torch.Tensor:
    """Run a whole sampler from ``x_T`` (B, ...); ``denoise`` already guided if wanted.

    ``denoise`` is called with the *model* step (B,) long. Per-step noise is drawn
    from ``generator`` on the CPU so results match across devices.
    """
    sched = schedule_for(opts.steps)
    x = x_T
    B = x.shape[0]
    for k in reversed(range(sched.num_steps)):
        i = torch.full((B,), k, dtype=torch.long)
        x0 = denoise(x, sched.timesteps[i].to(x.device))
        needs_noise = k > 0 and (opts.kind == "ddpm" or opts.eta > 0)
        noise = torch.randn(x.shape, generator=generator).to(x) if needs_noise else torch.zeros_like(x)
        x = step(opts, sched, x, i.to(x.device), x0, noise)
    return x
