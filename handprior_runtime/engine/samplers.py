"""Samplers: the pure functions every sampling loop is made of.

The reference loop :func:`sample` (one batch, one set of options) and the
engine's batched runner (``core.Runner``: many windows, each with its own
options, schedule entry and noise generator) are built from the same three:

- :func:`combine_guidance`: classifier-free guidance (paper eq. 9),
  ``x0 = x0_uncond + s (x0_cond - x0_uncond)`` over one 2B-row denoiser call
  (rows [:B] conditional, [B:] unconditional), ``s`` a scalar or one per row;
- :func:`noise_for`: which entries draw fresh noise, and from which generator;
- :func:`step`: x_t at schedule entry i -> the sample at entry i - 1.

Two sampler kinds share that step, so windows that use different samplers can
share one denoiser call:

- ``ddpm``: ancestral sampling with the x0-parameterised posterior (paper:
  50-step cosine DDPM). With fewer steps it runs on a respaced schedule.
- ``ddim``: deterministic (eta = 0) or stochastic DDIM on a respaced schedule;
  the few-step default of the runtime.

Options (kind, steps, guidance, eta) come from ``engine.options.SessionOptions``.
"""

from __future__ import annotations

import functools
from typing import Callable, Sequence

import torch

from handprior_runtime.core.constants import DIFFUSION_STEPS
from handprior_runtime.engine.options import SessionOptions
from handprior_runtime.model.diffusion import CosineSchedule

DenoiseFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]

def schedule_for(steps: int) -> CosineSchedule:
    """The training schedule respaced to ``steps`` entries (cached; read-only)."""
    return _respaced(steps)


def schedule_over(timesteps: Sequence[int]) -> CosineSchedule:
    """The training schedule respaced onto these model steps (a distilled student's
    entries, ascending; cached, read-only: the engine asks for it with every window)."""
    return _respaced(tuple(int(t) for t in timesteps))


@functools.lru_cache(maxsize=None)
def _respaced(entries: int | tuple[int, ...]) -> CosineSchedule:
    base = CosineSchedule(DIFFUSION_STEPS)
    if entries == DIFFUSION_STEPS:
        return base
    return base.respace(entries if isinstance(entries, int) else list(entries))


def _per_row(values: torch.Tensor | float, like: torch.Tensor) -> torch.Tensor:
    """A scalar, or one value per row of ``like`` shaped to broadcast over its other axes."""
    v = torch.as_tensor(values, dtype=like.dtype, device=like.device)
    return v.view(-1, *([1] * (like.dim() - 1))) if v.dim() else v


def combine_guidance(both: torch.Tensor, guidance: torch.Tensor | float) -> torch.Tensor:
    """(2B, ...) [conditional ; unconditional] x0 predictions -> (B, ...) guided ones.
    ``guidance``: the scale s, a scalar or a (B,) tensor (one per row)."""
    cond, uncond = both.chunk(2)
    return uncond + _per_row(guidance, cond) * (cond - uncond)


def is_stochastic(opts: SessionOptions) -> bool:
    """Whether the sampler draws fresh noise at each entry (DDPM always, DDIM when eta > 0)."""
    return opts.sampler == "ddpm" or opts.eta > 0


def noise_for(opts: SessionOptions, index: int, shape: tuple[int, ...], generator: torch.Generator | None) -> torch.Tensor:
    """The noise of the step from schedule entry ``index``: drawn on the CPU from
    ``generator`` (so results match across devices) where the sampler needs it,
    zeros where it does not (deterministic DDIM, or the final entry)."""
    if is_stochastic(opts) and index > 0:
        return torch.randn(shape, generator=generator)
    return torch.zeros(shape)


def step(opts: SessionOptions, schedule: CosineSchedule, x_t: torch.Tensor, i: torch.Tensor, x0_hat: torch.Tensor,
         noise: torch.Tensor) -> torch.Tensor:
    """x_t at schedule entry ``i`` (B,) -> the sample at entry i - 1 (or x0 when i == 0)."""
    if opts.sampler == "ddpm":
        return schedule.ddpm_step(x_t, i, x0_hat, noise)
    last = (i == 0).view(-1, *([1] * (x_t.dim() - 1)))
    # At the final entry DDIM's alpha_bar_prev is 1, so it returns x0_hat already.
    out = schedule.ddim_step(x_t, i, x0_hat, eta=opts.eta, noise=noise if opts.eta > 0 else None)
    return torch.where(last, x0_hat, out)


def guided(denoise: DenoiseFn, guidance: torch.Tensor | float) -> DenoiseFn:
    """Wrap a 2B-batch denoiser (rows [:B] conditional, [B:] unconditional) into a
    B-batch guided one (:func:`combine_guidance`)."""

    def fn(x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return combine_guidance(denoise(torch.cat([x_t, x_t]), torch.cat([t, t])), guidance)

    return fn


@torch.no_grad()
def sample(denoise: DenoiseFn, x_T: torch.Tensor, opts: SessionOptions, generator: torch.Generator | None = None,
           schedule: CosineSchedule | None = None) -> torch.Tensor:
    """Run a whole sampler from ``x_T`` (B, ...); ``denoise`` already guided if wanted
    (:func:`guided`). ``denoise`` is called with the *model* step (B,) long.
    ``schedule``: the one to run (default: the trained one respaced to ``opts.steps``)."""
    sched = schedule if schedule is not None else schedule_for(opts.steps)
    x = x_T
    B = x.shape[0]
    for k in reversed(range(sched.num_steps)):
        i = torch.full((B,), k, dtype=torch.long)
        x0 = denoise(x, sched.timesteps[i].to(x.device))
        x = step(opts, sched, x, i.to(x.device), x0, noise_for(opts, k, x.shape, generator).to(x))
    return x
