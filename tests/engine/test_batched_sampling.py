"""The batched engine (scheduler + runner over a backend) samples the right
distribution, with a toy backend whose denoiser is known in closed form.

Given condition c the data is x0 ~ N(mu_c, SIGMA^2) per coordinate, and
unconditionally N(MU_NULL, SIGMA^2). The toy backend encodes a window's body into
mu_c (the body's mean value) and denoises with the exact posterior mean
E[x0 | x_t] = (1 - g sqrt(ab)) mu + g x_t, g = SIGMA^2 sqrt(ab) / (ab SIGMA^2 + 1 - ab).
That is linear in mu, so classifier-free guidance with scale s is the exact
denoiser of N(MU_NULL + s (mu_c - MU_NULL), SIGMA^2): the engine must reproduce
that mean, and the spread the reference sampler reaches (tests/engine/test_samplers.py),
for every sampler, while windows with different options share denoiser calls.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from handprior_runtime.core.constants import DIFFUSION_STEPS, HAND_DIM, NUM_BODY_JOINTS, BODY_FEAT_DIM, WINDOW_FRAMES
from handprior_runtime.engine import samplers
from handprior_runtime.engine.core import BatchEngine, EngineConfig, _window_seed
from handprior_runtime.engine.options import SessionOptions
from handprior_runtime.engine.session import WindowRequest
from handprior_runtime.model.diffusion import CosineSchedule

SIGMA, MU_NULL = 0.3, 0.1
BASE = CosineSchedule(DIFFUSION_STEPS)


def posterior_mean(x_t: torch.Tensor, t: torch.Tensor, mu: torch.Tensor) -> torch.Tensor:
    ab = BASE.alpha_bar[t].view(-1, *([1] * (x_t.dim() - 1))).to(x_t.dtype)
    gain = SIGMA**2 * ab.sqrt() / (ab * SIGMA**2 + 1 - ab)
    mu = mu.view(-1, *([1] * (x_t.dim() - 1)))
    return mu + gain * (x_t - ab.sqrt() * mu)


class GaussianBackend:
    """A condition is a (B,) tensor of means; the null condition's mean is MU_NULL."""

    name = "gaussian"
    device = torch.device("cpu")

    def __init__(self) -> None:
        self.calls: list[int] = []  # rows per denoiser call

    def encode(self, body: np.ndarray, history: np.ndarray, has_history: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(body.reshape(len(body), -1).mean(axis=1).astype(np.float32))

    def batch(self, rows, nulls: int) -> torch.Tensor:
        return torch.cat([torch.stack([cond[k] for cond, k in rows]), torch.full((nulls,), MU_NULL)])

    def denoise(self, x_t: torch.Tensor, t: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        self.calls.append(len(x_t))
        return posterior_mean(x_t, t, cond)


# (options, lowest spread ratio): the reference sampler's measured bounds.
CASES = [
    (SessionOptions(sampler="ddpm", steps=50, guidance=1.0, seed=1), 0.86),
    (SessionOptions(sampler="ddpm", steps=10, guidance=1.5, seed=2), 0.64),
    (SessionOptions(sampler="ddim", steps=8, guidance=1.5, seed=3), 0.70),
    (SessionOptions(sampler="ddim", steps=4, guidance=2.5, seed=4), 0.48),
    (SessionOptions(sampler="ddim", steps=8, guidance=0.0, eta=1.0, seed=5), 0.60),
]
MEANS = (0.7, -0.4)  # two conditions per case
WINDOWS = 2  # windows per case and condition: 2 x 45 x 192 samples each


def _body(mu: float) -> np.ndarray:
    return np.full((WINDOW_FRAMES, NUM_BODY_JOINTS, BODY_FEAT_DIM), mu, np.float32)


@pytest.fixture(scope="module")
def sampled():
    """Every window of every case submitted at once, so they share batches."""
    backend = GaussianBackend()
    engine = BatchEngine(backend, EngineConfig(max_batch=64, max_wait_ms=0.0))
    out: dict[tuple[int, float], list[np.ndarray]] = {}
    for c, (opts, _) in enumerate(CASES):
        for mu in MEANS:
            for w in range(WINDOWS):
                def done(req: WindowRequest, hands: np.ndarray, key=(c, mu)) -> None:
                    out.setdefault(key, []).append(hands)
                engine.submit(WindowRequest(opts, _body(mu), None, WINDOW_FRAMES, w, done))
    engine.run_until_idle()
    return out, backend


@pytest.mark.parametrize("case", range(len(CASES)), ids=[f"{o.sampler}{o.steps}-s{o.guidance:g}" for o, _ in CASES])
def test_batched_engine_reproduces_the_guided_distribution(sampled, case):
    out, _ = sampled
    opts, min_spread = CASES[case]
    for mu in MEANS:
        x = np.stack(out[(case, mu)])
        assert x.shape == (WINDOWS, WINDOW_FRAMES, 32, 6)
        expected = MU_NULL + opts.guidance * (mu - MU_NULL)
        assert abs(x.mean() - expected) < 0.02, (mu, x.mean(), expected)
        assert min_spread <= x.std() / SIGMA <= 1.05


def test_windows_with_different_options_shared_denoiser_calls(sampled):
    out, backend = sampled
    windows = len(CASES) * len(MEANS) * WINDOWS
    assert sum(len(v) for v in out.values()) == windows
    assert max(backend.calls) == 2 * windows  # one call carried every window (and its null rows)
    assert len(backend.calls) == max(o.steps for o, _ in CASES)


def test_a_batched_window_is_the_reference_sampler_on_the_same_noise():
    """Same initial noise and generator: the runner's batched steps and
    ``samplers.sample`` agree, whatever shares the batch."""
    backend = GaussianBackend()
    engine = BatchEngine(backend, EngineConfig(max_wait_ms=0.0))
    got: dict[int, np.ndarray] = {}
    for k, (opts, _) in enumerate(CASES):
        engine.submit(WindowRequest(opts, _body(0.5), None, WINDOW_FRAMES, 7,
                                    lambda req, hands, k=k: got.__setitem__(k, hands)))
    engine.run_until_idle()
    for k, (opts, _) in enumerate(CASES):
        gen = torch.Generator().manual_seed(_window_seed(opts.seed, 7))
        x_T = torch.randn((1, WINDOW_FRAMES, HAND_DIM), generator=gen)
        cond = torch.full((2,), 0.5)
        cond[1] = MU_NULL
        ref = samplers.sample(samplers.guided(lambda x, t: posterior_mean(x, t, cond), opts.guidance), x_T, opts, gen)
        np.testing.assert_allclose(got[k].reshape(ref.shape), ref.numpy(), atol=1e-5)
