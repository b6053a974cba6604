"""Two-stage style adaptation (paper Sec. 3.3): personalise the motion decoder from a few
reference clips of a new person (`imitator adapt --model RUN --reference SEQ.npz ... --out PROFILE`).

1. Viseme features are computed once per clip (no gradient through the audio encoder or the
   transformer: the decoder is style-free, so they do not depend on the style being fitted).
2. Initial style: every training style is tried on the adaptation frames; the lowest-loss one
   is the start point (and the "generic model" baseline reported in profile.json).
3. Stage 1 trains only the 64-d style vector; stage 2 trains the style and the final basis
   Linear(64 -> V*3) (weight + bias). Everything else is frozen. Loss: MSE + 10 * velocity
   + w_lip * lip term, errors in mm. Full-batch Adam steps over all adaptation clips. The loss is
   computed in coefficient space (model/basis_loss.py: the same value, without building the (B,T,V,3)
   prediction) and the Adam is model/adam.py (torch.optim's first step imports torch._dynamo): measured
   through the service on a 17.3 s clip, NPZ upload-to-ready 6.2-6.4 s -> 3.4-3.6 s, video 13.8-15.2 s -> 11.0 s.
   The lip term is ours, not the paper's (its adaptation has none): training's lip term (Gaussian
   weights around closures), on closures found in the reference mesh itself (`reference_closures`:
   local minima of the inner-lip gap <= 1.5 mm). Without it, stage 2 trades closure frames for the
   average fit and closure recall *falls* with more references. Measured on the 4 test speakers (20
   held-out sentences each), refs 1 / 4 / 10 / 20:
     w_lip 0:  closure recall 0.74 / 0.64 / 0.61 / 0.45, L2 lip 1.686 / 1.455 / 1.444 / 1.410 mm
     w_lip 5:  closure recall 0.78 / 0.75 / 0.76 / 0.73, L2 lip 1.681 / 1.437 / 1.439 / 1.411 mm (default)
     w_lip 10: closure recall 0.78 / 0.78 / 0.79 / 0.78, L2 lip 1.680 / 1.446 / 1.492 / 1.434 mm
   `AdaptConfig(w_lip=0)` is the paper.
4. Early stopping on held-out frames: with >= 2 clips the last clip is held out, with one clip
   the last 25% of its frames. The best held-out state of each stage is kept.

5. Before all this, one long clip is split at its pauses into sentence-sized references (model/split.py),
   and every clip's neutral is sealed (seal_template; the clip moves with it, so its displacements stay).
6. The gain (enrolment_gain): held-out loss of the generic start and of the profile; when adaptation did
   not lower it, the profile is the generic style and basis. See docs/results/enrolment-history.md.

Learning rates and steps: the paper uses 1e-4 for both stages over 300 epochs of batch-1 steps. We
take full-batch steps, where 1e-4 moves a style code of magnitude ~0.3 by at most 0.03 in 300 steps.
The defaults are 60 style steps at 5e-3, then 100 style + basis steps with the basis at 2e-4 (its
weights are metres per unit coefficient, ~1e-3), the held-out loss checked every 5 steps. Through
bench-enrol's 8 speakers this gives the same held-out L2 lip as 300 + 300 steps at 1e-3 / 1e-4 checked
every step (separate clips 0.674 vs 0.670 mm, video 1.903 vs 1.904) and halves upload-to-ready
(docs/results/enrolment-history.md).

Missing templates: if a clip has no neutral template, the per-vertex median over its frames is
used (robust to the open-mouth frames, which are a minority in speech); profile.json records it.

Output: a `runtime.profile.Profile` saved in PROFILE/ (style, refined basis, template, profile.json).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import soundfile as sf
import torch

from imitator.constants import SAMPLE_RATE
from imitator.model.adam import Adam
from imitator.model.basis_loss import BasisLoss
from imitator.model.config import AdaptConfig
from imitator.model.data import fit_audio
from imitator.model.imitator import load_run
from imitator.runtime.profile import Profile


@dataclass
class ReferenceClip:
    vertices: np.ndarray  # (T,V,3) m, 30 fps, model topology
    audio: np.ndarray  # 16 kHz float32
    template: np.ndarray | None = None


def load_reference(path: Path) -> ReferenceClip:
    """A reference sequence in corpus format: SEQ.npz (vertices, optional template) + SEQ.wav beside it."""
    path = Path(path)
    with np.load(path, allow_pickle=False) as z:
        vertices = z["vertices"].astype(np.float32)
        template = z["template"].astype(np.float32) if "template" in z else None
    wav = path.with_suffix(".wav")
    if not wav.exists():
        raise FileNotFoundError(f"{wav} not found: a reference {path.name} needs its audio beside it")
    audio, sr = sf.read(wav, dtype="float32", always_2d=False)
    if audio.ndim > 1:
        audio = audio.mean(1)
    if sr != SAMPLE_RATE:
        raise ValueError(f"{wav} is {sr} Hz; 16 kHz is required")
    return ReferenceClip(vertices=vertices, audio=audio, template=template)


def _inner_lip_pair(run_dir: Path):
    from imitator.face.topology import Topology

    topo = run_dir / "topology.npz"
    if not topo.exists():
        raise ValueError(
            f"{run_dir} has no topology.npz; the adaptation lip term and the template sealing "
            "need the inner-lip pair (AdaptConfig w_lip=0, seal_template=False go without)"
        )
    return Topology.load(topo).inner_lip_pair


def estimate_template(vertices: np.ndarray) -> np.ndarray:
    """Neutral-face estimate when none is given: per-vertex median over frames."""
    return np.median(np.asarray(vertices, np.float32), axis=0).astype(np.float32)


def seal_template(template: np.ndarray, inner_lip_pair) -> tuple[np.ndarray, dict]:
    """The profile's neutral face with closed, relaxed lips: the rig neutralisation that made the
    default template (face/build_template.neutralise: smile off, corners relaxed, jaw and lips
    closed to a ~0.4 mm inner gap), applied to the estimated or given neutral. A tracked neutral of
    a smiling person keeps its lips apart; animations add displacements to this template, so an
    unsealed one would never close at m/b/p. Only for the MediaPipe mesh the rig is built on;
    other topologies keep their template."""
    from imitator.face import mediapipe_mesh as mm

    tpl = np.asarray(template, np.float32)
    gap_before = float(np.linalg.norm(tpl[inner_lip_pair[0]] - tpl[inner_lip_pair[1]]) * 1000)
    if tpl.shape[0] != mm.NUM_VERTICES:
        return tpl, {
            "sealed": False,
            "reason": f"the rig is for the {mm.NUM_VERTICES}-vertex mesh",
            "inner_gap_mm": round(gap_before, 3),
        }
    from imitator.face.build_template import neutralise

    sealed = neutralise(tpl)
    gap_after = float(np.linalg.norm(sealed[inner_lip_pair[0]] - sealed[inner_lip_pair[1]]) * 1000)
    moved = float(np.abs(sealed - tpl).max() * 1000)
    return sealed, {
        "sealed": True,
        "inner_gap_mm_before": round(gap_before, 3),
        "inner_gap_mm_after": round(gap_after, 3),
        "max_vertex_shift_mm": round(moved, 3),
    }


def split_long_clip(clip: ReferenceClip, fps: int, sample_rate: int, rule=None) -> list[ReferenceClip]:
    """One long clip -> sentence-sized clips cut at its pauses (model/split.py); the template is shared."""
    from imitator.model.split import SplitRule, pause_centres, split_frames, split_points

    rule = rule or SplitRule()
    T = int(np.asarray(clip.vertices).shape[0])
    cuts = split_points(T / fps, pause_centres(clip.audio, sample_rate, rule), rule)
    if not cuts:
        return [clip]
    pieces = []
    for a, b in split_frames(T, fps, cuts):
        s0, s1 = int(round(a / fps * sample_rate)), int(round(b / fps * sample_rate))
        pieces.append(ReferenceClip(vertices=clip.vertices[a:b], audio=clip.audio[s0:s1], template=clip.template))
    return pieces


def reference_closures(vertices: np.ndarray, inner_lip_pair, max_gap_mm: float = 1.5) -> np.ndarray:
    """Closure frames of a reference clip from its own mesh: local minima (+-2 frames) of the inner-lip
    gap that are at most ``max_gap_mm``. The reference shows where this person's lips meet, so no
    aligner is needed (the training labels come from pocketsphinx because the *prediction* must learn
    closures from audio; here the target is already there)."""
    from imitator.face.topology import lip_distance

    gap = lip_distance(np.asarray(vertices), tuple(int(i) for i in inner_lip_pair)) * 1000.0
    window_min = np.lib.stride_tricks.sliding_window_view(np.pad(gap, 2, mode="edge"), 5).min(axis=1)
    return np.flatnonzero((gap <= window_min) & (gap <= max_gap_mm))


def enrolment_gain(generic_holdout: float, profile_holdout: float, holdout: str, adapted: bool) -> dict:
    """What the user gets from the enrolment, on the references' held-out part (the adaptation loss)."""
    change = (profile_holdout - generic_holdout) / generic_holdout if generic_holdout > 0 else 0.0
    out = {
        "holdout_loss_generic": round(float(generic_holdout), 6),
        "holdout_loss_profile": round(float(profile_holdout if adapted else generic_holdout), 6),
        "relative_change": round(float(change if adapted else 0.0), 4),
        "holdout": holdout,
        "adapted": bool(adapted),
        "basis": "adapted" if adapted else "generic",
    }
    if not adapted:
        out["note"] = (
            "adaptation did not lower the held-out loss; the profile keeps the generic style and "
            "basis (its closest training style)"
        )
    return out


