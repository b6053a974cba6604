"""How much of a hold video's tracked-motion error is the optical flow's: the measurement behind tracking/lift.py's
robust flow weights (`python -m benchmarks.lift_flow [--speakers 8] [--seed 7717]`; writes
benchmarks/results/lift_flow_<seed>.json and .md).

For bench-enrol's fresh synthetic speakers (the same seed gives the same speakers), the joined reference clip is
rendered as a talking video with a 1 s neutral hold (benchmarks.enrol._video_of) and tracked once by
tracking.video.track_video, keeping the lift's inputs (landmarks, poses, flow tracks, which tracks were accepted;
the tracks the last lift used, after the lips' second pass against the fitted motion, FlowTracker.refine_lips).
The lift then runs again on those inputs, as the enrolment worker uses it (the hold's mean as the neutral, depth
predicted from the x/y motion), with:
- the flow weights: every accepted track counted fully (the lift before 2026-12-23), and robust (the default);
- oracles (the fixture knows every vertex's image position in every frame; not available in service): the flow
  replaced by the vertices' true image motion at the same accepted points, everywhere or only around the lips,
  and by the true motion of the texture under each reference landmark (what a perfect flow would report: mediapipe
  places its landmarks a few pixels from the fixture's vertices).
Each row is the tracked motion's L2 lip error against the true motion, with the x/y part and the slopes of the
tracked motion against the truth per axis (1 = full amplitude). Synthetic data only; in process, no HTTP.
"""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
MODEL = ROOT / "assets" / "default_model" / "export"
HOLD_SECONDS = 1.0
# the outer lip contour and the skin just around it (mediapipe indices): the "lips only" oracle's points
AROUND_LIPS = [61, 146, 91, 181, 84, 17, 314, 405, 321, 375, 291, 185, 40, 39, 37, 0, 267, 269, 270, 409]


def true_image_points(vertices: np.ndarray, template: np.ndarray) -> np.ndarray:
    """(T,V,2) the fixture's image positions of each vertex in model axes (x right, y up, pixels)."""
    from harness.video_fixture import image_points

    return np.stack(list(image_points(vertices, template))) * np.array([1.0, -1.0])


def texture_motion(points_ref: np.ndarray, true_pts: np.ndarray, ref: int) -> np.ndarray:
    """(T,V,2) the true image motion of the texture under each reference point: barycentric in the reference
    frame's true mesh (the containing triangle, or the nearest one for a point outside), carried by that
    triangle's vertices."""
    from imitator.face.topology import default_topology

    faces = default_topology().faces
    A, B, C = (true_pts[ref][faces[:, j]] for j in range(3))
    v0, v1 = B - A, C - A
    den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
    den = np.where(np.abs(den) < 1e-12, 1e-12, den)
    face_of, weights = np.zeros(len(points_ref), int), np.zeros((len(points_ref), 3))
    for i, p in enumerate(points_ref):
        v2 = p - A
        a = (v2[:, 0] * v1[:, 1] - v1[:, 0] * v2[:, 1]) / den
        b = (v0[:, 0] * v2[:, 1] - v2[:, 0] * v0[:, 1]) / den
        g = np.stack([1 - a - b, a, b], 1)
        j = int(np.argmax(np.minimum(g.min(1), 0)))  # inside (0) first; else the least outside
        face_of[i], weights[i] = j, g[j]
    moved = true_pts - true_pts[ref][None]
    return np.einsum("ktjc,tj->ktc", moved[:, faces[face_of]], weights)


def _flow_variants(inputs: dict, true_pts: np.ndarray) -> dict:
    """name -> (flow points, accepted): the tracked flow and the oracles."""
    from imitator.face import mediapipe_mesh as mm
    from imitator.tracking.lift import FLOW_POINTS

    flow, ok, ref = inputs["flow_points"], inputs["flow_ok"], inputs["reference"]
    start = flow[ref][None]
    vertex = start + (true_pts - true_pts[ref][None])
    near = np.zeros(flow.shape[1], bool)
    near[np.union1d(mm.lip_contour_vertices(), AROUND_LIPS)] = True
    trackable = np.zeros(flow.shape[1], bool)
    trackable[FLOW_POINTS] = True

    def put(ideal, where):
        out = flow.copy()
        out[where] = ideal[where]
        return out

    return {
        "vertex": (put(vertex, ok), ok),
        "vertex_lips_only": (put(vertex, ok & (near & trackable)[None]), ok),
        "texture": (put(start + texture_motion(flow[ref], true_pts, ref), ok), ok),
    }


def _error(vertices, neutral, truth, truth_neutral) -> dict:
    from imitator.face import mediapipe_mesh as mm

    lip = mm.lip_contour_vertices()
    n = min(len(vertices), len(truth))
    tracked, true = vertices[:n] - neutral[None], truth[:n] - truth_neutral[None]
    d = tracked - true
    xy = d.copy()
    xy[..., 2] = 0
    tt, tr = true - true.mean(0), tracked - tracked.mean(0)
    slopes = [
        float((tt[:, lip, a].ravel() @ tr[:, lip, a].ravel()) / (tt[:, lip, a].ravel() @ tt[:, lip, a].ravel()))
        for a in range(3)
    ]
    return {
        "l2_lip_mm": float(np.linalg.norm(d[:, lip], axis=-1).mean() * 1000),
        "xy_mm": float(np.linalg.norm(xy[:, lip], axis=-1).mean() * 1000),
        "slopes_xyz": slopes,
    }


