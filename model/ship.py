"""`imitator ship RUN --corpus CORPUS --out assets/default_model`: package a trained run as the
shipped default model.

* The checkpoint is slimmed to the model weights (no optimizer state), so the run stays small.
* The generic style (what users without a profile get) is the training style with the lowest mean
  reconstruction error on the *validation* speakers, whose voices are unheard in training; the test
  speakers are never looked at here.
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
def best_generic_style(run: Path, corpus: Path, max_sequences: int = 80) -> tuple[int, list[float]]:
    model, _ = load_run(run)
    data = CorpusData(corpus, splits=("val",))
    examples = data.examples["val"][:max_sequences]
    if not examples:
        raise ValueError(f"{corpus} has no validation speakers to choose the generic style on")
    md = model.motion_decoder
    eye = torch.eye(md.n_styles)
    errs = np.zeros(md.n_styles)
    for ex in examples:
        vis = model.visemes(torch.from_numpy(ex.audio)[None], ex.num_frames)
        gt = torch.from_numpy(ex.vertices)
        for k in range(md.n_styles):
            pred = md(vis, md.style(eye[k]), torch.from_numpy(ex.template))[0]
            errs[k] += float((((pred - gt) * 1000) ** 2).mean())
    errs /= len(examples)
    return int(np.argmin(errs)), errs.tolist()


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
    var = basis.std ** 2
    log(f"expression basis: {len(var)} components from {corpus} (train split), first 20 explain "
        f"{var[:20].sum() / var.sum():.5f} of their variance -> {path}")
    return path


def ship(run: Path, corpus: Path, out: Path, log=print) -> Path:
    from imitator.export.model import export_model

    run, out = Path(run), Path(out)
    tmp = out.with_name(out.name + ".tmp")
    if tmp.exists():
        shutil.rmtree(tmp)
    tmp.mkdir(parents=True)
    ckpt = torch.load(run / "best.pt", map_location="cpu", weights_only=False)
    slim = {k: ckpt[k] for k in ("model", "epoch", "step", "elapsed_s", "best_val", "best_epoch",
                                 "model_config", "train_config", "styles") if k in ckpt}
    torch.save(slim, tmp / "best.pt")
    for name in ("config.json", "topology.npz", "train_log.jsonl"):
        shutil.copy2(run / name, tmp / name)
    k, errs = best_generic_style(tmp, corpus)
    meta = json.loads((tmp / "config.json").read_text())
    meta["generic_style"] = {"index": k, "name": meta["styles"][k], "val_mse_mm2_per_style": errs,
                             "chosen_on": "validation speakers (unheard voices)"}
    meta["shipped_from"] = str(run)
    (tmp / "config.json").write_text(json.dumps(meta, indent=2))
    log(f"generic style: {meta['styles'][k]} (val MSE {errs[k]:.3f} mm^2; mean over styles {np.mean(errs):.3f})")
    export_model(tmp, tmp / "export", which="best", style=k, progress=log)
    add_expression_basis(tmp / "export", corpus, log=log)
    if out.exists():
        shutil.rmtree(out)
    tmp.replace(out)
    md_path = out / "export" / "metadata.json"   # it named the staging directory
    md = json.loads(md_path.read_text())
    md["source_run"] = str(out)
    md["model_version"] = str(md.get("model_version", "")).replace(tmp.name, out.name)
    md_path.write_text(json.dumps(md, indent=2))
    size = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    log(f"shipped {out} ({size / 1e6:.1f} MB)")
    return out
