"""Real synthesisers (espeak-ng, festival, flite): audio format, ARPAbet phones, exact contiguous timings."""

import glob
import itertools
import shutil
import subprocess
import tempfile

import numpy as np
import pytest

from imitator.corpus import phones as P
from imitator.corpus.tts import TTSError, Utterance, Voice, base_voices, synthesize
from imitator.corpus.tts.synthesize import pitch_shift

pytestmark = pytest.mark.tts

HAVE = {
    "espeak": bool(glob.glob("/usr/lib/*/libespeak-ng.so*") or glob.glob("/usr/lib/libespeak-ng.so*")),
    "festival": shutil.which("festival") is not None,
    "flite": shutil.which("flite") is not None,
}


def need(family):
    return pytest.mark.skipif(not HAVE[family], reason=f"{family} not installed")


MBP = "Maybe Bob kept the big map of the empire in a paper box."
SAMPLES = [
    MBP,
    "Judge Thompson measured the pleasure of the vision, though she hung back.",
    "Why would you choose the yellow azure treasure near the huge zoo?",
    "The awkward thief hid ninety oily coins; the church bell rang at noon.",
]

VOICES = (
    [Voice("espeak", n) for n in ("en-us", "en+f2", "en-gb-scotland+m3")]
    + [Voice("festival", n) for n in ("kal_diphone", "cmu_us_slt_arctic_hts")]
    + [Voice("flite", n) for n in ("kal", "kal16", "awb", "rms", "slt")]
)


def f0_median(a, sr=16000):
    f0 = []
    for i in range(0, len(a) - 1024, 256):
        x = a[i : i + 1024]
        if np.sqrt((x**2).mean()) < 0.08 * np.abs(a).max():
            continue
        x = x - x.mean()
        c = np.correlate(x, x, "full")[1023:]
        lo, hi = sr // 450, sr // 60
        k = lo + int(np.argmax(c[lo:hi]))
        if c[k] > 0.5 * c[0]:
            f0.append(sr / k)
    return float(np.median(f0))


def check_utterance(u: Utterance):
    assert u.audio.dtype == np.float32 and u.audio.ndim == 1
    assert 0.85 <= np.abs(u.audio).max() <= 0.95
    assert np.isfinite(u.audio).all()
    t = u.phone_times
    assert t.shape == (len(u.phones), 2)
    assert t[0, 0] == 0.0 and abs(t[-1, 1] - len(u.audio) / 16000) < 1e-9
    assert np.allclose(t[1:, 0], t[:-1, 1])
    assert (t[:, 1] > t[:, 0]).all()
    assert set(u.phones) <= P.PHONE_SET
    assert not any(a == b == "sil" for a, b in itertools.pairwise(u.phones))


# -- phones ------------------------------------------------------------------------------------------


def test_phone_order_is_pinned():
    """The phone head's class order lives in every trained checkpoint: it must never change silently."""
    assert P.PHONES == (
        "sil",
        "AA",
        "AE",
        "AH",
        "AO",
        "AW",
        "AY",
        "B",
        "CH",
        "D",
        "DH",
        "EH",
        "ER",
        "EY",
        "F",
        "G",
        "HH",
        "IH",
        "IY",
        "JH",
        "K",
        "L",
        "M",
        "N",
        "NG",
        "OW",
        "OY",
        "P",
        "R",
        "S",
        "SH",
        "T",
        "TH",
        "UH",
        "UW",
        "V",
        "W",
        "Y",
        "Z",
        "ZH",
    )
    assert [P.phone_id(p) for p in P.PHONES[1:]] == list(range(1, 40))
    assert P.phone_id("AH0") == P.PHONE_INDEX["AH"] and P.phone_id("XX") == P.IGNORE
    assert P.phone_id("SIL") == P.phone_id("sil") == P.phone_id("pau") == 0  # the corpus's own silence too


