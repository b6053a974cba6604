"""Request-body size limits enforced at the ASGI level, before and while the body streams in.

* A declared ``Content-Length`` above the route's limit is answered 413 at once; the body is never read.
* A chunked body is counted as it arrives; the moment it passes the limit the app sees a client
  disconnect, anything it tries to send is dropped, and the client gets 413 (uvicorn then closes the
  connection instead of draining the rest).
* A request no route takes (unknown path, or a method the path does not take) goes straight to the
  router's 404 / 405, whatever body it announces and with or without a key; its body is never read and
  the connection is closed after the answer.
"""

from __future__ import annotations

import asyncio
import json
import re
from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Any

from starlette.routing import Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from .problems import PROBLEM_MEDIA_TYPE, problem_body

if TYPE_CHECKING:
    from .settings import Settings

MULTIPART_OVERHEAD = 1024 * 1024  # form boundaries, small fields

# WebSocket (/v1/stream) message cap, enforced by the transport (uvicorn's ws_max_size) from the frame header,
# before any payload is buffered: the largest message the protocol has is a 1 s pcm_f32le chunk (64,000 bytes);
# a start message is under 1 KB. A bigger message closes the connection with 1009. It bounds what a client
# without a key can make the server hold (the token comes in the first message) to this much per connection.
WS_MAX_MESSAGE_BYTES = 256 * 1024
# the JSON text messages (start, end) are parsed only up to this size: a longer one is a protocol error (1008)
WS_MAX_TEXT_BYTES = 8 * 1024


class BodyLimitMiddleware:
    """Also bounds how long the server waits for the next piece of a body (``read_timeout_s``): a client
    that stalls mid-upload gets 408 instead of holding a worker thread forever."""

    def __init__(
        self,
        app: ASGIApp,
        limit_for: Callable[[str, str], int],
        read_timeout_s: float = 60.0,
        authorised: Callable[[str | None], bool] | None = None,
        total_timeout_s: float = 900.0,
    ):
        self.app = app
        self.limit_for = limit_for
        self.read_timeout_s = read_timeout_s
        # the idle timeout alone lets a client send one byte just inside it forever: the body as a whole
        # has a deadline too
        self.total_timeout_s = total_timeout_s
        # uploads under /v1/ need a key: a request without a valid one is answered 401 before its body is
        # read (an anonymous 245 MB upload must not be spooled to disk first)
        self.authorised = authorised

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        if not _routed(scope):
            return await self.app(scope, _no_body, _closing(send))
        limit = self.limit_for(scope["method"], scope["path"])
        declared = None
        for name, value in scope.get("headers", ()):
            if name == b"content-length":
                try:
                    declared = int(value)
                except ValueError:
                    declared = None
        if (
            self.authorised is not None
            and scope["method"] in ("POST", "PUT", "PATCH")
            and scope["path"].startswith("/v1/")
        ):
            auth = None
            for name, value in scope.get("headers", ()):
                if name == b"authorization":
                    auth = value.decode("latin-1")
            if not self.authorised(auth):
                return await _send_problem(
                    send,
                    401,
                    "unauthorized",
                    "missing or unknown bearer API key (Authorization: Bearer <key>)",
                    extra_headers=[(b"www-authenticate", b"Bearer")],
                )
        if declared is not None and declared > limit:
            return await _send_413(send, limit, declared)

        state: dict[str, Any] = {"received": 0, "exceeded": False, "started": False, "timed_out": None}
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.total_timeout_s

        async def limited_receive() -> Message:
            if state["exceeded"] or state["timed_out"]:
                return {"type": "http.disconnect"}
            left = deadline - loop.time()
            try:
                message = await asyncio.wait_for(receive(), min(self.read_timeout_s, max(left, 0.0)))
            except TimeoutError:
                state["timed_out"] = "total" if left <= self.read_timeout_s else "idle"
                return {"type": "http.disconnect"}
            if message["type"] == "http.request":
                state["received"] += len(message.get("body", b""))
                if state["received"] > limit:
                    state["exceeded"] = True
                    return {"type": "http.disconnect"}
            return message

        async def guarded_send(message: Message) -> None:
            if state["exceeded"] or state["timed_out"]:
                return
            if message["type"] == "http.response.start":
                state["started"] = True
            await send(message)

        try:
            await self.app(scope, limited_receive, guarded_send)
        except Exception:
            if not (state["exceeded"] or state["timed_out"]):
                raise
        if state["started"]:
            return
        if state["exceeded"]:
            await _send_413(send, limit, None)
        elif state["timed_out"] == "idle":
            await _send_problem(
                send, 408, "request-timeout", f"the request body stalled for more than {self.read_timeout_s:g} s"
            )
        elif state["timed_out"]:
            await _send_problem(
                send, 408, "request-timeout", f"the request body took longer than {self.total_timeout_s:g} s in all"
            )


def _routed(scope: Scope) -> bool:
    """Whether a route of the app takes this method and path (scope["app"] is the Starlette app, set before
    its middleware runs). Without one, the router answers 404 or 405 and never reads the body."""
    router = getattr(scope.get("app"), "router", None)
    if router is None:
        return True
    return any(route.matches(scope)[0] is Match.FULL for route in router.routes)


async def _no_body() -> Message:
    return {"type": "http.request", "body": b"", "more_body": False}


def _closing(send: Send) -> Send:
    """`send` with `connection: close` on the response: uvicorn then closes the connection instead of
    reading (and discarding) the rest of a body nobody asked for."""

    async def closing_send(message: Message) -> None:
        if message["type"] == "http.response.start":
            headers = [(k, v) for k, v in message.get("headers", ()) if k.lower() != b"connection"]
            message = {**message, "headers": [*headers, (b"connection", b"close")]}
        await send(message)

    return closing_send


async def _send_413(send: Send, limit: int, declared: int | None) -> None:
    mb = limit / (1024 * 1024)
    detail = f"request body is larger than this endpoint's limit of {mb:.2f} MB"
    if declared is not None:
        detail += f" (Content-Length: {declared} bytes)"
    await _send_problem(send, 413, "payload-too-large", detail)


async def _send_problem(
    send: Send, status: int, slug: str, detail: str, extra_headers: Sequence[tuple[bytes, bytes]] = ()
) -> None:
    body = json.dumps(problem_body(status, slug, detail)).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [
                (b"content-type", PROBLEM_MEDIA_TYPE.encode()),
                (b"content-length", str(len(body)).encode()),
                (b"connection", b"close"),
                *extra_headers,
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


_ENROL = re.compile(r"^/v1/profiles/[^/]+/enrolment/?$")


def route_limits(settings: Settings) -> Callable[[str, str], int]:
    small = 64 * 1024
    enrol = settings.max_clip_bytes + settings.max_audio_bytes + MULTIPART_OVERHEAD
    anim = settings.max_audio_bytes + MULTIPART_OVERHEAD

    def limit_for(method: str, path: str) -> int:
        if method == "POST":
            if _ENROL.match(path):
                return enrol
            if path.rstrip("/") == "/v1/animations":
                return anim
            if path.rstrip("/") == "/v1/characters":
                from imitator.runtime.character import CharacterLimits

                return CharacterLimits().max_bytes + MULTIPART_OVERHEAD
        return small

    return limit_for
