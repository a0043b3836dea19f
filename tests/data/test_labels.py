"""Clip labels (data/labels.py): Bandai-Namco sidecars, file names, and neither."""

from __future__ import annotations

import json

from handprior_runtime.data.labels import clip_labels


def test_a_bandai_sidecar_resolves_through_the_cfg_lists(real_bvh):
    ids = json.loads(real_bvh.with_suffix(".json").read_text())
    cfg = real_bvh.parent.parent / "cfg"
    content = (cfg / "content_label.txt").read_text().split()[int(ids["content"])].split("_", 1)[-1]
    assert clip_labels(real_bvh) == (content, "active") and content == "bow"


def test_names_and_broken_sidecars(tmp_path):
    (tmp_path / "data").mkdir()
    (tmp_path / "cfg").mkdir()
    clip = tmp_path / "data" / "studio_wave-left-hand_tired_003.bvh"
    clip.write_text("")
    assert clip_labels(clip) == ("wave-left-hand", "tired")  # from the name
    clip.with_suffix(".json").write_text('{"content": 99}')  # no label lists to resolve it: the name still counts
    assert clip_labels(clip) == ("wave-left-hand", "tired")
    assert clip_labels(tmp_path / "data" / "take7.bvh") == (None, None)