def _pad(segments):
    """segments: list of (vis (T,64), y (T,V,3), tpl (V,3), lip weights (T,)) -> batch tensors with a mask."""
    T = max(s[0].shape[0] for s in segments)
    B, V = len(segments), segments[0][1].shape[1]
    vis, y = torch.zeros(B, T, segments[0][0].shape[1]), torch.zeros(B, T, V, 3)
    mask = torch.zeros(B, T, dtype=torch.bool)
    lip_w = torch.zeros(B, T)
    for i, (v, yy, _, w) in enumerate(segments):
        vis[i, : len(v)], y[i, : len(v)], mask[i, : len(v)] = v, torch.as_tensor(yy), True
        lip_w[i, : len(v)] = torch.as_tensor(w)
    tpl = torch.stack([torch.as_tensor(s[2]) for s in segments])
    return vis, y, tpl, mask, lip_w


def _batch(padded, cfg: AdaptConfig) -> tuple[torch.Tensor, BasisLoss]:
    """(visemes, the loss of that batch's targets): imitator_loss in coefficient space (model/basis_loss.py),
    the same value without building the (B,T,V,3) prediction at every step."""
    vis, y, tpl, mask, lip_w = padded
    return vis, BasisLoss(
        y, tpl, mask, lip_w if cfg.w_lip > 0 else None, cfg.w_mse, cfg.w_vel, cfg.w_lip, cfg.loss_scale
    )


