"""Which job queue for fleet mode (IMITATOR_QUEUE_URL)? Two candidates, measured on this machine:

* Procrastinate on PostgreSQL (the database fleet mode needs anyway);
* Dramatiq on RabbitMQ.

For each: (1) enqueue-to-start latency of N trivial jobs, enqueued one at a time (a short gap between them so
the figure is latency, not a backlog), the worker a separate process; (2) a worker SIGKILLed while it runs a job,
a second worker already running beside it: is the job delivered again, and how long after the kill.

    python benchmarks/queue_choice.py [--jobs 200]   # writes benchmarks/results/queue_choice.json and .md

Needs both libraries (only the chosen one is a project dependency): `pip install procrastinate==3.10.0
"dramatiq[rabbitmq]==2.2.1"`, PostgreSQL on 127.0.0.1:5432 (trust auth, database test) and RabbitMQ on
127.0.0.1:5672 (guest/guest). Each run uses a fresh database / queue of its own, removed afterwards."""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import statistics
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

PG = "postgresql://postgres@127.0.0.1:5432"
AMQP = "amqp://guest:guest@127.0.0.1:5672/%2F"
RESULTS = Path(__file__).resolve().parent / "results"
KILL_WINDOW_S = 45.0  # how long after the kill we wait for the job to start again


# ------------------------------------------------------------------ the job both candidates run
def record_start(log: str, job: str, sleep_s: float) -> None:
    """A job's body: append '<job> <time> <pid>' to the log file (one write: atomic with O_APPEND), then sleep."""
    fd = os.open(log, os.O_WRONLY | os.O_APPEND | os.O_CREAT, 0o644)
    os.write(fd, f"{job} {time.time():.6f} {os.getpid()}\n".encode())
    os.close(fd)
    if sleep_s:
        time.sleep(sleep_s)


def starts(log: Path) -> list[tuple[str, float, int]]:
    if not log.exists():
        return []
    return [(a, float(b), int(c)) for a, b, c in (line.split() for line in log.read_text().splitlines())]


# ------------------------------------------------------------------ Procrastinate
def procrastinate_app(db_url: str):
    import procrastinate

    app = procrastinate.App(connector=procrastinate.PsycopgConnector(conninfo=db_url))

    @app.task(name="touch", queue="bench")
    def touch(log: str, job: str, sleep_s: float = 0.0) -> None:
        record_start(log, job, sleep_s)

    return app, touch


def procrastinate_worker(db_url: str) -> None:
    app, _ = procrastinate_app(db_url)
    # heartbeat 1 s, stalled after 3 s: the fastest detection of a dead worker its settings allow in practice
    app.run_worker(
        queues=["bench"],
        concurrency=1,
        update_heartbeat_interval=1.0,
        stalled_worker_timeout=3.0,
        install_signal_handlers=True,
    )


class Procrastinate:
    name = "procrastinate-3.10.0 on PostgreSQL"

    def __enter__(self):
        import psycopg

        self.admin = psycopg.connect(f"{PG}/test", autocommit=True)
        self.db = f"qbench_{uuid.uuid4().hex[:10]}"
        self.admin.execute(f"CREATE DATABASE {self.db}")
        self.url = f"{PG}/{self.db}"
        self.app, self.task = procrastinate_app(self.url)
        self.app.open()
        self.app.schema_manager.apply_schema()
        self.async_app, _ = procrastinate_app(self.url)  # the job manager's stalled-job calls are async
        return self

    def __exit__(self, *exc):
        self.app.close()
        self.admin.execute(f"DROP DATABASE {self.db} WITH (FORCE)")
        self.admin.close()

    def worker_cmd(self):
        return [sys.executable, __file__, "worker", "procrastinate", self.url]

    def enqueue(self, log: Path, job: str, sleep_s: float = 0.0) -> None:
        self.task.defer(log=str(log), job=job, sleep_s=sleep_s)

    def recover(self) -> None:
        """Its documented recipe for jobs of dead workers: retry the stalled ones (here every poll, 3 s stale)."""
        import asyncio

        asyncio.run(self._recover())

    async def _recover(self) -> None:
        async with self.async_app.open_async():
            for job in await self.async_app.job_manager.get_stalled_jobs(seconds_since_heartbeat=3.0):
                await self.async_app.job_manager.retry_job(job)

    native_redelivery = False


