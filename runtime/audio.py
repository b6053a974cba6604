"""Audio decoding for the runtime: any common upload format -> float32 mono 16 kHz.

Uses PyAV (bundled ffmpeg) only; never imports torch. `decode_audio` accepts raw bytes or a path and
raises an `AudioError` subclass, whose message a person can act on, for anything it cannot use.

Decoding is bounded: the container must be one of the accepted formats, decoding stops as soon as
the decoded audio exceeds the length limit (or `HARD_LIMIT_SECONDS`), after `MAX_DECODE_ERRORS`
undecodable packets, or after `DECODE_DEADLINE_S` seconds of wall-clock time.
"""

from __future__ import annotations

import io
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
from numpy.typing import DTypeLike

from imitator.constants import SAMPLE_RATE

from . import errors

ACCEPTED_FORMATS = "WAV, FLAC, MP3, Ogg (Opus/Vorbis/FLAC), M4A/MP4 (AAC), raw AAC (ADTS), WebM/MKV (Opus/Vorbis), AIFF"
# ffmpeg demuxer names (container.format.name is a comma-separated list of aliases).
_ACCEPTED_DEMUXERS = {"wav", "w64", "flac", "mp3", "ogg", "mov", "mp4", "m4a", "3gp", "matroska", "webm", "aac", "aiff"}
# -60 dBFS peak: below any speech take (speech peaks near -20..-3 dBFS), about a quiet room's noise floor. The one
# silence threshold: the service's -80 dBFS (1e-4) fallback could never fire behind this check, so it went.
SILENCE_PEAK = 1e-3
SILENCE_RMS = 1e-4  # -80 dBFS RMS
HARD_LIMIT_SECONDS = 3600.0  # absolute cap when no max_seconds is given (bounded memory on hostile input)
MAX_DECODE_ERRORS = 50
DECODE_DEADLINE_S = 120.0
AAC_ADTS_PRIMING = 1024  # encoder delay of AAC-LC in a raw ADTS stream (mp4/m4a carry it in the edit list)


class AudioError(ValueError):
    """Base class: the audio cannot be used. `str(err)` is a message for the person who sent it, `err.code` its
    slug in the error vocabulary (runtime/errors.py), the one the API answers with."""

    code: str = errors.UNSUPPORTED_AUDIO.slug


class CorruptAudio(AudioError):
    code = errors.UNSUPPORTED_AUDIO.slug


class EmptyAudio(AudioError):
    code = errors.EMPTY_AUDIO.slug


class NonFiniteAudio(AudioError):
    code = errors.NON_FINITE_AUDIO.slug


class SilentAudio(AudioError):
    code = errors.SILENT_AUDIO.slug


class TooLongAudio(AudioError):
    code = errors.AUDIO_TOO_LONG.slug


def _too_long(seconds: float, limit: float) -> TooLongAudio:
    return TooLongAudio(
        f"The audio is {seconds:.1f} s long; the limit is {limit:g} s. "
        f"Trim it or split it into parts of at most {limit:g} s."
    )


def decode_audio(data: bytes | bytearray | memoryview | str | Path, max_seconds: float | None = None) -> np.ndarray:
    """Decode `data` (file bytes or a path) to float32 mono audio at 16 kHz.

    Stereo/multichannel audio is downmixed by averaging the channels; any sample rate is resampled.
    AAC encoder priming/padding is trimmed (via the container's edit list / duration, or the standard
    1024-sample delay for raw ADTS streams).
    Raises CorruptAudio, EmptyAudio, NonFiniteAudio, SilentAudio or TooLongAudio (all `AudioError`).
    """
    import av  # PyAV; imported lazily so `import runtime` stays light

    if isinstance(data, (str, Path)):
        path = Path(data)
        if not path.is_file():
            raise FileNotFoundError(f"audio file not found: {path}")
        data = path.read_bytes()
    data = bytes(data)
    if len(data) == 0:
        raise EmptyAudio("The audio file is empty (0 bytes). Upload a recording in one of: " + ACCEPTED_FORMATS + ".")
    limit = float(max_seconds) if max_seconds is not None else None
    hard_limit = min(limit + 1.0, HARD_LIMIT_SECONDS) if limit is not None else HARD_LIMIT_SECONDS

    audio = _decode_pcm_wav(av, data, limit, hard_limit)  # fast path for plain PCM/float WAV
    if audio is None:
        audio = _decode_container(av, data, limit, hard_limit)
    if audio.shape[0] == 0:
        raise EmptyAudio(
            "The audio track contains no samples. Upload a recording with sound in one of: " + ACCEPTED_FORMATS + "."
        )
    if not np.isfinite(np.sum(audio, dtype=np.float64)):  # NaN/inf anywhere makes the sum non-finite
        raise NonFiniteAudio(
            "The audio contains invalid samples (NaN or infinity), which happens with broken "
            "floating-point WAV files. Re-export it as 16-bit PCM WAV, FLAC or MP3."
        )
    seconds = audio.shape[0] / SAMPLE_RATE
    if limit is not None and seconds > limit + 0.01:
        raise _too_long(seconds, limit)
    peak = float(max(audio.max(), -audio.min()))
    rms = float(np.sqrt(np.dot(audio, audio) / audio.shape[0]))
    if peak < SILENCE_PEAK or rms < SILENCE_RMS:
        raise SilentAudio(
            f"The audio is silent (peak level {20 * np.log10(max(peak, 1e-12)):.0f} dBFS). "
            "Check the microphone and upload a recording with audible speech."
        )
    return np.ascontiguousarray(audio, dtype=np.float32)


