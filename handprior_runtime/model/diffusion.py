"""Cosine noise schedule (Nichol & Dhariwal 2021) and x0-parameterised DDPM.

Indexing: step ``t`` in ``[0, T)``; ``alpha_bar[t]`` is the signal level of x_t,
``t = 0`` the least noisy, ``t = T - 1`` (nearly) pure noise. The model
predicts ``x0`` directly (paper 3.2). Everything here is pure: tensors in,
tensors out; the schedule tensors are float32 on the device they are moved to.

Every sampler (DDPM, DDIM, guidance) lives in ``engine/samplers.py``; what they need from
here is :meth:`CosineSchedule.respace` (a schedule over a subset of the steps,
with betas recomputed from ``alpha_bar`` so DDPM works on it too) and
:meth:`CosineSchedule.ddim_timesteps`.
"""

from __future__ import annotations

import math
from typing import Sequence

import torch


def _broadcast(coef: torch.Tensor, t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """coef[t] shaped (B, 1, ..., 1) to broadcast against ``like`` (B, ...)."""
    out = coef.to(like.device)[t.to(like.device)].to(like.dtype)
    return out.view(-1, *([1] * (like.dim() - 1)))


class CosineSchedule:
    """Cosine schedule over ``num_steps`` steps.

    Attributes (all (T,) float32): ``betas``, ``alphas``, ``alpha_bar``,
    ``alpha_bar_prev``, ``sqrt_alpha_bar``, ``sqrt_one_minus_alpha_bar``,
    ``posterior_variance``, ``posterior_log_variance`` (clipped at t=0),
    ``posterior_mean_coef_x0``, ``posterior_mean_coef_xt``; and ``timesteps``
    (T,) long: the model's step index of each entry (``arange(T)`` here, a
    subset for a respaced schedule).
    """

    def __init__(self, num_steps: int = 50, s: float = 0.008, max_beta: float = 0.999, *, alpha_bar=None, timesteps=None):
        if alpha_bar is None:
            if num_steps < 1:
                raise ValueError("num_steps must be >= 1")

            def f(u: torch.Tensor) -> torch.Tensor:
                return torch.cos((u / num_steps + s) / (1 + s) * math.pi / 2) ** 2

            u = torch.arange(num_steps + 1, dtype=torch.float64)
            ab = f(u) / f(torch.zeros((), dtype=torch.float64))
            betas = torch.clamp(1 - ab[1:] / ab[:-1], max=max_beta)
            timesteps = torch.arange(num_steps)
        else:
            # Respaced: betas from the kept alpha_bar values (Nichol & Dhariwal, sec. 4),
            # unclipped so that alpha_bar matches the trained noise levels exactly.
            ab = torch.cat([torch.ones(1, dtype=torch.float64), alpha_bar.to(torch.float64)])
            betas = 1 - ab[1:] / ab[:-1]
            timesteps = torch.as_tensor(timesteps, dtype=torch.long)
        self.num_steps = int(betas.numel())
        alphas = 1 - betas
        alpha_bar = torch.cumprod(alphas, 0)
        alpha_bar_prev = torch.cat([torch.ones(1, dtype=torch.float64), alpha_bar[:-1]])
        post_var = betas * (1 - alpha_bar_prev) / (1 - alpha_bar)
        f32 = lambda x: x.to(torch.float32)  # noqa: E731
        self.betas = f32(betas)
        self.alphas = f32(alphas)
        self.alpha_bar = f32(alpha_bar)
        self.alpha_bar_prev = f32(alpha_bar_prev)
        self.sqrt_alpha_bar = f32(alpha_bar.sqrt())
        self.sqrt_one_minus_alpha_bar = f32((1 - alpha_bar).sqrt())
        self.posterior_variance = f32(post_var)
        # log variance clipped: the variance is 0 at t=0.
        if self.num_steps > 1:
            post_var_clipped = torch.cat([post_var[1:2], post_var[1:]])
        else:
            post_var_clipped = post_var.clamp(min=1e-20)
        self.posterior_log_variance = f32(torch.log(post_var_clipped))
        self.posterior_mean_coef_x0 = f32(betas * alpha_bar_prev.sqrt() / (1 - alpha_bar))
        self.posterior_mean_coef_xt = f32((1 - alpha_bar_prev) * alphas.sqrt() / (1 - alpha_bar))
        self.timesteps = timesteps

    def __len__(self) -> int:
        return self.num_steps

    # ---- forward process

    def q_sample(self, x0: torch.Tensor, t: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """x_t = sqrt(alpha_bar_t) x0 + sqrt(1 - alpha_bar_t) noise; t (B,) long."""
        return _broadcast(self.sqrt_alpha_bar, t, x0) * x0 + _broadcast(self.sqrt_one_minus_alpha_bar, t, x0) * noise

    # ---- reverse process (x0 parameterisation)

    def posterior_mean_variance(self, x0: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor):
        """Mean, variance and log variance of q(x_{t-1} | x_t, x0)."""
        mean = _broadcast(self.posterior_mean_coef_x0, t, x_t) * x0 + _broadcast(self.posterior_mean_coef_xt, t, x_t) * x_t
        return mean, _broadcast(self.posterior_variance, t, x_t), _broadcast(self.posterior_log_variance, t, x_t)

    def predict_eps(self, x_t: torch.Tensor, t: torch.Tensor, x0: torch.Tensor) -> torch.Tensor:
        """The noise implied by an x0 prediction: (x_t - sqrt(ab) x0) / sqrt(1 - ab)."""
        return (x_t - _broadcast(self.sqrt_alpha_bar, t, x_t) * x0) / _broadcast(self.sqrt_one_minus_alpha_bar, t, x_t)

    def ddpm_step(self, x_t, t, x0_hat, noise):
        """x_{t-1} ~ q(x_{t-1} | x_t, x0_hat); no noise where t == 0. ``t`` indexes this schedule."""
        mean, _, logvar = self.posterior_mean_variance(x0_hat, x_t, t)
        nonzero = (t != 0).to(x_t.dtype).view(-1, *([1] * (x_t.dim() - 1))).to(x_t.device)
        return mean + nonzero * torch.exp(0.5 * logvar) * noise

    def ddim_step(self, x_t, t, x0_hat, eta: float = 0.0, noise=None):
        """DDIM update from entry t to entry t-1 of this schedule (use a respaced one for few steps)."""
        ab = _broadcast(self.alpha_bar, t, x_t)
        ab_prev = _broadcast(self.alpha_bar_prev, t, x_t)
        eps = (x_t - ab.sqrt() * x0_hat) / (1 - ab).sqrt()
        sigma = eta * ((1 - ab_prev) / (1 - ab) * (1 - ab / ab_prev)).clamp(min=0).sqrt()
        x = ab_prev.sqrt() * x0_hat + (1 - ab_prev - sigma**2).clamp(min=0).sqrt() * eps
        if eta > 0:
            if noise is None:
                raise ValueError("ddim_step with eta > 0 needs noise")
            x = x + sigma * noise
        return x

    # ---- respacing

    def ddim_timesteps(self, num_sample_steps: int) -> torch.Tensor:
        """``num_sample_steps`` evenly spaced model steps, ascending, always including 0 and T-1."""
        if not 1 <= num_sample_steps <= self.num_steps:
            raise ValueError(f"num_sample_steps must be in [1, {self.num_steps}]")
        if num_sample_steps == 1:
            return torch.tensor([self.num_steps - 1])
        return torch.linspace(0, self.num_steps - 1, num_sample_steps, dtype=torch.float64).round().long().unique()

    def respace(self, use_timesteps: Sequence[int] | torch.Tensor | int) -> "CosineSchedule":
        """A schedule over a subset of this one's steps (an int: that many, evenly
        spaced). Entry i of the result is model step ``result.timesteps[i]``: call
        the model with ``result.timesteps[i]`` and step the sampler with index i."""
        if isinstance(use_timesteps, int):
            use_timesteps = self.ddim_timesteps(use_timesteps)
        ts = torch.as_tensor(use_timesteps, dtype=torch.long).unique()  # sorted ascending
        if ts.numel() == 0 or ts.min() < 0 or ts.max() >= self.num_steps:
            raise ValueError("respaced timesteps must lie in [0, T)")
        model_ts = self.timesteps[ts]
        return CosineSchedule(alpha_bar=self.alpha_bar.to(torch.float64)[ts], timesteps=model_ts)

    def to(self, device) -> "CosineSchedule":
        for k, v in list(vars(self).items()):
            if isinstance(v, torch.Tensor):
                setattr(self, k, v.to(device))
        return self