def test_canonical_set():
    assert len(P.PHONE_SET) == 40 and "sil" in P.PHONE_SET
    assert P.BILABIALS == {"M", "B", "P"} and P.LABIODENTALS == {"F", "V"} and P.STOPS == {"P", "B", "T", "D", "K", "G"}
    for s in (P.BILABIALS, P.LABIODENTALS, P.OPEN_VOWELS, P.ROUNDED, P.STOPS, P.VOWELS):
        assert s <= P.PHONE_SET
    for table in P.PHONE_SETS.values():
        assert set(table.values()) <= P.PHONE_SET


def test_mapping_rules():
    assert P.to_arpabet("ah0", "radio") == "AH" and P.to_arpabet("EY1", "arpabet") == "EY"
    assert P.to_arpabet("pau", "cmu") == "sil" and P.to_arpabet("_:", "espeak") == "sil"
    assert P.to_arpabet("em", "radio") == "M" and P.to_arpabet("ax", "radio") == "AH"
    assert P.to_arpabet("uh", "mrpa") == "AH" and P.to_arpabet("uh", "radio") == "UH"  # per phone set
    assert P.to_arpabet("T", "espeak") == "TH" and P.to_arpabet("aI3", "espeak") == "AY"
    with pytest.raises(P.UnknownPhoneError):
        P.to_arpabet("qq", "radio")
    with pytest.raises(P.UnknownPhoneError):
        P.to_arpabet("@@@", "espeak")
    with pytest.raises(ValueError):
        P.to_arpabet("a", "klingon")


@need("espeak")
def test_every_espeak_symbol_maps():
    from imitator.corpus.tts import espeak

    text = " ".join(SAMPLES)
    for acc in espeak.ACCENTS:
        _, _, events = espeak._raw(text, Voice("espeak", acc))
        assert events
        for _, sym in events:
            assert P.to_arpabet(sym, "espeak") in P.PHONE_SET, (acc, sym)


@need("flite")
@pytest.mark.parametrize("name", ["kal", "awb", "rms", "slt"])
def test_every_flite_symbol_maps(name):
    out = subprocess.run(
        ["flite", "-voice", name, "-psdur", "-t", " ".join(SAMPLES), "-o", "none"],  # "none": no audio file
        capture_output=True,
        timeout=30,
    ).stdout.decode()
    syms = [tok.rpartition(":")[0] for tok in out.split() if ":" in tok]
    assert len(syms) > 100
    for s in syms:
        assert P.to_arpabet(s, "cmu") in P.PHONE_SET, s


# -- synthesis per family ------------------------------------------------------------------------------


@pytest.mark.parametrize("voice", VOICES, ids=lambda v: v.id)
def test_synthesize_mbp(voice):
    if not HAVE[voice.family]:
        pytest.skip(f"{voice.family} not installed")
    u = synthesize(MBP, voice)
    check_utterance(u)
    assert 2.5 < u.duration < 6.0
    bil = [p for p in u.phones if p in P.BILABIALS]
    assert bil.count("M") >= 3 and bil.count("B") >= 3 and bil.count("P") >= 2, u.phones
    assert len(u.phones) > 30
    # phone durations plausible: no phone (other than pauses) longer than 0.5 s
    d = u.phone_times[:, 1] - u.phone_times[:, 0]
    assert d[[p != "sil" for p in u.phones]].max() < 0.5

    # timings line up with the audio: pauses are quieter than vowels
    def rms(a, b):
        return float(np.sqrt(np.mean(u.audio[int(a * 16000) : int(b * 16000)] ** 2) + 1e-12))

    vow = np.median([rms(a, b) for p, (a, b) in zip(u.phones, u.phone_times, strict=True) if p in P.VOWELS])
    sil = [rms(a, b) for p, (a, b) in zip(u.phones, u.phone_times, strict=True) if p == "sil" and b - a > 0.05]
    assert all(s < 0.3 * vow for s in sil)


@pytest.mark.parametrize(
    "voice", [Voice("espeak", "en-us+m3"), Voice("festival", "kal_diphone"), Voice("flite", "slt")], ids=lambda v: v.id
)
def test_deterministic_and_clean(voice, tmp_path, monkeypatch):
    if not HAVE[voice.family]:
        pytest.skip(f"{voice.family} not installed")
    private = tmp_path / "tmp"
    private.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(private))
    a, b = synthesize(MBP, voice), synthesize(MBP, voice)
    assert np.array_equal(a.audio, b.audio) and a.phones == b.phones
    assert np.array_equal(a.phone_times, b.phone_times)
    assert list(private.iterdir()) == []  # temp dirs cleaned up


