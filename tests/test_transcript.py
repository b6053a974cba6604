"""Transcript-assisted animation: the text is force-aligned to the audio (pocketsphinx, letter to sound for
unknown words), a transcript that does not fit is refused, and a fitting one closes every m/b/p on time,
in the profile's own basis. Real speech from the dev set, the shipped model, a real HTTP server."""

from __future__ import annotations

import io
import json
import sqlite3
from pathlib import Path

import httpx
import numpy as np
import pytest

from imitator.assets import default_model_dir
from imitator.face.topology import lip_distance
from imitator.runtime.animator import Animator
from imitator.runtime.audio import decode_audio
from imitator.runtime.guide import bilabial_weights, close_bilabials, close_heard_bilabials, heard_bilabials
from imitator.runtime.text_alignment import (
    MAX_MISMATCH,
    MIN_FIT,
    MIN_SPEECH_FIT,
    TranscriptAligner,
    TranscriptError,
    animate_with_text,
    edit_distance,
    letter_to_sound,
    phones_document,
    transcript_words,
    viseme_mismatch,
)
from support.service import KEY_A, auth, running_server, settings_for

DEV = Path(__file__).resolve().parent / "data" / "real_speech_dev"
CLIP = "common_voice_en_17770420"  # "We usually parked our motorcycles near to this building."
OTHER = "common_voice_en_20227393"


def clip(name: str):
    return decode_audio(DEV / f"{name}.wav", max_seconds=None), json.loads((DEV / f"{name}.json").read_text())["text"]


@pytest.fixture(scope="module")
def animator():
    return Animator(default_model_dir(), threads=1)


@pytest.fixture(scope="module")
def aligner():
    return TranscriptAligner()


@pytest.mark.parametrize(
    "text, msg",
    [
        ("", "no words"),
        ("  ?!… -- ", "no words"),
        ("你好世界", "only English"),
        ("Привет", "only English"),
        ("bad\x00byte", "control characters"),
        ("x" * 5001, "at most 5000"),
        (42, "must be text"),
    ],
)
def test_unusable_text_is_refused_with_a_reason(text, msg):
    with pytest.raises(TranscriptError, match=msg):
        transcript_words(text)


def test_words_are_normalised():
    assert transcript_words("It’s 23 o'clock, Bob!") == ["it's", "twenty", "three", "o'clock", "bob"]
    # numbers as people write them in scripts: ordinals, years, decades (a near miss must still align)
    assert transcript_words("the 1st, 2nd, 3rd and 21st") == "the first second third and twenty first".split()
    assert transcript_words("the 12th and 40th") == ["the", "twelfth", "and", "fortieth"]
    assert transcript_words("in 1990, 1905, 1900 and 2021") == (
        "in nineteen ninety nineteen oh five nineteen hundred and twenty twenty one".split()
    )
    assert transcript_words("the 1980s and 2000 cats") == "the nineteen eighties and two thousand cats".split()
    assert transcript_words("abc123def") == ["abc", "one", "hundred", "twenty", "three", "def"]
    assert letter_to_sound("zorblax")[:2] == ["Z", "AO"] and "B" in letter_to_sound("zorblax")


def test_correct_transcript_aligns_and_closes_every_bilabial(animator, aligner):
    audio, text = clip(CLIP)
    plain = animator.animate(audio)
    guided, al = animate_with_text(animator, aligner, audio, text)
    assert al.used and al.fit is not None and al.fit >= MIN_FIT and al.speech_fit >= MIN_SPEECH_FIT
    assert al.mismatch is not None and al.mismatch <= MAX_MISMATCH and al.summary()["mismatch"] is not None
    assert [w for w, _, _ in al.words] == transcript_words(text)
    assert al.phones.count("M") + al.phones.count("B") + al.phones.count("P") >= 3
    rest = float(lip_distance(plain.template[None], plain.inner_lip_pair)[0]) * 1000
    gap = lip_distance(guided.vertices, guided.inner_lip_pair) * 1000
    w = bilabial_weights(al.phones, al.phone_times, guided.num_frames, guided.fps)
    assert (gap[w >= 1.0] <= rest + 0.61).all(), gap[w >= 1.0]  # closed at every bilabial frame
    assert np.array_equal(guided.weights[w == 0], plain.weights[w == 0])  # untouched elsewhere
    assert np.allclose(guided.vertices[w == 0], plain.vertices[w == 0], atol=1e-6)
    assert np.allclose(guided.vertices, guided.reconstruct(), atol=1e-6)  # still base + weights @ basis
    doc = phones_document(guided, al)
    assert doc["source"] == "transcript" and [x["word"] for x in doc["words"]] == transcript_words(text)


