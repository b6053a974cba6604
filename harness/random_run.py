"""A randomly initialised model saved as a run directory in model/train.py's format
(config.json, topology.npz, best.pt), for tests and benchmarks when no trained model is shipped.

The motion basis is zero-initialised in training (so an untrained model outputs the template);
here it gets small random weights so the exported graphs produce real motion to compare."""

from __future__ import annotations

import json
from pathlib import Path

import torch

from imitator.model.config import ModelConfig
from imitator.model.imitator import Imitator


def make_random_run(
    run_dir: Path, cfg: ModelConfig | None = None, topology=None, seed: int = 0, basis_scale: float = 2e-3
) -> Path:
    from imitator.face.topology import default_topology

    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    if topology is None:
        try:
            topology = default_topology()
        except FileNotFoundError:
            from .fake_corpus import fake_topology

            topology = fake_topology(468, seed)
    cfg = cfg or ModelConfig(encoder="mel")  # the fast from-scratch encoder; pass a config for others
    cfg.num_vertices = topology.num_vertices
    torch.manual_seed(seed)
    model = Imitator(cfg).eval()
    with torch.no_grad():
        model.motion_decoder.basis.weight.normal_(0.0, basis_scale)
        model.motion_decoder.basis.bias.normal_(0.0, basis_scale / 4)
    topology.save(run_dir / "topology.npz")
    styles = [f"random{i}" for i in range(cfg.n_styles)]
    meta = {
        "model": cfg.to_dict(),
        "train": {},
        "styles": styles,
        "topology": topology.name,
        "fps": cfg.fps,
        "sample_rate": cfg.sample_rate,
        "random_init": True,
        "seed": seed,
        "num_parameters": model.num_parameters(),
    }
    (run_dir / "config.json").write_text(json.dumps(meta, indent=2))
    torch.save({"model": model.state_dict(), "styles": styles, "model_config": cfg.to_dict()}, run_dir / "best.pt")
    return run_dir
