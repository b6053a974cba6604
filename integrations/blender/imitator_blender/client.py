"""Where the weights come from: the Imitator service over HTTP (urllib only: nothing to install inside
Blender), or the local `imitator` CLI. Both return the parsed `format=arkit` (or `visemes`) JSON document.

No bpy here, so the transport is tested outside Blender too.
"""

from __future__ import annotations

import json
import mimetypes
import os
import shlex
import subprocess
import tempfile
import urllib.error
import urllib.parse
import urllib.request
import uuid
from dataclasses import dataclass
from pathlib import Path


class ImitatorError(Exception):
    """A failure the user can act on; the message is shown in Blender's report."""


@dataclass(frozen=True)
class Request:
    audio: Path
    format: str = "arkit"  # "arkit" or "visemes"
    profile: str = ""  # service: a profile id; CLI: an exported profile directory
    text: str = ""  # the transcript, optional


def _multipart(fields: dict, files: dict) -> tuple[bytes, str]:
    boundary = "imitator-" + uuid.uuid4().hex
    out = bytearray()
    for name, value in fields.items():
        out += (f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"\r\n\r\n').encode()
        out += str(value).encode("utf-8") + b"\r\n"
    for name, path in files.items():
        ctype = mimetypes.guess_type(path.name)[0] or "application/octet-stream"
        out += (
            f'--{boundary}\r\nContent-Disposition: form-data; name="{name}"; '
            f'filename="{path.name}"\r\nContent-Type: {ctype}\r\n\r\n'
        ).encode()
        out += path.read_bytes() + b"\r\n"
    out += f"--{boundary}--\r\n".encode()
    return bytes(out), f"multipart/form-data; boundary={boundary}"


def _problem_message(e: urllib.error.HTTPError) -> str:
    """The service answers every error with RFC 9457 problem+json: show its title and detail."""
    body = e.read()
    try:
        doc = json.loads(body)
        detail = doc.get("detail") or ""
        if doc.get("errors"):  # request validation: name the fields
            detail += (
                " ("
                + "; ".join(f"{'.'.join(map(str, x.get('loc', [])))}: {x.get('msg', '')}" for x in doc["errors"])
                + ")"
            )
        return f"HTTP {e.code} {doc.get('title', e.reason)}: {detail}".strip()
    except (ValueError, AttributeError):
        return f"HTTP {e.code} {e.reason}: {body[:300].decode('utf-8', 'replace')}"


def _open(req: urllib.request.Request, timeout: float) -> bytes:
    try:
        with urllib.request.urlopen(req, timeout=timeout) as r:
            return r.read()
    except urllib.error.HTTPError as e:
        raise ImitatorError(_problem_message(e)) from None
    except urllib.error.URLError as e:
        raise ImitatorError(f"cannot reach the Imitator service at {req.full_url}: {e.reason}") from None
    except TimeoutError:
        raise ImitatorError(f"the Imitator service did not answer within {timeout:.0f} s ({req.full_url})") from None


def from_service(base_url: str, api_key: str, r: Request, timeout: float = 300.0) -> dict:
    """POST /v1/animations, then GET the document it names (urls[format])."""
    if not r.audio.is_file():
        raise ImitatorError(f"audio file not found: {r.audio}")
    base = base_url.rstrip("/")
    fields = {"format": r.format}
    if r.profile:
        fields["profile_id"] = r.profile
    if r.text:
        fields["text"] = r.text
    body, ctype = _multipart(fields, {"audio": r.audio})
    auth = {"Authorization": f"Bearer {api_key}"} if api_key else {}
    created = json.loads(
        _open(
            urllib.request.Request(
                base + "/v1/animations",
                data=body,
                method="POST",
                headers={"Content-Type": ctype, "Accept": "application/json", **auth},
            ),
            timeout,
        )
    )
    url = urllib.parse.urljoin(base + "/", created["urls"][r.format].lstrip("/"))
    return json.loads(_open(urllib.request.Request(url, headers=auth), timeout))


def from_cli(command: str, r: Request, timeout: float = 600.0) -> dict:
    """`imitator animate AUDIO --out X.json --format arkit [--profile DIR] [--text T]`."""
    if not r.audio.is_file():
        raise ImitatorError(f"audio file not found: {r.audio}")
    argv = shlex.split(command or "imitator")
    with tempfile.TemporaryDirectory(prefix="imitator-blender-") as tmp:
        out = Path(tmp) / f"{r.format}.json"
        args = [*argv, "animate", str(r.audio), "--out", str(out), "--format", r.format]
        if r.profile:
            args += ["--profile", r.profile]
        if r.text:
            args += ["--text", r.text]
        try:
            p = subprocess.run(args, capture_output=True, text=True, timeout=timeout, env=os.environ.copy())
        except FileNotFoundError:
            raise ImitatorError(
                f"the imitator CLI was not found ({argv[0]!r}): set its path in the add-on's "
                "preferences, or set a service URL"
            ) from None
        except subprocess.TimeoutExpired:
            raise ImitatorError(f"the imitator CLI did not finish within {timeout:.0f} s") from None
        if p.returncode != 0:
            tail = (p.stderr or p.stdout).strip().splitlines()[-5:]
            raise ImitatorError(f"imitator animate failed (exit {p.returncode}): " + " | ".join(tail))
        return json.loads(out.read_text())


def fetch(
    r: Request, service_url: str = "", api_key: str = "", cli: str = "imitator", timeout: float | None = None
) -> dict:
    """The service when a URL is set, else the local CLI."""
    if service_url.strip():
        return from_service(service_url.strip(), api_key.strip(), r, timeout or 300.0)
    return from_cli(cli, r, timeout or 600.0)
