"""``handprior stream IN.bvh --url ws://HOST:PORT/v1/stream -o OUT.bvh [--realtime] [--commit K]``

Streams a BVH clip's body frames to a handprior server one frame per message, as
a game engine would: at the clip's frame rate with ``--realtime``, otherwise as
fast as the server takes them (sending never waits for replies, only for room
under the session's ``max_pending``). Writes the completed clip: the input rig
with the server's hand joints added (or replaced, where the rig has them).
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import re
import sys
import time
from pathlib import Path

import numpy as np

from handprior_runtime.core import rotations as rot
from handprior_runtime.core.bvh import BvhData, add_joint, read_bvh, write_bvh
from handprior_runtime.engine import options as O

from .client import Client, HandpriorError

_MOTION = re.compile(r"^\s*MOTION\b", re.IGNORECASE | re.MULTILINE)


def register(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("stream", help="stream a BVH clip to a handprior server, write the completed clip",
                              description=__doc__.split("\n\n", 1)[1] if __doc__ else None)
    add_arguments(p)
    p.set_defaults(func=run_stream)
    return p


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("input", metavar="IN.bvh", help="the body clip")
    p.add_argument("--url", default="ws://127.0.0.1:8000/v1/stream", help="the server's websocket")
    p.add_argument("-o", "--output", required=True, metavar="OUT.bvh", help="where to write the completed clip")
    p.add_argument("--realtime", action="store_true", help="send at the clip's frame rate")
    for name in ("commit", "steps", "guidance", "seed"):
        p.add_argument(f"--{name}", type=O.type_of(name), default=O.default(name), help=O.describe(name))
    p.add_argument("--rig", default=None, help="joint-name preset (bandai, mixamo, smplx) or a JSON joint map file; "
                                                "default: detected")
    p.add_argument("--attribute", action="append", metavar="NAME=LEVEL",
                   help="an attribute control, level in [0, 1], repeatable (e.g. --attribute fist=0.8)")
    p.add_argument("--text", default=None, metavar="PROMPT", help="a text control (the server needs the text extra)")
    p.add_argument("--control-guidance", type=float, default=None, metavar="X",
                   help="guidance scale of the controls (default: the server's)")
    p.add_argument("--api-key", default=None, help="API key (default: $HANDPRIOR_API_KEY)")
    p.add_argument("--json", action="store_true", help="JSON text messages instead of msgpack (debugging)")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="handprior stream")
    add_arguments(p)
    return run_stream(p.parse_args(argv))


def control_fields(attributes: list[str] | None, text: str | None, guidance: float | None) -> dict | None:
    """The ``controls`` of an ``open`` from the flags (None: no controls)."""
    from handprior_runtime.engine.controls import parse_attribute_flags

    attrs = parse_attribute_flags(attributes or ())
    if not attrs and text is None:
        if guidance is not None:
            raise ValueError("--control-guidance needs a control: --attribute NAME=LEVEL or --text PROMPT")
        return None
    return {"attributes": attrs or None, "text": text, "guidance": guidance}


def run_stream(args: argparse.Namespace) -> int:
    try:
        controls = control_fields(args.attribute, args.text, args.control_guidance)
        stats = asyncio.run(stream_file(
            args.input, args.output, url=args.url, realtime=args.realtime, commit=args.commit, steps=args.steps,
            guidance=args.guidance, seed=args.seed, rig=args.rig,
            api_key=args.api_key or os.environ.get("HANDPRIOR_API_KEY") or None,
            encoding="json" if args.json else "msgpack", controls=controls))
    except HandpriorError as exc:
        print(f"handprior stream: server error: {exc}", file=sys.stderr)
        return 1
    except (OSError, ValueError) as exc:
        print(f"handprior stream: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {args.output}: {stats['frames']} frames in {stats['seconds']:.2f} s "
          f"({stats['frames'] / max(stats['seconds'], 1e-9):.1f} FPS)")
    return 0


def rig_message(header: str, rig: str | None) -> dict:
    out: dict = {"hierarchy": header}
    if rig and rig.endswith(".json"):
        out["joint_map"] = json.loads(Path(rig).read_text())
    elif rig:
        out["preset"] = rig
    return out


async def stream_file(src: str | Path, dst: str | Path, *, url: str, realtime: bool = False,
                      commit: int = O.DEFAULTS.commit, steps: int = O.DEFAULTS.steps,
                      guidance: float = O.DEFAULTS.guidance, seed: int = O.DEFAULTS.seed, rig: str | None = None,
                      api_key: str | None = None, encoding: str = "msgpack", controls: dict | None = None) -> dict:
    text = Path(src).read_text(encoding="utf-8-sig")
    clip = read_bvh(src)
    m = _MOTION.search(text)
    header = text[: m.start()] if m else text
    T = clip.num_frames
    if T == 0:
        raise ValueError(f"{src}: the clip has no frames")
    t0 = time.perf_counter()
    async with Client.connect(url, api_key=api_key, encoding=encoding) as client:
        session = await client.open(rig_message(header, rig), fps=clip.fps, commit=commit, steps=steps,
                                    guidance=guidance, seed=seed, controls=controls)
        if session.num_channels != clip.motion.shape[1]:
            raise ValueError(f"the server reads {session.num_channels} channels per frame for this rig, the clip "
                             f"has {clip.motion.shape[1]}")
        out = np.zeros((T, len(session.hand_joints), 4), dtype=np.float32)

        async def receive() -> int:
            expected = 0
            async for hf in session.hands():
                if hf.first_frame != expected:
                    raise HandpriorError({"code": "out_of_order",
                                          "message": f"got frame {hf.first_frame}, expected {expected}"})
                out[expected: expected + len(hf.rotations)] = hf.rotations
                expected += len(hf.rotations)
            return expected

        receiver = asyncio.create_task(receive())
        try:
            start = time.perf_counter()
            for i in range(T):
                if realtime:
                    delay = start + i * clip.frame_time - time.perf_counter()
                    if delay > 0:
                        await asyncio.sleep(delay)
                if receiver.done():
                    break  # an error ended the stream; it is raised below
                await session.send_channels(clip.motion[i: i + 1], first_frame=i)
            if not receiver.done():
                await session.close(flush=True)
            got = await receiver
        finally:
            if not receiver.done():
                receiver.cancel()
    if got != T:
        raise HandpriorError({"code": "incomplete", "message": f"received {got} of {T} hand frames"})
    write_bvh(dst, apply_hands(clip, session.hand_joints, out))
    return {"frames": T, "seconds": time.perf_counter() - t0}


def apply_hands(clip: BvhData, hand_joints: list[dict], rotations: np.ndarray) -> BvhData:
    """``clip`` with the hand joints of an ``opened`` reply added where missing and
    their rotation channels set from (T, H, 4) local quaternions (w, x, y, z)."""
    data = clip
    for h in hand_joints:
        if h["name"] not in data.names:
            parent = data.names.index(h["parent"])
            data = add_joint(data, h["name"], parent, h["offset"], channels=tuple(h["channels"]),
                             end_site=h.get("end_site"))
    motion = data.motion.copy()
    slices = data.channel_slices()
    q = np.asarray(rotations, dtype=np.float64)
    for k, h in enumerate(hand_joints):
        j = data.names.index(h["name"])
        joint = data.joints[j]
        order = data.rotation_order(j)
        if len(order) != 3:
            continue  # a joint without three rotation channels cannot carry a free rotation
        deg = np.degrees(rot.quat_to_euler(q[:, k], order))
        cols = [slices[j].start + i for i, c in enumerate(joint.channels) if c.endswith("rotation")]
        motion[:, cols] = deg
    return BvhData(data.joints, data.frame_time, motion)


if __name__ == "__main__":
    sys.exit(main())
