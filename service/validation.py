"""Upload validation, done completely in the API process before anything is stored.
Every rejection is a ProblemError (4xx) with a message a user can act on."""
from __future__ import annotations

import io
import zipfile
from dataclasses import dataclass
from typing import Optional

import numpy as np

from imitator.constants import SAMPLE_RATE

from .problems import ProblemError

MODEL_FPS = 30
SILENCE_PEAK = 1e-4          # fallback check when the decoder does not flag silence itself
MAX_PLAUSIBLE_METRES = 5.0   # a face larger than this is almost surely in millimetres/centimetres
AUDIO_CLIP_TOLERANCE_S = 1.0


def _unprocessable(slug: str, detail: str, title: str) -> ProblemError:
    return ProblemError(422, slug, detail, title)


# ---------------------------------------------------------------- audio
def decode_audio_checked(data: bytes, max_seconds: float, what: str = "audio") -> np.ndarray:
    """Decode with runtime.audio.decode_audio; map its errors (and NaN / silent output) to 4xx."""
    if not data:
        raise _unprocessable("empty-audio", f"the {what} upload is empty (0 bytes)", "Empty audio")
    from imitator.runtime import audio as rta  # numpy + PyAV only

    try:
        samples = rta.decode_audio(data, max_seconds=max_seconds)
    except rta.TooLongAudio as e:
        raise _unprocessable("audio-too-long", str(e), "Audio too long")
    except rta.SilentAudio as e:
        raise _unprocessable("silent-audio", str(e), "Silent audio")
    except rta.EmptyAudio as e:
        raise _unprocessable("empty-audio", str(e), "Empty audio")
    except getattr(rta, "NonFiniteAudio", ()) as e:
        raise _unprocessable("non-finite-audio", str(e), "Invalid audio samples")
    except rta.CorruptAudio as e:
        raise _unprocessable("unsupported-audio", str(e), "Unreadable audio")
    except rta.AudioError as e:
        raise _unprocessable("unsupported-audio", str(e), "Unreadable audio")
    except (MemoryError, KeyboardInterrupt):
        raise
    except Exception as e:  # a decoder failure the runtime did not wrap: still the client's file
        raise _unprocessable("unsupported-audio", f"The {what} could not be decoded ({type(e).__name__}). "
                             f"Accepted formats: {getattr(rta, 'ACCEPTED_FORMATS', 'WAV, FLAC, MP3, Ogg, M4A')}.",
                             "Unreadable audio")
    samples = np.asarray(samples, dtype=np.float32).reshape(-1)
    if samples.size == 0:
        raise _unprocessable("empty-audio", f"{what} contains no samples", "Empty audio")
    if not np.all(np.isfinite(samples)):
        raise _unprocessable("non-finite-audio", f"{what} contains NaN or infinite samples", "Invalid audio")
    if samples.size > max_seconds * SAMPLE_RATE + SAMPLE_RATE // 10:
        raise _unprocessable("audio-too-long", f"{what} is {samples.size / SAMPLE_RATE:.1f} s long; "
                             f"the limit is {max_seconds:g} s", "Audio too long")
    if float(np.max(np.abs(samples))) < SILENCE_PEAK:
        raise _unprocessable("silent-audio", f"{what} is silent (no signal above -80 dBFS); "
                             "send a recording of speech", "Silent audio")
    return samples


# ---------------------------------------------------------------- reference clip
@dataclass
class ValidatedClip:
    vertices: np.ndarray          # (T,V,3) float32, 30 fps
    template: Optional[np.ndarray]
    source_fps: float
    duration_s: float


def _npy_header(z: np.lib.npyio.NpzFile, key: str):
    """(shape, dtype) of a member without decompressing it (guards against zip bombs)."""
    with z.zip.open(key + ".npy") as f:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(f)
        else:
            shape, _, dtype = np.lib.format.read_array_header_2_0(f)
    return shape, dtype