def _decode_container(av: ModuleType, data: bytes, limit: float | None, hard_limit: float) -> np.ndarray:
    try:
        container = av.open(io.BytesIO(data), mode="r", options={"probesize": "131072"})
    except Exception as e:  # av.error.FFmpegError and friends
        raise CorruptAudio(
            "The file could not be read as audio (it is damaged or not an audio file). "
            f"Accepted formats: {ACCEPTED_FORMATS}."
        ) from e
    try:
        demuxers = set(container.format.name.split(","))
        if not demuxers & _ACCEPTED_DEMUXERS:
            raise CorruptAudio(
                f"Unsupported file type ({container.format.long_name or container.format.name}). "
                f"Accepted formats: {ACCEPTED_FORMATS}."
            )
        if not container.streams.audio:
            raise EmptyAudio(
                "The file contains no audio track. Upload a recording with sound in one of: " + ACCEPTED_FORMATS + "."
            )
        stream = container.streams.audio[0]
        # Declared length (may be missing or an estimate); used to trim encoder padding.
        declared = None
        if stream.duration is not None and stream.time_base is not None:
            declared = float(stream.duration * stream.time_base)
        elif container.duration is not None:
            declared = container.duration / 1e6
        is_adts = "aac" in demuxers
        if is_adts:
            declared = None  # ADTS durations are bitrate estimates
        if limit is not None and declared is not None and declared > limit + 1.0:
            raise _too_long(declared, limit)
        expected = declared if declared is not None else None
        audio = _decode_stream(av, container, stream, hard_limit, limit, expected)
    finally:
        container.close()

    if is_adts and stream.codec_context.name == "aac":
        audio = audio[int(round(AAC_ADTS_PRIMING * SAMPLE_RATE / max(stream.rate or 44100, 1))) :]
    if declared is not None and declared > 0:
        n = int(round(declared * SAMPLE_RATE))
        if 0 < n < audio.shape[0]:
            audio = audio[:n]
    return audio


def _pcm_wav_info(data: bytes) -> tuple[int, int, int, bool, int, int] | None:
    """(channels, rate, bits, is_float, data_offset, data_bytes) for a plain RIFF/WAVE PCM or IEEE-float file,
    else None."""
    if len(data) < 44 or data[:4] != b"RIFF" or data[8:12] != b"WAVE":
        return None
    pos, fmt = 12, None
    while pos + 8 <= len(data):
        cid = data[pos : pos + 4]
        size = struct.unpack_from("<I", data, pos + 4)[0]
        body = pos + 8
        if cid == b"fmt " and size >= 16:
            tag, ch, rate, _, _, bits = struct.unpack_from("<HHIIHH", data, body)
            if tag == 0xFFFE and size >= 40:  # WAVE_FORMAT_EXTENSIBLE: sub-format GUID
                tag = struct.unpack_from("<H", data, body + 24)[0]
            fmt = (tag, ch, rate, bits)
        elif cid == b"data":
            if fmt is None:
                return None
            tag, ch, rate, bits = fmt
            ok = (tag == 1 and bits in (8, 16, 24, 32)) or (tag == 3 and bits in (32, 64))
            if not ok or ch < 1 or rate < 1000:
                return None
            avail = len(data) - body
            n = avail if size in (0, 0xFFFFFFFF) or size > avail else size
            frame = ch * bits // 8
            return ch, rate, bits, tag == 3, body, n - n % frame
        pos = body + size + (size & 1)
    return None


# (bits, is_float) -> the samples' dtype, for the formats _pcm_wav_info accepts
_WAV_DTYPES: dict[tuple[int, bool], DTypeLike] = {
    (8, False): np.uint8,
    (16, False): "<i2",
    (32, False): "<i4",
    (32, True): "<f4",
    (64, True): "<f8",
}