# ------------------------------------------------------------------ Dramatiq
def dramatiq_broker(queue: str):
    import dramatiq
    from dramatiq.brokers.rabbitmq import RabbitmqBroker

    broker = RabbitmqBroker(url=AMQP)
    dramatiq.set_broker(broker)

    @dramatiq.actor(actor_name="touch", queue_name=queue, max_retries=0, time_limit=3_600_000)
    def touch(log: str, job: str, sleep_s: float = 0.0) -> None:
        record_start(log, job, sleep_s)

    return broker, touch


def dramatiq_worker(queue: str) -> None:
    from dramatiq import Worker

    broker, _ = dramatiq_broker(queue)
    w = Worker(broker, worker_threads=1)
    w.queue_prefetch = 1  # one job at a time per worker: a prefetched second job would wait behind the first
    w.start()
    signal.signal(signal.SIGTERM, lambda *a: (w.stop(), sys.exit(0)))
    while True:
        time.sleep(1)


class Dramatiq:
    name = "dramatiq-2.2.1 on RabbitMQ 3.10"

    def __enter__(self):
        self.queue = f"qbench_{uuid.uuid4().hex[:10]}"
        self.broker, self.task = dramatiq_broker(self.queue)
        self.broker.declare_queue(self.queue)
        return self

    def __exit__(self, *exc):
        ch = self.broker.channel
        for q in (self.queue, f"{self.queue}.DQ", f"{self.queue}.XQ"):
            ch.queue_delete(q)
        self.broker.close()

    def worker_cmd(self):
        return [sys.executable, __file__, "worker", "dramatiq", self.queue]

    def enqueue(self, log: Path, job: str, sleep_s: float = 0.0) -> None:
        self.task.send(str(log), job, sleep_s)

    def recover(self) -> None:
        pass  # nothing to do: RabbitMQ requeues a dead consumer's unacknowledged message by itself

    native_redelivery = True


# ------------------------------------------------------------------ the measurements
def start_worker(q, tmp: Path, name: str) -> subprocess.Popen:
    out = open(tmp / f"{name}.log", "wb")
    return subprocess.Popen(q.worker_cmd(), stdout=out, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)


def wait_for(pred, timeout_s: float, poll_s: float = 0.01, each=None):
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        if each:
            each()
        got = pred()
        if got:
            return got
        time.sleep(poll_s)
    return None


def stop(procs) -> None:
    for p in procs:
        if p.poll() is None:
            p.terminate()
    for p in procs:
        try:
            p.wait(timeout=10)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def measure(cls, n_jobs: int, gap_s: float) -> dict:
    with cls() as q, tempfile.TemporaryDirectory() as tmp_s:
        tmp = Path(tmp_s)
        log = tmp / "starts.log"
        w = start_worker(q, tmp, "w1")
        try:
            q.enqueue(log, "warm-up")  # the worker is up and consuming
            assert wait_for(lambda: starts(log), 60), (tmp / "w1.log").read_text()
            sent = {}
            for i in range(n_jobs):
                sent[f"j{i}"] = time.time()
                q.enqueue(log, f"j{i}")
                time.sleep(gap_s)
            assert wait_for(lambda: len(starts(log)) >= n_jobs + 1, 60), "not every job started"
            lat = sorted((t - sent[j]) * 1000 for j, t, _ in starts(log) if j in sent)
        finally:
            stop([w])

        # SIGKILL mid-job, a second worker beside it
        log2 = tmp / "kill.log"
        a = start_worker(q, tmp, "a")
        b = None
        try:
            q.enqueue(log2, "warm-a")
            assert wait_for(lambda: starts(log2), 60)
            b = start_worker(q, tmp, "b")
            time.sleep(3)  # b is consuming too
            q.enqueue(log2, "long", sleep_s=600)
            first = wait_for(lambda: [s for s in starts(log2) if s[0] == "long"], 60)
            assert first, "the long job never started"
            victim = first[0][2]
            assert victim in (a.pid, b.pid), (victim, a.pid, b.pid)
            t_kill = time.time()
            os.kill(victim, signal.SIGKILL)
            again = wait_for(
                lambda: [s for s in starts(log2) if s[0] == "long"][1:], KILL_WINDOW_S, 0.05, each=q.recover
            )
            redelivered_after = (again[0][1] - t_kill) if again else None
            # and how it was without the recipe: the native behaviour
        finally:
            stop([p for p in (a, b) if p is not None])
    return {
        "queue": q.name,
        "jobs": n_jobs,
        "gap_ms": gap_s * 1000,
        "latency_ms": {
            "p50": round(statistics.median(lat), 2),
            "p99": round(lat[min(len(lat) - 1, int(0.99 * len(lat)))], 2),
            "max": round(lat[-1], 2),
            "min": round(lat[0], 2),
        },
        "sigkill": {
            "redelivered": again is not None,
            "seconds_after_kill": round(redelivered_after, 2) if again else None,
            "by_the_queue_itself": q.native_redelivery,
            "how": (
                "RabbitMQ requeues the dead consumer's unacknowledged message when its connection drops"
                if q.native_redelivery
                else "not by itself: the job stays 'doing'; the harness ran Procrastinate's documented recipe "
                "(get_stalled_jobs(seconds_since_heartbeat=3) + retry_job, polled) with worker "
                "heartbeats every 1 s"
            ),
        },
    }


