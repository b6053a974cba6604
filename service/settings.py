"""Service settings, read from the environment (prefix ``IMITATOR_``) or a ``.env`` file.

Every value has a default that works for a local ``make serve`` on the shipped model."""

from __future__ import annotations

import ipaddress
import os
from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, SecretStr, field_validator, model_validator
from pydantic_settings import BaseSettings, NoDecode, SettingsConfigDict

from imitator.assets import default_model_dir, default_run_dir


def default_data_dir() -> Path:
    base = os.environ.get("XDG_DATA_HOME") or str(Path.home() / ".local" / "share")
    return Path(base) / "imitator"


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="IMITATOR_", env_file=".env", extra="ignore")

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    data_dir: Path = Field(default_factory=default_data_dir)
    # Metadata database, e.g. postgresql://user:pass@host/db (psycopg 3) for servers sharing one database.
    # None: SQLite in DATA_DIR/imitator.sqlite3 (no database server).
    database_url: str | None = None
    # Fleet mode (docs/fleet.md): enrolment jobs go to this RabbitMQ (amqp://user:pass@host:5672/vhost) and separate
    # `imitator worker` processes run them. None: the API runs them itself in worker subprocesses (embedded mode).
    queue_url: str | None = None
    queue_name: str = Field("imitator-enrolment", min_length=1, max_length=200, pattern=r"^[A-Za-z0-9_.:-]+$")
    # A worker renews its claim on a running job this often x3; one that stops renewing (killed, host lost) has its
    # job claimed again after this long, up to job_max_attempts claims, then the job fails with the reason.
    lease_s: float = Field(30, gt=0)
    job_max_attempts: int = Field(3, ge=1)
    # A queued job whose message has been on the broker this long is sent again (a message lost by the broker).
    queue_resend_s: float = Field(900, gt=0)
    # Blobs (job inputs, profile versions, animations; service/blobs.py). None: files under DATA_DIR/blobs (in fleet
    # mode a directory every replica and worker mounts). s3://bucket/prefix: an S3-compatible store through boto3,
    # credentials from the standard AWS variables; s3_endpoint_url for MinIO & co (docs/fleet.md).
    blob_url: str | None = None
    s3_endpoint_url: str | None = None
    s3_region: str | None = None
    # Comma-separated bearer keys. Empty: a key is generated at first start and kept in DATA_DIR/api_key.
    api_keys: Annotated[list[str], NoDecode] = Field(default_factory=list)
    # The key of the HMAC that turns API keys into stored owner ids. Empty: DATA_DIR/owner_secret, made once.
    owner_secret: SecretStr | None = None
    # Exported model directory served by the runtime (metadata.json, *.onnx, basis.npz, topology.npz).
    model_dir: Path = Field(default_factory=default_model_dir)
    # Training run directory the enrolment worker adapts from (torch checkpoint); only the worker reads it.
    run_dir: Path = Field(default_factory=default_run_dir)
    max_audio_mb: float = Field(50, gt=0)
    max_clip_mb: float = Field(200, gt=0)
    max_audio_seconds: float = Field(300, gt=0)
    min_clip_seconds: float = Field(3, ge=0)
    max_clip_seconds: float = Field(300, gt=0)
    workers: int = Field(1, ge=0, description="Concurrent enrolment worker processes (0: jobs stay queued).")
    standby_worker: bool = Field(
        True,
        description="Keep one enrolment worker started ahead, its imports (torch, "
        "mediapipe) done, waiting for the next job: a few seconds less to ready per "
        "enrolment, for ~350 MB of memory while idle.",
    )
    job_timeout_s: float = Field(3600, gt=0)
    max_queued_jobs_per_key: int = Field(
        4, ge=1, description="enrolments one API key may have queued or running (more: 429 with Retry-After)"
    )
    threads: int = Field(1, ge=1, description="onnxruntime intra-op threads per animation.")
    max_concurrent_animations: int = Field(1, ge=1)
    alignment_workers: int = Field(
        1,
        ge=0,
        description="processes aligning transcripts (pocketsphinx, which holds the GIL: in the API process it "
        "stalls every request and stream); 0: in the request's thread",
    )
    body_read_timeout_s: float = Field(60, gt=0, description="longest wait for the next piece of a request body")
    body_total_timeout_s: float = Field(900, gt=0, description="longest time a whole request body may take")
    header_timeout_s: float = Field(10, gt=0, description="longest time a request's headers may take to arrive")
    orphan_blob_age_s: float = Field(
        3600, gt=0, description="a blob no row names for this long is deleted (service/blob_reaper.py)"
    )
    shutdown_timeout_s: float = Field(
        10, gt=0, description="on SIGTERM, how long requests in flight may take before they are cut off"
    )
    # Live streams (GET /v1/stream, a WebSocket): admission, compute pool, and when a silent client is dropped.
    max_streams: int = Field(64, ge=1, description="streams served at once (more get a 'busy' error)")
    stream_threads: int = Field(
        default_factory=lambda: max(1, os.cpu_count() or 1),
        ge=1,
        description="threads computing stream frames (one onnxruntime thread each)",
    )
    stream_encoder: Literal["cached", "window"] = Field(
        "cached",
        description="how a stream runs the Whisper encoder: 'cached' keeps each layer's keys/values "
        "(closer to offline, less compute, about 4 MB per stream); 'window' re-runs it on a sliding window per block",
    )
    stream_batch: bool = Field(
        True,
        description="compute the blocks of streams that fall due together in one batch (docs/streaming.md); "
        "false: each stream's blocks alone",
    )
    stream_idle_timeout_s: float = Field(10, gt=0, description="longest wait for a stream's next message")
    stream_slow_timeout_s: float = Field(10, gt=0, description="how far behind real time a stream's audio may fall")
    log_level: str = "info"
    # npm's node_modules with three.js for the web page (`make setup` / `npm ci` installs it in the checkout).
    node_modules_dir: Path = Path("node_modules")
    # Test hook, never set in production: "module:function" the enrolment worker runs instead of
    # imitator.enrolment.pipeline.adapt_and_export (same arguments), so tests can make a job fast, fail or crash.
    test_enrolment_pipeline: str | None = Field(None, pattern=r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*$")
    # Advanced: model.config.AdaptConfig overrides as JSON, e.g. '{"stage1_steps": 100, "threads": 1}'.
    adapt_config: dict = Field(default_factory=dict)

    @field_validator("adapt_config")
    @classmethod
    def _strict_adapt_config(cls, v):
        from imitator.model.config import AdaptConfig  # a plain dataclass module: no torch
        from imitator.model.config_io import ConfigError

        try:
            AdaptConfig.from_dict(v)
        except ConfigError as e:
            raise ValueError(f"IMITATOR_ADAPT_CONFIG: {e}") from None
        return v

    @model_validator(mode="after")
    def _fleet_needs_postgresql(self):
        if self.queue_url:
            scheme = self.queue_url.split("://", 1)[0].lower() if "://" in self.queue_url else ""
            if scheme not in ("amqp", "amqps"):
                raise ValueError("IMITATOR_QUEUE_URL must be a RabbitMQ URL (amqp://user:password@host:5672/vhost)")
            from .broker import check_queue_url

            check_queue_url(self.queue_url)  # `...:5672//` names the vhost '' to the client: refused, saying %2F
            # workers on other hosts share the jobs table: SQLite in one host's data directory cannot be it
            if not (self.database_url or "").lower().startswith(("postgresql", "postgres")):
                raise ValueError("IMITATOR_QUEUE_URL (fleet mode) needs IMITATOR_DATABASE_URL=postgresql://...")
        return self

    @model_validator(mode="after")
    def _blob_config(self):
        _ = self.blob_config  # built for its URL and endpoint checks: at start-up rather than at the first upload
        return self

    @property
    def blob_config(self):
        from .blobs import BlobConfig

        return BlobConfig(url=self.blob_url, s3_endpoint_url=self.s3_endpoint_url, s3_region=self.s3_region)

    @field_validator("api_keys", mode="before")
    @classmethod
    def _split_keys(cls, v):
        if v is None:
            return []
        if isinstance(v, str):
            return [k.strip() for k in v.split(",") if k.strip()]
        return [str(k).strip() for k in v if str(k).strip()]

    @property
    def max_audio_bytes(self) -> int:
        return int(self.max_audio_mb * 1024 * 1024)

    @property
    def max_clip_bytes(self) -> int:
        return int(self.max_clip_mb * 1024 * 1024)

    @property
    def db_path(self) -> Path:
        return Path(self.data_dir) / "imitator.sqlite3"

    def host_is_loopback(self) -> bool:
        return is_loopback(self.host)


def is_loopback(host: str) -> bool:
    if host in ("localhost", "localhost.localdomain"):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


class ConfigurationError(RuntimeError):
    """A setting combination the service refuses to start with."""
