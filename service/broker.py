"""The job queue of fleet mode (IMITATOR_QUEUE_URL): Dramatiq messages on RabbitMQ, one per enrolment job.

Chosen by measurement (benchmarks/results/queue_choice.md, docs/fleet.md): a worker killed mid-job has its message
requeued by RabbitMQ itself, and enqueue-to-start is a few milliseconds. A message carries only the job id; the job
itself (its input, status, lease) lives in the metadata store, so the broker is a doorbell, not the record: a lost or
doubled message is repaired by service/leases.py and made harmless by the store's claims.

No Dramatiq middleware: its retries and time limits would compete with the job's own lease, attempts and timeout."""
from __future__ import annotations

ACTOR = "imitator.enrol"


def rabbitmq(url: str):
    from dramatiq.brokers.rabbitmq import RabbitmqBroker
    return RabbitmqBroker(url=url, middleware=[])


class JobBroker:
    """Sends enrolment jobs (the API, the reaper). Thread-safe: the broker keeps a connection per thread."""

    def __init__(self, url: str, queue_name: str):
        self.broker = rabbitmq(url)
        self.queue_name = queue_name

    def send(self, job_id: str) -> None:
        from dramatiq import Message
        self.broker.enqueue(Message(queue_name=self.queue_name, actor_name=ACTOR, args=(job_id,), kwargs={},
                                    options={}))

    def close(self) -> None:
        self.broker.close()
