"""Video-enrolment benchmark (`imitator bench-video`): writes benchmarks/results/video.json and video.md.

Ground truth: tracking/fixture.py renders the real astronaut photo (skimage) performing a test speaker's
sentences (the articulatory rig in that speaker's style, on the default template) with mild head motion,
h264 + aac, 30 fps, 512 px, muxed with the sentences' synthesised speech. A 20 s clip (sentences joined).

* tracking: correlation between the tracked and the known inner-lip gap (13-14) per frame (target >= 0.9),
  mediapipe ms per frame, decode ms per frame, vertex errors after pose removal.
* profile (only with a trained run at --run, default assets/default_model): adapt a profile from the
  tracked video clip and one from the ground-truth mesh sequence of the same 20 s (model.adapt, default
  AdaptConfig); score both on held-out sentences of the same speaker (re-animated the same way) with
  face/metrics.py l2_lip_mm and lipsync_mm (target: the video profile within 25 % of the ground-truth
  one). Predictions use each profile's own template (what the runtime serves) and, as a second row,
  the ground-truth template (motion style only).
  A third profile, `video_flat_depth`, is adapted from the tracked clip with its depth (z) motion removed
  (the fixture cannot show depth), as a diagnostic.
* upload_to_ready_s for the 20 s clip: the enrolment worker's own steps (service.worker: tracking, adapt
  + export of the profile, runtime smoke test when an exported model exists), on this machine.

Without a trained run those fields say so; no numbers are made up.
"""
from __future__ import annotations

import json
import os
import platform
import tempfile
import time
from pathlib import Path
from typing import Optional

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
DEFAULT_RUN = ROOT / "assets" / "default_model"
CORPUS = ROOT / "data" / "corpus"


def _test_speaker(corpus: Path) -> Optional[str]:
    from corpus import format as cf
    if not (corpus / "manifest.json").exists():
        return None
    test = cf.read_manifest(corpus).speakers_in("test")
    return test[0].id if test else None


def _is_run(path: Path) -> bool:
    return (path / "config.json").exists() and ((path / "best.pt").exists() or (path / "last.pt").exists())


def _lip_corr(a: np.ndarray, b: np.ndarray) -> float:
    from face.topology import lip_distance
    n = min(len(a), len(b))
    return float(np.corrcoef(lip_distance(a[:n], (13, 14)), lip_distance(b[:n], (13, 14)))[0, 1])


