"""Samplers against a toy denoiser whose answer is known in closed form.

Data x0 ~ N(mu, sigma^2) per coordinate. The ideal x0 predictor is
E[x0 | x_t] = mu + sigma^2 sqrt(ab) / (ab sigma^2 + 1 - ab) (x_t - sqrt(ab) mu),
so a correct sampler must reproduce N(mu, sigma^2): the right mean, and the
right spread (a sampler that collapses to a static pose would shrink it).
"""

from __future__ import annotations

import pytest
import torch

from handprior_runtime.core.constants import DIFFUSION_STEPS
from handprior_runtime.engine import samplers
from handprior_runtime.engine.options import SessionOptions
from handprior_runtime.engine.session import SessionError
from handprior_runtime.model.diffusion import CosineSchedule

MU, SIGMA = 0.7, 0.3
BASE = CosineSchedule(DIFFUSION_STEPS)


def gaussian_denoiser(x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    ab = BASE.alpha_bar[t].view(-1, *([1] * (x_t.dim() - 1)))
    gain = SIGMA**2 * ab.sqrt() / (ab * SIGMA**2 + 1 - ab)
    return MU + gain * (x_t - ab.sqrt() * MU)


CASES = [
    SessionOptions(sampler="ddpm", steps=50, guidance=1.0),
    SessionOptions(sampler="ddpm", steps=10, guidance=1.0),
    SessionOptions(sampler="ddim", steps=8, guidance=1.0),
    SessionOptions(sampler="ddim", steps=4, guidance=1.0),
    SessionOptions(sampler="ddim", steps=8, guidance=1.0, eta=1.0),
]
# Discrete steps shrink the spread even with the ideal denoiser (each DDIM
# step's variance is a Cauchy-Schwarz lower bound of the true marginal's): the
# measured ratios are 0.91 (DDPM 50), 0.70, 0.76, 0.53 and 0.65. The bounds sit
# just below them, so a sampler that collapses further fails.
MIN_SPREAD = [0.86, 0.64, 0.70, 0.48, 0.60]


@pytest.mark.parametrize("opts,min_spread", list(zip(CASES, MIN_SPREAD)), ids=lambda o: getattr(o, "sampler", ""))
def test_sampler_reproduces_the_data_distribution(opts, min_spread):
    g = torch.Generator().manual_seed(0)
    x_T = torch.randn(4000, 8, generator=g)
    x = samplers.sample(gaussian_denoiser, x_T, opts, generator=g)
    assert abs(x.mean().item() - MU) < 0.02
    ratio = x.std().item() / SIGMA
    assert min_spread <= ratio <= 1.05


def test_ddim_is_deterministic_given_the_noise_and_ddpm_is_not():
    x_T = torch.randn(3, 5, generator=torch.Generator().manual_seed(1))
    a = samplers.sample(gaussian_denoiser, x_T, CASES[2], torch.Generator().manual_seed(2))
    b = samplers.sample(gaussian_denoiser, x_T, CASES[2], torch.Generator().manual_seed(3))
    torch.testing.assert_close(a, b)
    c = samplers.sample(gaussian_denoiser, x_T, CASES[0], torch.Generator().manual_seed(2))
    d = samplers.sample(gaussian_denoiser, x_T, CASES[0], torch.Generator().manual_seed(3))
    assert (c - d).abs().max() > 1e-3


def test_guidance_extrapolates_from_the_unconditional_branch():
    # cond branch predicts 1, uncond predicts 0: guided = s.
    def two_branch(x, t):
        B = x.shape[0] // 2
        return torch.cat([torch.ones_like(x[:B]), torch.zeros_like(x[B:])])

    out = samplers.guided(two_branch, torch.tensor([1.0, 2.5]))(torch.zeros(2, 3), torch.zeros(2, dtype=torch.long))
    torch.testing.assert_close(out, torch.tensor([[1.0] * 3, [2.5] * 3]))


@pytest.mark.parametrize("bad", [dict(sampler="euler"), dict(steps=0), dict(steps=51), dict(guidance=-1.0), dict(eta=2.0)])
def test_options_are_validated(bad):
    with pytest.raises(SessionError) as err:
        SessionOptions(**bad).validate()
    assert err.value.code == "bad_options" and next(iter(bad)) in err.value.message


def test_the_step_cap_is_the_callers_and_never_past_the_trained_schedule():
    SessionOptions(steps=DIFFUSION_STEPS).validate()
    with pytest.raises(SessionError, match=r"steps must be an integer in \[1, 10\]"):
        SessionOptions(steps=11).validate(max_steps=10)
    with pytest.raises(SessionError):
        SessionOptions(steps=DIFFUSION_STEPS + 1).validate(max_steps=1000)
