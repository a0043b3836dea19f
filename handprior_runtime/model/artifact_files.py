"""The files of a saved artifact (a prior checkpoint, a control adapter): weights
in safetensors with their SHA-256, a JSON document naming its format, each file
replaced atomically and readable by every user (a bundled artifact is installed
by one user and served by another). One implementation for both kinds."""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def atomic_write_text(path: Path, text: str) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.chmod(tmp, 0o644)  # mkstemp makes 0600
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_weights(path: Path, tensors: dict[str, torch.Tensor], fmt: str) -> str:
    """Write ``tensors`` to ``path`` (safetensors, metadata format=fmt); return its sha256."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    os.close(fd)
    try:
        save_file({k: v.detach().cpu().contiguous() for k, v in tensors.items()}, tmp, metadata={"format": fmt})
        digest = sha256_file(tmp)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return digest


def read_format_json(directory: str | Path, name: str, fmt: str, version: int, error: type[Exception],
                     what: str) -> dict:
    """The JSON document ``directory/name`` if it is format ``fmt`` version ``version``;
    otherwise ``error`` naming the problem (``what``: the kind of directory)."""
    path = Path(directory) / name
    if not path.is_file():
        raise error(f"{path}: not found; is {directory} a {what} directory?")
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise error(f"{path}: cannot be parsed as JSON ({e})") from None
    if not isinstance(doc, dict) or doc.get("format") != fmt:
        raise error(f"{path}: not a {fmt} file")
    if doc.get("format_version") != version:
        raise error(f"{path}: format version {doc.get('format_version')!r}, this code reads {version}")
    return doc


def load_weights(module: torch.nn.Module, path: Path, error: type[Exception], config_name: str,
                 device: str | torch.device = "cpu") -> torch.nn.Module:
    """Load ``path`` (safetensors) into ``module`` strictly and put it on ``device``
    in eval mode; unreadable, non-finite or ill-fitting weights raise ``error``."""
    try:
        state = load_file(str(path), device=str(device))
    except (SafetensorError, OSError) as e:
        raise error(f"{path}: cannot be read as safetensors ({e})") from None
    # The checksum proves the file is the one saved, not that training produced
    # a usable model: NaN weights would surface much later as NaN hands.
    bad = [k for k, v in state.items() if v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise error(f"{path}: {len(bad)} weight tensors hold NaN or infinite values (first: {bad[0]}); "
                    "the model is broken (a diverged training run?)")
    try:
        module.load_state_dict(state, strict=True)
    except RuntimeError as e:
        raise error(f"{path}: weights do not fit the config in {config_name} ({e})") from None
    return module.to(device).eval()
