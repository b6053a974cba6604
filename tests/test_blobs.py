"""The BlobStore contract (service/blobs.py), one suite run against both backends:

* ``shared-dir``: LocalBlobStore on a directory (what an NFS / ReadWriteMany mount gives every host);
* ``s3``: S3BlobStore through boto3 over HTTP to moto's S3 emulation (``moto.server.ThreadedMotoServer``, a real
  HTTP endpoint on 127.0.0.1 in this process). That is moto's emulation of S3, not AWS or MinIO: it shows the
  store's logic and boto3 wiring, not a real service's consistency or limits.

"Another host" is a second store on the same backing: the same directory, or the same bucket with its own local
cache, as a second replica would have. Storage faults are real where they can be caused here: a bucket that was
never created, credentials refused by a moto server run with authentication on, an endpoint nobody listens on.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

from imitator.service.blobs import (
    BlobConfig,
    BlobNotFound,
    LocalBlobStore,
    StorageUnavailable,
    blob_env,
    open_blob_store,
)

REGION = "us-east-1"


# ---------------------------------------------------------------- the S3 endpoint
@pytest.fixture(scope="module")
def aws_env():
    """Fake credentials for moto (children inherit them); the machine's own AWS settings must not leak in."""
    with pytest.MonkeyPatch.context() as mp:
        for k in ("AWS_PROFILE", "AWS_SESSION_TOKEN", "AWS_ENDPOINT_URL", "AWS_ENDPOINT_URL_S3"):
            mp.delenv(k, raising=False)
        mp.setenv("AWS_ACCESS_KEY_ID", "testing")
        mp.setenv("AWS_SECRET_ACCESS_KEY", "testing")
        mp.setenv("AWS_DEFAULT_REGION", REGION)
        mp.setenv("AWS_CONFIG_FILE", os.devnull)
        mp.setenv("AWS_SHARED_CREDENTIALS_FILE", os.devnull)
        yield


@pytest.fixture(scope="module")
def s3_endpoint(aws_env):
    from moto.server import ThreadedMotoServer

    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    try:
        yield f"http://{host}:{port}"
    finally:
        server.stop()


def new_bucket(endpoint: str) -> str:
    import boto3

    name = f"imitator-{uuid.uuid4().hex[:12]}"
    boto3.client("s3", endpoint_url=endpoint, region_name=REGION).create_bucket(Bucket=name)
    return name


def s3_store(endpoint, bucket, cache: Path, prefix="imitator/test", **kw):
    from imitator.service.blob_s3 import S3BlobStore

    return S3BlobStore(bucket, prefix, cache_dir=cache, endpoint_url=endpoint, region=REGION, **kw)


# The S3 half of the contract is slow-marked (a boto3 client per store costs ~0.5 s): make test runs it,
# make test-fast runs the shared-directory half and the S3 fault tests.
@pytest.fixture(params=["shared-dir", pytest.param("s3", marks=pytest.mark.slow)])
def backend(request, tmp_path):
    """(store, another_host): two stores on the same backing."""
    if request.param == "shared-dir":
        return LocalBlobStore(tmp_path / "shared"), LocalBlobStore(tmp_path / "shared")
    endpoint = request.getfixturevalue("s3_endpoint")
    bucket = new_bucket(endpoint)
    return s3_store(endpoint, bucket, tmp_path / "cache-a"), s3_store(endpoint, bucket, tmp_path / "cache-b")


def staged(store, files: dict[str, bytes], prefix="job1") -> Path:
    d = store.new_staging_dir(prefix)
    for rel, data in files.items():
        (d / rel).parent.mkdir(parents=True, exist_ok=True)
        (d / rel).write_bytes(data)
    return d


# ---------------------------------------------------------------- the contract, on both backends
def test_put_get_and_replace(backend):
    a, b = backend
    a.put_bytes("animations/x.glb", b"first")
    assert b.get_bytes("animations/x.glb") == b"first"
    a.put_bytes("animations/x.glb", b"second, longer")
    assert b.get_bytes("animations/x.glb") == b"second, longer"
    a.put_bytes("animations/empty.npz", b"")
    assert b.get_bytes("animations/empty.npz") == b"" and b.exists("animations/empty.npz")


def test_missing_keys(backend):
    a, _ = backend
    assert a.get_bytes("animations/none.glb") is None
    assert not a.exists("animations/none.glb")
    with pytest.raises(BlobNotFound):
        a.open("animations/none.glb")
    assert a.list("jobs") == [] and a.children("jobs") == []
    assert not a.local_path("jobs/none/input.npz").exists()
    a.delete("jobs/none")  # fine