def _profile_comparison(run: Path, tracked, truth, corpus: Path, speaker: str, used: list[str],
                        n_eval: int, log, adapt_config=None) -> dict:
    import torch

    from corpus import format as cf
    from face.topology import default_topology
    from model.adapt import ReferenceClip, adapt_profile
    from model.evaluate import _Predictor, _Seq
    from face.metrics import l2_lip_mm, lipsync_mm
    from tracking.fixture import corpus_truth

    topo = default_topology()
    names = [n for n in cf.sequence_names(corpus, speaker) if n not in used][:n_eval]
    evals = []
    for nm in names:
        t = corpus_truth(corpus, speaker=speaker, names=[nm])
        evals.append(_Seq(speaker, nm, t.vertices, t.template, t.audio, None, np.zeros(0), np.zeros((0, 2))))
    pred = _Predictor(run)
    rows, timings = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        flat = tracked.vertices.copy()
        flat[..., 2] = tracked.template[None, :, 2]   # depth motion dropped (not visible in a 2D-warped fixture)
        for label, clip in (("video", ReferenceClip(tracked.vertices, tracked.audio, tracked.template)),
                            ("ground_truth", ReferenceClip(truth.vertices, truth.audio, truth.template)),
                            ("video_flat_depth", ReferenceClip(flat, tracked.audio, tracked.template))):
            t0 = time.perf_counter()
            prof = adapt_profile(run, [clip], Path(tmp) / label, config=adapt_config)
            timings[label] = time.perf_counter() - t0
            style = torch.from_numpy(np.load(prof / "style.npy"))
            tpl = np.load(prof / "template.npy")
            with np.load(prof / "basis.npz") as z:
                w, b = z["weight"], z["bias"]
            for tname, use_own in (("own_template", True), ("gt_template", False)):
                l2, ls = [], []
                for s in evals:
                    s2 = _Seq(s.speaker, s.name, s.vertices, tpl if use_own else s.template, s.audio, None,
                              s.phones, s.phone_times)
                    p = pred.predict(s2, style, w, b)
                    l2.append(l2_lip_mm(p, s.vertices[: len(p)], topo.lip_vertices))
                    ls.append(lipsync_mm(p, s.vertices[: len(p)], topo.lip_vertices))
                rows.setdefault(tname, {})[label] = {"l2_lip_mm": float(np.mean(l2)), "lipsync_mm": float(np.mean(ls))}
            log(f"profile from {label}: {rows['own_template'][label]} ({timings[label]:.1f} s)")
        generic = pred.md.style(torch.full((pred.md.n_styles,), 1.0 / pred.md.n_styles))
        l2, ls = [], []
        for s in evals:
            p = pred.predict(s, generic)
            l2.append(l2_lip_mm(p, s.vertices[: len(p)], topo.lip_vertices))
            ls.append(lipsync_mm(p, s.vertices[: len(p)], topo.lip_vertices))
        generic_row = {"l2_lip_mm": float(np.mean(l2)), "lipsync_mm": float(np.mean(ls))}
    out = {"available": True, "run": str(run), "eval_sentences": names, "generic": generic_row, "adapt_s": timings}
    for tname, r in rows.items():
        ratio = {m: r["video"][m] / r["ground_truth"][m] for m in ("l2_lip_mm", "lipsync_mm")}
        ratio_flat = {m: r["video_flat_depth"][m] / r["ground_truth"][m] for m in ("l2_lip_mm", "lipsync_mm")}
        out[tname] = {**r, "ratio_video_over_gt": ratio, "ratio_video_flat_depth_over_gt": ratio_flat,
                      "within_25pct": bool(all(v <= 1.25 for v in ratio.values()))}
    return out


def _upload_to_ready(run: Path, video: bytes, log, adapt_config=None) -> dict:
    """The worker's steps in a fresh interpreter (cold imports of mediapipe and torch, as the worker
    process has them): tracking -> adapt + export -> smoke test (if an exported model exists)."""
    import subprocess
    import sys
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "input.video"
        src.write_bytes(video)
        cfg = json.dumps(adapt_config.to_dict() if adapt_config else None)
        code = ("import json, sys; from pathlib import Path; from benchmarks.video import _worker_steps; "
                f"print('RESULT ' + json.dumps(_worker_steps(Path({str(run)!r}), Path({str(src)!r}), json.loads({cfg!r}))))")
        t0 = time.perf_counter()
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=str(ROOT), timeout=1800)
        wall = time.perf_counter() - t0
    line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT ")]
    if r.returncode != 0 or not line:
        return {"available": False, "reason": f"worker steps failed: {r.stderr[-500:]}", "target_s": 30.0}
    res = json.loads(line[-1][7:])
    log(f"upload -> ready: {wall:.1f} s (process wall), {res['stages']}")
    return {"available": True, "seconds": wall, "target_s": 30.0, "meets_target": wall <= 30.0, **res,
            "note": "the enrolment worker's steps (service.worker._track_video, adapt_and_export, _smoke_test) in a "
                    "fresh Python process, wall clock including its imports; no HTTP upload / DB (milliseconds)"}


