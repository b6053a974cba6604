"""The transcript in a stream (runtime/stream_text.py): a streamed clip with its text closes the m/b/p the offline
text path closes, once the text's checks have let it (docs/streaming.md, "The transcript"); a wrong text changes
no frame; text sent mid-stream in {"type": "text"} messages works; a bad text field is a 1008 naming the field."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import numpy as np
import pytest

from benchmarks.real_speech import Clip, load_speech_dir, score
from imitator.assets import default_model_dir
from imitator.face.topology import lip_distance
from imitator.runtime.blendshapes import ArkitSolver
from imitator.runtime.inference import Runtime
from imitator.runtime.stream_text import Lexicon
from imitator.runtime.streaming import AnimationStream, StreamOptions
from imitator.service.streams import LiveStream, StartMessage, StreamError, parse_start
from support.service import running_server, settings_for

ROOT = Path(__file__).resolve().parent.parent
EXPORT = ROOT / "assets" / "default_model" / "export"
MATCH = StreamOptions(lookahead_ms=700, block_frames=15)  # 700/500, the offline-match setting
FPS = 30
RICH = "common_voice_en_19960287"  # 7.5 s; with its text the stream closes 2 m/b/p the audio alone leaves open


@pytest.fixture(scope="module")
def runtime():
    return Runtime.load(default_model_dir(), threads=1)


@pytest.fixture(scope="module")
def clips():
    return load_speech_dir(ROOT / "tests" / "data" / "real_speech_dev")


@pytest.fixture(scope="module")
def lexicon():
    return Lexicon()


def streamed(runtime, audio, texts=(), lexicon=None, chunk=1600):
    """The stream's vertices; `texts`: (sample index at which to send, text) pieces."""
    st = AnimationStream(runtime.animator, None, MATCH)
    pending = sorted(texts, key=lambda t: t[0])
    blocks = []
    for i in range(0, audio.size, chunk):
        while pending and pending[0][0] <= i:
            st.add_text(pending.pop(0)[1], lexicon)
        blocks += st.push(audio[i : i + chunk])
    blocks += st.finish()
    return np.concatenate([b.vertices for b in blocks]), st


def gap_mm(runtime, v):
    return lip_distance(v, runtime.animator.topology.inner_lip_pair) * 1000


def test_the_lexicon_is_the_offline_aligners(lexicon):
    pytest.importorskip("pocketsphinx")
    from pocketsphinx import Decoder

    d = Decoder(lm=None, loglevel="FATAL")
    for w in ("maybe", "pam", "bread", "procedure", "a", "zebra's", "environment", "aaronson's", "zyuganov", "qqzxv"):
        want = d.lookup_word(w)
        assert lexicon.lookup(w) == (None if want is None else [p.rstrip("012") for p in want.split()]), w
    assert lexicon.lookup("qqzxv") is None and lexicon.lookup("maybe") == ["M", "EY", "B", "IY"]
    assert lexicon.phones("blorbmap")  # letter to sound, as offline
    assert "B" in lexicon.phones("blorbmap") and "M" in lexicon.phones("blorbmap")


@pytest.mark.slow
@pytest.mark.tts
def test_a_streamed_clip_closes_what_the_offline_text_path_closes(runtime, clips, lexicon):
    """Every aligned m/b/p the offline text path closes is closed by the stream with the same text, within one
    frame of its aligned span, from the block where the checks let the text close lips (`from_s`) on."""
    from imitator.runtime.text_alignment import TranscriptAligner, animate_with_text

    an, aligner = runtime.animator, TranscriptAligner()
    counted, missed, opened = 0, [], 0
    for c in clips[::2]:  # 21 clips, about 110 s
        off, al = animate_with_text(an, aligner, c.audio, c.meta["text"])
        if not al.used:
            continue
        v, st = streamed(runtime, c.audio, [(0, c.meta["text"])], lexicon)
        assert st.text is not None
        if st.text.opened_at is None:
            continue
        opened += 1
        phones = [(p, float(a), float(b)) for p, (a, b) in zip(al.phones, al.phone_times, strict=True)]
        widened = [(p, a - 1 / FPS, b + 1 / FPS) for p, a, b in phones]  # one frame either side
        off_hits = score(Clip(c.name, c.audio, phones), gap_mm(runtime, off.vertices)).hits
        s_hits = score(Clip(c.name, c.audio, widened), gap_mm(runtime, v)).hits
        bil = [(a, b) for p, a, b in phones if p in ("M", "B", "P")]
        for (a, _), h_off, h_s in zip(bil, off_hits, s_hits, strict=True):
            if h_off and a >= st.text.opened_at / FPS:
                counted += 1
                if not h_s:
                    missed.append((c.name, a))
    assert opened >= 15 and counted >= 30, (opened, counted)
    assert not missed, missed


def test_a_wrong_transcript_changes_nothing(runtime, clips, lexicon):
    for i in (0, 5, 11, 17):
        c, other = clips[i], clips[(i + 7) % len(clips)]
        alone, _ = streamed(runtime, c.audio)
        wrong, st = streamed(runtime, c.audio, [(0, other.meta["text"])], lexicon)
        assert np.array_equal(wrong, alone), c.name
        assert st.text is not None and st.text.closed_bilabials == 0
        assert st.text.summary()["used"] is False


