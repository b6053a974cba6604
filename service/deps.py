"""Per-request access to the app's components (everything hangs off app.state, no module globals)."""
from __future__ import annotations

from dataclasses import dataclass

from fastapi import Request

from .engine import Engine
from .jobs import JobDispatcher
from .metrics import Metrics
from .settings import Settings
from .storage import BlobStore, MetadataStore
from .streams import StreamHub


@dataclass
class Services:
    settings: Settings
    store: MetadataStore
    blobs: BlobStore
    engine: Engine
    dispatcher: JobDispatcher
    metrics: Metrics
    streams: StreamHub


def services(request: Request) -> Services:
    return request.app.state.services
