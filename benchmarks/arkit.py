"""`python -m benchmarks arkit`: how well the ARKit-52 weights carry our motion, and how fast they solve.

For the shipped model's animations of the corpus's test speakers (festival voices, unheard in training)
and of the real dev clips: the weights are solved (runtime/blendshapes.py), the motion is rebuilt from them
(template + weights @ targets), and compared with the predicted motion:

* lip vertex error (mm): mean over frames and lip vertices of |rebuilt - predicted|;
* closure recall (face/lip_phones.py, the real-speech definitions) of the predicted and of the rebuilt
  motion against the clips' phones: closures must survive the projection (target: within 0.02);
* solve time per audio second, and for one 300 s clip (target: under 1 s).

Writes benchmarks/results/arkit.json and .md.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np


def run(
    model_dir: Path,
    corpus: Path | None,
    dev_dir: Path | None,
    out_dir: Path = Path("benchmarks/results"),
    max_sequences: int = 40,
    log: Callable[[str], None] = print,
) -> dict:
    from imitator.face.lip_phones import score_clip, summarise
    from imitator.face.topology import lip_distance
    from imitator.runtime.animator import Animator
    from imitator.runtime.blendshapes import ArkitSolver, rebuild

    anim = Animator(model_dir, threads=2)
    solver = ArkitSolver()
    sets: dict[str, list] = {}
    if corpus is not None:
        from imitator.corpus import format as cf

        m = cf.read_manifest(corpus)
        seqs = [
            cf.read_sequence(corpus, s.id, n) for s in m.speakers_in("test") for n in cf.sequence_names(corpus, s.id)
        ]
        seqs = seqs[:: max(1, len(seqs) // max_sequences)][:max_sequences]
        sets["synthetic test speakers (festival)"] = [
            (s.audio, [(p, float(a), float(b)) for p, (a, b) in zip(s.phones, s.phone_times, strict=True)])
            for s in seqs
        ]
    if dev_dir is not None:
        from benchmarks.real_speech import load_speech_dir

        sets["real speech dev set"] = [(c.audio, c.phones) for c in load_speech_dir(dev_dir)]
    lips = anim.topology.lip_vertices
    result = {"model_dir": str(model_dir), "sets": {}}
    for name, clips in sets.items():
        errs, pred_scores, reb_scores, solve_s, audio_s = [], [], [], 0.0, 0.0
        for i, (audio, phones) in enumerate(clips):
            a = anim.animate(audio)
            t0 = time.perf_counter()
            w, B = solver.weights(a)
            solve_s += time.perf_counter() - t0
            audio_s += audio.size / 16000
            rebuilt = a.template[None] + rebuild(w, B)
            errs.append(float(np.linalg.norm(rebuilt[:, lips] - a.vertices[:, lips], axis=-1).mean() * 1000))
            pred_scores.append(score_clip(str(i), lip_distance(a.vertices, a.inner_lip_pair) * 1000, phones))
            reb_scores.append(score_clip(str(i), lip_distance(rebuilt, a.inner_lip_pair) * 1000, phones))
        p, r = summarise(pred_scores), summarise(reb_scores)
        result["sets"][name] = {
            "clips": len(clips),
            "lip_vertex_error_mm": round(float(np.mean(errs)), 4),
            "closure_recall_predicted": p["closure_recall"],
            "closure_recall_rebuilt": r["closure_recall"],
            "open_vowel_rate_predicted": p["open_vowel_rate"],
            "open_vowel_rate_rebuilt": r["open_vowel_rate"],
            "solve_ms_per_audio_s": round(solve_s / audio_s * 1000, 3),
        }
        log(f"{name}: {result['sets'][name]}")
    # a long clip: 300 s of speech-like audio, solved in one call
    from benchmarks.speed import speechlike

    long = anim.animate(speechlike(300.0, sr=16000))
    t0 = time.perf_counter()
    solver.weights(long)
    result["solve_300s_s"] = round(time.perf_counter() - t0, 3)
    result["targets"] = {"closure_recall_within": 0.02, "solve_300s_s_under": 1.0}
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "arkit.json").write_text(json.dumps(result, indent=2) + "\n")
    (out_dir / "arkit.md").write_text(markdown(result))
    return result


def markdown(r: dict) -> str:
    lines = [
        "# ARKit-52 weights from the predicted motion",
        "",
        "The weights are solved per frame (bounded least squares on the lips, jaw and cheeks, smoothed in "
        "time; runtime/blendshapes.py); the motion rebuilt from them is compared with the predicted motion.",
        "",
        "| clips | n | lip vertex error (mm) | closure recall predicted / rebuilt | open-vowel rate predicted / "
        "rebuilt | solve ms per audio s |",
        "|---|---|---|---|---|---|",
    ]
    for name, s in r["sets"].items():
        lines.append(
            f"| {name} | {s['clips']} | {s['lip_vertex_error_mm']:.3f} | {s['closure_recall_predicted']:.3f} / "
            f"{s['closure_recall_rebuilt']:.3f} | {s['open_vowel_rate_predicted']:.3f} / "
            f"{s['open_vowel_rate_rebuilt']:.3f} | {s['solve_ms_per_audio_s']:.2f} |"
        )
    lines += ["", f"One 300 s clip (9000 frames) solves in {r['solve_300s_s']} s.", ""]
    return "\n".join(lines)
