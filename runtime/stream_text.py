"""The transcript in a stream: the words arrive ahead of (or with) the audio, and each aligned m/b/p closes as
the offline transcript path closes it (runtime/guide.py), within the block that holds it.

The offline path force-aligns the whole clip with pocketsphinx (runtime/text_alignment.py). A stream cannot: the
audio is not all there, and pocketsphinx holds the GIL. Here the transcript's phones are aligned, causally, to
what the audio model itself hears: the phone head's probabilities, which a stream computes for every block anyway.
A Viterbi pass (numpy, one vector step per 1/3 frame) keeps, for every phone of the transcript, the best log
probability of having reached it by now; when a block is final, the path back from the best phone at the end of
what the phone head has heard (the block plus the adapter's context past it) labels the block's frames, and the
core of each bilabial on that path is closed, as offline. docs/streaming.md ("The transcript") has the measured
comparison and the rules.

The path's classes are viseme classes (text_alignment.VISEME_CLASSES): the question is which mouth shape the
words need where, not which exact phone. Each frame is split in SUBFRAMES steps so that fast speech (more phones
than frames) still fits. Between words an optional silence.

A wrong transcript must not steer the lips: the checks of the offline path (mean log-probability of the aligned
classes, over all frames and over speech frames, and the order of mouth shapes against the heard phone segments)
are kept up to date over the whole stream so far, with this path's own thresholds (the Viterbi path bends to the
audio more than a forced alignment does, so it scores higher), and a block closes nothing unless they pass with at
least MIN_RUNS mouth shapes aligned; once they fail after that, the text is refused for the rest of the stream.
"""

from __future__ import annotations

import re
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .animation import Animation
from .guide import BILABIALS, CLOSED_MM, CLOSED_WINDOW_S, M_CORE, STOP_CORE, STOPS, close_frames
from .text_alignment import (
    MAX_CHARS,
    VISEME_CLASSES,
    TranscriptError,
    letter_to_sound,
    transcript_words,
    viseme_mismatch,
)

SUBFRAMES = 3  # Viterbi steps per motion frame (11 ms at 30 fps)
BACK_FRAMES = 12  # how far before a block the path is traced back (a bilabial's start may lie there)
MAX_STREAM_CHARS = 20000  # a stream's text in all (each message at most text_alignment.MAX_CHARS)
# The order check compares the last MISMATCH_WINDOW_S of heard phones with the transcript's phones aligned in them,
# so that its cost per block does not grow with the stream (over the whole stream it was 2 -> 12 ms per s of audio
# from 5 s to 124 s streams); the dev clips (<= 10 s) see the whole stream, as the thresholds were chosen.
MISMATCH_WINDOW_S = 20.0
# States whose score is this far (log-probability) under the best are dropped: at most 9.2 a step apart (the
# emission floor, log 1e-4), so one would need over 100 steps (1.2 s) of the best path at the floor to come back
BEAM = 1000.0


@dataclass(frozen=True)
class StreamTextConfig:
    """The refusal checks (module docstring). Chosen on the dev set's `tune` half at 700/500 (its 20 clips with
    their own, near-miss and 5 other clips' texts): every rule that lets none of the 100 wrong pairs close a lip
    and uses the most correct and near-miss texts (42 of 57) needs 12-14 runs and a speech fit of -1.1 (-1.15
    lets a wrong pair through: a thin margin); the fit (-0.9) and mismatch (0.8) limits cost nothing there and
    are kept as the offline checks' counterparts. On `confirm`: 0 of 105 wrong pairs close anything
    (docs/streaming.md)."""

    min_runs: int = 14  # mouth-shape runs of the transcript aligned before its closures may start
    min_fit: float = -0.9
    min_speech_fit: float = -1.1
    max_mismatch: float = 0.8


