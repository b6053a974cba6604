"""Reliability (chaos) attacks against the REAL service (`python -m imitator serve` as a subprocess), shared by
tests/test_reliability.py (which asserts on them) and `python -m benchmarks reliability` (which writes
benchmarks/results/reliability.json and .md).

Each attack returns an `Outcome`: how many requests or sessions it tried, how many got a 5xx, how many hung (no
answer within the attack's deadline), the server's peak RSS while it ran (sampled from /proc/PID/status every
20 ms, and VmHWM), and how long /healthz took to answer 200 again afterwards.
"""

from __future__ import annotations

import asyncio
import base64
import os
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
EXPORT = ROOT / "assets" / "default_model" / "export"
KEY = "reliability-key-" + "a" * 16


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rss_mb(pid: int) -> tuple[float, float]:
    """(VmRSS, VmHWM) of a process in MiB."""
    got = {}
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            k, _, v = line.partition(":")
            if k in ("VmRSS", "VmHWM"):
                got[k] = int(v.split()[0]) / 1024.0
    return got.get("VmRSS", 0.0), got.get("VmHWM", 0.0)


class Server:
    """One `imitator serve` process on a free loopback port, with its own data directory."""

    def __init__(self, root: Path, model_dir: Path = EXPORT, env: dict | None = None, user: str | None = None):
        self.root = Path(root)
        self.data_dir = self.root / "data"
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        run_dir = self.root / "run"
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "config.json").write_text("{}")
        pythonpath = [str(ROOT)] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]
        self.env = {k: v for k, v in os.environ.items() if not k.startswith("IMITATOR_")}
        self.env.update(
            PYTHONPATH=os.pathsep.join(pythonpath),
            IMITATOR_DATA_DIR=str(self.data_dir),
            IMITATOR_MODEL_DIR=str(model_dir),
            IMITATOR_RUN_DIR=str(run_dir),
            IMITATOR_API_KEYS=KEY,
            IMITATOR_PORT=str(self.port),
            IMITATOR_HOST="127.0.0.1",
            IMITATOR_LOG_LEVEL="warning",
            IMITATOR_WORKERS="0",
        )
        self.env.update(env or {})
        self.user = user
        self.log = self.root / "server.log"
        self.proc: subprocess.Popen | None = None

    def start(self, timeout_s: float = 120.0) -> float:
        cmd = [sys.executable, "-m", "imitator", "serve"]
        if self.user:  # a non-root user, for whom file permissions are enforced
            import pwd

            pw = pwd.getpwnam(self.user)
            cmd = ["setpriv", f"--reuid={pw.pw_uid}", f"--regid={pw.pw_gid}", "--clear-groups", *cmd]
        with open(self.log, "ab") as f:
            self.proc = subprocess.Popen(
                cmd, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=self.env, cwd=str(self.root)
            )
        return self.wait_healthy(timeout_s)

    @property
    def pid(self) -> int:
        assert self.proc is not None
        return self.proc.pid

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def tail(self, n: int = 3000) -> str:
        return self.log.read_text(errors="replace")[-n:] if self.log.exists() else ""

    def wait_healthy(self, timeout_s: float = 120.0) -> float:
        import httpx

        t0 = time.monotonic()
        while True:
            if not self.alive():
                raise RuntimeError(f"the server exited ({self.proc.returncode}):\n{self.tail()}")
            try:
                if httpx.get(self.url + "/healthz", timeout=2.0).status_code == 200:
                    return time.monotonic() - t0
            except httpx.HTTPError:
                pass
            if time.monotonic() - t0 > timeout_s:
                raise RuntimeError(f"the server did not answer /healthz within {timeout_s:g} s:\n{self.tail()}")
            time.sleep(0.05)

    def stop(self, grace_s: float = 15.0) -> int | None:
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(grace_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        return self.proc.returncode


@contextmanager
def server(root: Path | None = None, **kw) -> Iterator[Server]:
    with tempfile.TemporaryDirectory(prefix="imitator-chaos-") as tmp:
        s = Server(Path(root or tmp), **kw)
        try:
            s.start()
            yield s
        finally:
            s.stop()


class RssSampler:
    """The server's VmRSS sampled every 20 ms in a thread, while an attack runs."""

    def __init__(self, pid: int):
        self.pid = pid
        self.base = rss_mb(pid)[0]
        self.peak = self.base
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self.peak = max(self.peak, rss_mb(self.pid)[0])
            except OSError:
                return
            time.sleep(0.02)

    def __enter__(self) -> RssSampler:
        self._t.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._t.join(5)


@dataclass
class Outcome:
    attack: str
    tried: int = 0
    status: dict = field(default_factory=dict)  # what each try ended with -> count
    server_5xx: int = 0
    hangs: int = 0
    rss_before_mb: float = 0.0
    peak_rss_mb: float = 0.0
    recover_s: float = 0.0
    notes: str = ""

    def count(self, what: str) -> None:
        self.status[what] = self.status.get(what, 0) + 1
        # a 503 (with Retry-After) is the answer for a full server or storage that is down; any other 5xx, and a
        # stream's 1011, is a failure of the server
        if (what.startswith("http 5") and what != "http 503") or what == "ws 1011":
            self.server_5xx += 1
        if what == "hang":
            self.hangs += 1

    def row(self) -> dict:
        return asdict(self)


def run_attack(srv: Server, name: str, attack: Callable[[Server, Outcome], None]) -> Outcome:
    """Run one attack with the RSS sampler on, then time how long /healthz takes to answer again."""
    out = Outcome(name)
    with RssSampler(srv.pid) as rss:
        attack(srv, out)
    out.rss_before_mb, out.peak_rss_mb = round(rss.base, 1), round(rss.peak, 1)
    out.recover_s = round(srv.wait_healthy(60.0), 3)
    return out


# ------------------------------------------------------------------ WebSocket frames by hand
def _ws_handshake(path: str, headers: dict | None = None) -> bytes:
    lines = [
        f"GET {path} HTTP/1.1",
        "Host: 127.0.0.1",
        "Upgrade: websocket",
        "Connection: Upgrade",
        "Sec-WebSocket-Key: " + base64.b64encode(os.urandom(16)).decode(),
        "Sec-WebSocket-Version: 13",
        *(f"{k}: {v}" for k, v in (headers or {}).items()),
    ]
    return ("\r\n".join(lines) + "\r\n\r\n").encode()


def ws_frame_header(length: int, opcode: int = 0x1) -> bytes:
    """A final, masked client frame's header with an all-zero mask (the payload goes as it is)."""
    if length < 126:
        head = struct.pack("!BB", 0x80 | opcode, 0x80 | length)
    elif length < 1 << 16:
        head = struct.pack("!BBH", 0x80 | opcode, 0x80 | 126, length)
    else:
        head = struct.pack("!BBQ", 0x80 | opcode, 0x80 | 127, length)
    return head + b"\0\0\0\0"


def ws_frame(payload: bytes, opcode: int = 0x1) -> bytes:
    return ws_frame_header(len(payload), opcode) + payload


async def _read_head(reader: asyncio.StreamReader) -> tuple[int, bytes]:
    head = await reader.readuntil(b"\r\n\r\n")
    return int(head.split(b" ", 2)[1]), head


async def _close_code(reader: asyncio.StreamReader) -> int | None:
    """Read server frames until a close frame (its code) or EOF (None)."""
    while True:
        b0, b1 = await reader.readexactly(2)
        n = b1 & 0x7F
        if n == 126:
            (n,) = struct.unpack("!H", await reader.readexactly(2))
        elif n == 127:
            (n,) = struct.unpack("!Q", await reader.readexactly(8))
        payload = await reader.readexactly(n)
        if b0 & 0x0F == 0x8:
            return struct.unpack("!H", payload[:2])[0] if len(payload) >= 2 else 1005


async def ws_session(
    port: int, first_message: bytes, headers: dict | None = None, deadline_s: float = 30.0, opcode: int = 0x1
) -> str:
    """Open /v1/stream, send one message (`first_message`, streamed in 256 KiB pieces), and say how it ended:
    'http <status>' (upgrade refused), 'ws <close code>', 'closed' (EOF or reset, no close frame), or 'hang'."""

    async def go() -> str:
        reader, writer = await asyncio.open_connection("127.0.0.1", port, limit=1 << 20)
        try:
            writer.write(_ws_handshake("/v1/stream", headers))
            status, _ = await _read_head(reader)
            if status != 101:
                return f"http {status}"
            closing = asyncio.ensure_future(_close_code(reader))  # read while sending: a close can come first
            try:
                writer.write(ws_frame_header(len(first_message), opcode))
                view = memoryview(first_message)
                for i in range(0, len(view), 256 * 1024):
                    if closing.done():
                        break
                    writer.write(view[i : i + 256 * 1024])
                    await writer.drain()
            except (ConnectionError, OSError):
                pass  # the server stopped reading: its close frame may already be here
            try:
                code = await closing
            except (asyncio.IncompleteReadError, ConnectionError, OSError):
                return "closed"
            return f"ws {code}"
        finally:
            writer.close()

    try:
        return await asyncio.wait_for(go(), deadline_s)
    except TimeoutError:
        return "hang"
    except (ConnectionError, OSError, asyncio.IncompleteReadError):
        return "closed"


# ------------------------------------------------------------------ the attacks
def keyless_ws_flood(clients: int = 90, frame_mb: int = 16) -> Callable[[Server, Outcome], None]:
    """Issue 35 (1): clients without a key each send one `frame_mb` MiB text frame on /v1/stream."""
    payload = b"a" * (frame_mb << 20)

    def attack(srv: Server, out: Outcome) -> None:
        async def all_of_them() -> list[str]:
            return await asyncio.gather(*(ws_session(srv.port, payload, deadline_s=60.0) for _ in range(clients)))

        for what in asyncio.run(all_of_them()):
            out.tried += 1
            out.count(what)

    return attack


def bad_key_ws(clients: int = 10) -> Callable[[Server, Outcome], None]:
    """A wrong bearer key on the upgrade, at once from `clients`: refused with HTTP 403 before the upgrade, so no
    WebSocket opens and the 64 KiB frame that would follow is never sent."""

    def attack(srv: Server, out: Outcome) -> None:
        async def all_of_them() -> list[str]:
            hdr = {"Authorization": "Bearer wrong-key"}
            return await asyncio.gather(
                *(ws_session(srv.port, b"a" * (64 << 10), headers=hdr, deadline_s=30.0) for _ in range(clients))
            )

        for what in asyncio.run(all_of_them()):
            out.tried += 1
            out.count(what)

    return attack


def deep_json_start(depth: int = 200_000, with_key: bool = False) -> Callable[[Server, Outcome], None]:
    """A start message nested `depth` levels deep (issue 35 (1): gave 1011 and 20 log lines)."""

    def attack(srv: Server, out: Outcome) -> None:
        hdr = {"Authorization": f"Bearer {KEY}"} if with_key else None
        for body in (b"[" * depth, b'{"a":' * (depth // 5) + b"1" + b"}" * (depth // 5)):
            out.tried += 1
            out.count(asyncio.run(ws_session(srv.port, body, headers=hdr, deadline_s=30.0)))

    return attack


# ------------------------------------------------------------------ transcript alignment beside a live stream
TRANSCRIPT = "the quick brown fox jumps over the lazy dog near the river bank while we wait for the train "


def _speech_wav(seconds: float) -> bytes:
    from harness.audio import speech, wav_bytes

    return wav_bytes(speech(seconds))


def live_stream(url: str, seconds: float, result: dict, started: threading.Event) -> None:
    """A real-time client: 100 ms pcm_s16le chunks for `seconds`, then end. result: the largest gap between two
    frames messages (s), frames received, the end message's stats."""
    import json

    import numpy as np
    from websockets.sync.client import connect

    from harness.audio import speech

    pcm = (np.clip(speech(seconds), -1, 1) * 32767).astype("<i2").tobytes()
    chunk = 3200  # 100 ms of 16-bit samples
    arrivals: list[float] = []
    with connect(
        url.replace("http://", "ws://") + "/v1/stream",
        additional_headers={"Authorization": f"Bearer {KEY}"},
        max_size=None,
    ) as ws:
        ws.send(json.dumps({"type": "start"}))
        assert json.loads(ws.recv(timeout=30))["type"] == "header"

        def reader() -> None:
            while True:
                msg = json.loads(ws.recv(timeout=60))
                if msg["type"] == "frames":
                    arrivals.append(time.monotonic())
                if msg["type"] in ("end", "error"):
                    result["end"] = msg
                    return

        t = threading.Thread(target=reader, daemon=True)
        t.start()
        t0 = time.monotonic()
        started.set()
        for i in range(0, len(pcm), chunk):
            time.sleep(max(0.0, t0 + i / 32000 - time.monotonic()))  # real time
            ws.send(pcm[i : i + chunk])
        ws.send(json.dumps({"type": "end"}))
        t.join(60)
    gaps = np.diff(arrivals) if len(arrivals) > 1 else np.zeros(1)
    result.update(max_gap_s=float(gaps.max()), frames_messages=len(arrivals))


def text_animation_beside_stream(audio_s: float = 120.0, stream_s: float = 12.0) -> Callable[[Server, Outcome], None]:
    """Issue 35 (3): one long animation with a long transcript while a live stream runs and /healthz is probed."""

    def attack(srv: Server, out: Outcome) -> None:
        import httpx

        wav = _speech_wav(audio_s)
        text = (TRANSCRIPT * 200)[: int(audio_s * 15)]
        stream: dict = {}
        started = threading.Event()
        st = threading.Thread(target=live_stream, args=(srv.url, stream_s, stream, started), daemon=True)
        st.start()
        started.wait(30)
        time.sleep(1.0)
        anim: dict = {}

        def animate() -> None:
            try:
                r = httpx.post(
                    srv.url + "/v1/animations",
                    files={"audio": ("a.wav", wav)},
                    data={"format": "npz", "text": text},
                    headers={"Authorization": f"Bearer {KEY}"},
                    timeout=300,
                )
                anim["status"] = r.status_code
            except httpx.HTTPError as e:
                anim["status"] = repr(e)

        at = threading.Thread(target=animate, daemon=True)
        at.start()
        waits = []
        with httpx.Client(base_url=srv.url, timeout=30) as c:
            while at.is_alive() or st.is_alive():
                t0 = time.monotonic()
                try:
                    c.get("/healthz")
                except httpx.HTTPError:
                    waits.append(30.0)
                    out.count("hang")
                else:
                    waits.append(time.monotonic() - t0)
                time.sleep(0.1)
        at.join(300)
        st.join(60)
        out.tried += 1 + 1 + len(waits)
        out.count(f"http {anim.get('status')}")
        out.count("stream " + str(stream.get("end", {}).get("type")))
        out.status["healthz_max_s"] = round(max(waits), 3)
        out.status["stream_max_gap_s"] = round(stream.get("max_gap_s", 99.0), 3)
        out.status["stream_late_frames"] = stream.get("end", {}).get("stats", {}).get("late_frames")

    return attack


def concurrent_text_animations(n: int = 32, audio_s: float = 2.0) -> Callable[[Server, Outcome], None]:
    """Issue 35 (3): `n` short text animations at once (each request thread used to keep its own aligner)."""

    def attack(srv: Server, out: Outcome) -> None:
        import httpx

        wav = _speech_wav(audio_s)

        async def all_of_them() -> list:
            async with httpx.AsyncClient(base_url=srv.url, timeout=300) as c:

                async def one():
                    try:
                        r = await c.post(
                            "/v1/animations",
                            files={"audio": ("a.wav", wav)},
                            data={"format": "npz", "text": TRANSCRIPT[:40]},
                            headers={"Authorization": f"Bearer {KEY}"},
                        )
                        return f"http {r.status_code}"
                    except httpx.TimeoutException:
                        return "hang"
                    except httpx.HTTPError:
                        return "closed"

                return await asyncio.gather(*(one() for _ in range(n)))

        for what in asyncio.run(all_of_them()):
            out.tried += 1
            out.count(what)

    return attack


# ------------------------------------------------------------------ the earlier probe's cases (issue 17) and more
def _http(c, method: str, path: str, out: Outcome, **kw) -> None:
    import httpx

    out.tried += 1
    try:
        r = c.request(method, path, **kw)
    except httpx.TimeoutException:
        out.count("hang")
        return
    except httpx.HTTPError:
        out.count("closed")
        return
    out.count(f"http {r.status_code}")


def _auth(key: str = KEY) -> dict:
    return {"Authorization": f"Bearer {key}"}


def _npz_bomb(frames: int = 108_000, v: int = 468) -> bytes:
    """Deflated zeros declaring (frames, v, 3) float32: an hour at 30 fps, 606 MB inflated, ~600 KB sent."""
    import io
    import zipfile

    import numpy as np

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        shape, n = (frames, v, 3), frames * v * 3 * 4
        header = {"descr": "<f4", "fortran_order": False, "shape": shape}
        with zf.open("vertices.npy", "w", force_zip64=True) as f:
            np.lib.format.write_array_header_1_0(f, header)
            zeros = bytes(1 << 22)
            while n > 0:
                f.write(zeros[: min(n, len(zeros))])
                n -= len(zeros)
    return buf.getvalue()


def zip_bomb(srv: Server, out: Outcome) -> None:
    import httpx

    bomb = _npz_bomb()
    with httpx.Client(base_url=srv.url, timeout=60, headers=_auth()) as c:
        pid = c.post("/v1/profiles", json={"name": "bomb"}).json()["id"]
        for _ in range(3):
            _http(
                c,
                "POST",
                f"/v1/profiles/{pid}/enrolment",
                out,
                files={"clip": ("c.npz", bomb), "audio": ("a.wav", _speech_wav(4.0))},
            )


def unauthenticated_upload(srv: Server, out: Outcome) -> None:
    """Headers announcing 245 MB and no (or a wrong) key: 401 before a byte of the body is read."""
    import socket

    for auth_line in ("", "Authorization: Bearer wrong\r\n") * 5:
        out.tried += 1
        with socket.create_connection(("127.0.0.1", srv.port), timeout=10) as sock:
            sock.sendall(
                (
                    f"POST /v1/animations HTTP/1.1\r\nHost: x\r\n{auth_line}Content-Length: {245 << 20}\r\n"
                    "Content-Type: multipart/form-data; boundary=b\r\n\r\n"
                ).encode()
            )
            try:
                head = sock.recv(65536).decode("latin-1")
            except TimeoutError:
                out.count("hang")
                continue
        out.count(f"http {head.split(' ', 2)[1]}" if head.startswith("HTTP/1.1") else "closed")


def slow_headers(srv: Server, out: Outcome, clients: int = 8) -> None:
    """Headers a byte a second: closed after IMITATOR_HEADER_TIMEOUT_S."""
    import socket

    def one() -> str:
        with socket.create_connection(("127.0.0.1", srv.port), timeout=10) as sock:
            t0 = time.monotonic()
            for ch in "GET /healthz HTTP/1.1\r\nX-Slow: " + "a" * 100:
                try:
                    sock.sendall(ch.encode())
                    sock.settimeout(0.5)
                    if sock.recv(1024) == b"":
                        return "closed"
                except TimeoutError:
                    pass
                except OSError:
                    return "closed"
                if time.monotonic() - t0 > 20:
                    return "hang"
        return "hang"

    results: list[str] = []
    threads = [threading.Thread(target=lambda: results.append(one())) for _ in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    for what in results:
        out.tried += 1
        out.count(what)


def slow_body(srv: Server, out: Outcome, clients: int = 8) -> None:
    """An animation body a byte every 0.3 s: 408 at the body's total deadline."""
    import socket

    def one() -> str:
        with socket.create_connection(("127.0.0.1", srv.port), timeout=10) as sock:
            sock.sendall(
                (
                    f"POST /v1/animations HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {KEY}\r\n"
                    "Content-Length: 100000\r\nContent-Type: multipart/form-data; boundary=b\r\n\r\n"
                    '--b\r\nContent-Disposition: form-data; name="audio"; filename="a.wav"\r\n\r\n'
                ).encode()
            )
            sock.settimeout(0.3)
            t0 = time.monotonic()
            while time.monotonic() - t0 < 20:
                try:
                    sock.sendall(b"x")
                    head = sock.recv(65536)
                except TimeoutError:
                    continue
                except OSError:
                    return "closed"
                return f"http {head.split(b' ', 2)[1].decode()}" if head.startswith(b"HTTP/1.1") else "closed"
        return "hang"

    results: list[str] = []
    threads = [threading.Thread(target=lambda: results.append(one())) for _ in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    for what in results:
        out.tried += 1
        out.count(what)


def second_server_same_data_dir(srv: Server, out: Outcome) -> None:
    """A second `imitator serve` on the same data directory refuses to start; the first is unharmed."""
    import httpx

    env = dict(srv.env, IMITATOR_PORT=str(free_port()))
    out.tried += 1
    try:
        r = subprocess.run(
            [sys.executable, "-m", "imitator", "serve"],
            env=env,
            capture_output=True,
            text=True,
            timeout=60,
            cwd=str(srv.root),
        )
        out.count(
            "refused" if r.returncode != 0 and "in use by another" in r.stderr + r.stdout else f"exit {r.returncode}"
        )
    except subprocess.TimeoutExpired:
        out.count("hang")
    with httpx.Client(base_url=srv.url, timeout=30, headers=_auth()) as c:
        _http(c, "GET", "/v1/profiles", out)


def delete_during_animation(srv: Server, out: Outcome, rounds: int = 4) -> None:
    """An animation in a profile's style while the profile is deleted: a 201 or a 404, never a 5xx."""
    import httpx

    wav = _speech_wav(20.0)
    with httpx.Client(base_url=srv.url, timeout=120, headers=_auth()) as c:
        for _ in range(rounds):
            pid = c.post("/v1/profiles", json={"name": "gone"}).json()["id"]
            t = threading.Thread(
                target=_http,
                args=(c, "POST", "/v1/animations", out),
                kwargs=dict(files={"audio": ("a.wav", wav)}, data={"profile_id": pid, "format": "npz"}),
            )
            t.start()
            time.sleep(0.2)
            _http(c, "DELETE", f"/v1/profiles/{pid}", out)
            t.join(120)


def cross_key(srv: Server, out: Outcome) -> None:
    """Key B asks for key A's profile, job and animation in every way: 404 each (ids cannot be probed)."""
    import httpx

    with httpx.Client(base_url=srv.url, timeout=60) as c:
        pid = c.post("/v1/profiles", json={"name": "a"}, headers=_auth()).json()["id"]
        aid = c.post(
            "/v1/animations", files={"audio": ("a.wav", _speech_wav(1.0))}, data={"format": "npz"}, headers=_auth()
        ).json()["id"]
        other = _auth(OTHER_KEY)
        for _ in range(8):
            for method, path in (
                ("GET", f"/v1/profiles/{pid}"),
                ("DELETE", f"/v1/profiles/{pid}"),
                ("GET", f"/v1/animations/{aid}"),
                ("DELETE", f"/v1/animations/{aid}"),
                ("GET", f"/v1/animations/{aid}/npz"),
                ("GET", f"/v1/jobs/{pid}"),
                ("GET", f"/v1/animations/{aid}/glb"),
            ):
                _http(c, method, path, out, headers=other)
        _http(c, "GET", f"/v1/animations/{aid}", out, headers=_auth())  # still there for its owner


def wrong_keys(srv: Server, out: Outcome) -> None:
    import httpx

    with httpx.Client(base_url=srv.url, timeout=30) as c:
        for header in (f"Bearer  {KEY}", f"Bearer {KEY}x", f"Bearer {KEY[:-1]}", f"Basic {KEY}", "Bearer", ""):
            _http(c, "GET", "/v1/profiles", out, headers={"Authorization": header})


def bad_audio(srv: Server, out: Outcome) -> None:
    """Empty, 8-sample, NaN and not-audio uploads, JSON nested past the parser: 4xx each."""
    import struct

    import httpx
    import numpy as np

    wav = _speech_wav(1.0)
    nan = np.full(16000, np.nan, "<f4").tobytes()
    fmt = struct.pack("<HHIIHH", 3, 1, 16000, 64000, 4, 32)
    body = b"WAVE" + b"fmt " + struct.pack("<I", len(fmt)) + fmt + b"data" + struct.pack("<I", len(nan)) + nan
    nan_wav = b"RIFF" + struct.pack("<I", len(body)) + body
    with httpx.Client(base_url=srv.url, timeout=60, headers=_auth()) as c:
        for data in (b"", wav[:60], nan_wav, b"\x00" * 5000, b"<html>" * 100):  # wav[:60]: 8 samples
            _http(c, "POST", "/v1/animations", out, files={"audio": ("a.wav", data)}, data={"format": "npz"})
        _http(c, "POST", "/v1/profiles", out, content=b"{" * 100_000, headers={"Content-Type": "application/json"})
        _http(c, "POST", "/v1/profiles", out, content=b"[" * 60_000, headers={"Content-Type": "application/json"})


def healthz_under_overload(srv: Server, out: Outcome, n: int = 24) -> None:
    """`n` 5 s animations queue for one inference slot; /healthz keeps answering (its latency is reported)."""
    import httpx

    wav = _speech_wav(5.0)
    done: list[str] = []

    def post() -> None:
        o = Outcome("x")
        with httpx.Client(base_url=srv.url, timeout=300, headers=_auth()) as c:
            _http(c, "POST", "/v1/animations", o, files={"audio": ("a.wav", wav)}, data={"format": "npz"})
        done.extend(o.status)

    threads = [threading.Thread(target=post) for _ in range(n)]
    for t in threads:
        t.start()
    time.sleep(1.0)
    waits = []
    with httpx.Client(base_url=srv.url, timeout=30) as c:
        while any(t.is_alive() for t in threads):
            t0 = time.monotonic()
            _http(c, "GET", "/healthz", out)
            waits.append(time.monotonic() - t0)
            time.sleep(0.2)
    for t in threads:
        t.join(300)
    for what in done:
        out.tried += 1
        out.count(what)
    out.status["healthz_max_s"] = round(max(waits or [0.0]), 3)


def unknown_route_big_body(srv: Server, out: Outcome) -> None:
    import socket

    for path in ("/nope", "/v1/nope", "/v1/profiles/x/y/z") * 3:
        out.tried += 1
        with socket.create_connection(("127.0.0.1", srv.port), timeout=10) as sock:
            sock.sendall(
                (
                    f"POST {path} HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {KEY}\r\n"
                    f"Content-Length: {300 << 20}\r\n\r\n"
                ).encode()
            )
            try:
                head = sock.recv(65536).decode("latin-1")
            except TimeoutError:
                out.count("hang")
                continue
        out.count(f"http {head.split(' ', 2)[1]}" if head.startswith("HTTP/1.1") else "closed")


def enrolment_too_large(srv: Server, out: Outcome) -> None:
    """Issue 35 (2): 16 clips of 60 s each (within the per-clip bound, 960 s in all): refused whole."""
    import io

    import httpx
    import numpy as np

    tpl = (np.random.default_rng(0).standard_normal((468, 3)) * 0.03).astype(np.float32)
    buf = io.BytesIO()
    np.savez_compressed(buf, vertices=np.repeat(tpl[None], 1800, 0), template=tpl)
    wav = _speech_wav(60.0)
    files = [("clip", (f"c{i}.npz", buf.getvalue())) for i in range(16)]
    files += [("audio", (f"a{i}.wav", wav)) for i in range(16)]
    with httpx.Client(base_url=srv.url, timeout=120, headers=_auth()) as c:
        pid = c.post("/v1/profiles", json={"name": "big"}).json()["id"]
        _http(c, "POST", f"/v1/profiles/{pid}/enrolment", out, files=files)


def job_flood(srv: Server, out: Outcome, n: int = 8) -> None:
    """Issue 35 (2): one key queues `n` enrolments (its limit is 4): the rest are 429; then the profiles go, with
    their queued jobs' inputs."""
    import httpx

    from harness.fleet import clip

    files = {"clip": ("c.npz", clip(4.0)), "audio": ("a.wav", _speech_wav(4.0))}
    with httpx.Client(base_url=srv.url, timeout=60, headers=_auth()) as c:
        pids = [c.post("/v1/profiles", json={"name": f"p{i}"}).json()["id"] for i in range(n)]
        for pid in pids:
            _http(c, "POST", f"/v1/profiles/{pid}/enrolment", out, files=files)
        for pid in pids:
            _http(c, "DELETE", f"/v1/profiles/{pid}", out)
    left = list((srv.data_dir / "blobs" / "jobs").glob("*"))
    out.status["job_inputs_left"] = len(left)


def lock_dirs(dirs: list[Path], lock: bool) -> None:
    """Directories the server cannot write to: immutable (chattr +i: EPERM, for root too) when this runs as root,
    else mode 0555 (EACCES for a server run as this same non-root user)."""
    for d in dirs:
        if os.geteuid() == 0:
            subprocess.run(["chattr", "+i" if lock else "-i", str(d)], check=True)
        else:
            d.chmod(0o555 if lock else 0o755)


def unwritable_blobs(srv: Server, out: Outcome) -> None:
    """Issue 35 (4): DATA_DIR/blobs unwritable to the server (run as `nobody`): 503s and not ready, then back."""
    import httpx

    blobs = srv.data_dir / "blobs"
    locked = [d for d in (blobs, blobs / "animations", blobs / ".staging", blobs / "jobs") if d.is_dir()]
    wav = _speech_wav(1.0)
    with httpx.Client(base_url=srv.url, timeout=60, headers=_auth()) as c:
        lock_dirs(locked, True)
        try:
            for _ in range(3):
                _http(c, "POST", "/v1/animations", out, files={"audio": ("a.wav", wav)}, data={"format": "npz"})
                _http(c, "GET", "/readyz", out)
        finally:
            lock_dirs(locked, False)
        t0 = time.monotonic()
        while c.get("/readyz").status_code != 200 and time.monotonic() - t0 < 30:
            time.sleep(0.05)
        out.status["ready_again_s"] = round(time.monotonic() - t0, 3)
        _http(c, "POST", "/v1/animations", out, files={"audio": ("a.wav", wav)}, data={"format": "npz"})


def sigterm_with_trickler(srv: Server, out: Outcome) -> None:
    """Issue 35 (5), last (it stops the server): SIGTERM while a client trickles a body (a live request, within its
    body timeouts); the exit time is noted (IMITATOR_SHUTDOWN_TIMEOUT_S is 3 s here)."""
    import signal

    stop = threading.Event()

    def trickle() -> None:
        import socket

        try:
            with socket.create_connection(("127.0.0.1", srv.port), timeout=5) as sock:
                sock.sendall(
                    (
                        f"POST /v1/animations HTTP/1.1\r\nHost: x\r\nAuthorization: Bearer {KEY}\r\n"
                        "Content-Length: 100000\r\nContent-Type: multipart/form-data; boundary=b\r\n\r\n"
                        '--b\r\nContent-Disposition: form-data; name="audio"; filename="a.wav"\r\n\r\n'
                    ).encode()
                )
                while not stop.is_set():
                    sock.sendall(b"x")
                    time.sleep(0.3)
        except OSError:
            pass

    t = threading.Thread(target=trickle, daemon=True)
    t.start()
    time.sleep(1.0)
    t0 = time.monotonic()
    srv.proc.send_signal(signal.SIGTERM)
    out.tried += 1
    try:
        srv.proc.wait(60)
        out.count(f"exit {srv.proc.returncode}")
    except subprocess.TimeoutExpired:
        out.count("hang")
    out.status["exit_s"] = round(time.monotonic() - t0, 3)
    stop.set()


OTHER_KEY = "reliability-key-" + "b" * 16
SUITE_ENV = {
    "IMITATOR_API_KEYS": f"{KEY},{OTHER_KEY}",
    "IMITATOR_HEADER_TIMEOUT_S": "2",
    "IMITATOR_BODY_READ_TIMEOUT_S": "2",
    "IMITATOR_BODY_TOTAL_TIMEOUT_S": "4",
    "IMITATOR_SHUTDOWN_TIMEOUT_S": "3",
    "IMITATOR_WORKERS": "0",  # enrolment jobs stay queued: the job attacks are about the API
}
# (name, attack, what the tries may end with, the most RSS it may add in MB)
ATTACKS: list[tuple[str, Callable[[Server, Outcome], None], set, float]] = [
    ("zip bomb (issue 17)", zip_bomb, {"http 422"}, 150),
    ("unauthenticated 245 MB upload (17)", unauthenticated_upload, {"http 401"}, 50),
    ("slow-loris headers (17)", slow_headers, {"closed"}, 50),
    ("slow-loris body (17)", slow_body, {"http 408", "closed"}, 50),
    ("second server on the data dir (17)", second_server_same_data_dir, {"refused", "http 200"}, 50),
    ("profile deleted mid-animation (17)", delete_during_animation, {"http 201", "http 204", "http 404"}, 300),
    ("cross-key access (17)", cross_key, {"http 404", "http 200"}, 100),
    ("inexact keys (17)", wrong_keys, {"http 401"}, 50),
    ("bad audio and JSON (17)", bad_audio, {"http 400", "http 413", "http 415", "http 422"}, 100),
    ("healthz under overload (17)", healthz_under_overload, {"http 200", "http 201", "http 503"}, 400),
    ("unknown route, big body (35.6)", unknown_route_big_body, {"http 404"}, 50),
    ("keyless 16 MiB WebSocket frames (35.1)", keyless_ws_flood(90, 16), {"ws 1009", "closed"}, 100),
    ("bad key on the upgrade (35.1)", bad_key_ws(90), {"http 403"}, 50),
    ("start message 200,000 deep (35.1)", deep_json_start(200_000, with_key=True), {"ws 1008"}, 50),
    ("16 x 60 s enrolment clips (35.2)", enrolment_too_large, {"http 422"}, 150),
    ("enrolment job flood (35.2)", job_flood, {"http 202", "http 429", "http 204"}, 150),
    (
        "text animation beside a stream (35.3)",
        text_animation_beside_stream(90.0, 10.0),
        {"http 201", "stream end", "http 200"},
        700,
    ),
    ("32 text animations at once (35.3)", concurrent_text_animations(32), {"http 201", "http 503"}, 300),
    ("blobs unwritable (35.4)", unwritable_blobs, {"http 503", "http 201", "http 200"}, 100),
    # uvicorn re-raises the signal once it has shut down: -15 is its clean exit on SIGTERM
    ("SIGTERM with a trickling client (35.5)", sigterm_with_trickler, {"exit 0", "exit -15"}, 100),
]


def check(out: Outcome, allowed: set, max_rss_mb: float) -> list[str]:
    """What is wrong with an attack's outcome (empty: nothing)."""
    ends = {
        k
        for k in out.status
        if k.startswith(("http ", "ws ", "stream ", "exit ")) or k in ("closed", "refused", "hang")
    }
    bad = []
    if out.hangs:
        bad.append(f"{out.hangs} hung")
    if out.server_5xx:
        bad.append(f"{out.server_5xx} server errors")
    if ends - allowed:
        bad.append(f"unexpected {sorted(ends - allowed)}")
    if out.peak_rss_mb - out.rss_before_mb > max_rss_mb:
        bad.append(f"RSS +{out.peak_rss_mb - out.rss_before_mb:.0f} MB > {max_rss_mb:g}")
    if out.status.get("healthz_max_s", 0) > 1.0:
        bad.append(f"/healthz took {out.status['healthz_max_s']} s")
    if out.status.get("stream_max_gap_s", 0) > 1.0:
        bad.append(f"stream frames stopped for {out.status['stream_max_gap_s']} s")
    if out.status.get("job_inputs_left"):
        bad.append(f"{out.status['job_inputs_left']} job inputs left")
    if out.status.get("exit_s", 0) > 15:
        bad.append(f"exit took {out.status['exit_s']} s")
    return bad


def run_suite(log: Callable[[str], None] = lambda m: None) -> dict:
    """Every attack, in order, against one server (as the current user) in a new temporary directory."""
    import shutil

    root = Path(tempfile.mkdtemp(prefix="imitator-chaos-"))
    try:
        return _run_suite(root, None, log)
    finally:
        shutil.rmtree(root, ignore_errors=True)


def _run_suite(root: Path, user: str | None, log: Callable[[str], None]) -> dict:
    srv = Server(root, model_dir=EXPORT, env=SUITE_ENV, user=user)
    t0 = time.monotonic()
    srv.start()
    srv_ready = srv.wait_healthy()
    rows = []
    try:
        import httpx

        deadline = time.monotonic() + 60
        while httpx.get(srv.url + "/readyz", timeout=10).status_code != 200:
            assert time.monotonic() < deadline, srv.tail()
            time.sleep(0.1)
        for name, attack, allowed, max_rss in ATTACKS:
            a0 = time.monotonic()
            if name.startswith("SIGTERM"):
                out = Outcome(name)
                out.rss_before_mb = out.peak_rss_mb = round(rss_mb(srv.pid)[0], 1)
                attack(srv, out)
            else:
                out = run_attack(srv, name, attack)
            row = out.row()
            row["seconds"] = round(time.monotonic() - a0, 1)
            row["problems"] = check(out, allowed, max_rss)
            rows.append(row)
            log(
                f"{name}: {row['tried']} tried, {row['server_5xx']} 5xx, {row['hangs']} hangs, "
                f"peak {row['peak_rss_mb']} MB, {row['problems'] or 'ok'}"
            )
    finally:
        srv.stop()
    traceback_lines = srv.tail(1_000_000).count("Traceback")
    return {
        "attacks": rows,
        "tried": sum(r["tried"] for r in rows),
        "server_5xx": sum(r["server_5xx"] for r in rows),
        "hangs": sum(r["hangs"] for r in rows),
        "failed": [r["attack"] for r in rows if r["problems"]],
        "server_tracebacks": traceback_lines,
        "run_as": user or "the current user",
        "seconds": round(time.monotonic() - t0, 1),
        "startup_s": round(srv_ready, 2),
        "cpus": os.cpu_count(),
        "load_avg": [round(x, 2) for x in os.getloadavg()],
    }


def markdown(res: dict) -> str:
    lines = [
        "# Reliability (chaos) suite",
        "",
        "`python -m benchmarks reliability` (tests/test_reliability.py asserts the same): each attack against one real "
        "`imitator serve` (the shipped model, run as "
        f"{res['run_as']}; storage made unwritable with chattr +i as root, mode 0555 otherwise), "
        "in order. 5xx counts server errors (a 503 with Retry-After is the answer for a full "
        "server or storage that is down, not one); a hang is a try with no answer within its deadline; peak RSS is "
        "the server process's VmRSS sampled every 20 ms during the attack; recover is the time /healthz then "
        "took to answer 200.",
        "",
        f"{res['tried']} tries, {res['server_5xx']} 5xx, {res['hangs']} hangs, {len(res['failed'])} attacks failing"
        f" their bounds, {res['server_tracebacks']} tracebacks in the server log; {res['seconds']} s in all on "
        f"{res['cpus']} CPUs (load {res['load_avg']}).",
        "",
        "| attack | tried | 5xx | hangs | RSS before -> peak (MB) | recover (s) | outcomes | bounds |",
        "|---|---:|---:|---:|---|---:|---|---|",
    ]
    for r in res["attacks"]:
        outcomes = ", ".join(f"{k}: {v}" for k, v in r["status"].items())
        lines.append(
            f"| {r['attack']} | {r['tried']} | {r['server_5xx']} | {r['hangs']} | {r['rss_before_mb']} -> "
            f"{r['peak_rss_mb']} | {r['recover_s']} | {outcomes} | {'; '.join(r['problems']) or 'ok'} |"
        )
    return "\n".join(lines) + "\n"


def write(res: dict, out_dir: Path) -> None:
    import json

    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "reliability.json").write_text(json.dumps(res, indent=2) + "\n")
    (out_dir / "reliability.md").write_text(markdown(res))