def _decode_pcm_wav(av: ModuleType, data: bytes, limit: float | None, hard_limit: float) -> np.ndarray | None:
    """Plain PCM / float WAV without PyAV's per-packet overhead (numpy view of the samples; PyAV's resampler).
    None when the file is anything else (then the general PyAV path decodes it)."""
    info = _pcm_wav_info(data)
    if info is None:
        return None
    ch, rate, bits, is_float, off, nbytes = info
    frames = nbytes // (ch * bits // 8)
    seconds = frames / rate
    if seconds > hard_limit:
        if limit is not None:
            raise _too_long(seconds, limit)
        raise TooLongAudio(f"The audio is longer than {HARD_LIMIT_SECONDS:g} s, which is not supported.")
    raw = memoryview(data)[off : off + nbytes]
    if bits == 24:
        b = np.frombuffer(raw, np.uint8).reshape(-1, 3)
        x = (
            b[:, 0].astype(np.int32)
            | (b[:, 1].astype(np.int32) << 8)
            | (b[:, 2].astype(np.int8).astype(np.int32) << 16)
        )
        x, scale, offset = x, 1 / 8388608.0, 0.0
    else:
        x = np.frombuffer(raw, _WAV_DTYPES[(bits, is_float)])
        scale = {8: 1 / 128.0, 16: 1 / 32768.0, 32: 1 / 2147483648.0}.get(bits, 1.0) if not is_float else 1.0
        offset = -128.0 if bits == 8 else 0.0
    if is_float and not np.isfinite(np.sum(x, dtype=np.float64)):
        raise NonFiniteAudio(
            "The audio contains invalid samples (NaN or infinity), which happens with broken "
            "floating-point WAV files. Re-export it as 16-bit PCM WAV, FLAC or MP3."
        )
    x = x.reshape(-1, ch) if ch > 1 else x
    mono = x[:, 0].astype(np.float32) if ch > 1 else x.astype(np.float32)
    for c in range(1, ch):
        mono += x[:, c]
    if offset:
        mono += np.float32(offset * ch)
    mono *= np.float32(scale / ch)
    if rate == SAMPLE_RATE:
        return mono
    out = np.empty(int(np.ceil(frames * SAMPLE_RATE / rate)) + SAMPLE_RATE, np.float32)
    n = 0
    resampler = av.AudioResampler(format="fltp", layout="mono", rate=SAMPLE_RATE)
    for i in range(0, frames, _BLOCK):
        fr = av.AudioFrame.from_ndarray(np.ascontiguousarray(mono[None, i : i + _BLOCK]), format="fltp", layout="mono")
        fr.rate = rate
        for o in resampler.resample(fr):
            a = o.to_ndarray()[0]
            out[n : n + a.shape[0]] = a
            n += a.shape[0]
    for o in resampler.resample(None):
        a = o.to_ndarray()[0]
        out[n : n + a.shape[0]] = a
        n += a.shape[0]
    return out[: min(n, int(round(frames * SAMPLE_RATE / rate)))]


_SCALE = {
    "s16": 1 / 32768.0,
    "s16p": 1 / 32768.0,
    "s32": 1 / 2147483648.0,
    "s32p": 1 / 2147483648.0,
    "s64": 1 / 9223372036854775808.0,
    "s64p": 1 / 9223372036854775808.0,
}
_FLOAT_FORMATS = ("flt", "fltp", "dbl", "dblp")
_BLOCK = 1 << 17  # native-rate samples gathered before one resampler call (~3 s at 44.1 kHz)


def _frame_mono(frame: Any) -> np.ndarray:  # an av.AudioFrame (PyAV ships no types)
    """A decoded frame -> float32 mono at its native rate (channel average)."""
    a = frame.to_ndarray()
    fmt = frame.format.name
    ch = max(1, frame.layout.nb_channels)
    if fmt in _FLOAT_FORMATS and not np.isfinite(np.sum(a, dtype=np.float64)):
        raise NonFiniteAudio(
            "The audio contains invalid samples (NaN or infinity), which happens with broken "
            "floating-point WAV files. Re-export it as 16-bit PCM WAV, FLAC or MP3."
        )
    if fmt in ("u8", "u8p"):
        scale, offset = 1 / 128.0, -128.0
    elif fmt in _SCALE:
        scale, offset = _SCALE[fmt], 0.0
    elif fmt in _FLOAT_FORMATS:
        scale, offset = 1.0, 0.0
    else:
        raise CorruptAudio(f"Unsupported sample format {fmt!r}. Accepted formats: {ACCEPTED_FORMATS}.")
    if frame.format.is_planar:
        chans = [a[c] for c in range(a.shape[0])]
    else:
        flat = a.reshape(-1)
        chans = [flat[c::ch] for c in range(ch)]  # packed L R L R ... -> strided views
    x = chans[0].astype(np.float32)
    for c in chans[1:]:
        x += c
    if offset:
        x += np.float32(offset * len(chans))
    x *= np.float32(scale / len(chans))
    return x


