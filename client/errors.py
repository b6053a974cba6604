"""The client's exceptions: one per way a call can fail, each carrying what the server said."""

from __future__ import annotations

from typing import Any

PROBLEM_PREFIX = "urn:imitator:problem:"


class ImitatorError(Exception):
    """Base of every error the client raises."""


class ApiError(ImitatorError):
    """An HTTP error answer: the RFC 9457 problem the service sends (`type`, `title`, `status`, `detail`)."""

    def __init__(
        self,
        status: int,
        type: str = "about:blank",
        title: str = "",
        detail: str = "",
        errors: list | None = None,
        body: Any = None,
        retry_after: str | None = None,
    ):
        self.status, self.type, self.title, self.detail = int(status), type, title, detail
        self.errors, self.body, self.retry_after = errors, body, retry_after
        super().__init__(f"{self.status} {self.slug}: {detail or title}")

    @property
    def slug(self) -> str:
        """`unknown-profile` for `urn:imitator:problem:unknown-profile` (the type itself otherwise)."""
        return self.type[len(PROBLEM_PREFIX) :] if self.type.startswith(PROBLEM_PREFIX) else self.type

    @classmethod
    def from_response(cls, status: int, content: bytes, headers) -> ApiError:
        import json

        retry_after = headers.get("retry-after") if headers is not None else None
        try:
            body = json.loads(content) if content else None
        except ValueError:
            body = None
        if not isinstance(body, dict):  # not a problem document (a proxy's page, say): keep the text
            text = content.decode("utf-8", "replace")[:500] if content else ""
            return cls(status, detail=text, body=text, retry_after=retry_after)
        return cls(
            status,
            str(body.get("type", "about:blank")),
            str(body.get("title", "")),
            str(body.get("detail", "")),
            body.get("errors"),
            body,
            retry_after,
        )


class JobFailed(ImitatorError):
    """An enrolment job ended `failed`; `job` is its last state (its `error`, and `problem` for a bad video)."""

    def __init__(self, job):
        self.job = job
        super().__init__(f"job {job.id} failed: {job.error or job.problem}")


class StreamError(ImitatorError):
    """A `/v1/stream` error frame (`code`, `detail`) and the close code that followed it."""

    def __init__(self, code: str, detail: str, close_code: int | None = None):
        self.code, self.detail, self.close_code = code, detail, close_code
        super().__init__(f"stream error {code}: {detail}" + (f" (close {close_code})" if close_code else ""))
