"""Model checkpoints: a directory with safetensors weights and JSON metadata.

    DIR/model.safetensors   the weights (safetensors; never pickle)
    DIR/config.json         {"format", "format_version", "config" (PriorConfig),
                             "stats" (normalisation), "skeleton" (template),
                             "sha256" (of model.safetensors), "meta" (caller's:
                             training info, licence/attribution text, ...)}
    DIR/checksum            "<sha256 hex>  model.safetensors" (sha256sum format)

:func:`load_checkpoint` recomputes the hash and refuses a file that does not
match with a :class:`CheckpointError` naming it.
"""

from __future__ import annotations

import json
import math
import typing
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import torch

from handprior_runtime.core import skeleton as sk
from handprior_runtime.data.dataset import stats_from_json, stats_to_json
from handprior_runtime.model.artifact_files import (
    atomic_write_text,
    load_weights,
    read_format_json,
    sha256_file,
    write_weights,
)
from handprior_runtime.model.network import HandPrior, PriorConfig

FORMAT = "handprior-prior-checkpoint"
FORMAT_VERSION = 1
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"
CHECKSUM_FILE = "checksum"


class CheckpointError(RuntimeError):
    """A checkpoint is missing, malformed, fails its checksum, or holds a broken model."""


@dataclass
class LoadedModel:
    model: HandPrior  # in eval mode
    config: PriorConfig
    stats: dict  # body_mean / body_std as float32 (22, 12) arrays, other keys as saved
    meta: dict  # the caller's ``extra`` (training info, licence, ...), plus "skeleton"
    directory: Path | None = None  # where it was loaded from (a background compile reads it again)


def _unwrap(model: torch.nn.Module) -> HandPrior:
    model = getattr(model, "module", model)  # DistributedDataParallel
    model = getattr(model, "_orig_mod", model)  # torch.compile
    if not isinstance(model, HandPrior):
        raise TypeError(f"expected a HandPrior, got {type(model).__name__}")
    return model


def save_checkpoint(directory: str | Path, model: torch.nn.Module, stats: dict, extra: dict | None = None) -> Path:
    """Write a checkpoint directory (created if needed; files replaced atomically).

    stats: the normalisation stats (at least body_mean / body_std (22, 12)).
    extra: JSON-serialisable metadata stored under "meta" (training info,
    licence / attribution text, ...).
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    prior = _unwrap(model)
    digest = write_weights(directory / WEIGHTS_FILE, prior.state_dict(), FORMAT)
    doc = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "config": prior.config.to_dict(),
        "stats": stats_to_json(stats),
        "skeleton": sk.TEMPLATE.to_dict(),
        "sha256": digest,
        "meta": dict(extra or {}),
    }
    atomic_write_text(directory / CONFIG_FILE, json.dumps(doc, indent=1) + "\n")
    atomic_write_text(directory / CHECKSUM_FILE, f"{digest}  {WEIGHTS_FILE}\n")
    return directory


def read_checkpoint_config(directory: str | Path) -> dict:
    """The parsed config.json of a checkpoint (no weights read)."""
    return read_format_json(directory, CONFIG_FILE, FORMAT, FORMAT_VERSION, CheckpointError, "handprior checkpoint")


def _json_fits(value, want: type) -> bool:
    """Whether a JSON value is of the field type ``want`` (bool, int, float or str).
    JSON has one number type: an int is a fine float, but a bool is no number."""
    if want is bool or isinstance(value, bool):
        return want is bool and isinstance(value, bool)
    if want is float:
        return isinstance(value, (int, float)) and math.isfinite(value)
    return isinstance(value, want)


def _prior_config(raw, path: Path) -> PriorConfig:
    """``raw`` (the "config" entry of config.json) as a PriorConfig; every
    problem is a CheckpointError naming the field, not a TypeError from deep
    inside the config's own checks."""
    if not isinstance(raw, dict):
        raise CheckpointError(f"{path}: \"config\" must be an object of PriorConfig fields, got {type(raw).__name__}")
    hints = typing.get_type_hints(PriorConfig)
    unknown = sorted(set(raw) - set(hints))
    if unknown:
        raise CheckpointError(f"{path}: unknown config field(s) {', '.join(unknown)}")
    for name, value in raw.items():
        want = hints[name]
        if not _json_fits(value, want):
            raise CheckpointError(f"{path}: config field {name!r} must be {want.__name__}, got {value!r}")
    try:
        return PriorConfig.from_dict(raw)
    except (TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: invalid config ({e})") from None


def load_checkpoint(directory: str | Path, device: str | torch.device = "cpu") -> LoadedModel:
    """Load and verify a checkpoint directory; the model is returned in eval mode."""
    directory = Path(directory)
    doc = read_checkpoint_config(directory)
    weights = directory / WEIGHTS_FILE
    if not weights.is_file():
        raise CheckpointError(f"{weights}: not found")
    actual = sha256_file(weights)
    expected = doc.get("sha256")
    checksum_path = directory / CHECKSUM_FILE
    if checksum_path.is_file():
        parts = checksum_path.read_text().split()
        recorded = parts[0] if parts else ""
        if recorded != expected:
            raise CheckpointError(f"{checksum_path}: records sha256 {recorded!r} but {CONFIG_FILE} records {expected!r}")
    if actual != expected:
        raise CheckpointError(
            f"{weights}: sha256 mismatch (expected {expected}, got {actual}); the weights file is corrupted "
            "or was modified after saving, refusing to load it"
        )
    config_path = directory / CONFIG_FILE
    config = _prior_config(doc.get("config"), config_path)
    try:
        stats = stats_from_json(doc["stats"])
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{config_path}: invalid normalisation stats ({e})") from None
    for k in ("body_mean", "body_std"):
        if not np.isfinite(stats[k]).all() or (k == "body_std" and (stats[k] <= 0).any()):
            raise CheckpointError(f"{config_path}: stats {k} holds non-finite{' or non-positive' if k == 'body_std' else ''} "
                                  "values; the model is broken")
    model = load_weights(HandPrior(config), weights, CheckpointError, CONFIG_FILE, device)
    meta = dict(doc.get("meta", {}))
    meta.setdefault("skeleton", doc.get("skeleton"))
    meta["checksum"] = actual  # verified above; keys caches (ONNX graphs) to these exact weights
    return LoadedModel(model=model, config=config, stats=stats, meta=meta, directory=directory)
