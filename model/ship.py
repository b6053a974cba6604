"""`imitator ship RUN --corpus CORPUS --out assets/default_model`: package a trained run as the
shipped default model.

* The checkpoint is slimmed to the model weights (no optimizer state), so the run stays small.
* The generic style (what users without a profile get) is the training style with the lowest mean
  reconstruction error on the *validation* speakers, whose voices are unheard in training; the test
  speakers are never looked at here.
* The run is then exported to ONNX under OUT/export for the service and `imitator animate`.
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import torch

from model.data import CorpusData
from model.imitator import load_run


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


def ship(run: Path, corpus: Path, out: Path, log=print) -> Path:
    from export.onnx_export import export_model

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
