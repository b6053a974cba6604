"""A user's profile -> its own motion decoder: `export_profile(run_dir, profile_dir)`.

Writes motion_decoder.onnx (the profile's style and template baked in, its refined basis) and
basis.npz into the profile directory, and records their sha256 and the model version in
profile.json. The enrolment worker and `imitator export PROFILE` both call this.
"""

from __future__ import annotations

import copy
from pathlib import Path

import torch

from imitator.export.model import load_run_for_export, motion_profile
from imitator.export.wrappers import export_motion, model_version, sha256_file
from imitator.runtime.profile import BASIS_FILE, MOTION_FILE, Profile


def export_profile(run_dir: Path, profile_dir: Path, which: str = "best") -> Path:
    run_dir, profile_dir = Path(run_dir), Path(profile_dir)
    if not Profile.is_profile_dir(profile_dir):
        raise FileNotFoundError(f"{profile_dir} is not a profile directory (no style.npy): adapt one first")
    profile = Profile.load(profile_dir)
    model, meta, topo = load_run_for_export(run_dir, which)
    md = copy.deepcopy(model.motion_decoder).eval()
    with torch.no_grad():
        md.basis.weight.copy_(torch.as_tensor(profile.weight))
        md.basis.bias.copy_(torch.as_tensor(profile.bias.reshape(-1)))
        style = torch.as_tensor(profile.style)
        export_motion(md, style, profile.template, profile_dir / MOTION_FILE)
    motion_profile(md, style, profile.template).save_basis(profile_dir)
    profile.info.update(
        {
            "exported_from": str(run_dir),
            "model_version": model_version(run_dir, which),
            "files": {
                **profile.info.get("files", {}),
                **{n: sha256_file(profile_dir / n) for n in (MOTION_FILE, BASIS_FILE)},
            },
        }
    )
    profile.save_info(profile_dir)
    return profile_dir
