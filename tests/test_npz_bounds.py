"""NPZ clips are zips: enrolment must not inflate more than a clip within the limits can hold, and
must refuse a bad request (too big, lying header, wrong audio) before inflating it at all.

The server runs in a thread of this process, so its memory is this process's VmRSS. The model
topology and limits are the shipped ones (468 vertices, 300 s clips) so that the reported zip bomb
(786 KB inflating to 808 MB: 300 s at 240 fps, float64) fits the declared limits exactly."""

from __future__ import annotations

import io
import struct
import threading
import time
import zipfile
from pathlib import Path

import httpx
import numpy as np
import pytest

from support.service import auth, clip_npz, make_fake_model_dir, running_server, settings_for, speech_like, wav_bytes

V = 468
PROBLEM = "application/problem+json"


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("npz")
    settings = settings_for(
        tmp,
        make_fake_model_dir(tmp, V),
        workers=0,
        max_clip_seconds=300,
        max_audio_seconds=300,
        max_clip_mb=200,
        max_audio_mb=50,
        # workers=0: every accepted enrolment stays queued, and this module sends more than the default 4 per key
        max_queued_jobs_per_key=100,
    )
    with running_server(settings) as url, httpx.Client(base_url=url, timeout=120) as c:
        yield c, settings


def npy_member(zf: zipfile.ZipFile, name: str, shape: tuple, dtype="<f4", data_bytes: int | None = None):
    """A .npy member whose header declares shape/dtype and whose data is data_bytes zeros (what the
    header declares unless told otherwise), streamed so the test never holds it."""
    dtype = np.dtype(dtype)
    if data_bytes is None:
        data_bytes = int(np.prod(shape)) * dtype.itemsize
    header = {"descr": np.lib.format.dtype_to_descr(dtype), "fortran_order": False, "shape": shape}
    with zf.open(name + ".npy", "w", force_zip64=data_bytes > 2**31) as f:
        np.lib.format.write_array_header_1_0(f, header)
        zeros = bytes(2**22)
        while data_bytes > 0:
            f.write(zeros[: min(data_bytes, len(zeros))])
            data_bytes -= len(zeros)


def zeros_npz(shape, dtype="<f4", fps=None, data_bytes=None) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        npy_member(zf, "vertices", shape, dtype, data_bytes)
        if fps is not None:
            with zf.open("fps.npy", "w") as f:
                np.lib.format.write_array(f, np.float32(fps))
    return buf.getvalue()


def rss_mb() -> float:
    with open("/proc/self/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS")) / 1024


def enrol_measured(c, clip: bytes, audio: bytes) -> tuple[httpx.Response, float]:
    """POST an enrolment for a new profile; returns the response and the peak RSS growth (MB)."""
    pid = c.post("/v1/profiles", json={"name": "bomb"}, headers=auth()).json()["id"]
    base, peak, done = rss_mb(), [0.0], threading.Event()

    def sample():
        while not done.is_set():
            peak[0] = max(peak[0], rss_mb())
            time.sleep(0.002)

    t = threading.Thread(target=sample)
    t.start()
    try:
        r = c.post(
            f"/v1/profiles/{pid}/enrolment",
            headers=auth(),
            files={"clip": ("clip.npz", clip), "audio": ("a.wav", audio)},
        )
    finally:
        done.set()
        t.join()
    return r, peak[0] - base


def assert_problem(r, slug: str) -> str:
    assert r.status_code == 422, r.text
    assert r.headers["content-type"].startswith(PROBLEM)
    assert r.json()["type"].endswith(":" + slug), r.json()
    return r.json()["detail"]


def stored_inputs(settings) -> list:
    d = Path(settings.data_dir) / "blobs" / "jobs"
    return sorted(d.rglob("input.npz")) if d.exists() else []