def test_open_streams_in_pieces(backend):
    a, b = backend
    data = np.random.default_rng(0).integers(0, 256, 3 * 2**20 + 17, dtype=np.uint8).tobytes()
    a.put_bytes("animations/big.npz", data)
    pieces = []
    with b.open("animations/big.npz") as f:
        while chunk := f.read(256 * 1024):
            assert len(chunk) <= 256 * 1024
            pieces.append(chunk)
    assert len(pieces) >= 12 and b"".join(pieces) == data


def test_exists_for_files_and_directories(backend):
    a, b = backend
    a.put_bytes("jobs/j1/input.npz", b"clip")
    assert b.exists("jobs/j1/input.npz") and b.exists("jobs/j1") and b.exists("jobs")
    assert not b.exists("jobs/j") and not b.exists("jobs/j1/input")


def test_delete_file_and_prefix(backend):
    a, b = backend
    for k in ("jobs/a/input.npz", "jobs/a/clip0.video", "jobs/a/sub/x", "jobs/ab/input.npz", "jobs/b/input.npz"):
        a.put_bytes(k, k.encode())
    b.delete("jobs/a/clip0.video")
    assert a.list("jobs/a") == ["jobs/a/input.npz", "jobs/a/sub/x"]
    b.delete("jobs/a")  # everything under jobs/a/, not its sibling jobs/ab
    assert a.list("jobs") == ["jobs/ab/input.npz", "jobs/b/input.npz"]
    assert not a.exists("jobs/a") and a.get_bytes("jobs/a/input.npz") is None


def test_list_and_children(backend):
    a, b = backend
    keys = [
        "animations/1.glb",
        "jobs/j1/input.json",
        "jobs/j1/clip0.video",
        "jobs/j2/input.npz",
        "profiles/p/versions/v1/basis.npz",
    ]
    for k in keys:
        a.put_bytes(k, b"x")
    a.new_staging_dir("j9")  # staging is never a blob
    assert b.list() == sorted(keys)
    assert b.list("jobs") == b.list("jobs/") == ["jobs/j1/clip0.video", "jobs/j1/input.json", "jobs/j2/input.npz"]
    assert b.list("job") == []  # a directory prefix, not a string prefix
    assert b.children() == ["animations", "jobs", "profiles"]
    assert b.children("jobs") == ["j1", "j2"] and b.children("jobs/j1") == ["clip0.video", "input.json"]


def test_published_directory_is_whole_on_another_host(backend, tmp_path):
    a, b = backend
    files = {
        "motion_decoder.onnx": b"onnx" * 1000,
        "basis.npz": b"basis",
        "profile.json": b"{}",
        "sub/extra.bin": b"\x00\x01",
    }
    d = staged(a, files)
    a.publish_dir(d, "profiles/p/versions/job1")
    assert not d.exists()  # consumed
    assert b.exists("profiles/p/versions/job1")
    assert b.list("profiles/p/versions/job1") == sorted(f"profiles/p/versions/job1/{k}" for k in files)
    assert b.children("profiles/p/versions") == ["job1"]
    path = b.local_path("profiles/p/versions/job1")  # what the runtime loads by path
    assert path.is_dir()
    assert {str(p.relative_to(path)): p.read_bytes() for p in path.rglob("*") if p.is_file()} == files
    assert b.get_bytes("profiles/p/versions/job1/basis.npz") == b"basis"
    b.delete("profiles/p/versions/job1")
    assert not a.exists("profiles/p/versions/job1") and a.list("profiles") == []
    assert not b.local_path("profiles/p/versions/job1").exists()


def test_publish_over_a_published_directory_fails(backend):
    a, b = backend
    a.publish_dir(staged(a, {"basis.npz": b"one"}), "profiles/p/versions/job1")
    second = staged(b, {"basis.npz": b"two", "more.bin": b"x"}, prefix="job1-again")
    with pytest.raises(OSError):
        b.publish_dir(second, "profiles/p/versions/job1")
    assert a.get_bytes("profiles/p/versions/job1/basis.npz") == b"one"
    assert a.list("profiles/p/versions/job1") == ["profiles/p/versions/job1/basis.npz"]


