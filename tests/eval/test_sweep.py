"""The quality-against-speed sweep's settings (eval/sweep.py); its run is in test_evaluate."""

from __future__ import annotations

from handprior_runtime.engine import options
from handprior_runtime.eval.sweep import SWEEP_CONFIGS


def test_the_sweep_changes_one_factor_at_a_time_from_the_session_defaults():
    default = tuple(options.default(n) for n in ("sampler", "steps", "guidance", "commit"))
    assert SWEEP_CONFIGS[0] == default and len(set(SWEEP_CONFIGS)) == len(SWEEP_CONFIGS)
    for config in SWEEP_CONFIGS[1:]:
        changed = [k for k, (a, b) in enumerate(zip(config, default)) if a != b]
        # one factor, or the sampler with its step count (ddpm runs the full schedule)
        assert len(changed) == 1 or changed[:2] == [0, 1], config
