"""Enrolment benchmark (`python -m benchmarks enrol`): personalisation as a user gets it, through the real HTTP
service. Writes benchmarks/results/enrol.json and enrol.md.

Speakers: fresh synthetic speakers made here (their own seed, not the corpus's): a speaking style and an
identity (face shape) drawn as `imitator synth` draws them, speaking sentences the training corpus never
had, with voices of several synthesiser families: festival (the family no training speaker uses), espeak
and flite voices of the validation split, and held-out Kokoro neural voices (not used for training). The
ground-truth motion is the articulatory rig driven by the synthesiser's exact phone timings. One more
speaker has a **smiling identity**: the same kind of motion on a neutral whose lips stay ~9 mm apart, so
the reference mesh never closes at m/b/p (what a tracker gives for a person who smiles as they talk).

Per speaker: `refs` sentences enrol a profile (POST /v1/profiles/{id}/enrolment), once as separate
clips and once as one concatenated clip (the service splits it at its pauses); `held_out` other
sentences are animated (POST /v1/animations, NPZ) with the default generic style and with each
profile, and scored against the ground truth, each prediction against its own template (the motion,
not the face shape): L2 lip and lip-sync error (face/metrics.py), closure recall at the synthesiser's
own M/B/P phones (face/lip_phones.py, the real-speech definitions), and upload-to-ready time.

Everything here is synthetic (TTS audio, rig motion): it measures how well adaptation recovers a rig
speaker's style, not real faces.
"""

from __future__ import annotations

import io
import json
import os
import platform
import secrets
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
TARGETS = {"l2_lip_cut_min": 0.30, "lipsync_cut_min": 0.30, "closure_recall_min": 0.90, "upload_to_ready_s_max": 30.0}
# (family, voice): festival is the family no training speaker uses; espeak/flite voices are the corpus's
# validation voices; the Kokoro voices are its held-out (validation) voices.
VOICES = [
    ("festival", "kal_diphone"),
    ("kokoro", "af_nicole"),
    ("espeak", "en-us+m7"),
    ("festival", "cmu_us_slt_arctic_hts"),
    ("kokoro", "am_puck"),
    ("flite", "kal16"),
    ("kokoro", "bf_lily"),
    ("festival", "kal_diphone"),
]
SMILE_JAW, SMILE_GAIN = 0.5, 0.6


@dataclass
class Utt:
    vertices: np.ndarray  # (T,V,3) ground truth on the speaker's neutral
    audio: np.ndarray  # 16 kHz
    phones: list  # [(ARPAbet, start_s, end_s)]


@dataclass
class Speaker:
    id: str
    voice: str
    template: np.ndarray
    refs: list[Utt]
    held_out: list[Utt]
    smiling: bool = False
    motion_template: np.ndarray | None = None  # the closed-lip neutral the rig motion was made on
    info: dict = field(default_factory=dict)


