"""Shared fixtures: paths to the shared real data, CUDA gating."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest
import torch

# Compiled denoisers (engine/aot.py) stay out of the suite unless a test builds one:
# an empty package cache of its own, so a developer's packages do not change what the
# tests compare, and servers started by tests (inheriting this environment) run eagerly
# instead of building packages in the background beside the other tests.
os.environ["HANDPRIOR_CACHE_DIR"] = tempfile.mkdtemp(prefix="handprior-test-cache-")
os.environ["HANDPRIOR_COMPILE"] = "none"
# Likewise float32 (engine/precision.py: the server's 'auto' is bfloat16 on a CPU with
# native bf16), so that servers and CLIs started by tests give the hands the tests
# compute in process; tests/engine/test_precision.py runs bfloat16 on purpose.
os.environ["HANDPRIOR_PRECISION"] = "float32"
# And one server process unless a test asks for workers (the server's default is one per core).
os.environ["HANDPRIOR_WORKERS"] = "1"

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data" / "bandai-namco"


def pytest_collection_modifyitems(config, items):
    if torch.cuda.is_available():
        return
    skip = pytest.mark.skip(reason="needs a CUDA GPU")
    for item in items:
        if "requires_cuda" in item.keywords:
            item.add_marker(skip)


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not SHARED_DATA.is_dir():
        pytest.skip(f"shared data not found at {SHARED_DATA}")
    return SHARED_DATA


@pytest.fixture(scope="session")
def real_bvh(shared_data: Path) -> Path:
    return shared_data / "dataset-1" / "data" / "dataset-1_bow_active_001.bvh"


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> Path:
    """A real HandPrior in the 'tiny' configuration with seeded random weights,
    saved and checksummed like a trained one (engine mechanics need no training)."""
    import numpy as np

    from handprior_runtime.model.checkpoint import save_checkpoint
    from handprior_runtime.model.network import HandPrior

    torch.manual_seed(0)
    model = HandPrior("tiny")
    std = np.ones((22, 12), np.float32)
    std[:, :6] = 30.0  # cm and cm/s scale; rotations are never normalised
    stats = {"body_mean": np.zeros((22, 12), np.float32), "body_std": std}
    out = tmp_path_factory.mktemp("ckpt") / "tiny"
    save_checkpoint(out, model, stats, {"licence": "test only", "attribution": "random weights"})
    return out


@pytest.fixture(scope="module")
def one_thread():
    """Small models on a shared 2-core machine: extra threads (torch, BLAS) only contend."""
    from threadpoolctl import threadpool_limits

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    with threadpool_limits(limits=1):
        yield
    torch.set_num_threads(n)
