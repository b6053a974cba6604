"""Reading a multipart upload into memory, bounded: every route that takes files reads them through here."""

from __future__ import annotations

from fastapi import UploadFile

from .problems import ProblemError


def read_upload(f: UploadFile, limit: int, what: str) -> bytes:
    """The file's bytes; 413 when it is larger than `limit` (read at most limit + 1 bytes to know)."""
    data = f.file.read(limit + 1)
    if len(data) > limit:
        raise ProblemError(413, "payload-too-large", f"the {what} is larger than {limit / 2**20:.2f} MB")
    return data
