"""Every known error of every `handprior` command is one readable line.

Each case runs the real installed command in a subprocess on a tiny bad input
and checks: a non-zero exit, exactly one line on stderr, naming the file and the
problem, and no Python traceback (which only ``--debug`` shows). The inputs are
made to fail at once (a broken checkpoint fails before any computation)."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from handprior_runtime.cli import KNOWN_ERRORS
from handprior_runtime.core.bvh import BvhData, BvhJoint, format_bvh
from handprior_runtime.model.checkpoint import save_checkpoint
from handprior_runtime.model.network import HandPrior

pytestmark = pytest.mark.timeout(120)

BAD_BVH = "HIERARCHY\nROOT Hips\n"  # ends inside the hierarchy


def odd_rig_bvh() -> str:
    """A valid BVH whose joints no rig preset names (a pelvis and one leg: no arms to map by hand either)."""
    joints = [BvhJoint("Pelvis_x", -1, (0, 0, 0), ("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation",
                                                    "Yrotation")),
              BvhJoint("Knee_x", 0, (0, -40, 0), ("Zrotation", "Xrotation", "Yrotation"), end_site=(0, -40, 0))]
    motion = np.zeros((2, 9))
    motion[:, 1] = 90.0
    return format_bvh(BvhData(joints, 1 / 30, motion))


def handprior() -> list[str]:
    """The installed console script next to this interpreter (the real CLI), else the module."""
    script = Path(sys.executable).with_name("handprior")
    return [str(script)] if script.is_file() else [sys.executable, "-m", "handprior_runtime.cli"]


def run(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("HANDPRIOR_")}
    env["OMP_NUM_THREADS"] = "1"
    # The suite's own (empty) package cache, and no background compiles beside the tests.
    env.update(HANDPRIOR_CACHE_DIR=os.environ["HANDPRIOR_CACHE_DIR"], HANDPRIOR_COMPILE="none",
               HANDPRIOR_PRECISION="float32", HANDPRIOR_WORKERS="1")
    return subprocess.run(handprior() + [str(a) for a in args], cwd=cwd, env=env, capture_output=True, text=True,
                          timeout=100, stdin=subprocess.DEVNULL)


@pytest.fixture(scope="module")
def files(tmp_path_factory, tiny_checkpoint) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("bad")
    out = {"dir": d, "good_model": tiny_checkpoint}
    (d / "bad.bvh").write_text(BAD_BVH)
    (d / "odd_rig.bvh").write_text(odd_rig_bvh())
    out["bad_bvh"], out["odd_rig"] = d / "bad.bvh", d / "odd_rig.bvh"

    corrupted = shutil.copytree(tiny_checkpoint, d / "corrupted")
    data = bytearray((corrupted / "model.safetensors").read_bytes())
    data[len(data) // 2] ^= 0x01
    (corrupted / "model.safetensors").write_bytes(bytes(data))
    out["corrupted"] = corrupted

    string_dim = shutil.copytree(tiny_checkpoint, d / "string_dim")
    doc = json.loads((string_dim / "config.json").read_text())
    doc["config"]["latent_dim"] = "32"
    (string_dim / "config.json").write_text(json.dumps(doc))
    out["string_dim"] = string_dim

    torch.manual_seed(0)
    model = HandPrior("tiny")
    with torch.no_grad():
        next(model.parameters()).fill_(float("nan"))
    stats = json.loads((tiny_checkpoint / "config.json").read_text())["stats"]
    out["nan_model"] = save_checkpoint(d / "nan_model", model, {k: np.asarray(v, np.float32) for k, v in stats.items()})
    (d / "empty").mkdir()
    out["empty"] = d / "empty"
    return out


# (id, command, its arguments with {placeholders} from `files`, what the one line must contain)
CASES = [
    ("complete-corrupted-weights", "complete", ["{odd_rig}", "-o", "{dir}/o.bvh", "--model", "{corrupted}"],
     ["corrupted/model.safetensors", "sha256 mismatch"]),
    ("complete-missing-model", "complete", ["{odd_rig}", "-o", "{dir}/o.bvh", "--model", "{dir}/no_model"],
     ["no_model/config.json", "not found"]),
    ("complete-string-latent-dim", "complete", ["{odd_rig}", "-o", "{dir}/o.bvh", "--model", "{string_dim}"],
     ["string_dim/config.json", "'latent_dim' must be int"]),
    ("complete-nan-weights", "complete", ["{odd_rig}", "-o", "{dir}/o.bvh", "--model", "{nan_model}"],
     ["nan_model/model.safetensors", "NaN", "broken"]),
    ("complete-bad-bvh", "complete", ["{bad_bvh}", "-o", "{dir}/o.bvh", "--model", "{good_model}"],
     ["bad.bvh line 3", "unexpected end of file"]),
    ("complete-unmappable-rig", "complete", ["{odd_rig}", "-o", "{dir}/o.bvh", "--model", "{good_model}"],
     ["odd_rig.bvh", "could not recognise the rig"]),
    ("complete-missing-input", "complete", ["{dir}/nothing.bvh", "-o", "{dir}/o.bvh"], ["nothing.bvh", "no such file"]),
    # The output folder and the options are checked before the model is even loaded (the model here is broken).
    ("complete-no-output-folder", "complete", ["{odd_rig}", "-o", "/no/such/dir/x.bvh", "--model", "{corrupted}"],
     ["/no/such/dir/x.bvh", "folder /no/such/dir does not exist"]),
    ("complete-bad-option", "complete", ["{odd_rig}", "-o", "{dir}/o.bvh", "--model", "{corrupted}", "--steps", "0"],
     ["steps must be an integer in [1, "]),  # checked before the (broken) model loads
    ("complete-unparsable-option", "complete", ["{odd_rig}", "-o", "{dir}/o.bvh", "--steps", "many"],
     ["argument --steps: invalid int value: 'many'"]),
    ("complete-float16-on-the-cpu", "complete", ["{odd_rig}", "-o", "{dir}/o.bvh", "--model", "{good_model}",
                                                 "--device", "cpu", "--precision", "float16"],
     ["precision float16 runs on CUDA only"]),
    ("data-build-bad-folder", "data build", ["--bvh", "{dir}/no_folder", "--out", "{dir}/data"],
     ["no_folder", "not a BVH file or a folder"]),
    ("data-build-no-bvh", "data build", ["--bvh", "{empty}", "--out", "{dir}/data"], ["empty", "no .bvh files"]),
    ("data-build-unmappable-rig", "data build", ["--bvh", "{odd_rig}", "--out", "{dir}/data"],
     ["odd_rig.bvh", "could not recognise the rig"]),
    ("data-preview-bad-bvh", "data preview", ["{bad_bvh}", "--out", "{dir}/p.png"], ["bad.bvh line 3"]),
    ("train-bad-data-folder", "train prior", ["--data", "{empty}", "--out", "{dir}/run", "--config", "tiny"],
     ["empty", "not a data directory written by `handprior data build`"]),
    ("train-bad-option", "train prior", ["--data", "{empty}", "--out", "{dir}/run", "--steps", "0"],
     ["steps must be >= 1"]),
    ("export-corrupted-weights", "export onnx", ["--model", "{corrupted}", "--out", "{dir}/onnx"],
     ["corrupted/model.safetensors", "sha256 mismatch"]),
    ("eval-corrupted-weights", "eval", ["--model", "{corrupted}", "--data", "{empty}", "--out", "{dir}/ev"],
     ["corrupted/model.safetensors", "sha256 mismatch"]),
    ("eval-bad-data-folder", "eval", ["--model", "{good_model}", "--data", "{empty}", "--out", "{dir}/ev"],
     ["empty/clips.json", "handprior data build"]),
    ("serve-corrupted-weights", "serve", ["--model", "{corrupted}", "--port", "0"],
     ["corrupted/model.safetensors", "sha256 mismatch"]),
    ("serve-bad-option", "serve", ["--port", "70000"], ["port: Input should be less than or equal to 65535"]),
    ("serve-missing-adapter", "serve", ["--port", "0", "--adapters", "{dir}/no_adapter"],
     ["no_adapter/adapter.json", "not found"]),
    ("stream-bad-bvh", "stream", ["{bad_bvh}", "-o", "{dir}/s.bvh", "--url", "ws://127.0.0.1:9/v1/stream"],
     ["bad.bvh line 3"]),
]


@pytest.mark.parametrize("command, argv, expected", [c[1:] for c in CASES], ids=[c[0] for c in CASES])
def test_a_known_error_is_one_line(files, command, argv, expected):
    proc = run(command.split() + [a.format(**files) for a in argv], files["dir"])
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode != 0, proc.stdout + proc.stderr
    assert "Traceback" not in proc.stderr and len(lines) == 1, proc.stderr
    assert lines[0].startswith(f"handprior {command}: error: "), lines[0]
    for part in expected:
        assert part in lines[0], (part, lines[0])


def test_debug_shows_the_traceback(files):
    """The control: the same error with --debug (here after the sub-command) is the traceback."""
    proc = run(["complete", files["odd_rig"], "-o", files["dir"] / "o.bvh", "--model", files["corrupted"], "--debug"],
               files["dir"])
    assert proc.returncode != 0
    assert "Traceback" in proc.stderr and "CheckpointError" in proc.stderr


def test_known_error_names_are_real_exception_classes():
    """KNOWN_ERRORS matches by qualified name: each must still name an exception class."""
    import importlib

    for name in KNOWN_ERRORS:
        module, _, cls = name.rpartition(".")
        try:
            obj = getattr(importlib.import_module(module), cls)
        except ImportError:
            pytest.fail(f"{name}: its module does not import")
        assert isinstance(obj, type) and issubclass(obj, BaseException), name
        assert f"{obj.__module__}.{obj.__qualname__}" == name, f"{name} now lives at {obj.__module__}"
