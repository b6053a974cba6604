"""`imitator synth` end to end: real synthesisers, the rig, the on-disk contract."""

import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from imitator.corpus import format as cf
from imitator.corpus.phones import BILABIALS, OPEN_VOWELS
from imitator.corpus.phones import PHONE_SET as PHONES
from imitator.corpus.synth import assign_voices, split_counts
from imitator.corpus.tts.voice import Voice
from imitator.corpus.visemes import CLOSURE_SHARE_STOP

pytestmark = pytest.mark.tts

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def small_corpus(tmp_path_factory):
    out = tmp_path_factory.mktemp("corpus")
    t0 = time.time()
    subprocess.run(
        [
            sys.executable,
            "-m",
            "imitator",
            "synth",
            str(out),
            "--speakers",
            "2",
            "--sequences",
            "3",
            "--seed",
            "1",
            "--kokoro-speakers",
            "1",
            "--kokoro-val-speakers",
            "0",
        ],
        check=True,
        cwd=ROOT,
    )
    return out, time.time() - t0


def test_small_corpus_is_fast_and_in_format(small_corpus):
    root, seconds = small_corpus
    assert seconds < 60
    man = json.loads((root / "manifest.json").read_text())
    assert man["fps"] == 30 and man["topology"] == "mediapipe468" and man["synthetic"] is True
    assert {s["split"] for s in man["speakers"]} == {"train", "test"}
    with np.load(root / "topology.npz") as z:
        V = z["template"].shape[0]
        assert z["faces"].dtype == np.int32 and z["lip_vertices"].dtype == np.int32
        assert list(z["inner_lip_pair"]) == [13, 14]
    for spk in man["speakers"]:
        names = cf.sequence_names(root, spk["id"])
        assert len(names) == 3
        for n in names:
            audio, sr = sf.read(root / spk["id"] / f"{n}.wav")
            assert sr == 16000 and audio.ndim == 1
            with np.load(root / spk["id"] / f"{n}.npz") as z:
                v, pt = z["vertices"], z["phone_times"]
                assert v.dtype == np.float32 and v.shape[1:] == (V, 3)
                assert abs(v.shape[0] - len(audio) / 16000 * 30) <= 1
                assert z["template"].shape == (V, 3)
                assert set(z["phones"]) <= PHONES
                assert pt.shape == (len(z["phones"]), 2) and np.all(np.diff(pt[:, 0]) >= 0)
                assert str(z["text"])
            seq = cf.read_sequence(root, spk["id"], n, load_audio=False)
            family, _, _ = seq.voice.partition(":")
            assert family == spk["voice"].split(":")[0]
            if spk["split"] == "train":  # training rates are drawn from 0.6x-1.5x
                assert 0.6 <= Voice.from_id(seq.voice).rate <= 1.5
            # Kokoro's phone times come from pocketsphinx (its own spans run late), the others' from the synthesiser
            assert seq.timing == ("pocketsphinx" if family == "kokoro" else "synthesiser"), (spk["id"], seq.timing)
    assert any(s["voice"].startswith("kokoro:") for s in man["speakers"])
    base_test = [s for s in man["speakers"] if s["split"] == "test"]
    assert [s["voice"].split(":")[0] for s in base_test] == ["festival"]


def test_ground_truth_bilabials_close_and_open_vowels_open(small_corpus):
    root, _ = small_corpus
    n_bilabial = n_open = 0
    for seq in cf.iter_sequences(root, load_audio=False):
        gap_mm = 1000 * np.linalg.norm(seq.vertices[:, 13] - seq.vertices[:, 14], axis=-1)
        for p, (a, b) in zip(seq.phones, seq.phone_times, strict=True):
            if p in BILABIALS:
                end = b if p == "M" else a + CLOSURE_SHARE_STOP * (b - a)
                fr = np.arange(int(np.ceil(a * 30)), int(np.floor(end * 30)) + 1)
                fr = fr if len(fr) else np.array([int(round(0.5 * (a + end) * 30))])
                fr = fr[fr < len(gap_mm)]
                assert gap_mm[fr].max() <= 1.0, (seq.speaker, seq.name, p, a, gap_mm[fr])
                n_bilabial += 1
            if p in OPEN_VOWELS:
                fr = np.arange(int(np.floor(a * 30)), int(np.ceil(b * 30)) + 1)
                fr = fr[fr < len(gap_mm)]
                assert gap_mm[fr].max() > 5.0, (seq.speaker, seq.name, p, a, gap_mm[fr])
                n_open += 1
    assert n_bilabial >= 3 and n_open >= 3


def test_default_split_holds_out_voices_and_a_family():
    assert split_counts(24) == (16, 4, 4)
    voices = assign_voices(24, np.random.default_rng(0))
    train = {v.family for v, s in voices if s == "train"}
    test = {v.family for v, s in voices if s == "test"}
    assert train.isdisjoint(test)
    train_names = {v.name for v, s in voices if s == "train"}
    assert train_names.isdisjoint({v.name for v, s in voices if s != "train"})
