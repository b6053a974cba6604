"""Upload validation, done completely in the API process before anything is stored.
Every rejection is a ProblemError (4xx) with a message a user can act on."""

from __future__ import annotations

import io
import math
import struct
import zipfile
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from imitator.constants import FPS, SAMPLE_RATE
from imitator.runtime import errors as codes

from .problems import ProblemError, problem_for

if TYPE_CHECKING:
    from imitator.face.emotion import EmotionKey
    from imitator.face.gestures import GestureConfig

MAX_PLAUSIBLE_METRES = 5.0  # a face larger than this is almost surely in millimetres/centimetres
AUDIO_CLIP_TOLERANCE_S = 1.0


# ---------------------------------------------------------------- audio
def decode_audio_checked(data: bytes, max_seconds: float, what: str = "audio") -> np.ndarray:
    """Decode with runtime.audio.decode_audio (which refuses empty, corrupt, non-finite, silent and too long
    audio, each with its code); its errors become the 4xx of the same code."""
    if not data:
        raise problem_for(codes.EMPTY_AUDIO, f"the {what} upload is empty (0 bytes)")
    from imitator.runtime import audio as rta  # numpy + PyAV only

    try:
        samples = rta.decode_audio(data, max_seconds=max_seconds)
    except rta.AudioError as e:
        raise problem_for(e.code, str(e)) from None
    except (MemoryError, KeyboardInterrupt):
        raise
    except Exception as e:  # a decoder failure the runtime did not wrap: still the client's file
        raise problem_for(
            codes.UNSUPPORTED_AUDIO,
            f"The {what} could not be decoded ({type(e).__name__}). Accepted formats: {rta.ACCEPTED_FORMATS}.",
        ) from e
    samples = np.asarray(samples, dtype=np.float32).reshape(-1)
    # the decoder's own checks, restated at the API's edge (they cost one pass over the samples)
    if samples.size == 0:
        raise problem_for(codes.EMPTY_AUDIO, f"{what} contains no samples")
    if not np.all(np.isfinite(samples)):
        raise problem_for(codes.NON_FINITE_AUDIO, f"{what} contains NaN or infinite samples")
    if samples.size < SAMPLE_RATE // FPS:  # less than one frame: the audio model's front end has nothing to read
        raise ProblemError(
            422,
            "audio-too-short",
            f"{what} holds {samples.size} samples ({samples.size / SAMPLE_RATE * 1000:.1f} ms); at least one frame "
            f"({SAMPLE_RATE // FPS} samples, 1/{FPS} s) is needed",
            "Audio too short",
        )
    if samples.size > max_seconds * SAMPLE_RATE + SAMPLE_RATE // 10:
        raise problem_for(
            codes.AUDIO_TOO_LONG, f"{what} is {samples.size / SAMPLE_RATE:.1f} s long; the limit is {max_seconds:g} s"
        )
    return samples


# ---------------------------------------------------------------- reference clip
# An NPZ is a zip of .npy members, and a few hundred KB of deflated zeros can inflate to gigabytes.
# So nothing but the zip directory and each member's .npy header (shape, dtype: a few KB inflated) is
# read before the declared shape is checked against the limits, and each member's zip-declared size
# must equal header + declared data (zipfile never inflates past it). The vertices are then inflated
# a block at a time straight into the 30 fps float32 result: a request holds at most that result
# (max_clip_seconds x 30 x V x 12 bytes, 50 MB at the defaults) whatever the source fps and dtype.
MAX_NPZ_MEMBERS = 8  # a clip has vertices, fps and template; a few spare for tools' extras
MAX_NPZ_DIRECTORY = 64 * 1024  # bytes of zip central directory zipfile may parse
MAX_FPS = 240.0
READ_BLOCK = 4 * 2**20  # source bytes inflated per read


@dataclass
class ValidatedClip:
    vertices: np.ndarray  # (T,V,3) float32, 30 fps
    template: np.ndarray | None
    source_fps: float
    duration_s: float


def _invalid(detail: str) -> ProblemError:
    return problem_for(codes.INVALID_CLIP, detail)


def _too_large(detail: str) -> ProblemError:
    return problem_for(codes.CLIP_TOO_LARGE, detail)


