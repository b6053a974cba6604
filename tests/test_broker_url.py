"""IMITATOR_QUEUE_URL's virtual host (issue 35, item 6): `amqp://host:5672//`, Celery's and kombu's way of writing
the default vhost, names the vhost '' to RabbitMQ's clients; `imitator worker` took it and never connected. Such a
URL is refused at start-up, and a vhost the broker does not have is named as such, both saying to write %2F.
Against the real RabbitMQ on 127.0.0.1:5672 (guest/guest)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time

import pytest

from imitator.service.broker import QueueUrlError, check_queue_url, missing_vhost

BROKER = "amqp://guest:guest@127.0.0.1:5672"


def _broker_up() -> bool:
    try:
        socket.create_connection(("127.0.0.1", 5672), timeout=1).close()
        return True
    except OSError:
        return False


needs_broker = pytest.mark.skipif(not _broker_up(), reason="no RabbitMQ on 127.0.0.1:5672")


@pytest.mark.parametrize("path", ["//", "//x", "/a/b"])
def test_a_path_the_client_would_misread_is_refused(path):
    with pytest.raises(QueueUrlError, match="%2F"):
        check_queue_url(BROKER + path)


@pytest.mark.parametrize("path", ["", "/", "/%2F", "/imitator", "/team%2Fa"])
def test_well_written_vhosts_are_accepted(path):
    check_queue_url(BROKER + path)


def test_settings_refuse_the_celery_style_default_vhost():
    from pydantic import ValidationError

    from imitator.service.settings import Settings

    with pytest.raises(ValidationError, match="%2F"):
        Settings(queue_url=BROKER + "//", database_url="postgresql://u:p@127.0.0.1:1/db", owner_secret="s" * 32)
    Settings(queue_url=BROKER + "/%2F", database_url="postgresql://u:p@127.0.0.1:1/db", owner_secret="s" * 32)


@needs_broker
def test_a_vhost_the_broker_lacks_is_named():
    reason = missing_vhost(BROKER + "/no-such-vhost")
    assert reason is not None and "'no-such-vhost'" in reason and "%2F" in reason
    assert missing_vhost(BROKER + "/%2F") is None and missing_vhost(BROKER) is None
    assert missing_vhost("amqp://guest:guest@127.0.0.1:1/%2F") is None  # unreachable: retried, not refused here


@needs_broker
def test_readyz_probe_says_to_write_2f_for_a_missing_vhost():
    from imitator.service.readiness import broker_error

    reason = broker_error(BROKER + "/no-such-vhost")
    assert reason is not None and "%2F" in reason
    assert broker_error(BROKER + "/%2F") is None


@needs_broker
@pytest.mark.parametrize("path", ["//", "/no-such-vhost"])
def test_imitator_worker_exits_saying_to_write_2f(tmp_path, path):
    env = {
        **os.environ,
        "IMITATOR_QUEUE_URL": BROKER + path,
        "IMITATOR_DATABASE_URL": "postgresql://u:p@127.0.0.1:1/db",
        "IMITATOR_OWNER_SECRET": "s" * 32,
        "IMITATOR_DATA_DIR": str(tmp_path / "data"),
    }
    t0 = time.perf_counter()
    p = subprocess.run(
        [sys.executable, "-m", "imitator", "worker"], env=env, capture_output=True, text=True, timeout=60
    )
    assert p.returncode == 2, (p.returncode, p.stderr[-2000:])
    assert "%2F" in p.stderr and "Traceback" not in p.stderr, p.stderr[-2000:]
    if path != "//":  # (a refused setting is printed as pydantic's three-line error, as for any setting)
        assert len([line for line in p.stderr.splitlines() if line.strip()]) == 1, p.stderr[-2000:]
    assert time.perf_counter() - t0 < 30
