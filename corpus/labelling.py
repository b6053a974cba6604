"""Automatic lip-closure labelling (Imitator, "Automatic Lip Closure Labeling").

1. Align the transcript with the audio: pocketsphinx forced alignment, two passes
   (word alignment with ``set_align_text``, then phone alignment with ``set_alignment``).
   Without a transcript (or when alignment fails) the audio is first recognised with the
   default en-us language model and the hypothesis is aligned instead.
2. For every aligned bilabial (M, B, P) the closure frame is the frame (at ``fps``) of minimum
   lip distance (``face.topology.lip_distance`` on ``inner_lip_pair``) in the window

       [onset - 100 ms, onset + phone duration]

   The window never reaches back into the previous bilabial's aligned interval, so two
   close bilabials ("big blue map") cannot pick the same earlier closure. A frame belongs to
   the window when its time t/fps lies inside it; if none does, the frame nearest the onset
   is used.
3. Lip-loss weights: w_t = exp(-(t - c)^2 / 2) (sigma 1 frame) for |t - c| <= 2 around every
   closure frame c, i.e. {1, 0.6065, 0.1353}; max over overlapping closures, 0 elsewhere.

``label_sequence`` works on one (vertices, audio, text) triple (for a single clip, e.g. a user's own
VOCASET-format data); ``label_corpus`` labels a whole corpus directory in parallel, writes ``<spk>/<seq>.labels.npz``
and an aligner-accuracy report against the corpus's own ground-truth phone timings.
"""

from __future__ import annotations

import difflib
import json
import re
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from imitator.constants import SAMPLE_RATE
from imitator.face.topology import lip_distance
from imitator.runtime.text_alignment import force_align, pcm16, run_utterance

BILABIALS = ("M", "B", "P")
WINDOW_BEFORE_S = 0.100
GAUSS_HALF_WIDTH = 2
GAUSS_SIGMA = 1.0

_PHONE_MAP = {
    "AX": "AH",
    "AXR": "ER",
    "IX": "IH",
    "UX": "UW",
    "EL": "L",
    "EM": "M",
    "EN": "N",
    "NX": "N",
    "DX": "T",
    "PAU": "sil",
    "SIL": "sil",
    "H#": "sil",
    "SP": "sil",
    "<SIL>": "sil",
    "#": "sil",
}


def normalise_phone(p: str) -> str:
    """Map a phone label (pocketsphinx, flite, festival, espeak-ish ARPAbet) to the corpus's ARPAbet/'sil'."""
    q = re.sub(r"\d", "", str(p)).strip().upper()
    if q.startswith("+") or q in ("", "NSN", "SPN", "NOISE", "+NSN+", "+SPN+"):
        return "sil"
    return _PHONE_MAP.get(q, q)


def gaussian_weights(
    num_frames: int, closure_frames: Iterable[int], sigma: float = GAUSS_SIGMA, half_width: int = GAUSS_HALF_WIDTH
) -> np.ndarray:
    """(T,) float32 weights: Gaussian bump (peak 1) of +-half_width frames around each closure, max-combined."""
    w = np.zeros(int(num_frames), dtype=np.float32)
    offs = np.arange(-half_width, half_width + 1)
    vals = np.exp(-(offs.astype(np.float64) ** 2) / (2.0 * sigma**2)).astype(np.float32)
    for c in closure_frames:
        idx = int(c) + offs
        ok = (idx >= 0) & (idx < num_frames)
        w[idx[ok]] = np.maximum(w[idx[ok]], vals[ok])
    return w


# ----------------------------------------------------------------------------- alignment

_DECODERS: dict[str, object] = {}


def _decoder(kind: str):
    """Per-process cached decoders: 'align' (no LM, default beams); 'align_wide' / 'align_full' (no LM, wider /
    no beams: the retries when the default beams prune the only path through the grammar, which happens on
    espeak-ng audio); 'asr' (default en-us LM, for recognition without a transcript)."""
    if kind not in _DECODERS:
        from pocketsphinx import Decoder

        if kind == "align":
            _DECODERS[kind] = Decoder(lm=None, bestpath=False, loglevel="FATAL")
        elif kind == "align_wide":
            _DECODERS[kind] = Decoder(lm=None, bestpath=False, loglevel="FATAL", beam=1e-80, wbeam=1e-60, pbeam=1e-80)
        elif kind == "align_full":  # practically no pruning: the grammar is one linear word sequence
            _DECODERS[kind] = Decoder(
                lm=None, bestpath=False, loglevel="FATAL", beam=1e-300, wbeam=1e-300, pbeam=1e-300
            )
        else:
            _DECODERS[kind] = Decoder(loglevel="FATAL")
    return _DECODERS[kind]


