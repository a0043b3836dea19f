"""benchmarks/generator_calibration.py: which captured hands it correlates, and with what."""

from __future__ import annotations

import numpy as np
import pytest

from ..benchmark_modules import load


@pytest.fixture(scope="module")
def gc():
    return load("generator_calibration")


def test_only_moving_captured_hands_are_correlated_and_a_still_sample_counts_zero(gc):
    t = np.linspace(0.0, 4.0 * np.pi, 200)
    captured = {"left": 300.0 + 5.0 * np.sin(t), "right": 500.0 + 200.0 * np.sin(t)}  # left held (std 3.5 deg)
    generated = [
        {"left": np.sin(t), "right": 400.0 + 50.0 * np.sin(t)},  # follows the capture
        {"left": np.sin(t), "right": 400.0 - 50.0 * np.sin(t)},  # the other way
        {"left": np.sin(t), "right": np.full_like(t, 400.0)},  # held still
    ]
    corr = gc.flexion_correlations(captured, generated)
    assert list(corr) == ["right"]
    np.testing.assert_allclose(corr["right"], [1.0, -1.0, 0.0], atol=1e-9)


def test_bad_arguments_are_one_line_errors(gc, tmp_path, capsys):
    assert gc.main(["--captured", str(tmp_path), "--seeds", "0"]) == 2
    assert "--seeds must be at least 1" in capsys.readouterr().err
    assert gc.main(["--captured", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("generator_calibration: error:") and err.count("\n") == 1
