"""When to retry a request: 429 and 503 answers, after the server's `Retry-After` (bounded)."""

from __future__ import annotations

import email.utils
import time
from dataclasses import dataclass


@dataclass(frozen=True)
class RetryPolicy:
    retries: int = 3  # attempts after the first
    backoff_s: float = 0.5  # without Retry-After: 0.5, 1, 2 ... s
    max_wait_s: float = 30.0  # no single wait longer, whatever Retry-After says
    statuses: tuple[int, ...] = (429, 503)

    def __post_init__(self):
        if self.retries < 0 or self.backoff_s < 0 or self.max_wait_s < 0:
            raise ValueError("retries, backoff_s and max_wait_s must be >= 0")

    def should_retry(self, status: int, attempt: int) -> bool:
        return status in self.statuses and attempt < self.retries

    def delay(self, attempt: int, retry_after: str | None, now: float | None = None) -> float:
        """Seconds to wait before attempt `attempt + 1` (0-based `attempt` just failed)."""
        wait = parse_retry_after(retry_after, now)
        if wait is None:
            wait = self.backoff_s * (2**attempt)
        return min(max(wait, 0.0), self.max_wait_s)


def parse_retry_after(value: str | None, now: float | None = None) -> float | None:
    """Retry-After as seconds: delta-seconds or an HTTP date (RFC 9110 10.2.3); None when absent or unreadable."""
    if value is None:
        return None
    value = value.strip()
    try:
        return float(int(value))
    except ValueError:
        pass
    try:
        when = email.utils.parsedate_to_datetime(value)
    except (TypeError, ValueError):
        return None
    if when is None:
        return None
    return when.timestamp() - (time.time() if now is None else now)
