"""``handprior serve``: run the service under uvicorn.

``register(subparsers)`` adds the sub-command to the ``handprior`` parser. Every
flag left out falls back to the environment (``HANDPRIOR_*``) and then to the
defaults of :class:`handprior_server.settings.Settings`.
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import socket
from typing import Any, Callable

from handprior_runtime.engine.precision import PRECISIONS


def register(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "serve", help="run the websocket + REST service",
        description="Serve hand completion: websocket /v1/stream and REST /v1/complete. Settings not given here "
                    "come from HANDPRIOR_* environment variables (e.g. HANDPRIOR_API_KEY, HANDPRIOR_MAX_SESSIONS).")
    p.add_argument("--host", default=None, help="interface to bind (default 127.0.0.1; a public one needs "
                                                "HANDPRIOR_API_KEY or --insecure-bind)")
    p.add_argument("--port", type=int, default=None, help="TCP port (default 8000)")
    p.add_argument("--model", default=None, metavar="DIR", help="model directory (default: the bundled model)")
    p.add_argument("--device", choices=("auto", "cpu", "cuda"), default=None)
    p.add_argument("--backend", choices=("auto", "torch", "onnx"), default=None)
    ctl = p.add_mutually_exclusive_group()
    ctl.add_argument("--adapters", nargs="+", default=None, metavar="DIR",
                     help="control adapter directories trained on the model (handprior train adapter), at most one "
                          "per kind (default: the bundled adapters that fit the model)")
    ctl.add_argument("--no-adapters", action="store_true", help="serve no attribute or text control")
    st = p.add_mutually_exclusive_group()
    st.add_argument("--student", default=None, metavar="DIR",
                    help="distilled student of the model (handprior train student) for sampler 'distilled' / "
                         "'auto' (default: the bundled student where it fits the model)")
    st.add_argument("--no-student", action="store_true", help="no distilled student: 'auto' runs the model's own sampler")
    p.add_argument("--compile", choices=("none", "cached", "aot", "auto", "torch"), default=None,
                   help="compiled denoisers (default auto: those built for this CPU, missing ones built in the "
                        "background while serving; 'aot': build before serving; see handprior compile)")
    p.add_argument("--precision", choices=PRECISIONS, default=None,
                   help="what the denoiser computes in (default auto: bfloat16 on a CPU with native bf16, else "
                        "float32)")
    p.add_argument("--max-sessions", type=int, default=None)
    p.add_argument("--workers", type=int, default=None,
                   help="server processes sharing the port (default: one per core, at most 4, on a CPU, for "
                        "many streams past one process's GIL; 1 on CUDA); the session and completion limits are "
                        "shared among them")
    p.add_argument("--insecure-bind", action="store_true", default=None,
                   help="allow a non-loopback host without an API key (HANDPRIOR_ALLOW_PUBLIC=1)")
    p.add_argument("--log-level", default=None, choices=("critical", "error", "warning", "info", "debug", "trace"))
    p.set_defaults(func=run_serve)
    return p


def settings_from_args(args: argparse.Namespace):
    from .settings import Settings

    given = {
        "host": args.host, "port": args.port, "model": args.model, "device": args.device, "backend": args.backend,
        "max_sessions": args.max_sessions, "workers": args.workers, "allow_public": args.insecure_bind,
        "log_level": args.log_level,
        "adapters": () if args.no_adapters else tuple(args.adapters) if args.adapters else None,
        "student": "none" if args.no_student else args.student, "compile": args.compile,
        "precision": args.precision,
    }
    return Settings(**{k: v for k, v in given.items() if v is not None})


def run_serve(args: argparse.Namespace) -> int:
    """Check everything a start needs (settings, bind, the model, the port) before
    uvicorn runs: a bad one raises here and ``handprior``'s main() reports it as
    one line, not as a startup traceback from inside the server."""
    settings = settings_from_args(args)  # pydantic's ValidationError names the setting
    settings.check_bind()
    serve(settings)
    return 0


def serve(settings) -> None:
    """Bind the port, then serve on it until SIGINT/SIGTERM: in this process, or
    with ``settings.workers`` worker processes that this one hands the
    connections to (server/workers.py)."""
    from .workers import worker_count

    # The worker count resolved once, here, for everything below (an unset one: per core on a CPU).
    settings = settings.model_copy(update={"workers": worker_count(settings)})
    # Bound first (not yet listening): a bad host or a port in use fails at once, not after the model loads.
    sock = _listen(settings.host, settings.port)
    try:
        if settings.workers > 1:
            from .workers import supervise

            supervise(settings, sock)
        else:
            serve_on(settings, sock)
    finally:
        sock.close()


def serve_on(settings, sock: socket.socket | None, on_started: Callable[[Any], None] | None = None,
             announce: bool = True) -> None:
    """Load the model, then run ``create_app(settings)`` under uvicorn on the bound
    ``sock`` (None: no listener; a worker of server/workers.py is handed its
    connections); ``on_started(server)`` once the app has started."""
    import uvicorn

    from .app import build_engine, create_app
    from .transport import AbortableWebSocketProtocol, http_protocol

    engine = build_engine(settings)  # a missing or broken model: CheckpointError, before anything listens
    configure_logging(settings)
    app = create_app(settings, engine_factory=lambda _settings: engine)
    config = uvicorn.Config(
        app, host=settings.host, port=settings.port, log_level=settings.log_level, lifespan="on",
        http=http_protocol(settings.header_timeout_s), ws=AbortableWebSocketProtocol,
        # Frames between max_message_bytes and ws_max_size get a typed 'message_too_large' error;
        # only far larger ones make the websocket library drop the connection (close code 1009).
        ws_max_size=max(4 * settings.max_message_bytes, 1 << 20),
        # No permessage-deflate: compressing costs the event loop about 2 ms per 40 kB JSON hands
        # message (every connection waits for it), and float32 hands barely compress (7.7 -> 7.1 kB).
        ws_per_message_deflate=False,
        timeout_graceful_shutdown=int(settings.shutdown_timeout_s) + 5,
    )
    if announce and sock is not None:  # uvicorn says where it listens only for sockets it binds itself.
        logging.getLogger("uvicorn.error").info("Uvicorn running on http://%s:%d (Press CTRL+C to quit)",
                                                settings.host, sock.getsockname()[1])
    try:
        _DrainingServer(config, app, on_started).run(sockets=[sock] if sock is not None else [])
    except KeyboardInterrupt:
        # uvicorn re-raises the SIGINT it handled once it has shut down cleanly.
        pass


def configure_logging(settings) -> None:
    """The process's log level and format from ``settings.log_level`` (uvicorn's 'trace' is DEBUG here)."""
    logging.basicConfig(level=settings.log_level.upper() if settings.log_level != "trace" else "DEBUG",
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")


def _listen(host: str, port: int) -> socket.socket:
    """A socket bound to (host, port); a port in use is an OSError naming it
    (uvicorn would log it and exit by itself)."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
        family, kind, proto, _, address = infos[0]
        sock = socket.socket(family, kind, proto)
    except OSError as exc:
        raise OSError(f"{host}:{port}: cannot listen there ({exc.strerror or exc})") from None
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(address)
    except OSError as exc:
        sock.close()
        raise OSError(f"{host}:{port}: cannot listen there ({exc.strerror or exc})") from None
    sock.set_inheritable(True)
    return sock


class _DrainingServer:
    """uvicorn.Server whose shutdown first flushes and closes every websocket
    session with reason 'server_shutdown' (uvicorn would otherwise drop open
    websockets with code 1012 before the app's lifespan shutdown runs)."""

    def __new__(cls, config, app, on_started: Callable[[Any], None] | None = None):
        import uvicorn

        class Server(uvicorn.Server):
            async def startup(self, sockets=None) -> None:
                await super().startup(sockets)
                if on_started is not None and not self.should_exit:  # should_exit: the lifespan failed
                    on_started(self)

            async def shutdown(self, sockets=None) -> None:
                with contextlib.suppress(Exception):
                    await app.state.hub.drain("server_shutdown")
                await super().shutdown(sockets)

        return Server(config)
