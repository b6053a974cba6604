"""Blob storage: the job inputs (the user's clip and speech), profile versions and rendered animations, by key.

Two backends behind one contract (``BlobStore``; tests/test_blobs.py runs the same suite against both):

* ``LocalBlobStore``: files under a directory, ``DATA_DIR/blobs`` by default. In fleet mode that directory is shared
  by every API replica and worker (NFS, a ReadWriteMany volume). This is the default, and what embedded mode uses.
* ``S3BlobStore`` (service/blob_s3.py): an S3-compatible object store through boto3, chosen with
  ``IMITATOR_BLOB_URL=s3://bucket/prefix``. boto3 is imported only then: a default install never loads it.

Keys are relative, slash-separated paths (``jobs/ID/input.npz``, ``profiles/P/versions/JOB``). A key names a file
or, for profile versions, a *directory* of files that is published as a whole (``publish_dir``): readers see the
whole directory or nothing, on both backends. A failure of the storage itself (a read-only or full disk, an
unreachable endpoint, a missing bucket, refused credentials) raises ``StorageUnavailable``, an ``OSError`` with
errno EIO, so the service's storage handler (service/problems.py) answers 503 rather than 500.
"""

from __future__ import annotations

import abc
import builtins
import errno
import logging
import os
import shutil
import tempfile
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, BinaryIO, ClassVar

from pydantic import BaseModel, field_validator

if TYPE_CHECKING:
    from .settings import Settings

STAGING = ".staging"


class StorageUnavailable(OSError):
    """The blob store cannot be used now (its server, bucket, credentials or disk), not the request's fault."""

    def __init__(self, detail: str):
        super().__init__(errno.EIO, detail)
        self.detail = detail

    def __str__(self) -> str:
        return self.detail


class BlobNotFound(LookupError):
    """``open`` of a key that holds no file."""


def check_key(key: str, allow_empty: bool = False) -> str:
    """The same keys on both backends: relative, no empty, ``.`` or ``..`` segment, no backslash. Staging
    directories and the S3 backend's markers (names starting with a dot) are not addressable."""
    k = key.strip("/") if allow_empty else key
    if k == "" and allow_empty:
        return ""
    parts = k.split("/")
    if (
        not k
        or k.startswith("/")
        or "\\" in k
        or "\x00" in k
        or any(p in ("", ".", "..") or p.startswith(".") for p in parts)
    ):
        raise ValueError(f"bad blob key {key!r}")
    return k


class BlobStore(abc.ABC):
    # the method ``list`` shadows the builtin in the class body, so annotations here spell ``builtins.list``
    @abc.abstractmethod
    def put_bytes(self, key: str, data: bytes) -> None:
        """Store data under key, replacing what was there; readers see the old bytes or the new, never a part."""

    def put_file(self, key: str, path: Path) -> None:
        """Store the file at path under key (as put_bytes); the file is consumed. Backends override this to
        move or stream it instead of reading it into memory."""
        path = Path(path)
        self.put_bytes(key, path.read_bytes())
        path.unlink()

    @abc.abstractmethod
    def get_bytes(self, key: str) -> bytes | None:
        """The file's bytes; None when there is none."""

    @abc.abstractmethod
    def open(self, key: str) -> BinaryIO:
        """A binary stream to read the file in pieces (the caller closes it); BlobNotFound when there is none."""

    @abc.abstractmethod
    def exists(self, key: str) -> bool:
        """A file at key, or anything stored under key/."""

    @abc.abstractmethod
    def list(self, prefix: str = "") -> builtins.list[str]:
        """Every file key under the directory prefix (``"jobs"`` and ``"jobs/"`` alike), sorted."""

    @abc.abstractmethod
    def children(self, prefix: str = "") -> builtins.list[str]:
        """The names directly under the directory prefix (``children("jobs")`` -> job ids), sorted."""

    @abc.abstractmethod
    def local_path(self, key: str) -> Path:
        """A local filesystem path with key's content (file or published directory), for code that needs a
        path (onnxruntime, numpy, PyAV). Remote stores fetch it into a local cache; a missing key gives a
        path that does not exist."""

    @abc.abstractmethod
    def new_staging_dir(self, prefix: str) -> Path:
        """An empty local directory to fill and then publish with ``publish_dir``."""

    @abc.abstractmethod
    def publish_dir(self, staging: Path, key: str) -> None:
        """Make a finished staging directory visible under key, all at once; it is consumed. OSError when key
        already holds a directory (an attempt never publishes over another's)."""

    @abc.abstractmethod
    def delete(self, key: str) -> None:
        """Delete a file or everything under key/; missing keys are fine."""

    @abc.abstractmethod
    def clean_staging(self, prefix: str = "") -> None:
        """Remove the staging directories made with ``new_staging_dir(prefix)``; all of them without a prefix."""

    @abc.abstractmethod
    def check(self) -> None:
        """Raise StorageUnavailable unless a small object can be written and removed (a readiness probe)."""

    def describe(self) -> str:
        return type(self).__name__


