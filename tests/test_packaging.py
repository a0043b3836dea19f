"""`pip install .` ships what the project needs and nothing that collides.

A wheel is built from the committed files (copied out of the checkout, so the
build writes nothing here) with the project's own build backend, as pip would:
it must build without a packaging warning, hold every module of every package,
the bundled model and its licence, and no bare top-level ``server`` package
(the service installs as ``handprior_server``)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# Source folder -> the import name it installs as.
PACKAGE_ROOTS = {"handprior_runtime": "handprior_runtime", "server": "handprior_server",
                 "clients/python/handprior_client": "handprior_client"}
MODEL_FILES = ("checksum", "config.json", "model.safetensors")
ADAPTER_FILES = tuple(f"{kind}/{f}" for kind in ("attribute", "text") for f in ("adapter.json", "adapter.safetensors"))


def _tracked_files() -> list[str]:
    proc = subprocess.run(["git", "ls-files", "-z"], cwd=REPO, capture_output=True, text=True)
    if proc.returncode != 0:
        pytest.fail(f"not a git checkout ({proc.stderr.strip()}): the wheel is built from the committed files")
    return [f for f in proc.stdout.split("\0") if f]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> tuple[list[str], str, list[str], str]:
    """(the files of the wheel, the build's output, the tracked files, its entry_points.txt)."""
    tmp = tmp_path_factory.mktemp("wheel")
    src, out = tmp / "src", tmp / "out"
    tracked = _tracked_files()
    for f in tracked:
        (src / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / f, src / f)
    # PYTHONDONTWRITEBYTECODE only makes setuptools say it skips byte-compiling.
    env = {k: v for k, v in os.environ.items() if k != "PYTHONDONTWRITEBYTECODE"}
    proc = subprocess.run(
        [sys.executable, "-W", "always", "-c",
         "import sys, setuptools.build_meta as b; print(b.build_wheel(sys.argv[1]))", str(out)],
        cwd=src, env=env, capture_output=True, text=True, timeout=240,
    )
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    name = proc.stdout.strip().splitlines()[-1]
    with zipfile.ZipFile(out / name) as z:
        files = z.namelist()
        entry_points = z.read(next(f for f in files if f.endswith(".dist-info/entry_points.txt"))).decode()
    return files, proc.stdout + proc.stderr, tracked, entry_points


def test_the_build_prints_no_packaging_warning(wheel):
    _, log, _, _ = wheel
    warnings = [line for line in log.splitlines() if "warning" in line.lower()]
    assert not warnings, "\n".join(warnings)


def test_no_bare_server_package_and_every_module_ships(wheel):
    files, _, tracked, _ = wheel
    top = {f.split("/")[0] for f in files}
    assert "server" not in top
    assert top - {n for n in top if n.endswith(".dist-info")} == set(PACKAGE_ROOTS.values())
    missing = []
    for folder, name in PACKAGE_ROOTS.items():
        for f in tracked:
            if f.startswith(folder + "/") and f.endswith(".py"):
                shipped = name + f[len(folder):]
                if shipped not in files:
                    missing.append(f"{f} (as {shipped})")
    assert not missing, "not in the wheel (add its package to pyproject.toml): " + ", ".join(missing)


def test_the_bundled_model_its_licence_and_the_command_ship(wheel):
    files, _, _, entry_points = wheel
    for f in MODEL_FILES:
        assert f"handprior_runtime/assets/default_model/{f}" in files, f
    assert "handprior_runtime/assets/MODEL_LICENSE.md" in files
    for f in ADAPTER_FILES:
        assert f"handprior_runtime/assets/default_adapters/{f}" in files, f
    assert "handprior = handprior_runtime.cli:main" in entry_points