def _worker_steps(run: Path, src: Path, adapt_config: dict | None) -> dict:
    from service import worker
    model_dir = next((p for p in (run / "export", run) if (p / "metadata.json").exists()), None)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        stages = {}
        t0 = time.perf_counter()
        topo_dir = model_dir if model_dir is not None else run
        verts, audio, tpl = worker._track_video(src, topo_dir, lambda s, f: None)
        stages["tracking_s"] = time.perf_counter() - t0
        t1 = time.perf_counter()
        out = tmp / "profile"
        out.mkdir()
        worker.adapt_and_export(run, model_dir or run, verts, audio, tpl, out, lambda s, f: None,
                                adapt_config=adapt_config)
        stages["adapt_export_s"] = time.perf_counter() - t1
        if model_dir is not None:
            t2 = time.perf_counter()
            worker._smoke_test(model_dir, out, audio)
            stages["smoke_test_s"] = time.perf_counter() - t2
        stages["steps_total_s"] = time.perf_counter() - t0
    return {"stages": stages, "smoke_test": model_dir is not None}


def run_benchmark(run: Path = DEFAULT_RUN, out_dir: Path = ROOT / "benchmarks" / "results", seconds: float = 20.0,
                  corpus: Path = CORPUS, n_eval: int = 8, log=print, adapt_config=None) -> dict:
    from tracking.fixture import corpus_truth, make_fixture, tts_truth
    from tracking.video import track_video

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    speaker = _test_speaker(corpus)
    truth = corpus_truth(corpus, speaker=speaker, seconds=seconds) if speaker else tts_truth(seconds=seconds)
    t0 = time.perf_counter()
    video, _ = make_fixture(truth=truth)
    gen_s = time.perf_counter() - t0
    log(f"fixture {truth.source}: {len(truth.vertices) / 30:.1f} s, {len(video) / 1e6:.2f} MB in {gen_s:.1f} s")
    t0 = time.perf_counter()
    tracked = track_video(video)
    track_s = time.perf_counter() - t0
    n = min(len(tracked.vertices), len(truth.vertices))
    err = np.linalg.norm(tracked.vertices[:n] - truth.vertices[:n], axis=-1) * 1000
    from face.topology import default_topology
    lips = default_topology().lip_vertices
    corr = _lip_corr(tracked.vertices, truth.vertices)
    d_t = (tracked.vertices[:n] - tracked.template)[:, lips]
    d_g = (truth.vertices[:n] - truth.template)[:, lips]
    axes = {}
    for k, ax in enumerate("xyz"):
        x, y = d_g[..., k].ravel(), d_t[..., k].ravel()
        axes[ax] = {"error_mm": float(np.abs(x - y).mean() * 1000), "true_std_mm": float(x.std() * 1000),
                    "slope": float(x @ y / max(x @ x, 1e-18)), "corr": float(np.corrcoef(x, y)[0, 1])}
    tracking = {"lip_gap_correlation": corr, "target": 0.9, "meets_target": corr >= 0.9,
                "mediapipe_ms_per_frame": tracked.info["track_ms_per_frame"],
                "decode_ms_per_frame": tracked.info["decode_ms_per_frame"],
                "tracking_s": track_s, "frames": int(len(tracked.vertices)),
                "mean_vertex_error_mm": float(err.mean()), "lip_vertex_error_mm": float(err[:, lips].mean()),
                "template_error_mm": float(np.linalg.norm(tracked.template - truth.template, axis=-1).mean() * 1000),
                "lost_share": tracked.info["lost_share"], "metric_scale": tracked.info["metric_scale"],
                "ipd_ratio": tracked.info.get("ipd_ratio"),
                "lip_displacement_by_axis": axes,
                "lip_displacement_error_mm": float(np.linalg.norm(d_t - d_g, axis=-1).mean() * 1000)}
    log(f"tracking: lip-gap r = {corr:.3f}, mediapipe {tracking['mediapipe_ms_per_frame']:.1f} ms/frame")
    run = Path(run)
    if _is_run(run) and speaker:
        used = truth.source.split("/", 1)[1].split("+")
        profile = _profile_comparison(run, tracked, truth, corpus, speaker, used, n_eval, log, adapt_config)
        ready = _upload_to_ready(run, video, log, adapt_config)
        if adapt_config is not None:
            profile["adapt_config"] = ready["adapt_config"] = adapt_config.to_dict()
    else:
        why = (f"no trained run at {run} (config.json + best.pt); train one and rerun `imitator bench-video --run RUN`"
               if not _is_run(run) else "no corpus with a test speaker for held-out sentences")
        profile = {"available": False, "reason": why}
        ready = {"available": False, "reason": why, "target_s": 30.0}
    load = os.getloadavg() if hasattr(os, "getloadavg") else None
    res = {"fixture": {"source": truth.source, "seconds": len(truth.vertices) / 30, "size_px": 512, "fps": 30,
                       "codec": "h264+aac", "head_motion": True, "generation_s": gen_s, "bytes": len(video)},
           "tracking": tracking, "profile": profile, "upload_to_ready": ready,
           "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "loadavg_1m": load[0] if load else None,
                       "note": "timings on a shared machine are upper bounds when loadavg_1m exceeds the core count"},
           "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    (out_dir / "video.json").write_text(json.dumps(res, indent=2))
    (out_dir / "video.md").write_text(_markdown(res))
    return res


