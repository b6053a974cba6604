"""`python -m benchmarks quality`: the quality benchmark (paper Table 1 and the supplement's reference-count
table), on the held-out test speakers of a corpus, whose voices and synthesiser family are
unheard in training.

Protocol per test speaker (40 sequences): the first `pool` sequences (default 20) are the
reference pool for adaptation, the remaining ones are the evaluation sentences (>= 10). Rows:

- `generic-best-style`: the generic model with *one* training style for all test speakers, the
  one with the lowest mean L2 lip over the test set (as the paper does for VOCA/FaceFormer);
- `imitator-{1,4,10,20}ref`: two-stage adaptation on the first n reference sequences;
- `imitator-4ref-style-only`: stage 1 only;
- `imitator-4ref-no-lip-loss`: the 4-reference protocol on a model trained without the lip term;
- `voca-best-style` / `faceformer-best-style` (with `baseline_runs`): the baselines of
  model/baselines/, each with its single best training style by mean L2 lip, like the generic row.

Every row names its model's training (`training`: the run's wall-clock budget, the minutes it used, its
epochs and steps, from config.json and train_log.jsonl), so rows trained on unequal budgets show it, and the
markdown states whether the paper's two claims hold on this table (`paper_claims`): Imitator (4 refs) beats
both baselines on every lip column, and the lip loss raises closure recall.

The whole table, training included, is `make quality-table` (Makefile; README, "Reproducing the shipped model").

Metrics (face/metrics.py) are averaged over every evaluation sequence of every test speaker.
Viseme features depend only on the audio (the decoder is style-free), so they are computed
once per model and sequence and reused by every row.
"""

from __future__ import annotations

import json
import subprocess
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from imitator.corpus import format as cf
from imitator.corpus.format import Sequence
from imitator.face.metrics import evaluate_sequence
from imitator.model.adapt import ReferenceClip, adapt_profile
from imitator.model.config import AdaptConfig
from imitator.model.predict import Predictor
from imitator.runtime.profile import Profile

METRICS = ("l2_face_mm", "l2_lip_mm", "f_dtw_mm", "lip_dtw_mm", "lipsync_mm", "fdd_mm", "closure_recall")
LIP_COLUMNS = {"l2_lip_mm": "lower", "lip_dtw_mm": "lower", "lipsync_mm": "lower", "closure_recall": "higher"}


def training_budget(run: Path) -> dict:
    """How a run was trained: {"minutes": budget, "minutes_used", "epochs", "steps"} from its config.json and
    the last line of its train_log.jsonl; {} for a run without a training log (e.g. harness/random_run.py)."""
    run = Path(run)
    log_path = run / "train_log.jsonl"
    lines = log_path.read_text().splitlines() if log_path.exists() else []
    if not lines:
        return {}
    last = json.loads(lines[-1])
    train = json.loads((run / "config.json").read_text()).get("train", {})
    return {
        "minutes": train.get("minutes"),
        "minutes_used": round(float(last["elapsed_s"]) / 60.0, 1),
        "epochs": int(last["epoch"]),
        "steps": int(last["step"]),
    }


@dataclass
class EvalConfig:
    corpus: Path
    run: Path
    run_no_lip: Path | None = None
    out_dir: Path = Path("benchmarks/results")
    pool: int = 20
    ref_counts: tuple[int, ...] = (1, 4, 10, 20)
    max_eval_per_speaker: int = 20
    threads: int = 2
    adapt: AdaptConfig = field(default_factory=AdaptConfig)
    baseline_runs: dict[str, Path] = field(default_factory=dict)  # {"voca": RUN, "faceformer": RUN}


def _load_test_speakers(corpus: Path, pool: int, max_eval: int):
    manifest = cf.read_manifest(corpus)
    speakers = {}
    for spk in manifest.speakers_in("test"):
        seqs = [cf.read_sequence(corpus, spk.id, n) for n in cf.sequence_names(corpus, spk.id)]
        items = seqs
        if len(items) < pool + 1:
            raise ValueError(f"test speaker {spk.id} has {len(items)} sequences; need more than the pool of {pool}")
        speakers[spk.id] = (items[:pool], items[pool : pool + max_eval])
    if not speakers:
        raise ValueError(f"{corpus} has no test speakers")
    return manifest, speakers


