"""compress=true / --compress: our GLB with KHR_mesh_quantization (runtime/compress.py). The Khronos validator
passes it, the vertices come back within 10 um, the animation is untouched, and the real consumers read it:
three.js in Chromium (through the service) and Blender 4.2's glTF importer (headless)."""

from __future__ import annotations

import importlib.util
import json
import shutil
import subprocess
import sys
from pathlib import Path

import httpx
import numpy as np
import pytest

from imitator.assets import default_model_dir
from imitator.face.arkit import ARKIT_NAMES
from imitator.runtime.compress import EXTENSION, dequantized_positions, quantize_glb
from imitator.runtime.glb_io import unpack_glb
from imitator.runtime.gltf import read_glb_animation
from support.service import KEY_A, auth, running_server, settings_for

REPO = Path(__file__).resolve().parent.parent
DEV = REPO / "tests" / "data" / "real_speech_dev"
CLIP = "common_voice_en_17770420"


@pytest.fixture(scope="module")
def living():
    from imitator.face.gestures import GestureConfig
    from imitator.runtime.audio import decode_audio
    from imitator.runtime.inference import AnimateOptions, Runtime

    rt = Runtime.load(default_model_dir())
    audio = decode_audio(DEV / f"{CLIP}.wav", max_seconds=None)
    return rt.animate(audio, None, AnimateOptions(gestures=GestureConfig(seed=0)))


def validate(data: bytes, tmp: Path) -> dict:
    if shutil.which("node") is None or not (REPO / "node_modules" / "gltf-validator").exists():
        pytest.fail("the Khronos validator is part of the test set-up (npm ci)")
    path = tmp / "q.glb"
    path.write_bytes(data)
    r = subprocess.run(["node", str(REPO / "tests" / "gltf_validate.mjs"), str(path)], capture_output=True, text=True)
    return json.loads(r.stdout)["issues"]


@pytest.mark.parametrize("targets", ["basis", "arkit"])
def test_quantized_glb_is_valid_smaller_and_close(living, targets, tmp_path):
    from imitator.runtime.outputs import render

    plain = render("glb", living, targets=targets)
    small = render("glb", living, targets=targets, compress=True)
    assert small == quantize_glb(plain)
    assert len(small) < 0.6 * len(plain), (len(small), len(plain))
    issues = validate(small, tmp_path)
    assert issues["numErrors"] == 0 and issues["numWarnings"] == 0, issues
    ref = read_glb_animation(plain)
    base, tg = dequantized_positions(small)
    assert np.abs(base - ref["base"]).max() < 10e-6 and np.abs(tg - ref["targets"]).max() < 10e-6
    d0, _ = unpack_glb(plain)
    d1, _ = unpack_glb(small)
    assert EXTENSION in d1["extensionsRequired"]
    assert d1["meshes"][0]["extras"] == d0["meshes"][0]["extras"]  # the target names
    # the head channels stay on the named node, the weights follow the mesh to its child
    chans = {(c["target"]["path"], d1["nodes"][c["target"]["node"]]["name"]) for c in d1["animations"][0]["channels"]}
    assert chans == {("weights", "imitator_face_mesh"), ("rotation", "imitator_face"), ("translation", "imitator_face")}
    assert read_glb_weights(small) == pytest.approx(read_glb_weights(plain))


def read_glb_weights(data: bytes) -> list[float]:
    doc, blob = unpack_glb(data)
    anim = doc["animations"][0]
    ch = next(c for c in anim["channels"] if c["target"]["path"] == "weights")
    acc = doc["accessors"][anim["samplers"][ch["sampler"]]["output"]]
    off = doc["bufferViews"][acc["bufferView"]].get("byteOffset", 0)
    return np.frombuffer(blob, np.float32, acc["count"], off).tolist()


def test_compress_is_for_glb_only(living):
    from imitator.runtime.outputs import render

    with pytest.raises(ValueError, match="glb only"):
        render("npz", living, compress=True)


# ---------------------------------------------------------------- the consumers


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    s = settings_for(tmp_path_factory.mktemp("compress"), default_model_dir(), workers=0)
    with running_server(s) as url, httpx.Client(base_url=url, timeout=120) as c:
        yield url, c