def test_wrong_transcript_is_refused_and_the_animation_is_audio_only(animator, aligner):
    audio, _ = clip(CLIP)
    _, wrong = clip(OTHER)
    plain = animator.animate(audio)
    got, al = animate_with_text(animator, aligner, audio, wrong)
    assert not al.used and "does not match" in al.reason
    assert np.array_equal(got.vertices, plain.vertices)
    assert al.summary()["used"] is False


def test_unknown_words_get_a_pronunciation(animator, aligner):
    audio, text = clip(CLIP)
    got, al = animate_with_text(animator, aligner, audio, text.replace("motorcycles", "motorcyclez"))
    assert "motorcyclez" in al.letter_to_sound


def test_closure_constraint_uses_the_profiles_own_basis():
    """Any basis: the inner lips end where the template has them, with the smallest lip-region change."""
    rng = np.random.default_rng(0)
    from imitator.runtime.animation import Animation

    V, K, T = 12, 6, 10
    template = rng.normal(0, 0.01, (V, 3)).astype(np.float32)
    template[1] = template[0] + [0, -0.0002, 0]
    basis = rng.normal(0, 0.002, (K, V, 3)).astype(np.float32)
    weights = rng.normal(0, 1, (T, K)).astype(np.float32)
    base = template.copy()
    a = Animation(
        vertices=(base + np.einsum("tk,kvc->tvc", weights, basis)).astype(np.float32),
        weights=weights,
        basis=basis,
        base=base,
        template=template,
        faces=np.zeros((0, 3), np.int32),
        inner_lip_pair=np.array([0, 1], np.int32),
    )
    g = close_bilabials(a, ["sil", "M", "sil"], np.array([[0, 0.1], [0.1, 0.2], [0.2, 0.34]]), np.arange(4))
    closed = bilabial_weights(["M"], np.array([[0.1, 0.2]]), T, 30) >= 1.0
    assert closed.sum() >= 1
    d = g.vertices[:, 0] - g.vertices[:, 1]
    assert np.allclose(d[closed], template[0] - template[1], atol=1e-6)
    assert np.array_equal(
        g.weights[~closed & (bilabial_weights(["M"], np.array([[0.1, 0.2]]), T, 30) == 0)],
        weights[~closed & (bilabial_weights(["M"], np.array([[0.1, 0.2]]), T, 30) == 0)],
    )


def _random_animation(T=12, V=12, K=6, seed=0, phone_probs=None, phone_names=()):
    from imitator.runtime.animation import Animation

    rng = np.random.default_rng(seed)
    template = rng.normal(0, 0.01, (V, 3)).astype(np.float32)
    template[1] = template[0] + [0, -0.0002, 0]
    basis = rng.normal(0, 0.002, (K, V, 3)).astype(np.float32)
    weights = rng.normal(0, 1, (T, K)).astype(np.float32)
    return Animation(
        vertices=(template + np.einsum("tk,kvc->tvc", weights, basis)).astype(np.float32),
        weights=weights,
        basis=basis,
        base=template.copy(),
        template=template,
        faces=np.zeros((0, 3), np.int32),
        inner_lip_pair=np.array([0, 1], np.int32),
        phone_probs=phone_probs,
        phone_names=phone_names,
    )


