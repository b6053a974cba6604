"""The job queue of fleet mode (IMITATOR_QUEUE_URL): Dramatiq messages on RabbitMQ, one per enrolment job.

Chosen by measurement (benchmarks/results/queue_choice.md, docs/fleet.md): a worker killed mid-job has its message
requeued by RabbitMQ itself, and enqueue-to-start is a few milliseconds. A message carries only the job id; the job
itself (its input, status, lease) lives in the metadata store, so the broker is a doorbell, not the record: a lost or
doubled message is repaired by service/leases.py and made harmless by the store's claims.

No Dramatiq middleware: its retries and time limits would compete with the job's own lease, attempts and timeout."""

from __future__ import annotations

from typing import Any
from urllib.parse import unquote, urlsplit

ACTOR = "imitator.enrol"
VHOST_HINT = (
    "the default virtual host '/' is written %2F (amqp://user:password@host:5672/%2F) or the path left out, "
    "and a '/' inside a virtual host's name is written %2F too"
)


class QueueUrlError(ValueError):
    """IMITATOR_QUEUE_URL names a virtual host that the broker would not take as meant."""


def check_queue_url(url: str) -> None:
    """Refuse a URL whose path the AMQP client would misread. The client takes the vhost from the first path segment
    only, so `amqp://host:5672//` (Celery's and kombu's way of writing the default vhost) names the vhost '' (which
    does not exist: the worker then never connects) and `/a/b` names 'a'."""
    path = urlsplit(url).path
    if len(path) > 1 and "/" in path[1:]:
        raise QueueUrlError(
            f"IMITATOR_QUEUE_URL: the path {path!r} names the virtual host {unquote(path[1:].split('/')[0])!r} "
            f"to RabbitMQ's clients, not {unquote(path[1:])!r}: {VHOST_HINT}"
        )


def missing_vhost(url: str, timeout_s: float = 3.0) -> str | None:
    """One connection to the broker: its refusal when the URL's virtual host does not exist there, as one line; None
    when it connects, and also when it cannot be reached or refuses the login (the worker retries those, /readyz
    reports them)."""
    import logging

    import pika

    params = pika.URLParameters(url)
    params.connection_attempts, params.retry_delay = 1, 0
    params.socket_timeout = params.stack_timeout = params.blocked_connection_timeout = timeout_s
    # pika logs a refused handshake as a screenful of errors and a traceback; the caller prints the one line
    pika_log = logging.getLogger("pika")
    level = pika_log.level
    pika_log.setLevel(logging.CRITICAL)
    try:
        pika.BlockingConnection(params).close()
    except Exception as e:
        return vhost_refusal(url, e)
    finally:
        pika_log.setLevel(level)
    return None


def vhost_refusal(url: str, error: BaseException) -> str | None:
    """The one-line reason for a broker's refusal of the URL's virtual host as missing (pika's
    ProbableAccessDeniedError with RabbitMQ's "NOT_ALLOWED - vhost ... not found"), or None for any other error."""
    import pika

    if not isinstance(error, pika.exceptions.ProbableAccessDeniedError) or "not found" not in str(error):
        return None
    path = urlsplit(url).path
    vhost = unquote(path.split("/")[1]) if len(path) > 1 else "/"  # as pika.URLParameters reads it
    return f"IMITATOR_QUEUE_URL: the broker has no virtual host {vhost!r}: {VHOST_HINT}"


def rabbitmq(url: str) -> Any:  # a dramatiq RabbitmqBroker (dramatiq ships no types)
    from dramatiq.brokers.rabbitmq import RabbitmqBroker

    return RabbitmqBroker(url=url, middleware=[])


class JobBroker:
    """Sends enrolment jobs (the API, the reaper). Thread-safe: the broker keeps a connection per thread."""

    def __init__(self, url: str, queue_name: str):
        self.broker = rabbitmq(url)
        self.queue_name = queue_name

    def send(self, job_id: str) -> None:
        from dramatiq import Message

        self.broker.enqueue(
            Message(queue_name=self.queue_name, actor_name=ACTOR, args=(job_id,), kwargs={}, options={})
        )

    def close(self) -> None:
        self.broker.close()
