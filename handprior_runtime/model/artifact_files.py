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
from safetensors.torch import save_file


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


def read_format_json(path: Path, directory: str | Path, fmt: str, version: int, error: type[Exception],
                     what: str) -> dict:
    """The JSON document at ``path`` if it is format ``fmt`` version ``version``;
    otherwise ``error`` naming the problem (``what``: the kind of directory)."""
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