def _open_zip(data: bytes) -> zipfile.ZipFile:
    """Check the end-of-central-directory record before zipfile parses the directory: a small upload
    can list millions of members, and zipfile builds an object for every one."""
    eocd = data.rfind(b"PK\x05\x06", max(0, len(data) - 22 - 65535))
    if eocd < 0 or len(data) < eocd + 22:
        raise _invalid("the clip is not an NPZ file (np.savez / np.savez_compressed) with a 'vertices' array")
    members, directory = struct.unpack_from("<HI", data, eocd + 10)
    zip64 = data[max(0, eocd - 20) : eocd].startswith(b"PK\x06\x07")  # zipfile would take the counts from there
    if zip64 or members > MAX_NPZ_MEMBERS or directory > MAX_NPZ_DIRECTORY:
        what = "a ZIP64 directory" if zip64 else f"{members} members ({_size(directory)} of directory)"
        raise _invalid(
            f"the clip NPZ lists {what}; a clip holds at most {MAX_NPZ_MEMBERS} arrays "
            "('vertices', optional 'fps' and 'template')"
        )
    try:
        return zipfile.ZipFile(io.BytesIO(data))
    except Exception as e:
        raise _invalid(f"the clip NPZ could not be read: {e}") from None


def _size(n: int) -> str:
    return f"{n / 2**20:.1f} MB" if n >= 2**20 else f"{n / 2**10:.1f} KB" if n >= 2**10 else f"{n} bytes"


class _Member:
    """One .npy member, opened without inflating its data: only the header is read, and the zip's
    declared size must agree with it, so checking the declared shape bounds what can be inflated;
    the data is then read only through read_exact, never more than the header declares."""

    def __init__(self, zf: zipfile.ZipFile, info: zipfile.ZipInfo, key: str):
        self.key = key
        try:
            self.f = zf.open(info)
            version = np.lib.format.read_magic(self.f)
            read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
            self.shape, self.fortran, self.dtype = read(self.f)
            self.shape = tuple(int(n) for n in self.shape)
            self.nbytes = math.prod(self.shape) * self.dtype.itemsize  # Python ints: no overflow
            header = self.f.tell()
        except ProblemError:
            raise
        except Exception as e:
            raise _invalid(f"the clip's '{key}' could not be read: {e}") from None
        # a header that lies about its data (object arrays are pickles of any size: refused by dtype)
        if info.file_size != header + self.nbytes and not self.dtype.hasobject:
            raise _invalid(
                f"the clip's '{key}' holds {_size(info.file_size - header)} of data but its header "
                f"declares {_size(self.nbytes)} ({self.shape} {self.dtype}); write it with np.savez"
            )

    def read_exact(self, n: int) -> bytes:
        try:
            data = self.f.read(n)
        except Exception as e:  # bad CRC, corrupt deflate stream
            raise _invalid(f"the clip's '{self.key}' could not be read: {e}") from None
        if len(data) != n:
            raise _invalid(f"the clip's '{self.key}' is truncated ({_size(n)} expected, {_size(len(data))} there)")
        return data

    def array(self) -> np.ndarray:
        """The whole (small) array: fps, template."""
        data = np.frombuffer(self.read_exact(self.nbytes), self.dtype)
        return data.reshape(self.shape, order="F" if self.fortran else "C")


