"""An unknown route answers 404 whatever the body it announces, and without reading it (issue 35, item 6: a large
body to an unknown route was answered 413). A known path with a method it does not take answers 405 the same way."""

from __future__ import annotations

import json
import socket
import time
from urllib.parse import urlparse

import pytest

from support.service import KEY_A, make_fake_model_dir, running_server, settings_for

# 300 MB announced and none of it sent: a server that waited for the body would not answer in time. (Bytes sent and
# left unread would make the kernel answer the server's close with a reset, which can overtake the response.)
BIG = 300 << 20


@pytest.fixture(scope="module")
def url(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("routes")
    with running_server(settings_for(tmp, make_fake_model_dir(tmp), workers=0)) as u:
        yield u


def _announce(url: str, request_line: str, key: str | None) -> tuple[str, dict, float]:
    """Send headers announcing a BIG body; -> (status line, problem document, seconds until the server closed)."""
    u = urlparse(url)
    auth = f"Authorization: Bearer {key}\r\n" if key else ""
    with socket.create_connection((u.hostname, u.port), timeout=10) as sock:
        sock.sendall(
            (
                f"{request_line} HTTP/1.1\r\nHost: x\r\n{auth}Content-Length: {BIG}\r\n"
                "Content-Type: application/octet-stream\r\n\r\n"
            ).encode()
        )
        t0 = time.perf_counter()
        data = b""
        while True:  # the server answers and closes: nothing more is drained
            chunk = sock.recv(65536)
            if not chunk:
                break
            data += chunk
        took = time.perf_counter() - t0
    head, _, body = data.partition(b"\r\n\r\n")
    lines = head.decode("latin-1").split("\r\n")
    headers = dict(line.lower().split(": ", 1) for line in lines[1:])
    assert headers["content-type"] == "application/problem+json", headers
    return lines[0], json.loads(body), took


@pytest.mark.parametrize("key", [KEY_A, None])
@pytest.mark.parametrize("path", ["/v1/nope", "/nope", "/v1/profiles/p1/enrolment/extra"])
def test_unknown_route_with_a_large_body_is_404(url, path, key):
    status, problem, took = _announce(url, f"POST {path}", key)
    assert status == "HTTP/1.1 404 Not Found", (status, problem)
    assert problem["status"] == 404 and problem["type"] == "urn:imitator:problem:not-found"
    assert took < 5


def test_known_path_with_a_method_it_does_not_take_is_405(url):
    status, problem, took = _announce(url, "PUT /v1/animations", KEY_A)
    assert status == "HTTP/1.1 405 Method Not Allowed", (status, problem)
    assert problem["type"] == "urn:imitator:problem:method-not-allowed" and took < 5


def test_known_route_still_refuses_a_large_body_with_413(url):
    status, problem, _ = _announce(url, "POST /v1/profiles/p1/enrolment", KEY_A)
    assert status.startswith("HTTP/1.1 413") and problem["type"] == "urn:imitator:problem:payload-too-large"