def make_speakers(n: int, refs: int, held_out: int, seed: int, log: Callable[[str], None]) -> list[Speaker]:
    from imitator.corpus.sentences import generate_sentences
    from imitator.corpus.style import animate, identity_template, sample_identity, sample_style
    from imitator.corpus.tts.synthesize import synthesize
    from imitator.corpus.tts.voice import Voice
    from imitator.face.rig import CONTROL_INDEX, CONTROLS, Rig
    from imitator.face.topology import default_topology

    topo = default_topology()
    voices = VOICES
    per = refs + held_out
    # sentences of their own seed; the corpus's seed-0 sentences are for training
    sentences = generate_sentences(n * per, seed=seed)
    rng = np.random.default_rng(seed)
    speakers = []
    for i in range(n):
        fam, name = voices[i % len(voices)]
        smiling = i == n - 1  # the last speaker: a neutral whose lips never meet
        style, ident = sample_style(rng), sample_identity(rng)
        tpl = identity_template(topo.template, ident)
        rig = Rig(tpl)
        shown_tpl = tpl
        if smiling:
            c = np.zeros(len(CONTROLS))
            c[CONTROL_INDEX["jaw"]] = SMILE_JAW
            c[CONTROL_INDEX["smile_l"]] = c[CONTROL_INDEX["smile_r"]] = SMILE_GAIN
            shown_tpl = rig.deform(c[None])[0].astype(np.float32)
        voice = Voice(fam, name)
        utts = []
        t0 = time.time()
        for j in range(per):
            u = synthesize(sentences[i * per + j], voice)
            T = int(round(u.duration * 30))
            verts = animate(rig, tpl, u.phones, u.phone_times, T, 30, style)
            verts = verts - tpl[None] + shown_tpl[None]  # smiling: the motion on the parted neutral
            utts.append(
                Utt(
                    verts.astype(np.float32),
                    u.audio.astype(np.float32),
                    [(p, float(a), float(b)) for p, (a, b) in zip(u.phones, u.phone_times, strict=True)],
                )
            )
        sid = f"enrol{i:02d}_{fam}" + ("_smiling" if smiling else "")
        speakers.append(
            Speaker(
                sid,
                voice.id,
                shown_tpl,
                utts[:refs],
                utts[refs:],
                smiling,
                tpl,
                {"ref_seconds": round(sum(len(u.audio) for u in utts[:refs]) / 16000, 2)},
            )
        )
        log(f"{sid}: {voice.id}, {per} sentences in {time.time() - t0:.1f} s")
    return speakers


# ------------------------------------------------------------------ service client


