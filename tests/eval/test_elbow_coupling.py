"""benchmarks/elbow_coupling.py: the elbow's bend from joint positions (eval/hand_stats.py), a hand's
flexion from its state, and the slopes that compare them."""

from __future__ import annotations

import numpy as np
import pytest

from handprior_runtime.core import rotations as rot
from handprior_runtime.core.skeleton import BODY_JOINTS

from ..benchmark_modules import load


@pytest.fixture(scope="module")
def ec():
    return load("elbow_coupling")


def test_the_elbow_bend_is_the_angle_between_upper_arm_and_forearm():
    from handprior_runtime.eval.hand_stats import elbow_bend_deg

    pos = np.zeros((3, 22, 3))
    s, e, w = (BODY_JOINTS.index(f"left_{n}") for n in ("shoulder", "elbow", "wrist"))
    pos[:, s], pos[:, e] = [0, 0, 0], [30, 0, 0]
    pos[0, w], pos[1, w], pos[2, w] = [55, 0, 0], [30, 25, 0], [30 - 25 / 2**0.5, 25 / 2**0.5, 0]
    np.testing.assert_allclose(elbow_bend_deg(pos, "left"), [0.0, 90.0, 135.0], atol=1e-6)
    # Any leading axes, as the benchmark's (windows, frames).
    np.testing.assert_allclose(elbow_bend_deg(pos[None], "left"), [[0.0, 90.0, 135.0]], atol=1e-6)


def test_a_hand_flexion_counts_its_own_fingers_only(ec):
    hands = np.tile(rot.matrix_to_r6d(np.eye(3))[None, None, None], (1, 2, 32, 1))
    bent = rot.matrix_to_r6d(rot.axis_angle_to_matrix(np.array([np.radians(10.0), 0.0, 0.0])))
    hands[0, 1, ec.FINGERS["right"]] = bent
    hands[0, :, 0] = bent  # the left wrist is not a finger
    np.testing.assert_allclose(ec.flexion(hands, "left"), [[0.0, 0.0]], atol=1e-6)
    np.testing.assert_allclose(ec.flexion(hands, "right"), [[0.0, 150.0]], atol=1e-4)


def test_the_slopes_between_and_within_windows_are_measured_apart(ec):
    rng = np.random.default_rng(0)
    level = rng.uniform(20, 120, size=(200, 1))
    sway = rng.normal(0, 10, size=(200, 45))
    bend = level + sway
    flex = 3.0 * level + 0.5 * sway  # 3 deg per deg across windows, 0.5 within one
    c = ec.coupling(bend, flex)
    assert c["between_slope"] == pytest.approx(3.0, abs=0.15)
    assert c["within_slope"] == pytest.approx(0.5, abs=1e-6)
    assert c["within_corr"] == pytest.approx(1.0, abs=1e-6)


def test_a_student_is_sampled_by_its_own_pass_and_a_prior_by_ddim_8(ec, tiny_checkpoint):
    import torch

    from handprior_runtime.model import distillation as ds

    prior, _ = ds.load_teacher(tiny_checkpoint, 8, torch.device("cpu"))
    m = prior.model
    g = torch.Generator().manual_seed(0)
    batch = {"body": torch.randn(2, m.L, 22, 12, generator=g), "hands": torch.zeros(2, m.L, 192),
             "history": torch.randn(2, m.P, 192, generator=g) * 0.3}
    # A new student is its teacher's conditional branch, so at guidance 1 its one
    # pass from the noise is the prior's x0 from it at the top entry, not DDIM 8's.
    student = ds.Teacher(ds.make_student(m).eval(), ds.student_timesteps(prior.timesteps, 1), prior.checksum, "")
    got = {name: ec.samples(t, batch, 1.0, seed=0) for name, t in (("prior", prior), ("student", student))}
    for out in got.values():
        assert set(out) == {"with history", "cold start"}
        assert all(x.shape == (2, m.L, 32, 6) and np.isfinite(x).all() for x in out.values())
    assert not np.allclose(got["prior"]["with history"], got["student"]["with history"])
    with torch.no_grad():
        cond = m.encode_condition(batch["body"], batch["history"], keep_history=torch.full((2,), True))
        x_T = torch.randn(2, m.L, 192, generator=torch.Generator().manual_seed(1))
        one = m.denoise(x_T, torch.full((2,), student.timesteps[0]), cond)
    np.testing.assert_allclose(got["student"]["with history"], one.numpy().reshape(2, m.L, 32, 6), atol=1e-5)