def test_a_reader_never_sees_part_of_a_directory(backend):
    """Another host polls the key while 40 files are published: it sees nothing, or all 40."""
    a, b = backend
    files = {f"f{i:02d}.bin": os.urandom(2048) for i in range(40)}
    d = staged(a, files)
    seen, stop = [], threading.Event()

    def reader():
        while not stop.is_set():
            p = b.local_path("profiles/p/versions/v")
            seen.append(len(list(p.iterdir())) if p.is_dir() else 0)
            if seen[-1]:
                return

    t = threading.Thread(target=reader)
    t.start()
    a.publish_dir(d, "profiles/p/versions/v")
    t.join(timeout=30)
    stop.set()
    assert seen and set(seen) <= {0, 40}, sorted(set(seen))
    assert seen[-1] == 40 or b.local_path("profiles/p/versions/v").is_dir()


def test_a_reader_never_sees_part_of_a_file(backend):
    a, b = backend
    old, new = b"o" * 2**20, b"n" * (2 * 2**20)
    a.put_bytes("animations/a.glb", old)
    seen, done = set(), threading.Event()

    def reader():
        while not done.is_set():
            seen.add(b.get_bytes("animations/a.glb"))

    t = threading.Thread(target=reader)
    t.start()
    for i in range(6):
        a.put_bytes("animations/a.glb", new if i % 2 == 0 else old)
    done.set()
    t.join(timeout=30)
    assert seen <= {old, new} and seen


@pytest.mark.parametrize("key", ["", "/abs", "../up", "a/../../b", "a//b", "a/./b", ".staging/x", "a\\b", "x/.hidden"])
def test_bad_keys(backend, key):
    a, _ = backend
    with pytest.raises(ValueError):
        a.put_bytes(key, b"x")
    with pytest.raises(ValueError):
        a.get_bytes(key)


def test_staging_is_local_and_cleaned(backend):
    a, _ = backend
    d1, d2, other = a.new_staging_dir("job1"), a.new_staging_dir("job1"), a.new_staging_dir("job2")
    for d in (d1, d2, other):
        assert d.is_dir() and not any(d.iterdir())
    a.clean_staging("job1")
    assert not d1.exists() and not d2.exists() and other.exists()
    a.clean_staging()
    assert not other.exists()
    assert a.list() == []


def test_check_and_local_file_copy(backend):
    a, b = backend
    a.check()
    assert a.list() == []  # the probe leaves nothing
    a.put_bytes("jobs/j/input.npz", b"v1")
    p = b.local_path("jobs/j/input.npz")
    assert p.read_bytes() == b"v1"
    a.put_bytes("jobs/j/input.npz", b"v2")  # a file is fetched again: never a stale copy
    assert b.local_path("jobs/j/input.npz").read_bytes() == b"v2"


# ---------------------------------------------------------------- S3: the storage's own failures
def _unavailable(call, match: str):
    with pytest.raises(StorageUnavailable, match=match) as e:
        call()
    assert isinstance(e.value, OSError)  # service/problems.py: an OSError with errno EIO -> 503
    return e.value


def test_s3_missing_bucket_is_storage_unavailable(s3_endpoint, tmp_path):
    store = s3_store(s3_endpoint, "imitator-no-such-bucket", tmp_path / "c")
    d = store.new_staging_dir("j")
    (d / "basis.npz").write_bytes(b"x")
    for call in (
        lambda: store.put_bytes("jobs/j/input.npz", b"x"),
        lambda: store.get_bytes("jobs/j/input.npz"),
        lambda: store.open("animations/a.glb"),
        lambda: store.exists("jobs/j"),
        lambda: store.list("jobs"),
        lambda: store.children("jobs"),
        lambda: store.delete("jobs/j"),
        lambda: store.check(),
        lambda: store.local_path("profiles/p/versions/v"),
        lambda: store.publish_dir(d, "profiles/p/versions/v"),
    ):
        _unavailable(call, "does not exist")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def s3_with_auth(aws_env):
    """A second moto server with authentication enforced (INITIAL_NO_AUTH_ACTION_COUNT=0): it knows no access key,
    so every request is refused, as a real S3 refuses a wrong or revoked key."""
    port = _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
        env=dict(os.environ, INITIAL_NO_AUTH_ACTION_COUNT="0"),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    deadline = time.time() + 60
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=1).close()
            break
        except OSError:
            assert proc.poll() is None and time.time() < deadline, "the moto server did not start"
            time.sleep(0.2)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_s3_refused_credentials_are_storage_unavailable(s3_with_auth, tmp_path):
    store = s3_store(s3_with_auth, "imitator-bucket", tmp_path / "c")
    for call in (
        lambda: store.put_bytes("jobs/j/input.npz", b"x"),
        lambda: store.get_bytes("jobs/j/input.npz"),
        lambda: store.exists("jobs/j"),
        lambda: store.list("jobs"),
        lambda: store.check(),
    ):
        e = _unavailable(call, "refused access")
        assert "credentials" in str(e)


