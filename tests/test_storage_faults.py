"""A read-only or full data directory (a real tmpfs, really full or really remounted read-only): requests
that must write get a 503 problem, not a 500, nothing is stored half-way, and /readyz says not ready
until the storage is writable again."""

from __future__ import annotations

import os
import subprocess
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
