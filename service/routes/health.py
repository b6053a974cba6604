from __future__ import annotations

import os
from pathlib import Path

import anyio
from fastapi import APIRouter, Depends, Response
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from .. import readiness
from ..blobs import BlobStore
from ..deps import Services, services
from ..schemas import Health, Ready

router = APIRouter(tags=["operations"])


# healthz and readyz are coroutines: they answer on the event loop, never queued behind the worker
# threads that long animations hold (a liveness probe must not time out because the server is busy)
@router.get("/healthz", response_model=Health, summary="Liveness: the process answers")
async def healthz() -> Health:
    return Health()


@router.get(
    "/readyz",
    response_model=Ready,
    summary="Readiness: the model is loaded, storage is writable, and the database and broker (fleet mode) answer",
    responses={503: {"model": Ready, "description": "not ready (the reason is in detail)"}},
)
async def readyz(svc: Services = Depends(services)) -> JSONResponse:
    e = svc.engine
    # its own one-thread limiter: a stalled disk holds the probe, not the pool animations run in
    storage_error = await anyio.to_thread.run_sync(_storage_error, Path(svc.settings.data_dir), limiter=_PROBE_LIMITER)
    # and the blob store requests write to (its own directory, which can be unwritable while DATA_DIR is not; or
    # S3: one small put and delete), so a replica that would answer every animation with 503 is not "ready"
    blob_error = await anyio.to_thread.run_sync(_blob_error, svc.blobs, limiter=_PROBE_LIMITER)
    storage_error = "; ".join(r for r in (storage_error, blob_error) if r) or None
    # a database server (IMITATOR_DATABASE_URL) and, in fleet mode, the broker: a replica that cannot reach them
    # cannot serve, so it is taken out of the load balancer until they are back (service/readiness.py)
    db_error = broker_error = None
    if svc.settings.database_url:
        db_error = await anyio.to_thread.run_sync(readiness.database_error, svc.store, limiter=_PROBE_LIMITER)
    if svc.settings.queue_url:
        broker_error = await anyio.to_thread.run_sync(
            readiness.broker_error, svc.settings.queue_url, limiter=_PROBE_LIMITER
        )
    ready = e.ready and storage_error is None and db_error is None and broker_error is None
    reasons = "; ".join(r for r in (e.error, storage_error, db_error, broker_error) if r) or None
    body = Ready(
        status="ready" if ready else "not ready",
        model_loaded=e.ready,
        model_dir=str(e.model_dir),
        model_version=e.model_version,
        enrolment_available=e.enrolment_available,
        storage_writable=storage_error is None,
        database_reachable=None if not svc.settings.database_url else db_error is None,
        broker_reachable=None if not svc.settings.queue_url else broker_error is None,
        detail=reasons,
    )
    return JSONResponse(body.model_dump(), status_code=200 if ready else 503)


_PROBE_LIMITER = anyio.CapacityLimiter(1)


def _storage_error(data_dir: Path) -> str | None:
    """Write, sync and remove a small file in the data directory (where the database and blobs live):
    None when that works, else why not."""
    probe = data_dir / f".readyz-{os.getpid()}"
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            os.write(fd, b"ok")
            os.fsync(fd)
        finally:
            os.close(fd)
        probe.unlink()
        return None
    except OSError as exc:
        return f"storage not writable: {os.strerror(exc.errno) if exc.errno else exc}"


def _blob_error(blobs: BlobStore) -> str | None:
    try:
        blobs.check()
        return None
    except OSError as exc:  # StorageUnavailable and any other I/O error of the store
        return f"blob store not writable: {exc}"


@router.get(
    "/metrics",
    summary="Prometheus metrics",
    response_class=Response,
    responses={200: {"content": {"text/plain": {"schema": {"type": "string"}}}}},
)
def metrics(svc: Services = Depends(services)) -> Response:
    svc.metrics.model_loaded.set(1 if svc.engine.ready else 0)
    return Response(generate_latest(svc.metrics.registry), media_type=CONTENT_TYPE_LATEST)
