"""espeak-ng through libespeak-ng (ctypes), with sample-exact phone timings.

The library is initialised (in a worker process, see below) with ``AUDIO_OUTPUT_SYNCHRONOUS`` and
``espeakINITIALIZE_PHONEME_EVENTS``; voices are chosen with ``espeak_SetVoiceByName`` (e.g. "en-us+m3",
"en+f2", "en-gb-scotland"); the synth callback collects the 22.05 kHz samples and the
PHONEME events (type 7), whose ``sample`` field is the exact sample position of the phone onset.
Phone i spans [onset_i, onset_{i+1}); a leading 'sil' covers the audio before the first event and the
last phone is extended to the end of the audio.

Stop consonants.  espeak-ng usually places a stop's PHONEME event at the *release burst*; the closure
(digital silence) is synthesised at the end of the previous phone.
The corpus convention is that P B T D K G span closure + release, so each stop's onset is moved back
over the closure: walking back from the burst in 5 ms frames (10 ms RMS window) while the energy stays
12 dB below the peak of the previous phone (and below -18 dB re. the utterance peak), at most 150 ms, and
never leaving the previous phone with less than max(15 ms, 30 %) of its own length.  Measured here: for
p/t/k, and for b/d/g after a fricative or stop, the event follows ~30-40 ms of digital silence (moved);
for b/d/g after a vowel or sonorant the event already sits at the closure onset (a ~40-60 ms voice bar
at about -22 dB follows it) and nothing low-energy precedes it, so it is left alone.  After a pause,
where closure and pause are indistinguishable, a fixed 70 ms closure is taken from the pause under the
same bound.

Rate: ``espeakRATE`` = round(175 wpm * voice.rate).  Pitch: ``espeakPITCH`` (0-100, default 50),
calibrated here by measuring median f0 on en-us / en+f2 / en-us+m3 (all three gave the same ratio curve):
param 20/35/50/65/80 -> -4.2/-2.0/0/+2.6/+5.2 semitones; interpolated piecewise-linearly, extrapolated
to 0 (-7.0 st) and 100 (+8.6 st); shifts beyond that range are clamped (the native pitch is always used).

Each synthesis runs the library in a fresh ``python -I -S`` worker process (about 30-60 ms): libespeak-ng
keeps global state that cannot be reset (probably the pitch-flutter phase; espeak_Terminate followed by
espeak_Initialize hangs), which made repeated in-process syntheses differ by up to ~20 samples.  With a fresh
process the output is bit-identical.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np

from imitator.corpus.phones import STOPS, to_arpabet
from imitator.corpus.tts.voice import RawSynthesis, TTSError, Voice, intervals_from_ends

SAMPLE_RATE = 22050
DEFAULT_WPM = 175
ACCENTS = ("en-us", "en", "en-gb-scotland", "en-gb-x-rp", "en-gb-x-gbclan", "en-gb-x-gbcwmd", "en-029", "en-us-nyc")
VARIANTS = ("", "m1", "m2", "m3", "m4", "m5", "m6", "m7", "f1", "f2", "f3", "f4", "f5")

_P_RATE, _P_VOLUME, _P_PITCH, _P_RANGE, _P_PUNCT, _P_WORDGAP = 1, 2, 3, 4, 5, 7

_PITCH_TABLE_PARAM = np.array([0.0, 20.0, 35.0, 50.0, 65.0, 80.0, 100.0])
_PITCH_TABLE_ST = np.array([-6.95, -4.17, -2.0, 0.0, 2.56, 5.18, 8.64])

CLOSURE_DEFAULT_S = 0.070
CLOSURE_MAX_S = 0.150


# The worker runs in a fresh interpreter per synthesis (see the module docstring): bit-identical output.
_WORKER = r"""
import ctypes, ctypes.util, json, sys
class Id(ctypes.Union):
    _fields_ = [("number", ctypes.c_int), ("name", ctypes.c_char_p), ("string", ctypes.c_char * 8)]
