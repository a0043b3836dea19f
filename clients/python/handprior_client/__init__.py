"""Python client for the handprior streaming server (``/v1/stream``).

``Client`` / ``Session``: the async library; ``cli.main(argv)``: ``handprior stream``.
"""

from .client import Client, HandFrames, HandpriorError, Session

__all__ = ["Client", "Session", "HandFrames", "HandpriorError"]