def load_clip(data: bytes, num_vertices: int, min_seconds: float, max_seconds: float,
              max_array_bytes: int) -> ValidatedClip:
    title = "Invalid reference clip"
    if not data:
        raise _unprocessable("empty-clip", "the clip upload is empty (0 bytes)", "Empty clip")
    if not zipfile.is_zipfile(io.BytesIO(data)):
        raise _unprocessable("invalid-clip", "the clip is not an NPZ file (np.savez / np.savez_compressed) "
                             "with a 'vertices' array", title)
    try:
        z = np.load(io.BytesIO(data), allow_pickle=False)
    except Exception as e:
        raise _unprocessable("invalid-clip", f"the clip NPZ could not be read: {e}", title)
    with z:
        names = set(z.files)
        if "vertices" not in names:
            raise _unprocessable("invalid-clip", f"the clip NPZ has no 'vertices' array (found: "
                                 f"{', '.join(sorted(names)) or 'nothing'})", title)
        fps = float(MODEL_FPS)
        try:
            if "fps" in names:
                shape, dtype = _npy_header(z, "fps")
                if int(np.prod(shape)) != 1 or dtype.kind not in "iuf":
                    raise ValueError
                fps = float(np.asarray(z["fps"]).reshape(-1)[0])
                if not np.isfinite(fps) or not (1.0 <= fps <= 240.0):
                    raise ValueError
        except ValueError:
            raise _unprocessable("invalid-clip", "'fps' must be one number between 1 and 240", title)
        except Exception as e:
            raise _unprocessable("invalid-clip", f"the clip's 'fps' could not be read: {e}", title)
        try:
            shape, dtype = _npy_header(z, "vertices")
        except Exception as e:
            raise _unprocessable("invalid-clip", f"the clip's 'vertices' could not be read: {e}", title)
        if dtype.kind != "f":
            raise _unprocessable("invalid-clip", f"'vertices' must be floating point (got {dtype})", title)
        if len(shape) != 3 or shape[2] != 3:
            raise _unprocessable("invalid-clip", f"'vertices' must have shape (T, V, 3); got {tuple(shape)}", title)
        if shape[1] != num_vertices:
            raise _unprocessable("wrong-topology", f"'vertices' has {shape[1]} vertices per frame but the model's "
                                 f"topology has {num_vertices}; send the clip in the model topology",
                                 "Wrong topology")
        frames = int(shape[0])
        duration = frames / fps
        if duration < min_seconds:
            raise _unprocessable("clip-too-short", f"the clip is {duration:.2f} s long ({frames} frames at "
                                 f"{fps:g} fps); at least {min_seconds:g} s is needed", "Clip too short")
        if duration > max_seconds:
            raise _unprocessable("clip-too-long", f"the clip is {duration:.1f} s long; the limit is "
                                 f"{max_seconds:g} s", "Clip too long")
        if frames * num_vertices * 3 * dtype.itemsize > max_array_bytes:
            raise _unprocessable("clip-too-large", "the clip's 'vertices' array is too large once decompressed",
                                 "Clip too large")
        try:
            verts = np.asarray(z["vertices"], dtype=np.float32)
        except Exception as e:
            raise _unprocessable("invalid-clip", f"the clip's 'vertices' could not be read: {e}", title)
        template = None
        if "template" in names:
            try:
                tshape, tdtype = _npy_header(z, "template")
                if tuple(tshape) != (num_vertices, 3) or tdtype.kind != "f":
                    raise ValueError(f"'template' must have shape ({num_vertices}, 3) floats; got "
                                     f"{tuple(tshape)} {tdtype}")
                template = np.asarray(z["template"], dtype=np.float32)
            except ValueError as e:
                raise _unprocessable("wrong-topology" if "shape" in str(e) else "invalid-clip", str(e), title)
            except Exception as e:
                raise _unprocessable("invalid-clip", f"the clip's 'template' could not be read: {e}", title)
            if not np.all(np.isfinite(template)):
                raise _unprocessable("non-finite-clip", "'template' contains NaN or infinite values", title)
    bad = ~np.isfinite(verts)
    if bad.any():
        first = int(np.argwhere(bad.any(axis=(1, 2)))[0, 0])
        raise _unprocessable("non-finite-clip", f"'vertices' contains {int(bad.sum())} NaN or infinite values "
                             f"(first in frame {first})", title)
    peak = float(np.max(np.abs(verts))) if verts.size else 0.0
    if peak > MAX_PLAUSIBLE_METRES:
        raise _unprocessable("invalid-units", f"'vertices' reaches {peak:g}; coordinates must be metres "
                             "(millimetre or centimetre data must be scaled)", title)
    if fps != MODEL_FPS:
        verts = resample(verts, fps, MODEL_FPS)
    return ValidatedClip(verts, template, fps, duration)


def resample(verts: np.ndarray, fps_in: float, fps_out: float) -> np.ndarray:
    """Linear interpolation in time, (T,V,3) at fps_in -> (T',V,3) at fps_out."""
    t_in = verts.shape[0]
    duration = t_in / fps_in
    t_out = max(1, int(round(duration * fps_out)))
    pos = np.minimum(np.arange(t_out) * (fps_in / fps_out), t_in - 1)
    i0 = np.floor(pos).astype(np.int64)
    i1 = np.minimum(i0 + 1, t_in - 1)
    w = (pos - i0).astype(np.float32)[:, None, None]
    return (verts[i0] * (1 - w) + verts[i1] * w).astype(np.float32)


def match_clip_and_audio(clip: ValidatedClip, audio: np.ndarray,
                         min_seconds: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Check the audio belongs to the clip (durations agree within a second), then crop both to the
    common length so that frames = round(samples / 16000 * 30)."""
    audio_s = audio.size / SAMPLE_RATE
    clip_s = clip.vertices.shape[0] / MODEL_FPS
    if abs(audio_s - clip_s) > AUDIO_CLIP_TOLERANCE_S:
        raise _unprocessable("clip-audio-mismatch", f"the audio is {audio_s:.2f} s long but the clip is "
                             f"{clip_s:.2f} s; send the speech recorded with the clip", "Clip and audio disagree")
    frames = min(clip.vertices.shape[0], int(audio_s * MODEL_FPS))
    if frames / MODEL_FPS < min_seconds:
        raise _unprocessable("clip-too-short", f"clip and audio overlap for only {frames / MODEL_FPS:.2f} s; "
                             f"at least {min_seconds:g} s of speech with motion is needed", "Clip too short")
    samples = int(round(frames / MODEL_FPS * SAMPLE_RATE))
    return clip.vertices[:frames], audio[:samples]