def test_heard_bilabials_are_runs_of_confident_frames():
    names = ("sil", "AA", "B", "M", "P")
    probs = np.zeros((10, 5), np.float32)
    probs[:, 1] = 1.0
    probs[3:6] = [0, 0.2, 0.3, 0.3, 0.2]  # M+B+P = 0.8: heard
    probs[8] = [0, 0.4, 0.2, 0.2, 0.2]  # 0.6: below HEARD_BILABIAL_P
    phones, times = heard_bilabials(probs, names, 30)
    assert phones == ["M"] and np.allclose(times, [[3 / 30, 6 / 30]])
    assert heard_bilabials(probs, ("sil", "AA", "X", "Y", "Z"), 30)[0] == []  # a head without bilabials


def test_short_bilabial_peaks_are_local_maxima_of_the_windowed_mass():
    from imitator.runtime.guide import SHORT_MASS, short_bilabial_peaks

    names = ("sil", "AA", "M")
    probs = np.zeros((20, 3), np.float32)
    probs[:, 1] = 1.0
    probs[5] = [0, 0.4, 0.6]  # a short bilabial: under 0.7 in every frame, 0.6 + 0.25 + 0.25 over three frames
    probs[4] = probs[6] = [0, 0.75, 0.25]
    probs[14] = [0, 0.5, 0.5]  # alone: 0.5 over the window, under SHORT_MASS
    peaks = short_bilabial_peaks(probs, names)
    assert np.flatnonzero(peaks).tolist() == [5] and 1.1 >= SHORT_MASS
    a = _random_animation(T=20, phone_probs=probs, phone_names=names)
    assert close_heard_bilabials(a, np.arange(4)) is a  # off by default: nothing reaches 0.7
    g = close_heard_bilabials(a, np.arange(4), short=True)
    d = g.vertices[:, 0] - g.vertices[:, 1]
    assert np.allclose(d[5], a.template[0] - a.template[1], atol=1e-6)  # one frame closed, at the peak
    others = np.arange(20) != 5
    assert np.array_equal(g.vertices[others], a.vertices[others]) and g.info["closed_bilabial_frames"] == 1


def test_close_heard_bilabials_closes_only_what_the_phone_head_hears():
    names = ("sil", "AA", "M")
    probs = np.zeros((12, 3), np.float32)
    probs[:, 1] = 1.0
    probs[4:8] = [0, 0, 1]
    a = _random_animation(phone_probs=probs, phone_names=names)
    g = close_heard_bilabials(a, np.arange(4))
    core = bilabial_weights(["M"], np.array([[4 / 30, 8 / 30]]), 12, 30) >= 1.0
    d = g.vertices[:, 0] - g.vertices[:, 1]
    assert core.any() and np.allclose(d[core], a.template[0] - a.template[1], atol=1e-6)
    assert np.array_equal(g.weights[~core], a.weights[~core]) and np.array_equal(g.vertices[~core], a.vertices[~core])
    assert np.allclose(g.vertices, g.reconstruct(), atol=1e-6)
    assert g.info["closed_bilabial_frames"] == int(core.sum())
    plain = _random_animation()  # no phone head: untouched
    assert close_heard_bilabials(plain, np.arange(4)) is plain


def test_a_profile_also_closes_where_the_generic_style_closes():
    from imitator.runtime.guide import CLOSED_MM, GENERIC_CLOSED_MM, generic_closed_frames

    a = _random_animation(T=20)
    gen_template = a.template.copy()
    gen = np.repeat(gen_template[None], 20, axis=0)
    gen[:, 1, 1] -= 0.005  # the generic style's lips 5 mm apart ...
    gen[8:13, 1, 1] = gen_template[1, 1] - GENERIC_CLOSED_MM * 0.5e-3  # ... except frames 8-12: closed
    frames = generic_closed_frames(gen, gen_template, a.inner_lip_pair)
    assert np.array_equal(np.flatnonzero(frames), np.arange(8, 13))
    g = close_heard_bilabials(a, np.arange(4), generic=(gen, gen_template))
    rest = a.template[0] - a.template[1]
    before = (np.linalg.norm(a.vertices[:, 0] - a.vertices[:, 1], axis=1) - np.linalg.norm(rest)) * 1000
    moved = frames & (before > CLOSED_MM)  # closed frames of the profile are left alone
    assert moved.sum() >= 3
    assert np.allclose(g.vertices[moved, 0] - g.vertices[moved, 1], rest, atol=1e-6)
    assert np.array_equal(g.vertices[~moved], a.vertices[~moved]) and np.array_equal(
        g.weights[~moved], a.weights[~moved]
    )
    assert np.allclose(g.vertices, g.reconstruct(), atol=1e-6)
    assert (
        g.info["closed_frames"] == {"generic_style": int(moved.sum())}
        and g.info["closed_bilabial_frames"] == moved.sum()
    )
    open_generic = gen.copy()
    open_generic[8:13, 1, 1] = gen_template[1, 1] - 2 * GENERIC_CLOSED_MM * 1e-3  # 2 mm: not a closure
    assert close_heard_bilabials(a, np.arange(4), generic=(open_generic, gen_template)) is a


