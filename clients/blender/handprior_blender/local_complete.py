"""Run by the add-on's "Local package" mode with the Python of an environment that
has handprior installed (Blender's own Python need not have it): reads a
``POST /v1/complete`` JSON request on stdin, writes the same JSON the server
would answer on stdout. Errors: ``{"error": code, "message": text}`` and exit 2.
Uses only handprior's public engine API."""

import json
import sys
import threading
import warnings


def main() -> int:
    try:
        from handprior_runtime.engine.controls import ControlRequest
        from handprior_runtime.engine.core import EngineConfig, load_engine
        from handprior_runtime.engine.options import BATCH_COMMIT, OPTION_NAMES
        from handprior_runtime.engine.session import RigSpec, SessionError, SessionOptions
    except ImportError as exc:
        print(json.dumps({"error": "no_handprior", "message": f"this Python has no handprior package ({exc})"}))
        return 2
    req = json.load(sys.stdin)
    o, rig = req.get("options", {}), req["rig"]
    frames = req["channels"]
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            engine = load_engine(req.get("model"), EngineConfig(device=req.get("device", "auto")))
        # What the request leaves out takes handprior's defaults (whole clips: whole windows).
        given = {k: v for k, v in o.items() if k in OPTION_NAMES and k not in ("fps", "max_pending")}
        given.setdefault("commit", BATCH_COMMIT)
        if "fps" in req:
            given["fps"] = req["fps"]
        options = SessionOptions(**given, max_pending=max(SessionOptions().max_pending, len(frames) + 1))
        chunks, done = [], threading.Event()

        def on_frames(f) -> None:
            chunks.append(f.rotations.tolist())
            if sum(len(c) for c in chunks) >= len(frames):
                done.set()

        spec = RigSpec(preset=rig.get("preset"), joint_map=rig.get("joint_map"), hierarchy=rig.get("hierarchy"))
        c = req.get("controls") or {}
        if not isinstance(c, dict):
            raise ValueError(f"controls must be an object of attributes, text and guidance, got {type(c).__name__}")
        controls = ControlRequest.from_fields(c.get("attributes"), c.get("text"), c.get("guidance")) if c else None
        session = engine.open_session(spec, options, on_frames, controls=controls)
        session.push_channels(frames)
        session.flush()
        engine.run_until_idle()
    except (SessionError, ValueError) as exc:
        print(json.dumps({"error": getattr(exc, "code", "bad_request"), "message": str(exc)}))
        return 2
    body = set(session.joint_names)
    joints = [dict(h, added=h["name"] not in body) for h in session.hand_joints]
    rotations = [r for c in chunks for r in c]
    print(json.dumps({"hand_joints": joints, "frames": len(rotations), "rotations": rotations}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