# ---------------------------------------------------------------- zip bombs
@pytest.mark.slow
def test_bomb_declaring_over_the_limit_is_refused_unread(env):
    c, s = env
    clip = zeros_npz((108_000, V, 3))  # an hour at 30 fps: 606 MB of zeros in ~600 KB
    assert len(clip) < 2**20
    before = stored_inputs(s)
    r, grew = enrol_measured(c, clip, wav_bytes(speech_like(4)))
    detail = assert_problem(r, "clip-too-long")
    assert "3600.0 s long (108000 frames at 30 fps)" in detail and "limit is 300 s" in detail, detail
    assert grew < 100, f"server grew by {grew:.0f} MB"
    assert stored_inputs(s) == before


@pytest.mark.slow
def test_reported_bomb_fails_on_its_audio_before_inflating(env):
    c, s = env
    clip = zeros_npz((72_000, V, 3), "<f8", fps=240)  # 300 s at 240 fps float64: 808 MB, within the limits
    before = stored_inputs(s)
    r, grew = enrol_measured(c, clip, wav_bytes(speech_like(4)))
    detail = assert_problem(r, "clip-audio-mismatch")
    assert "300.00 s" in detail and "4.00 s" in detail, detail
    assert grew < 100, f"server grew by {grew:.0f} MB"  # it took 1.16 GB before the fix
    assert stored_inputs(s) == before


@pytest.mark.slow
def test_reported_bomb_with_its_audio_holds_only_the_30fps_result(env):
    c, s = env
    clip = zeros_npz((72_000, V, 3), "<f8", fps=240)
    r, grew = enrol_measured(c, clip, wav_bytes(speech_like(300)))
    assert r.status_code == 202, r.text  # a static face is valid input here
    # the 30 fps float32 result is 50 MB (plus the stored job built from it); inflating the whole
    # float64 source and converting it took 1.18 GB before
    assert grew < 400, f"server grew by {grew:.0f} MB"
    with np.load(Path(s.data_dir) / "blobs" / "jobs" / r.json()["job_id"] / "input.npz") as z:
        assert z["vertices_0"].shape == (9000, V, 3) and z["vertices_0"].dtype == np.float32


# ---------------------------------------------------------------- lying members
def test_header_declaring_less_than_its_data_is_refused(env):
    c, s = env
    clip = zeros_npz((120, V, 3), data_bytes=90 * 2**20)  # header: 658 KB; data: 90 MB, under the 96 MB bound
    before = stored_inputs(s)
    r, grew = enrol_measured(c, clip, wav_bytes(speech_like(4)))
    detail = assert_problem(r, "invalid-clip")
    assert "holds 90.0 MB of data but its header declares 658.1 KB" in detail, detail
    assert grew < 100, f"server grew by {grew:.0f} MB"
    assert stored_inputs(s) == before


def test_header_declaring_more_than_its_data_is_refused(env):
    c, _ = env
    clip = zeros_npz((9000, V, 3), data_bytes=2**20)  # 300 s declared (48 MB), 1 MB there
    detail = assert_problem(enrol_measured(c, clip, wav_bytes(speech_like(300)))[0], "invalid-clip")
    assert "holds 1.0 MB of data but its header declares 48.2 MB" in detail, detail


def _set_zip_size(data: bytes, member: str, size: int) -> bytes:
    """Rewrite a member's uncompressed size in the central directory (where zipfile reads it)."""
    i = data.index(b"PK\x01\x02")
    while True:
        name_len = struct.unpack_from("<H", data, i + 28)[0]
        if data[i + 46 : i + 46 + name_len] == member.encode():
            return data[: i + 24] + struct.pack("<I", size) + data[i + 28 :]
        i = data.index(b"PK\x01\x02", i + 46)


def test_data_beyond_a_lying_header_and_zip_size_is_never_inflated(env):
    c, s = env
    declared = 120 * V * 3 * 4
    clip = zeros_npz((120, V, 3), data_bytes=declared + 100 * 2**20)
    header = 128  # write_array_header_1_0 pads to 64-byte multiples
    clip = _set_zip_size(clip, "vertices.npy", header + declared)
    with zipfile.ZipFile(io.BytesIO(clip)) as zf:  # the forgery agrees with the header ...
        info = zf.getinfo("vertices.npy")
        assert info.file_size == header + declared
        with zf.open(info) as f:
            np.lib.format.read_magic(f)
            np.lib.format.read_array_header_1_0(f)
            assert f.tell() == header
    before = stored_inputs(s)
    r, grew = enrol_measured(c, clip, wav_bytes(speech_like(4)))
    detail = assert_problem(r, "invalid-clip")  # ... but the data's checksum does not
    assert "'vertices' could not be read" in detail, detail
    assert grew < 100, f"server grew by {grew:.0f} MB"
    assert stored_inputs(s) == before


