"""runtime.audio.decode_audio: every accepted format, any rate/channels, and each error case.
Inputs are encoded here with PyAV itself (no fixtures on disk)."""

from __future__ import annotations

import io
import struct

import numpy as np
import pytest

from imitator.runtime.audio import (
    AudioError,
    CorruptAudio,
    EmptyAudio,
    NonFiniteAudio,
    SilentAudio,
    TooLongAudio,
    decode_audio,
)

av = pytest.importorskip("av")


def speechlike(rate: int, seconds: float, channels: int = 1, amp: float = 0.5) -> np.ndarray:
    """A voiced, syllable-modulated harmonic signal (channels, N) float32."""
    t = np.arange(int(rate * seconds)) / rate
    f0 = 120 + 20 * np.sin(2 * np.pi * 0.7 * t)
    phase = 2 * np.pi * np.cumsum(f0) / rate
    x = sum(np.sin(k * phase) / k for k in range(1, 12))
    env = 0.5 * (1 + np.sin(2 * np.pi * 4 * t)) ** 2 / 4 + 0.05
    x = amp * x * env / np.max(np.abs(x * env))
    chans = [x * (1.0 - 0.2 * c) for c in range(channels)]
    return np.stack(chans).astype(np.float32)


def encode(fmt: str, codec: str, rate: int, signal: np.ndarray) -> bytes:
    layout = "stereo" if signal.shape[0] == 2 else "mono"
    buf = io.BytesIO()
    with av.open(buf, "w", format=fmt) as c:
        s = c.add_stream(codec, rate=rate)
        s.layout = layout
        hop = 1024
        for i in range(0, signal.shape[1], hop):
            fr = av.AudioFrame.from_ndarray(np.ascontiguousarray(signal[:, i : i + hop]), format="fltp", layout=layout)
            fr.rate = rate
            fr.pts = i
            for p in s.encode(fr):
                c.mux(p)
        for p in s.encode(None):
            c.mux(p)
    return buf.getvalue()


def float_wav(x: np.ndarray, rate: int) -> bytes:
    """IEEE-float WAV written by hand (so it can hold NaN)."""
    data = x.astype("<f4").tobytes()
    fmt = struct.pack("<HHIIHH", 3, 1, rate, rate * 4, 4, 32)
    return (
        b"RIFF"
        + struct.pack("<I", 4 + 8 + len(fmt) + 8 + len(data))
        + b"WAVE"
        + b"fmt "
        + struct.pack("<I", len(fmt))
        + fmt
        + b"data"
        + struct.pack("<I", len(data))
        + data
    )


FORMATS = [
    ("wav", "pcm_s16le", 44100, 2, 0.002),
    ("flac", "flac", 22050, 1, 0.002),
    ("mp3", "libmp3lame", 44100, 2, 0.03),
    ("ogg", "libopus", 48000, 2, 0.03),
    ("ipod", "aac", 44100, 2, 0.03),  # .m4a
    ("webm", "libopus", 48000, 1, 0.03),
    ("adts", "aac", 32000, 1, 0.07),  # raw .aac: no container duration, tail padding remains
    ("wav", "pcm_u8", 8000, 1, 0.002),
    ("wav", "pcm_s32le", 48000, 2, 0.002),
    ("wav", "pcm_f32le", 16000, 1, 0.0),  # already 16 kHz mono float: no resampling
    ("wav", "pcm_s24le", 96000, 2, 0.002),
]


@pytest.mark.parametrize("fmt,codec,rate,channels,tol_s", FORMATS, ids=[f"{f[0]}-{f[1]}" for f in FORMATS])
def test_formats_decode_to_16k_mono(fmt, codec, rate, channels, tol_s):
    seconds = 1.5
    sig = speechlike(rate, seconds, channels)
    data = encode(fmt, codec, rate, sig)
    y = decode_audio(data)
    assert y.dtype == np.float32 and y.ndim == 1
    assert abs(y.shape[0] / 16000 - seconds) <= tol_s, y.shape[0] / 16000
    # level preserved (downmix is an average, not a sum)
    ref = sig.mean(axis=0)
    assert 0.7 < np.sqrt(np.mean(y**2)) / np.sqrt(np.mean(ref**2)) < 1.3


def test_wav_stereo_44k_alignment_and_path(tmp_path):
    sig = speechlike(44100, 2.0, 2)
    p = tmp_path / "x.wav"
    p.write_bytes(encode("wav", "pcm_s16le", 44100, sig))
    y = decode_audio(p)
    assert y.shape[0] == 32000
    # compare with a direct 16 kHz rendering of the channel average: no time shift
    ref = speechlike(16000, 2.0, 2).mean(axis=0)
    c = np.corrcoef(y[1000:-1000], ref[1000:-1000])[0, 1]
    assert c > 0.98


