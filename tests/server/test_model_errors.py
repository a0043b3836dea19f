"""A broken model directory is one readable line from every entry point that loads
a model (`handprior complete --model`, `handprior serve --model`), naming the file
and the real problem; and `serve` refuses a bad --host before it loads anything.

The entry points run in process through handprior's own main() (the same code as
the installed command; tests/test_cli_errors.py runs a few of these cases as real
subprocesses). Every variant must fail before any computation or listening."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from handprior_runtime.cli import main
from handprior_runtime.core.bvh import BvhData, write_bvh
from handprior_runtime.core.example_rigs import mixamo_rig
from handprior_runtime.model.checkpoint import save_checkpoint
from handprior_runtime.model.network import HandPrior

pytestmark = pytest.mark.timeout(120)


def _doc(d: Path) -> dict:
    return json.loads((d / "config.json").read_text())


def _write_doc(d: Path, doc: dict) -> None:
    (d / "config.json").write_text(json.dumps(doc))


def _edit_config(**fields):
    def edit(d: Path) -> None:
        doc = _doc(d)
        doc["config"].update(fields)
        _write_doc(d, doc)
    return edit


def _edit_doc(fn):
    def edit(d: Path) -> None:
        doc = _doc(d)
        fn(doc)
        _write_doc(d, doc)
    return edit


def _weights(fn):
    def edit(d: Path) -> None:
        w = d / "model.safetensors"
        w.write_bytes(fn(w.read_bytes()))
    return edit


def _flip(data: bytes) -> bytes:
    b = bytearray(data)
    b[len(b) // 2] ^= 0x01
    return bytes(b)


def _garbage_with_its_checksum(d: Path) -> None:
    """Not safetensors at all, but checksummed as if it were the saved file."""
    data = b"this is not a safetensors file" * 100
    (d / "model.safetensors").write_bytes(data)
    digest = hashlib.sha256(data).hexdigest()
    doc = _doc(d)
    doc["sha256"] = digest
    _write_doc(d, doc)
    (d / "checksum").write_text(f"{digest}  model.safetensors\n")


def _nan_weights(d: Path) -> None:
    """NaN weights saved properly: the checksum matches, the model is broken."""
    torch.manual_seed(0)
    model = HandPrior("tiny")
    with torch.no_grad():
        next(model.parameters()).fill_(float("nan"))
    stats = {k: np.asarray(v, np.float32) for k, v in _doc(d)["stats"].items()}
    shutil.rmtree(d)
    save_checkpoint(d, model, stats)


def _as_file(d: Path) -> None:
    shutil.rmtree(d)
    d.write_text("not a folder")


def _set_stat(key: str, value):
    def fn(doc: dict) -> None:
        doc["stats"][key] = value
    return fn


# (id, how to break a copy of a good checkpoint, what the one line must say besides the path)
BROKEN = [
    ("missing-folder", lambda d: shutil.rmtree(d), ["config.json", "not found"]),
    ("empty-folder", lambda d: [p.unlink() for p in list(d.iterdir())], ["config.json", "not found"]),
    ("a-file-not-a-folder", _as_file, ["config.json", "not found"]),
    ("config-not-json", lambda d: (d / "config.json").write_text("{not json"), ["cannot be parsed as JSON"]),
    ("config-truncated", lambda d: (d / "config.json").write_text((d / "config.json").read_text()[:100]),
     ["cannot be parsed as JSON"]),
    ("config-a-list", lambda d: (d / "config.json").write_text("[1, 2]"), ["not a handprior"]),
    ("wrong-format", _edit_doc(lambda doc: doc.update(format="something-else")), ["not a handprior"]),
    ("wrong-format-version", _edit_doc(lambda doc: doc.update(format_version=999)), ["format version 999"]),
    ("weights-missing", lambda d: (d / "model.safetensors").unlink(), ["model.safetensors", "not found"]),
    ("weights-empty", _weights(lambda b: b""), ["model.safetensors", "sha256 mismatch"]),
    ("weights-truncated", _weights(lambda b: b[: len(b) // 2]), ["model.safetensors", "sha256 mismatch"]),
    ("weights-corrupted", _weights(_flip), ["model.safetensors", "sha256 mismatch"]),
    ("checksum-file-disagrees", lambda d: (d / "checksum").write_text("0" * 64 + "  model.safetensors\n"),
     ["checksum", "records sha256"]),
    ("weights-not-safetensors", _garbage_with_its_checksum, ["model.safetensors", "cannot be read as safetensors"]),
    ("nan-weights-matching-checksum", _nan_weights, ["model.safetensors", "NaN", "the model is broken"]),
    ("string-latent-dim", _edit_config(latent_dim="32"), ["'latent_dim' must be int, got '32'"]),
    ("bool-layer-count", _edit_config(num_layers=True), ["'num_layers' must be int, got True"]),
    ("unknown-config-field", _edit_config(colour="red"), ["unknown config field(s) colour"]),
    ("config-not-an-object", _edit_doc(lambda doc: doc.update(config=[1, 2])), ['"config" must be an object']),
    ("config-does-not-fit-weights", _edit_config(latent_dim=48), ["weights do not fit the config"]),
    ("stats-missing", _edit_doc(lambda doc: doc.pop("stats")), ["invalid normalisation stats"]),
    ("stats-wrong-type", _edit_doc(_set_stat("body_mean", "zeros")), ["invalid normalisation stats"]),
    ("stats-nan", _edit_doc(_set_stat("body_std", [[float("nan")] * 12] * 22)), ["body_std", "non-finite"]),
    ("stats-zero-std", _edit_doc(_set_stat("body_std", [[0.0] * 12] * 22)), ["body_std", "non-positive"]),
]


@pytest.fixture(scope="module")
def clip_file(tmp_path_factory) -> Path:
    rig = mixamo_rig()
    path = tmp_path_factory.mktemp("clip") / "clip.bvh"
    write_bvh(path, BvhData(rig.joints, rig.frame_time, np.zeros((3, rig.motion.shape[1]))))
    return path


@pytest.fixture(params=BROKEN, ids=[b[0] for b in BROKEN])
def broken(request, tiny_checkpoint, tmp_path) -> tuple[Path, list[str]]:
    name, breaks, words = request.param
    d = shutil.copytree(tiny_checkpoint, tmp_path / name)
    breaks(d)
    return d, words


def _one_line(capsys, argv: list[str], command: str) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "Traceback" not in err[0], err
    assert err[0].startswith(f"handprior {command}: error: "), err[0]
    return err[0]


def test_complete_with_a_broken_model_is_one_line(broken, clip_file, tmp_path, capsys):
    d, words = broken
    line = _one_line(capsys, ["complete", str(clip_file), "-o", str(tmp_path / "out.bvh"), "--model", str(d),
                              "--quiet"], "complete")
    for w in [d.name] + words:
        assert w in line, (w, line)
    assert "BVH" not in line  # the model's fault, not the clip's
    assert not (tmp_path / "out.bvh").exists()


def test_serve_with_a_broken_model_is_one_line(broken, capsys):
    d, words = broken
    line = _one_line(capsys, ["serve", "--model", str(d), "--port", "0"], "serve")
    for w in [d.name] + words:
        assert w in line, (w, line)


@pytest.mark.parametrize("host", ["127.0.0.1 ", " localhost", "127.0.0.1\t", ""])
def test_serve_refuses_a_bad_host_before_loading_the_model(host, tmp_path, capsys):
    # The model named does not exist: had serve loaded it first, the line would be about the model.
    line = _one_line(capsys, ["serve", "--host", host, "--port", "0", "--model", str(tmp_path / "nothing")], "serve")
    assert "host" in line and "nothing" not in line, line
