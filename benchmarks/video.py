"""Video-enrolment benchmark (`python -m benchmarks video`): writes benchmarks/results/video.json and video.md.

Ground truth: harness/video_fixture.py renders the real astronaut photo (skimage) performing a test speaker's
sentences (the articulatory rig in that speaker's style, on the default template) with mild head motion,
h264 + aac, 30 fps, 512 px, muxed with the sentences' synthesised speech. A 20 s clip (sentences joined)
per test speaker (``speakers``: how many of the corpus's test speakers, default all four).

* tracking: correlation between the tracked and the known inner-lip gap (13-14) per frame (target >= 0.9),
  mediapipe ms per frame, flow ms per frame, vertex errors after pose removal, per axis. Two geometries:
  ``lifted`` (what the service runs when the model ships an expression basis: 2-D pose, optical flow,
  expression fit; tracking/lift.py) and ``mediapipe_3d`` (mediapipe's own 3-D landmarks, pose removed:
  the service's fallback, and the first version of this pipeline).
* profile (only with a trained run at --run, default assets/default_model): profiles adapted (model.adapt,
  default AdaptConfig) from the tracked clip (both geometries) and from the ground-truth mesh of the same
  20 s, scored on held-out sentences of the same speaker (re-animated the same way) with face/metrics.py
  l2_lip_mm and lipsync_mm (and closure recall against the sentences' pocketsphinx labels). Target: the
  video profile within 25 % of the ground-truth one.
  Predictions use each profile's own template (what the runtime serves) and, as a second row, the
  ground-truth template (motion style only). A diagnostic profile, ``true_motion_on_video_template``,
  adapts from the *true* motion placed on the video's neutral-face estimate: how far the template
  estimate alone keeps any motion tracker from the target.
* upload_to_ready_s for the first speaker's clip: the enrolment worker's own steps (imitator.enrolment:
  tracking, adapt + export of the profile, runtime smoke test when an exported model exists).

Without a trained run those fields say so; no numbers are made up.
"""

from __future__ import annotations

import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_RUN = ROOT / "assets" / "default_model"
CORPUS = ROOT / "data" / "corpus"


def _is_run(path: Path) -> bool:
    return (path / "config.json").exists() and ((path / "best.pt").exists() or (path / "last.pt").exists())


def _lip_corr(a: np.ndarray, b: np.ndarray) -> float:
    from imitator.face.topology import lip_distance

    n = min(len(a), len(b))
    return float(np.corrcoef(lip_distance(a[:n], (13, 14)), lip_distance(b[:n], (13, 14)))[0, 1])


