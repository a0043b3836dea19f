"""benchmarks/history_coupling.py: a history's fingers swapped, its wrists kept; one-line errors."""

from __future__ import annotations

import pytest
import torch

from handprior_runtime.data.dataset import make_synthetic_dataset

from ..benchmark_modules import load


@pytest.fixture(scope="module")
def hc():
    return load("history_coupling")


def test_the_fingers_are_swapped_and_the_wrists_kept(hc):
    history = torch.randn(3, 10, 192)
    pose = torch.randn(10, 192)
    out = hc.with_history_fingers(history, pose).unflatten(-1, (-1, 6))
    h, p = history.unflatten(-1, (-1, 6)), pose.unflatten(-1, (-1, 6))
    assert torch.equal(out[:, :, hc.WRISTS], h[:, :, hc.WRISTS])
    assert torch.equal(out[:, :, hc.FINGERS], p[None, :, hc.FINGERS].expand(3, -1, -1, -1))
    assert len(hc.WRISTS) + len(hc.FINGERS) == 32


def test_a_real_model_on_a_real_build_gives_its_figures(hc, tiny_checkpoint, tmp_path, capsys):
    data = make_synthetic_dataset(tmp_path / "d", num_frames=300, seed=0)
    assert hc.main(["--model", str(tiny_checkpoint), "--data", str(data), "--windows", "4"]) == 0
    out = capsys.readouterr().out
    assert "wrists move" in out and "between two noise draws" in out
    r = hc.coupling(str(tiny_checkpoint), str(data), 4, 0)
    assert r["wrist_history_deg"] > 0 and r["wrist_noise_deg"] > 0  # random weights: both move the wrist
    assert r["history_fist_deg"] >= r["history_open_deg"]


def test_bad_arguments_are_one_line_errors(hc, tiny_checkpoint, tmp_path, capsys):
    assert hc.main(["--model", str(tiny_checkpoint), "--data", str(tmp_path), "--windows", "0"]) == 2
    assert "--windows must be at least 1" in capsys.readouterr().err
    assert hc.main(["--model", str(tmp_path / "none"), "--data", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("history_coupling: error:") and err.count("\n") == 1
