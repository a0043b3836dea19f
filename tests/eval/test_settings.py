"""The evaluation's settings and the `handprior eval` flags built from them (eval/settings.py)."""

from __future__ import annotations

from dataclasses import fields

import pytest

from handprior_runtime.cli import build_parser
from handprior_runtime.engine import options
from handprior_runtime.engine.errors import SessionError
from handprior_runtime.eval.evaluate import settings_from_args
from handprior_runtime.eval.settings import METHODS, EvalSettings


def test_settings_defaults():
    q = EvalSettings(quick=True).resolved()
    assert (q.clips, q.seeds, q.max_frames, q.baseline_steps, q.threads) == (20, 2, 300, 30, 1)
    f = EvalSettings().resolved()
    assert (f.clips, f.seeds, f.baseline_steps) == (None, 3, 300)
    assert EvalSettings(quick=True, clips=5).resolved().clips == 5


def test_sampler_defaults_are_the_session_defaults():
    s = EvalSettings()
    assert s.session_options() == options.SessionOptions(commit=s.commit, steps=s.steps, sampler=s.sampler,
                                                         guidance=s.guidance)
    for name in ("commit", "steps", "sampler", "guidance"):
        assert getattr(s, name) == options.default(name)


def _eval_args(*flags: str):
    return build_parser().parse_args(["eval", "--data", "d", *flags])


def test_flags_are_built_from_the_fields():
    assert settings_from_args(_eval_args()) == EvalSettings()  # no flag: every default is the dataclass's
    help_text = build_parser()._subparsers._group_actions[0].choices["eval"].format_help()
    for f in fields(EvalSettings):
        assert f"--{f.name.replace('_', '-')}" in help_text, f.name
    s = settings_from_args(_eval_args("--quick", "--steps", "4", "--sampler", "ddpm", "--guidance", "2",
                                      "--baselines", "rest, nn", "--no-plots", "--baseline-steps", "7"))
    assert s == EvalSettings(quick=True, steps=4, sampler="ddpm", guidance=2.0, baselines=("rest", "nn"),
                             plots=False, baseline_steps=7)
    assert settings_from_args(_eval_args("--baselines", "none")).baselines == ()


def test_bad_settings_are_refused_naming_the_setting():
    with pytest.raises(ValueError, match="unknown baselines nope; known: " + ", ".join(METHODS)):
        EvalSettings(baselines=("rest", "nope"))
    with pytest.raises(ValueError, match="seeds must be an integer >= 1"):
        EvalSettings(seeds=0)
    with pytest.raises(SessionError, match="steps must be"):
        EvalSettings(steps=0)
    with pytest.raises(SystemExit):  # argparse: not a sampler
        _eval_args("--sampler", "euler")
