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
        if what.startswith("http 5") or what in ("ws 1011",):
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
    """A wrong bearer key on the upgrade, then a 64 KiB frame: closed with 4401 without the frame being read."""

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
