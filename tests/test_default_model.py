"""The shipped default model: small, intact, and it articulates speech from unheard voices.

The quality targets themselves live in the benchmark (benchmarks/results/quality.json); these are
regression guards on the shipped weights: a model that stopped closing on bilabials, or stopped
opening on open vowels, fails here.
"""

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest

from imitator.corpus.phones import BILABIALS, OPEN_VOWELS
from imitator.corpus.tts import Voice, synthesize
from imitator.face.metrics import lip_distance_curve_mm
from imitator.runtime.animator import Animator

ROOT = Path(__file__).resolve().parent.parent
SHIPPED = ROOT / "assets" / "default_model"
EXPORT = SHIPPED / "export"

# Sentences written for this test (not in the corpus), spoken by the test-only festival family
# and by an espeak accent/variant no training speaker uses.
CASES = [
    (Voice("festival", "kal_diphone"), "My brother bought a bamboo lamp in Bombay."),
    (Voice("festival", "cmu_us_slt_arctic_hts"), "Please pass me the map before the big parade begins."),
    (Voice("espeak", "en-gb-x-rp+m3"), "Maybe Pam can pick up the bread by mid morning."),
]


def test_shipped_weights_are_small_and_match_their_hashes():
    total = sum(p.stat().st_size for p in SHIPPED.rglob("*") if p.is_file())
    assert total < 100e6  # the project's budget for shipped weights (Whisper tiny.en's encoder is 33 MB of it)
    meta = json.loads((EXPORT / "metadata.json").read_text())
    assert meta["files"], "metadata lists no files"
    for name, digest in meta["files"].items():
        assert hashlib.sha256((EXPORT / name).read_bytes()).hexdigest() == digest, name
    cfg = json.loads((SHIPPED / "config.json").read_text())
    assert cfg["generic_style"]["chosen_on"].startswith("validation")


@pytest.fixture(scope="module")
def animator():
    return Animator(EXPORT)


def test_shipped_model_closes_on_bilabials_and_opens_on_open_vowels(animator):
    closures, openings = [], []
    for voice, text in CASES:
        utt = synthesize(text, voice)
        anim = animator.animate(utt.audio)
        assert anim.vertices.shape[1:] == (468, 3) and np.isfinite(anim.vertices).all()
        d = lip_distance_curve_mm(anim.vertices, anim.inner_lip_pair)
        for p, (a, b) in zip(utt.phones, utt.phone_times, strict=True):
            c = int(round(0.5 * (a + b) * 30))
            if p in BILABIALS:
                closures.append(d[max(0, c - 2) : c + 3].min())
            if p in OPEN_VOWELS:
                openings.append(d[max(0, c - 1) : c + 2].max())
    closures, openings = np.array(closures), np.array(openings)
    assert len(closures) >= 25 and len(openings) >= 15
    assert (openings > 5.0).mean() >= 0.9, openings  # the mouth opens on open vowels
    assert (closures <= 2.0).mean() >= 0.6, closures  # and seals on most m/b/p (see quality.json)
    assert np.median(closures) < 0.25 * np.median(openings)
