"""Asking handprior for the hands of a clip: a running ``handprior serve`` (REST,
``POST /v1/complete`` in its JSON form) or the local package (a Python that has
handprior installed runs ``local_complete.py``). No bpy here, and nothing beyond
the standard library: Blender's Python does not have handprior, and it need not.

Both answer ``{"hand_joints": [...], "frames": T, "rotations": (T, H, 4) w, x, y, z}``:
local rotations of the rig's wrists and fingers in the BVH convention of the
clip that was sent (joint frames aligned with the armature's axes at rest).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import urllib.error
import urllib.request
from dataclasses import dataclass
from pathlib import Path

LOCAL_SCRIPT = Path(__file__).with_name("local_complete.py")
# The options' defaults, bounds and help, generated from handprior's
# engine/options.py (the one source; Blender's Python cannot import it).
OPTIONS: dict = json.loads(Path(__file__).with_name("options.json").read_text())


class CompletionError(Exception):
    """What went wrong, in one sentence for the user (shown in Blender's status bar)."""


@dataclass(frozen=True)
class Options:
    steps: int = OPTIONS["steps"]["default"]
    guidance: float = OPTIONS["guidance"]["default"]
    seed: int = OPTIONS["seed"]["default"]
    sampler: str = OPTIONS["sampler"]["default"]
    commit: int = OPTIONS["commit"]["default"]  # whole clips: the paper's 45-frame windows

    def as_dict(self) -> dict:
        return {"steps": self.steps, "guidance": self.guidance, "seed": self.seed, "sampler": self.sampler,
                "commit": self.commit}


@dataclass(frozen=True)
class Controls:
    """The hands' controls (handprior's control adapters): a fist tightness and a finger
    spread in [0, 1] (None: not controlled), a text prompt ("" : none) and their guidance
    (None: the server's default for the kind, OPTIONS["control_guidance"])."""

    fist: float | None = None
    spread: float | None = None
    text: str = ""
    guidance: float | None = None

    def as_dict(self) -> dict | None:
        """The request's ``controls`` (None: no control, the prior alone)."""
        attributes = {k: v for k, v in (("fist", self.fist), ("spread", self.spread)) if v is not None}
        text = self.text.strip()
        if not attributes and not text:
            return None
        return {"attributes": attributes or None, "text": text or None, "guidance": self.guidance}


def motion_rows(bvh_text: str) -> tuple[float, list[list[float]]]:
    """(frame time, channel rows) of a BVH text's MOTION section."""
    m = re.search(r"^\s*Frame Time:\s*(\S+)\s*$", bvh_text, re.MULTILINE)
    if m is None:
        raise CompletionError("the exported BVH has no 'Frame Time' line")
    rows = [[float(v) for v in line.split()] for line in bvh_text[m.end():].splitlines() if line.strip()]
    return float(m.group(1)), rows


def build_request(bvh_text: str, rig: str, joint_map: dict | None, options: Options,
                  controls: Controls | None = None) -> dict:
    frame_time, rows = motion_rows(bvh_text)
    if not rows:
        raise CompletionError("the action has no frames to complete")
    # The whole text as the hierarchy: its frames let the server find the rig's up axis.
    spec: dict = {"hierarchy": bvh_text}
    if joint_map is not None:
        spec["joint_map"] = joint_map
    elif rig != "auto":
        spec["preset"] = rig
    request = {"rig": spec, "fps": 1.0 / frame_time, "channels": rows, "options": options.as_dict()}
    wanted = controls.as_dict() if controls is not None else None
    if wanted is not None:
        request["controls"] = wanted
    return request


def read_rig_map(path: str) -> dict:
    try:
        raw = json.loads(Path(path).read_text(encoding="utf-8"))
    except OSError as exc:
        raise CompletionError(f"cannot read the rig map {path}: {exc.strerror or exc}") from None
    except json.JSONDecodeError as exc:
        raise CompletionError(f"the rig map {path} is not JSON: {exc}") from None
    joints = raw.get("joints", raw) if isinstance(raw, dict) else None
    if not isinstance(joints, dict) or not joints:
        raise CompletionError(f"the rig map {path} must be an object of template joint -> bone name")
    return joints


def complete_remote(url: str, request: dict, api_key: str = "", timeout: float = 600.0) -> dict:
    headers = {"Content-Type": "application/json"}
    if api_key:
        headers["Authorization"] = f"Bearer {api_key}"
    req = urllib.request.Request(url.rstrip("/") + "/v1/complete", data=json.dumps(request).encode(),
                                 headers=headers, method="POST")
    try:
        with urllib.request.urlopen(req, timeout=timeout) as res:
            return json.loads(res.read())
    except urllib.error.HTTPError as exc:
        raise CompletionError(f"the server refused the clip: {_error_text(exc.read(), exc.code)}") from None
    except urllib.error.URLError as exc:
        raise CompletionError(f"cannot reach handprior at {url}: {exc.reason} (is `handprior serve` running?)") from None
    except (TimeoutError, OSError) as exc:
        raise CompletionError(f"handprior at {url} did not answer: {exc}") from None


def _error_text(body: bytes, status: int) -> str:
    try:
        err = json.loads(body)
        return f"{err['error']}: {err['message']}"
    except (ValueError, KeyError, TypeError):
        return f"HTTP {status}"


def find_python(configured: str = "") -> str:
    """The Python of the environment handprior is installed in: as configured, else
    the interpreter the ``handprior`` command on PATH starts with."""
    if configured:
        return configured
    exe = shutil.which("handprior")
    if exe:
        with open(exe, "rb") as f:
            first = f.readline().decode(errors="replace").strip()
        if first.startswith("#!") and "python" in first:
            return first[2:].strip().split()[0]
    raise CompletionError("no handprior found: set the add-on's 'handprior Python' to the python of the "
                          "environment where handprior is installed, or use a running server")


def complete_local(python: str, request: dict, timeout: float = 3600.0) -> dict:
    env = dict(os.environ, PYTHONWARNINGS="ignore")
    env.pop("PYTHONHOME", None)  # Blender sets it for its own Python
    env.pop("PYTHONPATH", None)
    try:
        proc = subprocess.run([python, str(LOCAL_SCRIPT)], input=json.dumps(request), capture_output=True,
                              text=True, timeout=timeout, env=env)
    except FileNotFoundError:
        raise CompletionError(f"the handprior Python {python} does not exist") from None
    except subprocess.TimeoutExpired:
        raise CompletionError(f"the local completion took longer than {timeout:.0f} s") from None
    out = proc.stdout.strip().splitlines()
    try:
        answer = json.loads(out[-1]) if out else None
    except ValueError:
        answer = None
    if not isinstance(answer, dict):
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-1:] or ["no output"]
        raise CompletionError(f"the local completion failed (exit {proc.returncode}): {tail[0]}")
    if "error" in answer:
        raise CompletionError(f"handprior refused the clip: {answer['error']}: {answer['message']}")
    return answer


def check_answer(answer: dict, frames: int) -> None:
    rot = answer.get("rotations")
    joints = answer.get("hand_joints")
    if not isinstance(rot, list) or not isinstance(joints, list) or len(rot) != frames:
        raise CompletionError(f"handprior answered {len(rot) if isinstance(rot, list) else 'no'} frames for {frames}")

