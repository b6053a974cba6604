"""Where zero motion lies in a tracked video: the measurement behind tracking/lift.py's neutral level
(`python -m benchmarks.video_level [--speakers 8] [--seed 7717]`; writes
benchmarks/results/video_level_<seed>.json and .md).

A speaking video never shows the neutral face, so how much of the face's constant posture is motion has to
be estimated. For bench-enrol's fresh synthetic speakers (the same seed gives the same speakers), the joined
reference clip is rendered as a talking video (benchmarks.enrol._video_of) and tracked once by the
worker's tracker with the most closed frames as the neutral. Each rule then places the neutral face, the
worker's adaptation and export make a profile (enrolment.pipeline.adapt_and_export), and the held-out sentences
are animated by the runtime and scored as bench-enrol scores them. In process, no HTTP; synthetic data only.

Rules: the most closed frames (the tracker before 2026-12-17), the expression prior's level
(tracking.lift.neutral_at_prior_level), the generic style's level on the clip's speech, and half-way between
the last two (tracking.lift.blend_neutral_level, the worker's default). The tracked motion's own error is
reported for each, and with the true level put in (an oracle: the bound for the level alone).
"""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
MODEL = ROOT / "assets" / "default_model" / "export"
RUN = ROOT / "assets" / "default_model"
RULES = ("most closed frames", "prior", "generic style", "half-way (default)")


def _neutrals(vertices: np.ndarray, closed_neutral: np.ndarray, generic_motion: np.ndarray, basis) -> dict:
    from imitator.tracking.lift import LiftConfig, blend_neutral_level, neutral_at_prior_level

    prior = neutral_at_prior_level(vertices, closed_neutral.astype(np.float64), basis, LiftConfig().components)
    return {
        "most closed frames": closed_neutral,
        "prior": prior,
        "generic style": blend_neutral_level(vertices, prior, generic_motion, 1.0),
        "half-way (default)": blend_neutral_level(vertices, prior, generic_motion, LiftConfig().generic_level_share),
    }


def _motion_error(vertices, neutral, spk, utt) -> float:
    """The tracked motion on the speaker's own neutral against the true motion (bench-enrol's tracking floor)."""
    from imitator.face import mediapipe_mesh as mm
    from imitator.face.metrics import l2_lip_mm

    n = min(len(vertices), len(utt.vertices))
    return float(
        l2_lip_mm(vertices[:n] - neutral[None] + spk.template[None], utt.vertices[:n], mm.lip_contour_vertices())
    )