class Lexicon:
    """Pronunciations: the CMU dictionary pocketsphinx ships (the offline aligner's), first variant, stress
    dropped; a word it lacks gets letter to sound (as offline). The file is read once, on the first word, and kept
    as its bytes and sorted line offsets (4 MB, not a 17 MB dict): one per process is enough (the service's hub
    holds one)."""

    def __init__(self, path: Path | None = None):
        self._path = path
        self._data = b""
        self._starts = np.zeros(0, np.int64)
        self._ends = np.zeros(0, np.int64)

    def _load(self) -> None:
        if self._data:
            return
        path = self._path
        if path is None:
            import pocketsphinx

            path = Path(pocketsphinx.get_model_path()) / "en-us" / "cmudict-en-us.dict"
        data = Path(path).read_bytes()
        starts, ends = [], []
        pos = 0
        for line in data.split(b"\n"):
            key = line.split(b" ", 1)[0]
            if line and b"(" not in key:  # "word(2)" variants are skipped: the first is the dictionary's choice
                starts.append(pos)
                ends.append(pos + len(line))
            pos += len(line) + 1
        self._data, self._starts, self._ends = data, np.asarray(starts, np.int64), np.asarray(ends, np.int64)

    def _key(self, i: int) -> bytes:
        s = int(self._starts[i])
        return self._data[s : self._data.index(b" ", s)]

    def lookup(self, word: str) -> list[str] | None:
        """The dictionary's phones of `word` (lower case), None when it lacks it."""
        self._load()
        want = word.encode()
        lo, hi = 0, len(self._starts)
        while lo < hi:
            mid = (lo + hi) // 2
            if self._key(mid) < want:
                lo = mid + 1
            else:
                hi = mid
        if lo < len(self._starts) and self._key(lo) == want:
            line = self._data[int(self._starts[lo]) : int(self._ends[lo])].decode()
            return [p.rstrip("012") for p in line.split()[1:]]
        return None

    def phones(self, word: str) -> list[str]:
        got = self.lookup(word)
        return got if got is not None else letter_to_sound(word)


def text_words(text: object) -> list[str]:
    """A text field's words (transcript_words), [] for a piece with no letters or digits (a voice agent's
    punctuation-only token only separates words); TranscriptError for unusable text."""
    if isinstance(text, str) and len(text) <= MAX_CHARS and not re.search(r"[^\W_]|[\x00-\x08\x0b\x0c\x0e-\x1f]", text):
        return []
    return transcript_words(text)