@pytest.mark.parametrize(
    "family,name",
    [
        ("espeak", "en-us"),
        ("festival", "kal_diphone"),
        ("festival", "cmu_us_slt_arctic_hts"),
        ("flite", "slt"),
        ("flite", "rms"),
    ],
)
def test_rate_and_pitch(family, name):
    if not HAVE[family]:
        pytest.skip(f"{family} not installed")
    base = synthesize(MBP, Voice(family, name))
    fast = synthesize(MBP, Voice(family, name, rate=1.3))
    high = synthesize(MBP, Voice(family, name, pitch=3.0))
    check_utterance(fast)
    check_utterance(high)
    assert fast.duration < 0.88 * base.duration
    assert abs(high.duration - base.duration) < 0.05
    ratio = f0_median(high.audio) / f0_median(base.audio)
    assert 1.10 < ratio < 1.28, ratio  # +3 st = x1.189
    assert high.phones == base.phones


@need("espeak")
def test_espeak_stop_onsets_cover_closure():
    u = synthesize("Pam kept a tip; a cap, a pipe, a top and a kite pack.", Voice("espeak", "en-us"))
    a = u.audio
    peak = np.sqrt(np.convolve(a**2, np.ones(160) / 160, "same")).max()
    n_checked = 0
    for i, (p, (s, e)) in enumerate(zip(u.phones, u.phone_times, strict=True)):
        if p in ("P", "T", "K") and i > 0 and u.phones[i - 1] != "sil":
            seg = a[int(s * 16000) : int(e * 16000)]
            head = seg[: int(0.015 * 16000)]
            # the interval starts with the closure (near-silence), and the burst comes later inside it
            assert np.sqrt(np.mean(head**2)) < 0.02 * peak, (i, p, s)
            assert np.abs(seg).max() > max(0.02, 10 * np.sqrt(np.mean(head**2)))
            assert e - s > 0.03
            n_checked += 1
    assert n_checked >= 8


def test_pitch_shift_keeps_length_and_time():
    sr = 16000
    t = np.arange(sr) / sr
    x = (np.sin(2 * np.pi * 150 * t) * (t > 0.5)).astype(np.float32)  # tone starts at 0.5 s
    y = pitch_shift(x, sr, 4.0)
    assert len(y) == len(x)
    spec = np.abs(np.fft.rfft(y[int(0.6 * sr) : int(0.95 * sr)] * np.hanning(int(0.35 * sr))))
    f = np.fft.rfftfreq(int(0.35 * sr), 1 / sr)[np.argmax(spec)]
    assert abs(f - 150 * 2 ** (4 / 12)) < 6
    onset = np.argmax(np.abs(y) > 0.3) / sr
    assert abs(onset - 0.5) < 0.012


def test_voice_id_and_base_voices():
    v = Voice("flite", "slt", 1.1, 2.0)
    assert v.id == "flite:slt:r1.10:p+2.0" and Voice.from_id(v.id) == v
    assert Voice.from_id("espeak:en-us+m3:r0.90:p-1.5") == Voice("espeak", "en-us+m3", 0.9, -1.5)
    with pytest.raises(ValueError):
        Voice("sapi", "x")
    vs = base_voices()
    fams = {v.family for v in vs}
    assert {f for f, ok in HAVE.items() if ok} <= fams
    assert all(v.rate == 1.0 and v.pitch == 0.0 for v in vs)
    assert len({v.id for v in vs}) == len(vs)


@pytest.mark.parametrize("family", ["espeak", "festival", "flite"])
def test_unknown_voice_names_synthesiser(family):
    if not HAVE[family]:
        pytest.skip(f"{family} not installed")
    with pytest.raises(TTSError, match={"espeak": "espeak-ng", "festival": "festival", "flite": "flite"}[family]):
        synthesize("Hello there.", Voice(family, "no-such-voice"))
