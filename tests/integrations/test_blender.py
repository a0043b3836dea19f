"""The Blender add-on, for real: Blender's ``bpy`` module (its own Python, as in
Blender) installs the add-on zip, imports a BVH with Blender's BVH importer and
completes the hands against a real `handprior serve` on loopback (and through the
local package); the finger bones are keyed and move, the body's keys do not change;
and, where the server serves the attribute control, the panel's fist control tightens
or opens the fingers.

bpy needs numpy < 2 and Python 3.11, so it lives in its own environment, as
Blender's Python does: clients/blender/.venv (``.ci/run`` makes it:
``pip install 'handprior[blender]'``'s bpy), or $HANDPRIOR_BLENDER_PYTHON."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from .clips import body_clip
from ..server.helpers import REPO, free_port, start_server, test_model_dir

BLENDER_PYTHON = Path(os.environ.get("HANDPRIOR_BLENDER_PYTHON", REPO / "clients" / "blender" / ".venv" / "bin" / "python"))
HERE = Path(__file__).resolve().parent


def _bpy_reason() -> str | None:
    if not BLENDER_PYTHON.exists():
        return f"no Blender Python at {BLENDER_PYTHON} (bpy from PyPI: see .ci/run, or set HANDPRIOR_BLENDER_PYTHON)"
    r = subprocess.run([str(BLENDER_PYTHON), "-c", "import bpy"], capture_output=True, text=True, timeout=120)
    if r.returncode != 0:
        return f"{BLENDER_PYTHON} cannot import bpy: {(r.stderr.strip().splitlines() or ['?'])[-1]}"
    return None


@pytest.fixture(scope="module")
def blender_python() -> str:
    reason = _bpy_reason()
    if reason:
        pytest.skip(reason)
    return str(BLENDER_PYTHON)


@pytest.fixture(scope="module")
def addon_zip(tmp_path_factory) -> str:
    out = tmp_path_factory.mktemp("addon")
    r = subprocess.run([sys.executable, str(REPO / "clients" / "blender" / "build_zip.py"), "--out", str(out)],
                       capture_output=True, text=True, check=True)
    return r.stdout.strip()


def _clip(tmp: Path) -> Path:
    return body_clip(tmp, frames=60, degrees=20)


def test_addon_zip_holds_the_package(addon_zip):
    import zipfile

    names = zipfile.ZipFile(addon_zip).namelist()
    assert "handprior_blender/__init__.py" in names and "handprior_blender/local_complete.py" in names
    assert "handprior_blender/options.json" in names


def test_addon_options_are_generated_from_the_engine_options():
    """The add-on's defaults and bounds come from engine/options.py, the one source;
    regenerate with `python -m handprior_runtime.engine.options > clients/blender/handprior_blender/options.json`."""
    from handprior_runtime.engine.options import DEFAULTS, addon_schema

    shipped = json.loads((REPO / "clients/blender/handprior_blender/options.json").read_text())
    assert shipped == json.loads(json.dumps(addon_schema())), "options.json is stale: regenerate it"
    assert shipped["guidance"]["default"] == DEFAULTS.guidance and shipped["steps"]["default"] == DEFAULTS.steps


@pytest.fixture(scope="module")
def model(tmp_path_factory) -> str:
    return test_model_dir(tmp_path_factory)


def _serves_controls(server) -> bool:
    """Whether the server serves the attribute control (the bundled model with its adapters)."""
    import httpx

    info = httpx.get(server.http + "/v1/models").json()["models"][0]["controls"]
    return bool(info["attribute"]["available"])


@pytest.mark.timeout(900)
def test_addon_completes_an_imported_bvh(tmp_path, blender_python, addon_zip, model):
    server = start_server(tmp_path, model)
    clip = _clip(tmp_path)
    report_path = tmp_path / "report.json"
    home = tmp_path / "home"  # the add-on installs into a throwaway user profile
    env = dict(os.environ, HOME=str(home), BLENDER_USER_RESOURCES=str(home / "res"),
               BLENDER_USER_SCRIPTS=str(home / "scripts"), BLENDER_USER_CONFIG=str(home / "config"),
               HANDPRIOR_MODEL=model, HANDPRIOR_DEVICE="cpu", PYTHONWARNINGS="ignore")
    controls = _serves_controls(server)
    try:
        r = subprocess.run([blender_python, str(HERE / "blender_job.py"), "--zip", addon_zip, "--bvh", str(clip),
                            "--out", str(report_path), "--url", server.http, "--local", sys.executable,
                            "--bad-url", f"http://127.0.0.1:{free_port()}"] + (["--controls"] if controls else []),
                           capture_output=True, text=True, env=env, timeout=840)
    finally:
        server.stop()
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    report = json.loads(report_path.read_text())
    before = set(report["bones_before"])
    assert report["roundtrip_rad"] < 1e-4  # keys written from BVH rotations reproduce Blender's own poses
    for mode in ("server", "local"):
        run = report["runs"][mode]
        assert run["result"] == ["FINISHED"], run
        assert run["finite"]
        added = set(run["bones_after"]) - before
        if not any("thumb" in b.lower() for b in before):
            assert len(added) == 30, sorted(added)  # 15 finger joints a hand, as `handprior complete` adds
        fingers = {b for b in run["bones_after"] if re.search("thumb|index|middle|ring|pinky", b, re.I)}
        keyed = {re.match(r'pose\.bones\["(.+)"\]', c).group(1) for c in run["new"] + run["changed"]}
        assert fingers <= keyed
        # Finger bones move: each one's rotation changes over the clip.
        for bone in fingers:
            curves = [v for k, v in run["curves"].items() if f'"{bone}"' in k]
            assert max(np.ptp(v) for v in curves) > 1e-3, bone
        # The body's keys are exactly as imported; only wrist rotations may change.
        moved = {re.match(r'pose\.bones\["(.+)"\]\.(\w+)', c).groups() for c in run["changed"]}
        assert all(("hand" in b.lower() or "wrist" in b.lower()) and prop.startswith("rotation") for b, prop in moved), moved
        assert len(run["unchanged"]) > len(before)  # every other curve (several per bone) as it was
    if controls:  # the panel's fist control reaches the adapters, both ways, and tightens the fingers
        runs = report["runs"]
        for mode in ("server, fist 1", "server, fist 0", "local, fist 1"):
            assert runs[mode]["result"] == ["FINISHED"] and runs[mode]["finite"], runs[mode]
        tight, loose, plain = (runs[m]["finger_bend_rad"] for m in ("server, fist 1", "server, fist 0", "server"))
        assert tight > plain > loose, (tight, plain, loose)
        assert runs["local, fist 1"]["finger_bend_rad"] == pytest.approx(tight, abs=1e-3)  # the same engine
    bad = report["runs"]["unreachable"]
    assert bad["result"] == ["CANCELLED"] and "cannot reach handprior" in bad["error"], bad
    assert "Traceback" not in bad["error"] and bad["status"].startswith("error")
    assert bad["new"] == [] and bad["changed"] == []
