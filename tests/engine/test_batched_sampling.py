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
    # One call carried every window, and a null row for each guided at s != 1 (guidance 1 needs none).
    guided = sum(o.guidance != 1.0 for o, _ in CASES) * len(MEANS) * WINDOWS
    assert max(backend.calls) == windows + guided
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


class HistoryBackend(GaussianBackend):
    """As GaussianBackend, and a window given its history has the history's mean added to
    its own: the cold start (no history) keeps the body's alone."""

    def encode(self, body: np.ndarray, history: np.ndarray, has_history: np.ndarray) -> torch.Tensor:
        shift = np.where(has_history, history.reshape(len(history), -1).mean(axis=1), 0.0)
        return super().encode(body, history, has_history) + torch.from_numpy(shift.astype(np.float32))


HISTORY_MEAN = 0.6  # what a history adds to its window's mean


@pytest.mark.parametrize("opts", [SessionOptions(sampler="ddim", steps=8, guidance=1.5, seed=11),
                                  SessionOptions(sampler="ddpm", steps=10, guidance=1.0, seed=12)],
                         ids=["ddim8-s1.5", "ddpm10-s1"])
def test_history_weight_samples_between_the_cold_start_and_the_history(opts):
    """The posterior means are linear in the condition's mean, so mixing the two predictions
    as c + w (h - c) at every step is the exact sampler of the mixed mean: with the cold
    start's mean mu_c and the history's mu_h, MU_NULL + s (mu_c + w (mu_h - mu_c) - MU_NULL)."""
    from dataclasses import replace

    backend = HistoryBackend()
    engine = BatchEngine(backend, EngineConfig(max_batch=64, max_wait_ms=0.0))
    history = np.full((10, 32, 6), HISTORY_MEAN, np.float32)
    weights = (0.0, 0.5, 1.0, 1.5)
    out: dict[float, list[np.ndarray]] = {}
    for w in weights:
        for k in range(WINDOWS):
            engine.submit(WindowRequest(replace(opts, history_weight=w), _body(0.2), history, WINDOW_FRAMES, k,
                                        lambda req, hands, w=w: out.setdefault(w, []).append(hands)))
    engine.run_until_idle()
    for w in weights:
        mixed = 0.2 + w * HISTORY_MEAN
        expected = MU_NULL + opts.guidance * (mixed - MU_NULL)
        assert abs(np.stack(out[w]).mean() - expected) < 0.02, (w, np.stack(out[w]).mean(), expected)
    # Each step is one call for every window and one more for the cold starts of those that mix
    # (weight 1 does not), each row with its null row where the guidance is not 1.
    windows, mixing = len(weights) * WINDOWS, (len(weights) - 1) * WINDOWS
    rows = 2 if opts.guidance != 1.0 else 1
    assert backend.calls == [rows * windows, rows * mixing] * opts.steps


def test_history_weight_needs_a_history_and_costs_nothing_at_one():
    """A cold start has no history to weigh, and weight 1 is the paper's sampler: neither
    adds denoiser rows, and both give the hands they gave before the option existed."""
    from dataclasses import replace

    opts = SessionOptions(sampler="ddim", steps=4, guidance=1.5, seed=13)
    got = {}
    for name, weight, history in (("plain", 1.0, np.full((10, 32, 6), 0.3, np.float32)),
                                  ("cold", 0.5, None), ("cold-plain", 1.0, None)):
        backend = HistoryBackend()
        engine = BatchEngine(backend, EngineConfig(max_wait_ms=0.0))
        engine.submit(WindowRequest(replace(opts, history_weight=weight), _body(0.2), history, WINDOW_FRAMES, 3,
                                    lambda req, hands, name=name: got.__setitem__(name, hands)))
        engine.run_until_idle()
        assert backend.calls == [2] * opts.steps, name
    np.testing.assert_array_equal(got["cold"], got["cold-plain"])
    assert not np.array_equal(got["plain"], got["cold"])  # the history did count
