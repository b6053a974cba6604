"""An adapted profile closes at m/b/p on real speech at least as often as the generic style (issue 13).

A profile is made the way the enrolment worker makes one (enrolment.pipeline.adapt_and_export on the shipped
model) from four synthetic sentences of a fresh speaker whose rest mouth is open (bench-enrol's smiling
speaker: festival audio, rig motion; synthetic), then both styles animate the real-speech dev clips through the
runtime. Closures are speech content: the profile closes wherever the generic style does (runtime/guide.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from benchmarks.real_speech import load_speech_dir
from imitator.face.lip_phones import score_clip, summarise
from imitator.face.topology import lip_distance

ROOT = Path(__file__).resolve().parent.parent
RUN = ROOT / "assets" / "default_model"
EXPORT = RUN / "export"
DEV = ROOT / "tests" / "data" / "real_speech_dev"


@pytest.fixture(scope="module")
def smiling_profile(tmp_path_factory):
    from benchmarks.enrol import _join, make_speakers
    from imitator.enrolment.pipeline import EnrolmentClip, adapt_and_export

    (spk,) = make_speakers(1, refs=4, held_out=0, seed=7717, log=lambda m: None)  # the one speaker is the smiling one
    assert spk.smiling
    joined = _join(spk.refs)
    out = tmp_path_factory.mktemp("smiling-profile")
    adapt_and_export(
        RUN, EXPORT, [EnrolmentClip(joined.vertices, joined.audio, spk.template)], out, lambda stage, frac: None
    )
    return out


def _recall(animator, clips, profile_dir):
    anims = [animator.animate(c.audio, profile_dir=profile_dir) for c in clips]
    scores = [
        score_clip(c.name, lip_distance(a.vertices, a.inner_lip_pair) * 1000, c.phones)
        for c, a in zip(clips, anims, strict=True)
    ]
    return summarise(scores), anims


@pytest.mark.slow
@pytest.mark.tts
def test_a_profile_closes_on_real_speech_no_less_than_the_generic_style(smiling_profile):
    from imitator.runtime.animator import Animator
    from imitator.runtime.guide import CLOSED_MM, generic_closed_frames

    animator = Animator(EXPORT, threads=2)
    clips = load_speech_dir(DEV)
    generic, generic_anims = _recall(animator, clips, None)
    profile, profile_anims = _recall(animator, clips, smiling_profile)
    print({"generic": generic["closure_recall"], "profile": profile["closure_recall"]})
    assert profile["closure_recall"] >= generic["closure_recall"], (profile, generic)
    assert profile["open_vowel_rate"] >= 0.95, profile
    # the mechanism: on every frame where the generic style's lips are closed, the profile's are too
    for g, p in zip(generic_anims, profile_anims, strict=True):
        frames = generic_closed_frames(g.vertices, g.template, g.inner_lip_pair)
        gap = lip_distance(p.vertices, p.inner_lip_pair) - lip_distance(p.template[None], p.inner_lip_pair)[0]
        assert np.all(gap[frames] * 1000 <= CLOSED_MM + 1e-3), gap[frames] * 1000
