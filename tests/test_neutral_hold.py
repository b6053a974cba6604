"""The neutral hold of a video enrolment (enrolment.video.neutral_from_hold): the first seconds of the clip show
the person's relaxed, silent face, which becomes the profile's neutral face; the rest is the clip."""

from __future__ import annotations

import numpy as np
import pytest

from imitator.enrolment.video import VideoProblem, neutral_from_hold

FPS, SR = 30, 16000


def _clip(hold_s: float = 1.0, speech_s: float = 4.0, speech_in_hold_at: float | None = None, seed: int = 0):
    rng = np.random.default_rng(seed)
    hold, speech = int(hold_s * FPS), int(speech_s * FPS)
    neutral = rng.normal(0, 0.05, (468, 3)).astype(np.float32)
    motion = rng.normal(0, 2e-3, (speech, 468, 3)).astype(np.float32)
    vertices = np.concatenate([neutral[None] + rng.normal(0, 1e-4, (hold, 468, 3)), neutral[None] + 3e-3 + motion])
    audio = np.concatenate([rng.normal(0, 1e-3, hold * SR // FPS), 0.2 * np.sin(np.arange(speech * SR // FPS) * 0.05)])
    if speech_in_hold_at is not None:
        k = int(speech_in_hold_at * SR)
        audio[k : k + SR // 5] = 0.2 * np.sin(np.arange(SR // 5) * 0.05)
    return vertices.astype(np.float32), audio.astype(np.float32), neutral


def test_the_hold_is_the_neutral_face_and_is_cut_from_the_clip():
    vertices, audio, neutral = _clip()
    v, a, got = neutral_from_hold(vertices, audio, 1.0)
    assert len(v) == len(vertices) - FPS and len(a) == len(audio) - SR
    np.testing.assert_array_equal(v, vertices[FPS:])  # the speech part, untouched
    assert np.abs(got - neutral).max() < 1e-4  # the hold's mean, not the speech's (3 mm off)


def test_speech_in_the_hold_is_refused_with_where_it_was_heard():
    vertices, audio, _ = _clip(speech_in_hold_at=0.6)
    with pytest.raises(VideoProblem) as e:
        neutral_from_hold(vertices, audio, 1.0)
    assert e.value.code == "speech-in-neutral-hold" and "0.60 s" in str(e.value), str(e.value)
    neutral_from_hold(vertices, audio, 0.5)  # a shorter hold ends before it: accepted


@pytest.mark.parametrize("hold_s,speech_s,code", [(0.2, 4.0, "neutral-hold-too-short"), (1.0, 1.0, "clip-too-short")])
def test_a_hold_too_short_or_a_clip_without_enough_speech_is_refused(hold_s, speech_s, code):
    vertices, audio, _ = _clip(speech_s=speech_s)
    with pytest.raises(VideoProblem) as e:
        neutral_from_hold(vertices, audio, hold_s)
    assert e.value.code == code, str(e.value)
