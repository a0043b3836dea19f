"""The handprior service: a FastAPI app with the ``/v1/stream`` websocket and REST.

    from handprior_server.app import create_app
    from handprior_server.settings import Settings
    app = create_app(Settings(max_sessions=32))

``handprior serve`` (``handprior_server.cli``) runs it under uvicorn.
"""

__all__ = ["create_app", "Settings"]


def __getattr__(name: str):  # lazy: `import server` stays cheap
    if name == "create_app":
        from .app import create_app

        return create_app
    if name == "Settings":
        from .settings import Settings

        return Settings
    raise AttributeError(name)