def test_npz_listing_too_many_members_is_refused(env):
    c, s = env
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        npy_member(zf, "vertices", (120, V, 3))
        for i in range(5000):
            zf.writestr(f"x{i}.npy", b"")
    detail = assert_problem(enrol_measured(c, buf.getvalue(), wav_bytes(speech_like(4)))[0], "invalid-clip")
    assert "5001 members" in detail and "at most 8" in detail, detail


# ---------------------------------------------------------------- valid clips still pass
def _reference_30fps(verts: np.ndarray, fps: float) -> np.ndarray:
    """Linear interpolation of each coordinate at the 30 fps frame times (np.interp, column by column)."""
    t = verts.shape[0]
    pos = np.minimum(np.arange(max(1, round(t / fps * 30))) * (fps / 30), t - 1)
    flat = verts.reshape(t, -1).astype(np.float64)
    return np.stack([np.interp(pos, np.arange(t), flat[:, k]) for k in range(flat.shape[1])], 1).reshape(
        -1, *verts.shape[1:]
    )


@pytest.mark.parametrize(
    "fps,dtype,order", [(30, "<f4", "C"), (60, "<f4", "C"), (25, ">f8", "C"), (60, "<f4", "F"), (24, "<f2", "C")]
)
def test_valid_clip_is_accepted_and_resampled(env, fps, dtype, order):
    c, s = env
    rng = np.random.default_rng(fps)
    tpl = (rng.standard_normal((V, 3)) * 0.03).astype(np.float32)
    verts = (tpl[None] + 0.002 * rng.standard_normal((4 * fps, V, 3))).astype(dtype)
    verts = np.asfortranarray(verts) if order == "F" else verts
    buf = io.BytesIO()
    np.savez_compressed(buf, vertices=verts, fps=np.float32(fps), template=tpl)
    r, _ = enrol_measured(c, buf.getvalue(), wav_bytes(speech_like(4)))
    assert r.status_code == 202, r.text
    with np.load(Path(s.data_dir) / "blobs" / "jobs" / r.json()["job_id"] / "input.npz") as z:
        got, template = z["vertices_0"], z["template_0"]
    assert got.shape == (120, V, 3) and got.dtype == np.float32
    np.testing.assert_allclose(got, _reference_30fps(verts.astype(np.float32), fps), atol=1e-6)
    np.testing.assert_array_equal(template, tpl)


def test_blockwise_resampling_matches_across_block_edges(monkeypatch):
    """Small read blocks, so output frames fall on every kind of block edge."""
    from imitator.service import validation

    rng = np.random.default_rng(1)
    for fps, frames_per_block in [(60, 1), (60, 3), (25, 2), (47, 5), (30, 4)]:
        verts = (0.01 * rng.standard_normal((int(3.3 * fps), 4, 3))).astype(np.float32)
        monkeypatch.setattr(validation, "READ_BLOCK", frames_per_block * 4 * 3 * 4)
        buf = io.BytesIO()
        np.savez(buf, vertices=verts, fps=np.float64(fps))
        clip = validation.inspect_clip(buf.getvalue(), 4, 3.0, 10.0, 2**20).load()
        np.testing.assert_allclose(clip.vertices, _reference_30fps(verts, fps), atol=1e-6, err_msg=str(fps))


def test_plain_clip_npz_still_passes_every_check():
    from imitator.service import validation

    clip = validation.inspect_clip(clip_npz(seconds=4.0, fps=60, num_vertices=V), V, 3.0, 300.0, 2**30)
    assert clip.duration_s == pytest.approx(4.0) and clip.vertices.shape == (240, V, 3)
    loaded = clip.load()
    assert loaded.vertices.shape == (120, V, 3) and loaded.template.shape == (V, 3) and loaded.source_fps == 60