def test_the_runtime_closes_heard_bilabials_unless_asked_for_the_raw_output(animator):
    from imitator.runtime.animator import Animator

    audio, _ = clip("common_voice_en_19691296")  # its raw motion leaves 2 heard-bilabial frames open
    raw = Animator(animator.model_dir, close_heard_bilabials=False).animate(audio)
    got = animator.animate(audio)
    assert animator.close_heard_bilabials
    want = close_heard_bilabials(raw, animator.topology.lip_vertices)
    assert want.info["closed_bilabial_frames"] >= 1 and not np.array_equal(want.weights, raw.weights)
    assert np.array_equal(got.weights, want.weights) and np.allclose(got.vertices, want.vertices, atol=1e-6)


# ---------------------------------------------------------------- through the service


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = settings_for(tmp_path_factory.mktemp("text"), default_model_dir(), workers=0)
    with running_server(s) as url, httpx.Client(base_url=url, timeout=120) as c:
        yield c, s


def post(c, name, **data):
    wav = (DEV / f"{name}.wav").read_bytes()
    return c.post("/v1/animations", headers=auth(KEY_A), files={"audio": ("a.wav", wav)}, data=data)


def test_api_text_used_reported_persisted_and_in_the_npz(server):
    c, _ = server
    _, text = clip(CLIP)
    r = post(c, CLIP, text=text, format="npz")
    assert r.status_code == 201, r.text
    ta = r.json()["text_alignment"]
    assert ta["used"] is True and ta["phones"] > 20 and ta["score"] > -1.7
    assert c.get(f"/v1/animations/{r.json()['id']}", headers=auth(KEY_A)).json()["text_alignment"] == ta
    z = np.load(io.BytesIO(c.get(r.json()["urls"]["npz"], headers=auth(KEY_A)).content))
    assert "phones" in z and z["phone_times"].shape == (len(z["phones"]), 2) and "M" in list(z["phones"])
    r = post(c, CLIP, format="npz")  # no text: no phones, no text_alignment
    assert r.json()["text_alignment"] is None
    assert "phones" not in np.load(io.BytesIO(c.get(r.json()["urls"]["npz"], headers=auth(KEY_A)).content))


def test_api_wrong_text_falls_back_cleanly(server):
    c, _ = server
    _, wrong = clip(OTHER)
    r = post(c, CLIP, text=wrong)
    assert r.status_code == 201 and r.json()["text_alignment"]["used"] is False
    assert "does not match" in r.json()["text_alignment"]["reason"]


def test_api_phones_format(server):
    c, _ = server
    _, text = clip(CLIP)
    r = post(c, CLIP, text=text, format="phones")
    assert r.status_code == 201 and r.json()["urls"]["phones"].endswith(".json")
    doc = c.get(r.json()["urls"]["phones"], headers=auth(KEY_A)).json()
    assert doc["source"] == "transcript" and doc["words"][0]["word"] == "we" and doc["phones"]
    doc = c.get(post(c, CLIP, format="phones").json()["urls"]["phones"], headers=auth(KEY_A)).json()
    assert doc["source"] == "audio model" and doc["words"] == [] and len(doc["phones"]) > 5
    assert all(p["start"] < p["end"] for p in doc["phones"])


def test_api_empty_text_field_is_no_transcript(server):
    c, _ = server
    r = post(c, CLIP, text="")  # an empty form field is an absent one: the audio-only animation
    assert r.status_code == 201 and r.json()["text_alignment"] is None


