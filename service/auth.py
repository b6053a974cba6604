"""Bearer API keys. Resources belong to the key that created them (stored as a SHA-256 hash);
another key gets 404, never 403, so ids cannot be probed."""

from __future__ import annotations

import hmac
import logging
import os
import secrets
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

from fastapi import Depends, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from .problems import ProblemError
from .settings import ConfigurationError, Settings
from .storage import MetadataStore, atomic_write_bytes, hash_key, legacy_hash_key

log = logging.getLogger("imitator.service")
KEY_FILE_NAME = "api_key"
SECRET_FILE_NAME = "owner_secret"


@dataclass(frozen=True)
class KeyRing:
    secret: bytes
    hashes: tuple[str, ...]
    generated_key_file: Path | None = None
    legacy: tuple[tuple[str, str], ...] = ()  # (unsalted id, keyed id) of each key, to upgrade old databases

    @classmethod
    def of(cls, keys: Sequence[str], secret: bytes, generated_key_file: Path | None = None) -> KeyRing:
        return cls(
            secret,
            tuple(hash_key(k, secret) for k in keys),
            generated_key_file,
            tuple((legacy_hash_key(k), hash_key(k, secret)) for k in keys),
        )

    def upgrade_owners(self, store: MetadataStore) -> int:
        """Rows stored under the old unsalted owner ids move to the keyed ones (idempotent)."""
        return sum(store.rename_owner(old, new) for old, new in self.legacy)

    def owner_for(self, presented: str) -> str | None:
        h = hash_key(presented, self.secret)
        ok = None
        for known in self.hashes:  # constant-time compare against every key
            if hmac.compare_digest(h, known):
                ok = known
        return ok

    def owner_for_header(self, header: str | None) -> str | None:
        """The owner of an Authorization header's bearer key; None when there is none or it is unknown."""
        token = bearer_token(header)
        return self.owner_for(token) if token else None


def load_owner_secret(settings: Settings) -> bytes:
    """The key of the owner-id HMAC: IMITATOR_OWNER_SECRET, else DATA_DIR/owner_secret (generated, 0600).
    Servers sharing one database must share it; changing it orphans every stored resource."""
    if settings.owner_secret:
        return settings.owner_secret.get_secret_value().encode("utf-8")
    path = Path(settings.data_dir) / SECRET_FILE_NAME
    if path.exists():
        secret = path.read_text().strip()
        if secret:
            return secret.encode("ascii")
    secret = secrets.token_hex(32)
    atomic_write_bytes(path, (secret + "\n").encode(), mode=0o600)
    os.chmod(path, 0o600)
    return secret.encode("ascii")


def load_keyring(settings: Settings, announce: Callable[[str], object] | None = None) -> KeyRing:
    """Keys from IMITATOR_API_KEYS; if none, the key in DATA_DIR/api_key, generated (0600) and
    announced once on first start. A non-loopback host without configured keys is refused."""
    if settings.api_keys:
        return KeyRing.of(settings.api_keys, load_owner_secret(settings))
    if not settings.host_is_loopback():
        raise ConfigurationError(
            f"refusing to listen on non-loopback host {settings.host!r} without API keys: "
            "set IMITATOR_API_KEYS (comma-separated) or bind 127.0.0.1"
        )
    path = Path(settings.data_dir) / KEY_FILE_NAME
    if path.exists():
        key = path.read_text().strip()
        if key:
            return KeyRing.of([key], load_owner_secret(settings), path)
    path.parent.mkdir(parents=True, exist_ok=True)
    key = "imk_" + secrets.token_urlsafe(32)
    atomic_write_bytes(path, (key + "\n").encode(), mode=0o600)
    os.chmod(path, 0o600)
    msg = (
        f"Generated an API key (shown once; stored in {path}, mode 0600):\n    {key}\n"
        f"Use it as: Authorization: Bearer <key>. Set IMITATOR_API_KEYS to manage keys yourself."
    )
    (announce or (lambda m: print(m, file=sys.stderr, flush=True)))(msg)
    return KeyRing.of([key], load_owner_secret(settings), path)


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
        raise ProblemError(
            401,
            "unauthorized",
            "missing bearer API key (Authorization: Bearer <key>)",
            headers={"WWW-Authenticate": "Bearer"},
        )
    owner = keyring.owner_for(token)
    if owner is None:
        raise ProblemError(401, "unauthorized", "unknown API key", headers={"WWW-Authenticate": "Bearer"})
    return owner