def run(
    speakers: int = 8,
    seed: int = 7717,
    refs: int = 4,
    held_out: int = 6,
    out_dir: Path = ROOT / "benchmarks" / "results",
    log=print,
) -> dict:
    from dataclasses import replace

    from benchmarks.enrol import _join, _video_of, make_speakers, score_in_process
    from imitator.enrolment.pipeline import EnrolmentClip, adapt_and_export
    from imitator.runtime.animator import Animator
    from imitator.tracking.lift import LiftConfig, load_basis
    from imitator.tracking.video import track_video

    t_start = time.time()
    basis = load_basis(MODEL)
    animator = Animator(MODEL, threads=1)
    rows = []
    for spk in make_speakers(speakers, refs, held_out, seed, log):
        joined = _join(spk.refs)
        clip = track_video(
            _video_of(spk, joined), basis=basis, lift_config=replace(LiftConfig(), neutral_level="closed")
        )
        gen = animator.animate(clip.audio)
        neutrals = _neutrals(clip.vertices, clip.template, gen.vertices - gen.template[None], basis)
        row = {"speaker": spk.id, "generic": score_in_process(animator, spk, None), "rules": {}}
        n = min(len(clip.vertices), len(joined.vertices))
        true_mean = (joined.vertices[:n] - spk.template[None]).mean(0)
        oracle = clip.vertices[:n].mean(0) - true_mean  # the neutral with the true mean motion
        row["tracked_with_true_level_mm"] = _motion_error(clip.vertices, oracle, spk, joined)
        for rule, neutral in neutrals.items():
            with tempfile.TemporaryDirectory(prefix="imitator-video-level-") as tmp:
                out = Path(tmp)
                adapt_and_export(
                    RUN,
                    MODEL,
                    [EnrolmentClip(clip.vertices, clip.audio, neutral.astype(np.float32))],
                    out,
                    lambda stage, frac: None,
                )
                s = score_in_process(animator, spk, out)
            s["tracked_motion_mm"] = _motion_error(clip.vertices, neutral, spk, joined)
            row["rules"][rule] = s
        rows.append(row)
        log(
            f"{spk.id}: generic {row['generic']['l2_lip_mm']:.3f} mm; "
            + ", ".join(f"{k} {v['l2_lip_mm']:.3f}" for k, v in row["rules"].items())
        )
    summary = {}
    for rule in RULES:
        prof = np.array([r["rules"][rule]["l2_lip_mm"] for r in rows])
        gen = np.array([r["generic"]["l2_lip_mm"] for r in rows])
        summary[rule] = {
            "l2_lip_mm": float(prof.mean()),
            "lipsync_mm": float(np.mean([r["rules"][rule]["lipsync_mm"] for r in rows])),
            "speakers_worse_than_generic": [r["speaker"] for r, p, g in zip(rows, prof, gen, strict=True) if p > g],
            "min_closure_recall": float(min(r["rules"][rule]["closure_recall"] for r in rows)),
            "tracked_motion_mm": float(np.mean([r["rules"][rule]["tracked_motion_mm"] for r in rows])),
        }
    result = {
        "seed": seed,
        "speakers": speakers,
        "rows": rows,
        "summary": summary,
        "generic": {
            "l2_lip_mm": float(np.mean([r["generic"]["l2_lip_mm"] for r in rows])),
            "lipsync_mm": float(np.mean([r["generic"]["lipsync_mm"] for r in rows])),
        },
        "tracked_with_true_level_mm": float(np.mean([r["tracked_with_true_level_mm"] for r in rows])),
        "seconds": round(time.time() - t_start, 1),
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / f"video_level_{seed}.json").write_text(json.dumps(result, indent=1))
    (out_dir / f"video_level_{seed}.md").write_text(markdown(result))
    return result


def markdown(r: dict) -> str:
    g = r["generic"]
    lines = [
        f"# The neutral level of a tracked video (seed {r['seed']}, {r['speakers']} synthetic speakers)",
        "",
        "bench-enrol's speakers; the joined 4-sentence clip as a talking video, tracked once; per rule the worker's "
        "adaptation, held-out sentences scored as bench-enrol scores them (L2 lip and lip-sync on the speaker's own "
        "neutral, closure recall on the face as served). In process; synthetic data only "
        "(`python -m benchmarks.video_level`).",
        "",
        "| neutral level | profile L2 lip / lip-sync mm | speakers worse than generic | min closure recall | "
        "tracked motion L2 lip mm |",
        "|---|---|---|---|---|",
        f"| generic style, no enrolment | {g['l2_lip_mm']:.3f} / {g['lipsync_mm']:.3f} | | | |",
    ]
    for rule, s in r["summary"].items():
        worse = s["speakers_worse_than_generic"]
        lines.append(
            f"| {rule} | {s['l2_lip_mm']:.3f} / {s['lipsync_mm']:.3f} | {len(worse)}"
            f"{' (' + ', '.join(worse) + ')' if worse else ''} | {s['min_closure_recall']:.2f} | "
            f"{s['tracked_motion_mm']:.3f} |"
        )
    lines += [
        "",
        f"With the true level put in (an oracle), the tracked motion's error would be "
        f"{r['tracked_with_true_level_mm']:.3f} mm: what is left is tracking.",
        "",
        "| speaker | generic | " + " | ".join(RULES) + " |",
        "|---|---|" + "---|" * len(RULES),
    ]
    for row in r["rows"]:
        lines.append(
            f"| {row['speaker']} | {row['generic']['l2_lip_mm']:.3f} | "
            + " | ".join(f"{row['rules'][k]['l2_lip_mm']:.3f}" for k in RULES)
            + " |"
        )
    lines += ["", f"{r['seconds']} s"]
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    from benchmarks.enrol import speaker_bench_args

    a = speaker_bench_args(__doc__.splitlines()[0], argv)
    r = run(a.speakers, a.seed, out_dir=a.out)
    print(markdown(r))


if __name__ == "__main__":
    main()