class StreamText:
    """One stream's transcript and its causal alignment (module docstring). `add` appends words; `close` takes a
    final block's Animation (after the heard-bilabial closures of compose) and the phone head's probabilities of
    the frames [c0, c1) around it, and returns the block with the transcript's m/b/p closed."""

    def __init__(
        self,
        phone_names: Sequence[str],
        fps: int,
        lip_vertices: np.ndarray,
        lexicon: Lexicon,
        config: StreamTextConfig = StreamTextConfig(),
    ):
        self.fps, self.lips, self.lexicon, self.config = int(fps), np.asarray(lip_vertices), lexicon, config
        names = list(phone_names)
        self._classes = sorted(set(VISEME_CLASSES.values()))
        self._sil = self._classes.index("sil")
        to_class = np.zeros((len(names), len(self._classes)), np.float64)
        for j, p in enumerate(names):
            to_class[j, self._classes.index(VISEME_CLASSES.get(p, "sil"))] = 1.0
        self._to_class = to_class
        self._phone_names = names
        self.words: list[str] = []
        self.chars = 0
        self.phones: list[str] = ["sil"]  # the states: a leading optional silence, then words and silences
        self._cls = np.array([self._sil], np.int64)
        self._opt = np.array([True])
        self._D = np.full(1, -np.inf)  # best log-probability of each state at the last committed step
        self._S = np.zeros(1)  # ... its speech steps' part, and their count (for the speech fit)
        self._C = np.zeros(1)
        self._steps = 0  # committed Viterbi steps
        self._back: deque[np.ndarray] = deque()  # the committed steps' choices (0 stay, 1 advance, 2 skip a silence)
        self._heard: list[int] = []  # the phone head's argmax per committed frame from _heard_from on
        self._heard_from = 0  # the frame of _heard[0]
        self._k_from = 0  # the path's best state at that frame (the order check's transcript starts there)
        self._last_class: str | None = None
        self._best_at: deque[tuple[int, int]] = deque()  # (block end frame, the path's best state then)
        self._run_count = np.zeros(1, np.int64)  # mouth-shape runs of the states up to each one
        self.next_frame = 0
        self.refused: str | None = None
        self.closed_frames = 0
        self.closed_bilabials = 0
        self._finished: set[int] = set()  # bilabial states whose core is closed (or judged) for good
        self.last_fit: tuple[float, float, float] | None = None  # the checks' scores at the last block
        self.last_runs = 0  # mouth-shape runs of the transcript aligned by then
        self.opened_at: int | None = None  # the first frame of the first block the checks let close lips

    # -- words in ----------------------------------------------------------------------------------
    @staticmethod
    def check(text: object) -> list[str]:
        """The words of a piece (text_words), TranscriptError for unusable text."""
        return text_words(text)

    def add(self, text: object) -> int:
        """Append a piece of the transcript (whole words; pieces are joined with a space). Returns the words
        added; TranscriptError for unusable text or a stream's text over MAX_STREAM_CHARS."""
        words = text_words(text)
        if self.chars + len(str(text)) > MAX_STREAM_CHARS:
            raise TranscriptError(f"a stream's text is at most {MAX_STREAM_CHARS} characters in all")
        phones: list[str] = []
        opt: list[bool] = []
        for w in words:
            pr = [p for p in self.lexicon.phones(w) if p != "sil"]
            if not pr:
                raise TranscriptError(f"no pronunciation could be made for the word {w!r}")
            phones += pr + ["sil"]
            opt += [False] * len(pr) + [True]
        self.chars += len(str(text))
        if not phones:
            return 0
        self.words += words
        self.phones += phones
        n = len(phones)
        self._cls = np.concatenate([self._cls, [self._classes.index(VISEME_CLASSES.get(p, "sil")) for p in phones]])
        self._opt = np.concatenate([self._opt, opt])
        counts, total = [], int(self._run_count[-1])
        for p in phones:  # runs as text_alignment counts them: silences skipped, a repeated class one run
            c = VISEME_CLASSES.get(p, "sil")
            if c != "sil" and c != self._last_class:
                total += 1
                self._last_class = c
            counts.append(total)
        self._run_count = np.concatenate([self._run_count, np.asarray(counts, np.int64)])
        # states appended now cannot have been reached by the steps already taken
        self._D = np.concatenate([self._D, np.full(n, -np.inf)])
        self._S = np.concatenate([self._S, np.zeros(n)])
        self._C = np.concatenate([self._C, np.zeros(n)])
        self._back = deque(np.concatenate([b, np.zeros(n, np.uint8)]) for b in self._back)
        return len(words)

    # -- the Viterbi steps -------------------------------------------------------------------------
    def _emissions(self, probs: np.ndarray) -> np.ndarray:
        """(n*SUBFRAMES, classes) log-probabilities of the viseme classes, each frame repeated."""
        cls = np.log(probs.astype(np.float64) @ self._to_class + 1e-4)
        return np.repeat(cls, SUBFRAMES, axis=0)

    def _run(
        self, D: np.ndarray, S: np.ndarray, C: np.ndarray, steps: int, logp: np.ndarray, keep: list | None
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """`logp`'s steps from the scores (D, S, C) after `steps` steps; the choices appended to `keep`. Only the
        band of states a path can be in is computed: from the lowest within BEAM of the best to the highest
        reachable in these steps (a text sent far ahead, or a long stream, costs no more per step)."""
        K, n = D.shape[0], len(logp)
        if steps == 0:
            lo, hi = 0, min(K, 2 + 2 * n)
        else:
            live = np.flatnonzero(D >= D.max() - BEAM)
            lo, hi = int(live[0]), min(K, int(live[-1]) + 1 + 2 * n)
        cls, speech = self._cls[lo:hi], self._cls[lo:hi] != self._sil
        skip_ok = np.zeros(hi - lo, bool)
        skip_ok[2:] = self._opt[lo + 1 : hi - 1]
        d, sp, cn = D[lo:hi], S[lo:hi], C[lo:hi]
        m, at = hi - lo, np.arange(hi - lo)
        for e in logp:
            ek = e[cls]
            if steps == 0:  # the start: the leading silence or the first phone
                d = np.full(m, -np.inf)
                d[: min(2, m)] = ek[: min(2, m)]
                choice = np.zeros(m, np.uint8)
                reached = np.isfinite(d)
                sp, cn = np.where(speech, ek, 0.0) * reached, speech * reached.astype(np.float64)
            else:
                cand = np.full((3, m), -np.inf)
                cand[0] = d
                cand[1, 1:] = d[:-1]
                cand[2, 2:] = np.where(skip_ok[2:], d[:-2], -np.inf)
                choice = np.argmax(cand, axis=0).astype(np.uint8)
                src = at - choice
                d = cand[choice, at] + ek
                sp = sp[src] + np.where(speech, ek, 0.0)
                cn = cn[src] + speech
            steps += 1
            if keep is not None:
                row = np.zeros(K, np.uint8)
                row[lo:hi] = choice
                keep.append(row)
        D, S, C = np.full(K, -np.inf), np.zeros(K), np.zeros(K)
        D[lo:hi], S[lo:hi], C[lo:hi] = d, sp, cn
        return D, S, C, steps

    # -- a final block -----------------------------------------------------------------------------
    def close(self, anim: Animation, f0: int, f1: int, probs: np.ndarray | None, c0: int) -> Animation:
        """The block [f0, f1)'s Animation with the transcript's m/b/p closed; `probs` are the phone head's
        (c1 - c0, P) probabilities of frames [c0, c1) (c1 >= f1: the frames past the block are the lookahead)."""
        if probs is None or f0 != self.next_frame:
            return anim
        committed = probs[f0 - c0 : f1 - c0]
        if self._steps == 0:
            self._heard_from = f0
        self._heard += [int(i) for i in np.argmax(committed, axis=1)]
        self.next_frame = f1
        if len(self.phones) == 1:  # no words yet: keep stepping so that words sent later find their place
            self._commit(committed)
            return anim
        self._commit(committed)
        ahead = probs[f1 - c0 :]
        back = list(self._back)
        D, S, C, steps = self._run(self._D, self._S, self._C, self._steps, self._emissions(ahead), back)
        k = int(np.argmax(D))
        if not np.isfinite(D[k]):
            return anim
        fit, speech_fit = float(D[k] / steps), float(S[k] / max(C[k], 1.0))
        heard = self._heard + [int(i) for i in np.argmax(ahead, axis=1)]
        aligned = self.phones[self._k_from : k + 1]
        runs = int(self._run_count[k])
        mismatch = viseme_mismatch(aligned, _heard_phones(heard, self._phone_names))
        self._window(f1, k)
        self.last_fit, self.last_runs = (fit, speech_fit, mismatch), runs
        if self.refused is not None or runs < self.config.min_runs:
            return anim
        c = self.config
        if fit < c.min_fit or speech_fit < c.min_speech_fit or mismatch > c.max_mismatch:
            self.refused = (
                f"transcript does not match the audio (fit {fit:.2f}, on speech {speech_fit:.2f}, mismatch "
                f"{mismatch:.2f}; needed {c.min_fit}, {c.min_speech_fit} and at most {c.max_mismatch})"
            )
            return anim
        if self.opened_at is None:
            self.opened_at = f0
        path = self._trace(back, k, steps, max(0, f0 - BACK_FRAMES) * SUBFRAMES)
        return self._close_block(anim, f0, f1, path)

    def _window(self, f1: int, k: int) -> None:
        """Keep the heard phones of the last MISMATCH_WINDOW_S, and the best state at the window's start."""
        self._best_at.append((f1, k))
        start = f1 - int(MISMATCH_WINDOW_S * self.fps)
        while len(self._best_at) > 1 and self._best_at[1][0] <= start:
            self._best_at.popleft()
        cut = self._best_at[0][0] - self._heard_from if self._best_at[0][0] <= start else 0
        if cut > 0:
            self._heard = self._heard[cut:]
            self._heard_from += cut
            self._k_from = self._best_at[0][1]

    def _commit(self, probs: np.ndarray) -> None:
        keep: list = []
        self._D, self._S, self._C, self._steps = self._run(
            self._D, self._S, self._C, self._steps, self._emissions(probs), keep
        )
        self._back.extend(keep)
        room = (BACK_FRAMES + 1) * SUBFRAMES  # only the steps a later trace can reach back to
        while len(self._back) > room:
            self._back.popleft()

    def _trace(self, back: list, k: int, steps: int, s_min: int) -> list[tuple[int, int, int]]:
        """The path's states back to step s_min: [(state, first step, one past the last step)], in time order."""
        first = steps - len(back)  # the step the oldest kept choice belongs to
        segs: list[list[int]] = []
        s = steps - 1
        while s >= max(s_min, first):
            if segs and segs[-1][0] == k:
                segs[-1][1] = s
            else:
                segs.append([k, s, s + 1])
            k -= int(back[s - first][k])
            s -= 1
        return [(a, b, c) for a, b, c in reversed(segs)]

    def _close_block(self, anim: Animation, f0: int, f1: int, path: list[tuple[int, int, int]]) -> Animation:
        n = f1 - f0
        t = (f0 + np.arange(n)) / self.fps
        open_mm = _open_mm(anim)
        mask = np.zeros(n, bool)
        step_s = 1.0 / (SUBFRAMES * self.fps)
        for k, s0, s1 in path:
            p = self.phones[k]
            if p not in BILABIALS or k in self._finished:
                continue
            # step s lies around time (s - (SUBFRAMES - 1) / 2) / (SUBFRAMES fps): frame t's middle step is at t/fps
            a, b = (s0 - (SUBFRAMES - 1) / 2) * step_s, (s1 - (SUBFRAMES - 1) / 2) * step_s
            near = (t >= a - CLOSED_WINDOW_S[0]) & (t <= b + CLOSED_WINDOW_S[1])
            lo_share, hi_share = STOP_CORE if p in STOPS else M_CORE
            ca, cb = a + lo_share * (b - a), a + hi_share * (b - a)
            frames = np.arange(int(np.ceil(ca * self.fps - 1e-9)), int(np.floor(cb * self.fps + 1e-9)) + 1)
            if frames.size == 0:
                frames = np.array([int(round((ca + cb) / 2 * self.fps))])
            if frames[-1] < f1:  # the core ends in this block: decided now, whatever a later path says
                self._finished.add(k)
            inside = frames[(frames >= f0) & (frames < f1)] - f0
            if inside.size == 0 or (open_mm[near] <= CLOSED_MM).any():
                continue
            mask[inside] = True
            self.closed_bilabials += 1
        if not mask.any():
            return anim
        out = close_frames(anim, mask, self.lips)
        self.closed_frames += int(out.info.pop("guided_frames", 0))
        return out

    # -- reporting ---------------------------------------------------------------------------------
    @property
    def used(self) -> bool:
        return self.refused is None and self.closed_bilabials > 0

    def summary(self) -> dict:
        """What the end message reports: {"used": ..., "words": N, "closed_bilabials": ..., scores, reason}."""
        out: dict = {
            "used": self.refused is None and self.opened_at is not None,
            "words": len(self.words),
            "closed_bilabials": self.closed_bilabials,
            "from_s": None if self.opened_at is None else round(self.opened_at / self.fps, 3),
        }
        if self.last_fit is not None:
            out.update(
                score=round(self.last_fit[0], 3),
                speech_score=round(self.last_fit[1], 3),
                mismatch=round(self.last_fit[2], 3),
            )
        if self.refused is not None:
            out["reason"] = self.refused
        return out

    @property
    def state_bytes(self) -> int:
        return int(
            self._D.nbytes * 3
            + self._cls.nbytes
            + self._opt.nbytes
            + sum(b.nbytes for b in self._back)
            + 8 * len(self._heard)
            + self._run_count.nbytes
        )


def _heard_phones(ids: list[int], names: list[str], min_frames: int = 2) -> list[str]:
    """The phone head's own phone segments (text_alignment.model_phones' rule) from per-frame argmax ids."""
    merged: list[list[int]] = []
    start = 0
    for t in range(1, len(ids) + 1):
        if t == len(ids) or ids[t] != ids[start]:
            r = [ids[start], start, t]
            if merged and (r[2] - r[1] < min_frames or merged[-1][0] == r[0]):
                merged[-1][2] = r[2]
            else:
                merged.append(r)
            start = t
    return [names[r[0]] for r in merged]


def _open_mm(anim: Animation) -> np.ndarray:
    """(T,) mm by which the inner-lip midpoints are further apart than in the neutral face."""
    u, lo = (int(i) for i in anim.inner_lip_pair)
    gap = np.linalg.norm(anim.vertices[:, u].astype(np.float64) - anim.vertices[:, lo], axis=1)
    rest = np.linalg.norm(anim.template[u].astype(np.float64) - anim.template[lo])
    return (gap - rest) * 1000.0
