import glob
import shutil

import numpy as np
import pytest

from imitator.corpus.phones import BILABIALS
from imitator.corpus.sentences import bilabial_letters, generate_sentences, word_count


def test_deterministic_distinct_and_lengths():
    a = generate_sentences(2000, seed=3)
    assert a == generate_sentences(2000, seed=3)
    assert len(set(a)) == 2000
    assert generate_sentences(50, seed=4) != a[:50]
    assert all(8 <= word_count(s) <= 14 for s in a)
    assert all(s[0].isupper() and s[-1] in ".?" for s in a)
    assert generate_sentences(0, seed=1) == []
    # a/an agreement
    assert not any(" a umbrella" in s or " a orange" in s or " a empty" in s for s in a)


def test_bilabial_share_by_letters():
    s = generate_sentences(500, seed=0)
    assert np.mean([bilabial_letters(x) >= 2 for x in s]) >= 0.3


def test_not_copied_from_harvard():
    s = generate_sentences(300, seed=0)
    assert "The birch canoe slid on the smooth planks." not in s


@pytest.mark.skipif(not (glob.glob("/usr/lib/*/libespeak-ng.so*")), reason="espeak-ng not installed")
def test_bilabial_phones_and_duration_through_espeak():
    from imitator.corpus.tts import Voice, synthesize

    s = generate_sentences(24, seed=11)
    durs, two = [], []
    for x in s:
        u = synthesize(x, Voice("espeak", "en-us"))
        durs.append(u.duration)
        two.append(sum(p in BILABIALS for p in u.phones) >= 2)
    assert np.mean(two) >= 0.3
    assert 3.0 <= np.mean(durs) <= 5.0, durs
    assert min(durs) > 2.3 and max(durs) < 6.0, durs


@pytest.mark.skipif(shutil.which("flite") is None, reason="flite not installed")
def test_duration_through_flite():
    from imitator.corpus.tts import Voice, synthesize

    durs = [synthesize(x, Voice("flite", "slt")).duration for x in generate_sentences(8, seed=5)]
    assert 3.0 <= np.mean(durs) <= 5.0, durs