def _profile_comparison(
    run: Path, clips: dict, truth, corpus: Path, speaker: str, used: list[str], n_eval: int, log, adapt_config=None
) -> dict:
    """clips: label -> (vertices, template) adapted with truth.audio; returns rows per template mode."""
    import torch

    from harness.video_fixture import corpus_truth
    from imitator.corpus import format as cf
    from imitator.face.metrics import closure_recall, l2_lip_mm, lipsync_mm
    from imitator.face.topology import default_topology
    from imitator.model.adapt import ReferenceClip, adapt_profile
    from imitator.model.predict import Predictor
    from imitator.runtime.profile import Profile

    topo = default_topology()
    names = [n for n in cf.sequence_names(corpus, speaker) if n not in used][:n_eval]
    evals = []
    for nm in names:
        t = corpus_truth(corpus, speaker=speaker, names=[nm])
        # the re-animation keeps the sentence's phone timing, so its pocketsphinx closure labels still apply
        labels = cf.read_sequence(corpus, speaker, nm, load_audio=False).closure_frames
        evals.append(
            cf.Sequence(
                speaker=speaker,
                name=nm,
                vertices=t.vertices,
                template=t.template,
                audio=t.audio,
                phones=np.zeros(0),
                phone_times=np.zeros((0, 2)),
                text="",
                closure_frames=labels,
            )
        )
    pred = Predictor(run)

    def score(style, tpl=None, w=None, b=None):
        l2, ls, cr = [], [], []
        for s in evals:
            p = pred.predict(s, style, w, b, template=tpl)
            l2.append(l2_lip_mm(p, s.vertices[: len(p)], topo.lip_vertices))
            ls.append(lipsync_mm(p, s.vertices[: len(p)], topo.lip_vertices))
            if s.closure_frames is not None and len(s.closure_frames):
                cr.append(closure_recall(p, s.closure_frames, topo.inner_lip_pair))
        return {
            "l2_lip_mm": float(np.mean(l2)),
            "lipsync_mm": float(np.mean(ls)),
            "closure_recall": float(np.nanmean(cr)) if cr else None,
        }

    rows, timings = {"own_template": {}, "gt_template": {}}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for label, (verts, tpl) in clips.items():
            n = min(len(verts), len(truth.audio) * 30 // 16000)
            t0 = time.perf_counter()
            prof = adapt_profile(
                run,
                [ReferenceClip(verts[:n], truth.audio[: n * 16000 // 30], tpl)],
                Path(tmp) / label,
                config=adapt_config,
            )
            timings[label] = time.perf_counter() - t0
            p = Profile.load(prof)
            style, own, w, b = torch.from_numpy(p.style), p.template, p.weight, p.bias
            rows["own_template"][label] = score(style, own, w, b)
            rows["gt_template"][label] = score(style, None, w, b)
            log(f"  profile from {label}: {rows['own_template'][label]} ({timings[label]:.1f} s)")
        generic = score(pred.mean_style())
    out = {"eval_sentences": names, "generic": generic, "adapt_s": timings}
    for tname, r in rows.items():
        gt = r["ground_truth"]
        out[tname] = {
            "rows": r,
            "ratio_over_ground_truth": {
                label: {m: r[label][m] / gt[m] for m in ("l2_lip_mm", "lipsync_mm")}
                for label in r
                if label != "ground_truth"
            },
        }
    return out


def _mean_or_none(values):
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def _tracking_metrics(tracked, truth, lips) -> dict:
    n = min(len(tracked.vertices), len(truth.vertices))
    err = np.linalg.norm(tracked.vertices[:n] - truth.vertices[:n], axis=-1) * 1000
    d_t = (tracked.vertices[:n] - tracked.template)[:, lips]
    d_g = (truth.vertices[:n] - truth.template)[:, lips]
    axes = {}
    for k, ax in enumerate("xyz"):
        x, y = d_g[..., k].ravel(), d_t[..., k].ravel()
        axes[ax] = {
            "error_mm": float(np.abs(x - y).mean() * 1000),
            "true_std_mm": float(x.std() * 1000),
            "slope": float(x @ y / max(x @ x, 1e-18)),
            "corr": float(np.corrcoef(x, y)[0, 1]),
        }
    corr = _lip_corr(tracked.vertices, truth.vertices)
    return {
        "lip_gap_correlation": corr,
        "meets_target": corr >= 0.9,
        "mediapipe_ms_per_frame": tracked.info["track_ms_per_frame"],
        "flow_ms_per_frame": tracked.info.get("flow_ms_per_frame", 0.0),
        "decode_ms_per_frame": tracked.info["decode_ms_per_frame"],
        "tracking_s": tracked.info["total_s"],
        "frames": int(len(tracked.vertices)),
        "geometry": tracked.info.get("geometry"),
        "mean_vertex_error_mm": float(err.mean()),
        "lip_vertex_error_mm": float(err[:, lips].mean()),
        "template_error_mm": float(np.linalg.norm(tracked.template - truth.template, axis=-1).mean() * 1000),
        "template_lip_error_mm": float(np.linalg.norm(tracked.template - truth.template, axis=-1)[lips].mean() * 1000),
        "lost_share": tracked.info["lost_share"],
        "ipd_ratio": tracked.info.get("ipd_ratio"),
        "lip_displacement_by_axis": axes,
        "lip_displacement_error_mm": float(np.linalg.norm(d_t - d_g, axis=-1).mean() * 1000),
    }


def _upload_to_ready(run: Path, video: bytes, log, adapt_config=None) -> dict:
    """The worker's steps in a fresh interpreter (cold imports of mediapipe and torch, as the worker
    process has them): tracking -> adapt + export -> smoke test (if an exported model exists)."""
    import subprocess
    import sys

    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "input.video"
        src.write_bytes(video)
        cfg = json.dumps(adapt_config.to_dict() if adapt_config else None)
        code = (
            "import json, sys; from pathlib import Path; from benchmarks.video import _worker_steps; "
            f"print('RESULT ' + json.dumps(_worker_steps(Path({str(run)!r}), Path({str(src)!r}), json.loads({cfg!r}))))"
        )
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=str(ROOT), timeout=1800)
        wall = time.perf_counter() - t0
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
    if r.returncode != 0 or not line:
        return {"available": False, "reason": f"worker steps failed: {r.stderr[-500:]}", "target_s": 30.0}
    res = json.loads(line[-1][7:])
    log(f"upload -> ready: {wall:.1f} s (process wall), {res['stages']}")
    return {
        "available": True,
        "seconds": wall,
        "target_s": 30.0,
        "meets_target": wall <= 30.0,
        **res,
        "note": "the enrolment worker's steps (enrolment.video.track_video_clip, enrolment.pipeline.adapt_and_export, "
        "smoke_test_profile) in a fresh Python process, wall clock including its imports; no HTTP upload / DB "
        "(milliseconds)",
    }


def _worker_steps(run: Path, src: Path, adapt_config: dict | None) -> dict:
    from imitator.enrolment import pipeline, video

    model_dir = _model_dir(run)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        stages = {}
        t0 = time.perf_counter()
        topo_dir = model_dir if model_dir is not None else run
        verts, audio, tpl = video.track_video_clip(src, topo_dir, lambda s, f: None)
        stages["tracking_s"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        out = tmp / "profile"
        out.mkdir()
        pipeline.adapt_and_export(
            run,
            model_dir or run,
            [pipeline.EnrolmentClip(verts, audio, tpl)],
            out,
            lambda s, f: None,
            adapt_config=adapt_config,
        )
        stages["adapt_export_s"] = time.perf_counter() - t1
        if model_dir is not None:
            t2 = time.perf_counter()
            pipeline.smoke_test_profile(model_dir, out, audio)
            stages["smoke_test_s"] = time.perf_counter() - t2
        stages["steps_total_s"] = time.perf_counter() - t0
    return {"stages": stages, "smoke_test": model_dir is not None}


def _test_speakers(corpus: Path) -> list[str]:
    from imitator.corpus import format as cf

    if not (corpus / "manifest.json").exists():
        return []
    return [s.id for s in cf.read_manifest(corpus).speakers_in("test")]


def _model_dir(run: Path) -> Path | None:
    return next((p for p in (run / "export", run) if (p / "metadata.json").exists()), None)


def run_benchmark(
    run: Path = DEFAULT_RUN,
    out_dir: Path = ROOT / "benchmarks" / "results",
    seconds: float = 20.0,
    corpus: Path = CORPUS,
    n_eval: int = 8,
    log=print,
    adapt_config=None,
    speakers: int = 4,
) -> dict:
    from harness.video_fixture import corpus_truth, make_fixture, tts_truth
    from imitator.face.topology import default_topology
    from imitator.tracking.lift import load_basis
    from imitator.tracking.video import track_video

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    run = Path(run)
    model_dir = _model_dir(run)
    basis = load_basis(model_dir) if model_dir is not None else None
    lips = default_topology().lip_vertices
    ids = _test_speakers(corpus)[: max(1, speakers)] or [None]
    trained = _is_run(run) and ids[0] is not None
    per_speaker, first_video, fixture = [], None, None
    for spk in ids:
        truth = corpus_truth(corpus, speaker=spk, seconds=seconds) if spk else tts_truth(seconds=seconds)
        t0 = time.perf_counter()
        video, _ = make_fixture(truth=truth)
        gen_s = time.perf_counter() - t0
        log(f"fixture {truth.source}: {len(truth.vertices) / 30:.1f} s, {len(video) / 1e6:.2f} MB in {gen_s:.1f} s")
        if first_video is None:
            first_video = video
            fixture = {
                "source": truth.source,
                "seconds": len(truth.vertices) / 30,
                "size_px": 512,
                "fps": 30,
                "codec": "h264+aac",
                "head_motion": True,
                "generation_s": gen_s,
                "bytes": len(video),
            }
        tracked = {"mediapipe_3d": track_video(video)}
        if basis is not None:
            tracked["lifted"] = track_video(video, basis=basis)
        tracking = {k: _tracking_metrics(c, truth, lips) for k, c in tracked.items()}
        for k, t in tracking.items():
            log(
                f"  tracking ({k}): lip-gap r {t['lip_gap_correlation']:.3f}, "
                f"lip error {t['lip_vertex_error_mm']:.2f} mm, motion error {t['lip_displacement_error_mm']:.2f} mm, "
                f"template lips {t['template_lip_error_mm']:.2f} mm"
            )
        row = {"speaker": spk, "source": truth.source, "tracking": tracking}
        if trained:
            used = truth.source.split("/", 1)[1].split("+")
            main = "lifted" if "lifted" in tracked else "mediapipe_3d"
            n = min(len(tracked[main].vertices), len(truth.vertices))
            clips = {
                "ground_truth": (truth.vertices, truth.template),
                **{f"video_{k}": (c.vertices, c.template) for k, c in tracked.items()},
                "true_motion_on_video_template": (
                    truth.vertices[:n] - truth.template + tracked[main].template,
                    tracked[main].template,
                ),
            }
            row["profile"] = _profile_comparison(run, clips, truth, corpus, spk, used, n_eval, log, adapt_config)
        per_speaker.append(row)

    if trained:
        labels = list(per_speaker[0]["profile"]["own_template"]["rows"])
        summary = {}
        for tname in ("own_template", "gt_template"):
            mean_rows = {
                lab: {
                    m: _mean_or_none([r["profile"][tname]["rows"][lab].get(m) for r in per_speaker])
                    for m in ("l2_lip_mm", "lipsync_mm", "closure_recall")
                }
                for lab in labels
            }
            ratios = {
                lab: {m: mean_rows[lab][m] / mean_rows["ground_truth"][m] for m in ("l2_lip_mm", "lipsync_mm")}
                for lab in labels
                if lab != "ground_truth"
            }
            summary[tname] = {"mean_rows": mean_rows, "ratio_of_means": ratios}
        main_label = "video_lifted" if basis is not None else "video_mediapipe_3d"
        r = summary["own_template"]["ratio_of_means"][main_label]
        profile = {
            "available": True,
            "run": str(run),
            "main": main_label,
            "speakers": len(per_speaker),
            "summary": summary,
            "within_25pct": bool(all(v <= 1.25 for v in r.values())),
            "within_25pct_per_speaker": [
                bool(
                    all(v <= 1.25 for v in p["profile"]["own_template"]["ratio_over_ground_truth"][main_label].values())
                )
                for p in per_speaker
            ],
        }
        ready = _upload_to_ready(run, first_video, log, adapt_config)
        if adapt_config is not None:
            profile["adapt_config"] = ready["adapt_config"] = adapt_config.to_dict()
    else:
        why = (
            f"no trained run at {run} (config.json + best.pt); train one and rerun "
            "`python -m benchmarks video --run RUN`"
            if not _is_run(run)
            else "no corpus with a test speaker for held-out sentences"
        )
        profile = {"available": False, "reason": why}
        ready = {"available": False, "reason": why, "target_s": 30.0}
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    first = per_speaker[0]["tracking"]
    res = {
        "fixture": fixture,
        "tracking": first.get("lifted", first["mediapipe_3d"]),
        "tracking_target": 0.9,
        "per_speaker": per_speaker,
        "profile": profile,
        "upload_to_ready": ready,
        "expression_basis": None if basis is None else {"components": int(len(basis.std)), "source": basis.source},
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "loadavg_1m": load[0] if load else None,
            "note": "timings on a shared machine are upper bounds when loadavg_1m exceeds the core count",
        },
        "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    (out_dir / "video.json").write_text(json.dumps(res, indent=2))
    (out_dir / "video.md").write_text(_markdown(res))
    return res


def _markdown(r: dict) -> str:
    p, u, f = r["profile"], r["upload_to_ready"], r["fixture"]
    lines = [
        "# Video enrolment benchmark",
        "",
        f"Synthetic fixture: the astronaut photo warped by the rig's known motion, {f['seconds']:.1f} s per test "
        f"speaker, {f['size_px']} px, {f['fps']} fps, {f['codec']}, mild head motion. Machine: "
        f"{r['machine']['cpus']} CPUs, load {r['machine']['loadavg_1m']}. The fixture is a 2-D warp: depth is not "
        "visible in it, and its motion is the same rig family the expression basis was learned from.",
        "",
        "| speaker | geometry | lip-gap r | lip error mm | motion error mm | template lips mm | x slope | y slope | z "
        "slope | mediapipe ms/f | flow ms/f |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in r["per_speaker"]:
        for g, t in row["tracking"].items():
            a = t["lip_displacement_by_axis"]
            lines.append(
                f"| {row['speaker']} | {g} | {t['lip_gap_correlation']:.3f} | {t['lip_vertex_error_mm']:.2f} | "
                f"{t['lip_displacement_error_mm']:.2f} | {t['template_lip_error_mm']:.2f} | {a['x']['slope']:.2f} | "
                f"{a['y']['slope']:.2f} | {a['z']['slope']:.2f} | {t['mediapipe_ms_per_frame']:.1f} | "
                f"{t['flow_ms_per_frame']:.1f} |"
            )
    lines += ["", "Slopes: tracked lip displacement regressed on the true one, per axis (1 = full motion seen).", ""]
    if p.get("available"):
        for tname, title in (
            ("own_template", "each profile's own template (what the service serves)"),
            ("gt_template", "the true template (motion style only)"),
        ):
            s = p["summary"][tname]
            n_sent = len(r["per_speaker"][0]["profile"]["eval_sentences"])
            lines += [
                f"Profiles, predictions on {title}; mean over {p['speakers']} speakers, {n_sent} held-out "
                "sentences each:",
                "",
                "| profile learned from | l2_lip_mm | lipsync_mm | ratio to ground truth (l2 / lipsync) | closure "
                "recall |",
                "|---|---|---|---|---|",
            ]
            for lab, m in s["mean_rows"].items():
                ratio = s["ratio_of_means"].get(lab)
                rt = f"{ratio['l2_lip_mm']:.2f} / {ratio['lipsync_mm']:.2f}" if ratio else "1"
                cr = f"{m['closure_recall']:.2f}" if m.get("closure_recall") is not None else "-"
                lines.append(f"| {lab} | {m['l2_lip_mm']:.3f} | {m['lipsync_mm']:.3f} | {rt} | {cr} |")
            if tname == "gt_template":  # the generic style is scored on the true template
                g = [row["profile"]["generic"] for row in r["per_speaker"]]
                gcr = _mean_or_none([x.get("closure_recall") for x in g])
                lines.append(
                    f"| generic style (no enrolment) | {np.mean([x['l2_lip_mm'] for x in g]):.3f} | "
                    f"{np.mean([x['lipsync_mm'] for x in g]):.3f} | | "
                    f"{'-' if gcr is None else f'{gcr:.2f}'} |"
                )
            lines.append("")
        per = ", ".join(
            f"{row['speaker']}: "
            + " / ".join(
                f"{v:.2f}" for v in row["profile"]["own_template"]["ratio_over_ground_truth"][p["main"]].values()
            )
            for row in r["per_speaker"]
        )
        lines += [
            f"Target (the {p['main']} profile within 25 % of the ground-truth one, own template, mean over "
            f"speakers): **{'met' if p['within_25pct'] else 'not met'}**. Per speaker (l2 / lipsync ratio): {per}.",
            "",
        ]
    else:
        lines += [f"Profile comparison: not measured ({p['reason']}).", ""]
    if u.get("available"):
        lines += [
            f"Upload to ready profile ({f['seconds']:.0f} s clip): {u['seconds']:.1f} s (target <= 30 s) {u['stages']}",
            "",
        ]
    else:
        lines += [f"Upload to ready profile: not measured ({u['reason']}).", ""]
    return "\n".join(lines)