def test_s3_unreachable_endpoint_is_storage_unavailable_quickly(aws_env, tmp_path):
    store = s3_store(
        f"http://127.0.0.1:{_free_port()}", "imitator-bucket", tmp_path / "c", connect_timeout_s=1, max_attempts=2
    )
    t0 = time.monotonic()
    _unavailable(lambda: store.put_bytes("animations/a.glb", b"x"), "unreachable")
    _unavailable(lambda: store.get_bytes("animations/a.glb"), "unreachable")
    assert time.monotonic() - t0 < 20


# ---------------------------------------------------------------- configuration and wiring
def test_config_and_factory(tmp_path):
    from imitator.service.settings import Settings

    s = Settings(_env_file=None, data_dir=tmp_path)
    assert s.blob_config.url is None
    store = open_blob_store(tmp_path, s.blob_config)
    assert isinstance(store, LocalBlobStore) and store.root == tmp_path / "blobs"  # the default, as before
    s3 = Settings(
        _env_file=None,
        data_dir=tmp_path,
        blob_url="s3://my-bucket/imitator/prod",
        s3_endpoint_url="http://127.0.0.1:9000",
        s3_region="eu-west-1",
    )
    assert s3.blob_config.bucket_and_prefix == ("my-bucket", "imitator/prod")
    store = open_blob_store(tmp_path, s3.blob_config)
    assert (store.bucket, store.prefix, store.endpoint_url) == ("my-bucket", "imitator/prod", "http://127.0.0.1:9000")
    assert store.cache_dir == tmp_path / "blob-cache"
    for bad in ("gs://bucket", "s3://", "s3://UPPER", "s3://b/../x", "/data/blobs"):
        with pytest.raises(ValueError):
            Settings(_env_file=None, blob_url=bad)
    with pytest.raises(ValueError):
        Settings(_env_file=None, blob_url="s3://bucket", s3_endpoint_url="minio:9000")
    # a worker subprocess gets exactly the server's choice, whatever its own environment held
    env = blob_env({"IMITATOR_BLOB_URL": "s3://stale", "PATH": "/bin"}, s3)
    assert BlobConfig.from_env(env) == s3.blob_config and env["PATH"] == "/bin"
    assert "IMITATOR_BLOB_URL" not in blob_env({"IMITATOR_BLOB_URL": "s3://stale"}, s)


