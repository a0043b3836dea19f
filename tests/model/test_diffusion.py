"""Cosine schedule and the minimal DDPM sampler (diffusion.py)."""

from __future__ import annotations

import math

import pytest
import torch

from handprior_runtime.engine import samplers
from handprior_runtime.model.diffusion import CosineSchedule
from handprior_runtime.model.training import _ddpm_samples


def ddpm_sample(denoise, shape, schedule, generator, cfg_scale=1.0):
    """Training validation's full DDPM (built on the engine's sampler functions)."""
    return _ddpm_samples(denoise, shape, schedule, generator, cfg_scale, "cpu")


def test_cosine_schedule_values():
    s = CosineSchedule(50)
    assert len(s) == 50 and s.betas.shape == (50,)
    assert s.betas.dtype == torch.float32
    assert (s.betas > 0).all() and (s.betas <= 0.999).all()
    assert s.betas[-1] == pytest.approx(0.999)
    assert torch.allclose(s.alphas, 1 - s.betas)
    assert torch.allclose(s.alpha_bar, torch.cumprod(s.alphas.double(), 0).float(), rtol=1e-5)
    assert (s.alpha_bar[1:] < s.alpha_bar[:-1]).all()
    assert s.alpha_bar[0] > 0.99 and s.alpha_bar[-1] < 1e-5
    # Nichol & Dhariwal: alpha_bar(t) = f(t)/f(0), f(t) = cos^2(((t/T)+s)/(1+s) pi/2), here at t+1
    f = lambda u: math.cos((u / 50 + 0.008) / 1.008 * math.pi / 2) ** 2  # noqa: E731
    assert s.alpha_bar[24].item() == pytest.approx(f(25) / f(0), rel=1e-5)
    assert torch.equal(s.timesteps, torch.arange(50))


def test_q_sample_and_posterior():
    s = CosineSchedule(50)
    g = torch.Generator().manual_seed(0)
    x0 = torch.randn(4, 45, 192, generator=g)
    noise = torch.randn(4, 45, 192, generator=g)
    t = torch.tensor([0, 10, 30, 49])
    xt = s.q_sample(x0, t, noise)
    for i in range(4):
        ab = s.alpha_bar[t[i]]
        assert torch.allclose(xt[i], ab.sqrt() * x0[i] + (1 - ab).sqrt() * noise[i], atol=1e-6)
    # A noise-free x_t = sqrt(ab_t) x0 has posterior mean sqrt(ab_{t-1}) x0.
    mean, var, logvar = s.posterior_mean_variance(x0, s.q_sample(x0, t, torch.zeros_like(x0)), t)
    assert torch.allclose(mean, s.alpha_bar_prev[t].sqrt()[:, None, None] * x0, atol=1e-5)
    expected = s.betas * (1 - s.alpha_bar_prev) / (1 - s.alpha_bar)
    assert torch.allclose(var.flatten(), expected[t], atol=1e-7)
    assert var[0].item() == 0 and torch.isfinite(logvar).all()
    assert torch.allclose(s.predict_eps(xt, t, x0), noise, atol=1e-3)


def test_respacing():
    s = CosineSchedule(50)
    ts = s.ddim_timesteps(8)
    assert ts.tolist()[0] == 0 and ts.tolist()[-1] == 49 and len(ts) == 8
    assert (ts[1:] > ts[:-1]).all()
    r = s.respace(8)
    assert torch.equal(r.timesteps, ts) and r.num_steps == 8
    assert torch.allclose(r.alpha_bar, s.alpha_bar[ts], rtol=1e-5)
    full = s.respace(list(range(50)))
    assert torch.allclose(full.alpha_bar, s.alpha_bar, rtol=1e-5)
    assert torch.allclose(full.posterior_mean_coef_x0, s.posterior_mean_coef_x0, rtol=1e-4)
    assert s.ddim_timesteps(1).tolist() == [49]
    with pytest.raises(ValueError):
        s.ddim_timesteps(51)
    # nested respacing keeps the model's step indices
    assert torch.equal(r.respace([0, 7]).timesteps, ts[[0, 7]])


def test_ddpm_sample_with_oracle_and_cfg():
    s = CosineSchedule(50)
    target = torch.randn(2, 45, 192, generator=torch.Generator().manual_seed(1))
    calls = []

    def oracle(x, t):
        calls.append((x.shape[0], t.clone()))
        return target.repeat(x.shape[0] // 2, 1, 1)

    out = ddpm_sample(oracle, (2, 45, 192), s, torch.Generator().manual_seed(0))
    assert torch.allclose(out, target, atol=1e-5)
    assert len(calls) == 50 and calls[0][1].tolist() == [49, 49] and calls[-1][1].tolist() == [0, 0]
    # reproducible
    a = ddpm_sample(lambda x, t: x * 0.5, (2, 3), s, torch.Generator().manual_seed(3))
    b = ddpm_sample(lambda x, t: x * 0.5, (2, 3), s, torch.Generator().manual_seed(3))
    assert torch.equal(a, b)
    # CFG: one call per step with batch 2B, [cond ; uncond]
    cond_x0, uncond_x0 = torch.full((2, 4), 1.0), torch.full((2, 4), -1.0)
    sizes = []

    def guided(x, t):
        sizes.append(x.shape[0])
        return torch.cat([cond_x0, uncond_x0])

    out = ddpm_sample(guided, (2, 4), s, torch.Generator().manual_seed(0), cfg_scale=2.5)
    assert set(sizes) == {4} and len(sizes) == 50
    assert torch.allclose(out, torch.full((2, 4), -1.0 + 2.5 * 2.0), atol=1e-4)
    assert torch.equal(samplers.combine_guidance(torch.cat([cond_x0, uncond_x0]), 1.0), cond_x0)


def test_ddim_and_respaced_ddpm_with_oracle():
    s = CosineSchedule(50)
    target = torch.randn(3, 5)
    r = s.respace(8)
    x = torch.randn(3, 5)
    for i in reversed(range(r.num_steps)):
        x = r.ddim_step(x, torch.full((3,), i), target)
    assert torch.allclose(x, target, atol=1e-5)
    out = ddpm_sample(lambda x, t: target, (3, 5), r, torch.Generator().manual_seed(0))
    assert torch.allclose(out, target, atol=1e-5)
