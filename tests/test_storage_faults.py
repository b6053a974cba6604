"""A read-only or full data directory (a real tmpfs, really full or really remounted read-only): requests
that must write get a 503 problem, not a 500, nothing is stored half-way, and /readyz says not ready
until the storage is writable again."""

from __future__ import annotations

import os
import subprocess
import time
import uuid
from pathlib import Path

import httpx
import pytest

from support.service import auth, clip_npz, running_server, settings_for, speech_like, wav_bytes

ROOT = Path(__file__).resolve().parent.parent
EXPORT = ROOT / "assets" / "default_model" / "export"


@pytest.fixture
def small_disk(tmp_path):
    mnt = tmp_path / "disk"
    mnt.mkdir()
    r = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=8m", "tmpfs", str(mnt)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"needs root to mount a small tmpfs: {r.stderr.strip()}")
    try:
        yield mnt
    finally:
        subprocess.run(["umount", "-l", str(mnt)], capture_output=True)


def fill(path: Path) -> Path:
    """Write zeros until the file system is full (ENOSPC)."""
    filler = path / f"filler-{uuid.uuid4().hex}"
    with open(filler, "wb") as f:
        try:
            while True:
                f.write(b"\0" * 65536)
                f.flush()
        except OSError:
            pass
    return filler


def assert_storage_problem(r):
    assert r.status_code == 503, (r.status_code, r.text)
    body = r.json()
    assert body["type"] == "urn:imitator:problem:storage-unavailable" and "retry" in body["detail"], body
    assert r.headers["retry-after"] == "30"


def test_full_and_read_only_storage_are_503s_and_not_ready(small_disk):
    s = settings_for(small_disk, EXPORT, workers=0)
    enrol = {
        "clip": ("c.npz", clip_npz(seconds=4.0, num_vertices=468)),
        "audio": ("a.wav", wav_bytes(speech_like(4.0))),
    }
    with running_server(s) as url, httpx.Client(base_url=url, timeout=60) as c:
        assert c.get("/readyz").json()["storage_writable"] is True
        pid = c.post("/v1/profiles", json={"name": "a"}, headers=auth()).json()["id"]
        # a full disk: the enrolment's inputs cannot be stored
        filler = fill(small_disk)
        r = c.post(f"/v1/profiles/{pid}/enrolment", files=enrol, headers=auth())
        assert_storage_problem(r)
        ready = c.get("/readyz")
        assert ready.status_code == 503 and ready.json()["storage_writable"] is False, ready.text
        assert "No space left" in ready.json()["detail"]
        assert c.get("/healthz").status_code == 200  # the same keep-alive connection still works
        os.unlink(filler)
        # nothing was stored half-way: the profile is untouched and a new enrolment is accepted (no 409)
        p = c.get(f"/v1/profiles/{pid}", headers=auth()).json()
        assert p["status"] == "generic" and p.get("last_enrolment") is None, p
        assert c.get("/readyz").status_code == 200
        # read-only
        subprocess.run(["mount", "-o", "remount,ro", str(small_disk)], check=True)
        try:
            assert_storage_problem(c.post("/v1/profiles", json={"name": "b"}, headers=auth()))
            assert_storage_problem(c.post(f"/v1/profiles/{pid}/enrolment", files=enrol, headers=auth()))
            ready = c.get("/readyz")
            assert ready.status_code == 503 and "Read-only" in ready.json()["detail"], ready.text
        finally:
            subprocess.run(["mount", "-o", "remount,rw", str(small_disk)], check=True)
        assert c.get("/readyz").status_code == 200
        r = c.post(f"/v1/profiles/{pid}/enrolment", files=enrol, headers=auth())
        assert r.status_code == 202, r.text


# ---------------------------------------------------------------- issue 35 (4): permissions, readiness, drift
@pytest.fixture
def nobody_root():
    """A directory the server, run as the unprivileged user `nobody`, owns (root ignores file modes)."""
    import shutil
    import tempfile

    if os.geteuid() != 0:
        pytest.skip("needs root to run the server as another user")
    root = Path(tempfile.mkdtemp(prefix="imitator-nobody-"))
    root.chmod(0o755)
    os.chown(root, 65534, 65534)
    try:
        yield root
    finally:
        subprocess.run(["chmod", "-R", "u+rwX", str(root)], check=False)
        shutil.rmtree(root, ignore_errors=True)


def _chown_tree(path: Path) -> None:
    subprocess.run(["chown", "-R", "65534:65534", str(path)], check=True)


