"""The uvicorn protocol classes ``handprior serve`` runs, with two guards uvicorn
lacks:

* a header timeout: a connection must finish each request's headers within
  ``header_timeout_s`` (uvicorn arms no timer before the first request, and its
  keep-alive timer restarts on every byte, so a slow-loris client that trickles
  headers would hold its socket for ever); it is answered 408 and closed;
* an abort for the websocket: the app gets ``scope["extensions"]["handprior.abort"]``
  to drop a connection whose client stopped reading (a close frame cannot be
  written to a socket whose buffers are full, and a graceful close would wait
  for ever).
"""

from __future__ import annotations

import asyncio

from uvicorn.protocols.http.auto import AutoHTTPProtocol
from uvicorn.protocols.websockets.websockets_sansio_impl import WebSocketsSansIOProtocol

_TIMEOUT_RESPONSE = b"HTTP/1.1 408 Request Timeout\r\ncontent-length: 0\r\nconnection: close\r\n\r\n"


def http_protocol(header_timeout_s: float) -> type[asyncio.Protocol]:
    """uvicorn's HTTP protocol (httptools, else h11) with the header timeout."""

    class HeaderTimeoutProtocol(AutoHTTPProtocol):  # type: ignore[misc, valid-type]
        _header_timer: asyncio.TimerHandle | None = None

        def connection_made(self, transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            self._arm_header_timer()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            self._arm_header_timer()  # the next request's headers have the same time

        def connection_lost(self, exc: Exception | None) -> None:
            self._disarm_header_timer()
            super().connection_lost(exc)

        def _arm_header_timer(self) -> None:
            self._disarm_header_timer()
            if not self.transport.is_closing():
                self._header_timer = self.loop.call_later(header_timeout_s, self._header_timeout)

        def _disarm_header_timer(self) -> None:
            if self._header_timer is not None:
                self._header_timer.cancel()
                self._header_timer = None

        def _header_timeout(self) -> None:
            self._header_timer = None
            # A request whose headers are complete has a live cycle (its body has its own
            # timeout in the app); an upgraded websocket has another protocol.
            waiting = self.cycle is None or self.cycle.response_complete
            if waiting and self.transport.get_protocol() is self and not self.transport.is_closing():
                self.transport.write(_TIMEOUT_RESPONSE)
                self.transport.close()

    return HeaderTimeoutProtocol


class AbortableWebSocketProtocol(WebSocketsSansIOProtocol):
    """uvicorn's websocket protocol, offering the app an abort of its connection."""

    def handle_connect(self, event) -> None:
        super().handle_connect(event)
        scope = getattr(self, "scope", None)  # unset when the handshake was refused
        if scope is not None:
            scope["extensions"]["handprior.abort"] = {"abort": self.transport.abort}