def _npz(vertices: np.ndarray, template: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.savez_compressed(buf, vertices=vertices.astype(np.float32), template=template.astype(np.float32), fps=30)
    return buf.getvalue()


def _wav(x: np.ndarray) -> bytes:
    import soundfile as sf

    buf = io.BytesIO()
    sf.write(buf, x, 16000, format="WAV", subtype="PCM_16")
    return buf.getvalue()


def _join(utts: list[Utt]) -> Utt:
    """One clip of several sentences: vertices and audio end to end, each sentence trimmed to its frames."""
    verts, audio = [], []
    for u in utts:
        n = round(len(u.vertices) / 30 * 16000)
        a = np.zeros(n, np.float32)
        a[: min(n, len(u.audio))] = u.audio[:n]
        verts.append(u.vertices)
        audio.append(a)
    return Utt(np.concatenate(verts), np.concatenate(audio), [])


class Client:
    def __init__(self, base: str, key: str):
        import httpx

        self.http = httpx.Client(base_url=base, timeout=300, headers={"Authorization": f"Bearer {key}"})

    def enrol(
        self,
        name: str,
        clips: list[tuple[np.ndarray, np.ndarray, np.ndarray]] | None = None,
        videos: list[bytes] | None = None,
        neutral_seconds: float = 0.0,
    ) -> dict:
        pid = self.http.post("/v1/profiles", json={"name": name}).raise_for_status().json()["id"]
        if videos is not None:
            files = [("clip", (f"v{i}.mp4", v, "video/mp4")) for i, v in enumerate(videos)]
        else:
            files = [("clip", (f"c{i}.npz", _npz(v, t))) for i, (v, _, t) in enumerate(clips)]
            files += [("audio", (f"a{i}.wav", _wav(a))) for i, (_, a, _) in enumerate(clips)]
        t0 = time.perf_counter()
        data = {"neutral_seconds": str(neutral_seconds)} if neutral_seconds else None
        r = self.http.post(f"/v1/profiles/{pid}/enrolment", files=files, data=data)
        if r.status_code != 202:
            raise RuntimeError(f"enrolment refused: {r.status_code} {r.text[:300]}")
        job_id = r.json()["job_id"]
        while True:
            j = self.http.get(f"/v1/jobs/{job_id}").json()
            if j["status"] in ("succeeded", "failed"):
                break
            time.sleep(0.2)
        ready_s = time.perf_counter() - t0
        if j["status"] != "succeeded":
            raise RuntimeError(f"enrolment failed: {j.get('error')}")
        return {"profile_id": pid, "upload_to_ready_s": round(ready_s, 2), "result": j.get("result")}

    def animate(self, audio: np.ndarray, profile_id: str | None) -> tuple[np.ndarray, np.ndarray]:
        data = {"format": "npz"} | ({"profile_id": profile_id} if profile_id else {})
        r = self.http.post("/v1/animations", files={"audio": ("s.wav", _wav(audio))}, data=data)
        if r.status_code != 201:
            raise RuntimeError(f"animation refused: {r.status_code} {r.text[:300]}")
        z = np.load(io.BytesIO(self.http.get(r.json()["urls"]["npz"]).raise_for_status().content))
        return z["vertices"], z["template"]


HOLD_SECONDS = 1.0


def _video_of(spk: Speaker, clip: Utt, hold_seconds: float = 0.0) -> bytes:
    """The joined reference clip as a talking video: the real astronaut photo (tests/support/video_fixture)
    warped by this speaker's motion, h264 + aac. The photo's face is the default template's, so the motion is
    moved onto it; the smiling speaker keeps its parted lips (its neutral's offset rides along).
    ``hold_seconds``: the video first shows the speaker's neutral face that long, in silence (a neutral hold;
    the smiling speaker's holds its parted lips)."""
    from harness.video_fixture import Truth, make_fixture
    from imitator.face.topology import default_topology

    base = default_topology().template
    vertices, audio = clip.vertices, clip.audio
    hold = int(round(hold_seconds * 30))
    if hold:
        vertices = np.concatenate([np.repeat(spk.template[None], hold, 0), vertices])
        audio = np.concatenate([np.zeros(hold * 16000 // 30, np.float32), audio])
    truth = Truth(
        vertices=(vertices - spk.motion_template[None] + base[None]).astype(np.float32),
        audio=audio,
        template=base,
        text="",
        source=spk.id,
    )
    data, _ = make_fixture(truth=truth)
    return data


def tracking_floor(
    spk: Speaker, video: bytes, joined: Utt, model_dir: Path | None, neutral_seconds: float = 0.0
) -> dict:
    """The tracked motion itself against the true motion (L2 lip, lip-sync; each on its own neutral): the worker's
    tracking (enrolment.video.track_video_clip) run again here, since the service does not return the tracked mesh.
    A profile learned from the video reproduces what the tracker saw, so its error lands near this one."""
    from imitator.enrolment.video import track_video_clip
    from imitator.face import mediapipe_mesh as mm
    from imitator.face.metrics import l2_lip_mm, lipsync_mm

    lip = mm.lip_contour_vertices()
    with tempfile.TemporaryDirectory(prefix="imitator-bench-track-") as tmp:
        path = Path(tmp) / "clip.mp4"
        path.write_bytes(video)
        verts, _, tpl = track_video_clip(
            path,
            Path(model_dir or ROOT / "assets" / "default_model" / "export"),
            lambda stage, frac: None,
            neutral_seconds=neutral_seconds,
        )
    n = min(len(verts), len(joined.vertices))
    tracked = verts[:n] - tpl[None] + spk.template[None]
    truth = joined.vertices[:n]  # the motion on the speaker's own (shown) neutral
    return {"l2_lip_mm": float(l2_lip_mm(tracked, truth, lip)), "lipsync_mm": float(lipsync_mm(tracked, truth, lip))}


def score(client: Client, spk: Speaker, profile_id: str | None) -> dict:
    return score_predictions(spk, lambda audio: client.animate(audio, profile_id))


def score_in_process(animator, spk: Speaker, profile_dir: Path | None) -> dict:
    """As score, with a runtime Animator in this process instead of the HTTP service."""

    def predict(audio):
        a = animator.animate(audio, profile_dir)
        return a.vertices, a.template

    return score_predictions(spk, predict)


def score_predictions(spk: Speaker, predict: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]]) -> dict:
    """Held-out sentences: predict(audio) -> (vertices, template) scored against the ground truth."""
    from imitator.face import mediapipe_mesh as mm
    from imitator.face.lip_phones import score_clip, summarise
    from imitator.face.metrics import l2_lip_mm, lipsync_mm
    from imitator.face.topology import lip_distance

    lip = mm.lip_contour_vertices()
    l2, ls, clip_scores = [], [], []
    for k, u in enumerate(spk.held_out):
        pred, tpl = predict(u.audio)
        n = min(len(pred), len(u.vertices))
        # each against its own template: the prediction's motion on the speaker's neutral
        moved = pred[:n] - tpl[None] + spk.template[None]
        l2.append(l2_lip_mm(moved, u.vertices[:n], lip))
        ls.append(lipsync_mm(moved, u.vertices[:n], lip))
        # closures are judged on the face the user sees: the prediction as served
        clip_scores.append(score_clip(f"{spk.id}/{k}", lip_distance(pred, mm.INNER_LIP_PAIR) * 1000, u.phones))
    s = summarise(clip_scores)
    return {
        "l2_lip_mm": float(np.mean(l2)),
        "lipsync_mm": float(np.mean(ls)),
        "closure_recall": s["closure_recall"],
        "closures": s["closures"],
        "open_vowel_rate": s["open_vowel_rate"],
    }


# ------------------------------------------------------------------ the run


def run(
    out_dir: Path = ROOT / "benchmarks" / "results",
    speakers: int = 8,
    refs: int = 4,
    held_out: int = 6,
    seed: int = 7717,
    model_dir: Path | None = None,
    run_dir: Path | None = None,
    threads: int = 2,
    video: bool = True,
    log: Callable[[str], None] = print,
) -> dict:
    from benchmarks.real_speech import _git_commit
    from benchmarks.service import free_port, stop_server, wait_ready

    t_start = time.time()
    machine_speed = python_loop_seconds()
    spk_list = make_speakers(speakers, refs, held_out, seed, log)
    key = "bench-" + secrets.token_hex(12)
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    rows = []
    with tempfile.TemporaryDirectory(prefix="imitator-bench-enrol-") as tmp:
        tmp = Path(tmp)
        env = dict(os.environ)
        env.update(
            {
                "IMITATOR_DATA_DIR": str(tmp / "data"),
                "IMITATOR_API_KEYS": key,
                "IMITATOR_HOST": "127.0.0.1",
                "IMITATOR_PORT": str(port),
                "IMITATOR_THREADS": str(threads),
                "IMITATOR_WORKERS": "1",
                "IMITATOR_LOG_LEVEL": "warning",
            }
        )
        if model_dir:
            env["IMITATOR_MODEL_DIR"] = str(model_dir)
        if run_dir:
            env["IMITATOR_RUN_DIR"] = str(run_dir)
        log_path = tmp / "server.log"
        with open(log_path, "wb") as logf:
            proc = subprocess.Popen(
                [sys.executable, "-m", "imitator", "serve"],
                stdout=logf,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
                env=env,
                cwd=str(ROOT),
            )
        try:
            wait_ready(base, proc, log_path)
            client = Client(base, key)
            for spk in spk_list:
                row = {
                    "speaker": spk.id,
                    "voice": spk.voice,
                    "smiling_identity": spk.smiling,
                    **spk.info,
                    "generic": score(client, spk, None),
                }
                separate = client.enrol(spk.id + "-separate", [(u.vertices, u.audio, spk.template) for u in spk.refs])
                joined_utt = _join(spk.refs)
                joined = client.enrol(spk.id + "-joined", [(joined_utt.vertices, joined_utt.audio, spk.template)])
                for label, enr in (("separate", separate), ("joined", joined)):
                    s = score(client, spk, enr["profile_id"])
                    g = row["generic"]
                    s.update(
                        {
                            "l2_lip_cut": 1 - s["l2_lip_mm"] / g["l2_lip_mm"],
                            "lipsync_cut": 1 - s["lipsync_mm"] / g["lipsync_mm"],
                            "upload_to_ready_s": enr["upload_to_ready_s"],
                            "references": (enr["result"] or {}).get("n_clips"),
                            "gain": (enr["result"] or {}).get("gain"),
                        }
                    )
                    row[label] = s
                for label, hold in (("video", 0.0), ("video_hold", HOLD_SECONDS)) if video else ():
                    vid = _video_of(spk, joined_utt, hold)
                    enr = client.enrol(f"{spk.id}-{label}", videos=[vid], neutral_seconds=hold)
                    sc = score(client, spk, enr["profile_id"])
                    g = row["generic"]
                    sc.update(
                        {
                            "l2_lip_cut": 1 - sc["l2_lip_mm"] / g["l2_lip_mm"],
                            "lipsync_cut": 1 - sc["lipsync_mm"] / g["lipsync_mm"],
                            "upload_to_ready_s": enr["upload_to_ready_s"],
                            "video_mb": round(len(vid) / 1e6, 2),
                            "references": (enr["result"] or {}).get("n_clips"),
                            "gain": (enr["result"] or {}).get("gain"),
                            "template_sealing": (enr["result"] or {}).get("template_sealing"),
                            "neutral_face": (enr["result"] or {}).get("neutral_face"),
                            "ratio_to_mesh": sc["l2_lip_mm"] / row["joined"]["l2_lip_mm"],
                            "tracking_floor": tracking_floor(spk, vid, joined_utt, model_dir, hold),
                        }
                    )
                    sc["tracking_floor"]["ratio_to_mesh"] = (
                        sc["tracking_floor"]["l2_lip_mm"] / row["joined"]["l2_lip_mm"]
                    )
                    row[label] = sc
                    log(
                        f"{spk.id} {label}: {sc['l2_lip_mm']:.3f} mm ({sc['l2_lip_cut']:+.0%}, "
                        f"{sc['ratio_to_mesh']:.2f}x the mesh profile), closure {sc['closure_recall']:.2f}, "
                        f"ready {sc['upload_to_ready_s']} s"
                    )
                rows.append(row)
                log(
                    f"{spk.id}: generic {row['generic']['l2_lip_mm']:.3f} mm, separate "
                    f"{row['separate']['l2_lip_mm']:.3f} ({row['separate']['l2_lip_cut']:+.0%}), joined "
                    f"{row['joined']['l2_lip_mm']:.3f} ({row['joined']['l2_lip_cut']:+.0%}); closure "
                    f"{row['generic']['closure_recall']:.2f} / {row['separate']['closure_recall']:.2f} / "
                    f"{row['joined']['closure_recall']:.2f}; ready {row['separate']['upload_to_ready_s']} s / "
                    f"{row['joined']['upload_to_ready_s']} s"
                )
        finally:
            stop_server(proc)
    summary = {}
    for label in ("separate", "joined") + (("video", "video_hold") if video else ()):
        summary[label] = {
            "mean_l2_lip_cut": float(
                np.mean(
                    [
                        1
                        - np.mean([r[label]["l2_lip_mm"] for r in rows])
                        / np.mean([r["generic"]["l2_lip_mm"] for r in rows])
                    ]
                )
            ),
            "mean_lipsync_cut": float(
                1
                - np.mean([r[label]["lipsync_mm"] for r in rows]) / np.mean([r["generic"]["lipsync_mm"] for r in rows])
            ),
            "speakers_worse_than_generic": [
                r["speaker"] for r in rows if r[label]["l2_lip_mm"] > r["generic"]["l2_lip_mm"]
            ],
            "min_closure_recall": float(min(r[label]["closure_recall"] for r in rows)),
            "max_upload_to_ready_s": float(max(r[label]["upload_to_ready_s"] for r in rows)),
            # the target is for 20 s of clips: the speakers whose 4 sentences last longer are reported, not judged
            "max_upload_to_ready_s_20s_clips": max(
                [r[label]["upload_to_ready_s"] for r in rows if r.get("ref_seconds", 0) <= 20.0] or [float("nan")]
            ),
        }
    mesh = float(np.mean([r["joined"]["l2_lip_mm"] for r in rows]))
    for label in ("video", "video_hold") if video else ():
        summary[label]["mean_ratio_to_mesh"] = float(np.mean([r[label]["l2_lip_mm"] for r in rows])) / mesh
        floor = float(np.mean([r[label]["tracking_floor"]["l2_lip_mm"] for r in rows]))
        summary[label]["tracking_floor_mean_l2_lip_mm"] = floor
        summary[label]["tracking_floor_mean_ratio_to_mesh"] = floor / mesh
    result = {
        "benchmark": "enrol",
        "synthetic": True,
        "seed": seed,
        "refs": refs,
        "held_out": held_out,
        "rows": rows,
        "summary": summary,
        "targets": TARGETS,
        "machine": {
            "cpus": os.cpu_count(),
            "platform": platform.platform(),
            "loadavg": list(os.getloadavg()),
            "python_loop_10m_s": machine_speed,
        },
        "model_dir": str(model_dir or "shipped default"),
        "commit": _git_commit(),
        "seconds": round(time.time() - t_start, 1),
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "enrol.json").write_text(json.dumps(result, indent=2))
    (out_dir / "enrol.md").write_text(markdown(result))
    return result


def speaker_bench_args(description: str, argv=None):
    """The in-process benchmarks on bench-enrol's speakers (video_level, lift_flow): --speakers, --seed, --out."""
    import argparse

    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--speakers", type=int, default=8)
    ap.add_argument("--seed", type=int, default=7717, help="bench-enrol's speakers by default")
    ap.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results")
    return ap.parse_args(argv)


def python_loop_seconds() -> float:
    """Seconds for a plain 10 M-step Python loop at module level (as the closing notes have timed it: 2.3-4.5 s
    in one session, 0.67 s in the next): how fast this VM ran, so that upload-to-ready times of runs on
    different machines can be put side by side."""
    t = time.perf_counter()
    subprocess.run([sys.executable, "-c", "s = 0\nfor i in range(10_000_000):\n    s += i"], check=True)
    return round(time.perf_counter() - t, 3)


def markdown(r: dict) -> str:
    t = r["targets"]
    lines = [
        "# Enrolment through the service (synthetic speakers)",
        "",
        f"{len(r['rows'])} fresh synthetic speakers (seed {r['seed']}; TTS audio, rig motion), {r['refs']} "
        f"reference sentences each, {r['held_out']} held-out sentences scored against the ground truth (each "
        "prediction's motion on the speaker's own neutral). Closure recall: the real-speech definition at the "
        "synthesiser's own M/B/P phones, on the face as served. Machine: "
        f"{r['machine']['cpus']} CPUs, load {r['machine']['loadavg'][0]:.1f}"
        + (
            f", a 10 M-step Python loop in {r['machine']['python_loop_10m_s']:.2f} s (the VM's speed: times of runs "
            "are comparable only at a similar value)"
            if r["machine"].get("python_loop_10m_s")
            else ""
        )
        + ".",
        "",
        f"Targets: L2 lip and lip-sync cut >= {t['l2_lip_cut_min']:.0%} against the generic style, no speaker "
        f"worse, closure recall >= {t['closure_recall_min']}, upload to ready <= {t['upload_to_ready_s_max']:.0f} s.",
        "",
        "| speaker | voice | generic L2 lip / lip-sync mm | separate clips: L2 lip (cut) / lip-sync (cut) | "
        "one joined clip: L2 lip (cut) / lip-sync (cut) | closure recall generic / separate / joined | "
        "clips s | references after splitting | upload to ready s (separate / joined) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for row in r["rows"]:
        g, s, j = row["generic"], row["separate"], row["joined"]
        lines.append(
            f"| {row['speaker']} | {row['voice']} | {g['l2_lip_mm']:.3f} / {g['lipsync_mm']:.3f} | "
            f"{s['l2_lip_mm']:.3f} ({s['l2_lip_cut']:+.0%}) / {s['lipsync_mm']:.3f} ({s['lipsync_cut']:+.0%}) | "
            f"{j['l2_lip_mm']:.3f} ({j['l2_lip_cut']:+.0%}) / {j['lipsync_mm']:.3f} ({j['lipsync_cut']:+.0%}) | "
            f"{g['closure_recall']:.2f} / {s['closure_recall']:.2f} / {j['closure_recall']:.2f} | "
            f"{row.get('ref_seconds', float('nan')):.1f} | "
            f"{s['references']} / {j['references']} | {s['upload_to_ready_s']} / {j['upload_to_ready_s']} |"
        )
    captions = {
        "video": "Video enrolment: the joined reference clip rendered as a talking video (the real astronaut "
        "photo warped by the speaker's motion; tests/support/video_fixture.py), tracked by the service's "
        "worker; the neutral face is estimated:",
        "video_hold": "Video enrolment with a neutral hold: the same video after 1 s of the speaker's neutral face "
        "in silence, enrolled with `neutral_seconds=1` (the hold's mean is the neutral face; docs/video.md):",
    }
    for label in [k for k in captions if any(k in row for row in r["rows"])]:
        lines += [
            "",
            captions[label],
            "",
            "| speaker | L2 lip mm (cut) | lip-sync mm (cut) | ratio to the mesh profile | tracked motion itself: "
            "L2 lip / lip-sync mm (ratio to the mesh profile) | closure recall | "
            "tracked neutral inner gap before / after sealing mm | upload to ready s |",
            "|---|---|---|---|---|---|---|---|",
        ]
        for row in r["rows"]:
            v = row[label]
            seal = (v.get("template_sealing") or [{}])[0]
            fl = v.get("tracking_floor")
            floor = f"{fl['l2_lip_mm']:.3f} / {fl['lipsync_mm']:.3f} ({fl['ratio_to_mesh']:.2f})" if fl else "-"
            lines.append(
                f"| {row['speaker']} | {v['l2_lip_mm']:.3f} ({v['l2_lip_cut']:+.0%}) | {v['lipsync_mm']:.3f} "
                f"({v['lipsync_cut']:+.0%}) | {v['ratio_to_mesh']:.2f} | {floor} | {v['closure_recall']:.2f} | "
                f"{seal.get('inner_gap_mm_before', float('nan')):.2f} / "
                f"{seal.get('inner_gap_mm_after', float('nan')):.2f} | "
                f"{v['upload_to_ready_s']} |"
            )
        sv = r["summary"].get(label, {})
        if "tracking_floor_mean_l2_lip_mm" in sv:
            to_floor = [row[label]["l2_lip_mm"] / row[label]["tracking_floor"]["l2_lip_mm"] for row in r["rows"]]
            lines += [
                "",
                f"The tracked motion is what a video profile learns from. Its own error against the true motion "
                f"(mean {sv['tracking_floor_mean_l2_lip_mm']:.3f} mm L2 lip, "
                f"{sv['tracking_floor_mean_ratio_to_mesh']:.2f}x the mesh profile's) is where the video profiles land: "
                f"each is {min(to_floor):.2f}-{max(to_floor):.2f}x its tracked motion's error (mean ratio to the mesh "
                f"profile {sv['mean_ratio_to_mesh']:.2f}x), whatever the generic style's error. Adaptation reproduces "
                "what the tracker saw, so the 1.25x target needs tracked motion whose lip error is near the mesh "
                "profile's. "
                + (
                    "Part of that error is not tracking: a speaking video never shows the neutral face, so how much "
                    "of the face's constant posture is motion is estimated (docs/video.md, the neutral level)."
                    if label == "video"
                    else "The hold shows the neutral face's x/y, not its depth (a 2-D video): the lips' depth level is "
                    "still the lift's estimate, and the motion's depth is predicted from its x/y against the hold "
                    "(tracking.lift.depth_from_image_motion; docs/results/enrolment-history.md)."
                ),
            ]
    lines += [
        "",
        "| enrolment | mean L2 lip cut | mean lip-sync cut | speakers worse than generic | min closure recall | "
        "max upload to ready s: all / speakers with <= 20 s of clips |",
        "|---|---|---|---|---|---|",
    ]
    for label, s in r["summary"].items():
        lines.append(
            f"| {label} | {s['mean_l2_lip_cut']:.1%} | {s['mean_lipsync_cut']:.1%} | "
            f"{', '.join(s['speakers_worse_than_generic']) or 'none'} | {s['min_closure_recall']:.2f} | "
            f"{s['max_upload_to_ready_s']:.1f} / {s.get('max_upload_to_ready_s_20s_clips', float('nan')):.1f} |"
        )
    lines += [
        "",
        "The cut is 1 - mean(profile) / mean(generic) over the speakers.",
        "",
        f"commit {r['commit']}, {r['seconds']} s",
    ]
    return "\n".join(lines) + "\n"