def _score(predictor: Predictor, seqs: list[Sequence], topo, style_vec, weight=None, bias=None) -> dict:
    rows = []
    for s in seqs:
        pred = predictor.predict(s, style_vec, weight, bias)
        rows.append(evaluate_sequence(pred, s.vertices, topo, s.closure_frames))
    return {m: float(np.nanmean([r[m] for r in rows])) for m in METRICS}


def _mean_rows(per_speaker: list[dict]) -> dict:
    return {m: float(np.nanmean([r[m] for r in per_speaker])) for m in METRICS}


def _adapt_and_score(
    predictor: Predictor, run: Path, refs: list[Sequence], evals: list[Sequence], topo, cfg: AdaptConfig, workdir: Path
) -> tuple[dict, dict, np.ndarray, np.ndarray, np.ndarray]:
    clips = [ReferenceClip(vertices=r.vertices, audio=r.audio, template=r.template) for r in refs]
    prof = Profile.load(adapt_profile(run, clips, workdir, config=cfg))
    style = torch.from_numpy(prof.style)
    return _score(predictor, evals, topo, style, prof.weight, prof.bias), prof.info, prof.style, prof.weight, prof.bias


def baseline_best_style_row(kind: str, run: Path, speakers: dict, topo) -> dict:
    """`{kind}-best-style`: a trained baseline (model/baselines) with the one training style that has the
    lowest mean l2_lip_mm over the test set (the protocol of `generic-best-style`). Each sequence's
    audio is encoded once and all styles are decoded together."""
    from imitator.model.baselines import load_baseline

    bl = load_baseline(run)
    per_style: list[list[dict]] = [[] for _ in range(bl.n_styles)]  # [style][speaker] -> scores
    for _, evals in speakers.values():
        rows_k: list[list[dict]] = [[] for _ in range(bl.n_styles)]
        for s in evals:
            preds = bl.predict_styles(s.audio, s.template, num_frames=s.vertices.shape[0])
            for k in range(bl.n_styles):
                rows_k[k].append(evaluate_sequence(preds[k], s.vertices, topo, s.closure_frames))
        for k in range(bl.n_styles):
            per_style[k].append({m: float(np.nanmean([r[m] for r in rows_k[k]])) for m in METRICS})
    means = [_mean_rows(p) for p in per_style]
    best_k = int(np.argmin([r["l2_lip_mm"] for r in means]))
    return {
        "method": f"{kind}-best-style",
        "refs": 0,
        **means[best_k],
        "style": bl.styles[best_k] if bl.styles else best_k,
        "run": str(run),
        "training": training_budget(run),
    }


def add_baseline_rows(cfg: EvalConfig, log=print) -> dict:
    """Score only the baselines and merge their rows into an existing quality.json (same corpus and
    protocol), so baselines trained later do not force re-running every adaptation."""
    path = cfg.out_dir / "quality.json"
    result = json.loads(path.read_text())
    if result.get("corpus", {}).get("path") != str(cfg.corpus):
        raise ValueError(f"{path} was computed on {result.get('corpus', {}).get('path')}, not {cfg.corpus}")
    torch.set_num_threads(cfg.threads)
    _, speakers = _load_test_speakers(cfg.corpus, cfg.pool, cfg.max_eval_per_speaker)
    topo = cf.read_topology(cfg.corpus)
    new = {f"{k}-best-style": baseline_best_style_row(k, Path(r), speakers, topo) for k, r in cfg.baseline_runs.items()}
    for row in new.values():
        log(f"{row['method']}: {row}")
    rows = [r for r in result["rows"] if r["method"] not in new]
    result["rows"] = rows[:1] + list(new.values()) + rows[1:]
    result["models"].update({k: str(r) for k, r in cfg.baseline_runs.items()})
    result["commit_baselines"] = _git_commit()
    path.write_text(json.dumps(result, indent=2))
    (cfg.out_dir / "quality.md").write_text(_markdown(result))
    return result


