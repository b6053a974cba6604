"""runtime.gltf.write_glb / runtime.npz.write_npz: round trip and Khronos validation."""

from __future__ import annotations

import io
import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from imitator.runtime.animation import Animation
from imitator.runtime.gltf import read_glb_animation, write_glb
from imitator.runtime.npz import write_npz

ROOT = Path(__file__).resolve().parent.parent


def grid_face(n: int = 22):
    """A (n*n,3) curved grid about the size of a face, with triangle faces."""
    u, v = np.meshgrid(np.linspace(-0.07, 0.07, n), np.linspace(-0.09, 0.09, n))
    z = 0.05 - 8 * (u**2 + 0.5 * v**2)
    verts = np.stack([u, v, z], -1).reshape(-1, 3).astype(np.float32)
    f = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, i * n + j + 1, (i + 1) * n + j, (i + 1) * n + j + 1
            f += [(a, b, d), (a, d, c)]
    return verts, np.array(f, np.int32)


def make_animation(T: int = 45, K: int = 64, seed: int = 0) -> Animation:
    rng = np.random.default_rng(seed)
    template, faces = grid_face()
    V = template.shape[0]
    basis = (rng.standard_normal((K, V, 3)) * 1e-3).astype(np.float32)
    bias = (rng.standard_normal((V, 3)) * 1e-4).astype(np.float32)
    base = template + bias
    t = np.arange(T)[:, None] / 30.0
    weights = (np.sin(2 * np.pi * (0.5 + rng.random(K)) * t + rng.random(K) * 6) * 2).astype(np.float32)
    verts = base.astype(np.float64)[None] + np.einsum(
        "tk,kvc->tvc", weights.astype(np.float64), basis.astype(np.float64)
    )
    return Animation(
        vertices=verts.astype(np.float32),
        weights=weights,
        basis=basis,
        base=base,
        template=template,
        faces=faces,
        inner_lip_pair=np.array([10, 30], np.int32),
        fps=30,
    )


def test_glb_roundtrip_reproduces_vertices():
    anim = make_animation()
    data = write_glb(anim)
    assert data[:4] == b"glTF" and len(data) % 4 == 0
    r = read_glb_animation(data)
    T, K = anim.weights.shape
    assert r["targets"].shape == anim.basis.shape
    assert r["weights"].shape == (T, K)
    assert len(r["target_names"]) == K
    np.testing.assert_array_equal(r["faces"], anim.faces)
    np.testing.assert_allclose(r["times"], np.arange(T) / 30.0, atol=1e-6)
    rec = r["base"][None].astype(np.float64) + np.einsum(
        "tk,kvc->tvc", r["weights"].astype(np.float64), r["targets"].astype(np.float64)
    )
    assert np.abs(rec - anim.vertices).max() <= 1e-5
    assert np.abs(anim.reconstruct() - anim.vertices).max() <= 1e-5


def test_glb_json_structure():
    import pygltflib as g

    anim = make_animation(T=10)
    gl = g.GLTF2.load_from_bytes(write_glb(anim))
    prim = gl.meshes[0].primitives[0]
    assert len(prim.targets) == 64
    for t in prim.targets:
        acc = gl.accessors[t["POSITION"]]
        assert acc.min is not None and acc.max is not None
    s = gl.animations[0].samplers[0]
    assert s.interpolation == "LINEAR"
    assert gl.accessors[s.input].min == [0.0] and abs(gl.accessors[s.input].max[0] - 9 / 30) < 1e-6
    assert gl.accessors[s.output].count == 10 * 64
    assert gl.animations[0].channels[0].target.path == "weights"


def _validator():
    node = shutil.which("node")
    if node is None or not (ROOT / "node_modules" / "gltf-validator").is_dir():
        pytest.skip("Khronos validator not installed: run `npm ci` (or `npm install`) in the repo root")
    return node


def test_khronos_validator_reports_no_errors(tmp_path):
    node = _validator()
    p = tmp_path / "face.glb"
    p.write_bytes(write_glb(make_animation(T=60)))
    out = subprocess.run(
        [node, str(ROOT / "tests" / "gltf_validate.mjs"), str(p)], capture_output=True, text=True, timeout=120, cwd=ROOT
    )
    report = json.loads(out.stdout)
    assert report["issues"]["numErrors"] == 0, report["issues"]["messages"]
    assert report["issues"]["numWarnings"] == 0, report["issues"]["messages"]
    assert out.returncode == 0


def test_npz_contents():
    anim = make_animation(T=12)
    z = np.load(io.BytesIO(write_npz(anim)))
    assert z["vertices"].shape == anim.vertices.shape and z["vertices"].dtype == np.float32
    assert z["weights"].shape == (12, 64) and z["basis"].shape == (64,) + anim.base.shape
    assert int(z["fps"]) == 30 and z["faces"].dtype == np.int32
    np.testing.assert_array_equal(z["inner_lip_pair"], [10, 30])
    np.testing.assert_allclose(z["template"], anim.template)


def test_static_part_cache_keeps_each_clip_correct():
    a = make_animation(T=20, seed=1)
    b = make_animation(T=33, seed=1)
    b.base, b.basis, b.faces = a.base, a.basis, a.faces  # same mesh objects -> cached static part
    b.weights = (b.weights * 0.5).astype(np.float32)
    ra, rb = read_glb_animation(write_glb(a)), read_glb_animation(write_glb(b))
    assert ra["weights"].shape == (20, 64) and rb["weights"].shape == (33, 64)
    np.testing.assert_array_equal(rb["weights"], b.weights)
    np.testing.assert_array_equal(ra["targets"], rb["targets"])
