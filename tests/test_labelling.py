"""Lip-closure labelling: pocketsphinx alignment on flite speech with exact phone timings."""

import json
import shutil
import subprocess

import numpy as np
import pytest
import soundfile as sf

pytest.importorskip("pocketsphinx")
from imitator.corpus import labelling as L  # noqa: E402

pytestmark = pytest.mark.tts

needs_flite = pytest.mark.skipif(shutil.which("flite") is None, reason="flite not installed")
SENTENCE = "My mother bought a big blue map."
FPS = 30


def flite(text, tmp_path, voice="slt"):
    wav = tmp_path / "x.wav"
    out = subprocess.run(
        ["flite", "-voice", voice, "-psdur", "-t", text, "-o", str(wav)], capture_output=True, text=True, check=True
    ).stdout
    audio, sr = sf.read(wav, dtype="float32")
    assert sr == 16000
    phones, ends = [], []
    for tok in out.split():
        p, e = tok.rsplit(":", 1)
        phones.append(L.normalise_phone(p))
        ends.append(float(e))
    times = np.c_[[0.0] + ends[:-1], ends]
    return audio, phones, times


def true_closures(phones, times, t):
    """Ground-truth closure frame per true bilabial: the middle frame of its interval."""
    return [min(t - 1, int(round(times[i].mean() * FPS))) for i, p in enumerate(phones) if p in L.BILABIALS]


def fake_lips(t, closures):
    """2-vertex 'face': lip distance 10 mm, with V-shaped dips to 0.5 mm at the closure frames."""
    frames = np.arange(t)
    dist = np.full(t, 10.0)
    for c in closures:
        dist = np.minimum(dist, 0.5 + 3.0 * np.abs(frames - c))
    v = np.zeros((t, 2, 3), np.float32)
    v[:, 1, 1] = -dist / 1000.0
    return v


def test_gaussian_weights_values():
    w = L.gaussian_weights(10, [2, 9])
    np.testing.assert_allclose(w, [0.1353, 0.6065, 1, 0.6065, 0.1353, 0, 0, 0.1353, 0.6065, 1], atol=1e-4)
    assert w.dtype == np.float32
    # overlapping closures take the max, never the sum
    assert L.gaussian_weights(6, [2, 3]).max() == pytest.approx(1.0)
    assert L.gaussian_weights(6, [2, 3])[2] == pytest.approx(1.0)


def test_closure_window_stops_at_previous_bilabial():
    dist = np.array([5, 0.1, 5, 5, 5, 1.0, 5, 5], float)
    # two bilabials: [1/30, 2/30] and [5/30, 6/30]; the second window would reach frame 2 only
    phones = ["sil", "M", "AH", "M", "sil"]
    times = np.array([[0, 1], [1, 2], [2, 5], [5, 6], [6, 8]], float) / FPS
    frames, which = L.closure_frames_from_phones(dist, phones, times, FPS)
    assert frames.tolist() == [1, 5] and which.tolist() == [1, 3]


def test_normalise_phone():
    assert [L.normalise_phone(p) for p in ["pau", "ax", "M", "AH1", "SIL", "+NSN+"]] == [
        "sil",
        "AH",
        "M",
        "AH",
        "sil",
        "sil",
    ]