def test_boto3_only_when_s3_is_configured(tmp_path):
    """The API process loads boto3 only for IMITATOR_BLOB_URL=s3://..., and never torch either way."""
    code = """
import sys
from imitator.service.app import create_app
from imitator.service.settings import Settings
kw = dict(data_dir=sys.argv[1], api_keys=['k'], workers=0)
create_app(Settings(_env_file=None, **kw))
print('boto3' in sys.modules, end=' ')
create_app(Settings(_env_file=None, **dict(kw, data_dir=sys.argv[1] + '2'), blob_url='s3://some-bucket/x',
                    s3_endpoint_url='http://127.0.0.1:9'))
print('boto3' in sys.modules, any(m == 'torch' or m.startswith('torch.') for m in sys.modules))
"""
    r = subprocess.run(
        [sys.executable, "-c", code, str(tmp_path / "d")],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=str(Path(__file__).resolve().parent.parent),
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.split() == ["False", "True", "False"], r.stdout


def test_service_answers_503_when_the_bucket_is_missing(aws_env, s3_endpoint, tmp_path):
    import httpx

    from support.service import (
        auth,
        clip_npz,
        make_fake_model_dir,
        running_server,
        settings_for,
        speech_like,
        wav_bytes,
    )

    settings = settings_for(
        tmp_path,
        make_fake_model_dir(tmp_path),
        workers=0,
        blob_url="s3://imitator-missing-bucket/x",
        s3_endpoint_url=s3_endpoint,
    )
    with running_server(settings) as url, httpx.Client(base_url=url, timeout=30) as c:
        pid = c.post("/v1/profiles", json={"name": "Ada"}, headers=auth()).json()["id"]
        r = c.post(
            f"/v1/profiles/{pid}/enrolment",
            headers=auth(),
            files={"clip": ("clip.npz", clip_npz()), "audio": ("a.wav", wav_bytes(speech_like(4)))},
        )
        assert r.status_code == 503, r.text
        assert r.headers["content-type"].startswith("application/problem+json")
        assert r.json()["type"].endswith(":storage-unavailable") and r.headers.get("retry-after")
        assert c.get(f"/v1/profiles/{pid}", headers=auth()).json()["status"] != "enrolling"  # no job was made
        assert c.get("/healthz").status_code == 200


@pytest.mark.slow
def test_enrolment_and_animation_through_s3(aws_env, s3_endpoint, tmp_path):
    """The embedded service on S3: the upload goes to the bucket, the worker subprocess reads it from there and
    publishes the version there, the API animates with that version and streams the animation from the bucket;
    nothing lands in DATA_DIR/blobs, and the job's inputs are gone from the bucket afterwards."""
    import httpx

    from support.service import (
        auth,
        clip_npz,
        running_server,
        runtime_available,
        settings_for,
        speech_like,
        tiny_model,
        wav_bytes,
    )

    if not runtime_available():
        pytest.skip("needs the runtime and the training package (tiny model)")
    import boto3

    run_dir, model_dir = tiny_model()
    bucket = new_bucket(s3_endpoint)
    settings = settings_for(
        tmp_path,
        model_dir,
        run_dir=run_dir,
        workers=1,
        test_enrolment_pipeline="support.service:copy_generic_pipeline",
        blob_url=f"s3://{bucket}/fleet",
        s3_endpoint_url=s3_endpoint,
    )
    s3 = boto3.client("s3", endpoint_url=s3_endpoint, region_name=REGION)
    objects = lambda: sorted(o["Key"] for o in s3.list_objects_v2(Bucket=bucket).get("Contents", ()))  # noqa: E731
    # (the worker subprocess finds support.service's pipeline through the PYTHONPATH tests/conftest.py sets)
    with running_server(settings) as url, httpx.Client(base_url=url, timeout=60) as c:
        pid = c.post("/v1/profiles", json={"name": "Ada"}, headers=auth()).json()["id"]
        r = c.post(
            f"/v1/profiles/{pid}/enrolment",
            headers=auth(),
            files={"clip": ("clip.npz", clip_npz()), "audio": ("a.wav", wav_bytes(speech_like(4)))},
        )
        assert r.status_code == 202, r.text
        job_id = r.json()["job_id"]
        deadline = time.time() + 120
        while (j := c.get(f"/v1/jobs/{job_id}", headers=auth()).json())["status"] not in ("succeeded", "failed"):
            assert time.time() < deadline, j
            time.sleep(0.2)
        log = Path(settings.data_dir) / "logs" / f"{job_id}.log"
        assert j["status"] == "succeeded", (j, log.read_text()[-3000:] if log.exists() else "")
        # the inputs go once the job has ended (the worker marks it succeeded, then deletes them)
        deadline = time.time() + 15
        while True:
            keys = objects()
            if not any(k.startswith("fleet/jobs/") for k in keys):
                break
            assert time.time() < deadline, keys
            time.sleep(0.1)
        version = f"fleet/profiles/{pid}/versions/{job_id}"
        assert {f"{version}/motion_decoder.onnx", f"{version}/basis.npz", f"{version}/.imitator-dir.json"} <= set(keys)
        r = c.post(
            "/v1/animations",
            headers=auth(),
            data={"format": "npz", "profile_id": pid},
            files={"audio": ("a.wav", wav_bytes(speech_like(1.0)))},
        )
        assert r.status_code == 201, r.text
        a = r.json()
        assert a["profile_version"] == 1
        d = c.get(a["urls"]["npz"], headers=auth())
        assert d.status_code == 200 and d.content[:2] == b"PK"
        assert d.content == s3.get_object(Bucket=bucket, Key=f"fleet/animations/{a['id']}.npz")["Body"].read()
        assert c.delete(f"/v1/animations/{a['id']}", headers=auth()).status_code == 204
        assert c.get(a["urls"]["npz"], headers=auth()).status_code == 404
        assert c.delete(f"/v1/profiles/{pid}", headers=auth()).status_code == 204
    blobs_dir = Path(settings.data_dir) / "blobs"
    assert not blobs_dir.exists() or not [p for p in blobs_dir.rglob("*") if p.is_file()]
    assert not any(k.startswith(("fleet/profiles/", "fleet/animations/")) for k in objects()), objects()
