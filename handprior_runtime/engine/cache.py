"""Where the engine keeps what it derives from a model on this machine (compiled denoisers,
exported ONNX graphs): ``$HANDPRIOR_CACHE_DIR``, default ``~/.cache/handprior``. Everything
there can be deleted; it is rebuilt when needed."""

from __future__ import annotations

import os
from pathlib import Path


def cache_root() -> Path:
    return Path(os.environ.get("HANDPRIOR_CACHE_DIR") or Path.home() / ".cache" / "handprior")
