"""Application factory: ``create_app(settings)`` wires settings, storage, auth, engine, jobs and routes.
Nothing is module-global, so tests can run several apps side by side."""

from __future__ import annotations

import logging
import threading
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import FastAPI

from .alignment_pool import ProcessAligner
from .auth import load_keyring
from .blob_reaper import BlobReaper, ReaperThread
from .blobs import open_blob_store
from .datadir import DataDirLock
from .deps import Services
from .engine import Engine
from .jobs import Dispatcher, JobDispatcher
from .limits import BodyLimitMiddleware, route_limits
from .metrics import Metrics, MetricsMiddleware
from .problems import Problem, install_handlers
from .routes import animations, characters, health, jobs, profiles, stream
from .settings import ConfigurationError, Settings
from .sql_store import open_store
from .streams import StreamHub
from .webui import install_web

log = logging.getLogger("imitator.service")

API_DESCRIPTION = """Speech-driven 3D facial animation.

Authenticate with `Authorization: Bearer <API key>`. Profiles, jobs and animations belong to the key
that created them. Errors are RFC 9457 problem details (`application/problem+json`).
"""


def create_app(settings: Settings | None = None, announce: Callable[[str], object] | None = None) -> FastAPI:
    settings = settings or Settings()
    data_dir = Path(settings.data_dir)
    if not data_dir.exists():
        data_dir.mkdir(parents=True, exist_ok=True)
        data_dir.chmod(0o700)  # profiles, speech, key hashes: not for other local users
    if settings.queue_url and not settings.owner_secret:
        # replicas each making their own DATA_DIR/owner_secret (two first starts at once) would hash keys apart
        raise ConfigurationError(
            "fleet mode (IMITATOR_QUEUE_URL) needs IMITATOR_OWNER_SECRET, the same on every API "
            "replica, so that they all map a key to the same owner"
        )
    keyring = load_keyring(settings, announce=announce)  # raises ConfigurationError on unsafe setups
    store = open_store(settings.database_url, settings.db_path)
    upgraded = keyring.upgrade_owners(store)  # databases from before keyed owner ids
    if upgraded:
        log.info("moved %d stored rows to keyed owner ids", upgraded)
    blobs = open_blob_store(data_dir, settings.blob_config)  # files under DATA_DIR/blobs unless IMITATOR_BLOB_URL
    metrics = Metrics(store)
    engine = Engine(
        settings.model_dir,
        threads=settings.threads,
        max_concurrent=settings.max_concurrent_animations,
        run_dir=settings.run_dir,
        max_streams=settings.max_streams,
        on_streams=metrics.streams_active.set,
        aligner=ProcessAligner(settings.alignment_workers) if settings.alignment_workers else None,
    )
    fleet = bool(settings.queue_url)
    dispatcher: Dispatcher
    if fleet:  # fleet mode: jobs go to the queue; `imitator worker` processes run them (docs/fleet.md)
        from .leases import FleetDispatcher

        dispatcher = FleetDispatcher(settings, store, metrics, blobs=blobs)
    else:
        dispatcher = JobDispatcher(settings, store, metrics, blobs=blobs)
    streams = StreamHub(settings.stream_threads, batch=settings.stream_batch)

    data_lock = DataDirLock(data_dir)
    reaper = BlobReaper(store, blobs, settings.orphan_blob_age_s)
    reaper_thread = ReaperThread(reaper, interval_s=settings.orphan_blob_age_s / 4)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        # Embedded: one server per data directory, which owns every job in it. Fleet mode: replicas and workers share
        # the data directory by design; leases in the database say who runs what, so no lock, and no sweep of
        # staging directories that a worker elsewhere is exporting into.
        if not fleet:
            try:
                data_lock.acquire()  # before recovery touches another server's jobs
            except ConfigurationError as e:
                log.error("%s", e)
                raise
            blobs.clean_staging()
        dispatcher.recover()
        try:  # embedded: this server alone writes here and serves nothing yet, so every orphan can go now
            reaper.sweep(now=not fleet)
        except Exception as e:  # a store that is down must not keep the API from starting (503s meanwhile)
            log.warning("blob reaper: start-up sweep skipped: %s", e)
        reaper_thread.start()
        engine.load()
        metrics.model_loaded.set(1 if engine.ready else 0)
        dispatcher.start()
        try:
            yield
        finally:
            dispatcher.stop()
            reaper_thread.stop()
            if engine.aligner is not None:
                engine.aligner.close()
            streams.close()
            data_lock.release()

    # /docs is served from npm's swagger-ui-dist (service/webui.py), not FastAPI's CDN default
    app = FastAPI(
        title="Imitator", version="1", description=API_DESCRIPTION, lifespan=lifespan, docs_url=None, redoc_url=None
    )
    app.state.settings = settings
    app.state.keyring = keyring
    app.state.services = Services(settings, store, blobs, engine, dispatcher, metrics, streams)
    app.state.draining = threading.Event()  # SIGTERM came: take no new enrolment job (routes/profiles.py)

    def begin_shutdown() -> None:  # called from the signal handler (service/cli.py): sets flags, nothing more
        app.state.draining.set()
        drain = getattr(dispatcher, "drain", None)  # embedded mode; a fleet API runs no jobs itself
        if drain is not None:
            drain()

    app.state.begin_shutdown = begin_shutdown
    install_handlers(app)
    app.include_router(health.router)
    app.include_router(profiles.router)
    app.include_router(jobs.router)
    app.include_router(animations.router)
    app.include_router(characters.router)
    app.include_router(stream.router)
    install_web(app, settings)  # the web page at / (static files)
    app.add_middleware(
        BodyLimitMiddleware,
        limit_for=route_limits(settings),
        read_timeout_s=settings.body_read_timeout_s,
        total_timeout_s=settings.body_total_timeout_s,
        authorised=lambda header: keyring.owner_for_header(header) is not None,
    )
    app.add_middleware(MetricsMiddleware, metrics=metrics)

    original_openapi = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = original_openapi()  # which also keeps it in app.openapi_schema
            schema.setdefault("components", {}).setdefault("schemas", {})["Problem"] = Problem.model_json_schema()
            return schema
        return app.openapi_schema

    # FastAPI's documented way to extend the generated schema is to replace this method on the instance
    app.openapi = openapi  # type: ignore[method-assign]
    return app


def app_from_env() -> FastAPI:
    """uvicorn factory: ``uvicorn --factory service.app:app_from_env``."""
    return create_app(Settings())