def test_the_right_transcript_closes_more(runtime, clips, lexicon):
    """On 12 clips the text closes m/b/p the audio alone leaves open, and no more frames away from them."""
    base, text, false_base, false_text = 0, 0, 0, 0
    for c in clips[:12]:
        alone, _ = streamed(runtime, c.audio)
        v, st = streamed(runtime, c.audio, [(0, c.meta["text"])], lexicon)
        s0, s1 = score(c, gap_mm(runtime, alone)), score(c, gap_mm(runtime, v))
        base, text = base + sum(s0.hits), text + sum(s1.hits)
        false_base, false_text = false_base + s0.false_closed, false_text + s1.false_closed
    assert text > base and false_text <= false_base + 2, (base, text, false_base, false_text)


def test_text_sent_mid_stream_works(runtime, clips, lexicon):
    """Text in pieces, sent while the audio flows (each before its words' audio), gives the frames of the whole
    text sent at the start; text sent before any audio in a {"type": "text"} message is the start field's."""
    c = next(c for c in clips if c.name == RICH)
    words = c.meta["text"].split()
    half = len(words) // 2
    whole, st_whole = streamed(runtime, c.audio, [(0, c.meta["text"])], lexicon)
    assert st_whole.text.closed_bilabials > 0
    first_words_s = 0.5  # the second half's words are spoken well after this
    pieces = [(0, " ".join(words[:half])), (int(first_words_s * 16000), " ".join(words[half:]))]
    split, st_split = streamed(runtime, c.audio, pieces, lexicon)
    assert st_split.text.words == st_whole.text.words
    np.testing.assert_allclose(split, whole, atol=1e-6)
    alone, _ = streamed(runtime, c.audio)
    assert not np.array_equal(whole, alone)


def test_a_punctuation_piece_is_only_a_separator(runtime, lexicon):
    st = AnimationStream(runtime.animator, None, MATCH)
    assert st.add_text(", ", lexicon) == 0 and st.text is None
    assert st.add_text("Maybe Pam", lexicon) == 2
    assert st.add_text(" ...", lexicon) == 0
    assert st.text.words == ["maybe", "pam"]


@pytest.mark.parametrize(
    "text",
    [5, ["maybe"], "\x01 maybe", "\u65e5\u672c\u8a9e", "x " * 3000],
)
def test_a_bad_text_field_is_a_1008_naming_it(runtime, text):
    with pytest.raises(StreamError) as e:
        parse_start(json.dumps({"type": "start", "text": text}))
    assert e.value.code == "invalid-text" and e.value.close_code == 1008
    assert e.value.detail.startswith("start message: text: "), e.value.detail
    live = LiveStream(runtime, ArkitSolver(), None, StartMessage(type="start"), 60.0)
    with pytest.raises(StreamError) as e:
        live.add_text(text)
    assert e.value.code == "invalid-text" and e.value.detail.startswith("text message: text: "), e.value.detail


@pytest.mark.slow
def test_over_the_wire(tmp_path, clips):
    """The real server: the start field and {"type": "text"} messages, the end's text_alignment, and a bad text
    message is an error frame + 1008."""
    from test_stream_service import auth, expect_error, pcm, start_msg, ws_url
    from websockets.sync.client import connect

    c = next(c for c in clips if c.name == RICH)
    words = c.meta["text"].split()
    with running_server(settings_for(tmp_path / "data", EXPORT)) as url:
        runs = {}
        for how in ("start", "messages", "none"):
            fields = {"lookahead_ms": 700, "block_ms": 500}
            if how == "start":
                fields["text"] = c.meta["text"]
            with connect(ws_url(url), additional_headers=auth(), max_size=None) as ws:
                ws.send(start_msg(**fields))
                assert json.loads(ws.recv())["type"] == "header"
                if how == "messages":
                    for w in words:  # a voice agent's word-by-word text, before the audio
                        ws.send(json.dumps({"type": "text", "text": w + " "}))
                data = pcm(c.audio)
                for i in range(0, len(data), 3200):
                    ws.send(data[i : i + 3200])
                ws.send(json.dumps({"type": "end"}))
                msgs = [json.loads(m) for m in ws]
            basis = np.concatenate([np.asarray(m["basis"]) for m in msgs if m["type"] == "frames"])
            runs[how] = (basis, msgs[-1])
        assert runs["start"][1]["text_alignment"]["used"] is True
        assert runs["start"][1]["text_alignment"]["closed_bilabials"] > 0
        assert "text_alignment" not in runs["none"][1]
        np.testing.assert_allclose(runs["messages"][0], runs["start"][0], atol=2e-5)
        assert np.abs(runs["start"][0] - runs["none"][0]).max() > 0.01
        asyncio.run(_client_with_text(url, c, words))
        err = expect_error(
            url,
            [start_msg(), json.dumps({"type": "text", "text": "\u65e5\u672c\u8a9e"})],
            "invalid-text",
            1008,
        )
        assert err["detail"].startswith("text message: text: "), err["detail"]
        err = expect_error(url, [start_msg(text=7)], "invalid-text", 1008)
        assert err["detail"].startswith("start message: text: "), err["detail"]


async def _client_with_text(url, clip, words):
    """imitator.client: the first words in start_options, the rest with send_text; the end says they were used."""
    from imitator.client import AsyncClient
    from support.service import KEY_A

    half = len(words) // 2
    async with AsyncClient(url, KEY_A) as client:
        opts = {"text": " ".join(words[:half])}
        async with client.stream(clip.audio, lookahead_ms=700, block_ms=500, speed=0, start_options=opts) as s:
            await s.send_text(" ".join(words[half:]))
            frames = [f async for f in s]
    assert frames and s.end is not None
    info = s.end.extra["text_alignment"]
    assert info["words"] == len(words) and info["used"] is True and info["closed_bilabials"] > 0, info
