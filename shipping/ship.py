"""`imitator ship RUN --corpus CORPUS --out assets/default_model`: package a trained run as the
shipped default model.

* The checkpoint is slimmed to the model weights (no optimizer state), so the run stays small.
* The generic style (what users without a profile get) is chosen on the *validation* speakers, whose
  voices are unheard in training: the style that closes their m/b/p best while still opening their
  open vowels (`best_generic_style`); the test speakers are never looked at here.
* The run is then exported to ONNX under OUT/export for the service and `imitator animate`.
* The corpus's expression basis (PCA of the training speakers' motion, tracking/lift.py) goes beside
  the ONNX files: video enrolment lifts 2-D landmarks to 3-D with it.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import torch

from imitator.model.data import CorpusData
from imitator.model.imitator import load_run


@torch.no_grad()
def generic_style_scores(run: Path, corpus: Path, max_sequences: int = 80) -> dict:
    """Per training style, on the validation speakers (voices unheard in training): reconstruction MSE
    (mm^2), and closure recall / open-vowel rate of the predicted lips against the sequences' phones
    (face/lip_phones.py, the real-speech benchmark's definitions)."""
    from imitator.face.lip_phones import score_clip, summarise
    from imitator.face.topology import lip_distance

    model, _ = load_run(run)
    data = CorpusData(corpus, splits=("val",))
    val = data.examples["val"]
    examples = val[:: max(1, len(val) // max_sequences)][:max_sequences]  # spread over every val speaker
    if not examples:
        raise ValueError(f"{corpus} has no validation speakers to choose the generic style on")
    md = model.motion_decoder
    eye = torch.eye(md.n_styles)
    errs = np.zeros(md.n_styles)
    scores: list[list] = [[] for _ in range(md.n_styles)]
    pair = data.topology.inner_lip_pair
    from imitator.corpus import format as cf

    for ex in examples:
        seq = cf.read_sequence(corpus, ex.speaker, ex.name, load_audio=False)
        phones = [(p, float(a), float(b)) for p, (a, b) in zip(seq.phones, seq.phone_times, strict=True)]
        vis = model.visemes(torch.from_numpy(ex.audio)[None], ex.num_frames)
        gt = torch.from_numpy(ex.vertices)
        for k in range(md.n_styles):
            pred = md(vis, md.style(eye[k]), torch.from_numpy(ex.template))[0]
            errs[k] += float((((pred - gt) * 1000) ** 2).mean())
            scores[k].append(score_clip(ex.name, lip_distance(pred.numpy(), pair) * 1000.0, phones))
    sums = [summarise(sc) for sc in scores]
    return {
        "val_mse_mm2": (errs / len(examples)).tolist(),
        "val_closure_recall": [r["closure_recall"] for r in sums],
        "val_open_vowel_rate": [r["open_vowel_rate"] for r in sums],
        "sequences": len(examples),
    }


def best_generic_style(scores: dict, min_open_vowel_rate: float = 0.9) -> int:
    """The style users without a profile get. The most visible lip-sync error is a mouth that stays open
    on m/b/p, so: the highest validation closure recall among the styles that still open at least
    `min_open_vowel_rate` of the open vowels; validation MSE breaks near-ties (within 0.005).
    (Measured: the lowest-MSE style closed 0.845 of the real dev set's m/b/p, this rule's 0.918;
    docs/real_speech.md.)"""
    cr, ov, mse = (
        np.asarray(scores[k], np.float64) for k in ("val_closure_recall", "val_open_vowel_rate", "val_mse_mm2")
    )
    ok = np.flatnonzero(ov >= min_open_vowel_rate)
    if ok.size == 0:
        return int(np.argmin(mse))
    near = ok[cr[ok] >= cr[ok].max() - 0.005]
    return int(near[np.argmin(mse[near])])


def add_expression_basis(model_dir: Path, corpus: Path, components: int = 40, log=print) -> Path:
    """Write MODEL_DIR/expression_basis.npz from the corpus's training speakers and list its sha256 in
    metadata.json, so video enrolment with this model uses the model-based lift."""
    from imitator.export.wrappers import sha256_file
    from imitator.tracking.lift import BASIS_FILE, corpus_expression_basis

    model_dir = Path(model_dir)
    basis = corpus_expression_basis(corpus, components)
    path = model_dir / BASIS_FILE
    basis.save(path)
    md_path = model_dir / "metadata.json"
    if md_path.exists():
        md = json.loads(md_path.read_text())
        md.setdefault("files", {})[BASIS_FILE] = sha256_file(path)
        md_path.write_text(json.dumps(md, indent=2))
    var = basis.std**2
    log(
        f"expression basis: {len(var)} components from {corpus} (train split), first 20 explain "
        f"{var[:20].sum() / var.sum():.5f} of their variance -> {path}"
    )
    return path


def ship(run: Path, corpus: Path, out: Path, log=print) -> Path:
    from imitator.export.model import export_model

    run, out = Path(run), Path(out)
    tmp = out.with_name(out.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    ckpt = torch.load(run / "best.pt", map_location="cpu", weights_only=False)
    slim = {
        k: ckpt[k]
        for k in (
            "model",
            "epoch",
            "step",
            "elapsed_s",
            "best_val",
            "best_epoch",
            "model_config",
            "train_config",
            "styles",
        )
        if k in ckpt
    }
    torch.save(slim, tmp / "best.pt")
    for name in ("config.json", "topology.npz", "train_log.jsonl"):
        shutil.copy2(run / name, tmp / name)
    scores = generic_style_scores(tmp, corpus)
    k = best_generic_style(scores)
    errs = scores["val_mse_mm2"]
    meta = json.loads((tmp / "config.json").read_text())
    meta["generic_style"] = {
        "index": k,
        "name": meta["styles"][k],
        **scores,
        "rule": "highest val closure recall among styles with val open-vowel rate >= 0.9; val MSE breaks near-ties",
        "chosen_on": "validation speakers (unheard voices)",
    }
    meta["shipped_from"] = str(run)
    (tmp / "config.json").write_text(json.dumps(meta, indent=2))
    log(
        f"generic style: {meta['styles'][k]} (val closure recall {scores['val_closure_recall'][k]:.3f}, open-vowel "
        f"rate {scores['val_open_vowel_rate'][k]:.3f}, MSE {errs[k]:.3f} mm^2; mean MSE over styles "
        f"{np.mean(errs):.3f})"
    )
    export_model(tmp, tmp / "export", which="best", style=k, progress=log)
    add_expression_basis(tmp / "export", corpus, log=log)
    if out.exists():
        shutil.rmtree(out)
    tmp.replace(out)
    md_path = out / "export" / "metadata.json"  # it named the staging directory
    md = json.loads(md_path.read_text())
    md["source_run"] = str(out)
    md["model_version"] = str(md.get("model_version", "")).replace(tmp.name, out.name)
    md_path.write_text(json.dumps(md, indent=2))
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    log(f"shipped {out} ({size / 1e6:.1f} MB)")
    return out
