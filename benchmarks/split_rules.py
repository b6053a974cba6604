"""How to adapt from one long clip: the measurement behind model/split.py's rule
(`python -m benchmarks.split_rules [--corpus data/corpus] [--run RUN]`; writes
benchmarks/results/split_rules.json and .md).

For each test speaker of the corpus (the festival family, unheard in training), its first `refs`
sentences are joined into one clip (the enrolment a user sends as a single recording). Adapted
under each rule, the profile is scored on `n_eval` held-out sentences of the same speaker (L2 lip,
lip-sync, closure recall; face/metrics.py). Rules: the same sentences as separate clips (the upper
reference), the joined clip unsplit (its last 25 % held out), and the joined clip split at pauses with
several minimum piece lengths. Synthetic data only (TTS audio, rig motion).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
RULES = {
    "separate clips": None,
    "joined, unsplit": "unsplit",
    "joined, split, pieces >= 1 s": 1.0,
    "joined, split, pieces >= 2 s": 2.0,
    "joined, split, pieces >= 4 s": 4.0,
}


def _join(seqs):
    from imitator.model.adapt import ReferenceClip

    verts = np.concatenate([s.vertices for s in seqs])
    audio = np.concatenate(
        [
            np.pad(s.audio, (0, max(0, round(len(s.vertices) / 30 * 16000) - len(s.audio))))[
                : round(len(s.vertices) / 30 * 16000)
            ]
            for s in seqs
        ]
    )
    return ReferenceClip(verts.astype(np.float32), audio.astype(np.float32), template=seqs[0].template)


def run(
    corpus: Path,
    run_dir: Path,
    refs: int = 4,
    n_eval: int = 10,
    out_dir: Path = ROOT / "benchmarks" / "results",
    threads: int = 1,
    log=print,
) -> dict:
    import torch

    from benchmarks.quality import _load_test_speakers, _score
    from imitator.corpus import format as cf
    from imitator.model.adapt import ReferenceClip, adapt_profile
    from imitator.model.config import AdaptConfig
    from imitator.model.predict import Predictor
    from imitator.runtime.profile import Profile

    torch.set_num_threads(threads)
    t0 = time.time()
    _, speakers = _load_test_speakers(corpus, refs, n_eval)
    topo = cf.read_topology(corpus)
    predictor = Predictor(run_dir)
    rows = {name: [] for name in RULES}
    with tempfile.TemporaryDirectory() as tmp:
        for spk_id, (ref_seqs, evals) in speakers.items():
            for name, rule in RULES.items():
                if rule is None:
                    clips = [ReferenceClip(s.vertices, s.audio, s.template) for s in ref_seqs]
                    cfg = AdaptConfig(threads=threads)
                elif rule == "unsplit":
                    clips, cfg = [_join(ref_seqs)], AdaptConfig(threads=threads, split_long_clip=False)
                else:
                    clips, cfg = [_join(ref_seqs)], AdaptConfig(threads=threads, split_min_piece_s=rule)
                out = adapt_profile(run_dir, clips, Path(tmp) / f"{spk_id}_{len(rows[name])}", config=cfg)
                prof = Profile.load(out)
                info = prof.info
                sc = _score(predictor, evals, topo, torch.from_numpy(prof.style), prof.weight, prof.bias)
                rows[name].append(
                    {
                        "speaker": spk_id,
                        "l2_lip_mm": sc["l2_lip_mm"],
                        "lipsync_mm": sc["lipsync_mm"],
                        "closure_recall": sc["closure_recall"],
                        "references": info["n_clips"],
                        "holdout": info["holdout"],
                        "adapt_s": info["timings"]["total_s"],
                    }
                )
                log(
                    f"{spk_id} {name}: L2 lip {sc['l2_lip_mm']:.3f} lip-sync {sc['lipsync_mm']:.3f} "
                    f"({info['n_clips']} references, {info['timings']['total_s']:.0f} s)"
                )
    summary = {
        name: {
            k: float(np.mean([r[k] for r in rs if r[k] is not None]))
            for k in ("l2_lip_mm", "lipsync_mm", "closure_recall", "references", "adapt_s")
        }
        for name, rs in rows.items()
    }
    result = {
        "benchmark": "split_rules",
        "synthetic": True,
        "refs": refs,
        "n_eval": n_eval,
        "run": str(run_dir),
        "rows": rows,
        "summary": summary,
        "seconds": round(time.time() - t0, 1),
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "split_rules.json").write_text(json.dumps(result, indent=2))
    lines = [
        "# One long enrolment clip: split at pauses or not (synthetic test speakers)",
        "",
        f"{refs} sentences per test speaker joined into one clip; {n_eval} held-out sentences scored. "
        "Mean over the corpus's festival test speakers.",
        "",
        "| rule | L2 lip mm | lip-sync mm | closure recall | references | adapt s |",
        "|---|---|---|---|---|---|",
    ]
    for name, s in summary.items():
        lines.append(
            f"| {name} | {s['l2_lip_mm']:.3f} | {s['lipsync_mm']:.3f} | {s['closure_recall']:.3f} | "
            f"{s['references']:.1f} | {s['adapt_s']:.0f} |"
        )
    (out_dir / "split_rules.md").write_text("\n".join(lines) + "\n")
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(prog="python -m benchmarks.split_rules")
    ap.add_argument("--corpus", type=Path, default=ROOT / "data" / "corpus")
    ap.add_argument("--run", type=Path, default=None)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    from imitator.assets import default_run_dir

    run(a.corpus, a.run or default_run_dir(), threads=a.threads)