def normalise_text(text: str, decoder=None) -> tuple[list[str], list[str]]:
    """Lower-case words the dictionary knows, plus the out-of-vocabulary words that were dropped."""
    decoder = decoder if decoder is not None else _decoder("align")
    words = re.sub(r"[^a-z' ]+", " ", str(text).lower().replace("-", " ")).split()
    known, oov = [], []
    for w in words:
        w = w.strip("'")
        if not w:
            continue
        (known if decoder.lookup_word(w) is not None else oov).append(w)
    return known, oov


def recognise(audio: np.ndarray) -> str:
    """Best hypothesis of the default en-us recogniser (alternate-pronunciation marks and fillers removed)."""
    if np.asarray(audio).size < SAMPLE_RATE // 10:
        return ""
    d = _decoder("asr")
    try:
        run_utterance(d, pcm16(audio))
        segs = list(d.seg() or [])
    except RuntimeError:
        return ""
    words = []
    for seg in segs:
        w = re.sub(r"\(\d+\)$", "", seg.word)
        if not w or w[0] in "<[+":
            continue
        words.append(w)
    return " ".join(words)


@dataclass
class Alignment:
    phones: list[str]  # corpus ARPAbet, 'sil' for silence
    phone_times: np.ndarray  # (N, 2) seconds [start, end)
    text: str  # the word sequence actually aligned
    source: str  # "transcript" | "recognised" | "none"
    oov: list[str] = field(default_factory=list)


def _force_align(pcm: bytes, words: str):
    """runtime.text_alignment.force_align, default beams first, then wider ones -> (phones, times); None if all fail."""
    for kind in ("align", "align_wide", "align_full"):
        got = force_align(_decoder(kind), pcm, words)
        if got is not None:
            return got[:2]
    return None


def align(audio: np.ndarray, text: str | None) -> Alignment:
    """Phone alignment of 16 kHz float audio.

    With a transcript: forced alignment of its in-dictionary words (out-of-vocabulary words are dropped and
    listed in ``oov``). Without one, or if that alignment fails: recognise, then align the hypothesis.
    """
    oov: list[str] = []
    if np.asarray(audio).size < SAMPLE_RATE // 10:  # under 100 ms: nothing to align
        return Alignment([], np.zeros((0, 2)), "", "none", oov)
    pcm = pcm16(audio)
    if text and text.strip():
        words, oov = normalise_text(text, _decoder("align"))
        if words:
            got = _force_align(pcm, " ".join(words))
            if got is not None:
                return Alignment(got[0], got[1], " ".join(words), "transcript", oov)
    hyp = recognise(audio)
    if hyp:
        got = _force_align(pcm, hyp)
        if got is not None:
            return Alignment(got[0], got[1], hyp, "recognised", oov)
    return Alignment([], np.zeros((0, 2)), "", "none", oov)


# ----------------------------------------------------------------------------- closures


def _window_frames(lo_s: float, hi_s: float, fps: int, num_frames: int) -> np.ndarray:
    lo = int(np.ceil(lo_s * fps - 1e-9))
    hi = int(np.floor(hi_s * fps + 1e-9))
    lo, hi = max(lo, 0), min(hi, num_frames - 1)
    return np.arange(lo, hi + 1)