def inspect_clip(
    data: bytes, num_vertices: int, min_seconds: float, max_seconds: float, max_array_bytes: int
) -> ClipUpload:
    """Every check that needs no vertex data (zip directory, headers, fps, duration, sizes): a bad
    clip fails here cheaply, and so can a wrong audio pairing (check_clip_audio) before load()."""
    if not data:
        raise problem_for(codes.EMPTY_CLIP, "the clip upload is empty (0 bytes)")
    zf = _open_zip(data)
    infos = {}
    for info in zf.infolist():  # np.load's names: 'vertices.npy' (np.savez) or 'vertices'
        infos[info.filename[:-4] if info.filename.endswith(".npy") else info.filename] = info
    if "vertices" not in infos:
        raise _invalid(f"the clip NPZ has no 'vertices' array (found: {', '.join(sorted(infos)) or 'nothing'})")
    fps = float(FPS)
    if "fps" in infos:
        m = _Member(zf, infos["fps"], "fps")
        if math.prod(m.shape) != 1 or m.dtype.kind not in "iuf":
            raise _invalid(f"'fps' must be one number between 1 and {MAX_FPS:g}; got {m.shape} {m.dtype}")
        fps = float(m.array().reshape(-1)[0])
        if not np.isfinite(fps) or not (1.0 <= fps <= MAX_FPS):
            raise _invalid(f"'fps' must be one number between 1 and {MAX_FPS:g}; got {fps:g}")
    # float16/32/64 (converted to float32), (T, V, 3) and T <= max_seconds x fps: these checks bound
    # the zip-declared size to max_seconds x fps x V x 3 x 8 bytes before anything is inflated
    m = _Member(zf, infos["vertices"], "vertices")
    shape, dtype = m.shape, m.dtype
    if dtype.kind != "f" or dtype.itemsize > 8:
        raise _invalid(f"'vertices' must be float16, float32 or float64 (got {dtype})")
    if len(shape) != 3 or shape[2] != 3:
        raise _invalid(f"'vertices' must have shape (T, V, 3); got {shape}")
    if shape[1] != num_vertices:
        raise problem_for(
            codes.WRONG_TOPOLOGY,
            f"'vertices' has {shape[1]} vertices per frame but the model's "
            f"topology has {num_vertices}; send the clip in the model topology",
        )
    frames = shape[0]
    duration = frames / fps
    if frames == 0 or duration < min_seconds:
        raise problem_for(
            codes.CLIP_TOO_SHORT,
            f"the clip is {duration:.2f} s long ({frames} frames at {fps:g} fps); at least {min_seconds:g} s is needed",
        )
    if duration > max_seconds:
        raise problem_for(
            codes.CLIP_TOO_LONG,
            f"the clip is {duration:.1f} s long ({frames} frames at {fps:g} fps); the limit is {max_seconds:g} s",
        )
    if m.nbytes > max_array_bytes:
        raise _too_large(
            f"the clip's 'vertices' declare {m.nbytes / 2**20:.1f} MB ({shape} {dtype}) once "
            f"decompressed; the limit is {max_array_bytes / 2**20:.1f} MB (send float32, or fewer frames)"
        )
    template = None
    if "template" in infos:
        template = _Member(zf, infos["template"], "template")
        if template.shape != (num_vertices, 3) or template.dtype.kind != "f":
            raise problem_for(
                codes.WRONG_TOPOLOGY,
                f"'template' must have shape ({num_vertices}, 3) floats; got {template.shape} {template.dtype}",
            )
    return ClipUpload(m, template, fps, duration)


@dataclass
class ClipUpload:
    """A clip whose headers passed inspect_clip; load() inflates and checks the data."""

    vertices: _Member
    template: _Member | None
    fps: float
    duration_s: float

    def load(self) -> ValidatedClip:
        template = None
        if self.template is not None:
            template = self.template.array().astype(np.float32)
            if not np.all(np.isfinite(template)):
                raise problem_for(codes.NON_FINITE_CLIP, "'template' contains NaN or infinite values")
        verts = _resampled(_checked_blocks(self.vertices), self.vertices.shape, self.fps)
        if self.vertices.f.read(1):  # cannot happen once the zip size matched the header; cheap to make sure
            raise _invalid("the clip's 'vertices' hold more data than their header declares")
        return ValidatedClip(verts, template, self.fps, self.duration_s)


