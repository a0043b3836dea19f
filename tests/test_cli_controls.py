"""`handprior complete` with controls, through main(), on the bundled prior and its bundled
adapters: the requested fist tightness shows in the written clip; a bad control is one
readable line before any work."""

from __future__ import annotations

import pytest

from handprior_runtime.cli import main
from handprior_runtime.core.bvh import BvhData, read_bvh, write_bvh
from handprior_runtime.core.features import hand_state
from handprior_runtime.core.retarget import bvh_to_motion, to_template
from handprior_runtime.data import attributes as attr
from handprior_runtime.engine.session import RigSpec, build_rig


@pytest.fixture(scope="module")
def short_clip(real_bvh, tmp_path_factory):
    clip = read_bvh(real_bvh)
    path = tmp_path_factory.mktemp("cli") / "short.bvh"
    write_bvh(path, BvhData(clip.joints, clip.frame_time, clip.motion[:90]))
    return path


def _fist(path, header: str) -> float:
    """Raw fist tightness (both hands) of a completed clip, its second window on."""
    rig = build_rig(RigSpec(preset="bandai", hierarchy=header))
    tm = to_template(bvh_to_motion(read_bvh(path)), rig.retargeter)
    return float(attr.window_attribute("fist", hand_state(tm)[45:]).mean())


def test_complete_with_attribute_controls(short_clip, tmp_path, capsys, one_thread):
    header = short_clip.read_text().split("MOTION")[0]
    got = {}
    for level in (1.0, 0.0):
        out = tmp_path / f"fist{level}.bvh"
        assert main(["complete", str(short_clip), "-o", str(out), "--steps", "2", "--quiet",
                     "--attribute", f"fist={level}", "--attribute", "spread=0.5", "--control-guidance", "2.5"]) == 0
        assert "controls {'attributes': {'fist': %s, 'spread': 0.5}" % level in capsys.readouterr().out
        got[level] = _fist(out, header)
    assert got[1.0] > got[0.0] + 0.1, got


@pytest.mark.parametrize("flags,words", [
    (["--attribute", "grip=0.5"], "unknown attribute 'grip'"),
    (["--attribute", "fist=1.5"], "must be in [0, 1]"),
    (["--attribute", "fist"], "NAME=LEVEL"),
    (["--text", " "], "the text prompt is empty"),
    (["--attribute", "fist=0.5", "--control-guidance", "-1"], "control guidance must be a number in [0, 20]"),
    (["--control-guidance", "3"], "--control-guidance needs a control"),
])
def test_bad_controls_are_one_line(short_clip, tmp_path, capsys, flags, words):
    out = tmp_path / "never.bvh"
    assert main(["complete", str(short_clip), "-o", str(out), "--quiet", *flags]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("handprior complete: error:") and words in err[0], err
    assert not out.exists()