def atomic_write_bytes(path: Path, data: bytes, mode: int = 0o644) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def _missing_is_fine(function: object, path: str, exc_info: tuple[type[BaseException], BaseException, object]) -> None:
    if not isinstance(exc_info[1], FileNotFoundError):  # removed by someone else meanwhile: fine
        raise exc_info[1]


@contextmanager
def stored_before_row(blobs: BlobStore, key: str) -> Iterator[None]:
    """Around a blob's write and then the insert of the row that names it: when either fails, the blob is deleted
    again, so a refused request leaves no file without a row (a failure to delete it is left to the reaper)."""
    try:
        yield
    except BaseException:
        try:
            blobs.delete(key)
        except OSError as e:
            logging.getLogger("imitator.service").warning("could not delete %s after a failed write: %s", key, e)
        raise


class LocalBlobStore(BlobStore):
    """Files under root. Every write is a temp file in the same directory + ``os.replace``, and a published
    directory is renamed into place, so readers never see a half-written file or directory (also on NFS, where
    rename within one directory tree is atomic on the server)."""

    def __init__(self, root: Path):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        (self.root / STAGING).mkdir(exist_ok=True)

    def describe(self) -> str:
        return f"files under {self.root}"

    def _path(self, key: str) -> Path:
        check_key(key)
        p = (self.root / key).resolve()
        if self.root.resolve() not in p.parents:  # a symlink out of the root
            raise ValueError(f"bad blob key {key!r}")
        return p

    def _dir(self, prefix: str) -> Path:
        k = check_key(prefix, allow_empty=True)
        return self._path(k) if k else self.root

    def put_bytes(self, key: str, data: bytes) -> None:
        atomic_write_bytes(self._path(key), data)

    def put_file(self, key: str, path: Path) -> None:
        dest = self._path(key)
        dest.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.replace(path, dest)  # a staging file: the same filesystem, so an atomic rename
        except OSError as e:
            if e.errno != errno.EXDEV:
                raise
            shutil.copyfile(path, dest.with_name(f".{dest.name}.tmp"))
            os.replace(dest.with_name(f".{dest.name}.tmp"), dest)
            os.unlink(path)

    def get_bytes(self, key: str) -> bytes | None:
        try:
            return self._path(key).read_bytes()
        except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
            return None

    def open(self, key: str) -> BinaryIO:
        try:
            return open(self._path(key), "rb")
        except (FileNotFoundError, IsADirectoryError, NotADirectoryError):
            raise BlobNotFound(key) from None

    def exists(self, key: str) -> bool:
        return self._path(key).exists()

    def list(self, prefix: str = "") -> builtins.list[str]:
        base = self._dir(prefix)
        out: builtins.list[str] = []
        for dirpath, dirnames, filenames in os.walk(base):
            # staging directories, and temp files of writes in progress, are not blobs
            dirnames[:] = [d for d in dirnames if not d.startswith(".")]
            rel = Path(dirpath).relative_to(self.root)
            out.extend(str(rel / f) if str(rel) != "." else f for f in filenames if not f.startswith("."))
        return sorted(out)

    def children(self, prefix: str = "") -> builtins.list[str]:
        base = self._dir(prefix)
        try:
            return sorted(p.name for p in base.iterdir() if not p.name.startswith("."))
        except (FileNotFoundError, NotADirectoryError):
            return []

    def local_path(self, key: str) -> Path:
        return self._path(key)

    def new_staging_dir(self, prefix: str) -> Path:
        return Path(tempfile.mkdtemp(prefix=prefix + ".", dir=self.root / STAGING))

    def publish_dir(self, staging: Path, key: str) -> None:
        dest = self._path(key)
        dest.parent.mkdir(parents=True, exist_ok=True)
        os.replace(staging, dest)  # same filesystem: atomic; fails if dest exists and is non-empty

    def delete(self, key: str) -> None:
        p = self._path(key)
        if p.is_dir():  # a file it cannot remove raises (was ignored: the row went, the files stayed)
            shutil.rmtree(p, onerror=_missing_is_fine)
        else:
            try:
                p.unlink()
            except FileNotFoundError:
                pass

    def clean_staging(self, prefix: str = "") -> None:
        if prefix:
            for d in (self.root / STAGING).glob(f"{prefix}.*"):
                shutil.rmtree(d, ignore_errors=True)
            return
        shutil.rmtree(self.root / STAGING, ignore_errors=True)
        (self.root / STAGING).mkdir(exist_ok=True)

    # the directories writes go to: each can be unwritable on its own (a volume restored with the wrong owner)
    PROBED = ("", STAGING, "animations", "jobs", "profiles")

    def check(self) -> None:
        where = self.root
        try:
            atomic_write_bytes(self.root / STAGING / f".probe-{os.getpid()}", b"ok")  # a write that reaches the disk
            (self.root / STAGING / f".probe-{os.getpid()}").unlink()
            for sub in self.PROBED:
                where = self.root / sub
                if where.is_dir():
                    fd = os.open(where / f".probe-{os.getpid()}", os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
                    os.close(fd)
                    os.unlink(where / f".probe-{os.getpid()}")
        except OSError as e:
            raise StorageUnavailable(f"blob directory {where}: {e.strerror or e}") from e


# ---------------------------------------------------------------- configuration


class BlobConfig(BaseModel):
    """Which backend: ``url`` None -> files under DATA_DIR/blobs; ``s3://bucket[/prefix]`` -> S3BlobStore.
    Credentials are boto3's own chain (AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY / AWS_SESSION_TOKEN, AWS_PROFILE,
    an instance or pod role), never settings of ours."""

    url: str | None = None
    s3_endpoint_url: str | None = None  # MinIO, Ceph RGW, ...; None: AWS's endpoint for the region
    s3_region: str | None = None  # None: AWS_REGION / AWS_DEFAULT_REGION / the profile's

    @field_validator("url")
    @classmethod
    def _scheme(cls, v: str | None) -> str | None:
        if v is None or not v.strip():
            return None
        v = v.strip()
        if not v.startswith("s3://"):
            raise ValueError(
                "IMITATOR_BLOB_URL must be s3://bucket[/prefix] (leave it unset for files under "
                "IMITATOR_DATA_DIR/blobs)"
            )
        bucket, _, prefix = v[len("s3://") :].partition("/")
        if (
            not (3 <= len(bucket) <= 63)
            or not all(c.isalnum() or c in ".-" for c in bucket)
            or bucket != bucket.lower()
        ):
            raise ValueError(f"IMITATOR_BLOB_URL: {bucket!r} is not an S3 bucket name")
        if prefix.strip("/"):
            check_key(prefix.strip("/"))
        return v

    @field_validator("s3_endpoint_url")
    @classmethod
    def _endpoint(cls, v: str | None) -> str | None:
        if v is None or not v.strip():
            return None
        if not v.startswith(("http://", "https://")):
            raise ValueError("IMITATOR_S3_ENDPOINT_URL must be an http:// or https:// URL")
        return v.strip()

    @property
    def bucket_and_prefix(self) -> tuple[str, str]:
        bucket, _, prefix = (self.url or "")[len("s3://") :].partition("/")
        return bucket, prefix.strip("/")

    # the enrolment worker subprocesses get the server's choice through these (service/jobs.py, fleet_worker.py)
    ENV: ClassVar[dict[str, str]] = {
        "url": "IMITATOR_BLOB_URL",
        "s3_endpoint_url": "IMITATOR_S3_ENDPOINT_URL",
        "s3_region": "IMITATOR_S3_REGION",
    }

    def to_env(self) -> dict[str, str]:
        return {env: getattr(self, f) for f, env in self.ENV.items() if getattr(self, f)}

    @classmethod
    def from_env(cls, environ: Mapping[str, str] | None = None) -> BlobConfig:
        environ = os.environ if environ is None else environ
        return cls(**{f: environ.get(env) for f, env in cls.ENV.items()})


def open_blob_store(data_dir: Path, config: BlobConfig | None = None) -> BlobStore:
    """The configured backend. S3 keeps its local copies (profile versions the runtime loads by path, job inputs
    a worker reads) and its staging directories under DATA_DIR/blob-cache, which need not be shared."""
    config = config or BlobConfig()
    if config.url is None:
        return LocalBlobStore(Path(data_dir) / "blobs")
    from .blob_s3 import S3BlobStore  # boto3: only when configured

    bucket, prefix = config.bucket_and_prefix
    return S3BlobStore(
        bucket,
        prefix,
        cache_dir=Path(data_dir) / "blob-cache",
        endpoint_url=config.s3_endpoint_url,
        region=config.s3_region,
    )


def blob_env(env: Mapping[str, str], settings: Settings) -> dict[str, str]:
    """env for an enrolment worker subprocess, carrying exactly this server's blob store choice."""
    env = {k: v for k, v in env.items() if k not in BlobConfig.ENV.values()}
    env.update(settings.blob_config.to_env())
    return env


def leftover_job_ids(blobs: BlobStore | None) -> list[str]:
    """Jobs with inputs in the store, for start-up clean-up. An object store that is down must not keep the API
    from starting (requests answer 503 meanwhile): the next start cleans up instead."""
    if blobs is None:
        return []
    try:
        return blobs.children("jobs")
    except StorageUnavailable as e:
        import logging

        logging.getLogger("imitator.service").warning(
            "blob store unavailable at start-up (%s): job inputs left by earlier runs are removed at a later start", e
        )
        return []
