"""What /readyz checks besides the model and the data directory, in fleet mode: that the metadata database answers
and that the job broker accepts a connection. A replica that cannot reach either cannot serve (every request reads
the database; enrolments go to the broker), so the load balancer should route around it until they are back.

Each probe is bounded by its driver's own timeout (a black-holed host must not hold the probe for minutes) and
returns None when fine, else a one-line reason."""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .storage import MetadataStore

PROBE_TIMEOUT_S = 3.0


def database_error(store: MetadataStore) -> str | None:
    try:
        store.ping()
        return None
    except Exception as e:  # any driver error: the reason goes to the probe's body and the log
        return f"database unreachable: {_one_line(e)}"


def broker_error(queue_url: str) -> str | None:
    """Open (and close) one AMQP connection: the broker is up and takes our credentials."""
    import pika

    try:
        params = pika.URLParameters(queue_url)
        params.connection_attempts, params.retry_delay = 1, 0
        params.socket_timeout = params.stack_timeout = params.blocked_connection_timeout = PROBE_TIMEOUT_S
        pika.BlockingConnection(params).close()
        return None
    except Exception as e:
        from .broker import vhost_refusal

        return vhost_refusal(queue_url, e) or f"broker unreachable: {_one_line(e) or type(e).__name__}"


def _one_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return (text[0] if text else type(e).__name__)[:300]
