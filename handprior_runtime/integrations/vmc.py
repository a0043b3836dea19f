"""``handprior vmc``: the VMC protocol bridge (see :mod:`vmc_bridge`).

    handprior vmc --listen 127.0.0.1:39541 --send 127.0.0.1:39539 [--assistant] [--wrists] [--url ws://...]

Put it between a VMC sender (XR Animator, SlimeVR, VSeeFace, VirtualMotionCapture)
and a receiver (EVMC4U, VMC4UE, VRM4U, Warudo, VNyan, ...): point the sender at
``--listen`` and give the receiver's port as ``--send``. docs/integrations.md walks
through it.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys

from handprior_runtime.engine import options


def parse_endpoint(text: str, flag: str) -> tuple[str, int]:
    """'HOST:PORT', '[v6]:PORT' or ':PORT' (loopback) -> (host, port)."""
    host, sep, port = text.rpartition(":")
    if not sep or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"{flag} {text!r}: expected HOST:PORT, e.g. 127.0.0.1:39539")
    host = host.strip("[]") or "127.0.0.1"
    return host, int(port)


def register(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "vmc", help="VMC protocol bridge: forward a VMC stream with generated hands",
        description="A VMC (OSC over UDP) proxy: every message from the sender goes on to the receiver unchanged, "
                    "except the finger bones' rotations (and the wrists' with --wrists), which are generated from the "
                    "body. Hands come from the bundled model in this process, or from a running server with --url.")
    p.add_argument("--listen", default="127.0.0.1:39541", metavar="HOST:PORT",
                   help="where the VMC sender sends (default 127.0.0.1:39541)")
    p.add_argument("--send", default="127.0.0.1:39539", metavar="HOST:PORT",
                   help="the VMC receiver (default 127.0.0.1:39539, the marionette port)")
    p.add_argument("--assistant", action="store_true",
                   help="send only the generated bones (a VMC assistant, for receivers that layer sources)")
    p.add_argument("--wrists", action="store_true", help="replace the wrist rotations too")
    p.add_argument("--url", default=None, metavar="WS_URL",
                   help="use a running `handprior serve`, e.g. ws://127.0.0.1:8000/v1/stream (default: the local engine)")
    p.add_argument("--api-key", default=os.environ.get("HANDPRIOR_API_KEY"),
                   help="the server's key for --url (default $HANDPRIOR_API_KEY)")
    p.add_argument("--fps", type=float, default=None,
                   help="the sender's frame rate (default: measured from its first frames)")
    p.add_argument("--commit", type=int, default=10,
                   help="frames per generated window: lower is fresher hands and more compute (1..45, default 10)")
    p.add_argument("--steps", type=int, default=options.default("steps"), help=options.describe("steps"))
    p.add_argument("--sampler", default=options.default("sampler"), choices=list(options.SAMPLERS),
                   help=options.describe("sampler"))
    p.add_argument("--guidance", type=float, default=options.default("guidance"), help=options.describe("guidance"))
    p.add_argument("--seed", type=int, default=options.default("seed"), help=options.describe("seed"))
    p.add_argument("--model", default=None, help="checkpoint directory for the local engine (default: bundled)")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda (local engine)")
    p.add_argument("--backend", default="auto", help="auto, torch, onnx (local engine)")
    p.add_argument("--threads", type=int, default=None, help="CPU threads for the local engine")
    p.add_argument("--stats-every", type=float, default=0.0, metavar="SECONDS",
                   help="print the counters and lags this often (default: once, at exit)")
    p.add_argument("--stats-json", default=None, metavar="FILE",
                   help="at exit, write the counters and lag percentiles to FILE as JSON")
    p.set_defaults(func=run_vmc)
    return p


def run_vmc(args: argparse.Namespace) -> int:
    import logging
    import threading

    from handprior_runtime.engine.session import SessionError, SessionOptions
    from handprior_runtime.integrations.vmc_bridge import Bridge, BridgeConfig

    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    config = BridgeConfig(listen=parse_endpoint(args.listen, "--listen"), send=parse_endpoint(args.send, "--send"),
                          assistant=args.assistant, wrists=args.wrists, fps=args.fps)
    config.validate()
    options = SessionOptions(commit=args.commit, steps=args.steps, sampler=args.sampler, guidance=args.guidance,
                             seed=args.seed)
    try:
        options.validate()
    except SessionError as exc:
        raise ValueError(exc.message) from None
    source = _source(args, options)
    try:
        bridge = Bridge(config, source)
    except BaseException:
        source.close()
        raise
    where = args.url or "the local engine"
    print(f"handprior vmc: listening on {bridge.address[0]}:{bridge.address[1]}, sending to "
          f"{config.send[0]}:{config.send[1]}{' as an assistant (generated bones only)' if config.assistant else ''}; "
          f"hands from {where}", flush=True)
    signal.signal(signal.SIGTERM, _interrupt)
    # A shell starts background jobs with SIGINT ignored, and Python then installs no
    # KeyboardInterrupt handler: `handprior vmc ... &` could not be stopped with
    # SIGINT (found by the test suite run in the background). Installed explicitly.
    signal.signal(signal.SIGINT, signal.default_int_handler)
    # The receive thread wakes once per datagram (a sender that bundles nothing sends
    # ~60 a frame); with the generator's threads busy in Python each wake-up waits for
    # the GIL up to the switch interval (5 ms by default), long enough for the socket
    # buffer to overflow. 0.5 ms keeps the body moving at a small cost in throughput.
    sys.setswitchinterval(0.0005)
    ticker = None
    if args.stats_every > 0:
        done = threading.Event()

        def tick() -> None:
            while not done.wait(args.stats_every):
                print(f"handprior vmc: {bridge.stats.line()}", flush=True)

        ticker = threading.Thread(target=tick, daemon=True)
        ticker.start()
    try:
        bridge.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        if ticker is not None:
            done.set()
        bridge.close()
        source.close()
    print(f"handprior vmc: {bridge.stats.line()}", flush=True)
    if args.stats_json:
        import json
        from pathlib import Path

        Path(args.stats_json).write_text(json.dumps(bridge.stats.summary(), indent=1))
    return 0


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt  # SIGTERM stops the bridge the way Ctrl-C does: counters printed, sessions closed


def _source(args: argparse.Namespace, options):
    if args.url:
        from handprior_runtime.integrations.vmc_hands import RemoteHands

        try:
            return RemoteHands(args.url, options, api_key=args.api_key)
        except Exception as exc:  # refused, bad URL, wrong key: one line, not a traceback
            raise OSError(f"cannot open a session on {args.url}: {type(exc).__name__}: {exc}") from None
    import warnings

    from handprior_runtime.engine.core import EngineConfig, load_engine
    from handprior_runtime.integrations.vmc_hands import LocalHands

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        engine = load_engine(args.model, EngineConfig(device=args.device, backend=args.backend, threads=args.threads))
    return LocalHands(engine, options)


if __name__ == "__main__":
    from handprior_runtime.cli import main

    sys.exit(main(["vmc", *sys.argv[1:]]))