@pytest.mark.slow
def test_unwritable_blobs_and_database_are_503s_not_ready_and_leave_no_drift(nobody_root):
    """The server as a non-root user with DATA_DIR/blobs made unwritable (EACCES): animations, enrolments and a
    DELETE were 500s and /readyz said ready. Now each is a 503 problem, /readyz is 503, a failed DELETE keeps both
    the row and the file, a database that refuses the write leaves no file behind, and orphans go at start."""
    from benchmarks.reliability import KEY, Server

    srv = Server(nobody_root, model_dir=EXPORT, user="nobody", env={"IMITATOR_API_KEYS": KEY})
    srv.start()
    blobs = srv.data_dir / "blobs"
    hdr = {"Authorization": f"Bearer {KEY}"}
    wav = wav_bytes(speech_like(1.0))
    enrol = {
        "clip": ("c.npz", clip_npz(seconds=4.0, num_vertices=468)),
        "audio": ("a.wav", wav_bytes(speech_like(4.0))),
    }
    try:
        with httpx.Client(base_url=srv.url, timeout=60, headers=hdr) as c:
            deadline = time.time() + 60
            while c.get("/readyz").status_code != 200:
                assert time.time() < deadline, c.get("/readyz").text
                time.sleep(0.2)
            r = c.post("/v1/animations", files={"audio": ("a.wav", wav)}, data={"format": "npz"})
            assert r.status_code == 201, r.text
            aid = r.json()["id"]
            files = sorted((blobs / "animations").iterdir())
            assert len(files) == 1
            pid = c.post("/v1/profiles", json={"name": "a"}).json()["id"]
            locked = [blobs, blobs / "animations", blobs / ".staging"]
            for d in locked:
                d.chmod(0o555)
            try:
                ready = c.get("/readyz")
                assert ready.status_code == 503 and ready.json()["storage_writable"] is False, ready.text
                assert "Permission denied" in ready.json()["detail"], ready.text
                assert_storage_problem(
                    c.post("/v1/animations", files={"audio": ("a.wav", wav)}, data={"format": "npz"})
                )
                assert_storage_problem(c.post(f"/v1/profiles/{pid}/enrolment", files=enrol))
                assert_storage_problem(c.delete(f"/v1/animations/{aid}"))
                assert c.get(f"/v1/animations/{aid}").status_code == 200  # the row stayed with its file
                assert sorted((blobs / "animations").iterdir()) == files
            finally:
                for d in locked:
                    d.chmod(0o755)
            assert c.get("/readyz").status_code == 200
            assert c.delete(f"/v1/animations/{aid}").status_code == 204
            assert list((blobs / "animations").iterdir()) == []
            kept = c.post("/v1/animations", files={"audio": ("a.wav", wav)}, data={"format": "npz"}).json()["id"]
            # the database refuses writes (its file read-only to the server): the animation's file goes too
            db = srv.data_dir / "imitator.sqlite3"
            db.chmod(0o444)
            try:
                assert_storage_problem(
                    c.post("/v1/animations", files={"audio": ("a.wav", wav)}, data={"format": "npz"})
                )
                assert sorted(p.name for p in (blobs / "animations").iterdir()) == [f"{kept}.npz"]
            finally:  # SQLite made its -shm file as read-only as the database it opened read-only
                for f in (db, db.with_name(db.name + "-wal"), db.with_name(db.name + "-shm")):
                    if f.exists():
                        f.chmod(0o644)
            r = c.post("/v1/animations", files={"audio": ("a.wav", wav)}, data={"format": "npz"})
            assert r.status_code == 201, r.text  # writable again: so are requests, without a restart
        srv.stop()
        # orphans (left by a crash between the file and its row): deleted at the next start
        (blobs / "animations" / "0rphan.npz").write_bytes(b"x")
        (blobs / "jobs" / "nojob").mkdir(parents=True)
        (blobs / "jobs" / "nojob" / "input.npz").write_bytes(b"x")
        (blobs / "profiles" / "noprofile" / "versions" / "v").mkdir(parents=True)
        _chown_tree(blobs)
        srv.start()
        assert sorted(p.name for p in (blobs / "animations").iterdir()) == sorted(
            [f"{kept}.npz", f"{r.json()['id']}.npz"]
        )
        assert not (blobs / "jobs" / "nojob").exists() and not (blobs / "profiles" / "noprofile").exists()
        with httpx.Client(base_url=srv.url, timeout=60, headers=hdr) as c:
            assert c.post("/v1/profiles", json={"name": "b"}).status_code == 201
        assert "Traceback" not in srv.tail(200_000), srv.tail()
    finally:
        srv.stop()


def test_the_reaper_takes_an_orphan_only_after_it_stayed_one_for_its_age(tmp_path):
    """A blob written a moment before its row (a request in flight) is not an orphan: only one that two sweeps
    min_age_s apart both found without a row is deleted; one that gets its row meanwhile is kept."""
    from imitator.service.blob_reaper import BlobReaper
    from imitator.service.blobs import LocalBlobStore
    from imitator.service.sql_store import open_store
    from imitator.service.storage import AnimationRecord, now_iso

    store = open_store(None, tmp_path / "db.sqlite3")
    blobs = LocalBlobStore(tmp_path / "blobs")
    now = [0.0]
    reaper = BlobReaper(store, blobs, min_age_s=60, clock=lambda: now[0])
    blobs.put_bytes("animations/a.npz", b"in flight")
    blobs.put_bytes("animations/b.npz", b"orphan")
    blobs.put_bytes("jobs/j/input.npz", b"no such job")
    blobs.put_bytes("characters/c.glb", b"orphan character")
    assert reaper.sweep() == []  # first seen
    store.create_animation(AnimationRecord("a", "o", None, 0, "npz", 1, 30, 0.1, "animations/a.npz", now_iso()))
    now[0] = 30.0
    assert reaper.sweep() == []  # not old enough yet
    now[0] = 61.0
    assert reaper.sweep() == ["animations/b.npz", "characters/c.glb", "jobs/j"]
    assert blobs.list() == ["animations/a.npz"]
    assert reaper.sweep(now=True) == []  # a row names the one left