def closure_frames_from_phones(
    lip_dist: np.ndarray,
    phones: list[str],
    phone_times: np.ndarray,
    fps: int = 30,
    window_before_s: float = WINDOW_BEFORE_S,
) -> tuple[np.ndarray, np.ndarray]:
    """For each bilabial phone: the frame of minimum ``lip_dist`` in [onset - window_before, end].

    Returns (closure frame per bilabial (K,) int, index of that bilabial in ``phones`` (K,) int).
    """
    t = int(lip_dist.shape[0])
    frames, which = [], []
    prev_end = -np.inf
    for k, ph in enumerate(phones):
        if ph not in BILABIALS or t == 0:
            continue
        on, end = float(phone_times[k, 0]), float(phone_times[k, 1])
        lo_s = max(on - window_before_s, prev_end)
        win = _window_frames(lo_s, end, fps, t)
        if win.size == 0:
            win = np.array([min(max(int(round(on * fps)), 0), t - 1)])
        frames.append(int(win[np.argmin(lip_dist[win])]))
        which.append(k)
        prev_end = end
    return np.asarray(frames, dtype=np.int32), np.asarray(which, dtype=np.int32)


@dataclass
class LabelResult:
    weights: np.ndarray  # (T,) float32
    closure_frames: np.ndarray  # (K,) int32, sorted, unique
    phones: list[str]  # aligned phones
    phone_times: np.ndarray  # (N,2) s
    bilabial_frames: np.ndarray  # (B,) closure frame per aligned bilabial (not deduplicated)
    bilabial_index: np.ndarray  # (B,) index into phones
    text: str  # the aligned word sequence
    source: str  # "transcript" | "recognised" | "none"
    oov: list[str] = field(default_factory=list)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Extra arrays stored next to weights/closure_frames in ``.labels.npz`` (no pickles)."""
        return {
            "phones": np.asarray(self.phones, dtype=str),
            "phone_times": self.phone_times.astype(np.float64),
            "bilabial_frames": self.bilabial_frames.astype(np.int32),
            "bilabial_index": self.bilabial_index.astype(np.int32),
            "aligned_text": np.array(self.text),
            "align_source": np.array(self.source),
        }


def label_sequence(
    vertices: np.ndarray,
    audio: np.ndarray,
    text: str | None,
    inner_lip_pair,
    fps: int = 30,
    window_before_s: float = WINDOW_BEFORE_S,
) -> LabelResult:
    """Label one sequence: vertices (T,V,3) m at ``fps``, audio float32 mono 16 kHz, transcript or None."""
    vertices = np.asarray(vertices)
    t = int(vertices.shape[0])
    al = align(audio, text)
    dist = lip_distance(vertices, inner_lip_pair)
    frames, which = closure_frames_from_phones(dist, al.phones, al.phone_times, fps, window_before_s)
    closures = np.unique(frames).astype(np.int32)
    return LabelResult(
        weights=gaussian_weights(t, closures),
        closure_frames=closures,
        phones=al.phones,
        phone_times=al.phone_times,
        bilabial_frames=frames,
        bilabial_index=which,
        text=al.text,
        source=al.source,
        oov=al.oov,
    )


# ----------------------------------------------------------------------------- evaluation vs ground truth


def match_phones(ref: list[str], hyp: list[str]) -> list[tuple[int, int]]:
    """Pairs (i_ref, j_hyp) of identical non-silence phones on a longest-matching-blocks alignment."""
    sm = difflib.SequenceMatcher(a=list(ref), b=list(hyp), autojunk=False)
    pairs = []
    for blk in sm.get_matching_blocks():
        for n in range(blk.size):
            if ref[blk.a + n] != "sil":
                pairs.append((blk.a + n, blk.b + n))
    return pairs


def compare_to_truth(
    result: LabelResult, true_phones, true_times: np.ndarray, lip_dist: np.ndarray, fps: int = 30
) -> dict:
    """Per-sequence aligner statistics against ground-truth phones/times (e.g. the synthesiser's)."""
    ref = [normalise_phone(p) for p in true_phones]
    true_times = np.asarray(true_times, dtype=np.float64).reshape(-1, 2)
    pairs = match_phones(ref, result.phones)
    onset_err = [abs(result.phone_times[j, 0] - true_times[i, 0]) * 1000.0 for i, j in pairs]
    bil_err = [abs(result.phone_times[j, 0] - true_times[i, 0]) * 1000.0 for i, j in pairs if ref[i] in BILABIALS]
    hyp2frame = {int(j): int(f) for j, f in zip(result.bilabial_index, result.bilabial_frames, strict=True)}
    ref2hyp = {i: j for i, j in pairs}
    t = int(lip_dist.shape[0])
    n_bil = found = frame_ok = 0
    for i, ph in enumerate(ref):
        if ph not in BILABIALS or t == 0:
            continue
        n_bil += 1
        win = _window_frames(true_times[i, 0], true_times[i, 1], fps, t)
        if win.size == 0:
            win = np.array([min(max(int(round(true_times[i].mean() * fps)), 0), t - 1)])
        gt_frame = int(win[np.argmin(lip_dist[win])])
        j = ref2hyp.get(i)
        if j is not None and j in hyp2frame:
            found += 1
            frame_ok += abs(hyp2frame[j] - gt_frame) <= 1
    return {
        "onset_err_ms": onset_err,
        "bilabial_onset_err_ms": bil_err,
        "n_phones": sum(p != "sil" for p in ref),
        "n_bilabials": n_bil,
        "bilabials_found": found,
        "closure_frame_match": frame_ok,
    }


def summarise(stats: list[dict]) -> dict:
    """Aggregate ``compare_to_truth`` dicts into the report numbers."""
    err = np.concatenate([np.asarray(s["onset_err_ms"], float) for s in stats]) if stats else np.zeros(0)
    berr = np.concatenate([np.asarray(s["bilabial_onset_err_ms"], float) for s in stats]) if stats else np.zeros(0)
    n_ph = sum(s["n_phones"] for s in stats)
    n_b = sum(s["n_bilabials"] for s in stats)
    found = sum(s["bilabials_found"] for s in stats)
    ok = sum(s["closure_frame_match"] for s in stats)

    def med(x):
        return float(np.median(x)) if x.size else None

    return {
        "sequences": len(stats),
        "phones": n_ph,
        "phones_matched": int(err.size),
        "median_onset_err_ms": med(err),
        "median_bilabial_onset_err_ms": med(berr),
        "share_within_20ms": float((err <= 20.0).mean()) if err.size else None,
        "bilabial_share_within_20ms": float((berr <= 20.0).mean()) if berr.size else None,
        "bilabials": n_b,
        "bilabials_found_share": found / n_b if n_b else None,
        "closure_frame_match_share": ok / n_b if n_b else None,
        "closure_frame_match_share_of_found": ok / found if found else None,
    }


# ----------------------------------------------------------------------------- corpus


def _family(voice: str) -> str:
    voice = voice or ""
    return voice.split(":", 1)[0] if ":" in voice else (voice or "unknown")


_WORKER_PAIR: np.ndarray | None = None


def _init_worker(pair) -> None:
    global _WORKER_PAIR
    _WORKER_PAIR = np.asarray(pair)


def _label_one(args) -> dict:
    root, spk, name, fps = args
    from imitator.corpus.format import read_sequence, write_labels

    seq = read_sequence(Path(root), spk, name)
    res = label_sequence(seq.vertices, seq.audio, seq.text or None, _WORKER_PAIR, fps=fps)
    write_labels(Path(root), spk, name, res.weights, res.closure_frames, **res.to_arrays())
    out = {
        "speaker": spk,
        "name": name,
        "closures": int(res.closure_frames.size),
        "source": res.source,
        "frames": seq.num_frames,
        "oov": res.oov,
    }
    if len(seq.phones) and len(seq.phone_times):
        out["truth"] = compare_to_truth(
            res, list(seq.phones), seq.phone_times, lip_distance(seq.vertices, _WORKER_PAIR), fps
        )
    return out


def label_corpus(corpus: Path, workers: int = 2, report_path: Path | None = None) -> dict:
    """Label every sequence of a corpus; write ``.labels.npz`` files and (optionally) a JSON report.

    The report compares the aligner with the corpus's ground-truth phone_times (synthetic corpora store the
    synthesiser's exact timings): overall and per synthesiser family (prefix of the speaker's voice id).
    """
    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from imitator.corpus.format import read_manifest, read_topology, sequence_names

    root = Path(corpus)
    manifest = read_manifest(root)
    topo = read_topology(root)
    fam_of = {s.id: _family(s.voice) for s in manifest.speakers}
    tasks = [(str(root), s.id, n, int(manifest.fps)) for s in manifest.speakers for n in sequence_names(root, s.id)]
    console = Console(stderr=True)
    results: list[dict] = []
    columns = (
        TextColumn("[bold]labelling"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[info]}"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
    )
    with Progress(*columns, console=console) as progress:
        bar = progress.add_task("label", total=len(tasks), info="")
        if workers <= 1 or len(tasks) <= 1:
            _init_worker(topo.inner_lip_pair)
            it = map(_label_one, tasks)
            pool = None
        else:
            import multiprocessing as mp

            pool = mp.get_context("spawn").Pool(workers, initializer=_init_worker, initargs=(topo.inner_lip_pair,))
            it = pool.imap_unordered(_label_one, tasks, chunksize=1)
        try:
            for r in it:
                results.append(r)
                progress.update(bar, advance=1, info=f"{r['speaker']}/{r['name']}: {r['closures']} closures")
        finally:
            if pool is not None:
                pool.close()
                pool.join()

    results.sort(key=lambda r: (r["speaker"], r["name"]))
    truth = [r for r in results if "truth" in r]
    report: dict = {
        "corpus": str(root),
        "sequences": len(results),
        "closures_per_sequence": float(np.mean([r["closures"] for r in results])) if results else 0.0,
        "closures_per_4s": (
            float(sum(r["closures"] for r in results) / max(1e-9, sum(r["frames"] for r in results)) * 4 * manifest.fps)
            if results
            else 0.0
        ),
        "align_source": {k: sum(r["source"] == k for r in results) for k in ("transcript", "recognised", "none")},
        "window": f"[onset - {WINDOW_BEFORE_S * 1000:.0f} ms, onset + duration], clipped at the previous bilabial",
        "weights": "exp(-d^2/2), |d| <= 2 frames",
    }
    if truth:
        report["overall"] = summarise([r["truth"] for r in truth])
        fams = sorted({fam_of.get(r["speaker"], "unknown") for r in truth})
        report["by_family"] = {
            f: summarise([r["truth"] for r in truth if fam_of.get(r["speaker"], "unknown") == f]) for f in fams
        }
    if report_path is not None:
        report_path = Path(report_path)
        report_path.parent.mkdir(parents=True, exist_ok=True)
        report_path.write_text(json.dumps(report, indent=2))
        report_path.with_suffix(".md").write_text(report_markdown(report))
    _print_report(console, report)
    return report


def _print_report(console, report: dict) -> None:
    from rich.table import Table

    console.print(
        f"labelled {report['sequences']} sequences, {report['closures_per_4s']:.2f} closures per 4 s; "
        f"alignment source {report['align_source']}"
    )
    if "overall" not in report:
        return
    tab = Table(title="aligner vs ground truth")
    cols = [
        ("median_onset_err_ms", "onset err ms"),
        ("median_bilabial_onset_err_ms", "m/b/p err ms"),
        ("share_within_20ms", "<=20 ms"),
        ("bilabials_found_share", "m/b/p found"),
        ("closure_frame_match_share", "closure +-1 fr"),
    ]
    tab.add_column("family")
    for _, title in cols:
        tab.add_column(title, justify="right")
    rows = [("all", report["overall"])] + list(report.get("by_family", {}).items())
    for name, s in rows:
        tab.add_row(name, *["-" if s[k] is None else f"{s[k]:.3g}" for k, _ in cols])
    console.print(tab)


def report_markdown(report: dict) -> str:
    """The aligner report as a markdown table (pocketsphinx vs the synthesisers' own phone timings)."""
    lines = [
        "# Lip-closure labelling: pocketsphinx alignment vs synthesiser timings",
        "",
        f"{report['sequences']} sequences, {report['closures_per_4s']:.2f} labelled closures per 4 s; "
        f"alignment source {report['align_source']}. Window: {report['window']}.",
        "",
        "| family | median onset err (ms) | m/b/p onset err (ms) | onsets <= 20 ms | m/b/p found | "
        "closure frame = rig closure (+-1 frame) |",
        "|---|---|---|---|---|---|",
    ]
    rows = [("all", report["overall"])] + sorted(report.get("by_family", {}).items())
    for name, r in rows:
        lines.append(
            f"| {name} | {r['median_onset_err_ms']:.1f} | {r['median_bilabial_onset_err_ms']:.1f} | "
            f"{r['share_within_20ms']:.3f} | {r['bilabials_found_share']:.3f} | "
            f"{r['closure_frame_match_share']:.3f} |"
        )
    return "\n".join(lines) + "\n"