@needs_flite
def test_label_sequence_finds_flite_closures(tmp_path):
    audio, phones, times = flite(SENTENCE, tmp_path)
    t = int(round(len(audio) / 16000 * FPS))
    gt = true_closures(phones, times, t)
    assert len(gt) == 7  # m, m, b, b, b, m, p
    res = L.label_sequence(fake_lips(t, gt), audio, SENTENCE, [0, 1], fps=FPS)
    assert res.source == "transcript"
    assert res.bilabial_frames.size == len(gt)
    assert np.abs(np.sort(res.bilabial_frames) - np.asarray(gt)).max() <= 1
    assert res.weights.shape == (t,)
    for c in res.closure_frames:
        assert res.weights[c] == pytest.approx(1.0)
        for d, val in ((1, 0.6065), (2, 0.1353)):
            for k in (c - d, c + d):
                if 0 <= k < t and min(abs(k - o) for o in res.closure_frames) == d:
                    assert res.weights[k] == pytest.approx(val, abs=1e-4)
    # aligner accuracy against flite's own timings
    st = L.compare_to_truth(res, phones, times, L.lip_distance(fake_lips(t, gt), [0, 1]), FPS)
    s = L.summarise([st])
    assert s["median_onset_err_ms"] < 25
    assert s["bilabials_found_share"] == 1.0
    assert s["closure_frame_match_share"] >= 6 / 7


@needs_flite
def test_label_sequence_without_transcript(tmp_path):
    audio, phones, times = flite(SENTENCE, tmp_path)
    t = int(round(len(audio) / 16000 * FPS))
    gt = true_closures(phones, times, t)
    res = L.label_sequence(fake_lips(t, gt), audio, None, [0, 1], fps=FPS)
    assert res.source == "recognised" and res.text
    hits = sum(min(abs(c - g) for c in res.closure_frames) <= 1 for g in gt)
    assert hits >= 4


@needs_flite
def test_label_corpus_writes_labels_and_report(tmp_path):
    from imitator.corpus.format import (
        Manifest,
        Sequence,
        SpeakerInfo,
        read_sequence,
        write_manifest,
        write_sequence,
        write_topology,
    )
    from imitator.face.topology import Topology

    root = tmp_path / "corpus"
    tpl = np.array([[0, 0, 0], [0, -0.01, 0]], np.float32)
    write_topology(
        root,
        Topology(
            "two",
            tpl,
            np.zeros((0, 3), np.int32),
            np.array([0, 1], np.int32),
            np.array([0, 1], np.int32),
            np.zeros(2, np.int32),
            np.zeros(0, np.int32),
        ),
    )
    write_manifest(
        root,
        Manifest(
            fps=FPS, topology="two", synthetic=True, speakers=[SpeakerInfo("s0", "flite:slt:r1.00:p+0.0", "train")]
        ),
    )
    audio, phones, times = flite(SENTENCE, tmp_path)
    t = int(round(len(audio) / 16000 * FPS))
    verts = fake_lips(t, true_closures(phones, times, t))
    write_sequence(root, Sequence("s0", "seq000", verts, tpl, audio, np.array(phones), times, SENTENCE))
    write_sequence(root, Sequence("s0", "seq001", verts, tpl, audio, np.array(phones), times, ""))  # no transcript
    report = L.label_corpus(root, workers=2, report_path=tmp_path / "report.json")
    seq = read_sequence(root, "s0", "seq000")
    assert seq.lip_weights.shape == (t,) and seq.closure_frames.size >= 6
    with np.load(root / "s0" / "seq000.labels.npz") as z:
        assert "phones" in z and "phone_times" in z and str(z["align_source"]) == "transcript"
    saved = json.loads((tmp_path / "report.json").read_text())
    assert saved["overall"]["bilabials_found_share"] >= 0.8  # one sequence aligned from recognition
    assert set(saved["by_family"]) == {"flite"}
    assert report["overall"]["median_onset_err_ms"] < 25
    assert report["align_source"] == {"transcript": 1, "recognised": 1, "none": 0}


def test_label_sequence_degenerate_audio():
    v = np.zeros((15, 2, 3), np.float32)
    res = L.label_sequence(v, np.zeros(0, np.float32), "hello world", [0, 1])
    assert res.source == "none" and res.closure_frames.size == 0 and res.weights.shape == (15,)
    res = L.label_sequence(v, np.zeros(8000, np.float32), None, [0, 1])  # silence, no transcript
    assert res.weights.shape == (15,) and np.all((res.weights >= 0) & (res.weights <= 1))
