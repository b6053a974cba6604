"""Per-request access to the app's components (everything hangs off app.state, no module globals)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

from fastapi import Request

from .engine import Engine
from .jobs import Dispatcher
from .metrics import Metrics
from .settings import Settings
from .storage import BlobStore, MetadataStore, ProfileRecord
from .streams import StreamHub

if TYPE_CHECKING:  # annotations only: the runtime's animator module is loaded with the engine
    from imitator.runtime.animator import VersionedProfile


@dataclass
class Services:
    settings: Settings
    store: MetadataStore
    blobs: BlobStore
    engine: Engine
    dispatcher: Dispatcher  # service.jobs.JobDispatcher, or in fleet mode service.leases.FleetDispatcher
    metrics: Metrics
    streams: StreamHub

    def serving_profile(
        self, owner: str, profile_id: str
    ) -> tuple[ProfileRecord, Path | VersionedProfile | None] | None:
        """The key's profile and the directory of its serving version (None while it has none: the generic
        style serves); None when the key owns no such profile."""
        p = self.store.get_profile(owner, profile_id)
        if p is None:
            return None
        if not p.version_key:
            return p, None
        # the version read from the (shared) database on every request keys the replica's decoder cache: a version
        # another host published is used by this replica's next animation (runtime.animator.VersionedProfile)
        from imitator.runtime.animator import VersionedProfile

        return p, VersionedProfile(self.blobs.local_path(p.version_key), p.id, p.version)


def services(request: Request) -> Services:
    return request.app.state.services
