"""Prosody of speech audio per animation frame: energy, voicing, F0, pauses, phrase boundaries, accents, stress.

numpy only (the torch-free runtime imports it). Input: 16 kHz mono float audio; output at the animation's
frame rate, frame t centred at (t + 0.5) / fps.

- energy: RMS over 40 ms, dB re full scale;
- F0: YIN (de Cheveigne & Kawahara 2002) on 30 ms windows, 60-500 Hz, NaN where unvoiced (docs/gestures.md
  has the measurement against Praat that chose it over praat-parselmouth);
- events, each decided from the frames up to a bounded delay after it (`Event.known_at`), so a stream with that
  much lookahead finds the same events as the whole clip: pauses (>= 150 ms under the speech threshold), phrase
  starts / ends (speech after / before a pause), F0 accents (local F0 peaks >= 1.5 semitones over the preceding
  trough, in semitones re a running per-speaker mean), loudness peaks, syllable nuclei and the stressed ones,
  and word-onset candidates (energy onsets after a dip).

Every level the detectors use (noise floor, speech level, speaker's mean F0) is a causal running statistic,
so the same code run on a growing buffer (ProsodyStream) gives the same values as on the whole clip.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.fft as sfft

SAMPLE_RATE = 16000
F0_MIN, F0_MAX = 60.0, 500.0
YIN_WINDOW = 480  # 30 ms
YIN_THRESHOLD = 0.15
ENERGY_WINDOW = 640  # 40 ms
PAUSE_MIN_S = 0.150
EVENT_KINDS = ("pause", "phrase_start", "phrase_end", "accent", "loud", "nucleus", "stressed", "word_onset")


@dataclass(frozen=True)
class Event:
    kind: str  # one of EVENT_KINDS
    frame: int  # where it happens (a pause: its first low frame; an accent: the F0 peak)
    known_at: int  # the last frame the detector read before emitting it (frame + MAX_DELAY; a pause: + its 150 ms)
    strength: float = 1.0
    end: int = -1  # a pause's one-past-last frame when known, else -1


@dataclass
class Prosody:
    fps: int
    energy_db: np.ndarray  # (T,) float32
    voiced: np.ndarray  # (T,) bool
    f0: np.ndarray  # (T,) float32 Hz, NaN where unvoiced
    speech: np.ndarray  # (T,) bool: above the running speech threshold
    f0_st: np.ndarray  # (T,) float32 semitones re the running speaker mean, NaN unvoiced
    events: list[Event] = field(default_factory=list)

    @property
    def num_frames(self) -> int:
        return int(self.energy_db.shape[0])

    def frames(self, kind: str) -> np.ndarray:
        return np.array([e.frame for e in self.events if e.kind == kind], np.int64)

    def pauses(self) -> list[tuple[int, int]]:
        return [(e.frame, e.end if e.end >= 0 else self.num_frames) for e in self.events if e.kind == "pause"]


# ----------------------------------------------------------------------------- frame features


def _segments(audio: np.ndarray, centres: np.ndarray, before: int, length: int, base: int = 0) -> np.ndarray:
    """Rows audio[c - before : c - before + length] for ascending centres c (absolute sample indices; `audio`
    starts at sample `base`), zeros outside the audio."""
    if len(centres) == 0:
        return np.zeros((0, length), np.float64)
    start = int(centres[0]) - before
    stop = int(centres[-1]) - before + length
    buf = np.zeros(stop - start, np.float64)
    lo, hi = max(start, base), min(stop, base + len(audio))
    if hi > lo:
        buf[lo - start : hi - start] = audio[lo - base : hi - base]
    return np.lib.stride_tricks.sliding_window_view(buf, length)[centres - before - start]


def frame_centres(num_frames: int, fps: int, sr: int = SAMPLE_RATE) -> np.ndarray:
    return np.floor((np.arange(num_frames) + 0.5) * sr / fps).astype(np.int64)


def samples_needed(num_frames: int, fps: int, sr: int = SAMPLE_RATE) -> int:
    """Audio samples the first `num_frames` frames' features read (their windows end there)."""
    if num_frames <= 0:
        return 0
    c = int(frame_centres(num_frames, fps, sr)[-1])
    tau_max = int(sr / F0_MIN)
    return c + max(ENERGY_WINDOW // 2, YIN_WINDOW + tau_max - YIN_WINDOW // 2)


def energy_db(audio: np.ndarray, fps: int, num_frames: int, sr: int = SAMPLE_RATE) -> np.ndarray:
    return _energy_at(np.asarray(audio, np.float64), frame_centres(num_frames, fps, sr))


def yin_f0(audio: np.ndarray, fps: int, num_frames: int, sr: int = SAMPLE_RATE) -> tuple[np.ndarray, np.ndarray]:
    """(f0 Hz, aperiodicity = the CMNDF minimum) per frame; voiced where aperiodicity < 0.3."""
    return _yin_at(np.asarray(audio, np.float64), frame_centres(num_frames, fps, sr), sr)


# ----------------------------------------------------------------------------- causal levels and events


@dataclass
class _Levels:
    """Causal running statistics (their state is carried between stream chunks)."""

    floor: float = -60.0
    peak: float = -25.0
    f0_mean: float = float("nan")
    f0_count: int = 0


class ProsodyStream:
    """Prosody of a growing audio buffer. `push(samples)` appends audio; `prosody()` returns the features of
    every frame whose window has been heard and the events decided so far. Run over a whole clip at once
    (`analyse`) it gives the same frames and events as pushed in chunks."""

    def __init__(self, fps: int = 30, sr: int = SAMPLE_RATE):
        if sr != SAMPLE_RATE:
            raise ValueError(f"prosody needs {SAMPLE_RATE} Hz audio, got {sr}")
        self.fps, self.sr = int(fps), int(sr)
        self.audio = np.zeros(0, np.float64)
        self.base = 0  # the sample index of audio[0]: a stream drops the audio no frame to come reads
        self.final = False
        self._lv = _Levels()
        self._e = np.zeros(0, np.float32)
        self._f0 = np.zeros(0, np.float32)
        self._ap = np.zeros(0, np.float32)
        self._speech = np.zeros(0, bool)
        self._st = np.zeros(0, np.float32)
        self._ref = np.zeros(0, np.float32)  # the running speech level per frame
        self.events: list[Event] = []
        self._scanned = 0  # frames the event detectors have finished with
        self._pause_start = -1
        self._phrase_open = False

    def push(self, samples: np.ndarray) -> None:
        self.audio = np.concatenate([self.audio, np.asarray(samples, np.float64).reshape(-1)])
        self._update()
        # the next frame's windows start at its centre - ENERGY_WINDOW / 2 (YIN's at - YIN_WINDOW / 2)
        keep = int(frame_centres(len(self._e) + 1, self.fps, self.sr)[-1]) - ENERGY_WINDOW // 2
        if keep - self.base > len(self.audio) // 2 and keep > self.base:
            self.audio = self.audio[keep - self.base :].copy()
            self.base = keep

    def finish(self, total_frames: int | None = None) -> None:
        """The audio has ended: frames up to its end (or `total_frames`) get features from the zero padding."""
        self.final = True
        self._update(total_frames)

    def _ready_frames(self, total: int | None) -> int:
        heard = self.base + len(self.audio)
        if self.final:
            return int(total) if total is not None else int(round(heard * self.fps / self.sr))
        n = int(heard * self.fps / self.sr) + 1
        while n > 0 and samples_needed(n, self.fps, self.sr) > heard:
            n -= 1
        return n

    def _update(self, total: int | None = None) -> None:
        n = self._ready_frames(total)
        have = len(self._e)
        if n <= have:
            if self.final:
                self._detect(len(self._e))
            return
        cen = frame_centres(n, self.fps, self.sr)[have:]
        a, base = self.audio, self.base
        e = _energy_at(a, cen, base)
        self._e = np.concatenate([self._e, e])
        speech = self._speech_levels(have, n)
        # F0 is only ever read on speech frames (the levels and prosody() mask the rest): YIN skips the others
        f0, ap = np.full(n - have, np.nan, np.float32), np.ones(n - have, np.float32)
        on = np.flatnonzero(speech)
        if len(on):
            f0[on], ap[on] = _yin_at(a, cen[on], self.sr, base)
        self._f0 = np.concatenate([self._f0, f0])
        self._ap = np.concatenate([self._ap, ap])
        self._f0_levels(have, n)
        self._detect(n)

    def _speech_levels(self, a: int, b: int) -> np.ndarray:
        lv = self._lv
        speech, ref = np.zeros(b - a, bool), np.zeros(b - a, np.float32)
        floor, peak = lv.floor, lv.peak
        for i, e in enumerate(self._e[a:b].tolist()):
            # floor: follows drops at once, rises 0.05 dB a frame; peak: follows rises at once, decays 0.02 dB a frame
            floor = min(e, floor + 0.05)
            peak = max(e, peak - 0.02)
            thr = max(peak - 30.0, floor + 0.35 * (peak - floor), -62.0)
            speech[i] = e > thr
            ref[i] = peak
        lv.floor, lv.peak = floor, peak
        self._speech = np.concatenate([self._speech, speech])
        self._ref = np.concatenate([self._ref, ref])
        return speech

    def _f0_levels(self, a: int, b: int) -> None:
        lv = self._lv
        st = np.full(b - a, np.nan, np.float32)
        f = self._f0[a:b]
        use = self._speech[a:b] & (self._ap[a:b] < 0.3) & np.isfinite(f)
        idx = np.flatnonzero(use)
        semis = (12.0 * np.log2(f[idx].astype(np.float64) / 100.0)).tolist()
        mean, count = lv.f0_mean, lv.f0_count
        for i, s in zip(idx.tolist(), semis, strict=True):
            if count < 20:
                mean = s if count == 0 else mean + (s - mean) / (count + 1)
            else:
                mean += (s - mean) / 300.0  # ~10 s memory
            count += 1
            st[i] = s - mean
        lv.f0_mean, lv.f0_count = mean, count
        self._st = np.concatenate([self._st, st])

    # Detector delays (frames after the event's frame whose features decide it); all <= MAX_DELAY.
    PEAK_HALF = 3
    MAX_DELAY = 5

    def _detect(self, n: int) -> None:
        """Scan frames [scanned, n - MAX_DELAY) (to n at the end of the audio), appending events in frame order."""
        pause_len = int(round(PAUSE_MIN_S * self.fps))
        stop = n if self.final else n - self.MAX_DELAY
        a = self._scanned
        if stop > a:
            found = self._candidates(a, stop, n)
            sp = self._speech[a:stop].tolist()
            for t in range(a, stop):
                # every event found at this scan step is known once frame `ahead` is: the scan of frame t waits
                # for it, so a stream cannot see the event any earlier than that
                known = min(t + self.MAX_DELAY, n - 1)
                # pauses: a run of >= pause_len non-speech frames, known once pause_len frames are seen
                if not sp[t - a]:
                    if self._pause_start < 0:
                        self._pause_start = t
                    if t + 1 - self._pause_start == pause_len:
                        self.events.append(Event("pause", self._pause_start, known, 1.0))
                        if self._phrase_open and self._pause_start > 0:
                            self.events.append(Event("phrase_end", self._pause_start - 1, known, 1.0))
                        self._phrase_open = False
                    continue
                if self._pause_start >= 0:
                    if t - self._pause_start >= pause_len:
                        self._close_pause(t)
                    self._pause_start = -1
                if not self._phrase_open:
                    self.events.append(Event("phrase_start", t, known, 1.0))
                    self._phrase_open = True
                for kind, strength in found.get(t, ()):
                    self.events.append(Event(kind, t, known, strength))
            self._scanned = stop
        if self.final and self._pause_start >= 0 and n - self._pause_start >= pause_len:
            self._close_pause(n)
            self._pause_start = -1

    def _candidates(self, a: int, b: int, n: int) -> dict[int, list[tuple[str, float]]]:
        """The frame events of speech frames [a, b) (accent, nucleus, stressed, loud, word_onset, in that order
        within a frame), each decided from frames max(0, t - 10) .. min(n, t + PEAK_HALF + 1) - 1 (<= MAX_DELAY
        ahead), computed for all frames at once."""
        H = self.PEAK_HALF
        t = np.arange(a, b)
        sp, e, st, ref = self._speech, self._e, self._st, self._ref
        # windows read frames [t - back, t + H] clipped to [0, n): pad with NaN (st) / -inf / +inf (e)
        pad = 10
        lo = max(0, a - pad)
        hi = min(n, b + H)
        off = pad - (a - lo)

        def padded(x, fill, dtype):
            out = np.full(pad + (b - a) + H, fill, dtype)
            out[off : off + hi - lo] = x[lo:hi]
            return out

        def win(x, back, fwd):  # rows: frames t; columns: t - back .. t + fwd
            return np.lib.stride_tricks.sliding_window_view(x, back + fwd + 1)[pad - back : pad - back + (b - a)]

        stp = padded(st, np.nan, np.float32)
        st_t = st[a:b]
        fin = np.isfinite(stp)
        w_st = win(np.where(fin, stp, -np.inf), H, H)
        nfin = win(fin, H, H).sum(1)
        wmax = w_st.max(1)
        back = win(np.where(fin, stp, np.inf), 10, 0).min(1)
        with np.errstate(invalid="ignore"):
            rise = (st_t - back).astype(np.float32)
        accent = sp[a:b] & np.isfinite(st_t) & (wmax == st_t) & (nfin >= 3) & (rise >= 1.5) & (st_t > -1.0)
        ep_lo = padded(e, np.inf, np.float32)
        ep_hi = padded(e, -np.inf, np.float32)
        e_t = e[a:b]
        emax = win(ep_hi, H, H).max(1)
        prev = win(ep_hi, 1, 0)[:, 0]  # -inf at t == 0
        dip = (e_t - win(ep_lo, 8, 0).min(1)).astype(np.float32)
        level = (e_t - ref[a:b]).astype(np.float32)
        nucleus = sp[a:b] & (e_t == emax) & ((t == 0) | (e_t > prev)) & (dip >= 4.0)
        accent_near = (nfin > 0) & (wmax > 1.0)
        e3 = win(ep_hi, 4, 0)  # e[t-4], e[t-3], e[t-2], e[t-1], e[t]
        with np.errstate(invalid="ignore"):
            onset = sp[a:b] & (t >= 4) & (e_t - e3[:, 1] >= 8.0) & ~(e3[:, 3] - e3[:, 0] >= 8.0)
        found: dict[int, list[tuple[str, float]]] = {}
        for i in np.flatnonzero(accent | nucleus | onset).tolist():
            evs = found.setdefault(a + i, [])
            if accent[i]:
                evs.append(("accent", min(1.0, float(rise[i]) / 4.0)))
            if nucleus[i]:
                lv, dp = float(level[i]), float(dip[i])
                evs.append(("nucleus", min(1.0, dp / 15.0)))
                if lv > -6.0 or accent_near[i]:
                    evs.append(("stressed", min(1.0, (lv + 12.0) / 12.0)))
                if lv > -3.0:
                    evs.append(("loud", 1.0))
            if onset[i]:
                evs.append(("word_onset", 1.0))
        return found

    def _close_pause(self, end: int) -> None:
        for i in range(len(self.events) - 1, -1, -1):
            ev = self.events[i]
            if ev.kind == "pause" and ev.frame == self._pause_start:
                self.events[i] = Event("pause", ev.frame, ev.known_at, ev.strength, end)
                return

    def prosody(self) -> Prosody:
        f0 = np.where(self._ap < 0.3, self._f0, np.nan).astype(np.float32)
        voiced = np.isfinite(f0) & self._speech
        f0 = np.where(voiced, f0, np.nan).astype(np.float32)
        return Prosody(
            fps=self.fps,
            energy_db=self._e.copy(),
            voiced=voiced,
            f0=f0,
            speech=self._speech.copy(),
            f0_st=self._st.copy(),
            events=list(self.events),
        )


def _energy_at(audio: np.ndarray, centres: np.ndarray, base: int = 0) -> np.ndarray:
    h = ENERGY_WINDOW // 2
    x = _segments(audio, centres, h, ENERGY_WINDOW, base)  # zeros outside the audio, as the clipped windows
    ms = np.einsum("ij,ij->i", x, x) / ENERGY_WINDOW
    return (10.0 * np.log10(ms + 1e-10)).astype(np.float32)


def _yin_at(audio: np.ndarray, centres: np.ndarray, sr: int, base: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """YIN per frame centre, in blocks of 256 frames so a stream's chunks and a whole clip compute alike."""
    outs_f, outs_a = [], []
    for k in range(0, len(centres), 256):
        f, a = _yin_block(audio, centres[k : k + 256], sr, base)
        outs_f.append(f)
        outs_a.append(a)
    if not outs_f:
        return np.zeros(0, np.float32), np.zeros(0, np.float32)
    return np.concatenate(outs_f), np.concatenate(outs_a)


def _yin_block(audio, centres, sr, base=0):
    W = YIN_WINDOW
    tau_min, tau_max = int(sr / F0_MAX), int(sr / F0_MIN)
    N = W + tau_max
    x = _segments(audio, centres, W // 2, N, base)
    return _yin_frames(x, sr, W, tau_min, tau_max)


def _yin_frames(x, sr, W, tau_min, tau_max):
    # r[tau] = sum_{j<W} x[j] x[j + tau] reads x up to W - 1 + tau_max < len(x): a transform of len(x) points
    # has no wrap-around, so no longer one is needed
    n_fft = sfft.next_fast_len(x.shape[1], real=True)
    X = sfft.rfft(x, n_fft, axis=1)
    Y = sfft.rfft(x[:, :W], n_fft, axis=1)
    r = sfft.irfft(X * np.conj(Y), n_fft, axis=1)[:, : tau_max + 1]
    c = np.empty((len(x), x.shape[1] + 1))
    c[:, 0] = 0.0
    np.cumsum(x * x, axis=1, out=c[:, 1:])
    taus = np.arange(tau_max + 1)
    d = (c[:, W : W + tau_max + 1] - c[:, : tau_max + 1]) + c[:, W][:, None]
    d -= 2.0 * r
    np.maximum(d, 0.0, out=d)
    d[:, 0] = 0.0
    cum = np.cumsum(d[:, 1:], axis=1) / taus[1:][None, :]
    cmndf = np.ones_like(d)
    cmndf[:, 1:] = d[:, 1:] / np.maximum(cum, 1e-12)
    band = cmndf[:, tau_min:tau_max]
    below = band < YIN_THRESHOLD
    any_below = below.any(axis=1)
    first = np.where(any_below, np.argmax(below, axis=1), np.argmin(band, axis=1))
    # from the first sub-threshold lag, on to that dip's minimum (the first lag where the curve turns up)
    rows = np.arange(len(x))
    cols = np.arange(band.shape[1] - 1)
    rising = (band[:, 1:] >= band[:, :-1]) & (cols[None, :] >= first[:, None])
    k = np.where(any_below & rising.any(axis=1), np.argmax(rising, axis=1), first)
    aper = band[rows, k]
    t = k + tau_min
    tc = np.clip(t, 1, tau_max - 1)
    a, b, cc = cmndf[rows, tc - 1], cmndf[rows, tc], cmndf[rows, tc + 1]
    den = a - 2 * b + cc
    shift = np.where(np.abs(den) > 1e-12, 0.5 * (a - cc) / np.where(np.abs(den) > 1e-12, den, 1.0), 0.0)
    tt = t + np.clip(shift, -1, 1)
    silent = c[:, W] < 1e-9
    aper = np.where(silent, 1.0, aper)
    return (sr / tt).astype(np.float32), aper.astype(np.float32)


def analyse(audio: np.ndarray, fps: int = 30, num_frames: int | None = None, sr: int = SAMPLE_RATE) -> Prosody:
    """The prosody of a whole clip: `num_frames` frames (default: the audio's length at `fps`)."""
    s = ProsodyStream(fps, sr)
    s.audio = np.asarray(audio, np.float64).reshape(-1)
    s.finish(num_frames)
    return s.prosody()
