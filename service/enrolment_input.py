"""The input of an NPZ-clip enrolment, validated and written one clip at a time.

A request may carry up to 16 clips, each within the per-clip limit. Holding all of them decoded, then a second
copy for np.savez, cost 2 GB for one request (issue 35). Here the whole request is bounded (the clips' total
length, from their headers, before anything is inflated) and each clip is decoded, checked and appended to the
job's input.npz on disk before the next one is opened, so a request holds about one decoded clip at a time.
"""

from __future__ import annotations

import zipfile
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from imitator.runtime import errors as codes

from .problems import ProblemError, problem_for
from .uploads import read_upload
from .validation import check_clip_audio, decode_audio_checked, inspect_clip, match_clip_and_audio

if TYPE_CHECKING:
    from fastapi import UploadFile

    from .settings import Settings


class NpzWriter:
    """np.savez's format (uncompressed .npy members in a zip; np.load reads it), one array at a time."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self._zf = zipfile.ZipFile(self.path, "w", zipfile.ZIP_STORED, allowZip64=True)

    def add(self, name: str, array: npt.ArrayLike) -> None:
        with self._zf.open(name + ".npy", "w", force_zip64=True) as f:
            np.lib.format.write_array(f, np.asanyarray(array), allow_pickle=False)

    def close(self) -> None:
        self._zf.close()


def check_total_seconds(durations: list[float], max_seconds: float) -> None:
    """The clips of one request together within one clip's limit (IMITATOR_MAX_CLIP_SECONDS)."""
    total = float(sum(durations))
    if len(durations) > 1 and total > max_seconds:
        raise problem_for(
            codes.CLIP_TOO_LONG,
            f"the {len(durations)} clips together are {total:.1f} s long; an enrolment takes at most "
            f"{max_seconds:g} s of clips in all (send fewer or shorter clips)",
        )


def for_clip(i: int, n: int, e: ProblemError) -> ProblemError:
    """Name the clip in the detail when there are several."""
    if n > 1:
        e.detail = f"clip {i + 1} of {n}: {e.detail}"
    return e


def write_npz_input(
    path: Path, clips_bytes: list[bytes], audio_uploads: list[UploadFile], num_vertices: int, s: Settings
) -> None:
    """Validate the clips (bytes; each entry is released once written) and their audio (UploadFiles, read one at a
    time) and write the job input the worker reads: n_clips, vertices_i, audio_i, source_fps_i, template_i."""
    n = len(clips_bytes)
    max_array = 4 * s.max_clip_bytes + 2**26
    heads = []
    for i, data in enumerate(clips_bytes):  # headers only: a bad or too long request fails before any inflating
        try:
            heads.append(inspect_clip(data, num_vertices, s.min_clip_seconds, s.max_clip_seconds, max_array))
        except ProblemError as e:
            raise for_clip(i, n, e) from None
    check_total_seconds([h.duration_s for h in heads], s.max_clip_seconds)
    writer = NpzWriter(path)
    try:
        writer.add("n_clips", np.int32(n))
        audio_total = 0
        for i, a in enumerate(audio_uploads):
            try:
                audio_bytes = read_upload(a, s.max_audio_bytes, "audio")
                audio_total += len(audio_bytes)
                if audio_total > s.max_audio_bytes:
                    raise ProblemError(
                        413,
                        "payload-too-large",
                        f"the audio parts together are larger than {s.max_audio_bytes / 2**20:.2f} MB",
                    )
                samples = decode_audio_checked(audio_bytes, s.max_audio_seconds, what="audio")
                del audio_bytes
                check_clip_audio(heads[i].duration_s, samples)
                vc = heads[i].load()
                verts, samples = match_clip_and_audio(vc, samples, s.min_clip_seconds)
            except ProblemError as e:
                raise for_clip(i, n, e) from None
            writer.add(f"vertices_{i}", verts)
            writer.add(f"audio_{i}", samples)
            writer.add(f"source_fps_{i}", np.float32(vc.source_fps))
            if vc.template is not None:
                writer.add(f"template_{i}", vc.template)
            heads[i] = clips_bytes[i] = None  # type: ignore[call-overload]  # this clip's memory goes now
            del vc, verts, samples
    finally:
        writer.close()