class Ev(ctypes.Structure):
    _fields_ = [("type", ctypes.c_int), ("unique_identifier", ctypes.c_uint), ("text_position", ctypes.c_int),
                ("length", ctypes.c_int), ("audio_position", ctypes.c_int), ("sample", ctypes.c_int),
                ("user_data", ctypes.c_void_p), ("id", Id)]
CB = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.POINTER(ctypes.c_short), ctypes.c_int, ctypes.POINTER(Ev))
req = json.loads(sys.stdin.read())
lib = ctypes.CDLL(ctypes.util.find_library("espeak-ng") or "libespeak-ng.so.1")
lib.espeak_Initialize.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_char_p, ctypes.c_int]
lib.espeak_SetVoiceByName.argtypes = [ctypes.c_char_p]
lib.espeak_SetParameter.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int]
lib.espeak_Synth.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_uint, ctypes.c_int, ctypes.c_uint,
                             ctypes.c_uint, ctypes.c_void_p, ctypes.c_void_p]
sr = lib.espeak_Initialize(2, 0, None, 1)   # AUDIO_OUTPUT_SYNCHRONOUS, espeakINITIALIZE_PHONEME_EVENTS
if sr <= 0:
    sys.stderr.write("espeak_Initialize failed\n"); sys.exit(3)
chunks, events = [], []
def cb(wav, n, ev):
    if n > 0 and wav:
        chunks.append(ctypes.string_at(wav, 2 * n))
    i = 0
    while ev[i].type != 0:
        if ev[i].type == 7:
            events.append([int(ev[i].sample), bytes(ev[i].id.string).split(b"\0")[0].decode("ascii", "replace")])
        i += 1
    return 0
cbr = CB(cb)
lib.espeak_SetSynthCallback(cbr)
if lib.espeak_SetVoiceByName(req["voice"].encode()) != 0:
    sys.stderr.write("unknown voice %r\n" % req["voice"]); sys.exit(4)
for k, v in req["params"]:
    lib.espeak_SetParameter(k, v, 0)
data = req["text"].encode("utf-8") + b"\0"
buf = ctypes.create_string_buffer(data, len(data))
err = lib.espeak_Synth(buf, len(data), 0, 1, 0, 1, None, None)   # POS_CHARACTER, espeakCHARS_UTF8
if err != 0:
    sys.stderr.write("espeak_Synth error %d\n" % err); sys.exit(5)