def _markdown(r: dict) -> str:
    t, p, u, f = r["tracking"], r["profile"], r["upload_to_ready"], r["fixture"]
    lines = ["# Video enrolment benchmark", "",
             f"Fixture: `{f['source']}`, {f['seconds']:.1f} s, {f['size_px']} px, {f['fps']} fps, {f['codec']}, "
             f"mild head motion (generated in {f['generation_s']:.1f} s). Machine: {r['machine']['cpus']} CPUs, "
             f"load {r['machine']['loadavg_1m']}.", "",
             "| tracking | value | target |", "|---|---|---|",
             f"| inner-lip gap correlation (tracked vs known) | {t['lip_gap_correlation']:.3f} | >= 0.9 |",
             f"| mediapipe per frame | {t['mediapipe_ms_per_frame']:.1f} ms | |",
             f"| decode per frame | {t['decode_ms_per_frame']:.1f} ms | |",
             f"| tracking total ({t['frames']} frames) | {t['tracking_s']:.1f} s | |",
             f"| mean vertex error after pose removal | {t['mean_vertex_error_mm']:.2f} mm | |",
             f"| lip vertex error | {t['lip_vertex_error_mm']:.2f} mm | |",
             f"| neutral template error | {t['template_error_mm']:.2f} mm | |",
             f"| lip displacement error (motion only) | {t['lip_displacement_error_mm']:.2f} mm | |", "",
             "Lip displacement (frame minus template) tracked vs true, per axis: " + ", ".join(
                 f"{a}: error {v['error_mm']:.2f} mm, true std {v['true_std_mm']:.2f} mm, slope {v['slope']:.2f}, "
                 f"r {v['corr']:.2f}" for a, v in t["lip_displacement_by_axis"].items()) +
             ". The fixture is a 2D warp of a photo, so depth (z: protrusion) is not visible in it; mediapipe's z "
             "there is its learned prior.", ""]
    if p.get("available"):
        lines += ["| profile learned from | l2_lip_mm | lipsync_mm |", "|---|---|---|"]
        for tname in ("own_template", "gt_template"):
            for label in ("video", "video_flat_depth", "ground_truth"):
                row = p[tname][label]
                lines.append(f"| {label} ({tname}) | {row['l2_lip_mm']:.3f} | {row['lipsync_mm']:.3f} |")
        lines.append(f"| generic style | {p['generic']['l2_lip_mm']:.3f} | {p['generic']['lipsync_mm']:.3f} |")
        lines += ["", f"Video within 25 % of ground truth (own template): {p['own_template']['within_25pct']} "
                      f"(ratios {p['own_template']['ratio_video_over_gt']})", ""]
    else:
        lines += [f"Profile comparison: not measured ({p['reason']}).", ""]
    if u.get("available"):
        lines += [f"Upload to ready profile (20 s clip): {u['seconds']:.1f} s (target <= 30 s) {u['stages']}", ""]
    else:
        lines += [f"Upload to ready profile: not measured ({u['reason']}).", ""]
    return "\n".join(lines)
