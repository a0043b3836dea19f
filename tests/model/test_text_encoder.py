"""The offline text encoder (optional extra): cached, validated, typed error without the extra."""

from __future__ import annotations

import numpy as np
import pytest

from handprior_runtime.model import text_encoder as te
from handprior_runtime.model.adapters import ControlError


def test_prompt_validation_needs_no_extra():
    assert te.validate_prompt("  waving   with an open hand ") == "waving with an open hand"
    for bad, msg in [("", "empty"), ("   ", "empty"), ("x" * (te.MAX_PROMPT_CHARS + 1), "at most"), (3, "string")]:
        with pytest.raises(ControlError, match=msg):
            te.validate_prompt(bad)


def test_unavailable_is_a_typed_error(monkeypatch):
    monkeypatch.setattr(te, "available", lambda: False)
    monkeypatch.setattr(te, "_model", None)
    with pytest.raises(te.TextControlUnavailable, match="text control unavailable"):
        te.require()
    with pytest.raises(te.TextControlUnavailable):
        te.encode(["a prompt nobody encoded before"])


@pytest.mark.skipif(not te.available(), reason="the text extra (handprior[text]) is not installed")
def test_offline_embeddings_are_cached_and_meaningful(monkeypatch):
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    e = te.encode(["clenches both hands into fists", "waves with the fingers spread open",
                   "clenches both hands into fists"])
    assert e.shape == (3, 384) and e.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-5)
    np.testing.assert_array_equal(e[0], e[2])
    n = te.cache_size()
    te.encode(["clenches both hands into fists"])
    assert te.cache_size() == n  # served from the cache
    f = te.encode(["makes a tight fist with both hands"])[0]
    assert f @ e[0] > f @ e[1]  # nearer the fist caption than the open-hand one