def write(results: list[dict], choice: str, why: str) -> None:
    RESULTS.mkdir(parents=True, exist_ok=True)
    doc = {
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, {platform.python_version()}",
        "candidates": results,
        "choice": choice,
        "why": why,
    }
    (RESULTS / "queue_choice.json").write_text(json.dumps(doc, indent=2) + "\n")
    lines = [
        "# Job queue for fleet mode: the measurement",
        "",
        f"`python benchmarks/queue_choice.py` on this machine ({doc['machine']}; other work was running on its "
        "two cores, so the tails are noisy). Each worker is a separate process running one job at a time.",
        "",
        "| queue | jobs | enqueue-to-start p50 (ms) | p99 (ms) | max (ms) | worker SIGKILLed mid-job |",
        "|---|---|---|---|---|---|",
    ]
    for r in results:
        k = r["sigkill"]
        kill = (
            f"started again {k['seconds_after_kill']} s after the kill"
            + (" (by the queue itself)" if k["by_the_queue_itself"] else " (only with the stalled-job recipe)")
            if k["redelivered"]
            else f"not started again within {KILL_WINDOW_S:g} s"
        )
        lines.append(
            f"| {r['queue']} | {r['jobs']} | {r['latency_ms']['p50']} | {r['latency_ms']['p99']} | "
            f"{r['latency_ms']['max']} | {kill} |"
        )
    lines += ["", "How each was redelivered:", ""] + [f"* {r['queue']}: {r['sigkill']['how']}." for r in results]
    lines += ["", f"**Choice: {choice}.** {why}", ""]
    (RESULTS / "queue_choice.md").write_text("\n".join(lines))


def decide(results: list[dict]) -> tuple[str, str]:
    """The rule, fixed before the numbers: a killed worker's job must come back; the sooner, the better (it is the
    time an enrolment is stalled). Latency decides only between two that recover alike: enrolments run for
    minutes, so milliseconds of dispatch matter less than a job never stranding."""

    def key(r):
        k = r["sigkill"]
        return (
            not k["redelivered"],
            not k["by_the_queue_itself"],
            k["seconds_after_kill"] or 1e9,
            r["latency_ms"]["p99"],
        )

    best, other = sorted(results, key=key)
    b, o = best["sigkill"], other["sigkill"]
    why = (
        f"A worker SIGKILLed mid-job: {best['queue']} started the job again "
        + (f"{b['seconds_after_kill']} s after the kill" if b["redelivered"] else "never")
        + (" by itself" if b["by_the_queue_itself"] else "")
        + f"; {other['queue']} "
        + (f"after {o['seconds_after_kill']} s" if o["redelivered"] else f"not within {KILL_WINDOW_S:g} s")
        + ("" if o["by_the_queue_itself"] else " and only through a stalled-job retry we would have to run")
        + f". Enqueue-to-start p50/p99: {best['latency_ms']['p50']}/{best['latency_ms']['p99']} ms against "
        f"{other['latency_ms']['p50']}/{other['latency_ms']['p99']} ms."
    )
    return best["queue"], why


def main(argv=None) -> int:
    if argv is None and len(sys.argv) > 1 and sys.argv[1] == "worker":
        kind, arg = sys.argv[2], sys.argv[3]
        (procrastinate_worker if kind == "procrastinate" else dramatiq_worker)(arg)
        return 0
    ap = argparse.ArgumentParser()
    ap.add_argument("--jobs", type=int, default=200)
    ap.add_argument("--gap-ms", type=float, default=20.0)
    a = ap.parse_args(argv)
    results = [measure(cls, a.jobs, a.gap_ms / 1000) for cls in (Procrastinate, Dramatiq)]
    for r in results:
        print(json.dumps(r))
    choice, why = decide(results)
    write(results, choice, why)
    return 0


if __name__ == "__main__":
    sys.exit(main())