def run_evaluation(cfg: EvalConfig, log=print) -> dict:
    import tempfile

    torch.set_num_threads(cfg.threads)
    t0 = time.time()
    manifest, speakers = _load_test_speakers(cfg.corpus, cfg.pool, cfg.max_eval_per_speaker)
    topo = cf.read_topology(cfg.corpus)
    main = Predictor(cfg.run)
    main_training = training_budget(cfg.run)
    rows: list[dict] = []
    adapt_seconds: dict[int, list[float]] = {}

    # Generic model: one training style for the whole test set, the best by mean L2 lip.
    per_style = []
    for k in range(main.n_styles):
        sv = main.training_style(k)
        per_style.append(_mean_rows([_score(main, ev, topo, sv) for _, ev in speakers.values()]))
    best_k = int(np.argmin([r["l2_lip_mm"] for r in per_style]))
    rows.append(
        {
            "method": "generic-best-style",
            "refs": 0,
            **per_style[best_k],
            "style": main.meta.get("styles", [str(best_k)])[best_k] if main.meta.get("styles") else best_k,
            "training": main_training,
        }
    )
    log(f"generic-best-style: {rows[-1]}")
    for kind, brun in cfg.baseline_runs.items():
        rows.append(baseline_best_style_row(kind, Path(brun), speakers, topo))
        log(f"{kind}-best-style: {rows[-1]}")

    figure_curves = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        by_refs: dict[int, list[dict]] = {n: [] for n in cfg.ref_counts}
        style_only: list[dict] = []
        for si, (spk, (pool, evals)) in enumerate(speakers.items()):
            for n in cfg.ref_counts:
                scores, info, style, W, b = _adapt_and_score(
                    main, cfg.run, pool[:n], evals, topo, cfg.adapt, tmp / f"{spk}_{n}"
                )
                by_refs[n].append(scores)
                adapt_seconds.setdefault(n, []).append(info["timings"]["total_s"])
                log(
                    f"{spk} {n} refs: l2_lip {scores['l2_lip_mm']:.3f} lipsync {scores['lipsync_mm']:.3f} "
                    f"({info['timings']['total_s']:.1f} s)"
                )
                if si == 0 and n == 4:
                    figure_curves["full adaptation (4 refs)"] = main.predict(evals[0], torch.from_numpy(style), W, b)
            so_cfg = AdaptConfig(**{**cfg.adapt.to_dict(), "stage2_steps": 0})
            scores, info, style, W, b = _adapt_and_score(
                main, cfg.run, pool[:4], evals, topo, so_cfg, tmp / f"{spk}_styleonly"
            )
            style_only.append(scores)
            if si == 0:
                figure_curves["style code only (stage 1)"] = main.predict(evals[0], torch.from_numpy(style), W, b)
                figure_curves["generic (best training style)"] = main.predict(evals[0], main.training_style(best_k))
        for n in cfg.ref_counts:
            rows.append(
                {
                    "method": f"imitator-{n}ref",
                    "refs": n,
                    **_mean_rows(by_refs[n]),
                    "adapt_seconds_mean": float(np.mean(adapt_seconds[n])),
                    "training": main_training,
                }
            )
        rows.append(
            {"method": "imitator-4ref-style-only", "refs": 4, **_mean_rows(style_only), "training": main_training}
        )
        if cfg.run_no_lip is not None:
            nolip = Predictor(cfg.run_no_lip)
            scores = []
            for spk, (pool, evals) in speakers.items():
                s, *_ = _adapt_and_score(nolip, cfg.run_no_lip, pool[:4], evals, topo, cfg.adapt, tmp / f"{spk}_nolip")
                scores.append(s)
            rows.append(
                {
                    "method": "imitator-4ref-no-lip-loss",
                    "refs": 4,
                    **_mean_rows(scores),
                    "training": training_budget(cfg.run_no_lip),
                }
            )

    first_spk = next(iter(speakers))
    ev0 = speakers[first_spk][1][0]
    result = {
        "rows": rows,
        "corpus": {
            "path": str(cfg.corpus),
            "synthetic": manifest.synthetic,
            "test_speakers": {
                s: {
                    "voice": next(x.voice for x in manifest.speakers if x.id == s),
                    "n_reference_pool": len(p),
                    "n_eval": len(e),
                }
                for s, (p, e) in speakers.items()
            },
            "n_train_speakers": len(manifest.speakers_in("train")),
        },
        "models": {
            "run": str(cfg.run),
            "run_no_lip": str(cfg.run_no_lip) if cfg.run_no_lip else None,
            **{kind: str(r) for kind, r in cfg.baseline_runs.items()},
        },
        "protocol": {
            "pool": cfg.pool,
            "ref_counts": list(cfg.ref_counts),
            "generic_style_selection": "single training style with the lowest mean l2_lip_mm on the test set",
            "closure_recall": "share of labelled closures with predicted inner-lip distance <= 2 mm within +-2 frames",
            "units": "mm; lipsync = mean over frames of max lip-vertex L2 error (not squared)",
        },
        "commit": _git_commit(),
        "seconds": round(time.time() - t0, 1),
    }
    cfg.out_dir.mkdir(parents=True, exist_ok=True)
    (cfg.out_dir / "quality.json").write_text(json.dumps(result, indent=2))
    (cfg.out_dir / "quality.md").write_text(_markdown(result))
    from benchmarks.figures import plot_lip_distance
    from imitator.face.metrics import lip_distance_curve_mm

    curves = {"ground truth": lip_distance_curve_mm(ev0.vertices, topo.inner_lip_pair)}
    for label in ("generic (best training style)", "style code only (stage 1)", "full adaptation (4 refs)"):
        if label in figure_curves:
            curves[label] = lip_distance_curve_mm(figure_curves[label], topo.inner_lip_pair)
    plot_lip_distance(
        curves,
        30,
        cfg.out_dir / "lip_distance_adaptation.png",
        ev0.phones,
        ev0.phone_times,
        title=f"Style adaptation, test speaker {first_spk} / {ev0.name} (synthetic corpus)",
    )
    return result