def adapt_profile(
    run_dir: Path,
    clips: list[ReferenceClip],
    out_dir: Path,
    progress: Callable[[str, float], None] | None = None,
    config: AdaptConfig | None = None,
) -> Path:
    cfg = config or AdaptConfig()
    progress = progress or (lambda stage, frac: None)
    if not clips:
        raise ValueError("adaptation needs at least one reference clip")
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    run_dir, out_dir = Path(run_dir), Path(out_dir)
    t_start = time.time()
    model, meta = load_run(run_dir)
    md = model.motion_decoder
    for p in model.parameters():
        p.requires_grad_(False)
    V = md.num_vertices
    sr, fps = model.cfg.sample_rate, model.cfg.fps

    # 0. a single long clip becomes sentence-sized references, cut at its pauses
    n_uploaded = len(clips)
    if len(clips) == 1 and cfg.split_long_clip:
        from imitator.model.split import SplitRule

        clips = split_long_clip(clips[0], fps, sr, SplitRule(min_piece_s=cfg.split_min_piece_s))
    # 1. viseme features (once) and, with a lip term, the references' own closures
    inner_pair = _inner_lip_pair(run_dir) if (cfg.w_lip > 0 or cfg.seal_template) else None
    segs, template_source, seconds, n_closures, sealing = [], [], 0.0, 0, []
    with torch.no_grad():
        sealed_by_template: dict = {}
        for i, c in enumerate(clips):
            verts = np.asarray(c.vertices, np.float32)
            if verts.ndim != 3 or verts.shape[1:] != (V, 3):
                raise ValueError(f"clip {i}: vertices {verts.shape} do not match the model topology ({V}, 3)")
            T = verts.shape[0]
            tpl = np.asarray(c.template, np.float32) if c.template is not None else estimate_template(verts)
            template_source.append("given" if c.template is not None else "median")
            if cfg.seal_template and inner_pair is not None:
                # The whole clip moves with its template, so its displacements (what adaptation fits)
                # are unchanged; only the face they are added to now closes.
                key = id(c.template) if c.template is not None else None  # pieces of a split clip share one
                if key is None or key not in sealed_by_template:
                    sealed_by_template[key] = seal_template(tpl, inner_pair)
                sealed, how = sealed_by_template[key]
                verts, tpl = verts + (sealed - tpl)[None], sealed
                sealing.append(how)
            audio = torch.from_numpy(fit_audio(c.audio, T, sr, fps))[None]
            lip_w = np.zeros(T, np.float32)
            if cfg.w_lip > 0:
                from imitator.corpus.labelling import gaussian_weights

                closures = reference_closures(verts, inner_pair, cfg.closure_gap_mm)
                lip_w, n_closures = gaussian_weights(T, closures), n_closures + len(closures)
            segs.append((model.visemes(audio, T)[0], verts, tpl, lip_w))
            seconds += T / fps
            progress("visemes", (i + 1) / len(clips))
    t_vis = time.time() - t_start

    if len(segs) >= 2:
        fit, held = segs[:-1], segs[-1:]
        holdout = "last clip"
    else:
        v, y, tpl, w = segs[0]
        cut = max(2, int(round(v.shape[0] * (1 - cfg.holdout_fraction))))
        if v.shape[0] - cut < 2:
            fit, held = segs, segs
            holdout = "none (clip too short; early stopping on the fitting frames)"
        else:
            fit, held = [(v[:cut], y[:cut], tpl, w[:cut])], [(v[cut:], y[cut:], tpl, w[cut:])]
            holdout = f"last {cfg.holdout_fraction:.0%} of frames"
    fit_b, held_b = _batch(_pad(fit), cfg), _batch(_pad(held), cfg)

    def loss_on(batch, style, weight, bias):
        vis, loss = batch
        return loss(md.coefficients(vis, style), weight, bias)

    W0, b0 = md.basis.weight.detach().clone(), md.basis.bias.detach().clone()
    # 2. initial style: the training style that fits the reference best
    with torch.no_grad():
        eye = torch.eye(md.n_styles)
        init_losses = [float(loss_on(fit_b, md.style(eye[k]), W0, b0)) for k in range(md.n_styles)]
        k0 = int(np.argmin(init_losses))
        style0 = md.style(eye[k0]).clone()
        generic = {"fit": init_losses[k0], "holdout": float(loss_on(held_b, style0, W0, b0))}

    def run_stage(name, params, groups, steps):
        opt = Adam(groups)
        with torch.no_grad():
            best = (float(loss_on(held_b, *params)), [p.detach().clone() for p in params], 0)
        last_fit, since, s = float("nan"), 0, -1
        for s in range(steps):
            opt.zero_grad()
            loss = loss_on(fit_b, *params)
            loss.backward()
            opt.step()
            last_fit = float(loss.detach())
            since += 1
            if (s + 1) % cfg.holdout_every == 0 or s + 1 == steps:
                with torch.no_grad():
                    h = float(loss_on(held_b, *params))
                if h < best[0]:
                    best, since = (h, [p.detach().clone() for p in params], s + 1), 0
            if (s + 1) % 10 == 0 or s + 1 == steps:
                progress(name, (s + 1) / steps)
            if since >= cfg.patience:
                break
        with torch.no_grad():
            fit_loss = float(loss_on(fit_b, *best[1]))
        return best[1], {
            "fit": fit_loss,
            "holdout": best[0],
            "best_step": best[2],
            "steps_run": s + 1,
            "last_fit": last_fit,
        }

    # 3. stage 1: style only
    t1 = time.time()
    style = style0.clone().requires_grad_(True)
    (style_1, _, _), st1 = run_stage(
        "stage1", [style, W0, b0], [{"params": [style], "lr": cfg.lr_style}], cfg.stage1_steps
    )
    t_stage1 = time.time() - t1
    # 4. stage 2: style + basis
    t2 = time.time()
    style = style_1.clone().requires_grad_(True)
    W, b = W0.clone().requires_grad_(True), b0.clone().requires_grad_(True)
    (style_2, W2, b2), st2 = run_stage(
        "stage2",
        [style, W, b],
        [{"params": [style], "lr": cfg.lr_style}, {"params": [W, b], "lr": cfg.lr_basis}],
        cfg.stage2_steps,
    )
    t_stage2 = time.time() - t2

    # 5. the gain, on the held-out part: each stage keeps its best held-out state, so the profile is
    # never worse there than the generic style; when neither stage improved it, the profile *is* the
    # generic style (its basis untouched) and says so.
    gain = enrolment_gain(
        generic["holdout"], st2["holdout"], holdout, adapted=st1["best_step"] > 0 or st2["best_step"] > 0
    )
    if not gain["adapted"]:
        style_2, W2, b2 = style0, W0, b0

    styles = meta.get("styles", [])
    info = {
        "source_model": str(run_dir.resolve()),
        "model_version": meta.get("model_version"),
        "topology": meta.get("topology"),
        "num_vertices": V,
        "n_clips": len(clips),
        "n_uploaded_clips": n_uploaded,
        "seconds": round(seconds, 3),
        "holdout": holdout,
        "clip_seconds": [round(s[0].shape[0] / fps, 3) for s in segs],
        "template_source": template_source,
        "template_sealing": sealing or None,
        "gain": gain,
        "lip_term": {"weight": cfg.w_lip, "reference_closures": n_closures} if cfg.w_lip > 0 else None,
        "init_style": {"index": k0, "name": styles[k0] if k0 < len(styles) else str(k0), "losses": init_losses},
        "losses": {
            "generic": generic,
            "stage1": st1,
            "stage2": st2,
            "units": f"total = MSE + {cfg.w_vel:g} * velocity"
            + (f" + {cfg.w_lip:g} * lip" if cfg.w_lip > 0 else "")
            + ", errors in mm (mm^2)",
        },
        "timings": {
            "visemes_s": round(t_vis, 3),
            "stage1_s": round(t_stage1, 3),
            "stage2_s": round(t_stage2, 3),
            "total_s": round(time.time() - t_start, 3),
        },
        "config": cfg.to_dict(),
    }
    Profile(
        style=style_2.numpy(), weight=W2.numpy(), bias=b2.numpy().reshape(V, 3), template=segs[0][2], info=info
    ).save(out_dir)
    progress("done", 1.0)
    return out_dir
