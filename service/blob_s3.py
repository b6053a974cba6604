"""``S3BlobStore``: the BlobStore contract (service/blobs.py) on an S3-compatible object store, through boto3.

Imported only when ``IMITATOR_BLOB_URL=s3://...`` is set, so boto3 is never loaded otherwise.

How the contract maps onto objects:

* a file is one object, written with one PUT: S3 makes an object visible whole or not at all, so a reader sees the
  old bytes or the new ones;
* a directory (a profile version) is its files' objects under ``key/`` plus a manifest object
  ``key/.imitator-dir.json`` written *last*, with a conditional PUT (If-None-Match: *) so two publishers cannot
  both win. Until the manifest exists the directory does not exist for ``local_path`` (and ``publish_dir`` into a
  key that has one fails); ``delete`` removes the manifest first, so a directory disappears at once, too;
* code that needs a filesystem path (onnxruntime loads the version's ONNX graph by path; numpy and PyAV read the
  job's inputs) gets a local copy under ``cache_dir``: published directories are immutable (every attempt publishes
  its own key), so a copy is fetched once and kept; a file is fetched again on every call, since it may have been
  replaced. Staging directories are local too, under ``cache_dir/.staging``;
* the storage's own failures (endpoint unreachable, bucket missing, credentials refused, the server's 5xx) become
  ``StorageUnavailable`` (503 at the API); "no such key" is an absent blob; anything else (a bug) propagates.
"""

from __future__ import annotations

import builtins
import json
import os
import shutil
import tempfile
import threading
import uuid
from contextlib import closing
from pathlib import Path
from typing import Any, BinaryIO

import boto3
import botocore.exceptions as bex
from botocore.config import Config

from .blobs import STAGING, BlobNotFound, BlobStore, StorageUnavailable, check_key

MANIFEST = ".imitator-dir.json"
NOT_FOUND = {"NoSuchKey", "404", "NotFound"}
DENIED = {
    "AccessDenied",
    "403",
    "InvalidAccessKeyId",
    "SignatureDoesNotMatch",
    "ExpiredToken",
    "InvalidToken",
    "TokenRefreshRequired",
    "AuthorizationHeaderMalformed",
    "InvalidClientTokenId",
    "AllAccessDisabled",
}
# the client's own failures to reach or authenticate with the server (not ParamValidationError & co: bugs)
UNREACHABLE = (
    bex.ConnectionError,
    bex.HTTPClientError,
    bex.NoCredentialsError,
    bex.PartialCredentialsError,
    bex.CredentialRetrievalError,
    bex.NoRegionError,
)