@dataclass
class _Decoding:
    """_decode_stream's state: the growing 16 kHz output and the native-rate block waiting for the resampler."""

    buf: np.ndarray  # float32 output, valid up to n
    n: int = 0
    rate: int | None = None  # native rate of the pending block
    resampler: Any = None  # av.AudioResampler for that rate (PyAV ships no types)
    pending: list[np.ndarray] = field(default_factory=list)
    pending_n: int = 0


def _decode_stream(
    av: ModuleType,
    container: Any,
    stream: Any,
    hard_limit: float,
    limit: float | None,
    expected_seconds: float | None = None,
) -> np.ndarray:
    """Decode, downmix at the native rate (numpy channel average), then resample mono blocks to 16 kHz
    with one stateful ffmpeg resampler per input rate (seamless across blocks). ``container`` and ``stream``
    are PyAV's (untyped)."""
    # one growing output buffer (sized from the declared duration when known): peak memory ~1x the output
    cap = int(((expected_seconds if expected_seconds else 30.0) + 1.0) * SAMPLE_RATE)
    st = _Decoding(np.empty(min(cap, int(hard_limit * SAMPLE_RATE) + SAMPLE_RATE), np.float32))
    errors = 0
    decoded_any = False
    t0 = time.monotonic()
    max_samples = int(hard_limit * SAMPLE_RATE)

    def append(a: np.ndarray) -> None:
        n, buf = a.shape[0], st.buf
        if st.n + n > buf.shape[0]:
            grown = np.empty(max(st.n + n, int(buf.shape[0] * 1.5)), np.float32)
            grown[: st.n] = buf[: st.n]
            st.buf = buf = grown
        buf[st.n : st.n + n] = a
        st.n += n

    def flush(final: bool) -> None:
        rate = st.rate
        if st.pending:
            x = np.concatenate(st.pending) if len(st.pending) > 1 else st.pending[0]
            st.pending, st.pending_n = [], 0
            if rate == SAMPLE_RATE:
                append(x)
            else:
                if st.resampler is None:
                    st.resampler = av.AudioResampler(format="fltp", layout="mono", rate=SAMPLE_RATE)
                fr = av.AudioFrame.from_ndarray(x[None], format="fltp", layout="mono")
                fr.rate = rate
                for o in st.resampler.resample(fr):
                    append(o.to_ndarray()[0])
        if final and st.resampler is not None:
            for o in st.resampler.resample(None):
                append(o.to_ndarray()[0])
            st.resampler = None

    def check_budget() -> None:
        total = st.n + st.pending_n * SAMPLE_RATE / max(st.rate or SAMPLE_RATE, 1)
        if total > max_samples:
            secs = total / SAMPLE_RATE
            if limit is not None:
                raise _too_long(secs, limit)
            raise TooLongAudio(f"The audio is longer than {HARD_LIMIT_SECONDS:g} s, which is not supported.")
        if time.monotonic() - t0 > DECODE_DEADLINE_S:
            raise CorruptAudio(
                f"Decoding took longer than {DECODE_DEADLINE_S:g} s; the file is probably damaged. "
                f"Accepted formats: {ACCEPTED_FORMATS}."
            )

    try:
        packets = container.demux(stream)
        while True:
            try:
                packet = next(packets)
            except StopIteration:
                break
            except Exception:  # demuxer error mid-file: keep what decoded so far
                errors += 1
                if errors > MAX_DECODE_ERRORS or not decoded_any:
                    raise
                break
            try:
                frames = packet.decode()
            except Exception:
                errors += 1
                if errors > MAX_DECODE_ERRORS:
                    raise
                continue
            for frame in frames:
                decoded_any = True
                if frame.rate != st.rate:
                    flush(final=True)
                    st.rate = frame.rate
                x = _frame_mono(frame)
                st.pending.append(x)
                st.pending_n += x.shape[0]
                if st.pending_n >= _BLOCK:
                    flush(final=False)
            check_budget()
        flush(final=True)
    except AudioError:
        raise
    except Exception as e:
        if not decoded_any:
            raise CorruptAudio(
                "The audio track could not be decoded (the file is damaged or uses an unsupported "
                f"codec). Accepted formats: {ACCEPTED_FORMATS}."
            ) from e
        flush(final=True)
    check_budget()
    return st.buf[: st.n]
