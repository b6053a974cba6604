"""uvicorn's HTTP/1.1 protocol with a deadline for request headers.

uvicorn closes an idle keep-alive connection after `timeout_keep_alive`, but a client that has begun a
request and sends its headers a byte at a time holds the connection for as long as it likes (a
slow-loris: 200 s and more were seen). Here every request's headers must be complete within
`header_timeout_s` of the connection opening or of the previous response ending; otherwise the
connection is closed. Bodies have their own limits (service/limits.py: an idle read timeout and a total
deadline).
"""

from __future__ import annotations

import asyncio

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol


def header_deadline_protocol(header_timeout_s: float) -> type:
    """An H11Protocol subclass for uvicorn.Config(http=...), closing connections whose headers are late."""

    class HeaderDeadlineProtocol(H11Protocol):
        _header_timer: asyncio.TimerHandle | None = None

        def _arm_header_deadline(self) -> None:
            if self._header_timer is not None:
                self._header_timer.cancel()
            self._header_timer = self.loop.call_later(header_timeout_s, self._header_deadline_passed)

        def _header_deadline_passed(self) -> None:
            self._header_timer = None
            # the client's side is IDLE until a request's headers are complete (a request being served
            # or an upgraded WebSocket is past IDLE and left alone)
            if not self.transport.is_closing() and self.conn.their_state is h11.IDLE:
                self.logger.info("closing a connection whose request headers took over %.0f s", header_timeout_s)
                self.transport.close()

        # as uvicorn's own H11Protocol: a stream Transport (narrower than BaseProtocol's BaseTransport)
        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            self._arm_header_deadline()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            if not self.transport.is_closing():
                self._arm_header_deadline()

        def connection_lost(self, exc: Exception | None) -> None:
            if self._header_timer is not None:
                self._header_timer.cancel()
                self._header_timer = None
            super().connection_lost(exc)

    return HeaderDeadlineProtocol
