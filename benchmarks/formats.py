"""`python -m benchmarks formats`: the size of every output format, as bytes per second of animation, and the
GLB compressions (our KHR_mesh_quantization, gltfpack's meshopt) with the vertex error after three.js decodes
them. Sizes are deterministic; nothing here is timed.

For each clip and format: `fixed` = the size of the same animation cut to its first frame (what every file
carries: the mesh and its morph targets for a GLB), `rate` = (size - fixed) / (duration - one frame), the bytes
each second of animation adds; the table gives the means over the clips. (A fit over clips would mix in that
the living face appends only its active channels to the morph basis, so a GLB's fixed part varies by clip.)
"""

from __future__ import annotations

import json
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parent.parent
CLIPS = ("common_voice_en_17347411", "common_voice_en_17770420", "common_voice_en_17394719", "common_voice_en_17730637")


def _first_frame(anim):
    """The animation cut to its first frame (every per-frame field)."""
    from dataclasses import replace

    cut = {
        k: getattr(anim, k)[:1]
        for k in ("vertices", "weights", "phone_probs", "layer", "speech_vertices", "head_pose", "gaze")
        if getattr(anim, k, None) is not None
    }
    blinks = None if anim.blinks is None else [b for b in anim.blinks if b.frame < 1]
    return replace(anim, **cut, blinks=blinks)


def _decode(path: Path) -> dict:
    r = subprocess.run(
        ["node", str(REPO / "benchmarks" / "glb_decode.mjs"), str(path)], capture_output=True, text=True, cwd=REPO
    )
    if r.returncode != 0:
        raise RuntimeError(r.stderr[-2000:])
    return json.loads(r.stdout)


def _vertex_error_um(original: Path, decoded: dict) -> float:
    """The largest distance (micrometres) between a vertex of any target at weight 1 (and the base) in the
    original and in what three.js decoded, vertices matched by position (gltfpack reorders them)."""
    from scipy.spatial import cKDTree

    ref = _decode(original)
    b0, b1 = np.asarray(ref["base"]), np.asarray(decoded["base"])
    _, idx = cKDTree(b0).query(b1)
    err = np.linalg.norm(b1 - b0[idx], axis=1).max()
    t0, t1 = np.asarray(ref["targets"]), np.asarray(decoded["targets"])
    order = [ref["names"].index(n) for n in decoded["names"]]
    err = max(err, np.linalg.norm((b1 + t1) - (b0[idx] + t0[order][:, idx]), axis=-1).max())
    return float(err * 1e6)


def _gltfpack(src: Path, dst: Path, flag: str) -> bytes:
    # -kn/-km: keep named nodes and materials, so the file keeps our node and morph target names
    pack = str(REPO / "node_modules" / "gltfpack" / "cli.js")
    cli = ["node", pack, "-i", str(src), "-o", str(dst), flag, "-kn", "-km"]
    subprocess.run(cli, check=True, capture_output=True, cwd=REPO)
    return dst.read_bytes()


def run(model_dir: Path, speech_dir: Path, out_dir: Path, log=print) -> dict:
    from imitator.face.gestures import GestureConfig
    from imitator.runtime.audio import decode_audio
    from imitator.runtime.compress import quantize_glb
    from imitator.runtime.inference import AnimateOptions, Runtime
    from imitator.runtime.outputs import render

    rt = Runtime.load(model_dir)
    node = shutil.which("node") is not None and (REPO / "node_modules" / "gltfpack").exists()
    sizes: dict[str, list[int]] = {}
    fixed_sizes: dict[str, list[int]] = {}
    durations: list[float] = []
    errors: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in CLIPS:
            anim = rt.animate(
                decode_audio(speech_dir / f"{name}.wav", max_seconds=None),
                None,
                AnimateOptions(gestures=GestureConfig(seed=0)),
            )
            durations.append(anim.duration)
            one = _first_frame(anim)
            files = {f: render(f, anim) for f in ("npz", "phones", "arkit", "livelink", "visemes", "vrma")}
            firsts = {f: render(f, one) for f in files}
            for targets in ("basis", "arkit"):
                glb = render("glb", anim, targets=targets)
                glb1 = render("glb", one, targets=targets)
                firsts[f"glb {targets}"] = glb1
                firsts[f"glb {targets} compress=true (KHR_mesh_quantization)"] = quantize_glb(glb1)
                files[f"glb {targets}"] = glb
                files[f"glb {targets} compress=true (KHR_mesh_quantization)"] = quantize_glb(glb)
                if node:
                    src = Path(tmp) / f"{targets}.glb"
                    src.write_bytes(glb)
                    (Path(tmp) / "one.glb").write_bytes(glb1)
                    for flag in ("-c", "-cc"):
                        dst = Path(tmp) / f"{targets}{flag}.glb"
                        key = f"glb {targets} gltfpack {flag} (meshopt)"
                        files[key] = _gltfpack(src, dst, flag)
                        firsts[key] = _gltfpack(Path(tmp) / "one.glb", Path(tmp) / "one_out.glb", flag)
                        if name == CLIPS[0]:
                            errors[key] = _vertex_error_um(src, _decode(dst))
                    if name == CLIPS[0]:
                        q = Path(tmp) / f"{targets}_q.glb"
                        q.write_bytes(files[f"glb {targets} compress=true (KHR_mesh_quantization)"])
                        key = f"glb {targets} compress=true (KHR_mesh_quantization)"
                        errors[key] = _vertex_error_um(src, _decode(q))
            for k, v in files.items():
                sizes.setdefault(k, []).append(len(v))
                fixed_sizes.setdefault(k, []).append(len(firsts[k]))
            log(f"{name}: {anim.duration:.2f} s")
    rows = []
    dt = np.asarray(durations) - 1.0 / rt.fps
    for k, v in sizes.items():
        fixed = float(np.mean(fixed_sizes[k]))
        rate = float(np.mean((np.asarray(v) - np.asarray(fixed_sizes[k])) / dt))
        rows.append(
            {
                "format": k,
                "bytes": dict(zip(CLIPS, v, strict=True)),
                "fixed_bytes": round(fixed),
                "bytes_per_s": round(rate),
                "bytes_per_s_total_10s": round((fixed + 10 * rate) / 10),
                "max_vertex_error_um": None if k not in errors else round(errors[k], 2),
            }
        )
    res = {"clips": dict(zip(CLIPS, [round(d, 3) for d in durations], strict=True)), "formats": rows}
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "formats.json").write_text(json.dumps(res, indent=2))
    (out_dir / "formats.md").write_text(markdown(res))
    return res


def markdown(res: dict) -> str:
    lines = [
        "# Output sizes (python -m benchmarks formats)",
        "",
        f"Clips (s): {', '.join(f'{k} {v}' for k, v in res['clips'].items())}; gestures on (seed 0). fixed = the "
        "file of the animation's first frame alone; bytes per s = what each further second adds (means over the "
        "clips); 'per s of a 10 s clip' = fixed / 10 + bytes per s. Vertex error: "
        "the largest distance between the original and three.js's decoding of the base and of every target at "
        "weight 1.",
        "",
        "| format | fixed bytes | bytes per s of animation | bytes per s of a 10 s clip | max vertex error (um) |",
        "|---|---:|---:|---:|---:|",
    ]
    for r in res["formats"]:
        err = "-" if r["max_vertex_error_um"] is None else f"{r['max_vertex_error_um']}"
        lines.append(
            f"| {r['format']} | {r['fixed_bytes']} | {r['bytes_per_s']} | {r['bytes_per_s_total_10s']} | {err} |"
        )
    return "\n".join(lines) + "\n"