class S3BlobStore(BlobStore):
    # the method ``list`` shadows the builtin in the class body, so annotations here spell ``builtins.list``
    def __init__(
        self,
        bucket: str,
        prefix: str = "",
        cache_dir: Path = Path("blob-cache"),
        endpoint_url: str | None = None,
        region: str | None = None,
        client: Any = None,  # a boto3 S3 client (tests pass one); None: made on first use
        connect_timeout_s: float = 5,
        read_timeout_s: float = 60,
        max_attempts: int = 3,
    ):
        self.bucket = bucket
        self.prefix = prefix.strip("/")
        self.cache_dir = Path(cache_dir)
        self.endpoint_url = endpoint_url
        self._client = client
        self._client_args = dict(
            endpoint_url=endpoint_url,
            region_name=region,
            config=Config(
                # bounded, so a black-holed endpoint answers 503 in seconds, not after minutes of retries
                connect_timeout=connect_timeout_s,
                read_timeout=read_timeout_s,
                retries={"max_attempts": max_attempts, "mode": "standard"},
                # MinIO and most S3-compatible servers want path-style URLs; AWS itself is fine with either
                s3={"addressing_style": "path" if endpoint_url else "auto"},
            ),
        )
        self._lock = threading.Lock()
        self._bucket_ok = False
        (self.cache_dir / STAGING).mkdir(parents=True, exist_ok=True)

    def describe(self) -> str:
        where = f" at {self.endpoint_url}" if self.endpoint_url else ""
        return f"s3://{self.bucket}/{self.prefix}{where}"

    # ------------------------------------------------------------ plumbing
    @property
    def client(self) -> Any:
        with self._lock:
            if self._client is None:
                self._client = boto3.session.Session().client("s3", **self._client_args)
            return self._client

    def _obj(self, key: str) -> str:
        return f"{self.prefix}/{key}" if self.prefix else key

    def _rel(self, obj: str) -> str:
        return obj[len(self.prefix) + 1 :] if self.prefix else obj

    def _call(self, op: str, **kw: Any) -> Any:
        """One S3 request; the store's failures as StorageUnavailable, a missing key as BlobNotFound."""
        try:
            return getattr(self.client, op)(Bucket=self.bucket, **kw)
        except bex.ClientError as e:
            err = e.response.get("Error", {})
            code = str(err.get("Code", ""))
            status = int(e.response.get("ResponseMetadata", {}).get("HTTPStatusCode") or 0)
            if code in NOT_FOUND:
                raise BlobNotFound(kw.get("Key", "")) from None
            if code == "NoSuchBucket":
                raise StorageUnavailable(f"S3 bucket {self.bucket!r} does not exist{self._at()}") from e
            if code in DENIED:
                raise StorageUnavailable(
                    f"S3 refused access to bucket {self.bucket!r}{self._at()} ({code}): "
                    "check the credentials (AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY) and "
                    "the bucket policy"
                ) from e
            if code == "PreconditionFailed":
                raise FileExistsError(f"s3://{self.bucket}/{kw.get('Key', '')} already exists") from None
            if status >= 500 or code in ("SlowDown", "ServiceUnavailable", "InternalError", "RequestTimeout"):
                raise StorageUnavailable(f"S3{self._at()} failed: {code} {err.get('Message', '')}".strip()) from e
            raise
        except UNREACHABLE as e:
            raise StorageUnavailable(f"S3{self._at()} unreachable: {e}") from e

    def _at(self) -> str:
        return f" at {self.endpoint_url}" if self.endpoint_url else ""

    def _ensure_bucket(self) -> None:
        """Once per store: a HEAD on a missing bucket answers a bare 404 that reads like a missing key, so check
        the bucket before trusting a 404 from HEAD (exists) or a ListObjects answer."""
        if self._bucket_ok:
            return
        try:
            self._call("head_bucket")
        except BlobNotFound:
            raise StorageUnavailable(f"S3 bucket {self.bucket!r} does not exist{self._at()}") from None
        self._bucket_ok = True

    def _head(self, key: str) -> bool:
        self._ensure_bucket()
        try:
            self._call("head_object", Key=self._obj(key))
            return True
        except BlobNotFound:
            return False

    def _list_objects(
        self, prefix_obj: str, delimiter: str | None = None, limit: int | None = None
    ) -> tuple[builtins.list[str], builtins.list[str]]:
        """(object keys, common prefixes) under a raw object-key prefix, every page."""
        self._ensure_bucket()
        keys: builtins.list[str] = []
        prefixes: builtins.list[str] = []
        token: str | None = None
        while True:
            kw: dict[str, str | int] = {"Prefix": prefix_obj}
            if delimiter:
                kw["Delimiter"] = delimiter
            if token:
                kw["ContinuationToken"] = token
            if limit:
                kw["MaxKeys"] = limit
            page = self._call("list_objects_v2", **kw)
            keys += [o["Key"] for o in page.get("Contents", ())]
            prefixes += [p["Prefix"] for p in page.get("CommonPrefixes", ())]
            token = page.get("NextContinuationToken")
            if not page.get("IsTruncated") or not token or (limit and len(keys) + len(prefixes) >= limit):
                return keys, prefixes

    def _dir_prefix(self, prefix: str) -> str:
        k = check_key(prefix, allow_empty=True)
        return self._obj(k) + "/" if k else (self.prefix + "/" if self.prefix else "")

    # ------------------------------------------------------------ files
    def put_bytes(self, key: str, data: bytes) -> None:
        check_key(key)
        self._call("put_object", Key=self._obj(key), Body=data)

    def put_file(self, key: str, path: Path) -> None:
        check_key(key)
        with open(path, "rb") as f:  # streamed from the file, not read into memory
            self._call("put_object", Key=self._obj(key), Body=f)
        os.unlink(path)

    def get_bytes(self, key: str) -> bytes | None:
        try:
            with closing(self.open(key)) as f:
                return f.read()
        except BlobNotFound:
            return None

    def open(self, key: str) -> BinaryIO:
        check_key(key)
        # GET (not HEAD) answers a missing bucket with NoSuchBucket, so no bucket check is needed here
        return self._call("get_object", Key=self._obj(key))["Body"]

    def exists(self, key: str) -> bool:
        check_key(key)
        if self._head(key):
            return True
        keys, prefixes = self._list_objects(self._obj(key) + "/", limit=1)
        return bool(keys or prefixes)

    def list(self, prefix: str = "") -> builtins.list[str]:
        keys, _ = self._list_objects(self._dir_prefix(prefix))
        return sorted(self._rel(k) for k in keys if not k.rsplit("/", 1)[-1].startswith("."))

    def children(self, prefix: str = "") -> builtins.list[str]:
        base = self._dir_prefix(prefix)
        keys, prefixes = self._list_objects(base, delimiter="/")
        names = {k[len(base) :] for k in keys} | {p[len(base) :].rstrip("/") for p in prefixes}
        return sorted(n for n in names if n and not n.startswith("."))

    def delete(self, key: str) -> None:
        check_key(key)
        base = self._obj(key) + "/"
        self._call("delete_object", Key=base + MANIFEST)  # first: the directory is gone for readers at once
        self._call("delete_object", Key=self._obj(key))
        keys, _ = self._list_objects(base)
        for i in range(0, len(keys), 1000):  # DeleteObjects takes up to 1000 keys
            self._call("delete_objects", Delete={"Objects": [{"Key": k} for k in keys[i : i + 1000]], "Quiet": True})
        shutil.rmtree(self._cached(key), ignore_errors=True)
        try:
            self._cached(key).unlink()
        except (FileNotFoundError, IsADirectoryError):
            pass

    # ------------------------------------------------------------ directories and local copies
    def _cached(self, key: str) -> Path:
        return self.cache_dir / key

    def _manifest(self, key: str) -> dict[str, Any] | None:
        try:
            with closing(self._call("get_object", Key=self._obj(key) + "/" + MANIFEST)["Body"]) as body:
                return json.loads(body.read())
        except BlobNotFound:
            return None

    def local_path(self, key: str) -> Path:
        check_key(key)
        dest = self._cached(key)
        if dest.is_dir():  # a published directory: immutable, fetched once
            return dest
        manifest = self._manifest(key)
        if manifest is not None:
            self._fetch_dir(key, manifest["files"], dest)
            return dest
        try:
            self._fetch_file(key, dest)
        except BlobNotFound:
            pass  # a path that does not exist, as the shared-directory store gives
        return dest

    def _tmp_dir(self) -> Path:
        return Path(tempfile.mkdtemp(prefix="fetch.", dir=self.cache_dir / STAGING))

    def _download(self, key: str, path: Path) -> None:
        # (closing(): StreamingBody's own __enter__ hands back the raw urllib3 response)
        with closing(self._call("get_object", Key=self._obj(key))["Body"]) as body, open(path, "wb") as f:
            for chunk in body.iter_chunks(1 << 20):
                f.write(chunk)

    def _fetch_file(self, key: str, dest: Path) -> None:
        tmp = self._tmp_dir()
        try:
            self._download(key, tmp / "blob")
            dest.parent.mkdir(parents=True, exist_ok=True)
            os.replace(tmp / "blob", dest)  # readers of dest see the previous copy or this one, whole
        finally:
            shutil.rmtree(tmp, ignore_errors=True)

    def _fetch_dir(self, key: str, files: builtins.list[str], dest: Path) -> None:
        tmp = self._tmp_dir()
        try:
            for rel in files:
                (tmp / rel).parent.mkdir(parents=True, exist_ok=True)
                self._download(f"{key}/{rel}", tmp / rel)
            dest.parent.mkdir(parents=True, exist_ok=True)
            try:
                os.replace(tmp, dest)
            except OSError:
                if not dest.is_dir():  # another thread fetched it first: theirs is the same
                    raise
        finally:
            shutil.rmtree(tmp, ignore_errors=True)

    def new_staging_dir(self, prefix: str) -> Path:
        return Path(tempfile.mkdtemp(prefix=prefix + ".", dir=self.cache_dir / STAGING))

    def publish_dir(self, staging: Path, key: str) -> None:
        check_key(key)
        staging = Path(staging)
        if self._manifest(key) is not None:
            raise FileExistsError(f"s3://{self.bucket}/{self._obj(key)} already holds a published directory")
        files = sorted(str(p.relative_to(staging)) for p in staging.rglob("*") if p.is_file())
        for rel in files:
            check_key(rel)
            with open(staging / rel, "rb") as f:
                self._call("put_object", Key=f"{self._obj(key)}/{rel}", Body=f)
        manifest = json.dumps({"files": files, "sizes": {r: (staging / r).stat().st_size for r in files}})
        # the manifest makes it visible; If-None-Match: two publishers of one key cannot both succeed
        self._call("put_object", Key=f"{self._obj(key)}/{MANIFEST}", Body=manifest.encode(), IfNoneMatch="*")
        dest = self._cached(key)
        dest.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.replace(staging, dest)  # consumed, as on the shared directory; the copy this host will load
        except OSError:
            shutil.rmtree(staging, ignore_errors=True)

    def clean_staging(self, prefix: str = "") -> None:
        root = self.cache_dir / STAGING
        if prefix:
            for d in root.glob(f"{prefix}.*"):
                shutil.rmtree(d, ignore_errors=True)
            return
        shutil.rmtree(root, ignore_errors=True)
        root.mkdir(parents=True, exist_ok=True)

    def check(self) -> None:
        probe = f".probe/{uuid.uuid4().hex}"  # a dot name: never listed, never a key of ours
        self._call("put_object", Key=self._obj(probe), Body=b"ok")
        self._call("delete_object", Key=self._obj(probe))
