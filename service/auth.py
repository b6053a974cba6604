"""Bearer API keys. Resources belong to the key that created them (stored as a SHA-256 hash);
another key gets 404, never 403, so ids cannot be probed."""
from __future__ import annotations

import hmac
import logging
import os
import secrets
import sys
from dataclasses import dataclass
from pathlib import Path

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from .problems import ProblemError
from .settings import ConfigurationError, Settings
from .storage import atomic_write_bytes, hash_key

log = logging.getLogger("imitator.service")
KEY_FILE_NAME = "api_key"


@dataclass(frozen=True)
class KeyRing:
    hashes: tuple[str, ...]
    generated_key_file: Path | None = None

    def owner_for(self, presented: str) -> str | None:
        h = hash_key(presented)
        ok = None
        for known in self.hashes:   # constant-time compare against every key
            if hmac.compare_digest(h, known):
                ok = known
        return ok

    def owner_for_header(self, header: str | None) -> str | None:
        """The owner of an Authorization header's bearer key; None when there is none or it is unknown."""
        token = bearer_token(header)
        return self.owner_for(token) if token else None


def load_keyring(settings: Settings, announce=None) -> KeyRing:
    """Keys from IMITATOR_API_KEYS; if none, the key in DATA_DIR/api_key, generated (0600) and
    announced once on first start. A non-loopback host without configured keys is refused."""
    if settings.api_keys:
        return KeyRing(tuple(hash_key(k) for k in settings.api_keys))
    if not settings.host_is_loopback():
        raise ConfigurationError(
            f"refusing to listen on non-loopback host {settings.host!r} without API keys: "
            "set IMITATOR_API_KEYS (comma-separated) or bind 127.0.0.1")
    path = Path(settings.data_dir) / KEY_FILE_NAME
    if path.exists():
        key = path.read_text().strip()
        if key:
            return KeyRing((hash_key(key),), path)
    path.parent.mkdir(parents=True, exist_ok=True)
    key = "imk_" + secrets.token_urlsafe(32)
    atomic_write_bytes(path, (key + "\n").encode(), mode=0o600)
    os.chmod(path, 0o600)
    msg = (f"Generated an API key (shown once; stored in {path}, mode 0600):\n    {key}\n"
           f"Use it as: Authorization: Bearer <key>. Set IMITATOR_API_KEYS to manage keys yourself.")
    (announce or (lambda m: print(m, file=sys.stderr, flush=True)))(msg)
    return KeyRing((hash_key(key),), path)


_bearer = HTTPBearer(auto_error=False, description="API key from IMITATOR_API_KEYS (or DATA_DIR/api_key)")


def bearer_token(header: str | None) -> str:
    """The key of an `Authorization: Bearer <key>` header, exactly as sent: only the one space after the
    scheme is removed, so "Bearer  key", "key<TAB>" or "key<NBSP>" are other keys, not this one."""
    if not header:
        return ""
    scheme, sep, token = header.partition(" ")
    return token if sep and scheme.lower() == "bearer" else ""


def require_owner(request: Request, creds: HTTPAuthorizationCredentials | None = Depends(_bearer)) -> str:
    """FastAPI dependency: the owner hash of the presented bearer key, or 401. (`creds` only declares the
    scheme in the OpenAPI schema; the header is parsed exactly by bearer_token.)"""
    keyring: KeyRing = request.app.state.keyring
    token = bearer_token(request.headers.get("authorization"))
    if not token:
        raise ProblemError(401, "unauthorized", "missing bearer API key (Authorization: Bearer <key>)",
                           headers={"WWW-Authenticate": "Bearer"})
    owner = keyring.owner_for(token)
    if owner is None:
        raise ProblemError(401, "unauthorized", "unknown API key", headers={"WWW-Authenticate": "Bearer"})
    return owner
