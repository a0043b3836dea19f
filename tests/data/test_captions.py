"""Captions from the data's own labels and recorded hand segments; user caption files."""

from __future__ import annotations

import json

import numpy as np
import pytest

from handprior_runtime.data import captions as cap
from handprior_runtime.data.dataset import make_synthetic_dataset


@pytest.fixture()
def data_dir(tmp_path):
    d = make_synthetic_dataset(tmp_path / "data", num_frames=300, seed=0)
    segs = [
        {"start": 0, "end": 100, "side": "both", "pose": "fist", "gesture": "punch",
         "caption": "punches with both hands clenched in fists", "tightness": 0.9},
        {"start": 100, "end": 200, "side": "right", "pose": "open", "gesture": "wave",
         "caption": "waves the right hand with the fingers spread open", "tightness": 0.1},
        {"start": 100, "end": 200, "side": "left", "pose": "relaxed", "gesture": "idle",
         "caption": "stands with the left hand relaxed", "tightness": 0.3},
    ]
    clips = [
        {"name": "set_wave_angry_001", "start": 0, "length": 200, "split": "train", "mirrored": False,
         "hands": "synthetic", "content": "wave-right-hand", "style": "angry", "segments": segs},
        {"name": "captured_002", "start": 200, "length": 100, "split": "train", "mirrored": False,
         "hands": "captured", "content": None, "style": None, "segments": []},
    ]
    (d / "clips.json").write_text(json.dumps(clips))
    return d


def test_captions_join_labels_and_recorded_hand_behaviour(data_dir):
    c = cap.window_captions(data_dir, np.array([0, 100, 40]), 10, 45)
    assert c[0] == "punches with both hands clenched in fists; wave right hand, angry"
    assert c[1] == ("waves the right hand with the fingers spread open, and stands with the left hand relaxed; "
                    "wave right hand, angry")
    assert c[2].startswith("punches")  # frames 50..95 lie in the punch segment


def test_clips_without_segments_are_described_by_the_attribute_functions(data_dir):
    (c,) = cap.window_captions(data_dir, np.array([210]), 10, 45)
    words = ("clenched in a fist", "curled", "relaxed", "open")
    assert any(w in c for w in words) and ("both hands" in c or "the left hand" in c)
    assert ";" not in c  # no labels on that clip


def test_user_captions_override_and_are_validated(data_dir, tmp_path):
    f = tmp_path / "user.jsonl"
    f.write_text(json.dumps({"clip": "set_wave_angry_001", "start": 100, "end": 200, "text": "  a big  friendly wave "}) + "\n\n")
    user = cap.load_user_captions(f, data_dir)
    assert user == [cap.UserCaption("set_wave_angry_001", 100, 200, "a big friendly wave")]
    c = cap.window_captions(data_dir, np.array([100, 0]), 10, 45, user_captions=user)
    assert c[0] == "a big friendly wave" and c[1].startswith("punches")
    bad = [
        ("not json", "not valid JSON"),
        (json.dumps({"clip": "nope", "start": 0, "end": 5, "text": "x"}), "no clip named"),
        (json.dumps({"clip": "captured_002", "start": 50, "end": 150, "text": "x"}), "outside clip"),
        (json.dumps({"clip": "captured_002", "start": 5, "end": 5, "text": "x"}), "outside clip"),
        (json.dumps({"clip": "captured_002", "start": 0, "end": 5, "text": "  "}), "non-empty"),
        (json.dumps({"clip": "captured_002", "start": 0.5, "end": 5, "text": "x"}), "integer"),
        (json.dumps({"clip": "captured_002", "start": 0, "end": 5}), "missing text"),
        (json.dumps({"clip": "captured_002", "start": 0, "end": 5, "text": "x" * 300}), "at most"),
        (json.dumps({"clip": "captured_002", "start": 0, "end": 5, "text": "x", "who": 1}), "unknown field"),
    ]
    for line, msg in bad:
        f.write_text(line + "\n")
        with pytest.raises(cap.CaptionError, match=msg) as e:
            cap.load_user_captions(f, data_dir)
        assert f"{f}:1" in str(e.value)
    with pytest.raises(cap.CaptionError, match="no such caption file"):
        cap.load_user_captions(tmp_path / "none.jsonl", data_dir)