def _checked_blocks(m: _Member) -> Iterator[tuple[int, np.ndarray]]:
    """(first frame, float32 block) of the vertices, a few MB of source at a time, each checked for
    NaN and for units as it arrives."""
    frames, v, _ = m.shape
    per_frame = v * 3
    if m.fortran:  # frames are not contiguous in a Fortran-ordered file: gather all of them first, as
        # float32 (at most max_clip_seconds x fps x V x 12 bytes), read a block at a time
        flat = np.empty(frames * per_frame, np.float32)
        step = max(1, READ_BLOCK // m.dtype.itemsize)
        for i in range(0, flat.size, step):
            n = min(step, flat.size - i)
            flat[i : i + n] = np.frombuffer(m.read_exact(n * m.dtype.itemsize), m.dtype)
        whole = flat.reshape(3, v, frames).T
        blocks = ((i, np.ascontiguousarray(whole[i : i + 256])) for i in range(0, frames, 256))
    else:
        step = max(1, READ_BLOCK // (per_frame * m.dtype.itemsize))
        blocks = (
            (
                i,
                np.frombuffer(m.read_exact(min(step, frames - i) * per_frame * m.dtype.itemsize), m.dtype)
                .reshape(-1, v, 3)
                .astype(np.float32),
            )
            for i in range(0, frames, step)
        )
    for start, block in blocks:
        bad = ~np.isfinite(block)
        if bad.any():
            first = start + int(np.argwhere(bad.any(axis=(1, 2)))[0, 0])
            raise problem_for(
                codes.NON_FINITE_CLIP, f"'vertices' contains NaN or infinite values (first in frame {first})"
            )
        peak = float(np.max(np.abs(block)))
        if peak > MAX_PLAUSIBLE_METRES:
            raise problem_for(
                codes.INVALID_UNITS,
                f"'vertices' reaches {peak:g}; coordinates must be metres "
                "(millimetre or centimetre data must be scaled)",
            )
        yield start, block


def _resampled(blocks: Iterable[tuple[int, np.ndarray]], shape: tuple, fps_in: float) -> np.ndarray:
    """Linear interpolation in time to FPS, fed block by block: output frame j lies between
    source frames i0[j] and i1[j] = i0[j] + 1, and is written once the block holding i1[j] is in."""
    t_in = shape[0]
    t_out = max(1, int(round(t_in / fps_in * FPS)))
    pos = np.minimum(np.arange(t_out) * (fps_in / FPS), t_in - 1)
    i0 = np.floor(pos).astype(np.int64)
    i1 = np.minimum(i0 + 1, t_in - 1)
    w = (pos - i0).astype(np.float32)[:, None, None]
    out = np.empty((t_out,) + tuple(shape[1:]), np.float32)
    done, prev = 0, None
    for start, block in blocks:
        src = block if prev is None else np.concatenate([prev, block])  # prev: the frame before start
        first = start - (prev is not None)
        end = int(np.searchsorted(i1, start + len(block)))  # outputs whose i1 is in by now
        if end > done:
            a, b = src[i0[done:end] - first], src[i1[done:end] - first]
            out[done:end] = a * (1 - w[done:end]) + b * w[done:end]
            done = end
        prev = block[-1:]
    return out


def check_clip_audio(clip_seconds: float, audio: np.ndarray) -> None:
    """The audio belongs to the clip: their durations agree within AUDIO_CLIP_TOLERANCE_S."""
    audio_s = audio.size / SAMPLE_RATE
    if abs(audio_s - clip_seconds) > AUDIO_CLIP_TOLERANCE_S:
        raise problem_for(
            codes.CLIP_AUDIO_MISMATCH,
            f"the audio is {audio_s:.2f} s long but the clip is "
            f"{clip_seconds:.2f} s; send the speech recorded with the clip",
        )


def match_clip_and_audio(
    clip: ValidatedClip, audio: np.ndarray, min_seconds: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Check the audio belongs to the clip (durations agree within a second), then crop both to the
    common length so that frames = round(samples / 16000 * 30)."""
    audio_s = audio.size / SAMPLE_RATE
    check_clip_audio(clip.vertices.shape[0] / FPS, audio)
    frames = min(clip.vertices.shape[0], int(audio_s * FPS))
    if frames / FPS < min_seconds:
        raise problem_for(
            codes.CLIP_TOO_SHORT,
            f"clip and audio overlap for only {frames / FPS:.2f} s; "
            f"at least {min_seconds:g} s of speech with motion is needed",
        )
    samples = int(round(frames / FPS * SAMPLE_RATE))
    return clip.vertices[:frames], audio[:samples]


# the living face's form fields (POST /v1/animations): parsed before the audio is decoded, 422 naming the field
MAX_LIVING_FIELD_CHARS = 20000


def living_face_fields(gestures: str | None, emotion: str | None) -> tuple[GestureConfig, list[EmotionKey]]:
    """(GestureConfig, emotion keyframes) of the request's `gestures` and `emotion` fields (runtime/living.py);
    a bad value is a 422 invalid-gestures / invalid-emotion whose detail and `errors` name the field."""
    from imitator.face.emotion import EmotionError
    from imitator.face.gestures import GestureConfigError
    from imitator.runtime.living import emotion_from_field, gestures_from_field

    def bad(code: codes.ErrorCode, e: ValueError, field: str) -> ProblemError:
        p = problem_for(code, str(e))
        p.errors = [{"field": field, "message": str(e)}]
        return p

    for name, value in (("gestures", gestures), ("emotion", emotion)):
        if value is not None and len(value) > MAX_LIVING_FIELD_CHARS:
            code = codes.INVALID_GESTURES if name == "gestures" else codes.INVALID_EMOTION
            raise bad(code, ValueError(f"{name}: at most {MAX_LIVING_FIELD_CHARS} characters"), name)
    try:
        config = gestures_from_field(gestures)
    except GestureConfigError as e:
        raise bad(codes.INVALID_GESTURES, e, e.field) from None
    try:
        keys = emotion_from_field(emotion)
    except EmotionError as e:
        raise bad(codes.INVALID_EMOTION, e, e.field) from None
    return config, keys