ROWS = (
    "accepted tracks counted fully (no robust weights)",
    "robust weights (default)",
    "oracle: true vertex motion",
    "oracle: true vertex motion, lips only",
    "oracle: true texture motion under the landmarks",
)


def run(speakers: int = 8, seed: int = 7717, out_dir: Path = ROOT / "benchmarks" / "results", log=print) -> dict:
    from benchmarks.enrol import _join, _video_of, make_speakers
    from imitator.enrolment.video import held_neutral_motion
    from imitator.face.topology import default_topology
    from imitator.tracking.lift import LiftConfig, lift, load_basis
    from imitator.tracking.video import track_video

    t_start = time.time()
    basis = load_basis(MODEL)
    base = default_topology().template
    cfg = LiftConfig()
    rows = []
    for spk in make_speakers(speakers, 4, 6, seed, log):
        joined = _join(spk.refs)
        inputs: dict = {}
        clip = track_video(_video_of(spk, joined, HOLD_SECONDS), template=base, basis=basis, lift_inputs=inputs)
        if len(inputs["points"]) != len(clip.vertices):
            raise RuntimeError("frames were lost or resampled: the lift's frames are not the clip's")
        hold = int(round(HOLD_SECONDS * 30))
        shown = np.concatenate([np.repeat(spk.template[None], hold, 0), joined.vertices])
        true_pts = true_image_points(shown - spk.motion_template[None] + base[None], base)[: len(clip.vertices)]

        def tracked(flow, ok, config, *, inputs=inputs, clip=clip, joined=joined, spk=spk):
            res = lift(
                inputs["points"], inputs["init_poses"], inputs["template"], basis, flow, ok, inputs["reference"], config
            )
            v, _, neutral = held_neutral_motion(res.vertices, clip.audio, HOLD_SECONDS, basis, config)
            return _error(v, neutral, joined.vertices, spk.template)

        oracles = _flow_variants(inputs, true_pts)
        plain = replace(cfg, flow_robust_iterations=0)
        row = {
            "speaker": spk.id,
            "flow_accepted_share": float(inputs["flow_ok"].mean()),
            "variants": {
                ROWS[0]: tracked(inputs["flow_points"], inputs["flow_ok"], plain),
                ROWS[1]: tracked(inputs["flow_points"], inputs["flow_ok"], cfg),
                ROWS[2]: tracked(*oracles["vertex"], plain),
                ROWS[3]: tracked(*oracles["vertex_lips_only"], plain),
                ROWS[4]: tracked(*oracles["texture"], plain),
            },
        }
        off = np.linalg.norm(inputs["flow_points"][inputs["reference"]] - true_pts[inputs["reference"]], axis=1)
        row["landmark_to_vertex_px_median"] = float(np.median(off))
        rows.append(row)
        log(f"{spk.id}: " + ", ".join(f"{k} {v['l2_lip_mm']:.3f}" for k, v in row["variants"].items()))
    summary = {
        k: {
            "l2_lip_mm": float(np.mean([r["variants"][k]["l2_lip_mm"] for r in rows])),
            "xy_mm": float(np.mean([r["variants"][k]["xy_mm"] for r in rows])),
            "slopes_xyz": np.mean([r["variants"][k]["slopes_xyz"] for r in rows], 0).tolist(),
        }
        for k in ROWS
    }
    result = {
        "seed": seed,
        "speakers": speakers,
        "synthetic": True,
        "rows": rows,
        "summary": summary,
        "seconds": round(time.time() - t_start, 1),
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / f"lift_flow_{seed}.json").write_text(json.dumps(result, indent=1))
    (out_dir / f"lift_flow_{seed}.md").write_text(markdown(result))
    return result


def markdown(r: dict) -> str:
    lines = [
        f"# The flow's share of a hold video's tracking error (seed {r['seed']}, {r['speakers']} synthetic speakers)",
        "",
        "bench-enrol's speakers; the joined 4-sentence clip as a talking video after a 1 s neutral hold, tracked once; "
        "the lift run again on its inputs, then the worker's hold neutral and depth step. Tracked lip motion against "
        "the true motion. Oracle rows use the fixture's truth (not available in service). In process; synthetic data "
        "only (`python -m benchmarks.lift_flow`).",
        "",
        "| lift input | tracked motion L2 lip mm | its x/y part mm | slope x / y / z |",
        "|---|---|---|---|",
    ]
    for k, s in r["summary"].items():
        sx, sy, sz = s["slopes_xyz"]
        lines.append(f"| {k} | {s['l2_lip_mm']:.3f} | {s['xy_mm']:.3f} | {sx:.2f} / {sy:.2f} / {sz:.2f} |")
    lines += [
        "",
        "| speaker | accepted flow share | landmark to vertex px (median) | " + " | ".join(ROWS) + " |",
        "|---|---|---|" + "---|" * len(ROWS),
    ]
    for row in r["rows"]:
        lines.append(
            f"| {row['speaker']} | {row['flow_accepted_share']:.2f} | {row['landmark_to_vertex_px_median']:.1f} | "
            + " | ".join(f"{row['variants'][k]['l2_lip_mm']:.3f}" for k in ROWS)
            + " |"
        )
    lines += ["", f"{r['seconds']} s"]
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    from benchmarks.enrol import speaker_bench_args

    a = speaker_bench_args(__doc__.splitlines()[0], argv)
    print(markdown(run(a.speakers, a.seed, out_dir=a.out)))


if __name__ == "__main__":
    main()
