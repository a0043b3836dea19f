"""benchmarks/history_feedback.py: the history a window gets in each mode, and the
report's captured row read through the clip's own rig."""

from __future__ import annotations

import numpy as np
import pytest

from ..benchmark_modules import load


@pytest.fixture(scope="module")
def hf():
    return load("history_feedback")


def test_each_mode_takes_its_entries_from_the_capture(hf):
    from handprior_runtime.eval.generate import mixed_history

    rng = np.random.default_rng(0)
    mine, captured = rng.normal(size=(10, 32, 6)).astype(np.float32), rng.normal(size=(10, 32, 6))
    fingers = mixed_history(mine, captured, hf.MODES["captured fingers"][0])
    np.testing.assert_array_equal(fingers[:, hf.WRISTS], mine[:, hf.WRISTS])
    np.testing.assert_allclose(fingers[:, hf.FINGERS], captured[:, hf.FINGERS], rtol=1e-6)
    wrists = mixed_history(mine, captured, hf.MODES["captured wrists"][0])
    np.testing.assert_allclose(wrists[:, hf.WRISTS], captured[:, hf.WRISTS], rtol=1e-6)
    np.testing.assert_array_equal(wrists[:, hf.FINGERS], mine[:, hf.FINGERS])
    np.testing.assert_allclose(mixed_history(None, captured, hf.WRISTS), captured, rtol=1e-6)  # no history yet
    assert sorted(hf.WRISTS + hf.FINGERS) == list(range(32))


def test_the_report_runs_every_mode_on_clips_with_fingers(hf, tiny_checkpoint, captured_dir, tmp_path, capsys):
    from handprior_runtime.data.dataset import make_synthetic_dataset
    from handprior_runtime.eval.captured import find_captured_clips, hand_flexion, on_template

    data = make_synthetic_dataset(tmp_path / "data", num_frames=200)
    assert hf.main(["--captured", str(captured_dir), "--model", str(tiny_checkpoint), "--data", str(data),
                    "--threads", "1"]) == 0
    out = capsys.readouterr().out
    clip = next(c for c in find_captured_clips(captured_dir)[0] if c.name == "waving")
    want = hand_flexion(on_template(clip, clip.motion.rotations))["right"]  # from the clip's own rotations
    block = out[out.index("waving, right hand"):]
    captured_row = next(line for line in block.splitlines() if line.strip().startswith("captured "))
    assert int(captured_row.split()[1]) == round(want.mean())
    for mode in hf.MODES:
        assert f"    {mode} " in block