def _git_commit() -> str | None:
    try:
        return subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
    except Exception:
        return None


def _training_cell(t: dict) -> str:
    if not t:
        return "-"
    budget = "?" if t.get("minutes") is None else f"{t['minutes']:g}"
    return f"{budget} / {t['minutes_used']:.1f} min, {t['epochs']} ep"


def paper_claims(rows: list[dict]) -> list[str]:
    """The paper's two claims checked on the table's rows, one line each (or why it cannot be checked):
    Imitator with 4 references beats each baseline on every lip column (LIP_COLUMNS), and the run trained with
    the lip-contact loss has a higher closure recall than the one trained without it (both adapted on 4 refs)."""
    by = {r["method"]: r for r in rows}
    im = by.get("imitator-4ref")
    lines = []
    for kind in ("voca", "faceformer"):
        bl = by.get(f"{kind}-best-style")
        if im is None or bl is None:
            lines.append(f"- Imitator (4 refs) vs {kind}: not measured (no `{kind}-best-style` row).")
            continue
        lost = [c for c, better in LIP_COLUMNS.items() if not (im[c] < bl[c] if better == "lower" else im[c] > bl[c])]
        cells = ", ".join(f"{c} {im[c]:.3f} vs {bl[c]:.3f}" for c in LIP_COLUMNS)
        verdict = "holds" if not lost else f"does not hold (not better on {', '.join(lost)})"
        lines.append(f"- Imitator (4 refs) beats {kind} on every lip column: {verdict}; {cells}.")
    nolip = by.get("imitator-4ref-no-lip-loss")
    if im is None or nolip is None:
        lines.append("- The lip-contact loss raises closure recall: not measured (no `imitator-4ref-no-lip-loss` row).")
    else:
        a, b = im["closure_recall"], nolip["closure_recall"]
        lines.append(
            f"- The lip-contact loss raises closure recall: {'holds' if a > b else 'does not hold'} "
            f"({a:.3f} with it vs {b:.3f} without, 4 refs)."
        )
    budgets = {r["training"].get("minutes") for r in rows if r.get("training")}
    if len(budgets) > 1:
        lines.append(f"- The rows' training budgets differ ({', '.join(sorted(f'{m:g}' for m in budgets))} min).")
    return lines


def _markdown(result: dict) -> str:
    cols = ["l2_face_mm", "l2_lip_mm", "f_dtw_mm", "lip_dtw_mm", "lipsync_mm", "fdd_mm", "closure_recall"]
    lines = [
        "# Quality benchmark (synthetic corpus, held-out test speakers)",
        "",
        "Lower is better except closure_recall. Units: mm. All numbers are on the project's synthetic "
        "talking-face corpus, not on real faces. training: the run's wall-clock budget / the minutes it used, "
        "and its epochs (one row's model may have stopped early at its budget).",
        "",
        "| method | refs | " + " | ".join(cols) + " | training |",
        "|---|---|" + "---|" * len(cols) + "---|",
    ]
    for r in result["rows"]:
        cells = " | ".join(f"{r[c]:.3f}" for c in cols)
        lines.append(f"| {r['method']} | {r['refs']} | {cells} | {_training_cell(r.get('training', {}))} |")
    lines += ["", "The paper's claims on this table:", "", *paper_claims(result["rows"])]
    lines += ["", f"commit: {result['commit']}", ""]
    return "\n".join(lines)