def post(c, **data):
    wav = (DEV / f"{CLIP}.wav").read_bytes()
    return c.post("/v1/animations", headers=auth(KEY_A), files={"audio": ("a.wav", wav)}, data=data)


def test_api_compress(server):
    _, c = server
    r = post(c, format="glb", compress="true")
    assert r.status_code == 201, r.text
    data = c.get(r.json()["urls"]["glb"], headers=auth(KEY_A)).content
    assert EXTENSION in unpack_glb(data)[0]["extensionsRequired"]
    bad = post(c, format="npz", compress="true")
    assert bad.status_code == 422 and "compress" in bad.json()["detail"]


@pytest.mark.browser
def test_three_js_plays_the_compressed_arkit_glb(server, tmp_path):
    url, c = server
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None or not (REPO / "node_modules" / "playwright-core").exists():
        pytest.fail("chromium and playwright-core are part of the test set-up (make setup)")
    phones = json.loads((DEV / f"{CLIP}.json").read_text())["phones"]
    times = [(a + b) / 2 for p, a, b in phones if p in ("AA", "AE", "M", "B", "P")]
    got = {}
    for compress in ("false", "true"):
        r = post(c, format="glb", targets="arkit", compress=compress)
        path = tmp_path / f"{compress}.glb"
        path.write_bytes(c.get(r.json()["urls"]["glb"], headers=auth(KEY_A)).content)
        res = subprocess.run(
            ["node", str(REPO / "tests" / "arkit_consumer.mjs"), url, str(path), chromium, json.dumps(times)],
            capture_output=True,
            text=True,
            timeout=120,
            cwd=REPO,
        )
        got[compress] = json.loads([ln for ln in res.stdout.splitlines() if ln.startswith("{")][-1])
        assert got[compress]["error"] is None, got[compress]["error"]
    a, b = got["false"], got["true"]
    assert set(b["names"]) == set(ARKIT_NAMES) and b["hasNormals"] and b["morphNormals"]
    assert b["values"].keys() == a["values"].keys()
    for t, v in b["values"].items():  # the same weights at every probed time
        # (the consumer's `quaternion` is the mesh node's own: compressed, the head turns its parent instead)
        weights = {k: x for k, x in v.items() if k in ARKIT_NAMES}
        assert weights and weights == pytest.approx({k: a["values"][t][k] for k in weights}, abs=1e-6), t
    assert max(v["jawOpen"] for v in b["values"].values()) > 0.2


_BLENDER_IMPORT = """
import json, sys
import bpy
bpy.ops.wm.read_factory_settings(use_empty=True)
bpy.ops.import_scene.gltf(filepath=sys.argv[1])
ob = next(o for o in bpy.context.scene.objects if o.type == "MESH")
keys = ob.data.shape_keys.key_blocks
mw = ob.matrix_world
print("RESULT" + json.dumps({
    "keys": [k.name for k in keys],
    "basis": [list(mw @ v.co) for v in keys[0].data],
    "first": [list(mw @ v.co) for v in keys[1].data],
}), flush=True)
import os; os._exit(0)
"""


@pytest.mark.slow
def test_blender_imports_the_compressed_glb(living, tmp_path):
    from imitator.runtime.outputs import render

    if importlib.util.find_spec("bpy") is None:
        pytest.fail("bpy is not installed: `make bpy` installs Blender 4.2 as a Python module (make test does)")
    out = {}
    for compress in (False, True):
        path = tmp_path / f"{compress}.glb"
        path.write_bytes(render("glb", living, targets="arkit", compress=compress))
        r = subprocess.run(
            [sys.executable, "-c", _BLENDER_IMPORT, str(path)], capture_output=True, text=True, timeout=300
        )
        line = [ln for ln in r.stdout.splitlines() if ln.startswith("RESULT")]
        assert line, r.stderr[-2000:]
        out[compress] = json.loads(line[-1][6:])
    plain, small = out[False], out[True]
    assert small["keys"] == plain["keys"] and len(small["keys"]) > 52
    for k in ("basis", "first"):
        a, b = np.asarray(plain[k]), np.asarray(small[k])
        assert a.shape == b.shape and np.abs(a - b).max() < 10e-6, (k, np.abs(a - b).max())