out = sys.stdout.buffer
out.write(json.dumps({"sr": sr, "events": events}).encode() + b"\n")
out.write(b"".join(chunks))
out.flush()
"""

TIMEOUT_S = 30.0


def pitch_param(semitones: float) -> int:
    return int(round(float(np.interp(semitones, _PITCH_TABLE_ST, _PITCH_TABLE_PARAM))))


def _raw(text: str, voice: Voice) -> tuple[np.ndarray, int, list[tuple[int, str]]]:
    """Run one synthesis in a fresh worker; returns (float32 audio, sample rate, [(sample, mnemonic)])."""
    req = {
        "voice": voice.name,
        "text": text,
        "params": [
            [_P_RATE, int(round(DEFAULT_WPM * voice.rate))],
            [_P_PITCH, pitch_param(voice.pitch)],
            [_P_RANGE, 50],
            [_P_VOLUME, 100],
            [_P_WORDGAP, 0],
        ],
    }
    try:
        proc = subprocess.run(
            [sys.executable, "-I", "-S", "-c", _WORKER],
            input=json.dumps(req).encode(),
            capture_output=True,
            timeout=TIMEOUT_S,
            check=False,
        )
    except subprocess.TimeoutExpired as e:
        raise TTSError(f"espeak-ng: synthesis timed out after {TIMEOUT_S:.0f} s (voice {voice.name!r})") from e
    if proc.returncode != 0:
        raise TTSError(
            f"espeak-ng: synthesis failed (voice {voice.name!r}, rc {proc.returncode}): "
            f"{proc.stderr.decode(errors='replace').strip()}"
        )
    head, _, body = proc.stdout.partition(b"\n")
    meta = json.loads(head)
    audio = np.frombuffer(body, dtype="<i2").astype(np.float32) / 32768.0
    return audio, int(meta["sr"]), [(int(s), str(p)) for s, p in meta["events"]]


def _frame_db(audio: np.ndarray, hop: int, win: int) -> np.ndarray:
    e = np.convolve(audio.astype(np.float64) ** 2, np.ones(win) / win, mode="same")[::hop]
    return 10 * np.log10(e + 1e-12)


def move_stop_onsets(audio: np.ndarray, sr: int, phones: list[str], onsets: np.ndarray) -> np.ndarray:
    """Move every stop's onset from its burst back over the preceding closure (see module docstring)."""
    onsets = onsets.copy()
    hop, win = int(0.005 * sr), int(0.010 * sr)
    db = _frame_db(audio, hop, win)
    peak = db.max() if db.size else 0.0
    n = len(phones)
    for i in range(1, n):
        if phones[i] not in STOPS:
            continue
        burst, prev_start = int(onsets[i]), int(onsets[i - 1])
        prev_len = burst - prev_start
        if prev_len <= 0:
            continue
        min_keep = max(int(0.015 * sr), int(0.3 * prev_len))
        earliest = max(prev_start + min(min_keep, prev_len), burst - int(CLOSURE_MAX_S * sr))
        if earliest >= burst:
            continue
        if phones[i - 1] == "sil":
            new = max(burst - int(CLOSURE_DEFAULT_S * sr), earliest)
        else:
            f_prev = db[prev_start // hop : max(prev_start // hop + 1, burst // hop)]
            thr = min(f_prev.max() - 12.0, peak - 18.0)
            f = burst // hop - 1
            while f >= 0 and f * hop >= earliest and db[f] < thr:
                f -= 1
            cand = max((f + 1) * hop, earliest)
            if burst - cand < int(0.010 * sr):
                continue  # no closure before the event: it already marks the closure onset
            new = cand
        onsets[i] = new
    return onsets


def synth(text: str, voice: Voice) -> RawSynthesis:
    audio, sr, events = _raw(text, voice)
    if audio.size == 0 or not events:
        raise TTSError(f"espeak-ng: no audio for {text!r} with voice {voice.name!r}")
    phones: list[str] = []
    onsets: list[int] = []
    if events[0][0] > 0:
        phones.append("sil")
        onsets.append(0)
    for sample, sym in events:
        p = to_arpabet(sym, "espeak")
        s = min(max(int(sample), 0), len(audio))
        if onsets and s < onsets[-1]:
            s = onsets[-1]
        if p == "sil" and phones and phones[-1] == "sil":
            continue  # merge '_:' '_' etc. into one pause
        phones.append(p)
        onsets.append(s)
    on = move_stop_onsets(audio, sr, phones, np.asarray(onsets, dtype=np.int64))
    ends = list(on[1:] / sr) + [len(audio) / sr]
    ph, times = intervals_from_ends(phones, ends, len(audio) / sr)
    return RawSynthesis(audio=audio, sample_rate=sr, phones=ph, phone_times=times, pitch_applied=True)


def voices() -> list[str]:
    """English accent x variant names that exist on this machine."""
    import glob
    import os

    data_dirs = glob.glob("/usr/lib/*/espeak-ng-data") + glob.glob("/usr/share/espeak-ng-data")
    have_variants = set()
    for d in data_dirs:
        have_variants |= (
            set(os.listdir(os.path.join(d, "voices", "!v")))
            if os.path.isdir(os.path.join(d, "voices", "!v"))
            else set()
        )
    out = []
    for acc in ACCENTS:
        for v in VARIANTS:
            if v and have_variants and v not in have_variants:
                continue
            out.append(f"{acc}+{v}" if v else acc)
    return out