@pytest.mark.parametrize(
    "text, msg",
    [
        ("   ", "no words"),
        ("!!!", "no words"),
        ("日本語です", "only English"),
        ("a\x07b", "control"),
        ("word " * 20000, "at most 5000"),
    ],
)
def test_api_bad_text_is_a_422(server, text, msg):
    c, s = server
    r = post(c, CLIP, text=text)
    assert r.status_code == 422, r.text
    assert r.headers["content-type"].startswith("application/problem+json") and msg in r.json()["detail"]


def test_an_old_database_gains_the_info_column(tmp_path):
    from imitator.service.storage import AnimationRecord, SQLiteStore

    db = tmp_path / "old.sqlite3"
    with sqlite3.connect(db) as c:  # the animations table as the previous release made it
        c.execute(
            "CREATE TABLE animations (id TEXT PRIMARY KEY, owner TEXT NOT NULL, profile_id TEXT, "
            "profile_version INTEGER NOT NULL, format TEXT NOT NULL, frames INTEGER NOT NULL, fps INTEGER NOT "
            "NULL, duration_s REAL NOT NULL, blob_key TEXT NOT NULL, created_at TEXT NOT NULL)"
        )
        c.execute("INSERT INTO animations VALUES ('a1','o',NULL,0,'glb',30,30,1.0,'k','t')")
    store = SQLiteStore(db)
    assert store.get_animation("o", "a1").info is None
    store.create_animation(AnimationRecord("a2", "o", None, 0, "npz", 3, 30, 0.1, "k2", "t", info='{"x": 1}'))
    assert json.loads(store.get_animation("o", "a2").info) == {"x": 1}


def _levenshtein_by_definition(a, b):
    if not a or not b:
        return max(len(a), len(b))
    return min(
        _levenshtein_by_definition(a[1:], b) + 1,
        _levenshtein_by_definition(a, b[1:]) + 1,
        _levenshtein_by_definition(a[1:], b[1:]) + (a[0] != b[0]),
    )


def test_edit_distance_is_levenshtein():
    rng = np.random.default_rng(3)
    for _ in range(200):
        a = list(rng.choice(list("abc"), rng.integers(0, 6)))
        b = list(rng.choice(list("abc"), rng.integers(0, 6)))
        assert edit_distance(a, b) == _levenshtein_by_definition(a, b), (a, b)
    assert edit_distance(list("kitten"), list("sitting")) == 3


def _weighted_by_definition(a, b, ins):
    if not a or not b:
        return len(a) + ins * len(b)
    return min(
        _weighted_by_definition(a[1:], b, ins) + 1,
        _weighted_by_definition(a, b[1:], ins) + ins,
        _weighted_by_definition(a[1:], b[1:], ins) + (a[0] != b[0]),
    )


def test_edit_distance_with_a_cheaper_insertion():
    rng = np.random.default_rng(4)
    for _ in range(200):
        a = list(rng.choice(list("abc"), rng.integers(0, 6)))
        b = list(rng.choice(list("abc"), rng.integers(0, 6)))
        assert abs(edit_distance(a, b, 0.5) - _weighted_by_definition(a, b, 0.5)) < 1e-9, (a, b)
    assert edit_distance(list("ac"), list("abc"), 0.5) == 0.5  # one element of b missing from a
    assert edit_distance(list("abc"), list("ac"), 0.5) == 1.0  # one element of a missing from b


def test_viseme_mismatch_compares_mouth_shapes_not_phones():
    # B and M look alike (one class), silence and repeats are ignored: the same mouth-shape sequence
    assert viseme_mismatch(["sil", "M", "AA", "AA", "P", "sil"], ["B", "sil", "AA", "M"]) == 0.0
    assert viseme_mismatch(["M", "AA", "P"], ["F", "IY", "S"]) == 1.0
    # a mouth shape heard but missing from the transcript (a word left out) costs half a substituted one
    assert viseme_mismatch(["M", "AA"], ["M", "F", "AA"]) == 0.25
    assert viseme_mismatch(["M", "IY"], ["M", "AA"]) == 0.5