def test_m4a_priming_trimmed():
    sig = speechlike(44100, 1.0, 1)
    y = decode_audio(encode("ipod", "aac", 44100, sig))
    ref = speechlike(16000, 1.0, 1)[0]
    lags = range(-100, 101)
    best = max(lags, key=lambda L: float(np.dot(np.roll(y[:15000], L), ref[:15000])))
    assert abs(best) <= 3, best


def test_corrupt():
    rng = np.random.default_rng(0)
    with pytest.raises(CorruptAudio, match="Accepted formats"):
        decode_audio(rng.integers(0, 256, 50000, dtype=np.uint8).tobytes())
    with pytest.raises(CorruptAudio):
        decode_audio(b"not audio at all " * 50)
    png = b"\x89PNG\r\n\x1a\n" + bytes(2000)
    with pytest.raises(AudioError):
        decode_audio(png)


def test_truncated_file_keeps_what_decodes_or_fails_cleanly():
    data = encode("mp3", "libmp3lame", 44100, speechlike(44100, 2.0, 1))
    y = decode_audio(data[: len(data) // 2])
    assert 0.5 < y.shape[0] / 16000 < 1.5
    with pytest.raises(AudioError):
        decode_audio(data[:40])


def test_empty():
    with pytest.raises(EmptyAudio):
        decode_audio(b"")
    buf = io.BytesIO()
    with av.open(buf, "w", format="wav") as c:
        c.add_stream("pcm_s16le", rate=16000)
    with pytest.raises(EmptyAudio):
        decode_audio(buf.getvalue())


def test_no_audio_stream():
    buf = io.BytesIO()
    with av.open(buf, "w", format="matroska") as c:
        s = c.add_stream("mpeg4", rate=10)
        s.width, s.height, s.pix_fmt = 32, 32, "yuv420p"
        for i in range(3):
            fr = av.VideoFrame.from_ndarray(np.zeros((32, 32, 3), np.uint8), format="rgb24")
            fr.pts = i
            for p in s.encode(fr):
                c.mux(p)
        for p in s.encode(None):
            c.mux(p)
    with pytest.raises(EmptyAudio, match="no audio"):
        decode_audio(buf.getvalue())


def test_non_finite():
    x = speechlike(16000, 1.0)[0]
    x[5000] = np.nan
    with pytest.raises(NonFiniteAudio):
        decode_audio(float_wav(x, 16000))
    x[5000] = np.inf
    with pytest.raises(NonFiniteAudio):
        decode_audio(float_wav(x, 16000))


def test_silent():
    with pytest.raises(SilentAudio, match="the audio is silent|The audio is silent"):
        decode_audio(encode("wav", "pcm_s16le", 16000, np.zeros((1, 16000), np.float32)))
    with pytest.raises(SilentAudio):
        decode_audio(float_wav(np.full(16000, 1e-5, np.float32), 16000))


def test_too_long():
    data = encode("flac", "flac", 16000, speechlike(16000, 3.0))
    with pytest.raises(TooLongAudio, match="limit is 2 s"):
        decode_audio(data, max_seconds=2)
    assert decode_audio(data, max_seconds=3).shape[0] == 48000
    # no container duration (raw ADTS): stops while decoding
    data = encode("adts", "aac", 16000, speechlike(16000, 4.0))
    with pytest.raises(TooLongAudio):
        decode_audio(data, max_seconds=2)


@pytest.mark.parametrize(
    "codec,rate,channels",
    [
        ("pcm_u8", 8000, 1),
        ("pcm_s16le", 44100, 2),
        ("pcm_s24le", 48000, 2),
        ("pcm_s32le", 22050, 1),
        ("pcm_f32le", 16000, 2),
        ("pcm_f64le", 32000, 1),
    ],
)
def test_wav_fast_path_matches_pyav_path(codec, rate, channels):
    from imitator.runtime import audio as ra

    data = encode("wav", codec, rate, speechlike(rate, 1.0, channels))
    assert ra._pcm_wav_info(data) is not None
    fast = decode_audio(data)
    slow = ra._decode_container(av, data, None, ra.HARD_LIMIT_SECONDS)
    assert fast.shape == slow.shape
    assert np.abs(fast - slow).max() <= 1e-6


def test_truncated_wav_header_claims_more_than_present():
    data = encode("wav", "pcm_s16le", 16000, speechlike(16000, 2.0))
    y = decode_audio(data[: len(data) // 2])
    assert abs(y.shape[0] / 16000 - 1.0) < 0.01


def test_too_long_wav_fast_path():
    data = encode("wav", "pcm_s16le", 16000, speechlike(16000, 3.0))
    with pytest.raises(TooLongAudio, match="limit is 2 s"):
        decode_audio(data, max_seconds=2)
    with pytest.raises(TooLongAudio):
        decode_audio(data, max_seconds=2.9)
    assert decode_audio(data, max_seconds=3).shape[0] == 48000
